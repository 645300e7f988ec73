"""Tests of the pygame renderer (headless)."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import formation_env
from formation_env.render import BACKGROUND, TRAIL_LENGTH, Renderer, Scene, robot_colour

pytest.importorskip("pygame")

H = 0.0475
D = 0.04
TRIANGLE_OUTPUTS = ((-0.433, 0.25), (-0.433, -0.25))


def triangle_scene(leader_x: float = 0.0, leader_y: float = 0.0, caption: str = "", **kwargs) -> Scene:
    """The paper's triangle, in formation, leader heading 0 at ``(leader_x, leader_y)`` (m)."""
    xs = [leader_x] + [leader_x + px - D for px, _ in TRIANGLE_OUTPUTS]
    ys = [leader_y] + [leader_y + py for _, py in TRIANGLE_OUTPUTS]
    desired = [(leader_x + px, leader_y + py) for px, py in TRIANGLE_OUTPUTS]
    options = dict(arena=None, walls=False, time=0.0)
    options.update(kwargs)
    return Scene(xs, ys, [0.0, 0.0, 0.0], H, D, [(0,), (0, 1)], desired, caption=caption, **options)


def pixel(frame: np.ndarray, renderer: Renderer, x: float, y: float) -> tuple[int, int, int]:
    col, row = renderer.world_to_pixel(x, y)
    return tuple(int(c) for c in frame[row, col])


def body_sample(scene: Scene, i: int) -> tuple[float, float]:
    """A point on robot ``i``'s disc clear of its heading line, wheels and reference dot (m)."""
    th = scene.theta[i]
    return scene.x[i] - 0.5 * H * math.cos(th), scene.y[i] - 0.5 * H * math.sin(th)


@pytest.fixture
def renderer():
    r = Renderer("rgb_array", width=320, height=240)
    yield r
    r.close()


def test_frame_shape_and_dtype(renderer):
    frame = renderer.render(triangle_scene())
    assert frame.shape == (240, 320, 3)
    assert frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10


def test_robot_pixels_have_robot_colours_and_far_pixel_is_background(renderer):
    scene = triangle_scene()
    frame = renderer.render(scene)
    for i in range(3):
        assert pixel(frame, renderer, *body_sample(scene, i)) == robot_colour(i)
    assert robot_colour(0) != robot_colour(1) != robot_colour(2)
    # between grid lines (every 0.5 m), away from robots, links and trails
    assert pixel(frame, renderer, 0.2, 0.65) == BACKGROUND


def test_view_is_centred_on_the_centroid(renderer):
    scene = triangle_scene(leader_x=5.0, leader_y=-3.0)
    renderer.render(scene)
    cx, cy = float(np.mean(scene.x)), float(np.mean(scene.y))
    assert renderer.world_to_pixel(cx, cy) == (160, 120)
    assert renderer.view.half_width == pytest.approx(1.0)  # small formation: the minimum


def test_moving_a_robot_changes_the_frame():
    r = Renderer("rgb_array", width=200, height=200, view_half_width=1.0)
    first = triangle_scene()
    frame_a = r.render(first)
    assert pixel(frame_a, r, *body_sample(first, 0)) == robot_colour(0)
    r.reset()
    moved = Scene(first.x, [0.3, *first.y[1:]], first.theta, H, D, first.parents, first.desired,
                  None, False, 0.1)
    frame_b = r.render(moved)
    assert not np.array_equal(frame_a, frame_b)
    assert pixel(frame_b, r, *body_sample(moved, 0)) == robot_colour(0)
    assert pixel(frame_b, r, *body_sample(first, 0)) != robot_colour(0)
    r.close()


def test_trails_are_recorded_and_cleared_by_reset():
    r = Renderer("rgb_array", width=200, height=200, view_half_width=1.0)
    y = 0.2  # off the grid lines (every 0.5 m)
    r.render(triangle_scene(leader_x=0.0, leader_y=y))
    with_trail = r.render(triangle_scene(leader_x=0.3, leader_y=y))
    assert r.trail(0) == [(0.0, y), (0.3, y)]
    col, row = r.world_to_pixel(0.15, y)
    patch = with_trail[row - 1 : row + 2, col - 1 : col + 2].reshape(-1, 3)
    assert any(tuple(p) != BACKGROUND for p in patch)

    r.reset()
    assert r.trail(0) == []
    without_trail = r.render(triangle_scene(leader_x=0.3, leader_y=y))
    assert r.world_to_pixel(0.15, y) == (col, row)
    patch = without_trail[row - 1 : row + 2, col - 1 : col + 2].reshape(-1, 3)
    assert all(tuple(p) == BACKGROUND for p in patch)
    r.close()


def test_trails_keep_the_most_recent_points():
    r = Renderer("rgb_array", width=64, height=64)
    for n in range(TRAIL_LENGTH + 20):
        r.render(triangle_scene(leader_x=0.001 * n))
    trail = r.trail(0)
    assert len(trail) == TRAIL_LENGTH
    assert trail[-1] == pytest.approx((0.001 * (TRAIL_LENGTH + 19), 0.0))
    assert trail[0] == pytest.approx((0.001 * 20, 0.0))
    # followers' trails follow output points, not centres
    assert r.trail(1)[-1] == pytest.approx((0.001 * (TRAIL_LENGTH + 19) - 0.433, 0.25))
    r.close()


def test_automatic_view_grows_at_once_and_shrinks_smoothly():
    r = Renderer("rgb_array", width=200, height=200)
    r.render(triangle_scene())
    small = r.view.half_width
    wide = Scene([0.0, -3.0, -3.0], [0.0, 1.0, -1.0], [0.0] * 3, H, D, [(0,), (0, 1)],
                 [(-2.96, 1.0), (-2.96, -1.0)], None, False, 1.0)
    r.render(wide)
    grown = r.view.half_width
    assert grown > small
    for x, y in zip(wide.x, wide.y):
        col, row = r.world_to_pixel(x, y)
        assert 0 <= col < 200 and 0 <= row < 200
    previous = grown
    for _ in range(5):
        r.render(triangle_scene())
        current = r.view.half_width
        assert current < previous
        assert previous - current < 0.1 * previous  # no jumps when shrinking
        previous = current
    r.close()


def test_arena_walls_are_drawn_dark_and_outside_is_shaded():
    r = Renderer("rgb_array", width=200, height=200, view_half_width=1.5)
    frame = r.render(triangle_scene(leader_x=0.2, arena=1.0, walls=True))
    wall = pixel(frame, r, 1.0, 0.1)
    assert sum(wall) < 3 * 100
    outside = pixel(frame, r, 1.3, 0.2)
    assert outside != BACKGROUND and sum(outside) > 3 * 150
    frame_no_walls = r.render(triangle_scene(leader_x=0.2, arena=1.0, walls=False))
    assert sum(pixel(frame_no_walls, r, 1.0, 0.7)) > sum(pixel(frame, r, 1.0, 0.7))
    r.close()


def test_caption_changes_the_frame(renderer):
    plain = renderer.render(triangle_scene(caption="a"))
    captioned = renderer.render(triangle_scene(caption="t = 3.2 s  error 0.012 m"))
    assert not np.array_equal(plain[:40], captioned[:40])


def test_human_mode_runs_headless_and_survives_close():
    r = Renderer("human", width=120, height=100, fps=1000)
    assert r.render(triangle_scene()) is None
    r.close()
    r.close()  # idempotent
    assert r.render(triangle_scene()) is None  # reopens
    r.close()


def test_render_after_close_reopens_in_rgb_mode(renderer):
    renderer.render(triangle_scene())
    renderer.close()
    frame = renderer.render(triangle_scene())
    assert frame.shape == (240, 320, 3)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(render_mode="ansi"),
        dict(render_mode="rgb_array", fps=0),
        dict(render_mode="rgb_array", width=4),
        dict(render_mode="rgb_array", view_half_width=-1.0),
    ],
)
def test_bad_renderer_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        Renderer(**kwargs)


@pytest.mark.parametrize(
    "change",
    [
        dict(y=[0.0, 0.25]),
        dict(theta=[0.0]),
        dict(parents=[(0,)]),
        dict(desired=[(0.0, 0.0)]),
        dict(parents=[(0,), (2,)]),
        dict(parents=[(0,), (5,)]),
        dict(x=[0.0, float("nan"), -0.47]),
        dict(body_radius=0.0),
        dict(arena=-1.0),
    ],
)
def test_bad_scenes_raise(change):
    base = dict(
        x=[0.0, -0.473, -0.473], y=[0.0, 0.25, -0.25], theta=[0.0, 0.0, 0.0], body_radius=H, d=D,
        parents=[(0,), (0, 1)], desired=list(TRIANGLE_OUTPUTS), arena=None, walls=False, time=0.0,
    )
    base.update(change)
    with pytest.raises(ValueError):
        Scene(**base)


def test_world_to_pixel_before_rendering_raises(renderer):
    with pytest.raises(RuntimeError):
        renderer.world_to_pixel(0.0, 0.0)


def test_importing_the_package_does_not_import_pygame_or_matplotlib():
    root = str(Path(next(iter(formation_env.__path__))).resolve().parent)
    code = (
        "import sys, formation_env, formation_env.render, formation_env.apps.plotting; "
        "bad = [m for m in ('pygame', 'matplotlib') if m in sys.modules]; "
        "assert not bad, bad"
    )
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
