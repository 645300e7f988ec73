"""Benchmark-sweep throughput: episodes per second of ``formation-env compare``'s episodes,
run locally (one process, the local process pool) and as Ray tasks on a local 2-CPU Ray.

The jobs are those ``formation_env.apps.compare.run_compare`` builds: every policy of
``--policy`` (default ``nf``, ``ll``, ``zero``) × every leader program × start ×
seed of the ``default`` suite, in the default pymunk env. Two workloads:

* ``60 s episodes``: the suite as it is (1200 steps of 0.05 s);
* ``5 s episodes``: the same jobs cut to 100 steps, where the cost of
  dispatching an episode weighs more.

Systems, each given the same job list and checked to return the same episodes:

* ``local, 1 process``: ``compare._run_all(jobs, workers=1)``, the episodes one
  after the other in this process;
* ``local pool, 2 processes``: ``compare._run_all(jobs, workers=2)``, what
  ``formation-env compare`` does (a fresh forkserver pool per call: its start-up
  is counted, as every ``compare`` run pays it);
* ``Ray, 2 CPUs, batched``: ``formation_env.apps.compare_ray.run_jobs(jobs)`` on a
  local ``ray.init(num_cpus=2)`` (default batching: about 4 tasks per CPU, at
  most 32 episodes per task);
* ``Ray, 2 CPUs, 1 episode per task``: the same with ``batch=1``, to show what
  the batching saves.

Ray is started once (its start-up time is reported apart, it is paid once per
session) and warmed up with one untimed run, so that its worker processes exist
and have imported the package. Each round runs every system once, in an order
rotated every round; the result is the median over rounds of episodes per
second (wall time of the whole call, ``time.perf_counter``).

Run from the repository root (needs the ``ray`` extra)::

    python benchmarks/ray_sweep.py            # full run, writes benchmarks/RESULTS.md
    python benchmarks/ray_sweep.py --quick    # smoke run, prints only

The results go into this script's section of ``benchmarks/RESULTS.md`` (between
the ``ray_sweep`` markers); other sections are kept.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
from _common import RESULTS, machine_facts, markers, section_head, write_section

from formation_env.apps import compare, compare_ray

END_MARK = markers("ray_sweep")[1]
RAY_CPUS = 2
POOL_WORKERS = 2


def make_jobs(policies: list[str], seeds: int, max_cycles: int) -> list[compare.Job]:
    """The jobs ``run_compare`` builds for ``policies`` on the default suite (no records kept)."""
    suite = compare.SUITES["default"]
    resolved, skipped = compare.resolve_policies(policies, suite, "pymunk")
    if skipped:
        raise SystemExit("; ".join(skipped.values()))
    return [
        compare.Job(label, spec, priv, lead, start, seed, max_cycles, "pymunk", False)
        for label, spec, priv in resolved
        for lead in suite.leaders
        for start in suite.starts
        for seed in range(seeds)
    ]


def same(a: list[compare.Episode], b: list[compare.Episode]) -> bool:
    """Every episode's identification, metrics and ``‖x̃‖`` series are equal (NaN equals NaN)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        rx, ry = x.row(), y.row()
        if rx.keys() != ry.keys():
            return False
        for key in rx:
            u, v = rx[key], ry[key]
            if not (u == v or (isinstance(u, float) and isinstance(v, float) and math.isnan(u) and math.isnan(v))):
                return False
        if not (np.array_equal(x.t, y.t) and np.array_equal(x.error, y.error)):
            return False
    return True


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", action="append", default=None, help="policies (repeatable; default nf, ll, zero)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per leader program and start (default 2; quick 1)")
    p.add_argument("--rounds", type=int, default=None, help="timed rounds per system (default 3; quick 1)")
    p.add_argument("--quick", action="store_true", help="smoke run: one seed, one round, short episodes; no write")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name}")
    args = p.parse_args(argv)
    policies = args.policy or ["nf", "ll", "zero"]
    seeds = args.seeds or (1 if args.quick else 2)
    rounds = args.rounds or (1 if args.quick else 3)
    if seeds < 1 or rounds < 1:
        p.error("--seeds and --rounds must be ≥ 1")
    ray = compare_ray.require_ray("benchmarks/ray_sweep.py")

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    workloads = {"5 s episodes": 100} if args.quick else {"60 s episodes": 1200, "5 s episodes": 100}
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=RAY_CPUS, include_dashboard=False, logging_level="warning",
             log_to_driver=False)
    ray_start = time.perf_counter() - t0
    try:
        info = compare_ray.cluster_info("local")
        systems: dict[str, Callable[[list], list]] = {
            "local, 1 process": lambda jobs: compare._run_all(jobs, 1, False),
            f"local pool, {POOL_WORKERS} processes": lambda jobs: compare._run_all(jobs, POOL_WORKERS, False),
            f"Ray, {RAY_CPUS} CPUs, batched": lambda jobs: compare_ray.run_jobs(jobs)[0],
            f"Ray, {RAY_CPUS} CPUs, 1 episode per task": lambda jobs: compare_ray.run_jobs(jobs, batch=1)[0],
        }
        rows, identical, batches = [], True, {}
        for workload, steps in workloads.items():
            jobs = make_jobs(policies, seeds, steps)
            batches[workload] = compare_ray.batch_size(len(jobs), info["cpus"])
            compare_ray.run_jobs(jobs[: 4 * RAY_CPUS], batch=1)  # warm-up: Ray's workers start and import
            rates: dict[str, list[float]] = {name: [] for name in systems}
            reference = None
            names = list(systems)
            for r in range(rounds):
                shift = r % len(names)
                for name in names[shift:] + names[:shift]:
                    t = time.perf_counter()
                    episodes = systems[name](jobs)
                    rates[name].append(len(jobs) / (time.perf_counter() - t))
                    if reference is None:
                        reference = episodes
                    elif r == 0:
                        identical &= same(reference, episodes)
            base = statistics.median(rates["local, 1 process"])
            for name in names:
                med = statistics.median(rates[name])
                rows.append((workload, len(jobs), name, med, min(rates[name]), max(rates[name]), med / base))
    finally:
        ray.shutdown()
    elapsed = time.perf_counter() - t_start
    load_end = os.getloadavg()

    lines = [f"{'workload':<14} {'episodes':>8}  {'system':<34} {'episodes/s':>10}  {'range':>15}  {'speed-up':>8}"]
    for workload, n, name, med, lo, hi, up in rows:
        lines.append(f"{workload:<14} {n:>8}  {name:<34} {med:>10.1f}  {lo:>6.1f} – {hi:<6.1f}  {up:>7.2f}×")
    notes = [
        f"same episodes from every system: {'yes' if identical else 'NO'}",
        f"Ray start-up (ray.init, {RAY_CPUS} CPUs, not in the rates): {ray_start:.1f} s; batch sizes: "
        + ", ".join(f"{w}: {b} episodes per task" for w, b in batches.items()),
        f"load average (1 min) at start {load_start[0]:.2f}, at end {load_end[0]:.2f}",
    ]
    if max(load_start[0], load_end[0]) > 0.5 * (os.cpu_count() or 1):
        notes.append("the machine was busy with other work during the run: the parallel systems shared its CPUs, "
                     "so their speed-ups are understated")
    text = "\n".join(lines + [""] + notes + [f"wall time {elapsed:.1f} s"])
    print(text)

    command = " ".join(["python benchmarks/ray_sweep.py", *map(shlex.quote, argv)])
    machine = machine_facts("ray", "pymunk", "numpy")
    md = [
        *section_head("ray_sweep", "Benchmark sweeps on Ray (`benchmarks/ray_sweep.py`)", machine),
        "",
        f"Jobs: the episodes `formation-env compare` runs for the policies {', '.join(policies)} on the `default` "
        f"suite (8 leader programs × 4 starts × {seeds} seed(s)), pymunk dynamics, as 60 s episodes (1200 steps) "
        "and cut to 5 s (100 steps). Systems: `compare._run_all(jobs, workers=1)` (one process), "
        f"`compare._run_all(jobs, workers={POOL_WORKERS})` (the local forkserver pool, a fresh one per call, its "
        f"start-up counted), and `formation_env.apps.compare_ray.run_jobs(jobs)` on a local `ray.init(num_cpus="
        f"{RAY_CPUS})`, batched (default) and one episode per task.",
        "",
        f"Method: {rounds} round(s), every system once per round in an order rotated each round; median (and "
        "range) over rounds of episodes per second, wall time of the whole call. Ray is started once and warmed "
        "up with an untimed run first; its start-up time is given apart. Speed-up: against one process.",
        "",
        "| workload | episodes | system | episodes/s | range | speed-up |",
        "|---|---:|---|---:|---:|---:|",
        *[f"| {w} | {n} | {name} | {med:.1f} | {lo:.1f} – {hi:.1f} | {up:.2f}× |"
          for w, n, name, med, lo, hi, up in rows],
        "",
        *[f"- {note}" for note in notes],
        "",
        "Reproduce (from the repository root, with the `ray` extra):",
        "",
        "```",
        command,
        "```",
        END_MARK,
    ]
    if not (args.quick or args.no_write):
        write_section("ray_sweep", "\n".join(md) + "\n")
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
