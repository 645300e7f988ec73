"""Tests of episode records, plots and animations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_env.apps.plotting import (
    MAX_GIF_FRAMES,
    EpisodeRecord,
    EpisodeRecorder,
    gif_frame_step,
    plot_episode,
    plot_errors,
    plot_trajectories,
    save_animation,
    snapshot_indices,
)

pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")

H = 0.0475
D = 0.04
PARENTS = ((0,), (0, 1))


def make_record(steps: int = 60, seed: int = 0) -> EpisodeRecord:
    """Synthetic triangle episode: the leader drives straight, followers converge."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * 0.1
    outputs = np.array([(-0.433, 0.25), (-0.433, -0.25)])
    poses = np.zeros((steps, 3, 3))
    poses[:, 0, 0] = 0.1 * t
    desired = poses[:, None, 0, :2] + outputs[None]
    decay = np.exp(-0.5 * t)[:, None, None]
    output_points = desired + decay * rng.normal(0.0, 0.05, size=(1, 2, 2))
    poses[:, 1:, 2] = 0.3 * decay[:, :, 0]
    poses[:, 1:, 0] = output_points[..., 0] - D * np.cos(poses[:, 1:, 2])
    poses[:, 1:, 1] = output_points[..., 1] - D * np.sin(poses[:, 1:, 2])
    global_error = np.linalg.norm(output_points - desired, axis=2)
    local_error = 0.8 * global_error + rng.uniform(0, 1e-3, size=global_error.shape)
    return EpisodeRecord(t, poses, desired, local_error, global_error, PARENTS, D, H)


@pytest.fixture
def record() -> EpisodeRecord:
    return make_record()


# --- EpisodeRecord -------------------------------------------------------------------------
def test_save_load_round_trip_is_exact(record, tmp_path):
    record.local_error[3, 1] = np.nan  # errors may be undefined; poses may not
    path = record.save(tmp_path / "episode.npz")
    loaded = EpisodeRecord.load(path)
    assert loaded == record
    for name in ("t", "poses", "desired", "local_error", "global_error"):
        a, b = getattr(loaded, name), getattr(record, name)
        assert a.dtype == b.dtype == np.float64
        assert np.array_equal(a, b, equal_nan=True)
    assert loaded.parents == PARENTS
    assert loaded.d == D and loaded.body_radius == H


def test_save_adds_the_npz_suffix(record, tmp_path):
    path = record.save(tmp_path / "episode")
    assert path.name == "episode.npz" and path.exists()
    assert EpisodeRecord.load(path) == record


def test_records_differ_when_data_differ(record):
    other = make_record()
    assert other == record
    other.poses[5, 2, 0] += 1e-12
    assert other != record


def test_reference_points_are_leader_centre_and_follower_output_points(record):
    refs = record.reference_points()
    assert refs.shape == (record.n_steps, 3, 2)
    assert np.array_equal(refs[:, 0], record.poses[:, 0, :2])
    th = record.poses[:, 2, 2]
    expected = record.poses[:, 2, :2] + D * np.stack([np.cos(th), np.sin(th)], axis=1)
    assert np.allclose(refs[:, 2], expected)


def _fields(record: EpisodeRecord) -> dict:
    return dict(
        t=record.t, poses=record.poses, desired=record.desired, local_error=record.local_error,
        global_error=record.global_error, parents=record.parents, d=record.d, body_radius=record.body_radius,
    )


@pytest.mark.parametrize(
    "change",
    [
        lambda f: f.update(poses=f["poses"][:, :, :2]),
        lambda f: f.update(poses=f["poses"][:-1]),
        lambda f: f.update(desired=f["desired"][:, :1]),
        lambda f: f.update(local_error=f["local_error"][:, :1]),
        lambda f: f.update(global_error=f["global_error"].T),
        lambda f: f.update(t=f["t"][::-1]),
        lambda f: f.update(t=np.zeros((0,))),
        lambda f: f.update(parents=((0,),)),
        lambda f: f.update(parents=((0,), (2,))),
        lambda f: f.update(body_radius=0.0),
        lambda f: f["poses"].__setitem__((4, 1, 2), np.nan),
    ],
)
def test_invalid_records_raise(record, change):
    fields = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in _fields(record).items()}
    change(fields)
    with pytest.raises(ValueError):
        EpisodeRecord(**fields)


def test_recorder_builds_the_same_record(record):
    recorder = EpisodeRecorder(PARENTS, D, H)
    for n in range(record.n_steps):
        recorder.append(record.t[n], record.poses[n], record.desired[n], record.local_error[n], record.global_error[n])
    assert len(recorder) == record.n_steps
    assert recorder.to_record() == record
    recorder.clear()
    with pytest.raises(ValueError):
        recorder.to_record()


def test_recorder_rejects_inconsistent_samples():
    recorder = EpisodeRecorder(PARENTS, D, H)
    recorder.append(0.0, np.zeros((3, 3)), np.zeros((2, 2)), np.zeros(2), np.zeros(2))
    recorder.append(0.1, np.zeros((4, 3)), np.zeros((2, 2)), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError):
        recorder.to_record()


# --- plots ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["local", "global"])
def test_plot_errors_lines_equal_record_data(record, kind):
    ax = plot_errors(record, kind=kind)
    errors = record.local_error if kind == "local" else record.global_error
    lines = ax.get_lines()
    assert len(lines) == record.n_robots - 1
    for k, line in enumerate(lines):
        assert np.array_equal(line.get_xdata(), record.t)
        assert np.array_equal(line.get_ydata(), errors[:, k])
    assert "(m)" in ax.get_ylabel() and kind in ax.get_ylabel()
    assert ax.get_yscale() == "linear"


def test_plot_errors_log_scale_and_bad_kind(record):
    assert plot_errors(record, log=True).get_yscale() == "log"
    with pytest.raises(ValueError):
        plot_errors(record, kind="relative")


def test_plot_trajectories_paths_snapshots_and_aspect(record):
    from matplotlib.patches import Circle

    ax = plot_trajectories(record, snapshots=4)
    refs = record.reference_points()
    lines = ax.get_lines()
    for i in range(record.n_robots):
        assert np.array_equal(lines[i].get_xdata(), refs[:, i, 0])
        assert np.array_equal(lines[i].get_ydata(), refs[:, i, 1])
    discs = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(discs) == 4 * record.n_robots
    assert all(p.get_radius() == H for p in discs)
    assert ax.get_aspect() == 1.0
    assert "(m)" in ax.get_xlabel() and "(m)" in ax.get_ylabel()
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[:3] == ["leader", "follower 1", "follower 2"]


def test_snapshot_indices():
    assert list(snapshot_indices(101, 5)) == [0, 25, 50, 75, 100]
    assert list(snapshot_indices(3, 5)) == [0, 1, 2]
    assert len(snapshot_indices(10, 0)) == 0
    with pytest.raises(ValueError):
        snapshot_indices(10, -1)


def test_plot_episode_writes_a_non_trivial_png(record, tmp_path):
    path = tmp_path / "plots" / "episode.png"
    figure = plot_episode(record, path=path, title="synthetic")
    assert len(figure.axes) == 3
    with Image.open(path) as image:
        assert image.format == "PNG"
        width, height = image.size
        assert width > 600 and height > 300
        pixels = np.asarray(image.convert("RGB"))
    colours = np.unique(pixels.reshape(-1, 3), axis=0)
    assert len(colours) > 20
    # the robot colours appear (leader red, follower blue)
    assert np.any(np.all(pixels == (214, 39, 40), axis=2))
    assert np.any(np.all(pixels == (31, 119, 180), axis=2))


def test_plots_reject_non_records():
    with pytest.raises(TypeError):
        plot_errors({"t": [0.0]})


# --- animations ----------------------------------------------------------------------------
def _frames(n: int, size: int = 16) -> list[np.ndarray]:
    """``n`` distinct frames: a bar that sweeps across, coloured by the frame number."""
    frames = []
    for k in range(n):
        frame = np.full((size, size, 3), 240, dtype=np.uint8)
        frame[:, k % size] = (k * 7 % 256, 40, 200)
        frame[k * 3 // n % size, :] = (10, 10, 10)
        frames.append(frame)
    return frames


def _gif_frames(path) -> int:
    with Image.open(path) as image:
        return image.n_frames


def test_gif_keeps_short_animations_whole(tmp_path):
    path = save_animation(_frames(40), tmp_path / "short.gif", fps=10)
    assert path.exists()
    assert _gif_frames(path) == 40
    with Image.open(path) as image:
        assert image.info["duration"] == 100  # ms per frame at 10 fps
        assert image.info.get("loop") == 0


def test_gif_subsamples_long_animations(tmp_path):
    n = MAX_GIF_FRAMES + 50
    step = gif_frame_step(n)
    assert step == 2
    path = save_animation(_frames(n), tmp_path / "long.gif", fps=20)
    assert _gif_frames(path) == math.ceil(n / step)
    with Image.open(path) as image:
        assert image.info["duration"] == 100  # real time kept: 2 frames of 50 ms each


def test_gif_frame_step_rule():
    assert gif_frame_step(1) == 1
    assert gif_frame_step(MAX_GIF_FRAMES) == 1
    assert gif_frame_step(MAX_GIF_FRAMES + 1) == 2
    assert gif_frame_step(3 * MAX_GIF_FRAMES + 1) == 4


def test_png_saves_the_last_frame_exactly(tmp_path):
    frames = _frames(5)
    path = save_animation(frames, tmp_path / "last.png")
    with Image.open(path) as image:
        assert np.array_equal(np.asarray(image.convert("RGB")), frames[-1])


@pytest.mark.parametrize(
    "frames, name",
    [
        ([], "a.gif"),
        (_frames(2), "a.mp4"),
        ([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 9, 3), np.uint8)], "a.gif"),
        ([np.zeros((8, 8), np.uint8)], "a.gif"),
        ([np.zeros((8, 8, 3), np.float64)], "a.gif"),
    ],
)
def test_save_animation_rejects_bad_input(tmp_path, frames, name):
    with pytest.raises(ValueError):
        save_animation(frames, tmp_path / name)
