"""The reproduction of the paper's scenarios: files written, the analytic equilibrium, the checks."""

import csv
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from formation_env.apps import paper
from formation_env.apps.cli import main as cli_main
from formation_env.apps.plotting import EpisodeRecord

ROOT = Path(__file__).resolve().parents[1]
AGENTS = ("follower_1", "follower_2")


@pytest.fixture(scope="module")
def short_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    return paper.run_paper(out, dynamics=("kinematic",), steps=300, progress=False)


def _not_blank(path: Path) -> None:
    image = np.asarray(Image.open(path).convert("RGB")).astype(np.int64)
    assert image.shape[0] > 300 and image.shape[1] > 300
    colours = (image[..., 0] << 16) | (image[..., 1] << 8) | image[..., 2]
    assert len(np.unique(colours)) > 20  # lines, discs, text: not one colour
    assert (image < 128).any(axis=2).mean() > 0.005  # some dark ink on the white page


def test_run_paper_writes_every_figure(short_report):
    names = sorted(p.name for p in short_report.figures)
    assert names == sorted(
        ["fig12_outside_kinematic.png", "fig13_inside_kinematic.png", "fig14_errors_kinematic.png",
         "leader_stopped_V_kinematic.png"]
    )
    for path in short_report.figures:
        assert path.exists()
        _not_blank(path)


def test_run_paper_writes_the_table_with_every_row(short_report):
    md = short_report.table_md.read_text(encoding="utf-8")
    with open(short_report.table_csv, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(short_report.rows) == len(rows) == len(paper.SCENARIOS) * len(AGENTS)
    keys = {(r["scenario"], r["dynamics"], r["follower"]) for r in rows}
    assert keys == {(s.name, "kinematic", a) for s in paper.SCENARIOS for a in AGENTS}
    for scenario in paper.SCENARIOS:
        for agent in AGENTS:
            assert f"| {scenario.name} | {scenario.init} | {scenario.leader} | kinematic | {agent} |" in md
    for row in rows:
        for name in ("final_error", "peak_error", "steady_error", "min_distance"):
            assert math.isfinite(float(row[name])) and float(row[name]) >= 0.0
        assert int(row["switches"]) >= 0 and row["functions"]
    # the checks are in the file too, one line each
    for check in short_report.checks:
        assert f"**{check.status}** ({check.label}) {check.name}" in md
    assert paper.summary_line(short_report.checks) in md


def test_run_records_are_aligned_and_use_the_paper_functions(short_report):
    run = short_report.runs["inside", "kinematic"]
    T = run.record.n_steps
    assert T == 301 and run.steps == 300
    assert run.V.shape == run.min_distance.shape == run.switches.shape == (T, 2)
    assert all(len(a) == T for a in run.active)
    assert run.functions_used(1) == ["one"]
    assert set(run.functions_used(2)) <= {"inside", "outside"}
    assert np.isclose(run.t[-1], 15.0)
    assert run.body_radius == paper.PAPER_BODY_RADIUS


def test_pymunk_only_skips_the_kinematic_checks(tmp_path):
    report = paper.run_paper(tmp_path, dynamics="pymunk", steps=30, progress=False,
                             scenarios=paper.SCENARIOS[2:3])
    labels = {(c.label, c.status) for c in report.checks}
    assert ("a", "SKIP") in labels
    assert any(c.label == "b" and c.status == "SKIP" for c in report.checks)  # no circle run
    assert [p.name for p in report.figures] == ["leader_stopped_V_pymunk.png"]


def test_equilibrium_solves_both_equations_for_the_paper():
    eq = paper.paper_equilibrium()
    r1, r2 = paper.equilibrium_residuals(eq.l, eq.psi, eq.l_des, eq.psi_des, 0.14, 0.1, 0.1)
    assert abs(r1) < 1e-10 and abs(r2) < 1e-10
    assert max(map(abs, eq.residuals)) < 1e-10
    assert eq.l_des == pytest.approx(0.5, abs=1e-3) and eq.psi_des == pytest.approx(5 * math.pi / 6, abs=1e-3)
    assert eq.error == pytest.approx(0.026, abs=1e-3)
    law_of_cosines = math.sqrt(eq.l**2 + eq.l_des**2 - 2 * eq.l * eq.l_des * math.cos(eq.psi - eq.psi_des))
    assert eq.error == pytest.approx(law_of_cosines, rel=1e-12)


@pytest.mark.parametrize(
    "l_des, psi_des, a1, v0, omega0, k1, k2, ka",
    [
        (0.5, 2.618, 0.14, 0.1, 0.1, 3, 3, 0.05),
        (0.8, -2.0, 0.2, 0.2, -0.3, 1.5, 4, 0.1),
        (0.4, 3.0, 0.1, 0.0, 0.0, 3, 3, 0),
    ],
)
def test_equilibrium_residuals_vanish(l_des, psi_des, a1, v0, omega0, k1, k2, ka):
    eq = paper.lfs_equilibrium(l_des, psi_des, a1, v0, omega0, k1, k2, ka)
    r1, r2 = paper.equilibrium_residuals(eq.l, eq.psi, l_des, psi_des, a1, v0, omega0, k1, k2, ka)
    assert abs(r1) < 1e-10 and abs(r2) < 1e-10 and eq.l > a1
    if v0 == 0.0 and omega0 == 0.0:
        assert eq.error == pytest.approx(0.0, abs=1e-12)


# --- checks on synthetic runs ----------------------------------------------------------------
def _synthetic_run(scenario, dynamics, error, V=None, min_distance=0.5, active=None, switches=None):
    """A PaperRun with the given (T, 2) errors (m) and (T, 2) active V; poses all at rest."""
    error = np.asarray(error, dtype=float)
    T = error.shape[0]
    t = np.arange(T) * 0.05
    poses = np.zeros((T, 3, 3))
    poses[:, 1, 0], poses[:, 2, 0] = -0.5, -1.0
    record = EpisodeRecord(t, poses, np.zeros((T, 2, 2)), error, error, ((0,), (0, 1)), 0.04, 0.05)
    V = np.zeros((T, 2)) if V is None else np.asarray(V, dtype=float)
    active = active or [["one"] * T, ["outside"] * T]
    return paper.PaperRun(
        scenario=paper.SCENARIO_BY_NAME[scenario],
        dynamics=dynamics,
        record=record,
        min_distance=np.full((T, 2), min_distance),
        V=V,
        V_functions=[{}, {}],
        active=active,
        switches=np.zeros((T, 2), dtype=int) if switches is None else switches,
        agents=AGENTS,
        body_radius=0.05,
        steps=T - 1,
    )


def _by_name(checks):
    return {c.name: c for c in checks}


def test_checks_fail_on_a_bad_synthetic_run():
    T = 801  # 40 s
    ramp = np.linspace(0.2, 0.1, T)
    error = np.stack([ramp, ramp], axis=1)  # still moving in the last 20 s, never zero
    V = np.stack([ramp, ramp], axis=1)
    V[400, 1] += 1e-3  # one rise without a switch
    runs = {
        ("outside_stop", "kinematic"): _synthetic_run("outside_stop", "kinematic", error, V, min_distance=0.09),
        ("outside", "kinematic"): _synthetic_run("outside", "kinematic", error + 0.1),
    }
    checks = _by_name(paper.evaluate_checks(runs))
    assert checks["outside_stop, kinematic: error → 0"].status == "FAIL"
    assert checks["outside_stop, kinematic: V never rises"].status == "FAIL"
    assert "follower_2 max rise 0.000875" in checks["outside_stop, kinematic: V never rises"].measured
    assert checks["inside_stop, kinematic: error → 0"].status == "SKIP"  # not run
    assert checks["outside, kinematic: follower_1 steady error"].status == "FAIL"
    assert checks["outside_stop, kinematic: no collision"].status == "FAIL"
    assert "0.0900" in checks["outside_stop, kinematic: no collision"].measured
    assert checks["outside, kinematic: no collision"].status == "PASS"
    assert checks["outside_stop, kinematic: error settles"].status == "FAIL"
    lines = [c.line() for c in checks.values()]
    assert any(line.startswith("FAIL") for line in lines) and "FAIL" in paper.summary_line(list(checks.values()))


def test_checks_pass_on_a_good_synthetic_run_and_rises_at_switches_do_not_count():
    T = 801
    decay = 0.3 * np.exp(-np.arange(T) * 0.2)
    error = np.stack([decay, decay], axis=1) * 1e-6
    V = np.stack([decay, decay], axis=1)
    active = [["one"] * T, ["outside"] * 100 + ["inside"] * (T - 100)]
    V[100, 1] = 5.0  # the new function is larger right at the switch: allowed
    V[100:, 1] = np.minimum(V[100:, 1], 5.0 * np.exp(-np.arange(T - 100) * 0.2))
    switches = np.zeros((T, 2), dtype=int)
    switches[100:, 1] = 1
    eq = paper.paper_equilibrium()
    steady = np.full((T, 2), eq.error)
    runs = {
        ("outside_stop", "kinematic"): _synthetic_run("outside_stop", "kinematic", error, V, active=active,
                                                      switches=switches),
        ("inside", "kinematic"): _synthetic_run("inside", "kinematic", steady),
    }
    run = runs["outside_stop", "kinematic"]
    assert run.max_V_rise(2) <= 0.0
    assert run.functions_used(2) == ["outside", "inside"]
    checks = _by_name(paper.evaluate_checks(runs, eq))
    for name in ("outside_stop, kinematic: error → 0", "outside_stop, kinematic: V never rises",
                 "inside, kinematic: follower_1 steady error", "outside_stop, kinematic: error settles",
                 "inside, kinematic: no collision"):
        assert checks[name].status == "PASS", checks[name].line()
    rows = paper.rows_of(run)
    assert rows[1].switches == 1 and rows[1].functions == "V2out+V2in"


# --- command lines -------------------------------------------------------------------------
def test_cli_reproduce_paper(tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli_main(["reproduce-paper", "--out", str(out), "--steps", "20", "--dynamics", "kinematic", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "checks" in text and "FAIL" in text  # 1 s runs cannot settle: failing checks, exit code 0 all the same
    assert (out / "paper_table.md").exists() and (out / "paper_table.csv").exists()
    assert len(list(out.glob("*.png"))) == 4


def test_a_rerun_clears_the_earlier_figures_and_the_bar_ends_last(tmp_path, capsys):
    args = ["reproduce-paper", "--out", str(tmp_path), "--steps", "10", "--dynamics", "kinematic"]
    (tmp_path / "fig12_outside_pymunk.png").write_bytes(b"an earlier run's figure")
    (tmp_path / "mine.txt").write_text("kept")
    assert cli_main(args) == 0
    captured = capsys.readouterr()
    assert f"cleared 1 file(s) of an earlier run from {tmp_path}" in captured.out
    assert not (tmp_path / "fig12_outside_pymunk.png").exists() and (tmp_path / "mine.txt").exists()
    frames = [f.rstrip() for f in captured.err.replace("\n", "\r").split("\r") if f.strip()]
    full = "[" + "#" * 30 + "]"
    assert [i for i, f in enumerate(frames) if full in f] == [len(frames) - 1]  # 100 % only at the end
    notes = [f.split("  ")[-1] for f in frames if "…" in f]
    assert notes == ["checking …", f"plotting into {tmp_path} …", "writing tables …"]


def test_benchmark_script_wraps_the_library(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("reproduce_paper", ROOT / "benchmarks" / "reproduce_paper.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "bench"
    assert module.main(["--out", str(out), "--steps", "10", "--dynamics", "pymunk", "--quiet"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert len(list(out.glob("*pymunk.png"))) == 4


def test_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="dynamics"):
        paper.run_paper(tmp_path, dynamics=("box2d",), steps=10, progress=False)
    with pytest.raises(ValueError, match="steps"):
        paper.run_paper(tmp_path, steps=0, progress=False)
    with pytest.raises(SystemExit):
        cli_main(["reproduce-paper", "--dynamics", "box2d"])


# --- the full reproduction --------------------------------------------------------------------
def test_full_reproduction_meets_every_expectation_of_the_spec(tmp_path):
    report = paper.run_paper(tmp_path, steps=1200, progress=False)
    for check in report.checks:
        assert check.status == "PASS", check.line()
    # follower 2's V may rise while follower 1 still moves (Fig. 12 start): the check counts
    # only steps with its parents at rest, and there are many
    run = report.runs["outside_stop", "kinematic"]
    assert run.parents_at_rest(2).sum() > 1000 > (~run.parents_at_rest(2)).sum() > 5
    assert report.equilibrium.error == pytest.approx(0.0255, abs=5e-4)
