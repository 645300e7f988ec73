"""The command line runs an episode and writes what it says it writes."""

import numpy as np
import pytest
from PIL import Image

from formation_env.cli import main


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


def test_demo_can_open_a_window_headless(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--show", "--max-cycles", "5", "--quiet"]) == 0
    assert list(tmp_path.iterdir()) == []  # a window, no files


@pytest.mark.parametrize("policy", ["nf", "ll+ff"])
def test_demo_runs_the_baselines(tmp_path, capsys, policy):
    plot = tmp_path / "p.png"
    args = ["demo", "--policy", policy, "--max-cycles", "200", "--out", "", "--plot", str(plot), "--quiet"]
    assert main(args) == 0
    text = capsys.readouterr().out
    final = float(text.split("final local error ")[1].split(" m")[0])
    assert final < 0.1 and "collision" not in text  # the baselines form the triangle
