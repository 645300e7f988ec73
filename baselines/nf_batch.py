"""The navigation-function policy over a batch of envs: numpy arrays with a leading env axis.

This module is the **twin** of the scalar law; the **reference** is :mod:`baselines.navigation`
(the math, with the equations of ``docs/navigation-function.md``) and
:class:`baselines.nf_policy.FollowerController` (the switching, recovery and dead-band state).
Every function here is the reference function of the same name applied entrywise to float64
arrays of shape ``(num_envs,)``, written with the same operations in the same order, and
``tests/test_nf_batch.py`` holds the two equal (within 1e-9, on random and on visited
observations, with every option and the whole switching state). A change to the law is made
in the reference first, then here; the tests fail until both agree.

Chart constants are per row too: :class:`OneParentRows` and :class:`TwoParentRows` hold the
constants of :mod:`baselines.barriers` as ``(num_envs,)`` arrays, broadcast from the formation's
(:func:`one_parent_rows`, :func:`two_parent_rows`), so that constants that differ from env to
env (chart goals read from each observation) only change how the rows are built.

Off a function's domain the reference returns ``+∞`` (``V``) or ``NaN`` (``ρ``) by branching;
here every entry is computed with safe operands under ``np.errstate`` and the same values are
selected with ``np.where``. Units: metres, seconds, radians.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from baselines.barriers import OneParentGeometry, TwoParentGeometry, clearances
from baselines.navigation import LIFT_FLOOR, TINY, Gains
from formation_env.geometry import wrap_angles

Array = np.ndarray
#: ``(x, y)`` of a vector per row
Pair = tuple[Array, Array]
#: a parent seen from the follower on every row: ``(x, y, cos, sin)`` (:class:`baselines.observations.Parent`)
Parents = tuple[Array, Array, Array, Array]


class OneParentRows(NamedTuple):
    """:class:`~baselines.barriers.OneParentGeometry` per row (eqs. (3), (5)); ``(num_envs,)`` arrays."""

    l_des: Array
    psi_des: Array
    a: Array


class TwoParentRows(NamedTuple):
    """:class:`~baselines.barriers.TwoParentGeometry` per row (eqs. (6)–(12)); ``(num_envs,)`` arrays."""

    l10des: Array
    l21des: Array
    l20des: Array
    psi21des: Array
    l_outdes: Array
    a_out: Array
    rc: Array
    l_indes: Array
    a_in: Array
    b: Array


def one_parent_rows(geometry: OneParentGeometry, n_rows: int) -> OneParentRows:
    """The constants of ``geometry`` repeated over ``n_rows`` rows."""
    return OneParentRows(*(np.full(n_rows, float(getattr(geometry, name))) for name in OneParentRows._fields))


def two_parent_rows(geometry: TwoParentGeometry, n_rows: int) -> TwoParentRows:
    """The constants of ``geometry`` repeated over ``n_rows`` rows."""
    return TwoParentRows(*(np.full(n_rows, float(getattr(geometry, name))) for name in TwoParentRows._fields))


# --- chart goals read from each observation (§12): the rows built per call ----------------------


def chart_goal_points(parents: list[Parents], l: Array, psi: Array) -> Pair:
    """:func:`baselines.observations.chart_goal_point` on every row: the point (m, follower frame)
    ``r + l (cos, sin)(θ_r + ψ)`` for one parent, ``r_b + l (cos, sin)(arg(r_b − r_a) + ψ)`` for two."""
    if len(parents) == 1:
        rx, ry, c, s = parents[0]
        angle = np.arctan2(s, c) + psi
    else:
        (ax, ay, _, _), (rx, ry, _, _) = parents
        angle = np.arctan2(ry - ay, rx - ax) + psi
    return rx + l * np.cos(angle), ry + l * np.sin(angle)


def two_parent_rows_of(
    offset_a: Pair, offset_b: Pair, h: float, d: float, a_is_leader: bool, clearance: str, a_in_mode: str
) -> tuple[TwoParentRows, Array]:
    """:func:`baselines.barriers.two_parent_geometry` on every row (the constants of §3 for the
    offsets ``p − r_a``, ``p − r_b``, m), and where they are feasible: the rows on which the
    reference returns, rather than raising (``l10des > 0``, ``a_out < l_outdes``,
    ``a_in < l_indes < b``; any NaN is infeasible there too)."""
    bax, bay = offset_a[0] - offset_b[0], offset_a[1] - offset_b[1]
    l10des = np.hypot(bax, bay)
    # chart_goal_two_parents (eq. (6)): l21des = |o_b|, ψ21des = wrap(arg(o_b) − arg(o_a − o_b))
    l21des = np.hypot(offset_b[0], offset_b[1])
    psi21des = wrap_angles(np.arctan2(offset_b[1], offset_b[0]) - np.arctan2(bay, bax))
    l20des = np.hypot(offset_a[0], offset_a[1])
    delta_a = clearances(h, d, a_is_leader, clearance)
    delta_b = clearances(h, d, False, clearance)
    l_outdes = l21des + l20des
    a_out = l10des + 2.0 * max(delta_a, delta_b)
    rc = l21des - 0.5 * l10des
    l_indes = l21des + 0.5 * l10des
    cx, cy = rc * np.cos(psi21des), rc * np.sin(psi21des)
    if a_in_mode == "paper":
        a_in = delta_b + np.hypot(cx + delta_b, cy)
    elif a_in_mode == "uniform":
        a_in = rc + 2.0 * h
    else:
        raise ValueError(f"a_in_mode must be 'paper' or 'uniform', got {a_in_mode!r}")
    b = (l10des - delta_a) + np.hypot(cx + l10des - delta_a, cy)
    feasible = (l10des > 0.0) & (a_out < l_outdes) & (a_in < l_indes) & (l_indes < b)
    rows = TwoParentRows(l10des, l21des, l20des, psi21des, l_outdes, a_out, rc, l_indes, a_in, b)
    return rows, feasible


def select_rows(keep: Array, rows: TwoParentRows, other: TwoParentRows) -> TwoParentRows:
    """``rows`` where ``keep``, ``other`` elsewhere, field by field."""
    return TwoParentRows(*(np.where(keep, x, y) for x, y in zip(rows, other)))


class Evaluations(NamedTuple):
    """One navigation function on every row (:class:`baselines.navigation.Evaluation`)."""

    V: Array  #: ``+∞`` outside its domain
    psi_error: Array  #: ψ̃ wrapped into (−π, π]
    grad_l: Pair
    grad_psi: Pair
    rate: Array  #: ρ(l); NaN outside the domain
    margin: Array  #: distance to the nearest barrier as a share of its barrier gap


# --- barrier functions f(l) and their rates ρ(l) (eqs. (5), (11)) --------------------------------


def _excess(x: Array, ratio: Array) -> Array:
    """``x − ln(1 + x)`` with ``ratio = 1 + x`` (:func:`baselines.navigation._excess`): the Taylor
    series for ``|x| < 1e-3``; rows with ``ratio ≤ 0`` are off the domain and give NaN."""
    series = x * x * (0.5 - x * (1.0 / 3.0 - x * (0.25 - x * (0.2 - x / 6.0))))
    return np.where(np.abs(x) < 1e-3, series, x - np.log(np.where(ratio > 0.0, ratio, np.nan)))


def lower_barrier(l: Array, a: Array, l_des: Array, ka: float) -> Array:
    """``f(l) = ½ l̃² + ka (l_des − a)(x − ln(1 + x))``, ``x = l̃ / (l_des − a)`` (eq. (5)); ``+∞`` for ``l ≤ a``."""
    lt = l - l_des
    f = 0.5 * lt * lt + ka * (l_des - a) * _excess(lt / (l_des - a), (l - a) / (l_des - a))
    return np.where(l > a, f, math.inf)


def lower_barrier_rate(l: Array, a: Array, l_des: Array, ka: float) -> Array:
    """``ρ = l̃ (1 + ka/(l − a))`` (eq. (5)) where ``l > a``, NaN elsewhere."""
    return np.where(l > a, (l - l_des) * (1.0 + ka / (l - a)), math.nan)


def ring_barrier(l: Array, a: Array, b: Array, l_des: Array, ka: float, kb: float) -> Array:
    """``f_in`` (eq. (11)), barriers at ``a`` and ``b``; ``+∞`` outside ``(a, b)``."""
    lt = l - l_des
    inner = (l_des - a) * _excess(lt / (l_des - a), (l - a) / (l_des - a))
    outer = (b - l_des) * _excess(-lt / (b - l_des), (b - l) / (b - l_des))
    return np.where((a < l) & (l < b), 0.5 * lt * lt + ka * inner + kb * outer, math.inf)


def ring_barrier_rate(l: Array, a: Array, b: Array, l_des: Array, ka: float, kb: float, form: str) -> Array:
    """``ρ_in`` (eq. (11)): the product ``l̃ (1 + ka/(l − a))(1 + kb/(b − l))`` or the gradient
    ``l̃ (1 + ka/(l − a) + kb/(b − l))``, inside ``(a, b)``; NaN elsewhere."""
    lt = l - l_des
    if form == "product":
        rate = lt * (1.0 + ka / (l - a)) * (1.0 + kb / (b - l))
    else:
        rate = lt * (1.0 + ka / (l - a) + kb / (b - l))
    return np.where((a < l) & (l < b), rate, math.nan)


# --- charts ----------------------------------------------------------------------------------


def _unit(x: Array, y: Array) -> tuple[Array, Array, Array]:
    """``(x/n, y/n, n)``, ``(0, 0, n)`` where ``n ≤ TINY``."""
    n = np.hypot(x, y)
    ok = n > TINY
    safe = np.where(ok, n, 1.0)
    return np.where(ok, x / safe, 0.0), np.where(ok, y / safe, 0.0), n


def _tangent(ex: Array, ey: Array, l: Array) -> Pair:
    """``t / l = (−e_y, e_x) / l``, zero where ``l ≤ TINY`` (the angle's gradient, eq. (3))."""
    ok = l > TINY
    safe = np.where(ok, l, 1.0)
    return np.where(ok, -ey / safe, 0.0), np.where(ok, ex / safe, 0.0)


def evaluate_one_parent(rx: Array, ry: Array, c: Array, s: Array, g: OneParentRows, gains: Gains) -> Evaluations:
    """``V1 = k1 f1(l10) + ½ k2 ψ̃10²`` (eqs. (3)–(5)) on every row."""
    ex, ey, l = _unit(-rx, -ry)
    psi = np.arctan2(-ry, -rx) - np.arctan2(s, c)
    psi_error = wrap_angles(psi - g.psi_des)
    f = lower_barrier(l, g.a, g.l_des, gains.ka)
    V = gains.k1 * f + 0.5 * gains.k2 * psi_error * psi_error
    rate = lower_barrier_rate(l, g.a, g.l_des, gains.ka)
    return Evaluations(V, psi_error, (ex, ey), _tangent(ex, ey, l), rate, (l - g.a) / (g.l_des - g.a))


def evaluate_two_parents(
    ax: Array, ay: Array, bx: Array, by: Array, g: TwoParentRows, gains: Gains, scaling: bool, inside_rate: str
) -> tuple[Evaluations, Evaluations]:
    """The outside and inside functions (eqs. (6)–(12)) on every row, computed on the configuration
    magnified by the scaling (12) ``s = l10des / l10`` about the output point, gradients brought
    back by ``∂/∂p = s ∂/∂p'`` (see :func:`baselines.navigation.evaluate_two_parents`)."""
    l10 = np.hypot(bx - ax, by - ay)
    if scaling:
        s = np.where(l10 > TINY, g.l10des / np.where(l10 > TINY, l10, 1.0), 1.0)
    else:
        s = np.ones_like(l10)
    ax, ay, bx, by = s * ax, s * ay, s * bx, s * by  # the magnified configuration (12)
    # ψ21 = β21 − β10 and ∂ψ21/∂p = t_pbᵀ / |p − r_b| (§3)
    ebx, eby, lb = _unit(-bx, -by)
    psi = np.arctan2(-by, -bx) - np.arctan2(by - ay, bx - ax)
    tx, ty = _tangent(ebx, eby, lb)
    grad_psi = (s * tx, s * ty)
    psi_error = wrap_angles(psi - g.psi21des)
    k1, k2 = gains.k1, gains.k2
    angle_term = 0.5 * k2 * psi_error * psi_error

    # outside: l_out = |p − r_a| + |p − r_b|, ∂l_out/∂p = (e_pa + e_pb)ᵀ
    eax, eay, la = _unit(-ax, -ay)
    l_out = la + lb
    grad_out = (s * (eax + ebx), s * (eay + eby))
    f_out = lower_barrier(l_out, g.a_out, g.l_outdes, gains.ka)
    rate_out = lower_barrier_rate(l_out, g.a_out, g.l_outdes, gains.ka)
    outside = Evaluations(
        k1 * f_out + angle_term, psi_error, grad_out, grad_psi, rate_out, (l_out - g.a_out) / (g.l_outdes - g.a_out)
    )

    # inside: c = r_b + rc (cos(β10 + ψ21des), sin(β10 + ψ21des)), l_in = |p − c| + |p − r_b|
    angle = np.arctan2(by - ay, bx - ax) + g.psi21des
    cx, cy = bx + g.rc * np.cos(angle), by + g.rc * np.sin(angle)
    ecx, ecy, lc = _unit(-cx, -cy)
    l_in = lc + lb
    grad_in = (s * (ecx + ebx), s * (ecy + eby))
    f_in = ring_barrier(l_in, g.a_in, g.b, g.l_indes, gains.ka, gains.kb)
    rate_in = ring_barrier_rate(l_in, g.a_in, g.b, g.l_indes, gains.ka, gains.kb, inside_rate)
    margin_in = np.minimum((l_in - g.a_in) / (g.l_indes - g.a_in), (g.b - l_in) / (g.b - g.l_indes))
    inside = Evaluations(k1 * f_in + angle_term, psi_error, grad_in, grad_psi, rate_in, margin_in)
    return outside, inside


# --- the generic law (§1), saturation (§6), ridge (§5), recovery (§4), dead band (§11) ----------


def chart_command(
    e: Evaluations, psi_error: Array, gains: Gains, d: float, min_det: float = 1e-12
) -> tuple[Array, Array, Array]:
    """``u = F⁻¹ [−k1 ρ ; −k2 ψ̃]``, ``F = [∂l/∂p ; ∂ψ/∂p] diag(1, d)`` (§1,
    :func:`baselines.navigation.solve_output`): ``(v, ω, ok)``, ``ok`` false where ``F`` is
    singular (``|det[∂l/∂p ; ∂ψ/∂p]| < min_det |∂ψ/∂p|``) or the solution is not finite."""
    (g11, g12), (g21, g22) = e.grad_l, e.grad_psi
    target_1, target_2 = -gains.k1 * e.rate, -gains.k2 * psi_error
    det_g = g11 * g22 - g12 * g21
    det = d * det_g
    ok = (np.abs(det_g) >= min_det * np.hypot(g21, g22)) & (det != 0.0)
    safe = np.where(ok, det, 1.0)
    v, w = (d * g22 * target_1 - d * g12 * target_2) / safe, (g11 * target_2 - g21 * target_1) / safe
    ok &= np.isfinite(v) & np.isfinite(w)
    return v, w, ok


def saturate(v: Array, omega: Array, v_max: float, omega_max: float, mode: str) -> tuple[Array, Array, Array]:
    """Limit ``(v, ω)`` (§6): ``scale`` by one common factor, ``clip`` each, or ``none``; ``(v, ω, factor)``."""
    if mode == "none":
        return v, omega, np.ones_like(v)
    if mode == "clip":
        vc = np.minimum(v_max, np.maximum(-v_max, v))
        wc = np.minimum(omega_max, np.maximum(-omega_max, omega))
        return vc, wc, np.where((vc == v) & (wc == omega), 1.0, 0.0)
    fv = np.where(v != 0.0, v_max / np.where(v != 0.0, np.abs(v), 1.0), math.inf)
    fw = np.where(omega != 0.0, omega_max / np.where(omega != 0.0, np.abs(omega), 1.0), math.inf)
    factor = np.minimum(1.0, np.minimum(fv, fw))
    return v * factor, omega * factor, factor


def branch(psi_error: Array, previous: Array, delta: float) -> Array:
    """The ridge tie-break (§5): the branch of ``previous`` (NaN: none) unless it lies more than
    ``π + δ`` from zero; the wrapped value otherwise."""
    if delta <= 0.0:
        return psi_error
    shifted = psi_error + 2.0 * math.pi * np.round((previous - psi_error) / (2.0 * math.pi))
    keep = ~np.isnan(previous) & (np.abs(shifted) <= math.pi + delta)
    return np.where(keep, shifted, psi_error)


def recovery_direction(parents: list[Pair]) -> Pair:
    """Unit direction away from the parents (§4): along ``Σ e_p·``, sideways to the left of the
    first parent's ``e`` where that sum vanishes; ``(−1, 0)`` for a parent on top of the point."""
    sx = sy = first = None
    for rx, ry in parents:
        ex, ey, n = _unit(-rx, -ry)
        on_top = n <= TINY
        ex, ey = np.where(on_top, -1.0, ex), np.where(on_top, 0.0, ey)
        sx, sy = (ex, ey) if sx is None else (sx + ex, sy + ey)
        first = first or (ex, ey)
    n = np.hypot(sx, sy)
    ok = n > 1e-6
    safe = np.where(ok, n, 1.0)
    return np.where(ok, sx / safe, -first[1]), np.where(ok, sy / safe, first[0])


def wheel_speeds(v: Array, omega: Array, wheel_base: float) -> Pair:
    """``(v_R, v_L) = v ± ½ ω L`` (m/s), as :func:`formation_env.robot.wheel_speeds`."""
    half = 0.5 * omega * wheel_base
    return v + half, v - half


def lift_dead_band(v: Array, omega: Array, wheel_base: float, target: float) -> tuple[Array, Array, Array]:
    """``(λv, λω, λ)`` with ``λ = target / max(|v_R|, |v_L|)`` where that peak lies in
    ``[LIFT_FLOOR, target)``, else ``λ = 1`` (§11, :func:`baselines.navigation.lift_dead_band`)."""
    right, left = wheel_speeds(v, omega, wheel_base)
    peak = np.maximum(np.abs(right), np.abs(left))
    lift = (peak >= LIFT_FLOOR) & (peak < target)
    factor = np.where(lift, target / np.where(lift, peak, 1.0), 1.0)
    return np.where(lift, factor * v, v), np.where(lift, factor * omega, omega), factor


def goal_distance_one(rx: Array, ry: Array, c: Array, s: Array, g: OneParentRows) -> Array:
    """Distance (m) from the local goal ``r + l10des (cos(θ_p + ψ10des), sin(θ_p + ψ10des))``."""
    angle = np.arctan2(s, c) + g.psi_des
    return np.hypot(rx + g.l_des * np.cos(angle), ry + g.l_des * np.sin(angle))


def goal_distance_two(ax: Array, ay: Array, bx: Array, by: Array, g: TwoParentRows) -> Array:
    """Distance (m) from the local goal ``r_b + l21des (cos(β10 + ψ21des), sin(β10 + ψ21des))`` (§3)."""
    angle = np.arctan2(by - ay, bx - ax) + g.psi21des
    return np.hypot(bx + g.l21des * np.cos(angle), by + g.l21des * np.sin(angle))
