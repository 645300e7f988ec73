"""``formation-env compare`` on the quick suite: tables, files, workers, errors, the CLI."""

import csv
import json
import math
import os
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

import baselines
from formation_env import leader_follower_v0
from formation_env.apps import compare
from formation_env.apps import jobs as jobs_module
from formation_env.apps.cli import main
from formation_env.apps.compare import batched as batched_module
from formation_env.leaders import LeaderChoice
from formation_env.metrics import METRICS

POLICIES = ["nf", "ll+ff", "zero", "random"]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    return compare.run_compare(POLICIES, suite="quick", out_dir=out, workers=1, progress=False), out


def _rows(table):
    return [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| policy")]


def test_the_table_has_a_row_per_policy_and_a_column_per_metric(report):
    report, _ = report
    rows = _rows(report.table)
    assert [r.split("|")[1].strip() for r in rows] == ["nf", "ll+ff (privileged)", "zero", "random"]
    header = report.table.splitlines()[0]
    for title in ("mean error", "peak error", "steady error", "settling time", "γ̂", "decay rate", "collisions",
                  "min separation", "effort", "time saturated"):
        assert title in header
    assert all(r.count("|") == header.count("|") for r in rows)
    quick = compare.SUITES["quick"]
    assert len(report.episodes) == len(POLICIES) * len(quick.leaders) * len(quick.starts) * quick.seeds


def test_metrics_make_sense_on_the_quick_suite(report):
    report, _ = report
    rows = {r["policy"]: r for r in report.by_policy}
    assert rows["nf"]["steady_error_mean"] < 0.05 < rows["zero"]["steady_error_mean"]
    assert rows["nf"]["gamma_hat_median"] < rows["zero"]["gamma_hat_median"]
    assert rows["ll+ff"]["privileged"] and not rows["nf"]["privileged"]
    assert rows["zero"]["effort_mean"] == 0.0 and rows["random"]["effort_mean"] > 0.1
    stopped = [ep for ep in report.episodes if ep.leader == "stop"]
    assert stopped and all(math.isnan(ep.metrics["gamma_hat"]) for ep in stopped)
    cells = {(r["policy"], r["leader"]) for r in report.by_policy_leader}
    assert cells == {(p, lead) for p in POLICIES for lead in compare.SUITES["quick"].leaders}


def test_csv_json_and_png_files_are_written(report):
    report, out = report
    names = {p.name for p in report.files}
    assert {"compare_table.md", "compare_episodes.csv", "compare_policies.csv", "compare_policy_leader.csv",
            "compare_results.json", "gamma_hat.png", "errors_triangle_paper_outside.png",
            "compare_policy_formation.csv",
            "trajectories_circle_0.1_paper_outside.png"} <= names
    assert all(p.exists() and p.parent == out for p in report.files)
    episodes = list(csv.DictReader(open(out / "compare_episodes.csv")))
    assert len(episodes) == len(report.episodes)
    assert {key for key, _, _ in METRICS} <= set(episodes[0])
    per_policy = list(csv.DictReader(open(out / "compare_policies.csv")))
    assert [r["policy"] for r in per_policy] == POLICIES

    def no_nan(token):
        raise AssertionError(f"non-standard JSON constant {token}")

    data = json.loads((out / "compare_results.json").read_text(), parse_constant=no_nan)
    assert data["settings"]["policies"] == POLICIES and data["settings"]["privileged"] == ["ll+ff"]
    assert len(data["episodes"]) == len(report.episodes) and len(data["aggregate"]["policy"]) == len(POLICIES)
    for name in names:
        if name.endswith(".png"):
            image = np.asarray(Image.open(out / name).convert("RGB"))
            assert image.shape[0] > 300 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50


def _same(a, b):
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def test_two_workers_give_the_same_results_as_one(tmp_path):
    kwargs = dict(suite="quick", max_cycles=220, progress=False, plots=False)
    one = compare.run_compare(POLICIES, out_dir=tmp_path / "one", workers=1, **kwargs)
    two = compare.run_compare(POLICIES, out_dir=tmp_path / "two", workers=2, **kwargs)
    assert len(one.episodes) == len(two.episodes)
    for a, b in zip(one.episodes, two.episodes):
        assert (a.policy, a.leader, a.start, a.seed) == (b.policy, b.leader, b.start, b.seed)
        assert a.metrics.keys() == b.metrics.keys()
        assert all(_same(a.metrics[k], b.metrics[k]) for k in a.metrics)
        np.testing.assert_array_equal(a.error, b.error)
    for name in ("compare_episodes.csv", "compare_policies.csv", "compare_results.json"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    assert one.table == two.table


def test_an_unknown_policy_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ValueError, match="unknown policy 'telepathy'"):
        compare.run_compare(["nf", "telepathy"], suite="quick", out_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="no learned policy at"):
        compare.run_compare([str(tmp_path / "missing.npz")], suite="quick", out_dir=tmp_path, progress=False)
    assert main(["compare", "--suite", "quick", "--policy", "telepathy", "--out", str(tmp_path), "--quiet"]) == 2
    assert "unknown policy 'telepathy'" in capsys.readouterr().err
    for bad in (dict(seeds=0), dict(workers=0), dict(max_cycles=-1), dict(suite="huge"), dict(dynamics="magic")):
        with pytest.raises(ValueError):
            compare.run_compare(["zero"], out_dir=None, progress=False, **{"suite": "quick", **bad})


def test_a_missing_learned_policy_is_skipped_with_a_warning(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(baselines, "SHIPPED_POLICY", tmp_path / "nowhere" / "ppo_triangle.npz")
    report = compare.run_compare(["learned", "zero"], suite="quick", max_cycles=20, out_dir=tmp_path,
                                 progress=False, plots=False)
    assert report.policies == ["zero"] and "learned" in report.skipped
    assert any("skipping policy 'learned'" in w and "nowhere" in w for w in report.warnings)
    assert "skipping policy 'learned'" in (tmp_path / "compare_table.md").read_text()
    assert json.loads((tmp_path / "compare_results.json").read_text())["skipped"]["learned"]
    with pytest.raises(ValueError, match="no policy left"):
        compare.run_compare(["learned"], suite="quick", out_dir=None, progress=False)
    args = ["compare", "--suite", "quick", "--policy", "learned", "--policy", "zero", "--max-cycles", "20",
            "--out", str(tmp_path / "cli"), "--quiet", "--no-plots", "--workers", "1"]
    assert main(args) == 0
    assert "warning: skipping policy 'learned'" in capsys.readouterr().out


def test_the_cli_runs_the_quick_suite(tmp_path, capsys):
    args = ["compare", "--suite", "quick", "--policy", "nf", "--policy", "ll+ff", "--seconds", "11",
            "--out", str(tmp_path), "--quiet", "--workers", "1"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "| nf |" in text and "| ll+ff (privileged) |" in text and "γ̂" in text
    assert "episodes of 11 s" in text and f"wrote {tmp_path / 'gamma_hat.png'}" in text
    episodes = list(csv.DictReader(open(tmp_path / "compare_episodes.csv")))
    assert {int(r["steps"]) for r in episodes} == {220}


# --- labels, reruns, progress, the global error, workers ------------------------------------------
def _two_runs(tmp_path):
    paths = []
    for run in ("a", "b"):
        (tmp_path / "runs" / run).mkdir(parents=True)
        paths.append(str(tmp_path / "runs" / run / "policy.npz"))
        shutil.copy(baselines.SHIPPED_POLICY, paths[-1])
    return paths


def test_policy_files_with_one_stem_are_labelled_by_their_run_folder(tmp_path):
    a, b = _two_runs(tmp_path)
    quick = compare.SUITES["quick"]
    resolved, _ = compare.resolve_policies([a, b, "nf"], quick, "pymunk")
    assert [(label, spec) for label, spec, _ in resolved] == [("a", a), ("b", b), ("nf", "nf")]
    resolved, _ = compare.resolve_policies([f"ppo={a}", f"ppo2={b}"], quick, "pymunk")
    assert [label for label, _, _ in resolved] == ["ppo", "ppo2"]
    resolved, _ = compare.resolve_policies([a], quick, "pymunk")
    assert [label for label, _, _ in resolved] == ["policy"]  # no clash: the stem
    with pytest.raises(ValueError, match="two policies are labelled 'x'.*LABEL=NAME_OR_PATH"):
        compare.resolve_policies([f"x={a}", "x=nf"], quick, "pymunk")
    with pytest.raises(ValueError, match="two policies are labelled 'nf'"):
        compare.resolve_policies(["nf", "nf"], quick, "pymunk")


def test_the_cli_labels_policies(tmp_path, capsys):
    a, b = _two_runs(tmp_path)
    args = ["compare", "--suite", "quick", "--policy", a, "--policy", f"mine={b}", "--max-cycles", "10",
            "--out", str(tmp_path / "out"), "--quiet", "--no-plots", "--workers", "1"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "| a |" in text and "| mine |" in text


@pytest.mark.parametrize("text, expected", [
    ("nf", compare.PolicyChoice("nf")),
    ("ppo=runs/a/policy.npz", compare.PolicyChoice("runs/a/policy.npz", "ppo")),
    ("runs/a=b/policy.npz", compare.PolicyChoice("runs/a=b/policy.npz")),  # '=' in a folder name
    ("x.npz=y.npz", compare.PolicyChoice("x.npz=y.npz")),
])
def test_parse_policy(text, expected):
    assert compare.parse_policy(text) == expected


@pytest.mark.parametrize("text", ["", "=nf", "ppo="])
def test_parse_policy_refuses_empty_parts(text):
    with pytest.raises(ValueError, match="--policy"):
        compare.parse_policy(text)


def test_a_rerun_clears_the_earlier_results_and_nothing_else(tmp_path, capsys):
    base = ["compare", "--suite", "quick", "--policy", "zero", "--max-cycles", "10", "--out", str(tmp_path),
            "--quiet", "--workers", "1"]
    (tmp_path / "notes.md").write_text("mine")
    assert main(base) == 0
    first = capsys.readouterr().out
    assert "cleared" not in first and (tmp_path / "gamma_hat.png").exists()
    assert main([*base, "--no-plots"]) == 0
    second = capsys.readouterr().out
    assert f"cleared 9 file(s) of an earlier comparison from {tmp_path}" in second
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["notes.md", "compare_table.md", "compare_episodes.csv", "compare_policies.csv",
         "compare_policy_leader.csv", "compare_policy_formation.csv", "compare_results.json"])


def test_the_progress_bar_covers_the_phases_after_the_episodes(tmp_path, capsys):
    compare.run_compare(["zero"], suite="quick", max_cycles=10, out_dir=tmp_path, workers=1, progress=True)
    err = capsys.readouterr().err
    frames = err.replace("\n", "\r").split("\r")
    frames = [f for f in frames if f.strip()]
    full = "[" + "#" * 30 + "]"
    first_full = next(i for i, f in enumerate(frames) if full in f)
    assert first_full == len(frames) - 1 and "done" in frames[-1]  # 100 % only once all is written
    notes = [f for f in frames if "…" in f]
    phases = ["aggregating …", f"writing tables to {tmp_path} …", "plotting …"]
    assert [n.rstrip().split("  ")[-1] for n in notes] == phases
    assert "4/4" in notes[0]  # the episodes are done when the phases start


def test_progress_bar_unit():
    from formation_env.apps.rollout import ProgressBar

    bar = ProgressBar(4, "x", enabled=True, phases=2)
    bar.update(4)
    assert bar._done == 4 < bar.total == 6
    bar.phase("a")
    bar.phase("b")
    assert bar._done == 5
    bar.close()
    assert bar._done == 6


def test_the_table_and_files_carry_the_global_error(report):
    report, out = report
    header = report.table.splitlines()[0]
    assert "mean global error (m)" in header and "steady global error (m)" in header
    episodes = list(csv.DictReader(open(out / "compare_episodes.csv")))
    assert {"global_mean_error", "global_peak_error", "global_steady_error"} <= set(episodes[0])
    for ep in report.episodes:
        assert ep.global_error is not None and ep.global_error.shape == ep.error.shape
        assert ep.metrics["global_peak_error"] == pytest.approx(float(ep.global_error.max()))
    # follower 1's parent is the leader (its two errors agree), follower 2 inherits follower 1's error
    zero = [ep for ep in report.episodes if ep.policy == "zero" and ep.start == "paper_outside"]
    assert all(ep.metrics["global_mean_error"] != ep.metrics["mean_error"] for ep in zero)
    assert "Global errors are ‖x̃_g‖" in compare.TABLE_NOTES


def test_workers_default_to_the_cores(tmp_path):
    report = compare.run_compare(["zero"], suite="quick", max_cycles=5, out_dir=None, progress=False)
    assert report.executor == {"backend": "local", "workers": min(compare.default_workers(), 4)}
    assert compare.default_workers() == len(os.sched_getaffinity(0))


def test_the_timing_benchmark_runs_serial_and_parallel_alike(capsys, monkeypatch):
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "benchmarks"
    monkeypatch.syspath_prepend(str(root))
    spec = importlib.util.spec_from_file_location("compare_time", root / "compare_time.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--quick", "--workers", "2", "--max-cycles", "10"]) == 0
    text = capsys.readouterr().out
    assert "| episode tables identical | yes |" in text and "speed-up serial / parallel" in text
    assert "| 2 | 16 |" in text and text.count("| yes |") == 2  # the kinematic suite batched, the same figures
    with pytest.raises(SystemExit):
        module.main(["--quick", "--workers", "1"])


# --- formations -------------------------------------------------------------------------------------
def test_the_default_suite_covers_every_preset():
    from formation_env.formation import PRESETS

    suite = compare.SUITES["default"]
    assert set(suite.formations) == set(PRESETS.names()) and suite.main == "triangle"
    cells = suite.all_cells()
    assert {name for name, _, _ in cells} == set(PRESETS.names())
    # the main formation runs the full grid, the others the smaller one
    assert {(lead, s) for name, lead, s in cells if name == "triangle"} == {
        (lead, s) for lead in compare.LEADERS for s in compare.STARTS}
    for name in PRESETS.names():
        cell = next(c for (f, _, _), c in cells.items() if f == name)
        assert cell.make_env().spec.formation.name == name


def _jobs_of(monkeypatch, suite, policies, **kwargs):
    """The jobs ``run_compare`` would run (captured instead of run)."""
    seen = []

    def fake(jobs, workers, progress, offset=0):
        seen.extend(jobs)
        return [compare.run_job(j) for j in jobs[:0]]

    monkeypatch.setattr(compare, "_run_all", fake)
    report = compare.run_compare(policies, suite=suite, out_dir=None, progress=False, plots=False, **kwargs)
    return seen, report


def test_every_preset_appears_in_the_default_suites_jobs_and_learned_only_on_its_own(monkeypatch):
    from formation_env.formation import PRESETS

    jobs, report = _jobs_of(monkeypatch, "default", ["nf", "learned"])
    assert {j.formation for j in jobs if j.policy == "nf"} == set(PRESETS.names())
    assert {j.formation for j in jobs if j.policy == "learned"} == {"triangle"}
    assert set(report.not_run["learned"]) == set(PRESETS.names()) - {"triangle"}
    assert all("trained on 'triangle'" in why for why in report.not_run["learned"].values())
    assert "nf" not in report.not_run
    triangle = [j for j in jobs if j.policy == "nf" and j.formation == "triangle"]
    assert len(triangle) == len(compare.LEADERS) * len(compare.STARTS) * 2
    column = [j for j in jobs if j.policy == "nf" and j.formation == "column"]
    assert len(column) == len(compare.OTHER_GRID.leaders) * len(compare.OTHER_GRID.starts) * compare.OTHER_GRID.seeds
    assert all(j.recipe().make_env().spec.formation.name == j.formation for j in jobs[:: max(1, len(jobs) // 7)])


def test_formation_option_selects_formations(monkeypatch):
    jobs, report = _jobs_of(monkeypatch, "default", ["nf"], formations=["diamond", "column"])
    assert {j.formation for j in jobs} == {"column", "diamond"}
    assert report.settings["formations"] == ["column", "diamond"]  # the suite's order
    with pytest.raises(ValueError, match="unknown formation 'hexagon'.*triangle"):
        compare.run_compare(["nf"], formations=["hexagon"], out_dir=None, progress=False)
    with pytest.raises(ValueError, match="no formation 'column'.*triangle"):
        compare.run_compare(["nf"], suite="quick", formations=["column"], out_dir=None, progress=False)
    with pytest.raises(ValueError, match="list of preset names"):
        compare.run_compare(["nf"], formations="column", out_dir=None, progress=False)


def test_a_learned_policy_on_none_of_its_formations_is_a_clear_error():
    with pytest.raises(ValueError, match="'learned' runs on none of the formations.*'triangle'"):
        compare.run_compare(["learned"], formations=["wedge"], out_dir=None, progress=False)


def _tiny_suite():
    return compare.Suite("tiny", ("stop",), ("formation",), 1, 20, (), ("triangle", "column"),
                         compare.Grid(("circle_0.1",), ("random",), 1))


def test_the_per_formation_table_marks_where_learned_was_not_run(tmp_path, capsys):
    report = compare.run_compare(["nf", "learned"], suite=_tiny_suite(), out_dir=tmp_path, workers=1,
                                 progress=False)
    assert [(e.policy, e.formation) for e in report.episodes] == [
        ("nf", "triangle"), ("nf", "column"), ("learned", "triangle")]
    lines = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in _rows(report.formation_table)}
    assert set(lines) == {("nf", "triangle"), ("nf", "column"), ("learned", "triangle"), ("learned", "column")}
    assert "not run (trained on 'triangle')" in lines[("learned", "column")]
    assert "not run" not in lines[("nf", "column")]
    text = (tmp_path / "compare_table.md").read_text()
    assert "not run (trained on 'triangle')" in text and "## Per formation" in text
    rows = list(csv.DictReader(open(tmp_path / "compare_episodes.csv")))
    assert [(r["policy"], r["formation"], r["leader"]) for r in rows] == [
        ("nf", "triangle", "stop"), ("nf", "column", "circle_0.1"), ("learned", "triangle", "stop")]
    per = list(csv.DictReader(open(tmp_path / "compare_policy_formation.csv")))
    assert [(r["policy"], r["formation"], r["n_episodes"]) for r in per] == [
        ("nf", "triangle", "1"), ("nf", "column", "1"), ("learned", "triangle", "1")]
    data = json.loads((tmp_path / "compare_results.json").read_text())
    assert data["settings"]["not_run"] == {"learned": {"column": "trained on 'triangle'"}}
    assert data["settings"]["grids"]["column"] == {"leaders": ["circle_0.1"], "starts": ["random"], "seeds": 1}
    assert {ep["formation"] for ep in data["episodes"]} == {"triangle", "column"}
    assert (tmp_path / "errors_triangle_formation.png").exists() and (tmp_path / "errors_column_random.png").exists()
    assert all("formation" in r for r in report.by_policy_leader)


def test_the_cli_selects_formations_and_reports_them(tmp_path, capsys):
    base = ["compare", "--policy", "nf", "--policy", "learned", "--formation", "line", "--formation", "triangle",
            "--seconds", "0.5", "--seeds", "1", "--out", str(tmp_path), "--quiet", "--no-plots", "--workers", "1"]
    assert main(base) == 0
    out = capsys.readouterr().out
    assert "per formation:" in out and "| learned | line | not run (trained on 'triangle')" in out
    assert "triangle: 8 leader programs × 4 starts × 1 seed(s); line: 3 leader programs × 2 starts × 1 seed(s)" in out
    with pytest.raises(SystemExit) as exit_info:
        main([*base, "--formation", "hexagon"])
    assert exit_info.value.code == 2 and "invalid choice: 'hexagon'" in capsys.readouterr().err


def test_serial_equals_parallel_across_formations(tmp_path):
    kwargs = dict(suite=_tiny_suite(), progress=False, plots=False)
    one = compare.run_compare(["nf", "random"], out_dir=tmp_path / "one", workers=1, **kwargs)
    two = compare.run_compare(["nf", "random"], out_dir=tmp_path / "two", workers=2, **kwargs)
    assert [(e.policy, e.formation, e.leader) for e in one.episodes] == [
        (e.policy, e.formation, e.leader) for e in two.episodes]
    for a, b in zip(one.episodes, two.episodes):
        np.testing.assert_array_equal(a.error, b.error)
        np.testing.assert_array_equal(a.global_error, b.global_error)
    for name in ("compare_episodes.csv", "compare_policy_formation.csv", "compare_results.json"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    assert one.formation_table == two.formation_table


@given(st.lists(st.sampled_from(("triangle", "line", "column", "wedge", "diamond")), min_size=1, max_size=5,
                unique=True))
@settings(max_examples=25, deadline=None)
def test_select_keeps_every_chosen_formation_on_its_grid(chosen):
    suite = compare.SUITES["default"]
    picked = suite.select(chosen)
    assert set(picked.formations) == set(chosen)
    assert list(picked.formations) == [f for f in suite.formations if f in chosen]
    for name in chosen:
        assert picked.grid(name) == suite.grid(name)
    assert {f for f, _, _ in picked.all_cells()} == set(chosen)


def _relabelled(tmp_path, formation):
    """The shipped policy's file, recording ``formation`` as the one it was trained on."""
    import numpy as _np

    with _np.load(baselines.SHIPPED_POLICY) as z:
        arrays = {k: z[k] for k in z.files}
    env = json.loads(str(arrays["env_json"]))
    env["formation"] = formation
    arrays["env_json"] = _np.array(json.dumps(env))
    path = tmp_path / f"on_{formation}.npz"
    _np.savez(path, **arrays)
    return str(path)


@pytest.mark.parametrize("formation", ["wedge", "line"])
def test_a_policy_file_runs_only_on_the_formation_it_records(tmp_path, monkeypatch, formation):
    # a file of another size (wedge: 4 followers) is told apart from a broken one by what it records
    path = _relabelled(tmp_path, formation)
    resolved, skipped, not_run = compare.resolve_runs([f"mine={path}"], compare.SUITES["default"], "pymunk")
    assert [label for label, _, _ in resolved] == ["mine"] and not skipped
    assert set(not_run["mine"]) == set(compare.SUITES["default"].formations) - {formation}
    assert all(why == f"trained on {formation!r}" for why in not_run["mine"].values())
    with pytest.raises(ValueError, match=f"runs on none of the formations.*trained on {formation!r}"):
        compare.resolve_runs([path], compare.SUITES["quick"], "pymunk")


# --- the kinematic suite batched ------------------------------------------------------------------


def _figures(rows):
    """Every number of aggregate rows, by (row keys, column)."""
    return {(tuple(str(r.get(k)) for k in ("policy", "formation", "leader")), key): value
            for r in rows for key, value in r.items()
            if isinstance(value, (int, float)) and not isinstance(value, bool)}


def _assert_same_report(a, b):
    assert [(e.policy, e.formation, e.leader, e.start, e.seed, e.steps, e.terminated) for e in a.episodes] == \
        [(e.policy, e.formation, e.leader, e.start, e.seed, e.steps, e.terminated) for e in b.episodes]
    for x, y in zip(a.episodes, b.episodes):
        assert x.metrics.keys() == y.metrics.keys()
        for key in x.metrics:
            np.testing.assert_allclose(x.metrics[key], y.metrics[key], rtol=1e-9, atol=1e-9, err_msg=key)
        np.testing.assert_allclose(x.error, y.error, rtol=0, atol=1e-9)
        np.testing.assert_allclose(x.global_error, y.global_error, rtol=0, atol=1e-9)
    for rows_a, rows_b in ((a.by_policy, b.by_policy), (a.by_policy_formation, b.by_policy_formation),
                           (a.by_policy_leader, b.by_policy_leader)):
        fa, fb = _figures(rows_a), _figures(rows_b)
        assert fa.keys() == fb.keys() and fa
        for key in fa:
            np.testing.assert_allclose(fa[key], fb[key], rtol=1e-9, atol=1e-9, err_msg=str(key))


def test_the_kinematic_suite_batched_gives_the_serial_results(monkeypatch):
    """nf and the learned policy batched through the vector env (two formations, two seeds, the
    learned one only on its triangle), ll and lpsi (Desai's laws, no batch form) per episode: every
    episode's metrics and series and every aggregate figure within 1e-9 of the per-episode run."""
    groups = []
    real = compare.run_group
    monkeypatch.setattr(compare, "run_group",
                        lambda group, progress=None: groups.append(group) or real(group, progress))
    suite = compare.Suite("small", ("stop", "random"), ("random", "paper_outside"), 2, 60,
                          representative=(("random", "paper_outside"),), formations=("triangle", "wedge"),
                          other=compare.Grid(("circle_0.1", "random"), ("random",), 2))
    kwargs = dict(suite=suite, dynamics="kinematic", out_dir=None, workers=1, progress=False, plots=False)
    policies = ["nf", "learned", "ll", "lpsi"]
    batched = compare.run_compare(policies, batched=True, **kwargs)
    assert sorted((g.jobs[0].policy, g.jobs[0].formation) for g in groups) == [
        ("learned", "triangle"), ("nf", "triangle"), ("nf", "wedge")]
    # one group per policy and formation, every cell of it: the representative episode keeps its
    # record (seed 0 of that cell runs per episode), so the triangle's groups hold 2 + 2 + 2 + 1
    assert sorted(len(g.jobs) for g in groups) == [4, 7, 7]
    assert sorted(len(cell) for g in groups for cell in g.cells) == [1, 1] + [2] * 8
    serial = compare.run_compare(policies, batched=False, **kwargs)
    _assert_same_report(batched, serial)
    assert batched.table == serial.table and batched.formation_table == serial.formation_table


def test_the_automatic_choice_batches_groups_of_many_episodes_whatever_their_cells():
    """``--batch auto`` counts a group's episodes (every leader, start and seed of one policy and
    formation), not a cell's seeds: many one-seed cells of a formation run batched together."""
    n = compare.AUTO_MIN_ENVS
    cells = [(leader, start) for leader in ("stop", "straight", "circle_0.1", "random")
             for start in ("random", "formation", "paper_outside")]
    jobs = [compare.Job("nf", "nf", False, leader, start, 0, 5, "kinematic", False) for leader, start in cells[:n]]
    jobs += [compare.Job("nf", "nf", False, leader, start, 1, 5, "kinematic", False, "wedge")
             for leader, start in cells[: n - 1]]  # one episode short of a batched group
    jobs += [compare.Job("nf", "nf", False, "straight", "formation", 1, 5, "kinematic", True)]  # keeps its record
    jobs += [compare.Job("lpsi", "lpsi", False, "stop", "random", 0, 5, "kinematic", False)]  # no batch
    jobs += [compare.Job("nf", "nf", False, "stop", "random", 0, 5, "pymunk", False)]
    groups, serial = compare.plan(jobs, n)
    assert [[cell[0].leader for cell in g.cells] for g in groups] == [[leader for leader, _ in cells[:n]]]
    assert [len(cell) for g in groups for cell in g.cells] == [1] * n
    assert serial == list(range(n, len(jobs)))
    groups, serial = compare.plan(jobs)
    assert sorted(len(g.jobs) for g in groups) == [n - 1, n]
    assert serial == [len(jobs) - 3, len(jobs) - 2, len(jobs) - 1]


def test_a_batched_group_is_one_vector_env_with_episodes_that_end_early(monkeypatch):
    """Every cell of a policy and formation in one vector env, one program and start per env; a
    fast leader leaves the arena before the end (its episodes terminate early, autoreset) while the
    others run on: every episode and figure within 1e-9 of the per-episode path. (The closed loop
    carries the batched policy's last-bit rounding through the float32 observations; over long
    saturated runs that can grow past 1e-9, which is why the cells here are ones where it does not.)"""
    monkeypatch.setitem(jobs_module.LEADERS, "fast", LeaderChoice("straight", {"v": 0.45}, "straight, 0.45 m/s"))
    built = []
    real = leader_follower_v0.vector_env
    monkeypatch.setattr(batched_module.leader_follower_v0, "vector_env",
                        lambda n, **kw: built.append((n, kw["leader"], kw["init"])) or real(n, **kw))
    suite = compare.Suite("early", ("stop", "fast", "random"), ("random", "paper_outside"), 2, 500, representative=())
    kwargs = dict(suite=suite, dynamics="kinematic", out_dir=None, workers=1, progress=False, plots=False)
    batched = compare.run_compare(["nf"], batched=True, **kwargs)
    assert len(built) == 1 and built[0][0] == 12  # 3 leaders × 2 starts × 2 seeds, one vector env
    assert built[0][2] == ["random", "random", "paper_outside", "paper_outside"] * 3
    assert len({id(program) for program in built[0][1]}) == 3  # one program per leader configuration
    early = [e for e in batched.episodes if e.terminated]
    assert early and all(e.leader == "fast" and e.steps < 500 for e in early)
    assert any(e.steps == 500 for e in batched.episodes)
    serial = compare.run_compare(["nf"], batched=False, **kwargs)
    _assert_same_report(batched, serial)
    assert batched.table == serial.table


def test_the_progress_bar_advances_within_a_batched_group(monkeypatch):
    seen = []
    real = compare.ProgressBar.update

    def update(self, done):
        if self.units == 16:  # the comparison's bar, not an episode's
            seen.append(done)
        real(self, done)

    monkeypatch.setattr(compare.ProgressBar, "update", update)
    compare.run_compare(["nf"], suite="quick", seeds=4, max_cycles=100, dynamics="kinematic", out_dir=None,
                        workers=1, progress=True, plots=False, batched=True)
    episodes = seen[: seen.index(16) + 1]  # 4 cells × 4 seeds (the phases after them update it too)
    assert episodes == sorted(episodes)
    assert len(set(episodes)) > 4  # the 15 episodes of the one batched group are not reported all at once


@pytest.mark.parametrize("bad, message", [("yes", "batched must be True, False or None"),
                                          (1, "batched must be True, False or None")])
def test_a_bad_batched_choice_is_a_value_error(bad, message):
    with pytest.raises(ValueError, match=message):
        compare.run_compare(["nf"], suite="quick", out_dir=None, progress=False, batched=bad)


def test_batched_with_ray_is_a_value_error():
    with pytest.raises(ValueError, match="cannot be combined with ray"):
        compare.run_compare(["nf"], suite="quick", out_dir=None, progress=False, batched=True, ray="local")


def test_the_cli_batch_option(tmp_path, capsys):
    def run(choice):
        return main(["compare", "--suite", "quick", "--policy", "nf", "--dynamics", "kinematic", "--max-cycles", "20",
                     "--out", str(tmp_path / choice), "--no-plots", "--quiet", "--batch", choice])

    assert run("on") == 0 and run("off") == 0
    assert (tmp_path / "on" / "compare_table.md").read_text() == (tmp_path / "off" / "compare_table.md").read_text()
    with pytest.raises(SystemExit):
        run("sometimes")
    assert "--batch" in capsys.readouterr().err
