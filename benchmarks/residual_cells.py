"""The residual follower's targets per cell of a ``formation-env compare`` run, against NF.

Reads the per-episode file of a comparison (``compare_episodes.csv`` in its ``--out`` folder) and
prints, per cell (formation × leader program × start; the mean over the cell's seeds), the mean
and steady local error of NF, of every other policy given and of the residual, the residual's
ratios to NF and its verdict:

* a cell with a moving leader: the residual's mean error at least 30 % below NF's;
* a cell with the leader stopped: its steady error (the final rest) within 1 mm of NF's;
* every cell: neither its mean nor its steady error more than 5 % above NF's (errors below 1e-9 m
  are rounding: a formation started in place with the leader stopped has both at rest, not worse).

Then the counts, and it writes its section of ``benchmarks/RESULTS.md`` (``--quick``: prints only)
and, with ``--json``, every episode of the cells per policy (the shipped policy's evaluation
file keeps them). Run from the repository root::

    formation-env compare --policy nf --policy nf+ff_est --policy residual --policy ppo_general --out cmp
    python benchmarks/residual_cells.py cmp --policy nf+ff_est --policy ppo_general
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

from _common import machine_facts, section_foot, section_head, write_section

MOVING_GAIN = 0.30  #: a moving cell's target: the residual's mean error this share below NF's
WORSE = 1.05  #: no cell's mean or steady error above this many times NF's
STOPPED_MM = 1.0  #: a stopped cell's target: the steady error within this many mm of NF's
KEYS = ("seed", "mean_error", "steady_error", "gamma_hat", "collided", "min_separation", "global_mean_error")


def read_episodes(folder: Path) -> dict[tuple[str, str, str], dict[str, list[dict]]]:
    """``{(formation, leader, start): {policy: [episode rows]}}`` of ``folder/compare_episodes.csv``."""
    path = folder / "compare_episodes.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found (the --out folder of a formation-env compare run)")
    cells: dict = defaultdict(lambda: defaultdict(list))
    with open(path, newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            cells[(row["formation"], row["leader"], row["start"])][row["policy"]].append(row)
    return cells


def cell_means(rows: list[dict]) -> tuple[float, float, int]:
    """Mean error, steady error (m) and episodes in contact of one policy's episodes of a cell."""
    mean = sum(float(r["mean_error"]) for r in rows) / len(rows)
    steady = sum(float(r["steady_error"]) for r in rows) / len(rows)
    return mean, steady, sum(int(r["collided"]) for r in rows)


#: m: errors below this are rounding (a formation started in place with the leader stopped)
AT_REST = 1e-9


def ratio(a: float, b: float) -> float:
    """``a / b`` of two errors (m); 1 where both are at rest (below :data:`AT_REST`)."""
    if a < AT_REST and b < AT_REST:
        return 1.0
    return a / b if b > 0 else math.inf


def verdict(leader: str, res: tuple[float, ...], nf: tuple[float, ...]) -> dict:
    """The residual's targets on one cell (module docstring) from its and NF's ``(mean, steady)``
    errors (m; further entries are ignored): ``moving``, the ratios, ``worse``, ``met`` and the
    ``gain`` (moving) or ``delta_mm`` (stopped). ``benchmarks/lfs_gains.py`` judges its cells so too."""
    mean_ratio, steady_ratio = ratio(res[0], nf[0]), ratio(res[1], nf[1])
    out = {"moving": leader != "stop", "mean_ratio": mean_ratio, "steady_ratio": steady_ratio,
           "worse": mean_ratio > WORSE or steady_ratio > WORSE}
    if out["moving"]:
        out["gain"] = 1.0 - mean_ratio
        out["met"] = out["gain"] >= MOVING_GAIN
    else:
        out["delta_mm"] = (res[1] - nf[1]) * 1000.0
        out["met"] = abs(out["delta_mm"]) <= STOPPED_MM
    return out


def target_text(v: dict) -> str:
    """The verdict ``v`` of :func:`verdict` in words: the cell's target, met or not, and whether
    it is more than 5 % worse than NF."""
    met = "met" if v["met"] else "NOT met"
    text = (f"moving: {100 * v['gain']:.0f} % lower {met}" if v["moving"]
            else f"stopped: Δsteady {v['delta_mm']:+.2f} mm {met}")
    return text + ("; > 5 % worse" if v["worse"] else "")


def _shown(stat: tuple[float, float, int]) -> str:
    mean, steady, hits = stat
    return f"{mean:.4f} / {steady:.4f}" + (f" ({hits} coll.)" if hits else "")


def table(cells: dict, nf: str, residual: str, others: list[str]) -> tuple[list[str], dict]:
    """The per-cell markdown table and the counts."""
    labels = [nf, *others, residual]
    head = ("| formation | leader | start | " + " | ".join(f"{p} mean / steady (m)" for p in labels)
            + f" | {residual}/NF mean | {residual}/NF steady | target |")
    lines = [head, "|" + "---|" * 3 + "---:|" * (len(labels) + 2) + "---|"]
    tally = {"cells": 0, "moving": 0, "moving_met": 0, "stopped": 0, "stopped_met": 0, "worse": []}
    for key in sorted(cells):
        per = cells[key]
        missing = [p for p in labels if p not in per]
        if missing:
            raise KeyError(f"cell {'/'.join(key)} has no episodes of {missing}; policies there: {sorted(per)}")
        stats = {p: cell_means(per[p]) for p in labels}
        v = verdict(key[1], stats[residual], stats[nf])
        tally["cells"] += 1
        kind = "moving" if v["moving"] else "stopped"
        tally[kind] += 1
        tally[kind + "_met"] += v["met"]
        if v["worse"]:
            tally["worse"].append("/".join(key))
        target = target_text(v)
        rest = stats[nf][0] < AT_REST and stats[residual][0] < AT_REST  # both at rest: no ratio to show
        ratios = " | ".join("at rest" if rest else f"{v[r]:.2f}" for r in ("mean_ratio", "steady_ratio"))
        lines.append(f"| {' | '.join(key)} | " + " | ".join(_shown(stats[p]) for p in labels)
                     + f" | {ratios} | {target} |")
    return lines, tally


def summary(tally: dict, residual: str) -> list[str]:
    worse = tally["worse"]
    return [
        f"* moving leader, ≥ {100 * MOVING_GAIN:.0f} % lower mean error than NF: {tally['moving_met']} of "
        f"{tally['moving']} cells",
        f"* leader stopped, steady error within {STOPPED_MM:g} mm of NF's: {tally['stopped_met']} of "
        f"{tally['stopped']} cells",
        f"* never worse than NF by more than 5 % (mean and steady): {tally['cells'] - len(worse)} of "
        f"{tally['cells']} cells" + (f" (worse: {', '.join(worse)})" if worse else ""),
    ]


def episodes_json(cells: dict, labels: list[str]) -> dict:
    return {"/".join(key): {p: [{k: r[k] for k in KEYS} for r in cells[key][p]] for p in labels if p in cells[key]}
            for key in sorted(cells)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path, help="the --out folder of a formation-env compare run")
    p.add_argument("--nf", default="nf", help="NF's label in the comparison (default nf)")
    p.add_argument("--residual", default="residual", help="the residual's label (default residual)")
    p.add_argument("--policy", action="append", default=[], help="another policy's label to show (repeatable)")
    p.add_argument("--json", type=Path, help="write every episode of the cells per policy to this file")
    p.add_argument("--command", default=None, help="the compare command that made the folder (for RESULTS.md)")
    p.add_argument("--quick", action="store_true", help="print only; RESULTS.md is not touched")
    args = p.parse_args(argv)
    try:
        cells = read_episodes(args.folder)
        lines, tally = table(cells, args.nf, args.residual, args.policy)
    except (FileNotFoundError, KeyError) as err:
        print(f"residual_cells: {err}", file=sys.stderr)
        return 2
    text = lines + ["", *summary(tally, args.residual)]
    print("\n".join(text))
    labels = [args.nf, *args.policy, args.residual]
    if args.json:
        args.json.write_text(json.dumps(episodes_json(cells, labels), indent=1) + "\n", encoding="utf-8")
    if not args.quick:
        compare = args.command or "formation-env compare " + " ".join(f"--policy {x}" for x in labels) \
            + f" --out {args.folder}"
        own = f"python benchmarks/residual_cells.py {args.folder}" + "".join(f" --policy {x}" for x in args.policy)
        section = [*section_head("residual_cells", "Residual follower per cell of the compare suite",
                                 machine_facts("numpy", "pymunk")),
                   "", f"Per cell the mean over its episodes; `{args.residual}` against `{args.nf}` (the targets in "
                   "the script's docstring: moving ≥ 30 % lower mean error; stopped steady error within 1 mm; "
                   "nowhere more than 5 % worse, mean or steady).", "", *text, "",
                   *section_foot("residual_cells", compare + "\n" + own)]
        write_section("residual_cells", "\n".join(section) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
