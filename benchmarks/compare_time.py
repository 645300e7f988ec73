"""Wall time of ``formation-env compare``: the episodes in one process against a pool of workers.

Runs :func:`formation_env.apps.compare.run_compare` twice in one process on the same
suite (default: the ``default`` suite the command runs, its six default
policies, 2 seeds, 60 s episodes), first with ``workers=1`` (serial), then with
``--workers`` processes (default: the cores), writing the tables (no plots) to a
scratch folder; checks that both runs give byte-identical episode tables, and
reports the two wall times (s) and their ratio, with the machine's load average
before the runs (other jobs on the machine slow both runs down).

Then, on the kinematic world, the suite's cells run batched through the vector env
(``run_compare(batched=True)``: ``nf`` and the learned policy, every cell's seeds in one
vector env, one policy call per step for all cells of a formation) against the same
comparison one episode at a time (``batched=False``), both in this one process, at each of
``--batch-seeds`` seeds per cell (default 2, the suite's, and 32) on the ``quick`` suite
(240-step episodes); every figure of the two is checked equal within 1e-9.

Last, the ``--kinematic-suite`` (default: the ``default`` suite, its default policies, 1200-step
episodes) with ``--dynamics kinematic`` in one process, one episode at a time
(``batched=False``), with ``--batch auto`` (``batched=None``: the groups of at least
``AUTO_MIN_ENVS`` episodes batched) and with ``--batch on`` (every batchable group), wall times
and ratios against the per-episode run, and the largest difference of any episode's figure;
then the same with the batchable policies only (``nf``, ``learned``: where the modes differ),
each mode ``--repeats`` times in turn, the fastest kept.
``--no-pool`` skips the serial-against-pool run (the longest part).

Run from the repository root::

    python benchmarks/compare_time.py                    # full suite, writes benchmarks/RESULTS.md
    python benchmarks/compare_time.py --quick            # the quick suite, prints only

The results go into this script's section of ``benchmarks/RESULTS.md``
(between the ``compare_time`` markers); other sections are kept.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import torch
from _common import RESULTS, machine_facts, section_foot, section_head, write_section

from formation_env.apps import compare


def timed_run(workers: int, out: Path, suite: str, seeds: int | None, max_cycles: int | None) -> tuple[float, bytes]:
    """Wall time (s) of one comparison with ``workers`` processes, and its episode table (bytes)."""
    started = time.perf_counter()
    compare.run_compare(suite=suite, seeds=seeds, max_cycles=max_cycles, out_dir=out, workers=workers,
                        progress=False, plots=False)
    elapsed = time.perf_counter() - started
    return elapsed, (out / "compare_episodes.csv").read_bytes()


BATCH_POLICIES = ["nf", "learned"]


def timed_batch(batched: bool, seeds: int) -> tuple[float, object]:
    """Wall time (s) of the kinematic ``quick`` comparison of :data:`BATCH_POLICIES` with ``seeds``
    seeds per cell, batched or not (one process, nothing written), and its report."""
    started = time.perf_counter()
    report = compare.run_compare(BATCH_POLICIES, suite="quick", seeds=seeds, dynamics="kinematic", out_dir=None,
                                 workers=1, progress=False, plots=False, batched=batched)
    return time.perf_counter() - started, report


def same_figures(a, b, tol: float = 1e-9) -> bool:
    """Every metric of every episode of two reports within ``tol`` (NaN equal to NaN)."""
    if [(e.policy, e.leader, e.start, e.seed) for e in a.episodes] != [(e.policy, e.leader, e.start, e.seed)
                                                                       for e in b.episodes]:
        return False
    for x, y in zip(a.episodes, b.episodes):
        for key, value in x.metrics.items():
            other = y.metrics[key]
            if not (value == other or (math.isnan(value) and math.isnan(other)) or abs(value - other) <= tol):
                return False
    return True


def largest_difference(a, b) -> tuple[float, int]:
    """The largest absolute difference of any metric of any episode of two reports of the same
    episodes (NaN equal to NaN; a NaN against a number counts as infinite), and how many of the
    figures differ by more than 1e-9."""
    keys = [(e.policy, e.formation, e.leader, e.start, e.seed) for e in a.episodes]
    if keys != [(e.policy, e.formation, e.leader, e.start, e.seed) for e in b.episodes]:
        return math.inf, -1
    worst, beyond = 0.0, 0
    for x, y in zip(a.episodes, b.episodes):
        for key, value in x.metrics.items():
            other = y.metrics[key]
            if value == other or (math.isnan(value) and math.isnan(other)):
                continue
            gap = abs(value - other) if math.isfinite(value - other) else math.inf
            worst = max(worst, gap)
            beyond += gap > 1e-9
    return worst, beyond


def timed_suite(suite: str, batched: bool | None, policies: list[str] | None) -> tuple[float, object]:
    """Wall time (s) of ``suite`` with ``policies`` (``None``: its default ones) on the kinematic
    world in one process (nothing written), batched as ``batched``, and its report."""
    started = time.perf_counter()
    report = compare.run_compare(policies, suite=suite, dynamics="kinematic", out_dir=None, workers=1,
                                 progress=False, plots=False, batched=batched)
    return time.perf_counter() - started, report


#: the runs of :func:`suite_rows`: label, ``batched``
MODES = (("per episode (`--batch off`)", False), ("`--batch auto` (default)", None), ("`--batch on`", True))


def suite_rows(suite: str, policies: list[str] | None, repeats: int) -> list[str]:
    """The per-episode, auto and batched runs of the kinematic ``suite``, side by side: the modes
    taken in turn ``repeats`` times (so a change of the machine's load hits each alike), the
    fastest wall time of each kept."""
    walls: dict[bool | None, list[float]] = {batched: [] for _, batched in MODES}
    reports: dict[bool | None, object] = {}
    for _ in range(repeats):
        for _, batched in MODES:
            wall, reports[batched] = timed_suite(suite, batched, policies)
            walls[batched].append(wall)
    a = reports[False]
    serial = min(walls[False])
    who = "its default policies" if policies is None else ", ".join(policies)
    lines = [f"Kinematic world, the `{suite}` suite with {who} ({len(a.episodes)} episodes), one process; "
             f"fastest of {repeats} runs of each mode, the modes in turn: one episode at a time, the groups "
             f"(policy × formation: every leader, start and seed) of at least {compare.AUTO_MIN_ENVS} episodes "
             "batched (auto), every batchable group batched (on):", "",
             "| run | wall times (s) | fastest (s) | speed-up vs per episode | largest figure difference | "
             "figures > 1e-9 apart |",
             "|---|---|---:|---:|---:|---:|"]
    for label, batched in MODES:
        worst, beyond = largest_difference(a, reports[batched])
        times = " ".join(f"{w:.1f}" for w in walls[batched])
        diff = ("–", "–") if batched is False else (f"{worst:.1e}", str(beyond))
        lines.append(f"| {label} | {times} | {min(walls[batched]):.1f} | {serial / min(walls[batched]):.2f}× | "
                     f"{diff[0]} | {diff[1]} |")
    return lines


def batch_rows(seed_counts: list[int]) -> tuple[list[str], bool]:
    """The batched-against-serial table of the kinematic suite, and whether every run agreed."""
    agreed = True
    lines = ["| seeds per cell | episodes | per episode (s) | batched (s) | speed-up | figures within 1e-9 |",
             "|---:|---:|---:|---:|---:|---|"]
    for seeds in seed_counts:
        serial, a = timed_batch(False, seeds)
        batched, b = timed_batch(True, seeds)
        same = same_figures(a, b)
        agreed &= same
        lines.append(f"| {seeds} | {len(a.episodes)} | {serial:.1f} | {batched:.1f} | {serial / batched:.2f}× | "
                     f"{'yes' if same else 'NO'} |")
    return lines, agreed


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default=None, choices=list(compare.SUITES), help="default: default (quick: quick)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per leader program and start (default: the suite's)")
    p.add_argument("--max-cycles", type=int, default=None, help="steps per episode (default: the suite's)")
    p.add_argument("--workers", type=int, default=compare.default_workers(),
                   help=f"processes of the parallel run (default: the cores, here {compare.default_workers()})")
    p.add_argument("--batch-seeds", type=int, nargs="+", default=None,
                   help="seeds per cell of the batched-vs-serial kinematic runs (default: 2 32; quick: 2)")
    p.add_argument("--kinematic-suite", default=None, choices=list(compare.SUITES),
                   help="suite of the kinematic per-episode / auto / batched runs (default: default; quick: quick)")
    p.add_argument("--repeats", type=int, default=2,
                   help="runs of each mode of the kinematic suite with the batchable policies only (default 2)")
    p.add_argument("--no-pool", action="store_true", help="skip the serial-against-pool run (the longest part)")
    p.add_argument("--quick", action="store_true", help="the quick suite, short episodes; does not write RESULTS.md")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name}")
    args = p.parse_args(argv)
    suite = args.suite or ("quick" if args.quick else "default")
    max_cycles = args.max_cycles if args.max_cycles is not None else (40 if args.quick else None)
    if args.workers < 2:
        p.error("--workers must be ≥ 2 (the parallel run is compared with the serial one)")
    torch.set_num_threads(1)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    command = " ".join(["python benchmarks/compare_time.py", *map(shlex.quote, argv)])
    identical = True
    lines = [f"Load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", ""]
    if args.no_pool:
        lines += ["The serial-against-pool run was skipped (`--no-pool`)."]
    else:
        with tempfile.TemporaryDirectory() as scratch:
            serial, serial_table = timed_run(1, Path(scratch) / "serial", suite, args.seeds, max_cycles)
            parallel, parallel_table = timed_run(args.workers, Path(scratch) / "parallel", suite, args.seeds,
                                                 max_cycles)
        identical = serial_table == parallel_table
        episodes = serial_table.count(b"\n") - 1
        rows = [
            ("serial (workers=1)", f"{serial:.1f}"),
            (f"parallel (workers={args.workers})", f"{parallel:.1f}"),
            ("speed-up serial / parallel", f"{serial / parallel:.2f}×"),
            ("episode tables identical", "yes" if identical else "NO"),
        ]
        lines += [
            f"suite {suite}, {episodes} episodes, tables only (no plots):",
            "",
            "| run | wall time (s) |",
            "|---|---:|",
            *[f"| {name} | {value} |" for name, value in rows],
        ]
    batch_seeds = args.batch_seeds or ([2] if args.quick else [2, 32])
    lines += ["", f"Kinematic world, `run_compare(batched=True)` against `batched=False` ({', '.join(BATCH_POLICIES)}, "
              "quick suite, 240-step episodes, one process):", ""]
    rows_batch, agreed = batch_rows(batch_seeds)
    lines += rows_batch
    kinematic = args.kinematic_suite or ("quick" if args.quick else "default")
    lines += ["", *suite_rows(kinematic, None, 1)]
    lines += ["", *suite_rows(kinematic, BATCH_POLICIES, args.repeats)]
    load_after = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    if math.isfinite(load[0]) and load[0] > 0.5:
        lines += ["", "The machine was busy (other jobs on its cores): every run is slowed; the ratios are of runs "
                      "made one after the other in the same conditions."]
    lines += ["", f"Load average after the runs: {load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f}"]
    cores = compare.default_workers()
    if math.isfinite(load[0]) and load[0] > 0.5 and not args.no_pool:
        lines += ["", f"Note: the machine was busy before the runs (load average {load[0]:.2f} on {cores} cores): "
                      "the pool gets only the share of the cores the other jobs leave, so its speed-up is below "
                      "what an idle machine gives."]
    print("\n".join(lines))
    if not (args.quick or args.no_write):
        section = "\n".join([
            *section_head("compare_time", "Comparison wall time (`benchmarks/compare_time.py`)",
                          machine_facts("numpy", "pymunk")),
            "",
            "Method: `run_compare` in one process per run, same suite and seeds, plots off (the pool run: "
            "serial then parallel, tables written to a scratch folder); wall time by `time.perf_counter`; "
            "torch one thread.",
            "",
            *lines,
            "",
            *section_foot("compare_time", command),
            "",
        ])
        write_section("compare_time", section)
        print(f"wrote {RESULTS}")
    return 0 if identical and agreed else 1


if __name__ == "__main__":
    sys.exit(main())
