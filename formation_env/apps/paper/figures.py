"""The reproduction's figures (Figs. 12-14 and the leader-stopped V)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from formation_env.apps.paper.checks import (
    Equilibrium,
)
from formation_env.apps.paper.runs import (
    FUNCTION_NAMES,
    PAPER_LEADER_RADIUS,
    PAPER_LEADER_SPEED,
    V_RISE_TOL,
    PaperRun,
)
from formation_env.apps.plotting import EpisodeRecord, new_figure, plot_errors, plot_trajectories
from formation_env.render import robot_colour


# --- figures -------------------------------------------------------------------------------
def _slice(record: EpisodeRecord, stop: int) -> EpisodeRecord:
    return EpisodeRecord(
        t=record.t[:stop],
        poses=record.poses[:stop],
        desired=record.desired[:stop],
        local_error=record.local_error[:stop],
        global_error=record.global_error[:stop],
        parents=record.parents,
        d=record.d,
        body_radius=record.body_radius,
    )


#: the trajectory figures' left panel shows the first seconds, the transient
TRANSIENT = 15.0

_START_TEXT = {
    "paper_outside": "c1 = (−0.8, 0.15) m, θ1 = 0; c2 = (−0.9, −0.7) m, θ2 = 0.3 rad",
    "paper_inside": "p1 = p1des, θ1 = 0; p2 = (−0.30, 0.45) m, θ2 = 0",
}


def plot_start(run: PaperRun, path: Path) -> Path:
    """Trajectories of one run (Fig. 12 or 13): the transient on the left, the whole run on the right."""

    figure = new_figure((13.0, 6.2))
    record = run.record
    stop = int(np.searchsorted(record.t, TRANSIENT, side="right"))
    left, right = figure.subplots(1, 2)
    plot_trajectories(_slice(record, max(2, stop)), left, snapshots=4)
    left.set_title(f"first {min(TRANSIENT, float(record.t[-1])):g} s")
    plot_trajectories(record, right, snapshots=6)
    right.set_title(f"whole run, {float(record.t[-1]):g} s")
    leader = f" R = {PAPER_LEADER_RADIUS:g} m at {PAPER_LEADER_SPEED:g} m/s" if run.scenario.leader == "circle" else ""
    figure.suptitle(
        f"{run.scenario.title}{leader}, {run.dynamics} dynamics\nstart: {_START_TEXT.get(run.scenario.init, '')}; "
        "robots drawn at the times marked, + = leader-anchored desired output points",
        fontsize="medium",
    )
    figure.savefig(path, dpi=110)
    return path


def plot_error_figure(runs: Sequence[PaperRun], path: Path, equilibrium: Equilibrium, dynamics: str) -> Path:
    """Fig. 14: local formation error against time for both followers, one panel per start."""

    figure = new_figure((12.0, 7.0))
    axes = figure.subplots(2, len(runs), sharex=True, squeeze=False)
    top_limit = 1.05 * max(float(run.error.max()) for run in runs)
    for col, run in enumerate(runs):
        for row, log in enumerate((False, True)):
            ax = axes[row, col]
            plot_errors(run.record, ax, kind="local", log=log)
            ax.axhline(
                equilibrium.error, color="0.3", lw=0.9, ls=":",
                label=f"analytic steady error of follower 1: {equilibrium.error:.4f} m",
            )
            if not log:
                ax.set_ylim(0.0, top_limit)
                ax.set_xlabel("")
                ax.set_title(run.scenario.title, fontsize="medium")
            else:
                ax.set_ylabel("local formation error (m, log)")
            ax.legend(loc="upper right", fontsize="small", framealpha=0.85)
    figure.suptitle(
        f"Fig. 14: formation error against time, leader on the circle, {dynamics} dynamics "
        "(top: linear scale, bottom: log scale)",
        fontsize="medium",
    )
    figure.savefig(path, dpi=110)
    return path


def plot_V_figure(runs: Sequence[PaperRun], path: Path, dynamics: str) -> Path:
    """Leader stopped: V of the active function (top) and the local error (bottom) against time,
    log scales, switches marked."""
    figure = new_figure((12.0, 7.0))
    axes = figure.subplots(2, len(runs), sharex=True, squeeze=False)
    for col, run in enumerate(runs):
        top, bottom = axes[0, col], axes[1, col]
        for k in range(1, len(run.agents) + 1):
            colour = tuple(c / 255.0 for c in robot_colour(k))
            label = f"follower {k} ({'+'.join(FUNCTION_NAMES.get(n, n) for n in run.functions_used(k))})"
            top.plot(run.t, run.V[:, k - 1], color=colour, lw=1.4, label=label)
            bottom.plot(run.t, run.error[:, k - 1], color=colour, lw=1.4, label=f"follower {k}")
            rising = np.nonzero(
                (np.diff(run.V[:, k - 1]) > V_RISE_TOL)
                & np.array([a == b for a, b in zip(run.active[k - 1][1:], run.active[k - 1][:-1])])
            )[0]
            if rising.size:
                top.plot(
                    run.t[rising + 1], run.V[rising + 1, k - 1], "x", color="black", ms=5,
                    label=f"follower {k}: V rose (> {V_RISE_TOL:g}), its parents moving",
                )
                _rise_inset(top, run, k, rising)
            jumps = np.nonzero(np.diff(run.switches[:, k - 1]) > 0)[0]
            for n, i in enumerate(jumps):
                top.axvline(run.t[i + 1], color=colour, lw=0.8, ls="--",
                            label=f"follower {k} switches" if n == 0 else None)
        top.plot(run.t, run.V.sum(axis=1), color="0.2", lw=1.0, ls=":", label="sum over the followers")
        for ax in (top, bottom):
            ax.set_yscale("log", nonpositive="clip")
            ax.grid(True, which="major", color="0.9", lw=0.6)
            ax.legend(loc="upper right", fontsize="small", framealpha=0.85)
        top.set_title(run.scenario.title)
        top.set_ylabel("V of the active function")
        bottom.set_ylabel("local formation error (m)")
        bottom.set_xlabel("time (s)")
    figure.suptitle(
        f"Leader stopped, {dynamics} dynamics: V of the active function and the error against time "
        "(floor: round-off of the float32 observations)",
        fontsize="medium",
    )
    figure.savefig(path, dpi=110)
    return path


def _rise_inset(ax: Any, run: PaperRun, k: int, rising: np.ndarray) -> None:
    """A linear-scale zoom on the samples where follower ``k``'s V rose."""
    last = int(min(len(run.t) - 1, rising.max() + 1 + max(4, 2 * (rising.max() - rising.min() + 1))))
    first = int(max(0, rising.min() - 4))
    inset = ax.inset_axes([0.3, 0.3, 0.3, 0.3])
    span = slice(first, last + 1)
    inset.plot(run.t[span], run.V[span, k - 1], ".-", color=tuple(c / 255.0 for c in robot_colour(k)), lw=1.0, ms=3)
    inset.plot(run.t[rising + 1], run.V[rising + 1, k - 1], "x", color="black", ms=5)
    inset.set_title(f"zoom, linear: follower {k}, V against time (s)", fontsize="x-small", pad=2)
    inset.tick_params(labelsize="x-small")
    inset.grid(True, color="0.9", lw=0.6)


def make_figures(runs: dict[tuple[str, str], PaperRun], out_dir: Path, equilibrium: Equilibrium) -> list[Path]:
    """Every figure for the runs present; returns the paths written."""
    paths = []
    dynamics_present = list(dict.fromkeys(d for _, d in runs))
    for dyn in dynamics_present:
        if ("outside", dyn) in runs:
            paths.append(plot_start(runs["outside", dyn], out_dir / f"fig12_outside_{dyn}.png"))
        if ("inside", dyn) in runs:
            paths.append(plot_start(runs["inside", dyn], out_dir / f"fig13_inside_{dyn}.png"))
        circle = [runs[name, dyn] for name in ("outside", "inside") if (name, dyn) in runs]
        if circle:
            paths.append(plot_error_figure(circle, out_dir / f"fig14_errors_{dyn}.png", equilibrium, dyn))
        stopped = [runs[name, dyn] for name in ("outside_stop", "inside_stop") if (name, dyn) in runs]
        if stopped:
            paths.append(plot_V_figure(stopped, out_dir / f"leader_stopped_V_{dyn}.png", dyn))
    return paths
