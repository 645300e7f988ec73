"""The navigation functions: positive, zero only at the goal, and their derivatives are right."""

import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from baselines import navigation as N
from baselines.barriers import one_parent_geometry, two_parent_geometry
from formation_env.geometry import chart_one_parent, chart_two_parents, output_point, unicycle_arc

GAINS = N.Gains()
D = 0.04


def shifted(points, dx, dy):
    """Parents' reference points seen from an output point moved by (dx, dy) (follower frame)."""
    return [(x - dx, y - dy) for x, y in points]


# --- geometries ---------------------------------------------------------------------------

one_parent_cases = st.tuples(st.floats(0.3, 1.2), st.floats(-math.pi, math.pi), st.floats(0.02, 0.06))


@st.composite
def two_parent_cases(draw):
    """A feasible two-parent geometry: parents a, b and the goal, all in one frame."""
    l10 = draw(st.floats(0.4, 1.2))
    l21 = draw(st.floats(0.4, 1.2))
    turn = draw(st.floats(0.7, 2.5))  # goal direction from b, relative to a → b
    h = draw(st.floats(0.02, 0.06))
    a, b = (0.0, 0.0), (l10, 0.0)
    goal = (l10 + l21 * math.cos(turn), l21 * math.sin(turn))
    try:
        g = two_parent_geometry((goal[0] - a[0], goal[1] - a[1]), (goal[0] - b[0], goal[1] - b[1]), h, D)
    except ValueError:
        assume(False)
    return a, b, goal, g


# --- V ≥ 0, zero only at the goal -----------------------------------------------------------


@settings(max_examples=80, deadline=None)
@given(one_parent_cases, st.floats(-2, 2), st.floats(-2, 2), st.floats(-math.pi, math.pi))
def test_one_parent_V_is_positive_and_zero_only_at_the_goal(case, px, py, parent_heading):
    l_des, psi_des, h = case
    g = one_parent_geometry((l_des * math.cos(psi_des), l_des * math.sin(psi_des)), h, D)
    c, s = math.cos(parent_heading), math.sin(parent_heading)
    # the goal, as the follower (at the origin) sees its parent
    goal = (l_des * math.cos(parent_heading + psi_des), l_des * math.sin(parent_heading + psi_des))
    at_goal = N.evaluate_one_parent(-goal[0], -goal[1], c, s, g, GAINS)
    assert at_goal.V == pytest.approx(0.0, abs=1e-12)
    elsewhere = N.evaluate_one_parent(-px, -py, c, s, g, GAINS)
    if math.dist((px, py), goal) > 1e-4:
        assert elsewhere.V > 0.0
    if math.hypot(px, py) <= g.a:
        assert elsewhere.V == math.inf


@settings(max_examples=80, deadline=None)
@given(two_parent_cases(), st.floats(-2, 3), st.floats(-2, 2), st.booleans())
def test_two_parent_Vs_are_positive_and_zero_only_at_the_goal(case, px, py, scaling):
    a, b, goal, g = case
    parents = [a, b]
    rel = shifted(parents, *goal)
    for e in N.evaluate_two_parents(*rel[0], *rel[1], g, GAINS, scaling):
        assert e.V == pytest.approx(0.0, abs=1e-12), e.name
    rel = shifted(parents, px, py)
    for e in N.evaluate_two_parents(*rel[0], *rel[1], g, GAINS, scaling):
        if math.dist((px, py), goal) > 1e-4:
            assert e.V > 0.0, e.name


# --- derivatives -------------------------------------------------------------------------------


def numeric_gradient(fn, h=1e-7):
    return ((fn(h, 0.0) - fn(-h, 0.0)) / (2 * h), (fn(0.0, h) - fn(0.0, -h)) / (2 * h))


@settings(max_examples=60, deadline=None)
@given(one_parent_cases, st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
def test_one_parent_gradient_of_V_matches_finite_differences(case, rx, ry, heading):
    l_des, psi_des, h = case
    g = one_parent_geometry((l_des * math.cos(psi_des), l_des * math.sin(psi_des)), h, D)
    c, s = math.cos(heading), math.sin(heading)
    e = N.evaluate_one_parent(rx, ry, c, s, g, GAINS)
    assume(math.isfinite(e.V) and e.margin > 0.05 and abs(e.psi_error) < 3.0)
    # ∇V = k1 ρ ∇l + k2 ψ̃ ∇ψ, with ρ = f1' exactly (eq. (5))
    expected = tuple(GAINS.k1 * e.rate * gl + GAINS.k2 * e.psi_error * gp for gl, gp in zip(e.grad_l, e.grad_psi))
    numeric = numeric_gradient(lambda dx, dy: N.evaluate_one_parent(rx - dx, ry - dy, c, s, g, GAINS).V)
    assert numeric == pytest.approx(expected, rel=1e-4, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(two_parent_cases(), st.floats(-1.5, 2.5), st.floats(-1.5, 1.5), st.booleans())
def test_two_parent_gradients_of_V_match_finite_differences(case, px, py, scaling):
    a, b, goal, g = case
    rel = shifted([a, b], px, py)
    out, ins = N.evaluate_two_parents(*rel[0], *rel[1], g, GAINS, scaling, inside_rate="gradient")
    for index, e in enumerate((out, ins)):
        if not (math.isfinite(e.V) and e.margin > 0.05 and abs(e.psi_error) < 3.0):
            continue
        expected = tuple(GAINS.k1 * e.rate * gl + GAINS.k2 * e.psi_error * gp for gl, gp in zip(e.grad_l, e.grad_psi))

        def V(dx, dy, index=index):
            r = shifted([a, b], px + dx, py + dy)
            return N.evaluate_two_parents(*r[0], *r[1], g, GAINS, scaling, inside_rate="gradient")[index].V

        assert numeric_gradient(V) == pytest.approx(expected, rel=1e-4, abs=1e-6), e.name


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi),  # follower pose
    st.floats(-0.5, 0.5), st.floats(-4, 4),  # its input
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-math.pi, math.pi)),  # parent a pose
    st.tuples(st.floats(-1, 1), st.floats(-1, 1)),  # parent b's reference point
)
def test_F_from_the_charts_matches_the_motion_of_l_and_psi(x, y, theta, v, w, parent, b):
    """Along a unicycle motion with parents at rest, d(l, ψ)/dt = F u (F of docs/navigation-function.md §1)."""
    ax, ay, atheta = parent
    p = output_point(x, y, theta, D)
    assume(math.dist(p, (ax, ay)) > 0.1 and math.dist(p, b) > 0.1 and math.dist((ax, ay), b) > 0.1)
    c, s = math.cos(theta), math.sin(theta)

    def in_frame(qx, qy):
        dx, dy = qx - p[0], qy - p[1]
        return c * dx + s * dy, -s * dx + c * dy

    dt = 1e-6
    x1, y1, t1 = unicycle_arc(x, y, theta, v, w, dt)
    p1 = output_point(x1, y1, t1, D)
    # one parent
    chart = N.one_parent_chart(*in_frame(ax, ay), math.cos(atheta - theta), math.sin(atheta - theta))
    l0, psi0 = chart_one_parent(*p, ax, ay, atheta)
    l1, psi1 = chart_one_parent(*p1, ax, ay, atheta)
    F_u = (chart.grad_l[0] * v + D * chart.grad_l[1] * w, chart.grad_psi[0] * v + D * chart.grad_psi[1] * w)
    assert ((l1 - l0) / dt, math.remainder(psi1 - psi0, 2 * math.pi) / dt) == pytest.approx(F_u, rel=1e-3, abs=1e-4)
    # two parents: the shared angle and the outside distance
    ra, rb = in_frame(ax, ay), in_frame(*b)
    psi, grad_psi = N.shared_angle(*ra, *rb)
    l_out, grad_out = N.outside_distance(*ra, *rb)
    l0, psi0 = chart_two_parents(*p, ax, ay, *b)
    l1, psi1 = chart_two_parents(*p1, ax, ay, *b)
    assert math.remainder(psi1 - psi0, 2 * math.pi) / dt == pytest.approx(
        grad_psi[0] * v + D * grad_psi[1] * w, rel=1e-3, abs=1e-4
    )
    lo0 = math.dist(p, (ax, ay)) + math.dist(p, b)
    lo1 = math.dist(p1, (ax, ay)) + math.dist(p1, b)
    assert l_out == pytest.approx(lo0, abs=1e-12)
    assert (lo1 - lo0) / dt == pytest.approx(grad_out[0] * v + D * grad_out[1] * w, rel=1e-3, abs=1e-4)


def test_chart_law_descends_V_in_chart_coordinates():
    """u = F⁻¹[−k1 ρ; −k2 ψ̃] gives l̇ = −k1 ρ and ψ̇ = −k2 ψ̃ (input–output linearisation)."""
    grad_l, grad_psi = (0.6, 0.8), (-0.8 / 0.7, 0.6 / 0.7)
    v, w = N.chart_command(grad_l, grad_psi, 0.2, 0.3, GAINS, D)
    assert grad_l[0] * v + D * grad_l[1] * w == pytest.approx(-GAINS.k1 * 0.2)
    assert grad_psi[0] * v + D * grad_psi[1] * w == pytest.approx(-GAINS.k2 * 0.3)
    assert N.chart_command((1.0, 0.0), (2.0, 0.0), 0.1, 0.1, GAINS, D) is None  # singular F


def test_inside_rates_product_and_gradient():
    l, a, b, L = 0.8, 0.3, 0.9, 0.75
    product = N.ring_barrier_rate(l, a, b, L, 0.05, 0.02, "product")
    gradient = N.ring_barrier_rate(l, a, b, L, 0.05, 0.02, "gradient")
    assert product == pytest.approx((l - L) * (1 + 0.05 / (l - a)) * (1 + 0.02 / (b - l)))
    h = 1e-7
    numeric = (N.ring_barrier(l + h, a, b, L, 0.05, 0.02) - N.ring_barrier(l - h, a, b, L, 0.05, 0.02)) / (2 * h)
    assert gradient == pytest.approx(numeric, rel=1e-6)
    assert product != pytest.approx(gradient)
    assert product * gradient > 0  # same sign: both descend


def test_saturation_modes():
    assert N.saturate(1.0, 3.0, 0.5, 6.0, "scale") == pytest.approx((0.5, 1.5, 0.5))
    assert N.saturate(1.0, 12.0, 0.5, 6.0, "scale") == pytest.approx((0.5, 6.0, 0.5))
    assert N.saturate(1.0, 12.0, 0.5, 6.0, "clip") == (0.5, 6.0, 0.0)
    assert N.saturate(1.0, 12.0, 0.5, 6.0, "none") == (1.0, 12.0, 1.0)
    assert N.saturate(0.1, 1.0, 0.5, 6.0, "scale") == (0.1, 1.0, 1.0)


def test_ridge_branch_keeps_the_previous_side_within_delta():
    assert N.branch(math.pi, None, 0.0) == math.pi
    # just across the ridge from +π: the wrapped value is near −π, the kept branch near +π
    assert N.branch(-math.pi + 0.02, 3.1, 0.05) == pytest.approx(math.pi + 0.02)
    assert N.branch(-math.pi + 0.2, 3.1, 0.05) == pytest.approx(-math.pi + 0.2)  # beyond π + δ
    assert N.branch(-math.pi + 0.02, 3.1, 0.0) == pytest.approx(-math.pi + 0.02)  # δ = 0: no memory


def test_recovery_direction_points_away_from_the_parents():
    assert N.recovery_direction([(1.0, 0.0)]) == pytest.approx((-1.0, 0.0))
    dx, dy = N.recovery_direction([(1.0, 0.0), (0.0, 1.0)])
    assert (dx, dy) == pytest.approx((-math.sqrt(0.5), -math.sqrt(0.5)))
    # exactly between two parents: a deterministic sideways step
    assert N.recovery_direction([(1.0, 0.0), (-1.0, 0.0)]) == pytest.approx((0.0, -1.0))
    assert N.recovery_direction([(0.0, 0.0)]) == pytest.approx((-1.0, 0.0))


def test_gains_are_validated():
    with pytest.raises(ValueError, match="k1"):
        N.Gains(k1=0.0)
    with pytest.raises(ValueError, match="kb"):
        N.Gains(kb=-1.0)


@pytest.mark.parametrize("det_g_scale", [2.2e-309, 5e-324])
def test_solve_output_is_singular_not_a_division_error_when_the_determinant_underflows(det_g_scale):
    """A nonzero but subnormal ``det[row_1; row_2]`` times ``d`` can underflow to 0 or give an
    infinite command: both mean singular in floating point, so the answer is ``None``."""
    from baselines.navigation import solve_output

    assert solve_output((1.0, 0.0), (det_g_scale, det_g_scale), 1.0, 1.0, 0.0625, min_det=0.0) is None
    # a tiny but normal determinant is still a (huge, finite) answer, for saturation to bound
    v, w = solve_output((1.0, 0.0), (1e-300, 1e-300), 1.0, 1.0, 0.0625, min_det=0.0)
    assert math.isfinite(v) and math.isfinite(w)
