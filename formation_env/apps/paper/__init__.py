"""The paper's simulations (Figs. 12–14), run with the navigation-function controller.

:func:`run_paper` drives ``baselines.NavigationFunctionPolicy`` with its default
options (the paper's gains ``k1 = k2 = 3``, ``ka = 0.05``, ``kb = 0.02``,
``a1 = 2h + d = 0.14`` m) in the scenario of ``docs/navigation-function.md`` §10:

* the ``triangle`` formation (side 0.5 m), robots ``RobotParams.ideal(body_radius=0.05)``
  (``h = 0.05`` m, ``d = 0.04`` m, no motor lag, no dead band), ``dt = 0.05`` s;
* four scenarios: the Fig. 12 start (``init="paper_outside"``) and the Fig. 13 start
  (``init="paper_inside"``), each with the leader on a circle of radius 1 m at
  0.1 m/s and with the leader stopped;
* each in ``dynamics="kinematic"`` and ``dynamics="pymunk"``.

Contacts do not end an episode here (``terminate_on_collision=False``): every run
lasts the full number of steps and check (c) reports the closest approach.

Every step records the time (s), every pose (m, rad), the followers' desired
points (m), their local errors (m), the controller's diagnostics (mode, active
function, the value ``V`` of every function, switches) and each follower's
smallest centre distance to any robot (m). ``V = k1 f(l) + ½ k2 ψ̃²`` mixes the
chart's squared length (m²) and squared angle (rad²) weighted by the gains.

Outputs, in ``out_dir``:

* ``fig12_outside_<dynamics>.png``, ``fig13_inside_<dynamics>.png``: trajectories;
* ``fig14_errors_<dynamics>.png``: local formation error against time, both starts;
* ``leader_stopped_V_<dynamics>.png``: ``V`` of the active function and the error
  against time with the leader stopped;
* ``paper_table.md`` and ``paper_table.csv``: per scenario, dynamics and follower the
  final, peak and steady-state (mean over the last 20 s) error, the smallest centre
  distance, the number of function switches and the functions used; the checks of §10.

The checks (each PASS, FAIL, or SKIP when the run it needs was not made):

(a) leader stopped, kinematic: final error below 1e-6 m for both followers; the
    active function's ``V`` of each follower never rises by more than 1e-9 between
    steps in which its parents are at rest, except at a function switch (the
    guarantee of §3: with the Fig. 12 start follower 1 is still moving in the first
    second, and follower 2's ``V`` may rise meanwhile).
(b) leader on the circle: follower 1's steady-state error equals the analytic
    equilibrium of ``k1 l̃ (1 + ka/(l − a1)) = −v0 cos ψ10``,
    ``k2 ψ̃ = v0 sin ψ10 / l10 − ω0`` (:func:`lfs_equilibrium`) within 1e-3 m;
(c) no collision: every centre distance stays above ``2h = 0.1`` m;
(d) the error settles: over the last 20 s it varies by less than 1e-3 m.

Run it with ``formation-env reproduce-paper`` or ``python benchmarks/reproduce_paper.py``.

The package by concern: :mod:`~formation_env.apps.paper.runs` (constants, scenarios, one run),
:mod:`~formation_env.apps.paper.checks` (the analytic equilibrium, table rows, checks (a)-(d)),
:mod:`~formation_env.apps.paper.tables` (Markdown and CSV), :mod:`~formation_env.apps.paper.figures`,
:mod:`~formation_env.apps.paper.options` (command-line options); this module runs the whole
reproduction and re-exports the names of the others.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from formation_env.apps.options import chosen_worlds
from formation_env.apps.paper.checks import (  # noqa: F401  (re-exported)
    COLUMNS,
    Check,
    Equilibrium,
    Row,
    check_equilibrium,
    check_leader_stopped,
    check_no_collision,
    check_settled,
    equilibrium_residuals,
    evaluate_checks,
    lfs_equilibrium,
    paper_equilibrium,
    rows_of,
)
from formation_env.apps.paper.figures import (  # noqa: F401  (re-exported)
    TRANSIENT,
    make_figures,
    plot_error_figure,
    plot_start,
    plot_V_figure,
)
from formation_env.apps.paper.options import (  # noqa: F401  (re-exported)
    add_arguments,
)
from formation_env.apps.paper.runs import (  # noqa: F401  (re-exported)
    DEFAULT_STEPS,
    DYNAMICS,
    EQUILIBRIUM_TOL,
    FUNCTION_NAMES,
    PAPER_BODY_RADIUS,
    PAPER_DT,
    PAPER_LEADER_RADIUS,
    PAPER_LEADER_SPEED,
    PAPER_LEADERS,
    PARENT_REST_TOL,
    SCENARIO_BY_NAME,
    SCENARIOS,
    SETTLE_TOL,
    STEADY_WINDOW,
    STOPPED_ERROR_TOL,
    V_RISE_TOL,
    PaperRun,
    PaperScenario,
    make_paper_env,
    paper_leader,
    paper_leader_choice,
    paper_robot,
    run_scenario,
)
from formation_env.apps.paper.tables import (  # noqa: F401  (re-exported)
    checks_markdown,
    rows_markdown,
    summary_line,
    table_markdown,
    write_csv,
)
from formation_env.apps.rollout import ProgressBar, check_output_dir, clear_owned
from formation_env.validation import integer
from formation_env.worlds import WORLDS


# --- the whole reproduction ----------------------------------------------------------------
@dataclass
class PaperReport:
    """What :func:`run_paper` did: table rows, checks, files written, the runs, wall time (s)."""

    rows: list[Row]
    checks: list[Check]
    figures: list[Path]
    table_md: Path
    table_csv: Path
    equilibrium: Equilibrium
    runs: dict[tuple[str, str], PaperRun] = field(repr=False)
    steps: int
    elapsed: float
    #: files of an earlier run deleted from the output folder before this one wrote there
    cleared: list[Path] = field(default_factory=list)

    @property
    def all_passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def markdown(self) -> str:
        return table_markdown(self.rows, self.checks, self.equilibrium, self.steps)


def run_paper(
    out_dir: str | Path = "paper_results",
    dynamics: Sequence[str] = DYNAMICS,
    steps: int = DEFAULT_STEPS,
    progress: bool = True,
    scenarios: Sequence[PaperScenario] = SCENARIOS,
) -> PaperReport:
    """Run every scenario in every ``dynamics`` for ``steps`` steps of 0.05 s, write the figures
    and ``paper_table.md`` / ``paper_table.csv`` to ``out_dir`` (created), and return the report."""

    if isinstance(dynamics, str):
        dynamics = (dynamics,)
    for dyn in dynamics:
        if not isinstance(dyn, str) or dyn not in WORLDS:
            raise ValueError(f"dynamics must be among {WORLDS.names()}, got {dyn!r}")
    integer("steps", steps, minimum=1)
    start = time.perf_counter()
    out = check_output_dir(out_dir)
    equilibrium = paper_equilibrium()
    plan = [(scenario, dyn) for dyn in dynamics for scenario in scenarios]
    bar = ProgressBar(len(plan) * steps, "paper", enabled=progress, phases=3)
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        bar.update(done)

    runs: dict[tuple[str, str], PaperRun] = {}
    for scenario, dyn in plan:
        runs[scenario.name, dyn] = run_scenario(scenario, dyn, steps, on_step=tick)
    bar.phase("checking")
    rows = [row for run in runs.values() for row in rows_of(run)]
    checks = evaluate_checks(runs, equilibrium)
    bar.phase(f"plotting into {out}")
    out.mkdir(parents=True, exist_ok=True)
    cleared = clear_owned(out, OWNED_FILES)
    figures = make_figures(runs, out, equilibrium)
    bar.phase("writing tables")
    table_md = out / "paper_table.md"
    table_md.write_text(table_markdown(rows, checks, equilibrium, steps), encoding="utf-8")
    table_csv = write_csv(rows, out / "paper_table.csv")
    bar.close()
    return PaperReport(
        rows, checks, figures, table_md, table_csv, equilibrium, runs, steps, time.perf_counter() - start,
        cleared,
    )


# --- command line --------------------------------------------------------------------------
#: the files the reproduction writes into its folder (globs): cleared before a rerun writes there
OWNED_FILES: tuple[str, ...] = (
    "paper_table.md", "paper_table.csv", "fig12_outside_*.png", "fig13_inside_*.png", "fig14_errors_*.png",
    "leader_stopped_V_*.png",
)


def run_from_args(args: argparse.Namespace) -> int:
    """Run the reproduction for parsed ``args``, print the table, checks and files; exit code 0."""
    if args.steps < 1:
        print(f"reproduce-paper: error: --steps must be ≥ 1, got {args.steps}", file=sys.stderr)
        return 2
    dynamics = chosen_worlds(args.dynamics)
    try:
        report = run_paper(args.out, dynamics=dynamics, steps=args.steps, progress=not args.quiet)
    except ValueError as err:
        print(f"reproduce-paper: error: {err}", file=sys.stderr)
        return 2
    print(rows_markdown(report.rows, report.equilibrium, report.steps))
    print()
    print("checks (docs/navigation-function.md §10):")
    for check in report.checks:
        print("  " + check.line())
    print(summary_line(report.checks))
    if report.cleared:
        print(f"cleared {len(report.cleared)} file(s) of an earlier run from {args.out}")
    for path in [*report.figures, report.table_md, report.table_csv]:
        print(f"wrote {path}")
    print(f"{len(report.runs)} runs of {args.steps} steps in {report.elapsed:.1f} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python benchmarks/reproduce_paper.py [--out DIR] [--steps N] [--dynamics ...] [--quiet]``."""
    parser = argparse.ArgumentParser(
        prog="reproduce_paper", description="Run the paper's scenarios with the navigation-function controller."
    )
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


__all__ = [
    "COLUMNS",
    "Check",
    "DEFAULT_STEPS",
    "DYNAMICS",
    "EQUILIBRIUM_TOL",
    "Equilibrium",
    "FUNCTION_NAMES",
    "OWNED_FILES",
    "PAPER_BODY_RADIUS",
    "PAPER_DT",
    "PAPER_LEADERS",
    "PAPER_LEADER_RADIUS",
    "PAPER_LEADER_SPEED",
    "PARENT_REST_TOL",
    "PaperReport",
    "PaperRun",
    "PaperScenario",
    "Row",
    "SCENARIOS",
    "SCENARIO_BY_NAME",
    "SETTLE_TOL",
    "STEADY_WINDOW",
    "STOPPED_ERROR_TOL",
    "TRANSIENT",
    "V_RISE_TOL",
    "add_arguments",
    "check_equilibrium",
    "check_leader_stopped",
    "check_no_collision",
    "check_settled",
    "checks_markdown",
    "equilibrium_residuals",
    "evaluate_checks",
    "lfs_equilibrium",
    "main",
    "make_figures",
    "make_paper_env",
    "paper_equilibrium",
    "paper_leader",
    "paper_leader_choice",
    "paper_robot",
    "plot_V_figure",
    "plot_error_figure",
    "plot_start",
    "rows_markdown",
    "rows_of",
    "run_from_args",
    "run_paper",
    "run_scenario",
    "summary_line",
    "table_markdown",
    "write_csv",
]
