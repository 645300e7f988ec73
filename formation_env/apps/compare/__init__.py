"""``formation-env compare``: the baselines and the learned policy on one benchmark suite.

Every policy drives the followers of the default env (3pi robots,
``dynamics="pymunk"``, ``dt = 0.05`` s) on every formation preset × leader
program × start × seed of a suite; the metrics of :mod:`formation_env.metrics`
are taken per episode and aggregated per policy, per policy × formation and per
policy × formation × leader program. Contacts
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
0.5 m of the goals, seeded). Suites (:data:`SUITES`): ``default`` runs every
leader program × every start × 2 seeds on the ``triangle`` (its main formation,
where the paper's starts apply) and, on every other preset of
:data:`~formation_env.formation.PRESETS`, the smaller grid :data:`OTHER_GRID`
(``stop``, ``circle_0.1``, ``random`` × ``formation``, ``random`` × 1 seed), all
of 60 s; ``quick`` (for tests) is the triangle with ``stop`` and ``circle_0.1``
× ``formation`` and ``paper_outside`` × 1 seed × 12 s. ``formations=`` (the
command line's ``--formation``, repeatable) keeps some formations only.

A learned policy (``learned``, a ``.npz``) runs only on the formations its file
records it was trained on (:meth:`baselines.learned.NumpyMLPPolicy.check_formation`);
the others are in ``report.not_run`` and the per-formation table says "not run"
with the reason, and a note says so above the tables.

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
``compare_episodes.csv`` (one row per episode, with its formation),
``compare_policies.csv``, ``compare_policy_formation.csv`` and
``compare_policy_leader.csv`` (aggregates; per policy × formation × leader),
``compare_results.json`` (all of it), ``gamma_hat.png`` (γ̂ per policy and
leader program on the main formation), ``errors_<formation>_<start>.png``
(``‖x̃‖`` against time, one figure per formation, one panel per leader program)
and ``trajectories_<leader>_<start>.png`` (paths of a few representative
episodes of the main formation).

On the kinematic world, the cells of policies with a batch form (``nf``, a learned ``.npz``)
can run through the vector env, every cell of a policy and formation (leader programs × starts
× seeds) in one vector env with one policy call per step
(:mod:`~formation_env.apps.compare.batched`; ``batched=`` or ``--batch``): the same episodes
within 1e-9; by default when such a group holds at least
:data:`~formation_env.apps.compare.batched.AUTO_MIN_ENVS` episodes, where it is faster.

Episodes run in a pool of ``workers`` processes (default: the cores); each
builds its own env and policy from the job's names and seeds, so results do not
depend on the number of workers and are the same for the same seeds. The output
folder is checked before the first episode, and a rerun deletes the files an
earlier comparison wrote there (:data:`OWNED_FILES`) before writing its own.

The package by concern: :mod:`~formation_env.apps.compare.suites` (starts, suites and their
recipes), :mod:`~formation_env.apps.compare.policies` (policy options and labels),
:mod:`~formation_env.apps.compare.tables` (aggregation, tables, CSV and JSON),
:mod:`~formation_env.apps.compare.figures`, :mod:`~formation_env.apps.compare.options`
(command-line options); this module runs the comparison and re-exports the names of the others.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import baselines
from formation_env.apps.compare.batched import AUTO_MIN_ENVS, plan, run_group
from formation_env.apps.compare.figures import (  # noqa: F401  (re-exported)
    plot_errors,
    plot_gamma,
    plot_paths,
)
from formation_env.apps.compare.options import (  # noqa: F401  (re-exported)
    add_arguments,
)
from formation_env.apps.compare.policies import (  # noqa: F401  (re-exported)
    PolicyChoice,
    load_policy,
    parse_policy,
    policy_spec,
    resolve_policies,
    resolve_runs,
)
from formation_env.apps.compare.suites import (  # noqa: F401  (re-exported)
    DEFAULT_OUT,
    DEFAULT_POLICIES,
    DEFAULT_WORKERS,
    OTHER_GRID,
    OWNED_FILES,
    STARTS,
    SUITES,
    Grid,
    Suite,
    default_workers,
)
from formation_env.apps.compare.tables import (  # noqa: F401  (re-exported)
    TABLE_COLUMNS,
    TABLE_NOTES,
    aggregate,
    formation_table,
    gamma_table,
    json_safe,
    markdown_table,
    write_csv,
)
from formation_env.apps.compare_ray import describe, run_jobs
from formation_env.apps.jobs import GLOBAL_METRICS, LEADERS, Episode, Job, make_env, run_job  # noqa: F401
from formation_env.apps.rollout import ProgressBar, check_output_dir, clear_owned
from formation_env.metrics import METRICS
from formation_env.validation import integer
from formation_env.worlds import WORLDS


def _run_all(jobs: Sequence[Job], workers: int, progress: bool | ProgressBar, offset: int = 0) -> list[Episode]:
    """Run ``jobs`` serially (``workers == 1``) or in a pool of ``workers`` processes; the episodes come
    back in the order of ``jobs`` and are the same either way (each job seeds its own env and policy).
    ``progress`` is a flag, or a bar to update (``offset`` episodes already done) and leave open for
    the phases that follow."""
    own_bar = not isinstance(progress, ProgressBar)
    bar = ProgressBar(len(jobs), "compare", enabled=bool(progress)) if own_bar else progress
    episodes: list[Episode] = []
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            episodes.append(run_job(job))
            bar.update(offset + len(episodes))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        methods = multiprocessing.get_all_start_methods()
        context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
        chunk = max(1, min(8, len(jobs) // (4 * workers)))
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as pool:
            for episode in pool.map(run_job, jobs, chunksize=chunk):
                episodes.append(episode)
                bar.update(offset + len(episodes))
    if own_bar:
        bar.close(len(episodes))
    return episodes


def _run_local(jobs: Sequence[Job], workers: int, bar: ProgressBar, batched: bool | None) -> list[Episode]:
    """The episodes of ``jobs`` in their order: unless ``batched`` is false, the kinematic cells of
    the policies that answer a batch through the vector env (:mod:`~formation_env.apps.compare.batched`,
    in this process, the bar advancing with their steps; with ``batched=None`` only groups of at least
    :data:`~formation_env.apps.compare.batched.AUTO_MIN_ENVS` episodes), then the rest by :func:`_run_all`."""
    if batched is False:
        groups, serial = [], list(range(len(jobs)))
    else:
        groups, serial = plan(jobs, 1 if batched else AUTO_MIN_ENVS)
    if not groups:
        return _run_all(jobs, workers, bar)
    results: dict[Job, Episode] = {}
    done = 0
    for group in groups:
        size = len(group.jobs)

        def progress(share: float, before: int = done, size: int = size) -> None:
            bar.update(before + int(share * size))

        for episode, job in zip(run_group(group, progress), group.jobs):
            results[job] = episode
        done += size
        bar.update(done)
    rest = [jobs[i] for i in serial]
    for job, episode in zip(rest, _run_all(rest, workers, bar, offset=done)):
        results[job] = episode
    return [results[job] for job in jobs]


# --- the comparison ---------------------------------------------------------------------------------
@dataclass
class CompareReport:
    """What :func:`run_compare` did: per-episode metrics, aggregates, tables, files, warnings."""

    suite: Suite
    policies: list[str]
    episodes: list[Episode] = field(default_factory=list)
    by_policy: list[dict[str, Any]] = field(default_factory=list)
    by_policy_leader: list[dict[str, Any]] = field(default_factory=list)
    #: aggregates per policy × formation (the per-formation table)
    by_policy_formation: list[dict[str, Any]] = field(default_factory=list)
    #: per policy label, the formations it was not run on and why (a learned policy's training formation)
    not_run: dict[str, dict[str, str]] = field(default_factory=dict)
    #: the per-formation table (Markdown)
    formation_table: str = ""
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
    formations: Sequence[str] | None = None,
    batched: bool | None = None,
) -> CompareReport:
    """Run ``policies`` (default :data:`DEFAULT_POLICIES`) on ``suite`` and write the results to ``out_dir``.

    ``seeds`` (episodes per leader program × start, seeds ``0 … seeds − 1``) and
    ``max_cycles`` (steps of 0.05 s) override the suite's. ``out_dir=None``
    writes nothing; ``out_dir`` is checked before the first episode, and the
    files an earlier comparison wrote there (:data:`OWNED_FILES`) are deleted
    before this one writes (listed in ``report.cleared``), so the folder holds
    one run's results only. ``workers`` (default: the cores) processes run the
    episodes; the results do not depend on it. ``formations`` (preset names)
    restricts the suite to those formations, each on its grid. A learned policy
    runs only on the formations its file records it was trained on; the others
    are listed in ``report.not_run`` and marked in the per-formation table.
    ``batched=True`` runs the kinematic cells of the policies that answer a batch through the
    vector env (:mod:`~formation_env.apps.compare.batched`): the same episodes (within 1e-9),
    fewer Python calls; ``None`` (default) does so for groups (policy × formation) of at least
    :data:`~formation_env.apps.compare.batched.AUTO_MIN_ENVS` episodes, where it is faster; ``False``
    never. Ray runs every episode on its own.
    ``ValueError`` for an unknown policy, suite, formation, dynamics, an
    unusable ``out_dir`` or a bad number; a missing shipped learned policy is
    skipped with a warning.
    """
    started = time.perf_counter()
    if isinstance(suite, str):
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r}; choose from {list(SUITES)}")
        suite = SUITES[suite]
    if formations is not None:
        if isinstance(formations, str):
            raise ValueError(f"formations must be a list of preset names, got the string {formations!r}")
        suite = suite.select(formations)
    if not isinstance(dynamics, str) or dynamics not in WORLDS:
        raise ValueError(f"dynamics must be one of {WORLDS.names()}, got {dynamics!r}")
    n_seeds = suite.seeds if seeds is None else integer("seeds", seeds, minimum=1)
    steps = suite.max_cycles if max_cycles is None else integer("max_cycles", max_cycles, minimum=1)
    workers = default_workers() if workers is None else integer("workers", workers, minimum=1)
    out = None if out_dir is None else check_output_dir(out_dir)
    names = list(DEFAULT_POLICIES if policies is None else policies)
    if not names:
        raise ValueError("give at least one policy")
    resolved, skipped, not_run = resolve_runs(names, suite, dynamics)
    labels = [label for label, _, _ in resolved]
    report = CompareReport(suite, labels, skipped=skipped, warnings=list(skipped.values()), not_run=not_run)
    report.warnings += [f"note: policy {label!r} not run on {', '.join(f'{f!r} ({why})' for f, why in where.items())}"
                        for label, where in not_run.items()]
    cells = suite.all_cells(dynamics, steps)  # every cell's recipe is checked before the first episode
    base = next(iter(cells.values()))
    grids = {name: suite.grid(name, seeds) for name in suite.formations}
    report.settings = {
        "suite": suite.name, "leaders": list(suite.leaders), "starts": list(suite.starts), "seeds": n_seeds,
        "max_cycles": steps, "dt": base.dt, "duration_s": steps * base.dt, "dynamics": dynamics,
        "formations": list(suite.formations),
        "grids": {name: {"leaders": list(g.leaders), "starts": list(g.starts), "seeds": g.seeds}
                  for name, g in grids.items()},
        "terminate_on_collision": base.terminate_on_collision, "policies": labels,
        "privileged": [label for label, _, priv in resolved if priv],
        "not_run": not_run,
    }
    keep = {(suite.main, lead, start) for lead, start in suite.representative}
    jobs = [
        Job(label, spec, priv, lead, start, seed, steps, dynamics, (name, lead, start) in keep and seed == 0, name,
            baselines.policy_neighbours(spec))
        for label, spec, priv in resolved
        for name, lead, start in cells
        if name not in not_run.get(label, {})
        for seed in range(grids[name].seeds)
    ]
    phases = 1 + (out is not None) + (out is not None and plots)
    label = "compare" if ray is False else "compare (ray)"
    bar = ProgressBar(len(jobs), label, enabled=progress, phases=phases)
    if batched is not None and not isinstance(batched, bool):
        raise ValueError(f"batched must be True, False or None (automatic), got {batched!r}")
    if batched and ray is not False:
        raise ValueError("batched=True runs in this process: it cannot be combined with ray")
    if ray is False:
        report.episodes = _run_local(jobs, workers, bar, batched)
        report.executor = {"backend": "local", "workers": min(workers, len(jobs))}
    else:  # extra 'ray': the same jobs as Ray tasks (formation_env/apps/compare_ray.py)

        address = None if ray is True else str(ray)
        report.episodes, report.executor = run_jobs(jobs, address, progress=progress, bar=bar)
        report.settings["executor"] = report.executor
    bar.phase("aggregating")
    report.by_policy = aggregate(report.episodes, ("policy",))
    report.by_policy_formation = aggregate(report.episodes, ("policy", "formation"))
    report.by_policy_leader = aggregate(report.episodes, ("policy", "formation", "leader"))
    report.table = markdown_table(report.by_policy)
    report.formation_table = formation_table(report.by_policy_formation, labels, suite.formations, not_run)
    report.gamma = gamma_table(_main_rows(report), labels, suite.leaders)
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
        f"Suite `{s['suite']}`, {s['duration_s']:g} s episodes, {s['dynamics']} dynamics: {_grid_text(s)}.",
        "",
        *report.warnings,
        *([""] if report.warnings else []),
        "## All formations",
        "",
        report.table,
        "",
        "## Per formation",
        "",
        report.formation_table,
        "",
        TABLE_NOTES,
        "",
        f"## γ̂ per leader program, {report.suite.main} formation (median over starts and seeds)",
        "",
        report.gamma,
        "",
    ]
    md.write_text("\n".join(text))
    files = [md]
    files.append(write_csv(out / "compare_episodes.csv", [ep.row() for ep in report.episodes]))
    files.append(write_csv(out / "compare_policies.csv", report.by_policy))
    files.append(write_csv(out / "compare_policy_leader.csv", report.by_policy_leader))
    files.append(write_csv(out / "compare_policy_formation.csv", report.by_policy_formation))
    data = {
        "settings": s,
        "warnings": report.warnings,
        "skipped": report.skipped,
        "metrics": {key: {"unit": unit, "description": desc} for key, unit, desc in (*METRICS, *GLOBAL_METRICS)},
        "episodes": [ep.row() for ep in report.episodes],
        "aggregate": {"policy": report.by_policy, "policy_formation": report.by_policy_formation,
                      "policy_leader": report.by_policy_leader},
    }
    js = out / "compare_results.json"
    js.write_text(json.dumps(json_safe(data), indent=1, allow_nan=False) + "\n")
    files.append(js)
    return files


def _main_rows(report: CompareReport) -> list[dict[str, Any]]:
    """The policy × leader aggregates of the suite's main formation (the full leader grid)."""
    return [row for row in report.by_policy_leader if row["formation"] == report.suite.main]


def _grid_text(settings: dict[str, Any]) -> str:
    """``triangle: 8 leader programs × 4 starts × 2 seed(s); line: …``."""
    return "; ".join(f"{name}: {len(g['leaders'])} leader programs × {len(g['starts'])} starts × {g['seeds']} seed(s)"
                     for name, g in settings["grids"].items())


def _write_plots(report: CompareReport, out: Path) -> list[Path]:
    suite, labels, privileged = report.suite, report.policies, report.settings["privileged"]
    files = [plot_gamma(_main_rows(report), labels, suite.leaders, out / "gamma_hat.png", privileged)]
    for name in suite.formations:  # one figure of error curves per formation
        grid = suite.grid(name)
        # the paper's start where it applies, else a random one (a formation start with the leader
        # stopped shows nothing)
        start = next((s for s in ("paper_outside", "random") if s in grid.starts), grid.starts[0])
        absent = {label: why[name] for label, why in report.not_run.items() if name in why}
        episodes = [ep for ep in report.episodes if ep.formation == name]
        files.append(plot_errors(episodes, labels, grid.leaders, start, 0, out / f"errors_{name}_{start}.png",
                                 privileged, formation=name, not_run=absent))
    main = [ep for ep in report.episodes if ep.formation == suite.main]
    pairs = [p for p in suite.representative if p[0] in suite.leaders and p[1] in suite.starts]
    for leader, start in pairs:
        if not any(ep.record is not None and ep.leader == leader and ep.start == start for ep in main):
            continue
        files.append(plot_paths(main, labels, leader, start,
                                out / f"trajectories_{leader}_{start}.png", privileged))
    return files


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
            plots=not args.no_plots, ray=args.ray, formations=args.formation,
            batched={"auto": None, "on": True, "off": False}[args.batch],
        )
    except (ValueError, ImportError) as err:
        print(f"formation-env compare: error: {err}", file=sys.stderr)
        return 2
    for line in report.warnings:
        print(line)
    s = report.settings
    print(f"suite {s['suite']}: {len(report.episodes)} episodes of {s['duration_s']:g} s "
          f"({_grid_text(s)}; {len(report.policies)} policies), {s['dynamics']} dynamics")
    print()
    print(report.table)
    print()
    print("per formation:")
    print(report.formation_table)
    print()
    print(TABLE_NOTES)
    print()
    print(f"γ̂ per leader program, {report.suite.main} formation (median):")
    print(report.gamma)
    print()
    if report.cleared:
        print(f"cleared {len(report.cleared)} file(s) of an earlier comparison from {Path(args.out)}")
    for path in report.files:
        print(f"wrote {path}")

    print(describe(report.executor))
    print(f"done in {report.elapsed:.1f} s")
    return 0


__all__ = [
    "LEADERS",
    "Episode",
    "Job",
    "make_env",
    "run_job",
    "json_safe",
    "write_csv",
    "CompareReport",
    "DEFAULT_OUT",
    "DEFAULT_POLICIES",
    "DEFAULT_WORKERS",
    "OWNED_FILES",
    "PolicyChoice",
    "STARTS",
    "SUITES",
    "Suite",
    "TABLE_COLUMNS",
    "TABLE_NOTES",
    "add_arguments",
    "aggregate",
    "default_workers",
    "gamma_table",
    "load_policy",
    "markdown_table",
    "parse_policy",
    "plot_errors",
    "plot_gamma",
    "plot_paths",
    "policy_spec",
    "resolve_policies",
    "resolve_runs",
    "formation_table",
    "Grid",
    "OTHER_GRID",
    "run_compare",
    "run_from_args",
]
