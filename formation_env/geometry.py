"""Planar geometry of unicycle robots: frames, output points, charts.

Pure functions on Python floats (scalars are several times faster than small
numpy arrays on the hot path), and at the end their batched numpy forms, which
take arrays with any leading batch dimensions (``poses[..., n, 3]``). Every length
is in metres, every angle in radians. Notation follows ``docs/navigation-function.md`` §1 and the paper:

* robot *i* has centre ``c_i = (X_i, Y_i)`` (wheel-axle centre) and heading ``θ_i``;
* its output point is ``p_i = c_i + d (cos θ_i, sin θ_i)``;
* the leader is referenced by its centre ``c0``, followers by their output points;
* a chart of a follower's output point is a pair ``(l, ψ)`` of a distance and an angle.

Nothing here imports anything else of the package.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: float) -> float:
    """Wrap an angle into ``(-π, π]`` (radians); ``±π`` maps to ``+π`` (tie-break of docs §5)."""
    wrapped = math.remainder(angle, TWO_PI)  # in [-π, π]
    return math.pi if wrapped == -math.pi else wrapped


def output_point(x: float, y: float, theta: float, d: float) -> tuple[float, float]:
    """Output point ``p = c + d (cos θ, sin θ)`` of a robot at centre ``(x, y)`` (m)."""
    return x + d * math.cos(theta), y + d * math.sin(theta)


def centre_from_output_point(px: float, py: float, theta: float, d: float) -> tuple[float, float]:
    """Inverse of :func:`output_point`: the centre of a robot whose output point is ``(px, py)``."""
    return px - d * math.cos(theta), py - d * math.sin(theta)


def to_frame(x: float, y: float, ox: float, oy: float, theta: float) -> tuple[float, float]:
    """Coordinates of world point ``(x, y)`` in the frame at ``(ox, oy)`` rotated by ``theta``."""
    c, s = math.cos(theta), math.sin(theta)
    dx, dy = x - ox, y - oy
    return c * dx + s * dy, -s * dx + c * dy


def from_frame(x: float, y: float, ox: float, oy: float, theta: float) -> tuple[float, float]:
    """World coordinates of point ``(x, y)`` given in the frame at ``(ox, oy)`` rotated by ``theta``."""
    c, s = math.cos(theta), math.sin(theta)
    return ox + c * x - s * y, oy + s * x + c * y


def output_jacobian(theta: float, d: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """``J(θ)`` with ``ṗ = J(θ) (v, ω)``: ``[[cos θ, −d sin θ], [sin θ, d cos θ]]``, ``det J = d``."""
    c, s = math.cos(theta), math.sin(theta)
    return (c, -d * s), (s, d * c)


def unicycle_arc(
    x: float, y: float, theta: float, v: float, omega: float, dt: float
) -> tuple[float, float, float]:
    """Exact unicycle motion for time ``dt`` (s) at constant ``(v, ω)`` (m/s, rad/s).

    The chord of the arc points along the mid-step heading and has length
    ``v dt sinc(ω dt / 2)``; for ``ω → 0`` it is a straight segment.
    """
    half = 0.5 * omega * dt
    chord = v * dt * (math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0)
    mid = theta + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), theta + omega * dt


# --- charts (l, ψ) of a follower's output point ---------------------------------------


def chart_one_parent(
    px: float, py: float, rx: float, ry: float, parent_theta: float
) -> tuple[float, float]:
    """Chart of a follower with one parent, eq. (3): ``l = |p − r|``, ``ψ = arg(p − r) − θ_parent``.

    ``r`` is the parent's reference point (centre if it is the leader, output
    point otherwise). ``ψ`` is wrapped into ``(−π, π]``.
    """
    dx, dy = px - rx, py - ry
    return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - parent_theta)


def chart_two_parents(
    px: float, py: float, ax: float, ay: float, bx: float, by: float
) -> tuple[float, float]:
    """Chart of a follower with parents ``a`` (leader's role) and ``b`` (follower 1's role).

    ``l = |p − r_b|`` and ``ψ = arg(p − r_b) − arg(r_b − r_a)`` (``l21``
    and ``ψ21 = β21 − β10``), ψ wrapped into ``(−π, π]``. Rotation invariant.
    """
    dx, dy = px - bx, py - by
    return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - math.atan2(by - ay, bx - ax))


def rotate(x: float, y: float, c: float, s: float) -> tuple[float, float]:
    """Rotate ``(x, y)`` by the angle whose cosine and sine are ``c`` and ``s``."""
    return c * x - s * y, s * x + c * y


def desired_one_parent(
    rx: float, ry: float, c_parent: float, s_parent: float, ox: float, oy: float
) -> tuple[float, float]:
    """Desired output point of a follower with one parent (the goal of chart (3)).

    ``(ox, oy)`` is the desired offset ``p_des − r_des`` in the leader's frame,
    which in formation is also the parent's frame; it is carried by the
    parent at ``r`` with heading cosine/sine ``(c_parent, s_parent)``.
    """
    dx, dy = rotate(ox, oy, c_parent, s_parent)
    return rx + dx, ry + dy


def desired_two_parents(
    ax: float, ay: float, bx: float, by: float, oax: float, oay: float, obx: float, oby: float
) -> tuple[float, float]:
    """Desired output point of a follower with parents ``a`` and ``b`` (the goal of chart (6)).

    ``(oax, oay)`` and ``(obx, oby)`` are the desired offsets ``p_des − r_a,des`` and
    ``p_des − r_b,des`` (leader frame). The desired triangle is rotated onto the
    actual base ``r_a → r_b`` and attached at ``r_b``: distance ``l21des`` from
    ``b`` at angle ``ψ21des`` from the direction ``a → b``.
    """
    ux, uy = bx - ax, by - ay  # actual base r_b − r_a
    wx, wy = oax - obx, oay - oby  # desired base r_b,des − r_a,des
    norm = math.hypot(ux, uy) * math.hypot(wx, wy)
    if norm == 0.0:  # coincident parents: no direction to rotate onto, keep the leader frame
        c, s = 1.0, 0.0
    else:
        c, s = (ux * wx + uy * wy) / norm, (wx * uy - wy * ux) / norm
    dx, dy = rotate(obx, oby, c, s)
    return bx + dx, by + dy


def chart_goal_one_parent(offset: tuple[float, float]) -> tuple[float, float]:
    """Desired chart ``(l_des, ψ_des) = (|o|, arg o)`` of a follower with one parent, eq. (3), for
    its desired offset ``o = p_des − r_des`` (m, leader frame): §2 of ``docs/navigation-function.md``."""
    return math.hypot(offset[0], offset[1]), math.atan2(offset[1], offset[0])


def chart_goal_two_parents(
    offset_a: tuple[float, float], offset_b: tuple[float, float]
) -> tuple[float, float]:
    """Desired shared chart ``(l21des, ψ21des)`` of a follower with parents ``a`` and ``b``, eq. (6).

    ``o_a = p_des − r_a,des`` and ``o_b = p_des − r_b,des`` (m, leader frame); §3:
    ``l21des = |o_b|``, ``ψ21des = wrap(arg(o_b) − arg(o_a − o_b))``.
    """
    base_x, base_y = offset_a[0] - offset_b[0], offset_a[1] - offset_b[1]  # r_b,des − r_a,des
    return math.hypot(offset_b[0], offset_b[1]), wrap_angle(
        math.atan2(offset_b[1], offset_b[0]) - math.atan2(base_y, base_x)
    )


def overlapping_pair(
    points: Sequence[Sequence[float]], min_distance: float
) -> tuple[int, int, float] | None:
    """The first pair ``(i, j, distance)`` of points closer than ``min_distance`` (m), or ``None``."""
    for i in range(len(points)):
        xi, yi = points[i][0], points[i][1]
        for j in range(i + 1, len(points)):
            gap = math.hypot(points[j][0] - xi, points[j][1] - yi)
            if gap < min_distance:
                return i, j, gap
    return None


# --- batched forms: numpy arrays with any leading batch dimensions --------------------


def batched(name: str, value: object, *tail: int) -> np.ndarray:
    """``value`` as a float array of shape ``(..., *tail)``; ``ValueError`` naming ``name`` unless
    it is numeric, of that trailing shape and finite."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers of shape (..., {', '.join(map(str, tail))})") from None
    if arr.shape[arr.ndim - len(tail):] != tail or arr.ndim < len(tail):
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, tail))}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} is not finite")
    return arr


def last_axis_min(values: np.ndarray) -> np.ndarray:
    """``values.min(axis=-1)`` for a short last axis (a few robots), as one elementwise
    ``np.minimum`` per column: numpy's reduction over a short axis pays per row."""
    out = values[..., 0].copy()
    for i in range(1, values.shape[-1]):
        np.minimum(out, values[..., i], out=out)
    return out


def last_axis_max(values: np.ndarray) -> np.ndarray:
    """``values.max(axis=-1)`` for a short last axis, as :func:`last_axis_min`."""
    out = values[..., 0].copy()
    for i in range(1, values.shape[-1]):
        np.maximum(out, values[..., i], out=out)
    return out


def wrap_angles(angle: np.ndarray) -> np.ndarray:
    """:func:`wrap_angle` of every entry, bit for bit: ``fmod`` is exact, and so is the one
    correction by ``2π`` (Sterbenz), so the result is the unique exact remainder in ``(−π, π]``."""
    wrapped = np.fmod(angle, TWO_PI)  # in (−2π, 2π), exact
    wrapped = np.where(wrapped > math.pi, wrapped - TWO_PI, wrapped)
    return np.where(wrapped <= -math.pi, wrapped + TWO_PI, wrapped)


def headings(theta: np.ndarray) -> np.ndarray:
    """Unit vectors ``(cos θ, sin θ)`` of headings ``theta[...]``: shape ``(..., 2)``."""
    return np.stack((np.cos(theta), np.sin(theta)), axis=-1)


def reference_points(poses: np.ndarray, d: float) -> np.ndarray:
    """Reference points of robots at ``poses[..., n, 3] = (X, Y, θ)``, leader first (§1): the
    leader's centre ``c0`` and every follower's output point ``p_i = c_i + d (cos θ_i, sin θ_i)``."""
    points = poses[..., :2] + d * headings(poses[..., 2])
    points[..., 0, :] = poses[..., 0, :2]
    return points


@dataclass(frozen=True, eq=False)
class FrameGeometry:
    """The geometry one frame shares between the observation, the errors and the reward,
    computed once by :func:`frame_geometry` from poses ``[..., n, 3]`` (m, rad), leader first:
    ``cos``, ``sin`` of every heading ``[..., n]`` and the reference points ``points[..., n, 2]``
    (§1: the leader's centre ``c0``, every follower's output point ``p_i``) for the
    output-point distance ``d`` (m). The reference functions of ``observation`` and ``reward``
    take one in place of ``poses``."""

    poses: np.ndarray  #: ``[..., n, 3]`` checked poses ``(X, Y, θ)`` (m, rad)
    d: float  #: output-point distance (m) of the reference points
    cos: np.ndarray  #: ``cos θ_i``, ``[..., n]``
    sin: np.ndarray  #: ``sin θ_i``, ``[..., n]``
    rx: np.ndarray  #: reference points' ``x`` (m, world), ``[..., n]``
    ry: np.ndarray  #: reference points' ``y`` (m, world), ``[..., n]``
    rows: np.ndarray  #: ``[4, ..., n]``: ``cos``, ``sin``, ``rx``, ``ry`` stacked (they are its rows)

    @property
    def points(self) -> np.ndarray:
        """Reference points ``r_i = (rx, ry)`` (m, world), ``[..., n, 2]`` (a new array)."""
        return np.stack((self.rx, self.ry), axis=-1)


def frame_geometry(
    poses: np.ndarray, d: float, heading: tuple[np.ndarray, np.ndarray] | None = None
) -> FrameGeometry:
    """The :class:`FrameGeometry` of ``poses[..., n, 3]`` (float, already checked, e.g. by
    :func:`batched`) for output-point distance ``d`` (m): one ``cos`` and one ``sin`` per robot,
    or the ``heading = (cos θ, sin θ)`` a caller already has (``[..., n]`` each, e.g. from
    :func:`unicycle_arcs`). ``cos``, ``sin``, ``rx``, ``ry`` are the rows of one ``[4, ..., n]``
    array (:attr:`FrameGeometry.rows`), so that one gather picks all four for a set of robots."""
    theta = poses[..., 2]
    rows = np.empty((4,) + theta.shape)
    c, s, rx, ry = rows
    if heading is None:
        np.cos(theta, out=c)
        np.sin(theta, out=s)
    else:
        c[...], s[...] = heading
    np.add(poses[..., 0], np.multiply(c, d, out=rx), out=rx)  # p_i = c_i + d (cos θ_i, sin θ_i)
    np.add(poses[..., 1], np.multiply(s, d, out=ry), out=ry)
    rx[..., 0], ry[..., 0] = poses[..., 0, 0], poses[..., 0, 1]  # the leader is referenced by its centre
    return FrameGeometry(poses, float(d), c, s, rx, ry, rows)


def frame_of(name: str, poses: object, n: int, d: float | None) -> FrameGeometry:
    """``poses`` as the :class:`FrameGeometry` of ``n`` robots at output-point distance ``d`` (m):
    a :class:`FrameGeometry` is checked and passed through, anything else checked as ``name``
    (:func:`batched`) and measured. ``d = None``: a given geometry of any ``d``; an array at ``d = 0``
    (for functions that read only the poses and headings). ``ValueError`` for a geometry of another
    number of robots or another ``d``."""
    if isinstance(poses, FrameGeometry):
        if poses.poses.shape[-2] != n:
            raise ValueError(f"{name} is the geometry of {poses.poses.shape[-2]} robots, expected {n}")
        if d is not None and poses.d != d:
            raise ValueError(f"{name} is the geometry for d = {poses.d} m, expected d = {d} m")
        return poses
    return frame_geometry(batched(name, poses, n, 3), 0.0 if d is None else d)


def into_frame(vector: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """World vectors ``vector[..., 2]`` in the frame of heading ``theta[...]``: ``R(θ)ᵀ v``."""
    c, s = np.cos(theta), np.sin(theta)
    x, y = vector[..., 0], vector[..., 1]
    return np.stack((c * x + s * y, c * y - s * x), axis=-1)


def rotated(vector: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Vectors ``vector[..., 2]`` rotated by the angles of cosines ``c`` and sines ``s``: ``R v``."""
    x, y = vector[..., 0], vector[..., 1]
    return np.stack((c * x - s * y, s * x + c * y), axis=-1)


def bearing(vector: np.ndarray) -> np.ndarray:
    """``arg v`` of vectors ``vector[..., 2]`` (rad, in ``[−π, π]``)."""
    return np.arctan2(vector[..., 1], vector[..., 0])


def norm(vector: np.ndarray) -> np.ndarray:
    """``|v|`` of vectors ``vector[..., 2]`` (m)."""
    return np.hypot(vector[..., 0], vector[..., 1])


def lengths(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """``|(dx, dy)| = √(dx² + dy²)`` of every entry (m): :func:`math.hypot` to an ulp for the
    lengths an env meets (no overflow below 1e150 m), several times faster than ``np.hypot``."""
    out = np.multiply(dx, dx)
    out += dy * dy
    return np.sqrt(out, out=out)


def unicycle_arcs(
    x: np.ndarray,
    y: np.ndarray,
    theta: np.ndarray,
    v: np.ndarray,
    omega: np.ndarray,
    dt: float,
    out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    heading: tuple[np.ndarray, np.ndarray] | None = None,
    new_heading: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`unicycle_arc` of every entry (same shapes; m, rad, m/s, rad/s; ``dt`` in s): the
    chord ``v dt sinc(ω dt / 2)`` along the mid-step heading, the series ``1 − h²/6`` for
    ``|h| ≤ 1e-9`` as in the scalar form.

    ``out``: three arrays for the new ``x, y, θ`` (they may be ``x, y, theta`` themselves: the
    step in place). ``heading``: ``(cos θ, sin θ)`` if the caller has them (the frame's
    geometry); then the mid-step direction is ``R(h) (cos θ, sin θ)`` with ``h = ω dt / 2``
    (angle addition: ``cos(θ + h) = cos θ cos h − sin θ sin h``, ``sin(θ + h) = sin θ cos h +
    cos θ sin h``), trigonometry of the small ``h`` only, equal to the direct form to rounding.
    ``new_heading`` (with ``heading``): two arrays that receive ``(cos, sin)`` of the new heading
    ``θ + 2h``, one more turn by ``h`` of the mid-step direction (no trigonometry at all; each
    step's rounding adds to the last, so a caller refreshes them from ``θ`` now and then).
    """
    half = np.asarray(0.5 * omega * dt)  # h = ω dt / 2, an array (written in place below)
    sin_half = np.sin(half)
    small = np.abs(half) <= 1e-9
    if small.any():
        safe = np.where(small, 1.0, half)  # no 0/0 where the series is used
        sinc = np.where(small, 1.0 - half * half / 6.0, sin_half / safe)  # sin_half = sin(safe) there
    else:  # the usual case: no series needed
        sinc = np.divide(sin_half, half)
    chord = v * dt
    chord *= sinc  # v dt sinc(h)
    if heading is None:
        mid = np.add(theta, half)  # the mid-step heading θ + h
        cos_mid, sin_mid = np.cos(mid), np.sin(mid)
    else:
        c, s = heading
        cos_half = np.cos(half)
        cos_mid = c * cos_half
        cos_mid -= s * sin_half  # cos(θ + h)
        sin_mid = s * cos_half
        sin_mid += c * sin_half  # sin(θ + h)
        if new_heading is not None:  # (cos, sin)(θ + 2h) = R(h) (cos, sin)(θ + h)
            c_new, s_new = new_heading
            np.subtract(cos_mid * cos_half, sin_mid * sin_half, out=c_new)
            np.add(sin_mid * cos_half, cos_mid * sin_half, out=s_new)
    cos_mid *= chord
    sin_mid *= chord
    x_out, y_out, theta_out = out if out is not None else (None, None, None)
    turn = np.multiply(omega, dt, out=half)  # ω dt (h is not needed any more)
    return np.add(x, cos_mid, out=x_out), np.add(y, sin_mid, out=y_out), np.add(theta, turn, out=theta_out)
