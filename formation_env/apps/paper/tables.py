"""The reproduction's table: Markdown and CSV."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from formation_env.apps.paper.checks import (
    COLUMNS,
    Check,
    Equilibrium,
    Row,
)
from formation_env.apps.paper.runs import (
    PAPER_BODY_RADIUS,
    PAPER_DT,
    PAPER_LEADER_RADIUS,
    PAPER_LEADER_SPEED,
    paper_robot,
)


# --- the table -----------------------------------------------------------------------------
def _cell(value: Any) -> str:
    if isinstance(value, float):
        if value == -math.inf:
            return "—"
        return f"{value:.4g}"
    return str(value)


def rows_markdown(rows: Sequence[Row], equilibrium: Equilibrium, steps: int) -> str:
    """The table of rows as markdown, with the scenario's constants and the analytic equilibrium."""
    heads = [head for _, head in COLUMNS]
    text = ("scenario", "start", "leader", "dynamics", "follower", "functions")
    lines = [
        "# The paper's scenarios with the navigation-function controller",
        "",
        f"Triangle formation (side 0.5 m), h = {PAPER_BODY_RADIUS} m, d = {paper_robot().d} m, ideal drive, "
        f"dt = {PAPER_DT} s, {steps} steps ({steps * PAPER_DT:g} s); gains k1 = k2 = 3, ka = 0.05, kb = 0.02, "
        f"a1 = 2h + d. Leader: circle R = {PAPER_LEADER_RADIUS} m at {PAPER_LEADER_SPEED} m/s, or stopped. "
        "Errors are local formation errors (m); min centre distance is to any robot (m); "
        "V is the active navigation function's value (k1·m² + k2·rad² terms), its largest rise "
        "taken between steps without a switch.",
        "",
        "| " + " | ".join(heads) + " |",
        "|" + "|".join("---" if name in text else "---:" for name, _ in COLUMNS) + "|",
    ]
    for row in rows:
        lines.append("| " + " | ".join(_cell(getattr(row, name)) for name, _ in COLUMNS) + " |")
    lines += [
        "",
        f"Analytic equilibrium of follower 1 on the circle: l10 = {equilibrium.l:.6f} m, "
        f"ψ10 = {equilibrium.psi:.6f} rad (desired {equilibrium.l_des:.6f} m, {equilibrium.psi_des:.6f} rad), "
        f"steady error {equilibrium.error:.6f} m.",
    ]
    return "\n".join(lines)


def checks_markdown(checks: Sequence[Check]) -> str:
    """The checks as a markdown list with the summary line."""
    lines = ["## Checks (docs/navigation-function.md §10)", ""]
    lines += [f"- **{c.status}** ({c.label}) {c.name}: {c.measured} [{c.criterion}]" for c in checks]
    lines += ["", summary_line(checks)]
    return "\n".join(lines)


def table_markdown(rows: Sequence[Row], checks: Sequence[Check], equilibrium: Equilibrium, steps: int) -> str:
    """The file ``paper_table.md``: the table, the equilibrium and the checks."""
    return rows_markdown(rows, equilibrium, steps) + "\n\n" + checks_markdown(checks) + "\n"


def write_csv(rows: Sequence[Row], path: Path) -> Path:
    """The rows as CSV (header = field names; lengths in m)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow([name for name, _ in COLUMNS])
        for row in rows:
            writer.writerow([repr(v) if isinstance(v, float) else v for v in (getattr(row, n) for n, _ in COLUMNS)])
    return path


def summary_line(checks: Sequence[Check]) -> str:
    counts = {s: sum(c.status == s for c in checks) for s in ("PASS", "FAIL", "SKIP")}
    verdict = "all checks pass" if counts["FAIL"] == 0 and counts["SKIP"] == 0 else (
        "SOME CHECKS FAIL" if counts["FAIL"] else "no check fails (some skipped)"
    )
    return f"{counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIP']} skipped: {verdict}"
