"""The navigation-function formation controller, as pure math.

Everything here follows ``docs/navigation-function.md`` (the settled form of the
paper's equations); section numbers (§) and equation numbers refer to it and to
the paper. No env, no pymunk: the inputs are the parents' reference points
*relative to the follower's output point, in the follower's frame* (metres),
which is what the observation holds and what a camera gives on real robots.
In that frame the follower's output point is the origin and its heading is 0,
so ``J(θ) = diag(1, d)``.

The generic law (§1): for a chart ``z = (l, ψ)`` of the output point and
``V = k1 f(l) + ½ k2 ψ̃²``,

    u = F⁻¹ [−k1 ρ(l) ; −k2 ψ̃],      F = [∂l/∂p ; ∂ψ/∂p] · J(θ),

implemented once in :func:`chart_command`; each chart only supplies ``l``,
``ψ̃`` and their gradients, each navigation function its barrier ``f`` and rate
``ρ``. Units: metres, seconds, radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

from baselines.barriers import OneParentGeometry, TwoParentGeometry
from formation_env.geometry import wrap_angle
from formation_env.robot import wheel_speeds
from formation_env.validation import number

InsideRate = Literal["product", "gradient"]
Saturation = Literal["scale", "clip", "none"]

#: below this, a distance (m; in the two-parent charts, of the configuration magnified by the
#: scaling (12)) is treated as zero: the chart is undefined there
TINY = 1e-9


@dataclass(frozen=True)
class Gains:
    """Gains of the law (the paper's values, §10): ``k1`` on the distance, ``k2`` on the
    angle, ``ka`` and ``kb`` on the inner and outer barriers."""

    k1: float = 3.0
    k2: float = 3.0
    ka: float = 0.05
    kb: float = 0.02

    def __post_init__(self) -> None:
        for name in ("k1", "k2"):
            number(f"gain {name}", getattr(self, name), positive=True)
        for name in ("ka", "kb"):
            number(f"gain {name}", getattr(self, name), minimum=0.0)


# --- barrier functions f(l) and their rates ρ(l) ------------------------------------------


def _excess(x: float, ratio: float) -> float:
    """``x − ln(1 + x) ≥ 0``, given ``ratio = 1 + x`` computed accurately by the caller.

    Near the goal (``|x| < 1e-3``) the difference cancels, and round-off would make ``V`` slightly
    negative (about −1e-18) and wrong in its leading digits; there the Taylor series
    ``x²/2 − x³/3 + …`` is used instead. Near a barrier the logarithm is of ``ratio`` itself,
    never of a clamped argument (§4)."""
    if abs(x) < 1e-3:
        return x * x * (0.5 - x * (1.0 / 3.0 - x * (0.25 - x * (0.2 - x / 6.0))))
    return x - math.log(ratio)


def lower_barrier(l: float, a: float, l_des: float, ka: float) -> float:
    """``f(l) = ½ l̃² + ka[(a − l_des) ln((l − a)/(l_des − a)) + l̃]`` (eq. (5)); ``+∞`` for ``l ≤ a``.

    Written ``½ l̃² + ka (l_des − a)(x − ln(1 + x))`` with ``x = l̃ / (l_des − a)``: the same
    function, with both terms ≥ 0 in floating point too."""
    if not l > a:
        return math.inf
    lt = l - l_des
    return 0.5 * lt * lt + ka * (l_des - a) * _excess(lt / (l_des - a), (l - a) / (l_des - a))


def lower_barrier_rate(l: float, a: float, l_des: float, ka: float) -> float:
    """``ρ = f'(l) = l̃ (1 + ka/(l − a))`` (eq. (5))."""
    return (l - l_des) * (1.0 + ka / (l - a))


def ring_barrier(l: float, a: float, b: float, l_des: float, ka: float, kb: float) -> float:
    """The inside function's ``f_in`` (eq. (11)), barriers at ``a`` and ``b``; ``+∞`` outside ``(a, b)``.

    ``ka[l̃ + (a − l_des) ln((l − a)/(l_des − a))] = ka (l_des − a)(x − ln(1 + x))`` with
    ``x = l̃ / (l_des − a)``, and ``−kb[l̃ + (b − l_des) ln((b − l)/(b − l_des))] =
    kb (b − l_des)(y − ln(1 + y))`` with ``y = −l̃ / (b − l_des)``: each term ≥ 0."""
    if not a < l < b:
        return math.inf
    lt = l - l_des
    inner = (l_des - a) * _excess(lt / (l_des - a), (l - a) / (l_des - a))
    outer = (b - l_des) * _excess(-lt / (b - l_des), (b - l) / (b - l_des))
    return 0.5 * lt * lt + ka * inner + kb * outer


def ring_barrier_rate(l: float, a: float, b: float, l_des: float, ka: float, kb: float, form: InsideRate) -> float:
    """``ρ_in``: the paper's product ``l̃ (1 + ka/(l − a))(1 + kb/(b − l))`` (eq. (11)) or the exact
    gradient ``f_in' = l̃ (1 + ka/(l − a) + kb/(b − l))``. Both give ``V̇ ≤ 0`` with parents at rest."""
    lt = l - l_des
    if form == "product":
        return lt * (1.0 + ka / (l - a)) * (1.0 + kb / (b - l))
    return lt * (1.0 + ka / (l - a) + kb / (b - l))


# --- charts: l, ψ and their gradients with respect to the output point -------------------


class Chart(NamedTuple):
    """A chart evaluated at the follower's output point (follower frame, SI units)."""

    l: float
    grad_l: tuple[float, float]
    psi: float  #: ψ, unwrapped
    grad_psi: tuple[float, float]


def _unit(x: float, y: float) -> tuple[float, float, float]:
    n = math.hypot(x, y)
    return (x / n, y / n, n) if n > TINY else (0.0, 0.0, n)


def one_parent_chart(rx: float, ry: float, parent_cos: float, parent_sin: float) -> Chart:
    """Chart (3) of a follower with one parent whose reference point is ``(rx, ry)`` relative to
    the output point and whose heading relative to the follower's is given by its cosine/sine:
    ``l = |p − r|``, ``ψ = arg(p − r) − θ_parent``, ``∂l/∂p = e_prᵀ``, ``∂ψ/∂p = t_prᵀ / l``."""
    ex, ey, l = _unit(-rx, -ry)
    psi = math.atan2(-ry, -rx) - math.atan2(parent_sin, parent_cos)
    return Chart(l, (ex, ey), psi, (-ey / l, ex / l) if l > TINY else (0.0, 0.0))


def shared_angle(ax: float, ay: float, bx: float, by: float) -> tuple[float, tuple[float, float]]:
    """``ψ21 = β21 − β10 = arg(p − r_b) − arg(r_b − r_a)`` and ``∂ψ21/∂p = t_pbᵀ / |p − r_b|`` (§3);
    ``r_a, r_b`` relative to the output point."""
    ex, ey, l21 = _unit(-bx, -by)
    psi = math.atan2(-by, -bx) - math.atan2(by - ay, bx - ax)
    return psi, ((-ey / l21, ex / l21) if l21 > TINY else (0.0, 0.0))


def outside_distance(ax: float, ay: float, bx: float, by: float) -> tuple[float, tuple[float, float]]:
    """``l_out = |p − r_a| + |p − r_b|`` and ``∂l_out/∂p = (e_pa + e_pb)ᵀ`` (§3)."""
    eax, eay, la = _unit(-ax, -ay)
    ebx, eby, lb = _unit(-bx, -by)
    return la + lb, (eax + ebx, eay + eby)


def inside_centre(ax: float, ay: float, bx: float, by: float, rc: float, psi21des: float) -> tuple[float, float]:
    """The inside ellipse's second focus ``c = r_b + rc (cos(β10 + ψ21des), sin(β10 + ψ21des))`` (§3)."""
    angle = math.atan2(by - ay, bx - ax) + psi21des
    return bx + rc * math.cos(angle), by + rc * math.sin(angle)


def inside_distance(
    ax: float, ay: float, bx: float, by: float, rc: float, psi21des: float
) -> tuple[float, tuple[float, float]]:
    """``l_in = |p − c| + |p − r_b|`` and ``∂l_in/∂p = (e_pc + e_pb)ᵀ`` (``c`` depends only on the parents)."""
    cx, cy = inside_centre(ax, ay, bx, by, rc, psi21des)
    ecx, ecy, lc = _unit(-cx, -cy)
    ebx, eby, lb = _unit(-bx, -by)
    return lc + lb, (ecx + ebx, ecy + eby)


# --- the generic law ------------------------------------------------------------------------


def solve_output(
    row_1: tuple[float, float],
    row_2: tuple[float, float],
    target_1: float,
    target_2: float,
    d: float,
    min_det: float = 1e-12,
) -> tuple[float, float] | None:
    """The input ``u = (v, ω)`` with ``[row_1 ; row_2] · J(0) · u = (target_1, target_2)``, where
    the rows are gradients (w.r.t. the output point, follower frame) of two chart coordinates, a
    distance-like one and an angle, and ``J(0) = diag(1, d)``: input–output linearisation.

    ``None`` where the chart is singular: where the part of ``row_1`` across ``row_2``,
    ``|det[row_1 ; row_2]| / |row_2|``, is below ``min_det`` (``det F = d · det[row_1 ; row_2]``
    since ``det J = d > 0``, §1). For a one-parent chart that part is 1; for the outside function
    it is ``s (1 + cos(β21 − β20))``, zero only on the segment between the parents (§3, (12)).
    Dividing by ``|row_2|``, the angle's gradient ``t / l``, keeps the test independent of the
    distance: an absolute threshold on ``det F ∝ 1/l`` would call a well-conditioned chart
    singular far from the parents (``l ≳ d / min_det``; for two parents
    ``l10 l21 ≳ l10des d / min_det``) and send the follower into recovery, away from them (§4),
    for good."""
    g11, g12, g21, g22 = row_1[0], row_1[1], row_2[0], row_2[1]
    det_g = g11 * g22 - g12 * g21
    det = d * det_g
    if not abs(det_g) >= min_det * math.hypot(g21, g22) or det == 0.0:  # det == 0: d · det_g underflowed
        return None
    v, w = (d * g22 * target_1 - d * g12 * target_2) / det, (g11 * target_2 - g21 * target_1) / det
    if not (math.isfinite(v) and math.isfinite(w)):  # a (near-)subnormal det: singular in floating point
        return None
    return v, w


def chart_command(
    grad_l: tuple[float, float],
    grad_psi: tuple[float, float],
    rate: float,
    psi_error: float,
    gains: Gains,
    d: float,
) -> tuple[float, float] | None:
    """``u = F⁻¹ [−k1 ρ ; −k2 ψ̃]`` with ``F = [∂l/∂p ; ∂ψ/∂p] diag(1, d)`` (§1), or ``None``
    where ``F`` is singular (only off the functions' domains)."""
    return solve_output(grad_l, grad_psi, -gains.k1 * rate, -gains.k2 * psi_error, d)


def saturate(v: float, omega: float, v_max: float, omega_max: float, mode: Saturation) -> tuple[float, float, float]:
    """Limit ``(v, ω)`` (§6). ``scale``: one common factor (keeps the direction of ``ṗ`` and so
    ``V̇ ≤ 0``); ``clip``: each component alone; ``none``. Returns ``(v, ω, factor)``."""
    if mode == "none":
        return v, omega, 1.0
    if mode == "clip":
        vc = min(v_max, max(-v_max, v))
        wc = min(omega_max, max(-omega_max, omega))
        return vc, wc, 1.0 if (vc == v and wc == omega) else 0.0
    factor = min(1.0, v_max / abs(v) if v else math.inf, omega_max / abs(omega) if omega else math.inf)
    return v * factor, omega * factor, factor


#: a command whose faster wheel is below this (m/s) is no command: it is never lifted (lifting it
#: would take factors so large that they overflow for subnormal inputs)
LIFT_FLOOR = 1e-9


def lift_dead_band(v: float, omega: float, wheel_base: float, target: float) -> tuple[float, float, float]:
    """Lift a command whose wheels all lie below ``target`` (m/s) so that its faster wheel turns at
    ``target`` (§11): ``(λv, λω)`` with ``λ = target / max(|v_R|, |v_L|) ≥ 1``.

    One common factor ``λ > 0`` keeps the direction of ``u`` and so of ``ṗ = J(θ) u``: ``V̇`` is
    multiplied by ``λ`` and keeps its sign. A command whose faster wheel is below
    :data:`LIFT_FLOOR` (none at all) or already reaches ``target`` is returned unchanged
    (``λ = 1``). Returns ``(v, ω, λ)``."""
    right, left = wheel_speeds(v, omega, wheel_base)
    peak = max(abs(right), abs(left))
    if peak < LIFT_FLOOR or peak >= target:
        return v, omega, 1.0
    factor = target / peak
    return factor * v, factor * omega, factor


def goal_distance(
    parents: Sequence[tuple[float, float, float, float]], geometry: OneParentGeometry | TwoParentGeometry
) -> float:
    """Distance (m) of the output point (the origin) from its local goal, seen from the parents
    ``(x, y, cos, sin)`` (follower frame): the env's ``local_error``. One parent: the goal is
    ``r + l10des (cos(θ_p + ψ10des), sin(θ_p + ψ10des))``; two parents a, b: it is
    ``r_b + l21des (cos(β10 + ψ21des), sin(β10 + ψ21des))``, the desired triangle turned onto
    the parents' actual base ``r_b − r_a`` (§3)."""
    if isinstance(geometry, TwoParentGeometry):
        (ax, ay, _, _), (bx, by, _, _) = parents
        angle = math.atan2(by - ay, bx - ax) + geometry.psi21des
        return math.hypot(bx + geometry.l21des * math.cos(angle), by + geometry.l21des * math.sin(angle))
    rx, ry, c, s = parents[0]
    angle = math.atan2(s, c) + geometry.psi_des
    return math.hypot(rx + geometry.l_des * math.cos(angle), ry + geometry.l_des * math.sin(angle))


def branch(psi_error_wrapped: float, previous: float | None, delta: float) -> float:
    """The ridge tie-break (§5): keep the branch of the previous ``ψ̃`` until it is more than
    ``π + δ`` away from zero; the wrapped value (``+π`` on the ridge) otherwise."""
    if previous is None or delta <= 0.0:
        return psi_error_wrapped
    shifted = psi_error_wrapped + 2.0 * math.pi * round((previous - psi_error_wrapped) / (2.0 * math.pi))
    return shifted if abs(shifted) <= math.pi + delta else psi_error_wrapped


# --- the navigation functions of one follower ----------------------------------------------


class Evaluation(NamedTuple):
    """One navigation function at the follower's output point."""

    name: str  #: "one", "outside" or "inside"
    V: float  #: ``+∞`` outside its domain
    l: float  #: chart distance (scaled where scaling applies)
    psi_error: float  #: ψ̃, wrapped into (−π, π]
    grad_l: tuple[float, float]
    grad_psi: tuple[float, float]
    rate: float  #: ρ(l); NaN outside the domain
    margin: float  #: distance to the nearest barrier as a share of its barrier gap (< 0 outside)


def evaluate_one_parent(
    rx: float, ry: float, parent_cos: float, parent_sin: float, geometry: OneParentGeometry, gains: Gains
) -> Evaluation:
    """``V1 = k1 f1(l10) + ½ k2 ψ̃10²`` (eqs. (3)–(5))."""
    chart = one_parent_chart(rx, ry, parent_cos, parent_sin)
    psi_error = wrap_angle(chart.psi - geometry.psi_des)
    l, a, l_des = chart.l, geometry.a, geometry.l_des
    f = lower_barrier(l, a, l_des, gains.ka)
    V = gains.k1 * f + 0.5 * gains.k2 * psi_error * psi_error
    rate = lower_barrier_rate(l, a, l_des, gains.ka) if l > a else math.nan
    return Evaluation("one", V, l, psi_error, chart.grad_l, chart.grad_psi, rate, (l - a) / (l_des - a))


def evaluate_two_parents(
    ax: float,
    ay: float,
    bx: float,
    by: float,
    geometry: TwoParentGeometry,
    gains: Gains,
    scaling: bool = True,
    inside_rate: InsideRate = "product",
) -> tuple[Evaluation, Evaluation]:
    """The outside and inside functions (eqs. (6)–(12)) of a follower with parents ``a``
    (the leader's role) and ``b`` (follower 1's), with the scaling (12) ``s = l10des / l10``.

    The scaled functions are the unscaled ones evaluated on the configuration magnified by ``s``
    about the output point (there ``l' = s l``, the inside offset ``rc / s`` of (12) is ``rc``,
    and ψ21 is unchanged), and that is how they are computed: then ``TINY``, below which a
    distance has no direction, is judged relative to the parents' spacing, as everything else in
    the scaled charts is, rather than in metres. Gradients come back to the real output point by
    ``∂/∂p = s ∂/∂p'``, which is ``F' = diag(s, 1) F``."""
    g = geometry
    l10 = math.hypot(bx - ax, by - ay)
    s = g.l10des / l10 if scaling and l10 > TINY else 1.0
    ax, ay, bx, by = s * ax, s * ay, s * bx, s * by  # the magnified configuration (12)
    psi, grad_psi = shared_angle(ax, ay, bx, by)
    grad_psi = (s * grad_psi[0], s * grad_psi[1])  # ∂ψ21/∂p = t21ᵀ / l21
    psi_error = wrap_angle(psi - g.psi21des)
    k1, k2 = gains.k1, gains.k2
    angle_term = 0.5 * k2 * psi_error * psi_error

    l_out, grad_out = outside_distance(ax, ay, bx, by)  # l' = s l_out
    grad_out = (s * grad_out[0], s * grad_out[1])  # s (e20 + e21)ᵀ: F' = diag(s, 1) F
    f_out = lower_barrier(l_out, g.a_out, g.l_outdes, gains.ka)
    rate_out = lower_barrier_rate(l_out, g.a_out, g.l_outdes, gains.ka) if l_out > g.a_out else math.nan
    outside = Evaluation(
        "outside", k1 * f_out + angle_term, l_out, psi_error, grad_out, grad_psi, rate_out,
        (l_out - g.a_out) / (g.l_outdes - g.a_out),
    )

    l_in, grad_in = inside_distance(ax, ay, bx, by, g.rc, g.psi21des)  # l' = s l_in
    grad_in = (s * grad_in[0], s * grad_in[1])
    f_in = ring_barrier(l_in, g.a_in, g.b, g.l_indes, gains.ka, gains.kb)
    rate_in = math.nan
    if g.a_in < l_in < g.b:
        rate_in = ring_barrier_rate(l_in, g.a_in, g.b, g.l_indes, gains.ka, gains.kb, inside_rate)
    margin_in = min((l_in - g.a_in) / (g.l_indes - g.a_in), (g.b - l_in) / (g.b - g.l_indes))
    inside = Evaluation("inside", k1 * f_in + angle_term, l_in, psi_error, grad_in, grad_psi, rate_in, margin_in)
    return outside, inside


def recovery_direction(parents: list[tuple[float, float]]) -> tuple[float, float]:
    """Unit direction that moves the output point away from its parents (§4): along
    ``e_pa + e_pb`` (one parent: ``e_pa``); deterministic where that sum vanishes."""
    sx = sy = 0.0
    first = None
    for rx, ry in parents:
        ex, ey, n = _unit(-rx, -ry)
        if n <= TINY:
            ex, ey = -1.0, 0.0  # on top of the parent: back away
        sx += ex
        sy += ey
        first = first or (ex, ey)
    n = math.hypot(sx, sy)
    if n > 1e-6:
        return sx / n, sy / n
    return -first[1], first[0]  # between two parents: step sideways, to the left of e_pa
