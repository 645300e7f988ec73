"""Aggregating the comparison's episodes: Markdown tables, CSV and JSON values."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from formation_env.apps.jobs import GLOBAL_METRICS, Episode
from formation_env.metrics import METRICS
from formation_env.robot import RobotParams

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


def formation_table(rows: Sequence[dict[str, Any]], policies: Sequence[str], formations: Sequence[str],
                    not_run: dict[str, dict[str, str]] | None = None) -> str:
    """The per-policy × formation table (rows of :func:`aggregate` by policy and formation), policy by
    policy in ``policies`` order, formations in ``formations`` order. A policy that was not run on a
    formation gets a row saying so and why (``not_run[policy][formation]``), never a silent gap."""
    cells = {(r["policy"], r["formation"]): r for r in rows}
    skipped = not_run or {}
    header = ["policy", "formation", "episodes", *[title for _, title, _, _ in TABLE_COLUMNS]]
    lines = ["| " + " | ".join(header) + " |", "|---|---|" + "---:|" * (len(header) - 2)]
    for policy in policies:
        for formation in formations:
            row = cells.get((policy, formation))
            if row is None:
                why = skipped.get(policy, {}).get(formation, "no episodes")
                cells_ = [policy, formation, f"not run ({why})", *["–"] * len(TABLE_COLUMNS)]
            else:
                cells_ = [_label(row), formation, str(row["n_episodes"])]
                cells_ += [_cell(row, key, how, fmt) for key, _, how, fmt in TABLE_COLUMNS]
            lines.append("| " + " | ".join(cells_) + " |")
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
    "*Privileged* policies read the parents' velocities, which the followers cannot observe. "
    "The overall table pools every formation a policy ran on (the main formation on the full grid, the "
    "others on a smaller one); a learned policy runs only on the formation its file records it was "
    "trained on, so compare policies formation by formation in the per-formation table, where "
    "'not run' marks what was left out and why."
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


def write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    with open(path, "w", newline="") as fh:
        if rows:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            for row in rows:
                writer.writerow({k: _csv_value(v) for k, v in row.items()})
    return path


def json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value
