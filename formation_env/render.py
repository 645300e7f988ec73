"""Top-down pygame renderer of a leader–follower formation.

Units are SI throughout: positions and lengths in metres, headings in radians,
time in seconds. The world frame has ``x`` to the right and ``y`` up on screen.

The leader (robot 0) is referenced by its centre, followers by their output
points ``p = c + d (cos θ, sin θ)``. Every frame shows:

* a light grid every 0.5 m (every 1 m, 2 m, … when 0.5 m cells would be
  narrower than :data:`MIN_GRID_PIXELS` pixels), so motion is visible;
* the square arena boundary when there is one (thick when it has walls, thin
  otherwise; the outside is shaded);
* fading trails of the last :data:`TRAIL_LENGTH` reference points of every
  robot (the renderer records them itself at each :meth:`Renderer.render`;
  :meth:`Renderer.reset` clears them);
* thin links from each follower's output point to each parent's reference point;
* a hollow circle with a cross at each follower's desired output point;
* each robot as a disc of radius ``h`` with wheels, a heading line and a dot at
  its reference point; the leader has its own colour (:func:`robot_colour`);
* the caption (or ``t = … s`` when the caption is empty) and a scale bar.

pygame is imported only when a :class:`Renderer` first draws, so importing this
module (and the package) never needs pygame.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pygame

RENDER_MODES: tuple[str, ...] = ("human", "rgb_array")
TRAIL_LENGTH = 400
"""Reference points kept per robot for its trail."""
GRID_SPACING = 0.5
"""Grid spacing (m) when the view is not too zoomed out."""
MIN_GRID_PIXELS = 12
"""Grid cells narrower than this (pixels) are merged into coarser ones."""
MIN_HALF_WIDTH = 1.0
"""Smallest automatic view half-width (m)."""
VIEW_MARGIN = 0.5
"""Margin (m) added to the robots' extent for the automatic view half-width."""
VIEW_SHRINK_RATE = 0.05
"""Fraction of the gap closed per frame when the automatic view shrinks (it grows at once)."""

Colour = tuple[int, int, int]

BACKGROUND: Colour = (250, 250, 247)
OUTSIDE: Colour = (222, 222, 218)
GRID_MINOR: Colour = (226, 226, 222)
GRID_MAJOR: Colour = (200, 200, 196)
WALL: Colour = (55, 55, 60)
LINK: Colour = (110, 110, 115)
INK: Colour = (25, 25, 30)

LEADER_COLOUR: Colour = (214, 39, 40)
FOLLOWER_COLOURS: tuple[Colour, ...] = (
    (31, 119, 180),
    (44, 160, 44),
    (255, 127, 14),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)


def robot_colour(index: int) -> Colour:
    """RGB colour (0–255) of robot ``index``: red for the leader, a cycled palette for followers."""
    if index < 0:
        raise ValueError(f"robot index must be non-negative, got {index}")
    if index == 0:
        return LEADER_COLOUR
    return FOLLOWER_COLOURS[(index - 1) % len(FOLLOWER_COLOURS)]


def _mix(colour: Colour, other: Colour, weight: float) -> Colour:
    """``weight · colour + (1 − weight) · other``, per channel."""
    return tuple(int(round(weight * a + (1.0 - weight) * b)) for a, b in zip(colour, other))  # type: ignore[return-value]


def _darker(colour: Colour, factor: float = 0.55) -> Colour:
    return _mix(colour, (0, 0, 0), factor)


@dataclass(frozen=True)
class Scene:
    """Everything drawn in one frame (metres, radians, seconds).

    ``x``, ``y``, ``theta`` are the robots' axle centres and headings, leader
    first. ``parents[k - 1]`` are the parent indices of follower ``k`` and
    ``desired[k - 1]`` the world position of its desired output point.
    ``arena`` is the half-width of the square arena centred at the origin, or
    ``None`` for an unbounded world; ``walls`` says whether its boundary is solid.
    """

    x: Sequence[float]
    y: Sequence[float]
    theta: Sequence[float]
    body_radius: float
    d: float
    parents: Sequence[tuple[int, ...]]
    desired: Sequence[tuple[float, float]]
    arena: float | None
    walls: bool
    time: float
    caption: str = ""

    def __post_init__(self) -> None:
        n = len(self.x)
        if n < 1:
            raise ValueError("a scene needs at least one robot")
        if len(self.y) != n or len(self.theta) != n:
            raise ValueError(f"x, y, theta must have equal lengths, got {n}, {len(self.y)}, {len(self.theta)}")
        if len(self.parents) != n - 1 or len(self.desired) != n - 1:
            raise ValueError(
                f"{n} robots need {n - 1} parents and desired entries, "
                f"got {len(self.parents)} and {len(self.desired)}"
            )
        values = [*self.x, *self.y, *self.theta, self.body_radius, self.d, self.time]
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError("scene poses, body_radius, d and time must be finite")
        if self.body_radius <= 0.0:
            raise ValueError(f"body_radius must be positive, got {self.body_radius}")
        if self.arena is not None and not (math.isfinite(self.arena) and self.arena > 0.0):
            raise ValueError(f"arena must be a positive half-width or None, got {self.arena}")
        for k, (parents, point) in enumerate(zip(self.parents, self.desired), start=1):
            if not all(0 <= j < n and j != k for j in parents):
                raise ValueError(f"follower {k}: parents {tuple(parents)} must be other robots in 0..{n - 1}")
            if len(point) != 2 or not all(math.isfinite(float(c)) for c in point):
                raise ValueError(f"follower {k}: desired point {tuple(point)} must be two finite numbers")

    @property
    def n_robots(self) -> int:
        """Number of robots, leader included."""
        return len(self.x)

    def reference_points(self) -> list[tuple[float, float]]:
        """Reference point of every robot (m): the leader's centre, the followers' output points."""
        points = [(float(self.x[0]), float(self.y[0]))]
        for i in range(1, self.n_robots):
            th = float(self.theta[i])
            points.append((float(self.x[i]) + self.d * math.cos(th), float(self.y[i]) + self.d * math.sin(th)))
        return points


@dataclass(frozen=True)
class View:
    """Mapping from world metres to pixels: centre ``(cx, cy)`` (m) and ``scale`` (pixels per m)."""

    cx: float
    cy: float
    scale: float
    width: int
    height: int

    @property
    def half_width(self) -> float:
        """Half of the visible width (m)."""
        return 0.5 * self.width / self.scale

    @property
    def half_height(self) -> float:
        """Half of the visible height (m)."""
        return 0.5 * self.height / self.scale

    def to_pixel(self, x: float, y: float) -> tuple[float, float]:
        """Pixel coordinates (column, row; may be fractional or off-screen) of world point ``(x, y)``."""
        return 0.5 * self.width + (x - self.cx) * self.scale, 0.5 * self.height - (y - self.cy) * self.scale

    def to_int_pixel(self, x: float, y: float) -> tuple[int, int]:
        """:meth:`to_pixel` rounded to whole pixels."""
        px, py = self.to_pixel(x, y)
        return int(round(px)), int(round(py))


def _nice_length(target: float) -> float:
    """Largest of 1, 2, 5 × 10^k not exceeding ``target`` (> 0)."""
    exponent = math.floor(math.log10(target))
    for mantissa in (5.0, 2.0, 1.0):
        value = mantissa * 10.0**exponent
        if value <= target:
            return value
    return 10.0**exponent


def _format_metres(length: float) -> str:
    return f"{length:g} m"


def _import_pygame() -> Any:
    """Import pygame without its start-up banner; a clear error if it is missing."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
        import pygame.gfxdraw  # noqa: F401 - registers the submodule
    except ImportError as err:  # pragma: no cover - depends on the installation
        raise ImportError(
            "rendering needs pygame: install it with `pip install formation-env[render]`"
        ) from err
    return pygame


class Renderer:
    """Draws :class:`Scene` objects with pygame.

    ``render_mode`` is ``"rgb_array"`` (:meth:`render` returns a
    ``(height, width, 3)`` ``uint8`` frame) or ``"human"`` (:meth:`render` draws
    into a window, waits to keep ``fps`` frames per second and returns
    ``None``). ``view_half_width`` fixes the half of the visible width (m);
    without it the view follows the robots' centroid with half-width
    ``max(1, extent + 0.5)`` m, growing at once when needed and shrinking slowly.

    Trails are recorded from the scenes passed to :meth:`render`; call
    :meth:`reset` at the start of every episode. :meth:`close` releases the
    window; a later :meth:`render` reopens it (and keeps the trails).
    """

    def __init__(
        self,
        render_mode: str,
        width: int = 640,
        height: int = 640,
        fps: int = 20,
        view_half_width: float | None = None,
    ) -> None:
        if render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
        if int(width) < 16 or int(height) < 16:
            raise ValueError(f"width and height must be at least 16 pixels, got {width}×{height}")
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if view_half_width is not None and not (math.isfinite(view_half_width) and view_half_width > 0.0):
            raise ValueError(f"view_half_width must be positive or None, got {view_half_width}")
        self.render_mode = render_mode
        self.width = int(width)
        self.height = int(height)
        self.fps = int(fps)
        self.fixed_half_width = view_half_width
        self._trails: list[deque[tuple[float, float]]] = []
        self._half_width: float | None = None
        self._view: View | None = None
        self._pg: Any = None
        self._surface: pygame.Surface | None = None
        self._window: pygame.Surface | None = None
        self._clock: pygame.time.Clock | None = None
        self._fonts: dict[str, pygame.font.Font] = {}

    # --- public API -----------------------------------------------------------------
    def reset(self) -> None:
        """Forget the trails and the automatic zoom (call at the start of an episode)."""
        self._trails = []
        self._half_width = None
        self._view = None

    def render(self, scene: Scene) -> np.ndarray | None:
        """Draw ``scene``; return the frame in ``"rgb_array"`` mode, ``None`` in ``"human"`` mode."""
        self._open()
        self._record_trails(scene)
        view = self._update_view(scene)
        self._view = view
        self._draw(scene, view)
        if self.render_mode == "human":
            self._present()
            return None
        return self._frame()

    def close(self) -> None:
        """Close the window and drop pygame surfaces. Safe to call repeatedly."""
        if self._window is not None and self._pg is not None:
            self._pg.display.quit()
        self._window = None
        self._surface = None
        self._clock = None
        self._fonts = {}

    @property
    def view(self) -> View | None:
        """The world-to-pixel mapping of the last frame, or ``None`` before the first frame."""
        return self._view

    def world_to_pixel(self, x: float, y: float) -> tuple[int, int]:
        """Pixel (column, row) of world point ``(x, y)`` (m) in the last frame."""
        if self._view is None:
            raise RuntimeError("nothing has been rendered yet")
        return self._view.to_int_pixel(x, y)

    def trail(self, index: int) -> list[tuple[float, float]]:
        """Recorded reference points of robot ``index`` (m), oldest first."""
        return list(self._trails[index]) if index < len(self._trails) else []

    # --- set-up ---------------------------------------------------------------------
    def _open(self) -> None:
        if self._surface is not None:
            return
        pg = self._pg or _import_pygame()
        self._pg = pg
        pg.font.init()
        self._fonts = {
            "caption": pg.font.Font(None, max(16, self.height // 24)),
            "label": pg.font.Font(None, max(14, self.height // 34)),
        }
        if self.render_mode == "human":
            pg.display.init()
            self._window = pg.display.set_mode((self.width, self.height))
            pg.display.set_caption("formation_env")
            self._clock = pg.time.Clock()
        self._surface = pg.Surface((self.width, self.height))

    def _present(self) -> None:
        pg = self._pg
        assert self._window is not None and self._surface is not None and self._clock is not None
        pg.event.pump()
        self._window.blit(self._surface, (0, 0))
        pg.display.flip()
        self._clock.tick(self.fps)

    def _frame(self) -> np.ndarray:
        assert self._surface is not None
        pixels = self._pg.surfarray.array3d(self._surface)  # (width, height, 3)
        return np.ascontiguousarray(np.transpose(pixels, (1, 0, 2)), dtype=np.uint8)

    # --- state ----------------------------------------------------------------------
    def _record_trails(self, scene: Scene) -> None:
        if len(self._trails) != scene.n_robots:
            self._trails = [deque(maxlen=TRAIL_LENGTH) for _ in range(scene.n_robots)]
        for trail, point in zip(self._trails, scene.reference_points()):
            trail.append(point)

    def _update_view(self, scene: Scene) -> View:
        xs = np.asarray(scene.x, dtype=float)
        ys = np.asarray(scene.y, dtype=float)
        cx, cy = float(xs.mean()), float(ys.mean())
        if self.fixed_half_width is not None:
            half_width = self.fixed_half_width
        else:
            aspect = self.width / self.height
            extent = max(float(np.abs(xs - cx).max()), float(np.abs(ys - cy).max()) * aspect)
            target = max(MIN_HALF_WIDTH, extent + scene.body_radius + VIEW_MARGIN)
            if self._half_width is None or target >= self._half_width:
                half_width = target
            else:
                half_width = self._half_width + VIEW_SHRINK_RATE * (target - self._half_width)
            self._half_width = half_width
        return View(cx, cy, 0.5 * self.width / half_width, self.width, self.height)

    # --- drawing --------------------------------------------------------------------
    def _draw(self, scene: Scene, view: View) -> None:
        surface = self._surface
        assert surface is not None
        refs = scene.reference_points()
        self._draw_background(surface, scene, view)
        self._draw_grid(surface, view)
        self._draw_arena(surface, scene, view)
        self._draw_trails(surface, view)
        self._draw_links(surface, scene, refs, view)
        self._draw_desired(surface, scene, view)
        for i in range(scene.n_robots):
            self._draw_robot(surface, scene, i, refs[i], view)
        self._draw_caption(surface, scene)
        self._draw_scale_bar(surface, view)

    def _draw_background(self, surface: pygame.Surface, scene: Scene, view: View) -> None:
        if scene.arena is None:
            surface.fill(BACKGROUND)
            return
        surface.fill(OUTSIDE)
        rect = self._arena_rect(scene.arena, view)
        if rect is not None:
            surface.fill(BACKGROUND, rect)

    def _arena_rect(self, arena: float, view: View) -> pygame.Rect | None:
        """The arena square in pixels, clipped to a margin around the screen."""
        x0, y0 = view.to_pixel(-arena, arena)
        x1, y1 = view.to_pixel(arena, -arena)
        pad = 50
        left, top = max(-pad, round(x0)), max(-pad, round(y0))
        right, bottom = min(self.width + pad, round(x1)), min(self.height + pad, round(y1))
        if right <= left or bottom <= top:
            return None
        return self._pg.Rect(left, top, right - left, bottom - top)

    def _draw_grid(self, surface: pygame.Surface, view: View) -> None:
        spacing = GRID_SPACING
        while spacing * view.scale < MIN_GRID_PIXELS:
            spacing *= 2.0
        line = self._pg.draw.line
        for axis in (0, 1):
            centre = view.cx if axis == 0 else view.cy
            half = view.half_width if axis == 0 else view.half_height
            first = math.ceil((centre - half) / spacing)
            last = math.floor((centre + half) / spacing)
            for k in range(first, last + 1):
                value = k * spacing
                major = abs(value - round(value)) < 1e-9
                colour = GRID_MAJOR if major else GRID_MINOR
                if axis == 0:
                    px = round(view.to_pixel(value, 0.0)[0])
                    line(surface, colour, (px, 0), (px, self.height - 1))
                else:
                    py = round(view.to_pixel(0.0, value)[1])
                    line(surface, colour, (0, py), (self.width - 1, py))

    def _draw_arena(self, surface: pygame.Surface, scene: Scene, view: View) -> None:
        if scene.arena is None:
            return
        rect = self._arena_rect(scene.arena, view)
        if rect is None:
            return
        thickness = max(4, round(0.03 * view.scale)) if scene.walls else 1
        colour = WALL if scene.walls else LINK
        self._pg.draw.rect(surface, colour, rect.inflate(2 * (thickness // 2), 2 * (thickness // 2)), thickness)

    def _draw_trails(self, surface: pygame.Surface, view: View, chunks: int = 8) -> None:
        lines = self._pg.draw.lines
        for i, trail in enumerate(self._trails):
            if len(trail) < 2:
                continue
            points = [view.to_pixel(x, y) for x, y in trail]
            colour = robot_colour(i)
            size = max(2, math.ceil(len(points) / chunks))
            for start in range(0, len(points) - 1, size):
                segment = points[start : start + size + 1]
                if len(segment) < 2:
                    continue
                age = (start + len(segment)) / len(points)  # 1 = newest
                lines(surface, _mix(colour, BACKGROUND, 0.15 + 0.6 * age), False, segment, 2)

    def _draw_links(
        self, surface: pygame.Surface, scene: Scene, refs: list[tuple[float, float]], view: View
    ) -> None:
        for k, parents in enumerate(scene.parents, start=1):
            start = view.to_pixel(*refs[k])
            for j in parents:
                self._pg.draw.aaline(surface, LINK, start, view.to_pixel(*refs[j]))

    def _draw_desired(self, surface: pygame.Surface, scene: Scene, view: View) -> None:
        radius = max(4, round(0.35 * scene.body_radius * view.scale))
        for k, point in enumerate(scene.desired, start=1):
            px, py = view.to_int_pixel(float(point[0]), float(point[1]))
            if not self._near_screen(px, py, radius):
                continue
            colour = _darker(robot_colour(k), 0.8)
            self._pg.draw.circle(surface, colour, (px, py), radius, 2)
            arm = radius + 3
            self._pg.draw.line(surface, colour, (px - arm, py), (px + arm, py))
            self._pg.draw.line(surface, colour, (px, py - arm), (px, py + arm))

    def _draw_robot(
        self, surface: pygame.Surface, scene: Scene, i: int, ref: tuple[float, float], view: View
    ) -> None:
        pg = self._pg
        x, y, th = float(scene.x[i]), float(scene.y[i]), float(scene.theta[i])
        cx, cy = view.to_int_pixel(x, y)
        radius = max(3, round(scene.body_radius * view.scale))
        if not self._near_screen(cx, cy, radius + 20):
            return
        colour = robot_colour(i)
        dark = _darker(colour)
        pg.gfxdraw.filled_circle(surface, cx, cy, radius, colour)
        pg.gfxdraw.aacircle(surface, cx, cy, radius, dark)
        if radius >= 8:
            self._draw_wheels(surface, x, y, th, scene.body_radius, view)
        tip = view.to_pixel(x + scene.body_radius * math.cos(th), y + scene.body_radius * math.sin(th))
        pg.draw.line(surface, INK, (cx, cy), tip, max(2, radius // 7))
        rx, ry = view.to_int_pixel(*ref)
        dot = max(2, radius // 5)
        pg.gfxdraw.filled_circle(surface, rx, ry, dot, INK)
        pg.gfxdraw.aacircle(surface, rx, ry, dot, INK)
        label = self._fonts["label"].render("L" if i == 0 else str(i), True, dark)
        offset = int(0.75 * radius) + 3
        surface.blit(label, (cx + offset, cy - offset - label.get_height()))

    def _draw_wheels(self, surface: pygame.Surface, x: float, y: float, th: float, h: float, view: View) -> None:
        """Two wheels on the axle, just inside the body outline."""
        c, s = math.cos(th), math.sin(th)
        half_len, half_w, offset = 0.3 * h, 0.09 * h, 0.8 * h
        for side in (1.0, -1.0):
            wx, wy = x - side * offset * s, y + side * offset * c
            corners = [
                view.to_pixel(wx + a * half_len * c - b * half_w * s, wy + a * half_len * s + b * half_w * c)
                for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))
            ]
            self._pg.draw.polygon(surface, INK, corners)

    def _draw_caption(self, surface: pygame.Surface, scene: Scene) -> None:
        text = scene.caption or f"t = {scene.time:.2f} s"
        image = self._fonts["caption"].render(text, True, INK)
        self._draw_backdrop(surface, image.get_rect(topleft=(8, 8)).inflate(10, 6))
        surface.blit(image, (8, 8))

    def _draw_backdrop(self, surface: pygame.Surface, box: pygame.Rect) -> None:
        """A translucent white box that keeps text readable over walls and trails."""
        backdrop = self._pg.Surface(box.size, self._pg.SRCALPHA)
        backdrop.fill((255, 255, 255, 220))
        surface.blit(backdrop, box.topleft)

    def _draw_scale_bar(self, surface: pygame.Surface, view: View) -> None:
        length = _nice_length(0.25 * 2.0 * view.half_width)
        pixels = round(length * view.scale)
        x0, y0 = 14, self.height - 16
        label = self._fonts["label"].render(_format_metres(length), True, INK)
        top = y0 - 6 - label.get_height()
        self._draw_backdrop(surface, self._pg.Rect(x0 - 6, top - 3, pixels + 12, y0 + 8 - (top - 3)))
        line = self._pg.draw.line
        line(surface, INK, (x0, y0), (x0 + pixels, y0), 3)
        line(surface, INK, (x0, y0 - 5), (x0, y0 + 4), 2)
        line(surface, INK, (x0 + pixels, y0 - 5), (x0 + pixels, y0 + 4), 2)
        surface.blit(label, (x0 + (pixels - label.get_width()) // 2, top))

    def _near_screen(self, px: int, py: int, margin: int) -> bool:
        """Whether a shape of ``margin`` pixels around ``(px, py)`` can touch the screen."""
        return -margin <= px <= self.width + margin and -margin <= py <= self.height + margin
