"""Contacts with and without the safety filter, its cost in error and in time, and deadlocks.

1. **Contacts.** Per preset, ``--episodes`` (default 1000) random-start episodes with the random
   leader (``leader_follower_v1.vector_env`` with K = 3 neighbour slots, kinematic world, contacts
   not ending the episode, ``--steps`` steps each), env ``i`` seeded ``i``. ``--shape parent`` (the
   paper's goals, v0's) runs ``nf``, ``nf+filter``, ``learned``, ``learned+filter`` (the shipped
   triangle policy, on the other presets with ``allow_other_formation=True``; it reads the v0 prefix
   of the v1 observation), ``ppo_general`` and ``ppo_general+filter`` (the plain formation-general
   PPO policy, also fed the v0 prefix), ``residual`` and ``residual+filter``, so that they all meet
   the same goals; ``--shape leader`` (v1's default, goals in the leader's frame) runs ``nf`` and
   ``nf+filter``; ``both`` (default) runs all these rows. A policy runs on the whole batch with its
   ``batch`` where it has one and takes the observations; where it refuses them with a
   ``ValueError`` (NF's batch on leader-frame goals) one instance per env runs, and the table says
   so. Reports the episodes with any contact, the contact count (follower-steps in contact), the
   mean and steady error, local and global (time average of ``‖x̃‖`` and ``‖x̃_g‖`` over the
   episode and over its final 10 s), the final error, the filter's share of follower-steps it acted
   on, its infeasible steps and the smallest body gap seen; every filtered row against the
   unfiltered one of the same run, and issue 17's targets (the residual against NF on the same
   episodes). ``--policy`` restricts the rows; ``--residual PATH`` takes another residual policy
   file than the shipped one for the residual rows; ``--save``/``--load`` split a run over
   processes (each part saves its rows, one more invocation loads them and writes the section).
   Every row runs batched (the residual's batch evaluates the navigation function with the batched
   twin): all rows at 1000 episodes fit in one run (the command below).
2. **Mean-error cost on the ``compare`` suite** (``formation-env compare`` default suite, its own
   world): the filtered policies' mean and steady error against the unfiltered, per formation.
3. **Time.** µs per follower of the filter on top of its policy: the per-follower call (NF inside)
   and the batch (the learned policy inside), each against the bare policy timed in the same run.
4. **Deadlocks.** Two followers whose goals are swapped, driving head-on (``--trials`` random
   perturbations of the start): how often they stall (error above 5 cm after 40 s), for how long
   the filter holds them (steps with a command change), with and without the keep-right tie-break.

Run from the repository root::

    python benchmarks/contacts.py                      # full run, writes its section of RESULTS.md
    python benchmarks/contacts.py --skip-compare --residual runs/res/policy.npz   # another residual file
    python benchmarks/contacts.py --episodes 20 --quick   # smoke run, prints only
    python benchmarks/contacts.py --skip-compare ...   # the suite's cost table: benchmarks/lfs_gains.py
"""

from __future__ import annotations

import os

# one BLAS thread, as torch's one thread in training: a multi-threaded OpenBLAS on a shared machine
# made the learned policy's small matmuls 20x slower (measured), before numpy loads it
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine_facts, section_foot, section_head, write_section  # noqa: E402

import baselines  # noqa: E402
from baselines import SafetyFilter, make_policy  # noqa: E402
from baselines.learned import OtherFormationWarning  # noqa: E402
from baselines.policy_file import RESIDUAL_FORMAT, PolicyFileError, file_format  # noqa: E402
from formation_env import FollowerSpec, FormationSpec, leader_follower_v1  # noqa: E402
from formation_env.apps.compare import run_compare  # noqa: E402
from formation_env.formation import PRESETS  # noqa: E402
from formation_env.observation import neighbour_start  # noqa: E402

#: the rows per preset: every policy on the paper's goals (``shape="parent"``), so that NF, the
#: shipped learned policy and the residual meet the same goals, and NF with and without the filter on
#: v1's default leader-frame goals (the residual and the learned policy act on the paper's goals only)
ROWS = {
    "parent": ("nf", "nf+filter", "learned", "learned+filter", "ppo_general", "ppo_general+filter", "nf+ff_est",
               "nf+ff_est+filter", "residual", "residual+filter"),
    "leader": ("nf", "nf+filter"),
}
POLICIES = ROWS["parent"]
NEIGHBOURS = 3  # K, v1's neighbour slots the filter reads
STEADY_WINDOW = 10.0  # s, as formation_env.metrics
STALL = 0.05  # m: a follower still this far from its goal at the end has stalled


def _threads() -> None:
    try:
        import torch  # optional: only to pin its threads when it is installed

        torch.set_num_threads(1)
    except ImportError:
        pass


def env_kwargs(formation: str, steps: int, shape: str = "parent") -> dict:
    return {"formation": formation, "leader": "random", "init": "random", "dynamics": "kinematic",
            "max_cycles": steps + 1, "terminate_on_collision": False, "shape": shape, "neighbours": NEIGHBOURS}


#: the residual policy file of the residual rows (``--residual``); ``None``: the shipped one
RESIDUAL: dict[str, str | None] = {"path": None}


def build(name: str, env) -> object:
    """The policy ``name`` for ``env``; the learned one on any preset, fed the v0 prefix; the
    residual one from :data:`RESIDUAL`'s file."""
    options = {"allow_other_formation": True} if name.startswith("learned") else {}
    if name.startswith("residual") and RESIDUAL["path"] is not None:
        options["path"] = RESIDUAL["path"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OtherFormationWarning)
        if name == "learned":
            return baselines.make_learned_inner(env, **options)
        if name == "ppo_general":  # fed the v0 prefix, as the filter feeds it
            return baselines.make_ppo_general_inner(env)
        return make_policy(name, env, **options)


class Runner:
    """One policy over a batch of envs: its ``batch`` where it has one and accepts the observations
    (``why`` says why not otherwise), else one instance per env."""

    def __init__(self, name: str, env, num_envs: int, first_obs: np.ndarray) -> None:
        first = build(name, env)
        self.size = getattr(first, "obs_size", None) if not isinstance(first, SafetyFilter) else None
        self.agents = list(env.possible_agents)
        self.batch, self.many, self.why, self.first = None, None, "", None
        if hasattr(first, "batch"):
            try:  # the first call runs here: a refusal leaves the policy as it was
                self.first = first.batch(self._view(first_obs), np.ones(num_envs, dtype=bool))
                self.batch = first
            except (TypeError, ValueError) as err:  # the clear refusal of a batch it cannot take
                self.why = str(err).splitlines()[0]
                first = build(name, env)
        else:
            self.why = "no batch"
        if self.batch is None:
            self.many = [first] + [build(name, env) for _ in range(num_envs - 1)]
            for p in self.many:
                p.reset(0)
        self.filters = ([self.batch] if isinstance(self.batch, SafetyFilter) else
                        [p for p in self.many or [] if isinstance(p, SafetyFilter)])

    def _view(self, obs: np.ndarray) -> np.ndarray:
        return obs if self.size is None else obs[..., : self.size]

    def __call__(self, obs: np.ndarray, fresh: np.ndarray | None) -> np.ndarray:
        if self.first is not None:  # the batch's answer to the first observations, computed above
            out, self.first = self.first, None
            return out
        view = self._view(obs)
        if self.batch is not None:
            return self.batch.batch(view, fresh)
        out = np.empty(obs.shape[:2] + (2,), dtype=np.float32)
        for i, policy in enumerate(self.many):
            actions = policy({a: view[i, k] for k, a in enumerate(self.agents)})
            for k, a in enumerate(self.agents):
                out[i, k] = actions[a]
        return out

    def counters(self) -> dict:
        c = [f.counters for f in self.filters]
        if not c:
            return {}
        return {"steps": sum(x.steps for x in c), "acted": sum(x.acted for x in c),
                "infeasible": sum(x.infeasible for x in c), "min_gap": min(x.min_gap for x in c)}


def episodes(name: str, formation: str, num_envs: int, steps: int, shape: str = "parent") -> dict:
    """Run ``num_envs`` episodes of ``steps`` steps; per-episode contacts and errors (local ‖x̃‖ and
    global ‖x̃_g‖, the norm over the followers, m)."""
    kwargs = env_kwargs(formation, steps, shape)
    env = leader_follower_v1.parallel_env(**kwargs)
    venv = leader_follower_v1.vector_env(num_envs, **kwargs)
    obs, _ = venv.reset(seed=0)
    started = time.perf_counter()
    runner = Runner(name, env, num_envs, obs)
    fresh = np.ones(num_envs, dtype=bool)
    contacts = np.zeros(num_envs, dtype=np.int64)
    norms = np.empty((steps, num_envs))
    gnorms = np.empty((steps, num_envs))
    closest = np.full(num_envs, np.inf)
    final = None
    for t in range(steps):
        actions = runner(obs, fresh)
        fresh = None
        obs, _, _, _, infos = venv.step(actions)
        contacts += infos["collision"].sum(axis=1)
        norms[t] = np.sqrt((infos["local_error"] ** 2).sum(axis=1))  # ‖x̃‖ over the followers
        gnorms[t] = np.sqrt((infos["global_error"] ** 2).sum(axis=1))  # ‖x̃_g‖, the shape in the leader's frame
        closest = np.minimum(closest, infos["min_center_distance"].min(axis=1))
        final = infos["local_error"]
    elapsed = time.perf_counter() - started
    window = max(1, int(round(STEADY_WINDOW / env.unwrapped.spec.dt)))
    return {"contact_episodes": int((contacts > 0).sum()), "contacts": int(contacts.sum()),
            "mean": float(norms.mean()), "steady": float(norms[-window:].mean()),
            "gmean": float(gnorms.mean()), "gsteady": float(gnorms[-window:].mean()),
            "final": float(norms[-1].mean()), "gfinal": float(gnorms[-1].mean()),
            "stalled": int((final.max(axis=1) > STALL).sum()), "closest": float(closest.min()),
            "seconds": elapsed, "batched": runner.batch is not None, "why": runner.why, "episodes": num_envs,
            # per episode (env i seeded i: the first n episodes of a longer run are a shorter run's)
            "per_episode": {"mean": norms.mean(axis=0).tolist(), "steady": norms[-window:].mean(axis=0).tolist(),
                            "gmean": gnorms.mean(axis=0).tolist(), "final": norms[-1].tolist(),
                            "contacts": contacts.tolist()},
            **runner.counters()}


def contact_table(results: dict, formations: list[str], shapes: list[str]) -> list[str]:
    lines = [
        "| formation | goals | policy | episodes with contact | contacts (follower-steps) | closest centres (m) "
        "| mean error, local (m) | steady, local (m) | mean error, global (m) | steady, global (m) "
        "| final error, local (m) | cost vs unfiltered (mean, steady) | final error > 5 cm "
        "| filter acted | infeasible | smallest gap bound (m) | run |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for f in formations:
        for shape in shapes:
            for name in ROWS[shape]:
                r = results.get((f, shape, name))
                if r is None:
                    continue
                base = results.get((f, shape, name.replace("+filter", "")))
                cost = (f"{100 * (r['mean'] / base['mean'] - 1):+.1f} %, "
                        f"{100 * (r['steady'] / base['steady'] - 1):+.1f} %"
                        if name.endswith("+filter") and base else "—")
                acted = f"{100 * r['acted'] / r['steps']:.2f} %" if "acted" in r else "—"
                inf = str(r["infeasible"]) if "infeasible" in r else "—"
                gap = f"{r['min_gap']:.4f}" if "min_gap" in r else "—"
                why = "no batch" if r["why"] == "no batch" else "batch refused¹"
                how = "batch" if r["batched"] else f"per env ({why})"
                lines.append(
                    f"| {f} | {shape} | {name} | {r['contact_episodes']}/{r['episodes']} | {r['contacts']} "
                    f"| {r['closest']:.4f} | {r['mean']:.4f} | {r['steady']:.4f} | {r['gmean']:.4f} "
                    f"| {r['gsteady']:.4f} | {r['final']:.4f} | {cost} | {r['stalled']} | {acted} | {inf} | {gap} "
                    f"| {how}, {r['seconds']:.0f} s |")
    return lines


def _subset(r: dict, n: int, key: str) -> float:
    """The mean of ``key`` over the first ``n`` episodes of row ``r`` (env i seeded i)."""
    return float(np.mean(r["per_episode"][key][:n]))


def residual_verdict(results: dict, formations: list[str]) -> tuple[list[str], dict]:
    """Issue 17's targets per preset on the random-leader episodes (a moving leader), the residual
    against NF on the same episodes (the first n of NF's, n the residual's count)."""
    lines = ["| formation | episodes | NF mean / steady / final (m) | residual mean / steady / final (m) "
             "| residual vs NF: mean, steady, global mean | ≥ 30 % lower mean | not worse by > 5 % "
             "| contacts without / with the filter (episodes) |",
             "|---|---:|---:|---:|---:|---|---|---:|"]
    tally = {"cells": 0, "lower": 0, "not_worse": 0, "filtered_contacts": 0}
    for f in formations:
        nf, res, rf = (results.get((f, "parent", p)) for p in ("nf", "residual", "residual+filter"))
        if nf is None or res is None or "per_episode" not in nf or "per_episode" not in res:
            continue
        n = min(res["episodes"], nf["episodes"])
        a = {k: _subset(nf, n, k) for k in ("mean", "steady", "gmean", "final")}
        b = {k: _subset(res, n, k) for k in ("mean", "steady", "gmean", "final")}
        pct = {k: 100 * (b[k] / a[k] - 1) for k in a}
        lower, not_worse = pct["mean"] <= -30, max(pct["mean"], pct["steady"]) <= 5
        tally["cells"] += 1
        tally["lower"] += lower
        tally["not_worse"] += not_worse
        with_filter = f"{rf['contact_episodes']}/{rf['episodes']}" if rf else "not run"
        lower_text = "met" if lower else f"MISSED ({-pct['mean']:.0f} % lower)"
        tally["filtered_contacts"] += rf["contact_episodes"] if rf else 0
        lines.append(
            f"| {f} | {n} | {a['mean']:.4f} / {a['steady']:.4f} / {a['final']:.4f} | {b['mean']:.4f} / "
            f"{b['steady']:.4f} / {b['final']:.4f} | {pct['mean']:+.1f} %, {pct['steady']:+.1f} %, "
            f"{pct['gmean']:+.1f} % | {lower_text} "
            f"| {'met' if not_worse else 'MISSED'} | {res['contact_episodes']}/{res['episodes']} / {with_filter} |")
    return lines, tally


# --- the compare suite -------------------------------------------------------------------------------
def compare_cost(seeds: int | None, workers: int) -> tuple[list[str], dict]:
    report = run_compare(list(POLICIES), suite="default", out_dir=None, workers=workers, progress=False, plots=False,
                         seeds=seeds)
    return cost_table(report)


def cost_table(report) -> tuple[list[str], dict]:
    """Per formation of a ``run_compare`` report, each filtered policy's mean and steady error
    against the unfiltered one of the same run."""
    rows = {(r["policy"], r["formation"]): r for r in report.by_policy_formation}
    lines = ["| formation | policy | mean error (m) | filtered | cost | steady error (m) | filtered | cost "
             "| collisions (episodes) | filtered |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    worst = 0.0
    for f in report.suite.formations:
        for name in ("nf", "learned", "ppo_general", "nf+ff_est", "residual"):
            a, b = rows.get((name, f)), rows.get((name + "+filter", f))
            if a is None or b is None:
                lines.append(f"| {f} | {name} | not run | | | | | | | |")
                continue
            am, bm, ast, bst = (a["mean_error_mean"], b["mean_error_mean"], a["steady_error_mean"],
                                b["steady_error_mean"])
            cm, cs = 100 * (bm / am - 1), 100 * (bst / ast - 1)
            worst = max(worst, cm)
            lines.append(f"| {f} | {name} | {am:.4f} | {bm:.4f} | {cm:+.1f} % | {ast:.4f} | {bst:.4f} | {cs:+.1f} % "
                         f"| {a['n_collided']}/{a['n_episodes']} | {b['n_collided']}/{b['n_episodes']} |")
    return lines, {"worst_mean_cost": worst, "episodes": len(report.episodes), "settings": report.settings}


# --- time ----------------------------------------------------------------------------------------
def shape_of(env) -> str:
    """The goal mode of ``env`` (``"parent"`` or ``"leader"``)."""
    return str(env.unwrapped.spec.shape)


def crowd(obs: np.ndarray, shape: str) -> np.ndarray:
    """Put the nearest neighbour slot of every observation (last axis) 0.15 m ahead of the output
    point, occupied: inside the filter's barrier. The slots start after the leader-frame block in
    ``shape="leader"`` (``neighbour_start``), right after the v0 layout in ``shape="parent"``."""
    start = neighbour_start(shape)
    obs[..., start: start + 3] = (1.0, 0.15, 0.0)
    return obs


def time_per_follower(repeats: int) -> list[str]:
    """µs per follower: NF per-follower call with and without the filter; learned batch likewise."""
    env = leader_follower_v1.parallel_env(formation="wedge", leader="random", init="random", dynamics="kinematic")
    obs, _ = env.reset(seed=0)
    n = len(obs)
    rows = []
    clock = time.perf_counter
    for label, near in (("neighbours far (the filter returns the command)", False),
                        ("a neighbour inside the barrier (the QP solved)", True)):
        o = {a: x.copy() for a, x in obs.items()}
        if near:
            for x in o.values():  # the nearest slot 0.15 m ahead: every follower's command is filtered
                crowd(x, shape_of(env))
        bare, filt = make_policy("nf", env), make_policy("nf+filter", env)
        bare(o), filt(o)
        samples = {"bare": [], "filt": []}
        for _ in range(5):
            for key, p in (("bare", bare), ("filt", filt)):
                t0 = clock()
                for _ in range(repeats):
                    p(o)
                samples[key].append((clock() - t0) / repeats / n)
        b, f = min(samples["bare"]), min(samples["filt"])
        rows.append(f"| per-follower call, NF inside, {label} | {1e6 * b:.1f} | {1e6 * f:.1f} | {1e6 * (f - b):.1f} "
                    f"| {f / b:.2f} |")
    for label, scale in (("neighbours as visited", 1.0), ("every neighbour 0.15 m ahead", 0.0)):
        venv = leader_follower_v1.vector_env(1024, formation="wedge", leader="random", init="random")
        batch_obs, _ = venv.reset(seed=0)
        if scale == 0.0:
            crowd(batch_obs, shape_of(env))
        bare, filt = build("learned", env), build("learned+filter", env)
        inner = batch_obs[..., : bare.obs_size]
        samples = {"bare": [], "filt": []}
        for _ in range(5):
            t0 = clock()
            for _ in range(max(1, repeats // 50)):
                bare.batch(inner)
            samples["bare"].append((clock() - t0) / max(1, repeats // 50) / batch_obs[..., 0].size)
            t0 = clock()
            for _ in range(max(1, repeats // 50)):
                filt.batch(batch_obs)
            samples["filt"].append((clock() - t0) / max(1, repeats // 50) / batch_obs[..., 0].size)
        b, f = min(samples["bare"]), min(samples["filt"])
        rows.append(f"| batch of 1024 wedges, learned inside, {label} | {1e6 * b:.2f} | {1e6 * f:.2f} "
                    f"| {1e6 * (f - b):.2f} | {f / b:.2f} |")
    return ["| path | policy alone (µs/follower) | with the filter | filter's cost | ratio |",
            "|---|---:|---:|---:|---:|", *rows]


# --- deadlocks -----------------------------------------------------------------------------------
SWAP = FormationSpec([FollowerSpec((0,), (-1.0, 0.4)), FollowerSpec((0,), (-1.0, -0.4))], name="swap")


def deadlocks(trials: int, steps: int = 800) -> tuple[list[str], dict]:
    """Head-on swaps: followers 1 and 2 start on each other's goals, facing each other."""
    rng = np.random.default_rng(0)
    starts = []
    for trial in range(trials):  # the first exactly symmetric, the others perturbed
        dx, dy = rng.normal(scale=0.01, size=2) if trial else (0.0, 0.0)
        dth = rng.normal(scale=0.05, size=2) if trial else (0.0, 0.0)
        starts.append([(0.0, 0.0, 0.0), (-1.04 + dx, -0.4, math.pi / 2 + dth[0]),
                       (-1.04 - dx, 0.4 + dy, -math.pi / 2 + dth[1])])
    lines = ["| policy | stalled (error > 5 cm after 40 s) | exact head-on start stalled | contacts (episodes) "
             "| mean time to 1 cm (s) | mean steps the filter acted per follower | closest centres (m) |",
             "|---|---:|---|---:|---:|---:|---:|"]
    figures = {}
    for label, name, options in (("nf", "nf", {}), ("nf+filter, no tie-break (bias 0)", "nf+filter", {"bias": 0.0}),
                                 ("nf+filter (keep right, bias 0.25)", "nf+filter", {})):
        stalled, touched, times, acted, closest, exact = 0, 0, [], [], math.inf, None
        for poses in starts:
            env = leader_follower_v1.parallel_env(formation=SWAP, leader="stop", dynamics="kinematic",
                                                  max_cycles=steps, terminate_on_collision=False)
            policy = make_policy(name, env, **options)
            obs, infos = env.reset(seed=0, options={"poses": poses})
            policy.reset(0)
            errors, contact = [], False
            while env.agents:
                obs, _, _, _, infos = env.step(policy(obs, infos))
                errors.append(max(i["local_error"] for i in infos.values()))
                contact |= any(i["collision"] for i in infos.values())
                closest = min(closest, min(i["min_center_distance"] for i in infos.values()))
            errors = np.array(errors)
            stalled += errors[-1] > STALL
            exact = bool(errors[-1] > STALL) if exact is None else exact
            touched += contact
            within = np.flatnonzero(errors < 0.01)
            if within.size:
                times.append(within[0] * env.unwrapped.spec.dt)
            if isinstance(policy, SafetyFilter):
                acted.append(policy.counters.acted / 2)
        figures[label] = stalled
        lines.append(f"| {label} | {stalled}/{trials} | {'yes' if exact else 'no'} | {touched}/{trials} "
                     f"| {np.mean(times) if times else float('nan'):.2f} [{len(times)}/{trials}] "
                     f"| {np.mean(acted) if acted else float('nan'):.0f} | {closest:.3f} |")
    return lines, figures


def part_command(args, formations: list[str] | None) -> str:
    """The command that runs the episodes of this invocation."""
    return (f"python benchmarks/contacts.py --episodes {args.episodes} --steps {args.steps} --shape {args.shape}"
            + "".join(f" --formation {f}" for f in (formations or []))
            + "".join(f" --policy {p}" for p in (args.policy or []))
            + (f" --residual {args.residual}" if args.residual else ""))


def run_or_load(args, formations: list[str]) -> tuple[dict, list[str], list[str]]:
    """The contact results: run here (``--shape``), or read from ``--load`` files (the parts of a
    run split over processes by ``--save``); with the commands that made them."""
    shapes = ["parent", "leader"] if args.shape == "both" else [args.shape]
    if args.load:
        results, commands, found = {}, [], []
        for path in args.load:
            with open(path, encoding="utf-8") as fh:
                part = json.load(fh)
            commands.append(part["command"])
            for row in part["rows"]:
                results[(row["formation"], row["shape"], row["policy"])] = row["result"]
                found.append(row["shape"])
        return results, [s for s in ("parent", "leader") if s in found], commands
    results = {}
    for f in formations:
        for shape in shapes:
            for name in ROWS[shape]:
                if args.policy and name not in args.policy:
                    continue
                r = results[(f, shape, name)] = episodes(name, f, args.episodes, args.steps, shape)
                print(f"{f} {shape} {name}: {r['contact_episodes']} episodes with contact, mean {r['mean']:.4f} m, "
                      f"{'batch' if r['batched'] else 'per env'}, {r['seconds']:.0f} s", flush=True)
                if args.save:  # after every row: a run cut short keeps the rows it finished
                    save(args.save, part_command(args, args.formation), results)
    return results, shapes, [part_command(args, args.formation)]


def save(path: str, command: str, results: dict) -> None:
    rows = [{"formation": f, "shape": sh, "policy": n, "result": r} for (f, sh, n), r in results.items()]
    with open(path, "w", encoding="utf-8") as fh:
        json.dump({"command": command, "rows": rows}, fh)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000, help="random-start episodes per preset and policy")
    parser.add_argument("--steps", type=int, default=600, help="steps per episode (0.05 s each)")
    parser.add_argument("--formation", action="append", choices=PRESETS.names(), help="presets (default: all)")
    parser.add_argument("--shape", choices=("both", "parent", "leader"), default="both",
                        help="goals: 'parent' (the paper's, every policy), 'leader' (v1's default, NF and NF + "
                             "filter), or both (default)")
    parser.add_argument("--policy", action="append", choices=POLICIES,
                        help="only these rows (repeatable; default: every row of the shapes run)")
    parser.add_argument("--residual", metavar="NPZ",
                        help="the residual policy file of the residual rows (default: the shipped one, "
                             "baselines/trained/residual.npz)")
    parser.add_argument("--save", metavar="JSON", help="write the contact rows to this file (a part of a split run)")
    parser.add_argument("--load", metavar="JSON", action="append",
                        help="read the contact rows from this file instead of running them (repeatable)")
    parser.add_argument("--compare-seeds", type=int, default=None, help="seeds of the compare suite (default: its own)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of the compare suite")
    parser.add_argument("--trials", type=int, default=20, help="head-on swaps")
    parser.add_argument("--repeats", type=int, default=2000, help="calls per timing sample")
    parser.add_argument("--skip-compare", action="store_true",
                        help="leave out the compare suite (benchmarks/lfs_gains.py runs it with every policy)")
    parser.add_argument("--contacts-only", action="store_true", help="only the contact rows (with --save)")
    parser.add_argument("--quick", action="store_true", help="prints, writes nothing")
    args = parser.parse_args(argv)
    if args.residual is not None:
        try:
            found = file_format(args.residual)
        except PolicyFileError as err:
            parser.error(f"--residual: {err}")
        if found != RESIDUAL_FORMAT:
            parser.error(f"--residual: {args.residual} is a {found!r} file, not a residual policy "
                         f"({RESIDUAL_FORMAT!r})")
        RESIDUAL["path"] = args.residual
    _threads()
    formations = args.formation or list(PRESETS.names())
    results, shapes, commands = run_or_load(args, formations)
    contacts = contact_table(results, formations, shapes)
    refusals = sorted({r["why"] for r in results.values() if not r["batched"] and r["why"] != "no batch"})
    if refusals:  # the policies' own words, once
        contacts += ["", "¹ The policy's `batch` refused the observations, in its own words (`ValueError`): "
                     + "; ".join(f"“{w}”" for w in refusals) + "."]
    print("\n".join(contacts), flush=True)
    verdict, tally = residual_verdict(results, formations)
    print("\n".join(verdict), flush=True)
    if args.contacts_only:
        return 0
    timing = time_per_follower(args.repeats)
    print("\n".join(timing), flush=True)
    dead, _ = deadlocks(args.trials)
    print("\n".join(dead), flush=True)
    cost, summary = ((["(left out here: the suite with every policy, filtered and not, runs in "
                       "`benchmarks/lfs_gains.py`, whose section holds this table)"], {}) if args.skip_compare
                     else compare_cost(args.compare_seeds, args.workers))
    print("\n".join(cost), flush=True)
    filtered = [r for (f, shape, name), r in results.items() if name.endswith("+filter")]
    total = sum(r["contact_episodes"] for r in filtered)
    counts = sorted({r["episodes"] for r in results.values()})
    steps = args.steps if not args.load else None
    lines = [
        "", f"### Contacts: {' or '.join(map(str, counts))} random-start episodes per preset and row (its contact "
        "column), random leader, "
        f"{f'{steps} steps ({steps * 0.05:.0f} s)' if steps else 'steps as in the commands below'}, kinematic world, "
        f"`leader_follower_v1` with K = {NEIGHBOURS} neighbours", "", *contacts, "",
        f"Target: 0 contacts with the filter — {'met' if total == 0 else f'NOT met ({total} episodes)'}. "
        "Goals: `parent` is the paper's (each follower's offset in its parents' frame, v0's goals), where NF, the "
        "learned and the residual policy meet the same goals; `leader` is v1's default (each follower's slot in the "
        "leader's frame, relayed down the tree). Local error ‖x̃‖: the norm over the followers of each one's "
        "distance from its goal in the episode's goal mode; global ‖x̃_g‖: from its slot in the formation anchored "
        "at the leader's pose; mean over the episode, steady over its last 10 s, final at its last step (means over "
        "the episodes). 'run': `batch` where the policy's `batch` took the observations, else one instance per env "
        "and why (the policy's own refusal). "
        + (f"Rows ran {' or '.join(map(str, counts))} episodes (the count in their contact column): the episodes "
           "of a shorter row are the first of a longer one (env i seeded i). " if len(counts) > 1 else "")
        + "Contacts count follower-steps in contact (the episodes go on through a contact). The learned policy is "
        "the shipped triangle policy, run on the other presets with `allow_other_formation=True` (it was never "
        "trained there). `final error > 5 cm`: episodes whose worst follower ends more than 5 cm from its local goal "
        "(a random leader keeps every follower moving, so this counts lags and stalls alike). 'smallest gap bound': "
        "the filter's lower bound on the body gap, |r| − (D − margin), negative where a random start puts robots "
        "inside each other's distances D (or the leader is not told apart, §2 of docs/safety-filter.md); "
        "'infeasible': follower-steps given the least-violating command (no command within the limits meets "
        "every constraint); they are spread "
        "over the episodes, not only after the start.",
        "", "### Issue 17's targets on these episodes: the residual against NF (the paper's goals)", "",
        *verdict, "",
        f"Every episode here has a moving (random) leader. ≥ 30 % lower mean error than NF: {tally['lower']} of "
        f"{tally['cells']} presets; not worse than NF by more than 5 % (mean and steady): {tally['not_worse']} of "
        f"{tally['cells']}; episodes with contact under the filter: {tally['filtered_contacts']}. NF is taken on the "
        "same episodes as the residual (env i seeded i: the first n of its run). Final: ‖x̃‖ at the last step, "
        "mean over the episodes.",
        "", "### Mean-error cost on the `compare` suite (`formation-env compare`, default suite)", "", *cost, "",
        (f"Target: the filter costs under 5 % of the mean error — worst cell {summary['worst_mean_cost']:+.1f} %, "
         f"{'met' if summary['worst_mean_cost'] < 5 else 'NOT met'} ({summary['episodes']} episodes)."
         if summary else ""),
        "", "### The filter's time", "", *timing, "",
        "Per follower, the best of 5 samples. The per-follower call wraps the NF policy's dict call; the batch "
        "wraps the learned policy's `batch` on 1024 wedges (4096 followers).",
        "", f"### Deadlocks: head-on swaps ({args.trials} starts: one exactly symmetric, the others perturbed by "
        "σ = 1 cm and 0.05 rad)", "", *dead, "",
        "Two followers start on each other's goals 0.8 m apart, facing each other, the leader stopped 1 m away. "
        "From the exactly symmetric start, without the tie-break, they stop where their constraints meet and stay "
        "there for good (the QP's projection of a head-on command has no sideways part); a perturbed start slides "
        "off that balance by itself, slowly. With the tie-break each adds `bias·|ṗ_nom|` to the right of the "
        "neighbour it is blocked by, so both keep right and pass, from every start.",
    ]
    print("\n".join(lines))
    if not args.quick:
        rest = ((f" --compare-seeds {args.compare_seeds}" if args.compare_seeds else "")
                + f" --trials {args.trials}" + (" --skip-compare" if args.skip_compare else ""))
        if args.load:  # the parts, then this merge
            command = "\n".join([f"{c} --save part{i}.json --contacts-only" for i, c in enumerate(commands)]
                                 + ["python benchmarks/contacts.py" + "".join(f" --load part{i}.json"
                                                                               for i in range(len(commands))) + rest])
        else:
            command = commands[0] + rest
        section = section_head("contacts", "Safety filter: contacts, error cost, time and deadlocks",
                               machine_facts("numpy", "pymunk"))
        section += lines + ["", *section_foot("contacts", command), ""]
        write_section("contacts", "\n".join(section))
    return 0


if __name__ == "__main__":
    sys.exit(main())
