"""The LFS gain estimate γ̂ per leader program: NF, the shipped learned policies (the triangle's and the
plain formation-general one), NF with the estimated feedforward and the residual, each with and
without the safety filter, on the ``compare`` suite.

γ̂ = sup_{t ≥ T_s} ‖x̃(t)‖ / sup_t ‖u0(t)‖ (s; ``formation_env.metrics.lfs_gain``, the figure the
``compare`` suite reports as ``gamma_hat``): the estimated asymptotic gain of the leader-to-formation
stability inequality ‖x̃(t)‖ ≤ β(‖x̃(0)‖, t) + γ sup ‖u0‖, from the leader's input u0 (its
velocities) to the formation error. One ``run_compare`` call (the default suite in its own world,
pymunk; the learned policy only on the triangle, the formation its file records) gives, per
formation and moving leader program, the median γ̂ over the cell's episodes (its starts and seeds)
and its range; a table, a bar plot (``benchmarks/lfs_gains.png``), the per-cell mean, steady and
global errors of the residual against NF (issue 17's targets on this suite), and the filter's
mean-error cost (the table ``benchmarks/contacts.py`` prints from the same suite).

Run from the repository root::

    python benchmarks/lfs_gains.py                 # writes its section of RESULTS.md and the plot
    python benchmarks/lfs_gains.py --seeds 1 --quick   # smaller, prints only
"""

from __future__ import annotations

import os

# one BLAS thread, as in training (a multi-threaded OpenBLAS on a shared machine slows the small matmuls)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from _common import machine_facts, section_foot, section_head, write_section  # noqa: E402
from contacts import POLICIES, cost_table  # noqa: E402
from residual_cells import ratio, target_text, verdict  # noqa: E402

from formation_env.apps.compare import run_compare  # noqa: E402

PLOT = Path(__file__).resolve().parent / "lfs_gains.png"
#: s: the plot's lowest γ̂ (log scale); a smaller median is drawn at it
FLOOR = 1e-3
#: bar colours: one hue per policy, the filtered one lighter
COLOURS = {"nf": "#1f77b4", "nf+filter": "#9ecae1", "learned": "#d62728", "learned+filter": "#fc9272",
           "ppo_general": "#ff7f0e", "ppo_general+filter": "#fdd0a2",
           "nf+ff_est": "#9467bd", "nf+ff_est+filter": "#c5b0d5",
           "residual": "#2ca02c", "residual+filter": "#a1d99b"}


def _threads() -> None:
    try:
        import torch  # optional: only to pin its threads when it is installed

        torch.set_num_threads(1)
    except ImportError:
        pass


def cells(report) -> dict[tuple[str, str, str], dict]:
    """The aggregates by (policy, formation, leader) of a ``run_compare`` report."""
    return {(r["policy"], r["formation"], r["leader"]): r for r in report.by_policy_leader}


def moving_programs(report, formation: str) -> list[str]:
    """The moving leader programs of ``formation``'s grid, in the suite's order (γ̂ is undefined
    with the leader stopped: sup ‖u0‖ = 0)."""
    return [lead for lead in report.suite.grid(formation).leaders if lead != "stop"]


def _g(row: dict | None) -> str:
    if row is None or not row["gamma_hat_n"]:
        return "–"
    return f"{row['gamma_hat_median']:.3f} [{row['gamma_hat_min']:.3f}–{row['gamma_hat_max']:.3f}]"


def gamma_table(report) -> list[str]:
    """Median γ̂ [min–max] (s) per formation × moving leader program (rows) and policy (columns)."""
    c = cells(report)
    lines = ["| formation | leader | " + " | ".join(POLICIES) + " | residual / NF |",
             "|---|---|" + "---:|" * (len(POLICIES) + 1)]
    for f in report.suite.formations:
        for lead in moving_programs(report, f):
            nf, res = c.get(("nf", f, lead)), c.get(("residual", f, lead))
            ratio = (f"{res['gamma_hat_median'] / nf['gamma_hat_median']:.2f}"
                     if nf and res and nf["gamma_hat_n"] and res["gamma_hat_n"] else "–")
            lines.append(f"| {f} | {lead} | " + " | ".join(_g(c.get((p, f, lead))) for p in POLICIES)
                         + f" | {ratio} |")
    return lines


def _pct(a: float, b: float) -> float:
    """100 (a / b − 1) by the verdict's own ratio (0 where both are at rest)."""
    return 100.0 * (ratio(a, b) - 1.0)


def verdict_table(report) -> tuple[list[str], dict]:
    """Residual (and residual + filter) against NF per formation × leader program (mean over the
    cell's episodes): issue 17's targets on this suite."""
    c = cells(report)
    lines = ["| formation | leader | episodes | NF mean / steady / global (m) | residual mean / steady / global (m) "
             "| residual vs NF (mean, steady) | residual+filter vs NF (mean, steady) | target |",
             "|---|---|---:|---:|---:|---:|---:|---|"]
    tally = {"moving": 0, "moving_met": 0, "worse": 0, "cells": 0}
    for f in report.suite.formations:
        for lead in report.suite.grid(f).leaders:
            nf, res, rf = (c.get((p, f, lead)) for p in ("nf", "residual", "residual+filter"))
            if nf is None or res is None:
                continue
            m, s = _pct(res["mean_error_mean"], nf["mean_error_mean"]), _pct(res["steady_error_mean"],
                                                                              nf["steady_error_mean"])
            fm = _pct(rf["mean_error_mean"], nf["mean_error_mean"]) if rf else math.nan
            fs = _pct(rf["steady_error_mean"], nf["steady_error_mean"]) if rf else math.nan
            tally["cells"] += 1
            v = verdict(lead, (res["mean_error_mean"], res["steady_error_mean"]),
                        (nf["mean_error_mean"], nf["steady_error_mean"]))
            tally["worse"] += v["worse"]
            if v["moving"]:
                tally["moving"] += 1
                tally["moving_met"] += v["met"]
            target = target_text(v)
            lines.append(
                f"| {f} | {lead} | {nf['n_episodes']} | {nf['mean_error_mean']:.4f} / {nf['steady_error_mean']:.4f} "
                f"/ {nf['global_mean_error_mean']:.4f} | {res['mean_error_mean']:.4f} / "
                f"{res['steady_error_mean']:.4f} / {res['global_mean_error_mean']:.4f} | {m:+.1f} %, {s:+.1f} % "
                f"| {fm:+.1f} %, {fs:+.1f} % | {target} |")
    return lines, tally


def plot(rows: list[dict], programs: dict[str, list[str]], path: Path) -> Path:
    """Grouped bars of the median γ̂ (range as whiskers) per leader program: the main formation on
    the top row, the other presets below. ``rows``: the aggregates by policy × formation × leader;
    ``programs``: each formation's moving leader programs, in order."""
    c = {(r["policy"], r["formation"], r["leader"]): r for r in rows}
    forms = list(programs)
    fig = plt.figure(figsize=(12, 7.5))
    grid = fig.add_gridspec(2, max(1, len(forms) - 1), height_ratios=(1, 1))
    axes = [fig.add_subplot(grid[0, :])] + [fig.add_subplot(grid[1, i]) for i in range(len(forms) - 1)]
    bar = 0.8 / len(POLICIES)
    top = max((r["gamma_hat_max"] for r in rows if r.get("gamma_hat_n")), default=1.0)
    # a log scale: the gains span four decades (the feedforward's milliseconds to a plain policy's
    # seconds); a median below FLOOR is drawn at it
    floor = FLOOR
    for ax, f in zip(axes, forms):
        leads = programs[f]
        for j, p in enumerate(POLICIES):
            xs, med, lo, hi = [], [], [], []
            for i, lead in enumerate(leads):
                row = c.get((p, f, lead))
                if row is None or not row["gamma_hat_n"]:
                    continue
                xs.append(i + (j - (len(POLICIES) - 1) / 2) * bar)
                m = max(row["gamma_hat_median"], floor)
                med.append(m)
                lo.append(m - max(row["gamma_hat_min"], floor))
                hi.append(max(row["gamma_hat_max"], floor) - m)
            if xs:
                ax.bar(xs, [m - floor for m in med], bar, bottom=floor, yerr=[lo, hi], color=COLOURS[p], label=p,
                       capsize=1.5, error_kw={"elinewidth": 0.6})
        ax.set_xticks(range(len(leads)))
        ax.set_xticklabels(leads, rotation=20, ha="right", fontsize=8)
        ax.set_title(f, fontsize=10)
        ax.set_yscale("log")
        ax.set_ylim(floor, 2.0 * top)
        ax.grid(axis="y", alpha=0.3, which="both")
    axes[0].set_ylabel(r"$\hat\gamma$ (s)")
    axes[1].set_ylabel(r"$\hat\gamma$ (s)")
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.965), ncol=(len(POLICIES) + 1) // 2,
               fontsize=9, frameon=False)
    fig.suptitle(r"LFS gain estimate $\hat\gamma$ per leader program: median over the cell's episodes, "
                 f"whiskers min–max (compare suite, pymunk; log scale, below {FLOOR:g} s drawn at {FLOOR:g} s)",
                 y=0.995, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.90))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def programs_of(report) -> dict[str, list[str]]:
    return {f: moving_programs(report, f) for f in report.suite.formations}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=None, help="seeds per cell (default: the suite's)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--save", metavar="JSON", help="also write the aggregates by policy × formation × leader")
    parser.add_argument("--plot-from", metavar="JSON", help="only draw the plot from a --save file")
    parser.add_argument("--quick", action="store_true", help="prints, writes nothing")
    args = parser.parse_args(argv)
    _threads()
    if args.plot_from:
        with open(args.plot_from, encoding="utf-8") as fh:
            saved = json.load(fh)
        print(plot(saved["rows"], saved["programs"], PLOT))
        return 0
    started = time.perf_counter()
    report = run_compare(list(POLICIES), suite="default", out_dir=None, workers=args.workers, progress=False,
                         plots=False, seeds=args.seeds)
    elapsed = time.perf_counter() - started
    gammas = gamma_table(report)
    per_cell, tally = verdict_table(report)
    cost, summary = cost_table(report)
    for block in (gammas, per_cell, cost):
        print("\n".join(block), flush=True)
    if args.save:
        with open(args.save, "w", encoding="utf-8") as fh:
            json.dump({"rows": report.by_policy_leader, "programs": programs_of(report)}, fh, default=float)
    grids = "; ".join(f"{f}: {len(report.suite.grid(f).leaders)} leader programs × "
                      f"{len(report.suite.grid(f).starts)} starts × {report.settings['grids'][f]['seeds']} seed(s)"
                      for f in report.suite.formations)
    not_run = "; ".join(f"{p}: not on {', '.join(sorted(v))}" for p, v in report.not_run.items() if v)
    lines = [
        "", f"`run_compare` of {', '.join(POLICIES)} on the default suite ({report.settings['dynamics']}, "
        f"{report.settings['duration_s']:.0f} s episodes; {grids}); {len(report.episodes)} episodes in {elapsed:.0f} s "
        f"with {args.workers} workers. {not_run or 'Every policy on every formation.'}",
        "", "### γ̂ per leader program (s): median over the cell's episodes [min–max]", "", *gammas, "",
        f"![γ̂ per leader program]({PLOT.name})", "",
        "γ̂ = sup_{t ≥ T_s} ‖x̃‖ / sup ‖u0‖ with T_s = max(settling time, 10 s) (`formation_env.metrics.lfs_gain`); "
        "the leader stopped (`stop`) has no γ̂ (sup ‖u0‖ = 0) and is left out. Lower is a formation that lags its "
        "leader less per unit of the leader's speed. `ppo_general` is the plain formation-general PPO policy; "
        "the learned policy (plain PPO, the shipped triangle policy) "
        "runs on the triangle only.",
        "", "### Residual against NF per cell (issue 17's targets on this suite)", "", *per_cell, "",
        f"Moving-leader cells with ≥ 30 % lower mean error than NF: {tally['moving_met']} of {tally['moving']}; "
        f"cells where the residual is worse than NF by more than 5 % (mean or steady): {tally['worse']} of "
        f"{tally['cells']}. Mean over the cell's episodes (its starts and seeds).",
        "", "### The filter's mean-error cost on this suite", "", *cost, "",
        (f"Worst mean-error cost of the filter: {summary['worst_mean_cost']:+.1f} % "
         f"({'under' if summary['worst_mean_cost'] < 5 else 'NOT under'} the 5 % target)." if summary else ""),
    ]
    print("\n".join(lines))
    if not args.quick:
        plot(report.by_policy_leader, programs_of(report), PLOT)
        command = "python benchmarks/lfs_gains.py" + (f" --seeds {args.seeds}" if args.seeds else "")
        section = section_head("lfs_gains", "LFS gain γ̂ per leader program, with and without the safety filter",
                               machine_facts("numpy", "pymunk"))
        section += lines + ["", *section_foot("lfs_gains", command), ""]
        write_section("lfs_gains", "\n".join(section))
    return 0


if __name__ == "__main__":
    sys.exit(main())
