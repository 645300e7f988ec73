"""Env-steps per second of ``leader_follower_v0.vector_env`` against the single env and VMAS.

Every feature of the vector env is on: triangle formation (3 robots), ``random``
leader, ``init="random"``, pose and heading noise, latency 2, motor lag and dead band
(the 3pi defaults). The single kinematic env runs the same configuration. VMAS
(if installed) runs its ``navigation`` scenario with 3 agents on the CPU
(``torch.set_num_threads(1)``), continuous actions, at the same numbers of envs.

An env-step is one control step of one env (all its robots). Actions are built once,
so sampling is not timed; episodes end and reset inside the timed spans (the vector
env's autoreset, ``reset()`` for the single env, VMAS's ``reset_at`` for its done
envs). All systems are timed in one run, interleaved: each round times one block of
every system at every N, and the figure of a system is the median over rounds. Each
block is timed in wall time and in this process's CPU time; on a shared, loaded
machine the CPU-time ratios are the steadier ones.

The profile (``PROFILE_ENVS`` envs, every feature on) splits one vector step into its parts
two ways, both in this process's CPU time (``time.process_time``, which other processes'
preemption does not inflate) over ``PROFILE_STEPS`` steps: cProfile's cumulative time of each
part's function, and a timer around each call of each part's function with no profiler
running (its total over the steps' total); the rest is the step's own Python (infos,
autoreset bookkeeping), by difference. Autoreset counts the starts, leader resets and first
measurements of the envs that ended; their first frames are in the frame's parts.

Run from the repository root::

    python benchmarks/vector_throughput.py            # full run, writes benchmarks/RESULTS.md
    python benchmarks/vector_throughput.py --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shlex
import statistics
import sys
import time
import warnings
from collections.abc import Callable

import numpy as np
from _common import RESULTS, machine_facts, section_foot, section_head, version, write_section

from formation_env import leader_follower_v0, vector_env
from formation_env.leaders import BatchedLeader
from formation_env.worlds.batched import BatchedKinematicWorld

NAME = "vector_throughput"
SIZES = (1, 64, 1024, 4096)
CONFIG = {
    "formation": "triangle", "leader": "random", "init": "random", "dynamics": "kinematic",
    "pose_noise": 0.005, "heading_noise": 0.01, "latency": 2, "max_cycles": 1200,
}
ACTION = (0.05, 0.1)  # (v m/s, ω rad/s) of every follower
#: the targets at TARGET_ENVS envs: vector env-steps/s over the single env's and over VMAS's
TARGET_ENVS, TARGET_SINGLE, TARGET_VMAS = 1024, 20.0, 5.0
#: env-steps per timed block (at least 3 steps of the batch) ...
BLOCK = 20000
#: ... or as many as fit in this many seconds (s), whichever comes first
SPAN = 0.5
#: envs and steps of the profile
PROFILE_ENVS, PROFILE_STEPS = 1024, 300
#: the parts of a vector step: (label, owner, attribute) of the function that does each
PARTS = (
    ("actions: check and clip", vector_env.LeaderFollowerVectorEnv, "_parse"),
    ("leader programs", BatchedLeader, "__call__"),
    ("leader bounds check", vector_env.LeaderFollowerVectorEnv, "_check_leader"),
    ("drive model (saturation, dead band, lag)", vector_env, "drive_step_array"),
    ("world: exact arcs", BatchedKinematicWorld, "step"),
    ("measurement: noise (drawing the normals) and latency ring", vector_env.LeaderFollowerVectorEnv, "_measure_step"),
    ("frame geometry (env axis last: cos, sin, reference points)", vector_env.BatchFrame, "geometry"),
    ("observation", vector_env.BatchFrame, "observe"),
    ("goals: local and global (shared by the errors and the reward)", vector_env.BatchFrame, "goals"),
    ("chart error", vector_env.BatchFrame, "chart"),
    ("separations and contact", vector_env.BatchFrame, "nearest"),
    ("reward", vector_env.BatchFrame, "reward"),
    ("parent velocities (infos)", vector_env.BatchFrame, "parent_velocities"),
    ("arena check", vector_env.BatchFrame, "outside"),
    ("figures turned env-first (infos, rewards)", vector_env, "_env_first"),
    ("autoreset: starts, leader resets", vector_env.LeaderFollowerVectorEnv, "_reset_envs"),
    ("autoreset: first measurements (and the new noise blocks)", vector_env.LeaderFollowerVectorEnv, "_measure_reset"),
)


def _rates(env_steps: int, start: float, cpu: float) -> tuple[float, float]:
    """Env-steps per second of wall time and per second of this process's CPU time since
    ``start`` (``time.perf_counter``) and ``cpu`` (``time.process_time``)."""
    return env_steps / (time.perf_counter() - start), env_steps / (time.process_time() - cpu)


def vector_block(n_env: int) -> Callable[[], tuple[float, float]]:
    env = leader_follower_v0.vector_env(n_env, **CONFIG)
    env.reset(seed=0)
    actions = np.broadcast_to(np.array(ACTION, dtype=np.float32), env.action_space.shape).copy()
    steps = max(3, BLOCK // n_env)

    def block() -> tuple[float, float]:
        start, cpu, done = time.perf_counter(), time.process_time(), 0
        while done < steps and (done < 3 or time.perf_counter() - start < SPAN):
            env.step(actions)
            done += 1
        return _rates(done * n_env, start, cpu)

    return block


def single_block() -> Callable[[], tuple[float, float]]:
    env = leader_follower_v0.parallel_env(**CONFIG)
    env.reset(seed=0)
    actions = {a: np.array(ACTION, dtype=np.float32) for a in env.possible_agents}
    steps = BLOCK // 4

    def block() -> tuple[float, float]:
        start, cpu, done = time.perf_counter(), time.process_time(), 0
        while done < steps and time.perf_counter() - start < SPAN:
            env.step(actions)
            if not env.agents:
                env.reset()
            done += 1
        return _rates(done, start, cpu)

    return block


def vmas_block(n_env: int) -> Callable[[], tuple[float, float]] | None:
    try:
        import torch
        import vmas
    except ImportError:
        return None
    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = vmas.make_env("navigation", num_envs=n_env, device="cpu", continuous_actions=True, n_agents=3, seed=0)
    env.reset()
    actions = [torch.full((n_env, env.get_agent_action_size(a)), 0.1) for a in env.agents]
    steps = max(3, BLOCK // n_env)

    def block() -> tuple[float, float]:
        start, cpu, done = time.perf_counter(), time.process_time(), 0
        while done < steps and (done < 3 or time.perf_counter() - start < SPAN):
            _, _, dones, _ = env.step(actions)
            for i in torch.nonzero(dones).flatten().tolist():
                env.reset_at(i)
            done += 1
        return _rates(done * n_env, start, cpu)

    return block


def target_rows(wall: dict[str, float], cpu: dict[str, float]) -> list[str]:
    """The targets at :data:`TARGET_ENVS` envs against the wall-time and CPU-time ratios of this run."""
    rows = ["| target at 1024 envs | wall time | CPU time |", "|---|---:|---:|"]
    vec = f"vector {TARGET_ENVS}"
    pairs = [("single", TARGET_SINGLE, "the single kinematic env")]
    if f"vmas {TARGET_ENVS}" in wall:
        pairs.append((f"vmas {TARGET_ENVS}", TARGET_VMAS, "VMAS-CPU `navigation`"))
    for peer, target, what in pairs:
        cells = []
        for rates in (wall, cpu):
            ratio = rates[vec] / rates[peer]
            verdict = "met" if ratio >= target else f"missed by {1 - ratio / target:.0%}"
            cells.append(f"{ratio:.1f}× ({verdict})")
        rows.append(f"| ≥ {target:g}× {what} | {cells[0]} | {cells[1]} |")
    return rows


def _profiled_env() -> tuple[object, np.ndarray]:
    env = leader_follower_v0.vector_env(PROFILE_ENVS, **CONFIG)
    env.reset(seed=0)
    actions = np.broadcast_to(np.array(ACTION, dtype=np.float32), env.action_space.shape).copy()
    for _ in range(50):  # warm-up
        env.step(actions)
    return env, actions


def profile_parts() -> tuple[list[tuple[str, float, float, float]], float, float]:
    """Per part of a step: ``(label, cProfile share, timed share, timed µs per step)``, the step's
    CPU µs with the timers and with cProfile."""
    env, actions = _profiled_env()
    profiler = cProfile.Profile(time.process_time)
    start = time.process_time()
    profiler.enable()
    for _ in range(PROFILE_STEPS):
        env.step(actions)
    profiler.disable()
    profiled_step = (time.process_time() - start) / PROFILE_STEPS
    stats = pstats.Stats(profiler).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    cumulative = {}
    for label, owner, name in PARTS:
        code = getattr(getattr(owner, name), "__code__", None)
        key = (code.co_filename, code.co_firstlineno, code.co_name) if code else None
        cumulative[label] = stats[key][3] if key in stats else 0.0
    step_code = vector_env.LeaderFollowerVectorEnv.step.__code__
    total = stats[(step_code.co_filename, step_code.co_firstlineno, step_code.co_name)][3]

    env, actions = _profiled_env()  # timed: the CPU time of every call of every part
    clock = time.process_time
    calls: dict[str, list[float]] = {label: [] for label, _, _ in PARTS}
    originals = []
    for label, owner, name in PARTS:
        original = getattr(owner, name)
        originals.append((owner, name, original))

        def timed(*args, _f=original, _calls=calls[label], **kwargs):
            begin = clock()
            out = _f(*args, **kwargs)
            _calls.append(clock() - begin)
            return out

        setattr(owner, name, timed)
    try:
        begin = clock()
        for _ in range(PROFILE_STEPS):
            env.step(actions)
        step = (clock() - begin) / PROFILE_STEPS
    finally:
        for owner, name, original in originals:
            setattr(owner, name, original)
    rows = []
    for label, _, _ in PARTS:
        per_step = sum(calls[label]) / PROFILE_STEPS
        rows.append((label, cumulative[label] / total, per_step / step, per_step * 1e6))
    return rows, step * 1e6, profiled_step * 1e6


def profile_table(rows: list[tuple[str, float, float, float]], step_us: float, profiled_us: float) -> list[str]:
    lines = ["| part of a step | cProfile share | timed share | timed µs per step |", "|---|---:|---:|---:|"]
    for label, profiled, timed, us in sorted(rows, key=lambda r: -r[2]):
        lines.append(f"| {label} | {profiled:.1%} | {timed:.1%} | {us:.0f} |")
    rest_profiled = 1.0 - sum(r[1] for r in rows)
    rest_timed = 1.0 - sum(r[2] for r in rows)
    lines.append(f"| the step's own Python (infos, glue), by difference | {rest_profiled:.1%} | {rest_timed:.1%} "
                 f"| {rest_timed * step_us:.0f} |")
    lines.append(f"| whole step (CPU time; under cProfile {profiled_us:.0f} µs) | 100 % | 100 % | {step_us:.0f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=None, help="timed rounds (default 5; quick: 1)")
    p.add_argument("--quick", action="store_true", help="smoke run: one round, N ≤ 64, does not write RESULTS.md")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name}")
    p.add_argument("--no-profile", action="store_true", help="skip the profile of a step")
    args = p.parse_args(argv)
    rounds = args.rounds or (1 if args.quick else 5)
    sizes = tuple(n for n in SIZES if n <= 64) if args.quick else SIZES
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    systems: dict[str, Callable[[], tuple[float, float]]] = {"single": single_block()}
    for n in sizes:
        systems[f"vector {n}"] = vector_block(n)
        peer = vmas_block(n)
        if peer is not None:
            systems[f"vmas {n}"] = peer
    for block in systems.values():  # warm-up
        block()
    rates: dict[str, list[tuple[float, float]]] = {name: [] for name in systems}
    for _ in range(rounds):
        for name, block in systems.items():
            rates[name].append(block())
    wall = {name: statistics.median(r[0] for r in values) for name, values in rates.items()}
    cpu = {name: statistics.median(r[1] for r in values) for name, values in rates.items()}
    rows = ["| N | vector env-steps/s | VMAS env-steps/s | vector / single | vector / VMAS "
            "| CPU time: vector / single | CPU time: vector / VMAS |",
            "|---:|---:|---:|---:|---:|---:|---:|"]
    for n in sizes:
        vec, peer = wall[f"vector {n}"], wall.get(f"vmas {n}")
        vs_peer = f"{vec / peer:.1f}×" if peer else "—"
        cpu_peer = f"{cpu[f'vector {n}'] / cpu[f'vmas {n}']:.1f}×" if peer else "—"
        rows.append(
            f"| {n} | {vec:,.0f} | {f'{peer:,.0f}' if peer else '—'} | {vec / wall['single']:.1f}× | {vs_peer} "
            f"| {cpu[f'vector {n}'] / cpu['single']:.1f}× | {cpu_peer} |"
        )
    rows.append(f"| single env | {wall['single']:,.0f} | | 1.0× | | 1.0× | |")
    rows += ["", *target_rows(wall, cpu)] if f"vector {TARGET_ENVS}" in wall else []
    print("\n".join(rows))
    profile: list[str] = []
    if not args.no_profile:
        profile = profile_table(*profile_parts())
        print("\n".join(profile))
    if args.quick or args.no_write:
        return 0
    command = "python " + " ".join(shlex.quote(a) for a in ["benchmarks/vector_throughput.py", *sys.argv[1:]])
    md = section_head(NAME, "Vector env throughput", machine_facts("numpy", "torch", "vmas"))
    md += [
        "",
        f"Configuration: {CONFIG}, every follower commanding {ACTION}; motor lag and dead band of "
        "the 3pi defaults. VMAS: `navigation`, 3 agents, CPU, `torch.set_num_threads(1)`, "
        f"vmas {version('vmas')}. Median of {rounds} interleaved rounds of blocks of at most {BLOCK} env-steps "
        f"or {SPAN} s; resets inside the timed spans. Load average before: {load} (2 cores). "
        "Env-steps/s are per second of wall time; the CPU-time ratios divide env-steps per second of "
        "each system's own process CPU time (`time.process_time`), which a loaded machine's "
        "preemption does not inflate.",
        "",
        *rows,
        "",
        *(
            [f"Profile of one step at {PROFILE_ENVS} envs, the same configuration, {PROFILE_STEPS} steps "
             "(method: the module docstring of the script):", "", *profile, ""]
            if profile else []
        ),
        *section_foot(NAME, command),
    ]
    write_section(NAME, "\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
