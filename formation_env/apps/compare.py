"""``formation-env compare``: the baselines and the learned policy on one benchmark suite.

Every policy drives the followers of the default env (``triangle`` formation,
3pi robots, ``dynamics="pymunk"``, ``dt = 0.05`` s) for every leader program ×
start × seed of a suite; the metrics of :mod:`formation_env.metrics` are taken
per episode and aggregated per policy and per policy × leader program. Contacts
do not end an episode (``terminate_on_collision=False``): every episode lasts
its full length and the steps in contact are counted. Units: metres, seconds,
radians.

Leader programs (:data:`LEADERS`):

================= ============================================================
``stop``          standing still (γ̂ is undefined: ``sup ‖u0‖ = 0``)
``straight``      0.1 m/s straight ahead
``circle_0.05``   circle of radius 1 m at 0.05 m/s (the paper's circle, slower)
``circle_0.1``    circle of radius 1 m at 0.1 m/s (the paper's)
``circle_0.2``    circle of radius 1 m at 0.2 m/s
``figure8``       figure eight of two 0.45 m circles at 0.1 m/s (one eight: 56.5 s)
``random``        smooth random input (0.04 … 0.16 m/s, ±0.4 rad/s), seeded
``stop_and_go``   the 0.1 m/s circle for 8 s, stopped for 4 s, repeated
================= ============================================================

Starts: ``formation`` (followers at their goals), ``paper_outside`` and
``paper_inside`` (the paper's Fig. 12 and Fig. 13 starts), ``random`` (within
0.5 m of the goals, seeded). Suites (:data:`SUITES`): ``default`` is all of them
× 2 seeds × 60 s; ``quick`` (for tests) is ``stop`` and ``circle_0.1`` ×
``formation`` and ``paper_outside`` × 1 seed × 12 s.

Policies (default :data:`DEFAULT_POLICIES`): ``nf`` (navigation functions),
``ll``, ``ll+ff`` (l–l with *privileged* feed-forward of the parents' velocities,
which followers cannot observe), ``learned`` (``baselines.SHIPPED_POLICY``;
skipped with a warning if it does not exist), ``zero`` and ``random``; any
``baselines.make_policy`` name or ``.npz`` path can be given instead, as
``LABEL=NAME_OR_PATH`` to choose its label in the tables (a ``.npz`` file's
default label is its stem, or its folder when two stems clash). Policies are
loaded by :func:`load_policy`, the one lookup ``formation-env demo`` uses too.

Errors: the metrics are of the *local* error (each follower's distance from the
point its parents' actual poses ask of it); :data:`GLOBAL_METRICS` add the mean,
peak and steady-state *global* error (distance from the slot in the formation
anchored at the leader's actual pose), which accumulates the local errors down
the tree of parents.

Aggregation per policy (the printed table): mean over episodes of the mean,
peak and steady-state error, effort and time saturated; settling time: mean over
the episodes that settle, with their count; γ̂ and decay rate: median over the
episodes where they are defined; collisions: episodes with any contact;
minimum separation: the smallest over all episodes. The CSV files also hold
mean, median, min and max of every metric.

Outputs in ``out_dir`` (default ``compare_results/``): ``compare_table.md``,
``compare_episodes.csv`` (one row per episode), ``compare_policies.csv`` and
``compare_policy_leader.csv`` (aggregates), ``compare_results.json`` (all of
it), ``gamma_hat.png`` (γ̂ per policy and leader program), ``errors_<start>.png``
(``‖x̃‖`` against time, one panel per leader program) and
``trajectories_<leader>_<start>.png`` (paths of a few representative episodes).

Episodes run in a pool of ``workers`` processes (default: the cores); each
builds its own env and policy from the job's names and seeds, so results do not
depend on the number of workers and are the same for the same seeds. The output
folder is checked before the first episode, and a rerun deletes the files an
earlier comparison wrote there (:data:`OWNED_FILES`) before writing its own.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import baselines
from formation_env.apps.compare_ray import describe, run_jobs
from formation_env.apps.jobs import GLOBAL_METRICS, LEADERS, Episode, Job, make_env, run_job
from formation_env.apps.jobs import recipe as job_recipe
from formation_env.apps.options import add_world_option, int_option, positive_float
from formation_env.apps.plotting import new_figure, plot_trajectories
from formation_env.apps.rollout import ProgressBar, check_output_dir, clear_owned
from formation_env.metrics import METRICS
from formation_env.recipe import Recipe
from formation_env.robot import RobotParams
from formation_env.worlds import WORLDS

STARTS: tuple[str, ...] = ("formation", "paper_outside", "paper_inside", "random")
DEFAULT_POLICIES: tuple[str, ...] = ("nf", "ll", "ll+ff", "learned", "zero", "random")
DEFAULT_OUT = "compare_results"


def default_workers() -> int:
    """The default number of worker processes: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


DEFAULT_WORKERS = default_workers()
#: the files a comparison writes into its folder (globs): cleared before a rerun writes there
OWNED_FILES: tuple[str, ...] = (
    "compare_table.md", "compare_episodes.csv", "compare_policies.csv", "compare_policy_leader.csv",
    "compare_results.json", "gamma_hat.png", "errors_*.png", "trajectories_*.png",
)


@dataclass(frozen=True)
class Suite:
    """Leader programs × starts × seeds, episodes of ``max_cycles`` steps."""

    name: str
    leaders: tuple[str, ...]
    starts: tuple[str, ...]
    seeds: int
    max_cycles: int
    #: (leader, start) pairs whose paths are plotted
    representative: tuple[tuple[str, str], ...]

    def cells(self, dynamics: str = "pymunk", max_cycles: int | None = None) -> dict[tuple[str, str], Recipe]:
        """The suite's cells: one :class:`~formation_env.recipe.Recipe` per (leader, start), in the
        order the jobs run; ``max_cycles`` defaults to the suite's."""
        steps = self.max_cycles if max_cycles is None else max_cycles
        return {(lead, start): job_recipe(lead, start, steps, dynamics)
                for lead in self.leaders for start in self.starts}


SUITES: dict[str, Suite] = {
    "default": Suite("default", tuple(LEADERS), STARTS, 2, 1200,
                     (("circle_0.1", "paper_outside"), ("figure8", "random"))),
    "quick": Suite("quick", ("stop", "circle_0.1"), ("formation", "paper_outside"), 1, 240,
                   (("circle_0.1", "paper_outside"),)),
}

#: the metrics of the tables: (key, column header, aggregation, number format)
TABLE_COLUMNS: tuple[tuple[str, str, str, str], ...] = (
    ("mean_error", "mean error (m)", "mean", ".4f"),
    ("peak_error", "peak error (m)", "mean", ".4f"),
    ("steady_error", "steady error (m)", "mean", ".4f"),
    ("global_mean_error", "mean global error (m)", "mean", ".4f"),
    ("global_steady_error", "steady global error (m)", "mean", ".4f"),
    ("settling_time", "settling time (s) [settled]", "settled", ".2f"),
    ("gamma_hat", "γ̂ (median)", "median", ".3g"),
    ("decay_rate", "decay rate (1/s) [fitted]", "fitted", ".2f"),
    ("collided", "collisions (episodes)", "count", ""),
    ("min_separation", "min separation (m)", "min", ".4f"),
    ("effort", "effort", "mean", ".3f"),
    ("time_saturated", "time saturated", "percent", ".1f"),
)
_NUMERIC = (tuple(key for key, _, _ in METRICS if key != "collided") + tuple(k for k, _, _ in GLOBAL_METRICS)
            + ("duration", "steady_start"))
_UNITS = ({key: unit for key, unit, _ in METRICS} | {key: unit for key, unit, _ in GLOBAL_METRICS}
          | {"duration": "s", "steady_start": "s"})


def _run_all(jobs: Sequence[Job], workers: int, progress: bool | ProgressBar) -> list[Episode]:
    """Run ``jobs`` serially (``workers == 1``) or in a pool of ``workers`` processes; the episodes come
    back in the order of ``jobs`` and are the same either way (each job seeds its own env and policy).
    ``progress`` is a flag, or a bar to update and leave open for the phases that follow."""
    own_bar = not isinstance(progress, ProgressBar)
    bar = ProgressBar(len(jobs), "compare", enabled=bool(progress)) if own_bar else progress
    episodes: list[Episode] = []
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            episodes.append(run_job(job))
            bar.update(len(episodes))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        methods = multiprocessing.get_all_start_methods()
        context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
        chunk = max(1, min(8, len(jobs) // (4 * workers)))
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as pool:
            for episode in pool.map(run_job, jobs, chunksize=chunk):
                episodes.append(episode)
                bar.update(len(episodes))
    if own_bar:
        bar.close(len(episodes))
    return episodes


# --- policies --------------------------------------------------------------------------------------
_LABEL_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_+-.")


@dataclass(frozen=True)
class PolicyChoice:
    """One ``--policy`` argument: ``spec`` (a ``baselines.make_policy`` name, ``learned`` or a ``.npz``
    path) and the ``label`` given to it with ``LABEL=SPEC`` (``None``: chosen by :func:`resolve_policies`)."""

    spec: str
    label: str | None = None


def parse_policy(text: str) -> PolicyChoice:
    """``NAME_OR_PATH`` or ``LABEL=NAME_OR_PATH`` as a :class:`PolicyChoice`; ``ValueError`` for an empty
    label or spec. A ``=`` belongs to the label only if what precedes it is a plain label (letters,
    digits, ``_+-.``) and not itself a ``.npz`` path."""
    text = str(text)
    head, sep, tail = text.partition("=")
    if sep and head and set(head) <= _LABEL_CHARS and not head.endswith(".npz"):
        if not tail:
            raise ValueError(f"--policy {text!r}: nothing after '='; give LABEL=NAME_OR_PATH")
        return PolicyChoice(tail, head)
    if sep and not head:
        raise ValueError(f"--policy {text!r}: empty label before '='; give LABEL=NAME_OR_PATH")
    if not text:
        raise ValueError("--policy '': give a policy name, 'learned' or a .npz path")
    return PolicyChoice(text)


def policy_spec(spec: str) -> tuple[str | None, str | None]:
    """``(make_policy spec, warning)``: ``learned`` becomes the path of ``baselines.SHIPPED_POLICY``;
    ``(None, warning)`` if that file does not exist."""

    if spec != "learned":
        return spec, None
    path = Path(baselines.SHIPPED_POLICY)
    if not path.exists():
        return None, (f"warning: skipping policy 'learned': no shipped learned policy at {path} "
                      "(baselines.SHIPPED_POLICY)")
    return str(path), None


def load_policy(spec: str, env: Any, seed: int | None = 0, name: str | None = None) -> Any:
    """``baselines.make_policy(spec, env, seed)`` with every loading failure as a ``ValueError``
    naming the policy ``name`` (default ``spec``): unknown names, missing, unreadable or corrupt
    files, a missing extra. The one policy lookup of ``compare`` and ``demo``."""

    name = spec if name is None else name
    try:
        return baselines.make_policy(spec, env, seed=seed)
    except ValueError as err:
        raise ValueError(str(err) if name == spec else f"policy {name!r}: {err}") from None
    except (ImportError, OSError) as err:
        raise ValueError(f"policy {name!r} cannot be loaded: {err}") from None


def _default_labels(choices: Sequence[PolicyChoice]) -> list[str]:
    """Labels for the choices: the given one, else the name, else a ``.npz`` file's stem, or its
    folder's name (the run folder) where stems clash."""
    stems = [Path(c.spec).stem if c.spec.endswith(".npz") else None for c in choices]
    labels = []
    for choice, stem in zip(choices, stems):
        if choice.label is not None:
            labels.append(choice.label)
        elif stem is None:
            labels.append(choice.spec)
        elif stems.count(stem) > 1 and Path(choice.spec).parent.name:
            labels.append(Path(choice.spec).parent.name)
        else:
            labels.append(stem)
    return labels


def resolve_policies(
    names: Sequence[str | PolicyChoice], suite: Suite, dynamics: str
) -> tuple[list[tuple[str, str, bool]], dict[str, str]]:
    """``(label, make_policy spec, privileged)`` of every policy that can run, and a warning line for
    each policy skipped (by name). Each name is ``NAME_OR_PATH`` or ``LABEL=NAME_OR_PATH``; a ``.npz``
    file is labelled by its stem, or by its folder when stems clash. ``ValueError`` for an unknown
    policy, a policy file that cannot be loaded or two policies with one label."""
    choices = [n if isinstance(n, PolicyChoice) else parse_policy(n) for n in names]
    labels = _default_labels(choices)
    seen: dict[str, str] = {}
    for choice, label in zip(choices, labels):
        if label in seen:
            raise ValueError(f"two policies are labelled {label!r} ({seen[label]!r} and {choice.spec!r}); "
                             "name them with --policy LABEL=NAME_OR_PATH")
        seen[label] = choice.spec
    resolved: list[tuple[str, str, bool]] = []
    skipped: dict[str, str] = {}
    env = make_env(suite.leaders[0], suite.starts[0], 1, dynamics)
    try:
        for choice, label in zip(choices, labels):
            spec, warning = policy_spec(choice.spec)
            if spec is None:
                skipped[label] = str(warning)
                continue
            policy = load_policy(spec, env, seed=0, name=label)
            resolved.append((label, spec, bool(getattr(policy, "privileged", False))))
    finally:
        env.close()
    if not resolved:
        raise ValueError("no policy left to compare" + (f" ({'; '.join(skipped.values())})" if skipped else ""))
    return resolved, skipped


# --- aggregation -----------------------------------------------------------------------------------
def _finite(values: Sequence[Any]) -> np.ndarray:
    x = np.array([v for v in values if v is not None], dtype=np.float64)
    return x[np.isfinite(x)]


def aggregate(episodes: Sequence[Episode], by: Sequence[str] = ("policy",)) -> list[dict[str, Any]]:
    """One row per group of ``by`` (episode attributes), in first-seen order: ``n_episodes``,
    ``n_collided``, and for every numeric metric its ``_mean``, ``_median``, ``_min``, ``_max``
    over the episodes where it is defined and their number ``_n`` (``nan`` if none)."""
    groups: dict[tuple, list[Episode]] = {}
    for ep in episodes:
        groups.setdefault(tuple(getattr(ep, key) for key in by), []).append(ep)
    rows = []
    for key, members in groups.items():
        row: dict[str, Any] = dict(zip(by, key))
        row["privileged"] = members[0].privileged
        row["n_episodes"] = len(members)
        row["n_collided"] = sum(bool(ep.metrics["collided"]) for ep in members)
        for metric in _NUMERIC:
            x = _finite([ep.metrics[metric] for ep in members])
            row[f"{metric}_n"] = int(x.size)
            for stat, fn in (("mean", np.mean), ("median", np.median), ("min", np.min), ("max", np.max)):
                row[f"{metric}_{stat}"] = float(fn(x)) if x.size else math.nan
        rows.append(row)
    return rows


def _label(row: dict[str, Any]) -> str:
    return f"{row['policy']} (privileged)" if row["privileged"] else str(row["policy"])


def _num(value: Any, fmt: str = ".3g") -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return format(value, fmt)


def _cell(row: dict[str, Any], key: str, how: str, fmt: str) -> str:
    n = row["n_episodes"]
    if how in ("mean", "median", "min"):
        return _num(row[f"{key}_{how}"], fmt)
    if how == "percent":
        value = row[f"{key}_mean"]
        return "n/a" if not math.isfinite(value) else f"{100 * value:{fmt}} %"
    if how in ("settled", "fitted"):
        stat = "mean" if how == "settled" else "median"
        return f"{_num(row[f'{key}_{stat}'], fmt)} [{row[f'{key}_n']}/{n}]"
    if how == "count":
        return f"{row['n_collided']}/{n}"
    raise ValueError(f"unknown aggregation {how!r}")


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The per-policy table (rows of :func:`aggregate` by policy)."""
    header = ["policy", "episodes", *[title for _, title, _, _ in TABLE_COLUMNS]]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for row in rows:
        cells = [_label(row), str(row["n_episodes"])]
        cells += [_cell(row, key, how, fmt) for key, _, how, fmt in TABLE_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gamma_table(rows: Sequence[dict[str, Any]], policies: Sequence[str], leaders: Sequence[str]) -> str:
    """Median γ̂ per policy (rows) and leader program (columns), from :func:`aggregate` by policy × leader."""
    cells = {(r["policy"], r["leader"]): r for r in rows}
    lines = ["| policy | " + " | ".join(leaders) + " |", "|---|" + "---:|" * len(leaders)]
    for policy in policies:
        values = [_num(cells[(policy, leader)]["gamma_hat_median"]) if (policy, leader) in cells else "–"
                  for leader in leaders]
        lines.append(f"| {policy} | " + " | ".join(values) + " |")
    return "\n".join(lines)


TABLE_NOTES = (
    "Errors are ‖x̃‖, the Euclidean norm over the followers of their local errors (m): each follower's "
    "distance from the point its parents' actual poses ask of it. Global errors are ‖x̃_g‖, the same norm of "
    "each follower's distance from its slot in the formation anchored at the leader's actual pose: the shape "
    "error an observer sees, which accumulates the local errors down the tree. Mean, peak, steady "
    "error, effort and time saturated: mean over episodes. Settling time: mean over the episodes that "
    "settle [settled/episodes]. γ̂ = sup_{t ≥ T_s} ‖x̃‖ / sup ‖u0‖ (T_s = max(settling time, 10 s)): median "
    "over the episodes with a moving leader. Decay rate: median over the episodes where it could be "
    "fitted [fitted/episodes]. Collisions: episodes with any contact. Min separation: smallest centre "
    f"distance over all episodes (contact below 2h = {2 * RobotParams().body_radius:g} m). "
    "Effort: mean (v/v_max)² + (ω/ω_max)². "
    "*Privileged* policies read the parents' velocities, which the followers cannot observe."
)


# --- files -----------------------------------------------------------------------------------------
def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, float):
        return repr(value)
    return value


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    with open(path, "w", newline="") as fh:
        if rows:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            for row in rows:
                writer.writerow({k: _csv_value(v) for k, v in row.items()})
    return path


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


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
                seed: int, path: Path, privileged: Sequence[str] = ()) -> Path:
    """``‖x̃‖`` (local, solid) and ``‖x̃_g‖`` (leader frame, dashed) against time for every policy, one
    panel per leader program (one start and seed)."""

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
    fig.suptitle(f"formation error against time, start {start}, seed {seed}: local ‖x̃‖ solid, leader-frame "
                 "(global) ‖x̃_g‖ dashed (log scale, floor 1e-4 m)", fontsize=10)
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


# --- the comparison ---------------------------------------------------------------------------------
@dataclass
class CompareReport:
    """What :func:`run_compare` did: per-episode metrics, aggregates, tables, files, warnings."""

    suite: Suite
    policies: list[str]
    episodes: list[Episode] = field(default_factory=list)
    by_policy: list[dict[str, Any]] = field(default_factory=list)
    by_policy_leader: list[dict[str, Any]] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    table: str = ""
    gamma: str = ""
    files: list[Path] = field(default_factory=list)
    elapsed: float = 0.0
    settings: dict[str, Any] = field(default_factory=dict)
    #: files of an earlier comparison deleted from the output folder before this one wrote there
    cleared: list[Path] = field(default_factory=list)
    #: where the episodes ran (``compare_ray.describe``); local runs keep it out of the written settings
    executor: dict[str, Any] = field(default_factory=dict)


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer ≥ {minimum}, got {value!r}")
    return int(value)


def run_compare(
    policies: Sequence[str] | None = None,
    suite: str | Suite = "default",
    seeds: int | None = None,
    max_cycles: int | None = None,
    dynamics: str = "pymunk",
    out_dir: str | Path | None = DEFAULT_OUT,
    workers: int | None = None,
    progress: bool = True,
    plots: bool = True,
    ray: bool | str = False,
) -> CompareReport:
    """Run ``policies`` (default :data:`DEFAULT_POLICIES`) on ``suite`` and write the results to ``out_dir``.

    ``seeds`` (episodes per leader program × start, seeds ``0 … seeds − 1``) and
    ``max_cycles`` (steps of 0.05 s) override the suite's. ``out_dir=None``
    writes nothing; ``out_dir`` is checked before the first episode, and the
    files an earlier comparison wrote there (:data:`OWNED_FILES`) are deleted
    before this one writes (listed in ``report.cleared``), so the folder holds
    one run's results only. ``workers`` (default: the cores) processes run the
    episodes; the results do not depend on it. ``ValueError`` for an unknown
    policy, suite, dynamics, an unusable ``out_dir`` or a bad number; a missing
    shipped learned policy is skipped with a warning.
    """
    started = time.perf_counter()
    if isinstance(suite, str):
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r}; choose from {list(SUITES)}")
        suite = SUITES[suite]
    if not isinstance(dynamics, str) or dynamics not in WORLDS:
        raise ValueError(f"dynamics must be one of {WORLDS.names()}, got {dynamics!r}")
    n_seeds = suite.seeds if seeds is None else _check_int("seeds", seeds, 1)
    steps = suite.max_cycles if max_cycles is None else _check_int("max_cycles", max_cycles, 1)
    workers = default_workers() if workers is None else _check_int("workers", workers, 1)
    out = None if out_dir is None else check_output_dir(out_dir)
    names = list(DEFAULT_POLICIES if policies is None else policies)
    if not names:
        raise ValueError("give at least one policy")
    resolved, skipped = resolve_policies(names, suite, dynamics)
    labels = [label for label, _, _ in resolved]
    report = CompareReport(suite, labels, skipped=skipped, warnings=list(skipped.values()))
    cells = suite.cells(dynamics, steps)  # every cell's recipe is checked before the first episode
    base = next(iter(cells.values()))
    report.settings = {
        "suite": suite.name, "leaders": list(suite.leaders), "starts": list(suite.starts), "seeds": n_seeds,
        "max_cycles": steps, "dt": base.dt, "duration_s": steps * base.dt, "dynamics": dynamics,
        "formation": base.formation, "terminate_on_collision": base.terminate_on_collision, "policies": labels,
        "privileged": [label for label, _, priv in resolved if priv],
    }
    keep = set(suite.representative)
    jobs = [
        Job(label, spec, priv, lead, start, seed, steps, dynamics, (lead, start) in keep and seed == 0)
        for label, spec, priv in resolved
        for lead, start in cells
        for seed in range(n_seeds)
    ]
    phases = 1 + (out is not None) + (out is not None and plots)
    label = "compare" if ray is False else "compare (ray)"
    bar = ProgressBar(len(jobs), label, enabled=progress, phases=phases)
    if ray is False:
        report.episodes = _run_all(jobs, workers, bar)
        report.executor = {"backend": "local", "workers": min(workers, len(jobs))}
    else:  # extra 'ray': the same jobs as Ray tasks (formation_env/apps/compare_ray.py)

        address = None if ray is True else str(ray)
        report.episodes, report.executor = run_jobs(jobs, address, progress=progress, bar=bar)
        report.settings["executor"] = report.executor
    bar.phase("aggregating")
    report.by_policy = aggregate(report.episodes, ("policy",))
    report.by_policy_leader = aggregate(report.episodes, ("policy", "leader"))
    report.table = markdown_table(report.by_policy)
    report.gamma = gamma_table(report.by_policy_leader, labels, suite.leaders)
    if out is not None:
        bar.phase(f"writing tables to {out}")
        out.mkdir(parents=True, exist_ok=True)
        report.cleared = clear_owned(out, OWNED_FILES)
        report.files += _write_outputs(report, out)
        if plots:
            bar.phase("plotting")
            report.files += _write_plots(report, out)
    bar.close()
    report.elapsed = time.perf_counter() - started
    return report


def _write_outputs(report: CompareReport, out: Path) -> list[Path]:
    s = report.settings
    md = out / "compare_table.md"
    text = [
        "# Formation control: policies on the benchmark suite",
        "",
        f"Suite `{s['suite']}`: {len(s['leaders'])} leader programs × {len(s['starts'])} starts × {s['seeds']} "
        f"seed(s), {s['duration_s']:g} s episodes, triangle formation, {s['dynamics']} dynamics.",
        "",
        *report.warnings,
        *([""] if report.warnings else []),
        report.table,
        "",
        TABLE_NOTES,
        "",
        "## γ̂ per leader program (median over starts and seeds)",
        "",
        report.gamma,
        "",
    ]
    md.write_text("\n".join(text))
    files = [md]
    files.append(_write_csv(out / "compare_episodes.csv", [ep.row() for ep in report.episodes]))
    files.append(_write_csv(out / "compare_policies.csv", report.by_policy))
    files.append(_write_csv(out / "compare_policy_leader.csv", report.by_policy_leader))
    data = {
        "settings": s,
        "warnings": report.warnings,
        "skipped": report.skipped,
        "metrics": {key: {"unit": unit, "description": desc} for key, unit, desc in (*METRICS, *GLOBAL_METRICS)},
        "episodes": [ep.row() for ep in report.episodes],
        "aggregate": {"policy": report.by_policy, "policy_leader": report.by_policy_leader},
    }
    js = out / "compare_results.json"
    js.write_text(json.dumps(_json_safe(data), indent=1, allow_nan=False) + "\n")
    files.append(js)
    return files


def _write_plots(report: CompareReport, out: Path) -> list[Path]:
    suite, labels, privileged = report.suite, report.policies, report.settings["privileged"]
    files = [plot_gamma(report.by_policy_leader, labels, suite.leaders, out / "gamma_hat.png", privileged)]
    start = "paper_outside" if "paper_outside" in suite.starts else suite.starts[0]
    files.append(plot_errors(report.episodes, labels, suite.leaders, start, 0, out / f"errors_{start}.png",
                             privileged))
    pairs = [p for p in suite.representative if p[0] in suite.leaders and p[1] in suite.starts]
    for leader, start in pairs:
        if not any(ep.record is not None and ep.leader == leader and ep.start == start for ep in report.episodes):
            continue
        files.append(plot_paths(report.episodes, labels, leader, start,
                                out / f"trajectories_{leader}_{start}.png", privileged))
    return files


# --- command line -----------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``formation-env compare``."""

    parser.add_argument("--policy", action="append", metavar="[LABEL=]NAME_OR_PATH",
                        help="policy to evaluate (repeatable, replaces the default set "
                             f"{', '.join(DEFAULT_POLICIES)}): a baselines name, 'learned' or a .npz file, "
                             "optionally labelled (ppo=runs/a/policy.npz); a file's default label is its "
                             "stem, or its folder when stems clash")
    parser.add_argument("--suite", default="default", choices=list(SUITES),
                        help="leader programs × starts (default: all; quick: a tiny suite for tests)")
    parser.add_argument("--seeds", type=int_option(1), default=None,
                        help="seeds per leader program and start (default: 2, quick suite 1)")
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--max-cycles", type=int_option(1), default=None,
                        help="steps of 0.05 s per episode (default 1200 = 60 s, quick suite 240)")
    length.add_argument("--seconds", type=positive_float, default=None, help="episode length in seconds instead")
    add_world_option(parser, "pymunk")
    parser.add_argument("--out", default=DEFAULT_OUT,
                        help=f"output folder (default: {DEFAULT_OUT}); the files of an earlier comparison "
                             "there are replaced, nothing else is touched")
    parser.add_argument("--workers", type=int_option(1), default=None,
                        help=f"worker processes (default: the cores, here {DEFAULT_WORKERS}; results do not "
                             "depend on it)")
    parser.add_argument("--ray", nargs="?", const=True, default=False, metavar="ADDRESS",
                        help="run the episodes as Ray tasks (extra 'ray'): on ADDRESS (auto, host:port, "
                             "ray://host:10001, local), or with no ADDRESS Ray's default (RAY_ADDRESS, else a "
                             "new local instance); results are the same as a local run")
    parser.add_argument("--no-plots", action="store_true", help="write the tables only")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def run_from_args(args: argparse.Namespace) -> int:
    """Run the comparison for parsed ``args``; print warnings, the table and the files. Exit code 0,
    or 2 with a message for bad options."""
    max_cycles = args.max_cycles
    if args.seconds is not None:
        max_cycles = max(1, round(args.seconds / 0.05))
    try:
        report = run_compare(
            policies=args.policy, suite=args.suite, seeds=args.seeds, max_cycles=max_cycles,
            dynamics=args.dynamics, out_dir=args.out, workers=args.workers, progress=not args.quiet,
            plots=not args.no_plots, ray=args.ray,
        )
    except (ValueError, ImportError) as err:
        print(f"formation-env compare: error: {err}", file=sys.stderr)
        return 2
    for line in report.warnings:
        print(line)
    s = report.settings
    print(f"suite {s['suite']}: {len(report.episodes)} episodes of {s['duration_s']:g} s "
          f"({len(s['leaders'])} leader programs × {len(s['starts'])} starts × {s['seeds']} seed(s) × "
          f"{len(report.policies)} policies), {s['dynamics']} dynamics")
    print()
    print(report.table)
    print()
    print(TABLE_NOTES)
    print()
    print("γ̂ per leader program (median):")
    print(report.gamma)
    print()
    if report.cleared:
        print(f"cleared {len(report.cleared)} file(s) of an earlier comparison from {Path(args.out)}")
    for path in report.files:
        print(f"wrote {path}")

    print(describe(report.executor))
    print(f"done in {report.elapsed:.1f} s")
    return 0
