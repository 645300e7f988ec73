"""The command line runs an episode and writes what it says it writes; bad arguments are messages."""

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import baselines
from formation_env.apps import cli
from formation_env.apps.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_demo_writes_an_animation_and_a_plot(tmp_path, capsys):
    out = tmp_path / "demo.gif"
    assert main(["demo", "--policy", "random", "--max-cycles", "40", "--out", str(out), "--quiet"]) == 0
    gif = Image.open(out)
    assert gif.n_frames > 10 and gif.size == (640, 640)
    plot = np.asarray(Image.open(tmp_path / "demo.png").convert("RGB"))
    assert plot.shape[0] > 300 and len(np.unique(plot.reshape(-1, 3), axis=0)) > 20
    text = capsys.readouterr().out
    assert "40 steps" in text and "wrote" in text


def test_demo_without_animation_still_plots(tmp_path):
    plot = tmp_path / "p.png"
    args = ["demo", "--max-cycles", "10", "--out", "", "--plot", str(plot), "--quiet", "--dynamics", "kinematic"]
    assert main(args) == 0
    assert plot.exists() and not (tmp_path / "demo.gif").exists()


def test_demo_rejects_unknown_choices(capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--formation", "hexagon"])
    assert main(["demo", "--policy", "telepathy", "--quiet"]) == 2


def test_demo_show_without_a_display_says_so_and_exits_2(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    assert main(["demo", "--show", "--max-cycles", "5", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--show needs a display" in err and "--out" in err
    assert list(tmp_path.iterdir()) == []


def test_demo_show_with_a_display_opens_a_window_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "has_display", lambda: True)  # the window itself is SDL's dummy driver
    assert main(["demo", "--show", "--max-cycles", "5", "--quiet"]) == 0
    assert list(tmp_path.iterdir()) == []  # a window, no files


def test_has_display_reads_the_environment(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    assert not cli.has_display()
    monkeypatch.setenv("SDL_VIDEODRIVER", "x11")
    monkeypatch.setattr(cli.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert not cli.has_display()
    monkeypatch.setenv("DISPLAY", ":0")
    assert cli.has_display()


@pytest.mark.parametrize("policy", ["learned", "npz"])
def test_demo_runs_the_learned_policies_compare_runs(tmp_path, capsys, policy):
    if policy == "npz":
        policy = str(tmp_path / "runs" / "a" / "policy.npz")
        (tmp_path / "runs" / "a").mkdir(parents=True)
        shutil.copy(baselines.SHIPPED_POLICY, policy)
    plot = tmp_path / "p.png"
    args = ["demo", "--policy", policy, "--max-cycles", "20", "--out", "", "--plot", str(plot), "--quiet"]
    assert main(args) == 0
    assert f"policy {policy}: 20 steps" in capsys.readouterr().out and plot.exists()


def test_demo_and_compare_share_one_policy_lookup(tmp_path, capsys):
    missing = tmp_path / "missing.npz"
    for name in ("telepathy", str(missing)):
        assert main(["demo", "--policy", name, "--max-cycles", "5", "--out", "", "--quiet"]) == 2
        demo_err = capsys.readouterr().err
        assert main(["compare", "--suite", "quick", "--policy", name, "--out", str(tmp_path / "c"), "--quiet"]) == 2
        compare_err = capsys.readouterr().err
        reason = demo_err.split("error: ")[-1].strip()
        assert reason and reason in compare_err and "Traceback" not in demo_err + compare_err


def test_demo_without_a_shipped_policy_says_where_it_looked(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(baselines, "SHIPPED_POLICY", tmp_path / "nowhere.npz")
    assert main(["demo", "--policy", "learned", "--max-cycles", "5", "--out", "", "--quiet"]) == 2
    assert "nowhere.npz" in capsys.readouterr().err


def _never_run(*args, **kwargs):
    raise AssertionError("an episode ran although the outputs were unusable")


@pytest.mark.parametrize("out", ["x.txt", "x", "file/x.gif", "dir"])
def test_demo_checks_its_outputs_before_the_episode(tmp_path, monkeypatch, capsys, out):
    (tmp_path / "file").write_text("a file, not a folder")
    (tmp_path / "dir.gif").mkdir()
    out = "dir.gif" if out == "dir" else out
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("formation_env.apps.rollout.run_episode", _never_run)
    assert main(["demo", "--out", out, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and out in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.gif", "file"]


def test_demo_checks_the_plot_path_too(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("formation_env.apps.rollout.run_episode", _never_run)
    assert main(["demo", "--out", "", "--plot", str(tmp_path / "p.txt"), "--quiet"]) == 2
    assert "--plot" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "a.png"), "--plot", str(tmp_path / "a.png"), "--quiet"]) == 2
    assert "same file" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, option",
    [
        (["demo", "--seed", "-1"], "--seed"),
        (["demo", "--max-cycles", "-5"], "--max-cycles"),
        (["demo", "--max-cycles", "0"], "--max-cycles"),
        (["demo", "--seed", "one"], "--seed"),
        (["compare-laws", "--steps", "-3"], "--steps"),
        (["compare-laws", "--steps", "0"], "--steps"),
        (["reproduce-paper", "--steps", "0"], "--steps"),
        (["compare", "--seeds", "0"], "--seeds"),
        (["compare", "--workers", "0"], "--workers"),
        (["compare", "--max-cycles", "-1"], "--max-cycles"),
        (["compare", "--seconds", "nan"], "--seconds"),
        (["compare", "--seconds", "-2"], "--seconds"),
    ],
)
def test_bad_numbers_are_usage_errors_with_exit_2(capsys, argv, option):
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--quiet"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and "Traceback" not in err


def test_the_console_script_prints_no_traceback(tmp_path):
    (tmp_path / "f").write_text("")
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for argv in (["demo", "--seed", "-1"], ["demo", "--out", "x.txt"], ["compare", "--out", "f/res", "--quiet"],
                 ["compare-laws", "--steps", "0"]):
        proc = subprocess.run([sys.executable, "-m", "formation_env.apps.cli", *argv], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, (argv, proc.stderr)
        assert "Traceback" not in proc.stderr and "error:" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_compare_checks_its_folder_before_the_first_episode(tmp_path, monkeypatch, capsys):
    (tmp_path / "f").write_text("")
    monkeypatch.setattr("formation_env.apps.compare.run_job", _never_run)
    assert main(["compare", "--suite", "quick", "--policy", "zero", "--out", str(tmp_path / "f" / "res"),
                 "--quiet", "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "is not a folder" in err
    assert main(["compare", "--suite", "quick", "--policy", "zero", "--out", str(tmp_path / "f"), "--quiet"]) == 2
    assert "--out" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["compare-laws", "reproduce-paper"])
def test_laws_and_paper_check_their_folder_first(tmp_path, monkeypatch, capsys, command):
    (tmp_path / "f").write_text("")
    monkeypatch.setattr("formation_env.apps.laws.run_episode", _never_run)
    monkeypatch.setattr("formation_env.apps.paper.run_scenario", _never_run)
    assert main([command, "--out", str(tmp_path / "f" / "res"), "--quiet", "--steps", "5"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "not a folder" in err and "Traceback" not in err


def test_compare_laws_steps_are_what_is_asked(tmp_path, capsys):
    args = ["compare-laws", "--out", str(tmp_path), "--scenario", "mirror", "--policy", "nf", "--dynamics",
            "kinematic", "--steps", "7", "--quiet"]
    assert main(args) == 0
    rows = list(csv.DictReader(open(tmp_path / "laws_table.csv")))
    assert [int(r["steps"]) for r in rows] == [7]


def test_reruns_clear_what_they_own_and_say_so(tmp_path, capsys):
    args = ["compare-laws", "--out", str(tmp_path), "--scenario", "mirror", "--policy", "nf", "--dynamics",
            "kinematic", "--steps", "5", "--quiet"]
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "laws_old_pymunk.png").write_bytes(b"an earlier figure")
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "cleared 1 file(s)" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "laws_mirror_kinematic.png", "laws_table.csv", "laws_table.md", "notes.txt"]
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_the_demo_prints_local_and_global_errors(tmp_path, capsys):
    args = ["demo", "--formation", "wedge", "--max-cycles", "30", "--out", "", "--plot", str(tmp_path / "p.png"),
            "--quiet", "--dynamics", "kinematic"]
    assert main(args) == 0
    text = capsys.readouterr().out
    local = float(text.split("final error local ")[1].split(" m")[0])
    global_ = float(text.split(", global ")[1].split(" m")[0])
    assert local >= 0 and global_ >= 0 and "global: from its slot" in text


def test_the_caption_shows_the_global_error_beside_the_local(monkeypatch):
    from formation_env import leader_follower_v0
    from formation_env.render import Renderer

    captions = []
    monkeypatch.setattr(Renderer, "render", lambda self, scene: captions.append(scene.caption))
    env = leader_follower_v0.parallel_env(formation="wedge", init="random", render_mode="rgb_array",
                                          dynamics="kinematic")
    env.reset(seed=3)
    for _ in range(5):
        _, _, _, _, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    env.render()
    env.close()
    local = max(i["local_error"] for i in infos.values())
    global_ = max(i["global_error"] for i in infos.values())
    assert abs(local - global_) > 1e-3  # the two differ on a random wedge start
    assert f"local {local:.3f} m" in captions[-1] and f"global {global_:.3f} m" in captions[-1]


@pytest.mark.parametrize("policy", ["nf", "ll+ff"])
def test_demo_runs_the_baselines(tmp_path, capsys, policy):
    plot = tmp_path / "p.png"
    args = ["demo", "--policy", policy, "--max-cycles", "200", "--out", "", "--plot", str(plot), "--quiet"]
    assert main(args) == 0
    text = capsys.readouterr().out
    final = float(text.split("final error local ")[1].split(" m")[0])
    assert final < 0.1 and "collision" not in text  # the baselines form the triangle


def test_compare_laws_bar_ends_after_the_figures(tmp_path, capsys):
    args = ["compare-laws", "--out", str(tmp_path), "--scenario", "mirror", "--policy", "nf", "--dynamics",
            "kinematic", "--steps", "5"]
    assert main(args) == 0
    frames = [f.rstrip() for f in capsys.readouterr().err.replace("\n", "\r").split("\r") if f.strip()]
    full = "[" + "#" * 30 + "]"
    assert [i for i, f in enumerate(frames) if full in f] == [len(frames) - 1]
    assert [f.split("  ")[-1] for f in frames if "…" in f] == [f"writing the table to {tmp_path} …", "plotting …"]


def test_output_checks_name_the_option_and_the_problem(tmp_path):
    from formation_env.apps.laws import run_laws
    from formation_env.apps.rollout import check_output_dir, check_output_file

    (tmp_path / "f").write_text("")
    with pytest.raises(ValueError, match=r"--out .*f/sub: .*f exists and is not a folder"):
        check_output_dir(tmp_path / "f" / "sub")
    with pytest.raises(ValueError, match="cannot write into folder /proc"):
        check_output_dir("/proc/results")  # permission bits say yes to root; writing says no
    with pytest.raises(ValueError, match="must name a folder"):
        check_output_dir("")
    with pytest.raises(ValueError, match=r"--plot 'p.jpg': the file must end in .png or .pdf"):
        check_output_file("p.jpg", (".png", ".pdf"), "--plot")
    assert check_output_file(tmp_path / "new" / "deep" / "a.GIF", (".gif",)) == tmp_path / "new" / "deep" / "a.GIF"
    assert not (tmp_path / "new").exists()  # checking creates nothing
    for steps in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match=r"steps.* must be an integer ≥ 1"):
            run_laws(tmp_path / "laws", steps=steps, progress=False)
    assert not (tmp_path / "laws").exists()


@pytest.mark.parametrize("argv", [["reproduce-paper", "--steps", "--"], ["demo", "--max-cycles", "--"],
                                  ["compare", "--seeds", "--", "3"], ["reproduce-paper", "--steps=--"]])
def test_a_bare_double_dash_is_a_usage_error_not_a_traceback(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    assert "unexpected '--'" in capsys.readouterr().err
