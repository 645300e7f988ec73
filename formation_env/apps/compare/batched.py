"""The kinematic cells of a comparison, run through the vector env with the policies' ``batch``.

A comparison's episodes on the kinematic world whose policy answers a whole batch
(``policy.batch(observations, fresh)``: the navigation functions, a learned ``.npz``) are run
here instead of one episode at a time: all the cells (leader program × start × seeds) of one
policy and formation are one :func:`formation_env.leader_follower_v0.vector_env` with a leader
program and a start per env (``leader=[...]``, ``init=[...]``: env ``i`` built with its cell's
program and start and reset with its seed draws what the single env of that cell reset with
that seed draws), so that one vector env step and one ``batch`` call per step answer every
follower of every episode of the group. Policies without
``batch`` (Desai's, a user's), episodes that keep their full record (the plotted
representative ones) and other worlds keep the per-episode path
(:func:`formation_env.apps.jobs.run_job`).

Each episode's :class:`~formation_env.apps.rollout.EpisodeTrace` is built from the vector env's
infos exactly as the per-episode path builds it from the single env's, so the metrics are the
same (``tests/test_compare.py`` holds the two paths equal within 1e-9 on every figure). An env
that ends early (a robot leaves the arena) is autoreset by the vector env; its episode is read
up to that step (``final_info``) and the rest of its rows are ignored. Units: m, s, rad.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from baselines import make_policy
from formation_env import leader_follower_v0
from formation_env.apps.jobs import Episode, Job, global_metrics
from formation_env.apps.rollout import EpisodeTrace
from formation_env.metrics import episode_metrics, error_norm

#: the per-follower infos an episode's trace takes, ``(num_envs, n_followers)`` each
FIGURES = ("local_error", "global_error", "min_center_distance", "collision", "saturated")
#: lockstep steps between two updates of the progress bar
PROGRESS_EVERY = 20
#: the fewest episodes of a group (one policy and formation, every leader program, start and
#: seed) that ``run_compare(batched=None)`` runs batched: a vector env step with the NF batch
#: costs about ten single-env episode steps at one to a few envs (their fixed costs per step
#: dominate; measured break-even 8–12 envs for ``nf``, 5–6 for ``learned``), so smaller groups
#: run faster one episode at a time (``benchmarks/compare_time.py`` measures both)
AUTO_MIN_ENVS = 12


@dataclass
class Group:
    """The jobs of one policy and formation that run batched, by cell (leader, start)."""

    policy: object  #: one policy instance for the group (answers ``batch``)
    cells: list[list[Job]]

    @property
    def jobs(self) -> list[Job]:
        return [job for cell in self.cells for job in cell]


def plan(jobs: Sequence[Job], min_envs: int = 1) -> tuple[list[Group], list[int]]:
    """Split ``jobs`` into the groups that run batched (one per policy and formation, its cells
    in the order of ``jobs``) and the indices of those that keep the per-episode path (not
    kinematic, a kept record, a policy without ``batch``, or a group of fewer than ``min_envs``
    batchable episodes)."""
    serial: list[int] = []
    keyed: dict[tuple, dict[tuple, list[Job]]] = {}
    policies: dict[tuple, object] = {}
    for index, job in enumerate(jobs):
        if job.dynamics != "kinematic" or job.keep_record:
            serial.append(index)
            continue
        key = (job.policy, job.spec, job.formation, job.max_cycles, job.neighbours)
        if key not in policies:
            env = job.recipe().make_env()
            policy = make_policy(job.spec, env, seed=job.seed)
            env.close()
            policies[key] = policy if callable(getattr(policy, "batch", None)) else None
        if policies[key] is None:
            serial.append(index)
            continue
        keyed.setdefault(key, {}).setdefault((job.leader, job.start), []).append(job)
    groups = []
    where = _index(jobs)
    for key, cells in keyed.items():
        group = Group(policies[key], list(cells.values()))
        if len(group.jobs) >= min_envs:
            groups.append(group)
        else:
            serial += [where(job) for job in group.jobs]
    return groups, sorted(serial)


def _index(jobs: Sequence[Job]) -> Callable[[Job], int]:
    where = {job: i for i, job in enumerate(jobs)}
    return where.__getitem__


def run_group(group: Group, progress: Callable[[float], None] | None = None) -> list[Episode]:
    """Every episode of ``group`` (in the order of ``group.jobs``); ``progress(share)`` is called
    with the share of the group's steps done."""
    env = group_env(group)
    jobs = group.jobs
    steps = jobs[0].max_cycles
    recorder = _Recorder(env, steps)
    obs, infos = env.reset(seed=[job.seed for job in jobs])
    recorder.sample(0, infos)
    policy = group.policy
    policy.reset_batch()
    fresh = np.ones(len(jobs), dtype=bool)
    for step in range(1, steps + 1):
        actions = policy.batch(obs, fresh=fresh)
        obs, _, terminated, truncated, infos = env.step(actions)
        recorder.action(step, actions)
        fresh = terminated | truncated  # a restarted env's next episode starts the policy afresh
        recorder.sample(step, infos["final_info"] if fresh.any() else infos, terminated, fresh)
        if progress is not None and (step % PROGRESS_EVERY == 0 or step == steps):
            progress(step / steps)
        if recorder.finished:
            break
    return [recorder.episode(i, job) for i, job in enumerate(jobs)]


def group_env(group: Group):
    """The vector env of ``group``: one env per job, each with its cell's leader program and start
    (one program object per leader configuration, so the envs of its cells share one batched member)."""
    kwargs = [cell[0].recipe().env_kwargs() for cell in group.cells]
    programs: dict[str, object] = {}
    for cell, values in zip(group.cells, kwargs):
        values["leader"] = programs.setdefault(cell[0].leader, values["leader"])
    sizes = [len(cell) for cell in group.cells]
    per_env = {key: [value[key] for value, size in zip(kwargs, sizes) for _ in range(size)]
               for key in ("leader", "init")}
    shared = {key: value for key, value in kwargs[0].items() if key not in per_env}
    return leader_follower_v0.vector_env(sum(sizes), **shared, **per_env)


class _Recorder:
    """The trace data of every env of one vector env, each up to the end of its first episode."""

    def __init__(self, env, steps: int) -> None:
        n, F = env.num_envs, env.n_followers
        self.dt = env.spec.dt
        self.v_max, self.omega_max = (float(x) for x in env.single_action_space.high[:2])
        self.figures = {key: np.zeros((steps + 1, n, F), dtype=bool if key in ("collision", "saturated") else float)
                        for key in FIGURES}
        self.leader_input = np.zeros((steps + 1, n, 2))
        self.actions = np.zeros((steps, n, F, 2))
        self.end = np.full(n, steps)  #: the step each env's first episode ended at
        self.ended = np.zeros(n, dtype=bool)
        self.terminated = np.zeros(n, dtype=bool)

    @property
    def finished(self) -> bool:
        return bool(self.ended.all())

    def sample(self, step: int, figures: dict, terminated: np.ndarray | None = None,
               done: np.ndarray | None = None) -> None:
        """Record the figures at ``step`` of the envs still in their first episode."""
        live = ~self.ended
        for key in FIGURES:
            self.figures[key][step, live] = figures[key][live]
        self.leader_input[step, live] = figures["leader_input"][live]
        if done is not None:
            ending = live & done
            self.end[ending] = step
            self.terminated |= ending & terminated
            self.ended |= ending

    def action(self, step: int, actions: np.ndarray) -> None:
        live = ~self.ended
        self.actions[step - 1, live] = actions[live]

    def episode(self, i: int, job: Job) -> Episode:
        """The :class:`~formation_env.apps.jobs.Episode` of env ``i`` (what ``run_job`` returns)."""
        T = int(self.end[i]) + 1
        u0 = self.leader_input[:T, i]
        trace = EpisodeTrace(
            t=np.arange(T) * self.dt,
            local_error=self.figures["local_error"][:T, i],
            global_error=self.figures["global_error"][:T, i],
            actions=self.actions[: T - 1, i],
            leader_input=u0,
            min_center_distance=self.figures["min_center_distance"][:T, i],
            collision=self.figures["collision"][:T, i],
            saturated=self.figures["saturated"][:T, i],
            v_max=self.v_max, omega_max=self.omega_max, dt=self.dt,
            leader_input_sup=_input_sup(u0[1:]),
        )
        metrics = episode_metrics(trace)
        metrics.update(global_metrics(trace))
        return Episode(
            job.policy, job.privileged, job.leader, job.start, job.seed, job.dynamics, T - 1,
            bool(self.terminated[i]), metrics, trace.t, error_norm(trace.local_error), None,
            error_norm(trace.global_error), job.formation,
        )


def _input_sup(u0: np.ndarray) -> dict[str, float]:
    """Suprema of ``|v0|``, ``|ω0|`` and ``‖u0‖`` over the steps, updated step by step as the
    single env's ``leader_input_sup`` is (so the same floats)."""
    sup = [0.0, 0.0, 0.0]
    for v0, w0 in u0.tolist():
        sup[0] = max(sup[0], abs(v0))
        sup[1] = max(sup[1], abs(w0))
        if v0 * v0 + w0 * w0 > sup[2] * sup[2]:
            sup[2] = math.hypot(v0, w0)
    return dict(zip(("v", "omega", "norm"), sup))
