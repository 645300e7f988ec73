"""The comparison's figures: gamma bars, error curves, paths."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from formation_env.apps.compare.tables import (
    _num,
)
from formation_env.apps.jobs import LEADERS, Episode
from formation_env.apps.plotting import new_figure, plot_trajectories

# --- plots -----------------------------------------------------------------------------------------
_POLICY_COLOURS = ("#1f77b4", "#d62728", "#ff7f0e", "#2ca02c", "#7f7f7f", "#9467bd", "#8c564b", "#e377c2")


def _colours(policies: Sequence[str]) -> dict[str, str]:
    return {p: _POLICY_COLOURS[i % len(_POLICY_COLOURS)] for i, p in enumerate(policies)}


def _names(policies: Sequence[str], privileged: Sequence[str] = ()) -> dict[str, str]:
    """Legend names: privileged policies say so."""
    return {p: f"{p} (privileged)" if p in privileged else p for p in policies}


def plot_gamma(rows: Sequence[dict[str, Any]], policies: Sequence[str], leaders: Sequence[str], path: Path,
               privileged: Sequence[str] = ()) -> Path:
    """Grouped bars: median γ̂ per leader program (groups) and policy (bars), min–max whiskers, log
    axis; each bar is labelled with its value (values below the axis floor show as ``<`` it)."""

    floor = 1e-4
    cells = {(r["policy"], r["leader"]): r for r in rows}
    shown = [lead for lead in leaders if any(cells.get((p, lead), {}).get("gamma_hat_n", 0) for p in policies)]
    fig = new_figure((max(6.5, 1.45 * len(shown) + 2.5), 5.2))
    ax = fig.add_subplot()
    colours = _colours(policies)
    width = 0.84 / len(policies)
    top_all: list[float] = []
    for i, policy in enumerate(policies):
        x, med, lo, hi = [], [], [], []
        for j, lead in enumerate(shown):
            row = cells.get((policy, lead))
            if row is None or not row["gamma_hat_n"]:
                continue
            x.append(j - 0.42 + (i + 0.5) * width)
            med.append(row["gamma_hat_median"])
            lo.append(row["gamma_hat_min"])
            hi.append(row["gamma_hat_max"])
        heights = np.maximum(med, floor)
        ax.bar(x, heights - floor, width * 0.9, bottom=floor, color=colours[policy],
               label=_names(policies, privileged)[policy])
        ax.errorbar(x, heights, yerr=[heights - np.maximum(lo, floor), np.maximum(hi, floor) - heights],
                    fmt="none", ecolor="0.25", elinewidth=0.7, capsize=1.5)
        for xi, m, top in zip(x, heights, hi):
            text = f"<{floor:g}" if m <= floor else f"{m:.2g}"
            ax.annotate(text, (xi, m), xytext=(0, 2), textcoords="offset points", ha="center", va="bottom",
                        rotation=90, fontsize=6.5, color="0.1",
                        bbox={"boxstyle": "square,pad=0.1", "facecolor": "white", "edgecolor": "none", "alpha": 0.8})
            top_all.append(top)
    ax.set_yscale("log")
    ax.set_ylim(floor, max([floor * 10, *[v for v in top_all if math.isfinite(v)]]) * 6.0)
    ax.set_xticks(range(len(shown)))
    ax.set_xticklabels([LEADERS[lead].label if lead in LEADERS else lead for lead in shown], rotation=20, ha="right",
                       fontsize=8)
    ax.set_ylabel(r"$\hat\gamma = \sup_{t \geq T_s}\|\tilde x\| \,/\, \sup\|u_0\|$")
    ax.grid(True, axis="y", which="major", color="0.88", lw=0.6)
    ax.set_axisbelow(True)
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(policies), fontsize=9)
    skipped = [lead for lead in leaders if lead not in shown]
    note = f"\n{', '.join(skipped)}: not shown, γ̂ is undefined when the leader never moves" if skipped else ""
    ax.set_title(f"estimated asymptotic LFS gain: median (bar, value) and range (whiskers) over starts and seeds"
                 f"{note}", fontsize=9)
    fig.savefig(path, dpi=110)
    return path


def plot_errors(episodes: Sequence[Episode], policies: Sequence[str], leaders: Sequence[str], start: str,
                seed: int, path: Path, privileged: Sequence[str] = (), formation: str | None = None,
                not_run: dict[str, str] | None = None) -> Path:
    """``‖x̃‖`` (local, solid) and ``‖x̃_g‖`` (leader frame, dashed) against time for every policy, one
    panel per leader program (one start and seed) of one ``formation`` (``None``: the episodes'
    only one). ``not_run`` (policy: reason) is named in the title instead of a silent gap."""

    if formation is not None:
        episodes = [ep for ep in episodes if ep.formation == formation]
    chosen = {(ep.policy, ep.leader): ep for ep in episodes if ep.start == start and ep.seed == seed}
    cols = min(4, len(leaders))
    rows = math.ceil(len(leaders) / cols)
    fig = new_figure((3.6 * cols + 0.6, 2.9 * rows + 0.8))
    colours = _colours(policies)
    axes = []
    for n, lead in enumerate(leaders):
        ax = fig.add_subplot(rows, cols, n + 1, sharey=axes[0] if axes else None)
        axes.append(ax)
        for policy in policies:
            ep = chosen.get((policy, lead))
            if ep is not None:
                ax.plot(ep.t, np.maximum(ep.error, 1e-5), color=colours[policy], lw=1.2,
                        label=_names(policies, privileged)[policy])
                if ep.global_error is not None:
                    ax.plot(ep.t, np.maximum(ep.global_error, 1e-5), color=colours[policy], lw=0.9, ls="--")
        ax.set_yscale("log")
        ax.set_title(LEADERS[lead].label if lead in LEADERS else lead, fontsize=9)
        ax.grid(True, which="major", color="0.9", lw=0.6)
        if n % cols == 0:
            ax.set_ylabel("‖x̃‖ (m)")
        if n >= len(leaders) - cols:
            ax.set_xlabel("time (s)")
    axes[0].set_ylim(1e-4, None)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(policies), fontsize=9)
    where = "" if formation is None else f"{formation} formation, "
    absent = "".join(f"\n{policy}: not run ({why})" for policy, why in (not_run or {}).items())
    fig.suptitle(f"formation error against time, {where}start {start}, seed {seed}: local ‖x̃‖ solid, "
                 f"leader-frame (global) ‖x̃_g‖ dashed (log scale, floor 1e-4 m){absent}", fontsize=10)
    fig.savefig(path, dpi=110)
    return path


def plot_paths(episodes: Sequence[Episode], policies: Sequence[str], leader: str, start: str, path: Path,
               privileged: Sequence[str] = ()) -> Path:
    """Trajectories of one (leader program, start, first seed) episode per policy, side by side."""

    chosen = [ep for p in policies for ep in episodes
              if ep.policy == p and ep.leader == leader and ep.start == start and ep.record is not None][:8]
    cols = min(3, len(chosen))
    rows = math.ceil(len(chosen) / cols)
    fig = new_figure((4.4 * cols, 4.4 * rows + 0.4))
    for n, ep in enumerate(chosen):
        ax = fig.add_subplot(rows, cols, n + 1)
        plot_trajectories(ep.record, ax=ax, snapshots=3)
        steady = _num(ep.metrics["steady_error"], ".4f")
        steady_global = _num(ep.metrics.get("global_steady_error"), ".4f")
        ax.set_title(f"{_names(policies, privileged)[ep.policy]}: steady error {steady} m local, "
                     f"{steady_global} m global", fontsize=9)
        ax.tick_params(labelsize=8)
        legend = ax.get_legend()
        if legend is not None and n:
            legend.remove()
        elif legend is not None:
            legend.set_visible(True)
            for text in legend.get_texts():
                text.set_fontsize(7)
    title = LEADERS[leader].label if leader in LEADERS else leader
    fig.suptitle(f"paths, leader {title}, start {start}, seed {chosen[0].seed if chosen else 0}", fontsize=10)
    fig.savefig(path, dpi=110)
    return path
