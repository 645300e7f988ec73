"""One episode of the comparison, by name: what a worker process (local or Ray) runs.

A :class:`Job` names everything an episode needs (policy, formation preset, leader program,
start, seed, length, world), so that any process builds the same env and policy from it and
:func:`run_job` returns the same :class:`Episode` wherever it runs. Units: metres, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from baselines import make_policy
from formation_env.apps.rollout import run_episode
from formation_env.leaders import LeaderChoice
from formation_env.metrics import episode_metrics, error_norm
from formation_env.recipe import Recipe

#: the comparison's leader configurations by name: programs of :data:`formation_env.leaders.LEADERS`
#: with their settings and the description the tables show (a fresh program per episode)
LEADERS: dict[str, LeaderChoice] = {
    "stop": LeaderChoice("stop", {}, "stopped"),
    "straight": LeaderChoice("straight", {"v": 0.1}, "straight, 0.1 m/s"),
    "circle_0.05": LeaderChoice("circle", {"v": 0.05, "radius": 1.0}, "circle r = 1 m, 0.05 m/s"),
    "circle_0.1": LeaderChoice("circle", {"v": 0.1, "radius": 1.0}, "circle r = 1 m, 0.1 m/s"),
    "circle_0.2": LeaderChoice("circle", {"v": 0.2, "radius": 1.0}, "circle r = 1 m, 0.2 m/s"),
    "figure8": LeaderChoice("figure8", {"v": 0.1, "radius": 0.45}, "figure eight, 0.1 m/s"),
    "random": LeaderChoice("random", {}, "smooth random input"),
    "stop_and_go": LeaderChoice("stop_and_go", {"v": 0.1, "radius": 1.0, "go": 8.0, "stop": 4.0},
                                "stop and go, 0.1 m/s"),
}
#: the leader-frame (global) error metrics beside the local ones: (key, unit, description)
GLOBAL_METRICS: tuple[tuple[str, str, str], ...] = (
    ("global_mean_error", "m", "time average of ‖x̃_g‖, the error to the leader-anchored formation"),
    ("global_peak_error", "m", "largest ‖x̃_g‖"),
    ("global_steady_error", "m", "time average of ‖x̃_g‖ over the final window"),
)
# --- jobs ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """One episode to run: everything a worker process needs, by name."""

    policy: str  #: label in the tables
    spec: str  #: name or path for ``baselines.make_policy``
    privileged: bool
    leader: str
    start: str
    seed: int
    max_cycles: int
    dynamics: str
    keep_record: bool
    #: preset name of :data:`~formation_env.formation.PRESETS`
    formation: str = "triangle"
    #: neighbour slots in the observation (``baselines.policy_neighbours``: K for a filtered policy)
    neighbours: int = 0

    def recipe(self) -> Recipe:
        """The :class:`~formation_env.recipe.Recipe` of this job's episode (see :func:`recipe`)."""
        return recipe(self.leader, self.start, self.max_cycles, self.dynamics, self.formation, self.neighbours)


@dataclass
class Episode:
    """One episode's metrics (see :mod:`formation_env.metrics`), its ``‖x̃‖`` series and maybe its record."""

    policy: str
    privileged: bool
    leader: str
    start: str
    seed: int
    dynamics: str
    steps: int
    terminated: bool
    metrics: dict[str, Any]
    t: np.ndarray
    error: np.ndarray
    record: Any = None
    #: ``‖x̃_g(t)‖`` (m), the leader-frame (global) error norm at the times ``t``
    global_error: np.ndarray | None = None
    #: the formation preset the episode ran
    formation: str = "triangle"

    def row(self) -> dict[str, Any]:
        """The CSV/JSON row: identification, then every metric."""
        out = {
            "policy": self.policy, "privileged": self.privileged, "formation": self.formation,
            "leader": self.leader, "start": self.start,
            "seed": self.seed, "dynamics": self.dynamics, "steps": self.steps, "terminated": self.terminated,
        }
        out.update(self.metrics)
        return out


def recipe(leader: str, start: str, max_cycles: int, dynamics: str = "pymunk",
           formation: str = "triangle", neighbours: int = 0) -> Recipe:
    """The comparison's recipe: the default env on the preset ``formation`` with the leader
    configuration ``leader`` of :data:`LEADERS` and the start ``start``, contacts not ending the
    episode, ``neighbours`` slots in the observation (the same episodes: the block only adds
    entries). ``ValueError`` naming an unknown leader configuration or formation."""

    if leader not in LEADERS:
        raise ValueError(f"unknown leader program {leader!r}; known: {list(LEADERS)}")
    return Recipe(formation=formation, leader=LEADERS[leader], init=start, max_cycles=max_cycles, world=dynamics,
                  terminate_on_collision=False, neighbours=neighbours)


def make_env(leader: str, start: str, max_cycles: int, dynamics: str = "pymunk", formation: str = "triangle",
             neighbours: int = 0):
    """The env of :func:`recipe` (a fresh leader program every call)."""
    return recipe(leader, start, max_cycles, dynamics, formation, neighbours).make_env()


def run_job(job: Job) -> Episode:
    """Run one episode in a fresh env with a fresh policy; return its metrics."""

    env = job.recipe().make_env()
    policy = make_policy(job.spec, env, seed=job.seed)
    result = run_episode(env, policy, seed=job.seed)
    env.close()
    trace = result.trace
    metrics = episode_metrics(trace)
    metrics.update(global_metrics(trace))
    return Episode(
        job.policy, job.privileged, job.leader, job.start, job.seed, job.dynamics, result.steps, result.terminated,
        metrics, trace.t, error_norm(trace.local_error), result.record if job.keep_record else None,
        error_norm(trace.global_error), job.formation,
    )


def global_metrics(trace: Any) -> dict[str, float]:
    """The metrics of :data:`GLOBAL_METRICS` (m): mean, peak and steady-state error of the trace's
    ``global_error`` (each follower's distance from its slot in the formation anchored at the
    leader's actual pose), by the same rules as the local ones in :mod:`formation_env.metrics`."""
    values = episode_metrics(SimpleNamespace(t=trace.t, local_error=trace.global_error))
    return {"global_mean_error": values["mean_error"], "global_peak_error": values["peak_error"],
            "global_steady_error": values["steady_error"]}
