"""Cost of one call of the navigation-function policy against one ``env.step``.

Times ``baselines.NavigationFunctionPolicy`` (``policy(obs) -> actions``) for
the default two followers of ``leader_follower_v0.parallel_env(formation=
"triangle", leader="circle")`` against one ``env.step`` of the same env
(pymunk, default ``physics_substeps=5``, and also ``physics_substeps=1``), plus
the same pair for the 5-robot ``wedge`` formation as an extra row.

Inputs are realistic and prebuilt: for every env, one episode is first driven
by the policy from ``reset(seed=0)`` and its first ``--samples`` observation
dicts and the actions the policy gave are recorded. The policy is then timed on
the recorded observations, in order (its per-follower state evolves as in the
episode; it is reset, untimed, when the recording wraps), and ``env.step`` is
timed replaying the recorded actions from ``reset(seed=0)`` (reset, untimed,
when the recording wraps or the episode ends). The machine may be noisy, so
everything is timed in one run, interleaved: after a warm-up, each round times
one short block of ``--calls`` calls of every system (the order rotates every
round); the reported time per call is the median over rounds.

Target (default env): one policy call < 0.5 × one env step.

The residual rows time ``ResidualPolicy.batch`` (the shipped ``baselines/trained/residual.npz``)
at 1024 envs of the triangle and the wedge, its navigation function through the batched twin,
against the same batch with one scalar controller per row (the residual's batch before it used
the twin), in the same run on the same recording.

Run from the repository root::

    python benchmarks/policy_speed.py            # full run, writes benchmarks/RESULTS.md
    python benchmarks/policy_speed.py --quick    # smoke run, prints only

The results go into this script's section of ``benchmarks/RESULTS.md``
(between the ``policy_speed`` markers); other sections are kept.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import shlex
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
from _common import RESULTS, machine_facts, section_foot, section_head, write_section

from baselines import SHIPPED_RESIDUAL, NavigationFunctionPolicy, ResidualPolicy
from formation_env import leader_follower_v0, leader_follower_v1

#: batch sizes of the batched policy's rows (envs of the kinematic vector env)
BATCH_ENVS = (1, 64, 1024, 4096)
#: batch size of the leader-mode row (``leader_follower_v1``, chart goals from the relayed leader frame)
LEADER_ENVS = 1024
#: batch size and formations of the residual policy's rows (the shipped residual file)
RESIDUAL_ENVS = 1024
RESIDUAL_FORMATIONS = ("triangle", "wedge")
TARGET_RATIO = 0.5  # policy call < 0.5 × env step (default env: triangle, substeps=5)
SEED = 0


# --- recording --------------------------------------------------------------------------


def make_env(formation: str, substeps: int, module=leader_follower_v0):
    return module.parallel_env(formation=formation, leader="circle", physics_substeps=substeps)


def record(env, policy, samples: int) -> tuple[list[dict], list[dict]]:
    """The first ``samples`` observation dicts of an episode driven by ``policy`` and the
    actions it gave (copies; restarts the episode if it ends early)."""
    observations, actions = [], []
    obs, _ = env.reset(seed=SEED)
    policy.reset(seed=SEED)
    while len(observations) < samples:
        act = policy(obs)
        observations.append({a: np.array(o, copy=True) for a, o in obs.items()})
        actions.append({a: np.array(u, copy=True) for a, u in act.items()})
        obs, *_ = env.step(act)
        if not env.agents:
            break
    return observations, actions


# --- the systems ------------------------------------------------------------------------


class System:
    """A thing to time: ``run(n)`` makes up to ``n`` calls and returns how many it made
    (fewer if its recording wrapped or the episode ended); ``reset()`` (untimed) is called
    whenever ``run`` stopped short."""

    def __init__(
        self, name: str, run: Callable[[int], int], reset: Callable[[], object], calls: int | None = None
    ) -> None:
        self.name = name
        self.run = run
        self.reset = reset
        self.calls = calls  # calls per timed block, if not the run's --calls
        self.samples: list[float] = []  # seconds per call, one per timed block

    def block(self, n: int) -> float:
        done, elapsed = 0, 0.0
        run, clock = self.run, time.perf_counter
        while done < n:
            t0 = clock()
            k = run(n - done)
            elapsed += clock() - t0
            done += k
            if done < n:
                self.reset()
        return elapsed / n


def policy_system(name: str, policy, observations: list[dict]) -> System:
    state = {"i": 0}

    def run(n: int) -> int:
        i = state["i"]
        k = min(n, len(observations) - i)
        call = policy
        for obs in observations[i:i + k]:
            call(obs)
        state["i"] = i + k
        return k

    def reset() -> None:
        if state["i"] >= len(observations):
            policy.reset(seed=SEED)
            state["i"] = 0

    policy.reset(seed=SEED)
    return System(name, run, reset)


def step_system(name: str, env, actions: list[dict]) -> System:
    state = {"i": 0}

    def run(n: int) -> int:
        i = state["i"]
        k = min(n, len(actions) - i)
        step = env.step
        for j, act in enumerate(actions[i:i + k]):
            step(act)
            if not env.agents:
                state["i"] = len(actions)
                return j + 1
        state["i"] = i + k
        return k

    def reset() -> None:
        if state["i"] >= len(actions):
            env.reset(seed=SEED)
            state["i"] = 0

    env.reset(seed=SEED)
    return System(name, run, reset)


def batch_recording(num_envs: int, samples: int, module=leader_follower_v0) -> list[np.ndarray]:
    """The first ``samples`` observation batches ``(num_envs, n_followers, m)`` of the kinematic
    vector env of ``module`` (triangle, leader circle, every env seeded ``SEED + i``; ``m = 16``
    for ``leader_follower_v0``, ``20 + 3 K`` for ``leader_follower_v1``) driven by the batched
    policy from ``reset(seed=SEED)``."""
    env = module.vector_env(num_envs, formation="triangle", leader="circle")
    policy = NavigationFunctionPolicy.for_env(env.single_env)
    obs, _ = env.reset(seed=SEED)
    recorded = []
    fresh = np.ones(num_envs, dtype=bool)
    for _ in range(samples):
        recorded.append(obs.copy())
        obs, _, _, _, infos = env.step(policy.batch(obs, fresh=fresh))
        fresh = infos.get("_final_obs", np.zeros(num_envs, dtype=bool))
    return recorded


def batch_system(name: str, policy, batches: list[np.ndarray], calls: int) -> System:
    """``policy.batch`` on the recorded batches in order (its state carried; restarted at the wrap)."""
    state = {"i": 0}

    def run(n: int) -> int:
        i = state["i"]
        k = min(n, len(batches) - i)
        for obs in batches[i:i + k]:
            policy.batch(obs)
        state["i"] = i + k
        return k

    def reset() -> None:
        if state["i"] >= len(batches):
            policy.reset_batch()
            state["i"] = 0

    policy.reset_batch()
    return System(name, run, reset, calls)


class ScalarLoopResidual:
    """``ResidualPolicy.batch`` with the navigation function evaluated by one scalar controller per
    row (``ResidualCore(scalar=True)``, the dict call's law): the residual's batch as it was before it
    used the batched twin, timed beside it."""

    def __init__(self, policy: ResidualPolicy, num_envs: int) -> None:
        self.policy, self.num_envs = policy, num_envs

    def reset_batch(self) -> None:
        p = self.policy
        p._batch_core, p._batch_shape = p._core(self.num_envs, scalar=True), (self.num_envs, len(p.agents))

    def batch(self, obs: np.ndarray, fresh: np.ndarray | None = None) -> np.ndarray:
        return self.policy.batch(obs, fresh)


def residual_recording(formation: str, num_envs: int, samples: int) -> tuple[list[np.ndarray], object]:
    """The first ``samples`` observation batches of the kinematic ``leader_follower_v0.vector_env``
    (``formation``, leader circle, env ``i`` seeded ``SEED + i``) driven by the residual policy's
    batch from ``reset(seed=SEED)``, and that env's single twin."""
    env = leader_follower_v0.vector_env(num_envs, formation=formation, leader="circle")
    policy = ResidualPolicy.for_env(env.single_env, SHIPPED_RESIDUAL)
    obs, _ = env.reset(seed=SEED)
    recorded, fresh = [], np.ones(num_envs, dtype=bool)
    for _ in range(samples):
        recorded.append(obs.copy())
        obs, _, _, _, infos = env.step(policy.batch(obs, fresh=fresh))
        fresh = infos.get("_final_obs", np.zeros(num_envs, dtype=bool))
    return recorded, env.single_env


def residual_systems(calls: int, samples: int, notes: list[str]) -> list[tuple[str, System, System, int]]:
    """Per formation of :data:`RESIDUAL_FORMATIONS`: the residual batch (batched NF) and the same
    with the scalar-loop NF on the same recording, and the followers per env; the largest difference
    of their actions on the recording goes into ``notes``."""
    if not SHIPPED_RESIDUAL.is_file():
        notes.append(f"note: no residual policy at {SHIPPED_RESIDUAL}: its rows are left out")
        return []
    out = []
    n = RESIDUAL_ENVS
    block = max(2, -(-calls * 2 // (5 * n)))
    for formation in RESIDUAL_FORMATIONS:
        batches, single = residual_recording(formation, n, min(samples, max(4, 2 * block)))
        batched = ResidualPolicy.for_env(single, SHIPPED_RESIDUAL)
        loop = ScalarLoopResidual(ResidualPolicy.for_env(single, SHIPPED_RESIDUAL), n)
        batched.reset_batch(), loop.reset_batch()
        gap = max(float(np.abs(batched.batch(o) - loop.batch(o)).max()) for o in batches)
        notes.append(f"note: residual {formation}, {n} envs: batched and scalar-loop NF differ by at most "
                     f"{gap:.1e} (m/s, rad/s) over the recording")
        n_fol = batches[0].shape[1]
        out.append((formation,
                    batch_system(f"residual.batch, {formation}, {n} envs (batched NF)", batched, batches, block),
                    batch_system(f"residual.batch, {formation}, {n} envs, scalar-loop NF (before)", loop, batches,
                                 block), n_fol))
    return out


# --- measurement ------------------------------------------------------------------------


def measure(systems: list[System], rounds: int, calls: int, warmup: int) -> None:
    for s in systems:
        s.block(min(warmup, s.calls) if s.calls else warmup)
    for r in range(rounds):
        shift = r % len(systems)
        for s in systems[shift:] + systems[:shift]:
            gc.collect()
            s.samples.append(s.block(s.calls or calls))


def med_us(s: System) -> float:
    return statistics.median(s.samples) * 1e6


def iqr_us(s: System) -> tuple[float, float]:
    if len(s.samples) < 2:
        return s.samples[0] * 1e6, s.samples[0] * 1e6
    q = statistics.quantiles(s.samples, n=4)
    return q[0] * 1e6, q[2] * 1e6






def check_replay(policy, observations: list[dict], actions: list[dict]) -> bool:
    """The policy, reset and fed the recorded observations, gives the recorded actions."""
    policy.reset(seed=SEED)
    ok = all(
        all(np.array_equal(policy(obs)[a], act[a]) for a in act) for obs, act in zip(observations, actions)
    )
    policy.reset(seed=SEED)
    return ok


# --- report -----------------------------------------------------------------------------


def build_report(args, rows, ratios, notes, elapsed, command) -> tuple[str, str]:
    """Returns (text for the terminal, markdown section)."""
    method = (
        f"{args.rounds} rounds × {args.calls} calls per system, round-robin (order rotated each "
        f"round), {args.warmup} warm-up calls each, gc.collect() before every block; median over "
        f"rounds of the time per call (time.perf_counter). Policy inputs: the first {args.samples} "
        "observation dicts of a policy-driven episode from reset(seed=0), fed in order; env "
        "inputs: the actions the policy gave in that episode, replayed from reset(seed=0). "
        "Resets are not timed."
    )

    name_w = max(len(r[0]) for r in rows)
    out = [f"{'system':<{name_w}}  {'µs/call':>9}  {'IQR µs/call':>17}"]
    for name, us, lo, hi in rows:
        out.append(f"{name:<{name_w}}  {us:>9.2f}  {lo:>7.2f} – {hi:<7.2f}")
    out.append("")
    desc_w = max(len(r[0]) for r in ratios)
    for desc, value, target, ok in ratios:
        out.append(f"{desc:<{desc_w}}  {value:>7}  target {target:<8}  {ok}")
    out += ["", *notes, *([""] if notes else []), method, f"wall time {elapsed:.1f} s"]
    text = "\n".join(out)

    machine = machine_facts("numpy", "pymunk")
    md = section_head("policy_speed", "Policy speed (`benchmarks/policy_speed.py`)", machine)
    md += [
        "",
        "Systems: one call of `baselines.NavigationFunctionPolicy.for_env(env)` (`policy(obs) -> "
        "actions`, every follower) against one `env.step(actions)` of `leader_follower_v0.parallel_env("
        "formation=…, leader=\"circle\", physics_substeps=…)` (pymunk dynamics, other arguments "
        "default). Target, on the default env (triangle, 2 followers, 5 substeps): one policy call "
        f"< {TARGET_RATIO:g} × one env step. Beside them, `NavigationFunctionPolicy.batch(obs)` on "
        "`(num_envs, 2, 16)` observation batches of the kinematic `leader_follower_v0.vector_env(num_envs, "
        "formation=\"triangle\", leader=\"circle\")` driven by the batch itself (recorded first, fed in "
        "order, its switching state carried), in µs per follower row, against the dict call's µs per "
        "follower; its timed blocks hold about 400 follower rows (at least 2 calls). The leader-mode "
        f"rows: the same on `leader_follower_v1` (`shape=\"leader\"`, `(num_envs, 2, 29)` observations "
        "with the relayed leader frame and 3 neighbour slots; the chart goals and their constants "
        f"rebuilt from the observations at every call) at {LEADER_ENVS} envs, against the parent "
        "mode's batch at the same size and the dict call on a `leader_follower_v1.parallel_env` "
        "triangle (pymunk, 5 substeps) in the same run. The residual rows: `ResidualPolicy.batch` of "
        "the shipped residual file (`baselines/trained/residual.npz`) on the same kind of recording "
        f"(driven by itself) of the triangle and the wedge at {RESIDUAL_ENVS} envs, with the navigation "
        "function through the batched twin grouped by the kind of follower (`baselines.residual.GroupedNF`) "
        "against the same batch with one scalar controller per row (`ResidualCore(scalar=True)`, the "
        "residual's batch before it used the twin), in µs per follower row.",
        "",
        f"Method: {method}",
        "",
        "| system | µs/call | IQR µs/call |",
        "|---|---:|---:|",
    ]
    md += [f"| {name} | {us:.2f} | {lo:.2f} – {hi:.2f} |" for name, us, lo, hi in rows]
    md += ["", "| ratio | value | target | result |", "|---|---:|---:|---|"]
    md += [f"| {d} | {v} | {t} | {ok} |" for d, v, t, ok in ratios]
    if notes:
        md += ["", *notes]
    md += ["", *section_foot("policy_speed", command)]
    return text, "\n".join(md) + "\n"




# --- main -------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rounds", type=int, default=None, help="timed rounds per system (default 20; quick: 3)")
    p.add_argument("--calls", type=int, default=None, help="calls per timed block (default 500; quick: 100)")
    p.add_argument("--warmup", type=int, default=None, help="warm-up calls per system (default 500; quick: 50)")
    p.add_argument("--samples", type=int, default=None,
                   help="recorded observations / actions per env (default 400; quick: 100)")
    p.add_argument("--quick", action="store_true", help="smoke run: few short rounds, does not write RESULTS.md")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name}")
    args = p.parse_args(argv)
    if args.rounds is None:
        args.rounds = 3 if args.quick else 20
    if args.calls is None:
        args.calls = 100 if args.quick else 500
    if args.warmup is None:
        args.warmup = 50 if args.quick else 500
    if args.samples is None:
        args.samples = 100 if args.quick else 400
    if args.rounds < 1 or args.calls < 1 or args.warmup < 0 or args.samples < 1:
        p.error("--rounds, --calls and --samples must be ≥ 1, --warmup ≥ 0")

    t0 = time.perf_counter()
    configs = {  # key: (formation, substeps)
        "tri5": ("triangle", 5),
        "tri1": ("triangle", 1),
        "wedge5": ("wedge", 5),
        "tri5_leader": ("triangle", 5),
    }
    envs, policies, recordings, notes = {}, {}, {}, []
    for key, (formation, substeps) in configs.items():
        env = make_env(formation, substeps, leader_follower_v1 if key.endswith("_leader") else leader_follower_v0)
        policy = NavigationFunctionPolicy.for_env(env)
        obs, act = record(env, policy, args.samples)
        if len(obs) < args.samples:
            notes.append(f"note: the {formation} episode (substeps={substeps}) ended after {len(obs)} steps")
        if not check_replay(policy, obs, act):
            notes.append(f"note: the policy did not reproduce its {formation} actions on replay")
        envs[key], policies[key], recordings[key] = env, policy, (obs, act)
    n_tri = len(envs["tri5"].possible_agents)
    n_wedge = len(envs["wedge5"].possible_agents)

    keys = {
        "pol_tri": policy_system(f"policy call, triangle ({n_tri} followers)", policies["tri5"],
                                 recordings["tri5"][0]),
        "step_tri5": step_system("env.step, triangle, substeps=5 (default)", envs["tri5"], recordings["tri5"][1]),
        "step_tri1": step_system("env.step, triangle, substeps=1", envs["tri1"], recordings["tri1"][1]),
        "pol_wedge": policy_system(f"policy call, wedge ({n_wedge} followers)", policies["wedge5"],
                                   recordings["wedge5"][0]),
        "step_wedge5": step_system("env.step, wedge, substeps=5", envs["wedge5"], recordings["wedge5"][1]),
        "pol_tri_leader": policy_system(f"policy call, triangle, leader mode ({n_tri} followers)",
                                        policies["tri5_leader"], recordings["tri5_leader"][0]),
    }
    batched = {}
    for n_env in BATCH_ENVS:  # about 400 follower rows per timed block (--calls 500), at least 2 calls
        block = max(2, -(-args.calls * 2 // (5 * n_env)))
        samples = min(args.samples, max(4, 2 * block))
        batched[n_env] = batch_system(f"policy.batch, triangle, {n_env} envs", NavigationFunctionPolicy.for_env(
            envs["tri5"]), batch_recording(n_env, samples), block)
    block = max(2, -(-args.calls * 2 // (5 * LEADER_ENVS)))
    leader_batch = batch_system(
        f"policy.batch, triangle, leader mode (v1), {LEADER_ENVS} envs",
        NavigationFunctionPolicy.for_env(envs["tri5_leader"]),
        batch_recording(LEADER_ENVS, min(args.samples, max(4, 2 * block)), leader_follower_v1), block,
    )
    residual = residual_systems(args.calls, args.samples, notes)
    systems = (list(keys.values()) + list(batched.values()) + [leader_batch]
               + [s for _, fast, slow, _ in residual for s in (fast, slow)])
    measure(systems, args.rounds, args.calls, args.warmup)
    elapsed = time.perf_counter() - t0

    rows = []
    for s in systems:
        lo, hi = iqr_us(s)
        rows.append((s.name, med_us(s), lo, hi))
    pol_tri, pol_wedge = med_us(keys["pol_tri"]), med_us(keys["pol_wedge"])
    r5 = pol_tri / med_us(keys["step_tri5"])
    r1 = pol_tri / med_us(keys["step_tri1"])
    rw = pol_wedge / med_us(keys["step_wedge5"])
    ratios = [
        ("policy / env.step, triangle, substeps=5 (default)", f"{r5:.2f}×", f"< {TARGET_RATIO:g}×",
         "PASS" if r5 < TARGET_RATIO else "FAIL"),
        ("policy / env.step, triangle, substeps=1", f"{r1:.2f}×", "—", "—"),
        ("policy / env.step, wedge, substeps=5", f"{rw:.2f}×", "—", "—"),
        ("policy µs per follower, triangle", f"{pol_tri / n_tri:.1f}", "—", "—"),
        ("policy µs per follower, wedge", f"{pol_wedge / n_wedge:.1f}", "—", "—"),
    ]
    scalar = pol_tri / n_tri
    for n_env, system in batched.items():
        per = med_us(system) / (n_env * n_tri)
        ratios.append((f"policy.batch µs per follower, triangle, {n_env} envs (scalar {scalar:.1f})",
                       f"{per:.2f}", "—", f"{scalar / per:.1f}× faster" if per < scalar else
                       f"{per / scalar:.1f}× slower"))
    leader_scalar = med_us(keys["pol_tri_leader"]) / n_tri
    leader_per = med_us(leader_batch) / (LEADER_ENVS * n_tri)
    parent_per = med_us(batched[LEADER_ENVS]) / (LEADER_ENVS * n_tri) if LEADER_ENVS in batched else math.nan
    ratios += [
        ("policy µs per follower, triangle, leader mode", f"{leader_scalar:.1f}", "—", "—"),
        (f"policy.batch µs per follower, triangle, leader mode, {LEADER_ENVS} envs (parent mode "
         f"{parent_per:.2f}, scalar leader mode {leader_scalar:.1f})", f"{leader_per:.2f}", "—",
         f"{leader_per / parent_per:.2f}× the parent mode's batch, {leader_scalar / leader_per:.1f}× faster "
         "than the scalar leader mode"),
    ]
    for formation, fast, slow, n_fol in residual:
        per_fast = med_us(fast) / (RESIDUAL_ENVS * n_fol)
        per_slow = med_us(slow) / (RESIDUAL_ENVS * n_fol)
        ratios.append((f"residual.batch µs per follower, {formation}, {RESIDUAL_ENVS} envs (scalar-loop NF "
                       f"{per_slow:.2f}, NF batch alone {parent_per:.2f} on the triangle)", f"{per_fast:.2f}", "—",
                       f"{per_slow / per_fast:.1f}× faster than the scalar-loop NF"))
    notes.append(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")

    command = " ".join(["python benchmarks/policy_speed.py", *map(shlex.quote, argv)])
    text, section = build_report(args, rows, ratios, notes, elapsed, command)
    print(text)
    if not (args.quick or args.no_write):
        write_section("policy_speed", section)
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
