"""Where the laws differ: the navigation function against Desai's l–l (and l–ψ) on the
scenarios of :data:`formation_env.apps.scenarios.SINGULAR_SCENARIOS`.

``formation-env compare-laws`` runs every scenario × policy × dynamics, writes a
table (markdown and CSV) of final error, peak commanded turn rate (before
saturation) and collisions, and beside it one figure per scenario: the paths
under each policy and the formation error against time. Rows made with
privileged feed-forward say so. Units: metres, seconds, radians.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from baselines import make_policy
from formation_env.apps.plotting import new_figure, plot_trajectories
from formation_env.apps.rollout import EpisodeResult, ProgressBar, check_output_dir, clear_owned, run_episode
from formation_env.apps.scenarios import SINGULAR_SCENARIOS, scenario
from formation_env.validation import integer
from formation_env.worlds import WORLDS

#: policies compared by default: (name for make_policy, label in the table)
DEFAULT_POLICIES: tuple[str, ...] = ("nf", "ll", "ll+ff")
LABELS = {
    "nf": "navigation function",
    "ll": "l-l",
    "ll+ff": "l-l + privileged feed-forward",
    "lpsi": "l-psi",
    "lpsi+ff": "l-psi + privileged feed-forward",
}


@dataclass
class LawRow:
    """One scenario × policy × dynamics run."""

    scenario: str
    policy: str
    dynamics: str
    final_error: float  #: largest local error at the end, m
    peak_commanded_omega: float  #: largest |ω| commanded before saturation, rad/s
    collided: bool
    steps: int
    privileged: bool


@dataclass
class LawsReport:
    rows: list[LawRow] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    table: Path | None = None
    #: files of an earlier run deleted from the output folder before this one wrote there
    cleared: list[Path] = field(default_factory=list)


#: the files ``compare-laws`` writes into its folder (globs): cleared before a rerun writes there
OWNED_FILES: tuple[str, ...] = ("laws_table.md", "laws_table.csv", "laws_*_*.png")


class _PeakTracker:
    """Wraps a policy to record the largest commanded (unsaturated) |ω| of any follower."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.peak = 0.0

    def reset(self, seed=None) -> None:
        self.policy.reset(seed)
        self.peak = 0.0

    def __call__(self, obs, infos=None):
        actions = self.policy(obs, infos)
        for diag in getattr(self.policy, "diagnostics", {}).values():
            self.peak = max(self.peak, abs(diag.commanded[1]))
        return actions


def run_laws(
    out_dir: str | Path = "laws_results",
    scenarios: Sequence[str] = SINGULAR_SCENARIOS,
    policies: Sequence[str] = DEFAULT_POLICIES,
    dynamics: Sequence[str] = tuple(WORLDS),
    steps: int | None = None,
    progress: bool = True,
    plots: bool = True,
) -> LawsReport:
    """Run the comparison, write ``laws_table.md``, ``laws_table.csv`` and the figures to ``out_dir``.

    ``out_dir`` is checked before the first run and the files an earlier run wrote there
    (:data:`OWNED_FILES`) are deleted before this one writes (``report.cleared``). ``steps`` (per
    run, default the scenario's length) must be an integer ≥ 1: ``ValueError`` otherwise.
    """

    if steps is not None:
        integer("steps (or None for the scenario's length)", steps, minimum=1)
    out = check_output_dir(out_dir)
    report = LawsReport()
    runs: dict[tuple[str, str, str], EpisodeResult] = {}
    total = len(scenarios) * len(policies) * len(dynamics)
    bar = ProgressBar(total, "compare-laws", enabled=progress, phases=1 + bool(plots))
    done = 0
    for name in scenarios:
        sc = scenario(name)
        for dyn in dynamics:
            for policy_name in policies:
                env = sc.make_env(dynamics=dyn, **({"max_cycles": steps} if steps is not None else {}))
                policy = make_policy(policy_name, env)
                tracker = _PeakTracker(policy)
                result = run_episode(env, tracker, seed=0)
                runs[(name, dyn, policy_name)] = result
                report.rows.append(
                    LawRow(
                        name, LABELS.get(policy_name, policy_name), dyn, result.final_error, tracker.peak,
                        result.collided, result.steps, bool(getattr(policy, "privileged", False)),
                    )
                )
                done += 1
                bar.update(done)
    bar.phase(f"writing the table to {out}")
    out.mkdir(parents=True, exist_ok=True)
    report.cleared = clear_owned(out, OWNED_FILES)
    report.table = write_table(report.rows, out)
    if plots:
        bar.phase("plotting")
        for name in scenarios:
            for dyn in dynamics:
                results = {p: runs[(name, dyn, p)] for p in policies}
                report.figures.append(plot_scenario(name, dyn, results, out / f"laws_{name}_{dyn}.png"))
    bar.close()
    return report


def markdown_table(rows: Sequence[LawRow]) -> str:
    lines = [
        "| scenario | dynamics | policy | final error (m) | peak commanded ω (rad/s) | collision | steps |",
        "|---|---|---|---:|---:|---|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.scenario} | {r.dynamics} | {r.policy} | {r.final_error:.4f} | {r.peak_commanded_omega:.3g} | "
            f"{'yes' if r.collided else 'no'} | {r.steps} |"
        )
    if any(r.privileged for r in rows):
        lines.append("")
        lines.append("Rows marked *privileged feed-forward* read the parents' velocities from the env's infos, "
                     "which the followers cannot observe.")
    return "\n".join(lines)


def write_table(rows: Sequence[LawRow], out: Path) -> Path:
    md = out / "laws_table.md"
    md.write_text("# Navigation function against the conventional laws\n\n" + markdown_table(rows) + "\n")
    with open(out / "laws_table.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["scenario", "dynamics", "policy", "final_error_m", "peak_commanded_omega_rad_s",
                         "collided", "steps", "privileged"])
        for r in rows:
            writer.writerow([r.scenario, r.dynamics, r.policy, f"{r.final_error:.6g}",
                             f"{r.peak_commanded_omega:.6g}", int(r.collided), r.steps, int(r.privileged)])
    return md


def plot_scenario(name: str, dynamics: str, results: dict[str, EpisodeResult], path: Path) -> Path:
    """Paths under each policy side by side, and the worst follower's error against time."""

    n = len(results)
    fig = new_figure((4.2 * n + 4.5, 4.4))
    grid = fig.add_gridspec(1, n + 1, width_ratios=[1.0] * n + [1.1])
    for i, (policy, result) in enumerate(results.items()):
        ax = fig.add_subplot(grid[0, i])
        plot_trajectories(result.record, ax=ax, snapshots=3)
        ax.set_title(f"{LABELS.get(policy, policy)}\nfinal error {result.final_error:.3f} m", fontsize=9)
        if i:
            legend = ax.get_legend()
            if legend is not None:
                legend.remove()
    ax = fig.add_subplot(grid[0, n])
    for policy, result in results.items():
        record = result.record
        ax.plot(record.t, record.local_error.max(axis=1), label=LABELS.get(policy, policy))
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("largest local formation error (m)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"scenario {name} ({dynamics})")
    fig.savefig(path, dpi=110)
    return path
