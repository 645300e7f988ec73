"""Stress tests of the navigation-function controller: starts on its singular sets, ridges and
barriers, at extreme scales and all over the plane.

Everywhere: commands are finite and, after the policy's saturation, within the robot's limits.
Where ``docs/navigation-function.md`` says the controller recovers (§4 outside every domain, §5 the
ridge at ψ̃ = ±π, singular starts) a closed-loop rollout of bounded length shows that it does.
Lengths in metres, angles in radians, one step = ``dt`` = 0.05 s.
"""

import math
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from baselines import navigation as N
from baselines.nf_policy import FollowerController, NavigationFunctionPolicy, NFOptions, follower_geometry
from formation_env import RobotParams, leader_follower_v0, preset
from formation_env.geometry import centre_from_output_point, overlapping_pair, wrap_angle
from formation_env.worlds import KinematicWorld

#: body radius 1 cm: an output point may sit on its parent's reference point while the bodies stay
#: apart (centre distance d = 4 cm > 2h), so the env accepts every singular start of a follower
SMALL = RobotParams.ideal(body_radius=0.01)
#: the 3pi's size without motor lag or dead band (the paper's unicycle), for pymunk
IDEAL = RobotParams.ideal()
TRIANGLE = preset("triangle")
P1DES, P2DES = (f.desired for f in TRIANGLE.followers)
G1 = follower_geometry(TRIANGLE, 1, SMALL, NFOptions())  # leader → follower 1, eq. (3)
G2 = follower_geometry(TRIANGLE, 2, SMALL, NFOptions())  # (leader, follower 1) → follower 2, eqs. (6)–(12)
GAINS = N.Gains()
D = SMALL.d

OPTIONS = [
    {},
    {"a_in": "uniform"},
    {"inside_rate": "gradient"},
    {"scaling": False},
    {"saturation": "clip"},
    {"ridge_delta": 0.05},
    {"clearance": "safe", "a1": 0.08},
]


# --- helpers ------------------------------------------------------------------------------


def pose(p, theta, d=D):
    """The pose (x, y, θ) of a robot whose output point is ``p``."""
    cx, cy = centre_from_output_point(p[0], p[1], theta, d)
    return (cx, cy, theta)


def triangle(p1=P1DES, p2=P2DES, theta1=0.0, theta2=0.0, d=D):
    """Leader at the origin heading +x; the followers' output points given (leader frame)."""
    return [(0.0, 0.0, 0.0), pose(p1, theta1, d), pose(p2, theta2, d)]


def triangle_apart(p2, p1=P1DES, theta1=0.0):
    """:func:`triangle` with follower 2 heading the first of eight directions that keeps the bodies
    apart (the env refuses overlapping starts)."""
    for k in range(8):
        poses = triangle(p1=p1, p2=p2, theta1=theta1, theta2=k * math.pi / 4)
        if overlapping_pair(poses, 2 * SMALL.body_radius) is None:
            return poses
    raise AssertionError(f"no heading keeps follower 2 at {p2} apart")


def beta10(p1=P1DES):
    return math.atan2(p1[1], p1[0])


#: the inside ellipse's second focus c with follower 1 at its goal (§3; s = 1)
C_IN = (
    P1DES[0] + G2.rc * math.cos(beta10() + G2.psi21des),
    P1DES[1] + G2.rc * math.sin(beta10() + G2.psi21des),
)


def l_in(p):
    return math.dist(p, C_IN) + math.dist(p, P1DES)


def l_out(p):
    return math.hypot(*p) + math.dist(p, P1DES)


def on_level(fn, target, origin, angle, lo=0.0, hi=2.0):
    """The point where ``fn`` crosses ``target`` on the ray from ``origin``, between the distances
    ``lo`` and ``hi`` (bisection to round-off), on the side of ``lo``."""
    c, s = math.cos(angle), math.sin(angle)

    def at(t):
        return (origin[0] + t * c, origin[1] + t * s)

    below = fn(at(lo)) < target
    assert (fn(at(hi)) < target) != below, "no crossing on this ray"
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if (fn(at(mid)) < target) == below:
            lo = mid
        else:
            hi = mid
    return at(lo)


def assert_within_limits(v, w, robot, saturation="scale"):
    assert math.isfinite(v) and math.isfinite(w), (v, w)
    if saturation != "none":
        assert abs(v) <= robot.v_max * (1 + 1e-9) and abs(w) <= robot.omega_max * (1 + 1e-9), (v, w)


_ENVS = {}


def make_env(formation="triangle", robot=SMALL, dynamics="kinematic", max_cycles=600, **kwargs):
    """A cached env: leader stopped, no arena (huge starts are allowed), robots may touch."""
    key = (formation, robot, dynamics, max_cycles, tuple(sorted(kwargs.items())))
    if key not in _ENVS:
        _ENVS[key] = leader_follower_v0.parallel_env(
            formation=formation, robot=robot, dynamics=dynamics, leader="stop", max_cycles=max_cycles,
            terminate_on_collision=False, arena=None, **kwargs,
        )
    return _ENVS[key]


def rollout(env, poses, steps=None, on_step=None, **options):
    """Run the policy from ``poses``; per follower the list of its diagnostics at every step, and
    the last infos. ``on_step(env)`` is called after every step."""
    policy = NavigationFunctionPolicy.for_env(env, **options)
    obs, infos = env.reset(options={"poses": poses})
    policy.reset()
    trace = {agent: [] for agent in env.possible_agents}
    n = 0
    while env.agents and (steps is None or n < steps):
        actions = policy(obs)
        for agent, a in actions.items():
            assert np.all(np.isfinite(a)) and env.action_space(agent).contains(a), (agent, n, a)
            trace[agent].append(policy.diagnostics[agent])
        obs, _, _, _, infos = env.step(actions)
        n += 1
        if on_step:
            on_step(env)
    return trace, infos


def pure_rollout(poses, steps, robot=SMALL):
    """The policy on true poses (float64), the robots moved on exact unicycle arcs (eq. (1)) with
    the leader at rest and nothing refused: bodies may overlap. Per follower its diagnostics."""
    world = KinematicWorld(len(poses), 0.05)
    world.reset(poses)
    policy = NavigationFunctionPolicy(TRIANGLE, robot)
    trace = {agent: [] for agent in policy.agents}
    for _ in range(steps):
        actions = policy.act_from_poses(list(zip(world.x, world.y, world.theta)))
        for agent, a in actions.items():
            assert_within_limits(float(a[0]), float(a[1]), robot)
            trace[agent].append(policy.diagnostics[agent])
        world.step([0.0] + [float(actions[a][0]) for a in policy.agents],
                   [0.0] + [float(actions[a][1]) for a in policy.agents])
    return trace


def recovery_steps(diags):
    """Steps until the last step in recovery mode (0 if it never recovered)."""
    return max((i + 1 for i, d in enumerate(diags) if d.mode == "recovery"), default=0)


#: steps (0.05 s) of recovery measured for follower 2's starts: the worst is 27; the bound adds margin
FOLLOWER_2_RECOVERY = 40
#: steps to get 0.5 rad off the ridge ψ̃ = ±π, measured: 13–14 for follower 1, 10–24 for follower 2
#: (the command is saturated: ψ̇ = −k2 ψ̃ scaled down to the robot's limits, §6)
RIDGE_STEPS = 35


def steps_off_the_ridge(diags, clearance=0.5):
    """Steps until ``|ψ̃| ≤ π − clearance``."""
    return next(i for i, d in enumerate(diags) if d.mode == "nf" and abs(d.psi_error) <= math.pi - clearance)


def assert_recovers_and_converges(trace, infos, max_recovery, error=1e-6):
    for agent, diags in trace.items():
        k = recovery_steps(diags)
        assert k <= max_recovery, (agent, k)
        assert all(d.mode == "nf" for d in diags[k:]), agent  # resumed for good (§4)
        assert infos[agent]["local_error"] < error, (agent, infos[agent]["local_error"])


# --- strategies ---------------------------------------------------------------------------

#: a coordinate anywhere from 1e-12 m to 1e3 m, and exactly zero
coordinate = st.one_of(
    st.floats(-1e3, 1e3, allow_nan=False),
    st.floats(-2.0, 2.0, allow_nan=False),
    st.floats(-1e-6, 1e-6, allow_nan=False),
    st.sampled_from([0.0, -0.0, 1e-12, -1e-12, 1e-9, -1e-9, 1e3, -1e3]),
)
heading = st.one_of(st.floats(-math.pi, math.pi), st.sampled_from([math.pi, -math.pi, 0.0, math.pi / 2]))


@st.composite
def relative_parents(draw):
    """Two parents' reference points relative to the output point, including the singular sets:
    coincident parents, the output point on either parent, on the segment between them."""
    ax, ay = draw(coordinate), draw(coordinate)
    kind = draw(st.sampled_from(["free", "coincident", "on a", "on b", "on the segment", "near the segment"]))
    if kind == "coincident":
        return ax, ay, ax, ay
    if kind == "on a":
        return 0.0, 0.0, draw(coordinate), draw(coordinate)
    if kind == "on b":
        return ax, ay, 0.0, 0.0
    if kind in ("on the segment", "near the segment"):
        # the output point (the origin) at a + t (b − a): b = a (t − 1)/t, then moved off the line
        t = draw(st.floats(1e-3, 1.0))
        off = draw(st.floats(-1e-9, 1e-9)) if kind == "near the segment" else 0.0
        k = (t - 1.0) / t
        return ax, ay, k * ax - off * ay, k * ay + off * ax
    return ax, ay, draw(coordinate), draw(coordinate)


# --- the pure functions (baselines/navigation.py) -----------------------------------------


def distance_to_segment(a, b):
    """Distance (m) from the origin (the output point) to the segment between ``a`` and ``b``."""
    ux, uy = b[0] - a[0], b[1] - a[1]
    n2 = ux * ux + uy * uy
    t = 0.0 if n2 == 0 else min(1.0, max(0.0, -(a[0] * ux + a[1] * uy) / n2))
    return math.hypot(a[0] + t * ux, a[1] + t * uy)


def assert_law_is_exact_or_undefined(e, where, singular_ok=False):
    """In its domain a function's command exists, is finite and gives l̇ = −k1 ρ, ψ̇ = −k2 ψ̃ (§1);
    off it, V = +∞ (never NaN). ``singular_ok``: ``F`` may be singular in the domain (then the
    controller recovers, §4)."""
    assert not math.isnan(e.V) and e.V >= 0.0, (where, e)
    assert -math.pi < e.psi_error <= math.pi, (where, e)
    assert not math.isnan(e.margin), (where, e)
    if not math.isfinite(e.V):
        assert e.margin <= 0.0, (where, e)  # outside its domain
        return
    assert e.margin > 0.0 and math.isfinite(e.rate), (where, e)
    u = N.chart_command(e.grad_l, e.grad_psi, e.rate, e.psi_error, GAINS, D)
    if singular_ok:  # refused, or finite however ill-conditioned
        assert u is None or all(map(math.isfinite, u)), (where, e, u)
        return
    assert u is not None, ("singular F inside the domain", where, e)
    v, w = u
    assert math.isfinite(v) and math.isfinite(w), (where, e, u)
    l_dot = e.grad_l[0] * v + D * e.grad_l[1] * w
    psi_dot = e.grad_psi[0] * v + D * e.grad_psi[1] * w
    scale = abs(GAINS.k1 * e.rate) + abs(GAINS.k2 * e.psi_error)
    assert l_dot == pytest.approx(-GAINS.k1 * e.rate, abs=1e-9 * scale), (where, e)
    assert psi_dot == pytest.approx(-GAINS.k2 * e.psi_error, abs=1e-9 * scale), (where, e)
    for mode in ("scale", "clip"):
        assert_within_limits(*N.saturate(v, w, SMALL.v_max, SMALL.omega_max, mode)[:2], SMALL)


@settings(max_examples=500, deadline=None)
@given(coordinate, coordinate, heading)
def test_one_parent_function_anywhere_in_the_plane(rx, ry, parent_heading):
    c, s = math.cos(parent_heading), math.sin(parent_heading)
    for g in (G1, follower_geometry(preset("column"), 2, SMALL, NFOptions())):
        e = N.evaluate_one_parent(rx, ry, c, s, g, GAINS)
        assert_law_is_exact_or_undefined(e, (rx, ry, parent_heading))
        if math.hypot(rx, ry) <= g.a:
            assert e.V == math.inf  # on and inside the barrier a1 (§2, §4): never clamped


@settings(max_examples=500, deadline=None)
@given(relative_parents(), st.booleans(), st.sampled_from(["product", "gradient"]))
def test_two_parent_functions_anywhere_in_the_plane(parents, scaling, rate):
    """With the scaling (12) F is regular in both domains: its singular set, the segment between
    the parents (det F_out = 0, and l21 = 0 at its end), lies outside them (§3). Without it the
    outside domain holds that segment whenever the parents are more than a_out apart."""
    a, b = parents[:2], parents[2:]
    on_segment = distance_to_segment(a, b) <= 1e-6 * math.dist(a, b) or b == (0.0, 0.0)
    for g in (G2, follower_geometry(TRIANGLE, 2, SMALL, NFOptions(a_in="uniform"))):
        for e in N.evaluate_two_parents(*parents, g, GAINS, scaling, rate):
            assert_law_is_exact_or_undefined(e, (parents, e.name), singular_ok=not scaling and on_segment)
            if scaling and on_segment and e.name == "outside":
                assert e.V == math.inf


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(relative_parents(), st.floats(-9.0, 6.0))
def test_scaled_functions_do_not_depend_on_the_size_of_the_configuration(parents, log_magnification):
    """With the scaling (12), magnifying the whole configuration about the output point by λ
    changes neither V, ψ̃ nor the domains, and divides both rows of F by λ (s → s/λ, l → λ l):
    from nanometres to a thousand kilometres."""
    lam = 10.0**log_magnification
    l10 = math.dist(parents[:2], parents[2:])
    assume(l10 > 1e-8 and lam * l10 > 1e-8)
    # magnifying is exact in floats only for normal numbers: a subnormal coordinate (5e-324 found)
    # loses its bits or underflows to 0, which moves the configuration itself
    assume(all(x == 0.0 or min(abs(x), abs(lam * x)) >= sys.float_info.min for x in parents))
    for e, m in zip(N.evaluate_two_parents(*parents, G2, GAINS), N.evaluate_two_parents(
            *(lam * x for x in parents), G2, GAINS)):
        if abs(e.margin) < 1e-6:  # on a barrier: round-off decides the side
            continue
        assert math.isfinite(e.V) == math.isfinite(m.V), (e, m)
        assert m.margin == pytest.approx(e.margin, rel=1e-6, abs=1e-9)
        assert math.remainder(m.psi_error - e.psi_error, 2 * math.pi) == pytest.approx(0.0, abs=1e-7)
        if math.isfinite(e.V):
            assert m.V == pytest.approx(e.V, rel=1e-6, abs=1e-9)
            for row_e, row_m in ((e.grad_l, m.grad_l), (e.grad_psi, m.grad_psi)):
                assert math.hypot(lam * row_m[0] - row_e[0], lam * row_m[1] - row_e[1]) <= 1e-6 * math.hypot(*row_e)


def test_parents_nanometres_apart_are_a_chart_like_any_other():
    """Regression: ``TINY`` (1e-9 m, below which a distance has no direction) was applied in metres
    inside the scaled charts, so with parents 2 nm apart the output point midway, 1 nm from each
    and in the scaled gap of the inside function (margin 0.49), had a zero ∂ψ21/∂p and a singular F.
    Evaluated on the configuration magnified by s, the chart is the one of parents 0.5 m apart."""
    nano = N.evaluate_two_parents(0.0, 1e-9, 0.0, -1e-9, G2, GAINS)[1]
    metre = N.evaluate_two_parents(0.0, 0.25, 0.0, -0.25, G2, GAINS)[1]
    assert nano.margin == pytest.approx(metre.margin) and nano.margin > 0.4
    assert nano.V == pytest.approx(metre.V)
    assert nano.grad_psi == pytest.approx((metre.grad_psi[0] * 2.5e8, metre.grad_psi[1] * 2.5e8))
    v, w, diag = FollowerController(G2, SMALL, NFOptions()).command([(0.0, 1e-9, 1.0, 0.0), (0.0, -1e-9, 1.0, 0.0)])
    assert (diag.mode, diag.active) == ("nf", "inside")
    assert_within_limits(v, w, SMALL)


@settings(max_examples=200, deadline=None)
@given(st.floats(-300.0, -3.0), st.booleans())
def test_V_is_non_negative_and_accurate_at_the_goal(log_error, above):
    """Regression: ``½ l̃² + ka[(a − l_des) ln((l − a)/(l_des − a)) + l̃]`` (eqs. (5), (11))
    cancels at the goal; round-off made V negative (about −1e-18) for |l̃| ≲ 1e-8 m and wrong in
    its leading digits. Near the goal f = ½ l̃² (1 + ka/(l_des − a) [+ kb/(b − l_des)]) (1 + O(l̃))."""
    lt = (1.0 if above else -1.0) * 10.0**log_error
    ka, kb = GAINS.ka, GAINS.kb
    l = G1.l_des + lt
    lt = l - G1.l_des  # the error l really has
    f = N.lower_barrier(l, G1.a, G1.l_des, ka)
    expected = 0.5 * lt * lt * (1 + ka / (G1.l_des - G1.a))
    assert f >= 0.0 and f == pytest.approx(expected, rel=1e-2, abs=1e-300)
    l_des = G2.l_indes
    l = l_des + lt
    lt = l - l_des
    f = N.ring_barrier(l, G2.a_in, G2.b, l_des, ka, kb)
    expected = 0.5 * lt * lt * (1 + ka / (l_des - G2.a_in) + kb / (G2.b - l_des))
    assert f >= 0.0 and f == pytest.approx(expected, rel=1e-2, abs=1e-300)


def test_on_the_singular_sets_the_functions_are_infinite_and_the_controller_recovers():
    """The output point on a parent (l = 0), on the barrier a1 and inside it, on the segment
    between two parents (det F_out = 0), parents coincident, everything at one point: V = +∞ for
    every function that is singular there, and the controller's command is the recovery law (§4)."""
    one = FollowerController(G1, SMALL, NFOptions())
    two = FollowerController(G2, SMALL, NFOptions())
    cases_one = {
        "l = 0": (0.0, 0.0),
        "l = 1e-12": (1e-12, 0.0),
        "l = a1": (-G1.a, 0.0),
        "l = a1 − 1 ulp": (-math.nextafter(G1.a, 0.0), 0.0),
        "l = a1 / 2": (0.0, G1.a / 2),
    }
    for name, (rx, ry) in cases_one.items():
        for c, s in ((1.0, 0.0), (-1.0, 0.0), (math.cos(2.0), math.sin(2.0))):
            one.reset()
            v, w, diag = one.command([(rx, ry, c, s)])
            assert diag.mode == "recovery" and diag.V["one"] == math.inf, name
            assert_within_limits(v, w, SMALL)
            # the output point moves at 0.1 m/s along e10, away from the leader: ṗ = J(0) u = (v, d ω)
            dx, dy = N.recovery_direction([(rx, ry)])
            assert (v, D * w) == pytest.approx((0.1 * dx, 0.1 * dy)) and (dx * rx + dy * ry) <= 0.0
    a = (0.3, -0.4)
    # the middle of the segment c0–p1 is in the gap the inside function covers (§3): it acts there
    _, _, diag = two.command([(*a, 1.0, 0.0), (-a[0], -a[1], 1.0, 0.0)])
    assert diag.V["outside"] == math.inf and (diag.mode, diag.active) == ("nf", "inside")
    cases_two = {
        "on the segment, near b": (a, (-0.01 * a[0], -0.01 * a[1])),
        "on parent a": ((0.0, 0.0), (0.5, 0.0)),
        "on parent b": (a, (0.0, 0.0)),
        "parents coincident, on them": ((0.0, 0.0), (0.0, 0.0)),
        "parents coincident, 1e-12 away": ((1e-12, 0.0), (1e-12, 0.0)),
    }
    for name, (ra, rb) in cases_two.items():
        two.reset()
        v, w, diag = two.command([(*ra, 1.0, 0.0), (*rb, 1.0, 0.0)])
        assert diag.mode == "recovery" and diag.V["outside"] == math.inf, name
        assert_within_limits(v, w, SMALL)
        assert math.hypot(*diag.commanded) > 0  # it moves: a deterministic direction even where e_pa + e_pb = 0


def test_the_ridge_is_tie_broken_to_plus_pi_and_the_command_leaves_it():
    """Column follower 1 exactly ahead of the leader: ψ10 = 0, ψ10des = π, so ψ̃ = wrap(−π) = +π
    exactly (§5); 1e-12 rad to either side it is ±(π − 1e-12). In every case ψ̇ = −k2 ψ̃ moves ψ̃
    away from the ridge, toward 0, on the side it started."""
    g = follower_geometry(preset("column"), 1, SMALL, NFOptions())
    assert g.psi_des == math.pi
    for dy, expected in ((0.0, math.pi), (0.5e-12, math.pi - 1e-12), (-0.5e-12, -math.pi + 1e-12), (-0.0, math.pi)):
        e = N.evaluate_one_parent(-g.l_des, dy, 1.0, 0.0, g, GAINS)
        assert e.psi_error == pytest.approx(expected, abs=1e-15)
        if dy == 0.0:
            assert e.psi_error == math.pi  # the tie-break, not −π
        v, w = N.chart_command(e.grad_l, e.grad_psi, e.rate, e.psi_error, GAINS, D)
        psi_dot = e.grad_psi[0] * v + D * e.grad_psi[1] * w
        assert psi_dot == pytest.approx(-GAINS.k2 * e.psi_error)
        assert math.copysign(1.0, psi_dot) == -math.copysign(1.0, e.psi_error)
    assert N.branch(math.pi, None, 0.05) == math.pi
    assert N.branch(-math.pi + 1e-12, math.pi, 0.05) == pytest.approx(math.pi + 1e-12)  # kept within δ
    # follower 2's ridge ψ̃21 = ±π, 1e-12 on either side and as exactly as round-off allows
    for r in (0.1, 0.5, 1.0):
        for eps in (0.0, 1e-12, -1e-12):
            angle = beta10() + G2.psi21des + math.pi + eps
            p = (P1DES[0] + r * math.cos(angle), P1DES[1] + r * math.sin(angle))
            rel = (-p[0], -p[1], P1DES[0] - p[0], P1DES[1] - p[1])
            for e in N.evaluate_two_parents(*rel, G2, GAINS):
                assert abs(e.psi_error) == pytest.approx(math.pi, abs=1e-11)
                assert_law_is_exact_or_undefined(e, (r, eps))


def test_far_from_its_parents_a_follower_still_uses_its_navigation_function():
    """Regression: the singularity test of F was absolute (|det F| < 1e-12), but det F = d/l for
    one parent and s (d/l21)(1 + cos(β21 − β20)) for the scaled outside function (§3, (12)). Beyond
    l ≈ 4e10 m (one parent) or l10 l21 ≈ 1e10 m² (two parents) a well-conditioned chart was called
    singular and the follower was sent into recovery, away from its parents, for ever."""
    e = N.evaluate_one_parent(1e11, 3e10, 1.0, 0.0, G1, GAINS)
    assert N.chart_command(e.grad_l, e.grad_psi, e.rate, e.psi_error, GAINS, D) is not None
    two = FollowerController(G2, SMALL, NFOptions())
    v, w, diag = two.command([(-3e5, 1e6, 1.0, 0.0), (7e5, 1.2e6, 1.0, 0.0)])
    assert diag.mode == "nf" and diag.active == "outside"
    assert_within_limits(v, w, SMALL)
    # closed loop, both followers 1e6 m out (float64 poses: float32 observations are 6 cm coarse
    # there): with the old test follower 2 recovered, away from its parents, at every step
    trace = pure_rollout([(0.0, 0.0, 0.0), (1e6, 2e5, 0.3), (3e5, -1e6, 2.0)], 100)
    for agent, diags in trace.items():
        assert all(d.mode == "nf" for d in diags), agent
    V = [d.V["one"] for d in trace["follower_1"]]
    assert all(b < a for a, b in zip(V, V[1:]))  # leader at rest: V1 falls at every step


def test_singular_directions_are_still_refused():
    assert N.solve_output((1.0, 0.0), (2.0, 0.0), 1.0, 1.0, D) is None  # parallel rows
    assert N.solve_output((1.0, 1.0), (1.0, 1.0 + 1e-15), 1.0, 1.0, D) is None  # parallel to round-off
    assert N.solve_output((0.0, 0.0), (0.0, 1.0), 1.0, 1.0, D) is None  # a zero gradient (l = 0)
    assert N.solve_output((1e-16, 0.0), (0.0, 0.25), 1.0, 1.0, D) is None  # e20 + e21 cancelled to round-off
    assert N.solve_output((1.0, 0.0), (0.0, 1e-30), 1.0, 1.0, D) is not None  # an angle seen from 1e30 m


@settings(max_examples=200, deadline=None)
@given(
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from(["scale", "clip"]),
)
def test_saturation_meets_the_limits_for_any_finite_command(v, w, mode):
    sv, sw, factor = N.saturate(v, w, SMALL.v_max, SMALL.omega_max, mode)
    assert_within_limits(sv, sw, SMALL)
    if mode == "scale":  # one common factor keeps the direction of ṗ (§6)
        assert 0.0 < factor <= 1.0 and (sv, sw) == (v * factor, w * factor)


# --- the policy on poses and on env observations ---------------------------------------------


@st.composite
def plane_poses(draw, n):
    """Poses of ``n`` robots anywhere in a 1 km square, with singular coincidences mixed in."""
    poses = [(draw(coordinate), draw(coordinate), draw(heading)) for _ in range(n)]
    kind = draw(st.sampled_from(["free", "free", "identical", "same centre", "on a parent", "ridge"]))
    i = draw(st.integers(1, n - 1))
    if kind == "identical":
        poses[i] = poses[draw(st.integers(0, i - 1))]
    elif kind == "same centre":
        j = draw(st.integers(0, i - 1))
        poses[i] = (poses[j][0], poses[j][1], poses[i][2])
    elif kind == "on a parent":  # follower i's output point on its leader's centre
        poses[i] = pose(poses[0][:2], poses[i][2])
    elif kind == "ridge":  # follower 1 diametrically opposite its goal about the leader
        x0, y0, t0 = poses[0]
        angle = t0 + G1.psi_des + math.pi
        poses[1] = pose((x0 + G1.l_des * math.cos(angle), y0 + G1.l_des * math.sin(angle)), poses[1][2])
    return poses


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(["triangle", "diamond", "column"]),
    st.sampled_from(OPTIONS),
    st.data(),
)
def test_the_policy_commands_stay_finite_and_limited_from_any_poses(formation, options, data):
    """Every option set, poses anywhere in a 1 km square with robots on top of each other, on a
    parent, on the ridge: finite commands within the limits, from float64 poses and, where the env
    accepts the start, from its float32 observations over ten steps."""
    env = make_env(formation, max_cycles=10)
    n = env.unwrapped.spec.formation.n_robots
    poses = data.draw(plane_poses(n))
    policy = NavigationFunctionPolicy.for_env(env, **options)
    for agent, a in policy.act_from_poses(poses).items():  # float64, exactly on the singular sets
        assert_within_limits(float(a[0]), float(a[1]), SMALL)
        assert all(math.isfinite(x) for x in policy.diagnostics[agent].commanded)
    if overlapping_pair(poses, 2 * SMALL.body_radius) is None:  # the env's float32 observations
        rollout(env, poses, **options)


# --- closed loop: recoveries (kinematic env, leader at rest) ---------------------------------


def follower_1_cases():
    at = lambda l, angle: (l * math.cos(angle), l * math.sin(angle))  # noqa: E731
    off = G1.psi_des + 1.0
    return {
        "p1 on the leader's centre (l10 = 0)": triangle(p1=(0.0, 0.0), theta1=2.0),
        "p1 1e-12 m from the leader's centre": triangle(p1=(1e-12, -1e-12), theta1=-math.pi),
        "p1 on the barrier (l10 = a1)": triangle(p1=at(G1.a, off), theta1=math.pi),
        "p1 inside the barrier (l10 = a1 / 2)": triangle(p1=at(G1.a / 2, off), theta1=0.5),
        "p1 on the leader's centre, leader heading π": [(0.0, 0.0, math.pi), pose((0.0, 0.0), -math.pi),
                                                         pose((0.433, 0.25), math.pi)],
    }


@pytest.mark.parametrize("case", list(follower_1_cases()))
def test_follower_1_recovers_from_singular_and_barrier_starts(case):
    env = make_env(max_cycles=400)
    trace, infos = rollout(env, follower_1_cases()[case])
    diags = trace["follower_1"]
    assert diags[0].mode == "recovery"
    # 0.1 m/s away from the leader until 10 % of the gap inside the barrier: ≤ (a1 + 0.1 (l_des − a1)) / 0.1 m/s
    assert_recovers_and_converges(trace, infos, max_recovery=int((G1.a + 0.1 * (G1.l_des - G1.a)) / 0.1 / 0.05) + 3)


@pytest.mark.parametrize("eps", [0.0, 1e-12, -1e-12])
@pytest.mark.parametrize("formation", ["triangle", "column"])
def test_follower_1_leaves_the_ridge(formation, eps):
    """Follower 1 diametrically opposite its goal (ψ̃10 = ±π, exactly for the column, where the
    observation is exact): it leaves the ridge on one side, never crosses back, and converges."""
    g = G1 if formation == "triangle" else follower_geometry(preset("column"), 1, SMALL, NFOptions())
    angle = wrap_angle(g.psi_des + math.pi) + eps  # 0 + eps for the column: p1 = (0.5, 0) exactly
    p1 = (g.l_des * math.cos(angle), g.l_des * math.sin(angle))
    spec = preset(formation)
    p2 = spec.followers[1].desired
    poses = [(0.0, 0.0, 0.0), pose(p1, 0.0), pose(p2, 0.0)]
    trace, infos = rollout(make_env(formation, max_cycles=400), poses)
    diags = trace["follower_1"]
    assert diags[0].mode == "nf" and abs(diags[0].psi_error) == pytest.approx(math.pi, abs=1e-6)
    if formation == "column" and eps == 0.0:
        assert diags[0].psi_error == math.pi  # the tie-break (§5)
    assert steps_off_the_ridge(diags) <= RIDGE_STEPS
    sides = {math.copysign(1.0, d.psi_error) for d in diags if abs(d.psi_error) > 1e-3}
    assert len(sides) == 1  # no chattering across the ridge
    assert recovery_steps(diags) == 0
    # follower 2 may find itself outside both of its functions while follower 1 swings round
    assert_recovers_and_converges(trace, infos, max_recovery=FOLLOWER_2_RECOVERY)


def test_the_ridge_with_pose_noise_is_left_with_the_hysteresis():
    """With camera noise the policy keeps the previous branch within δ = 0.05 rad (§5); from the
    exact ridge it still leaves in a few steps and settles near the goal."""
    g = follower_geometry(preset("column"), 1, SMALL, NFOptions())
    poses = [(0.0, 0.0, 0.0), pose((g.l_des, 0.0), 0.0), pose((-0.5, 0.0), 0.0)]
    env = make_env("column", max_cycles=300, pose_noise=0.002, heading_noise=0.002)
    env.reset(seed=0)
    trace, infos = rollout(env, poses)
    assert NavigationFunctionPolicy.for_env(env).options.ridge_delta == 0.05
    assert steps_off_the_ridge(trace["follower_1"]) <= RIDGE_STEPS
    assert max(i["local_error"] for i in infos.values()) < 0.02


def follower_2_cases():
    toward_leader = beta10() + math.pi
    mid = (0.5 * P1DES[0], 0.5 * P1DES[1])
    ridge = beta10() + G2.psi21des + math.pi
    cases = {
        "p2 on p1 (l21 = 0)": triangle(p2=P1DES, theta2=math.pi / 2),
        "p2 1e-12 m from p1": triangle(p2=(P1DES[0] + 1e-12, P1DES[1]), theta2=-math.pi / 2),
        "p2 on the leader's centre": triangle(p2=(0.0, 0.0), theta2=math.pi),
        "both parents coincident (p1 on c0)": triangle(p1=(0.0, 0.0), theta1=1.0, p2=(-0.4, -0.3)),
        "p1 on c0 and p2 on both": triangle(p1=(0.0, 0.0), theta1=1.0, p2=(0.0, 0.0), theta2=-2.0),
    }
    for frac in (0.02, 0.5, 0.98):  # det F_out = 0 on the segment c0–p1 (§3)
        cases[f"p2 on the segment c0-p1 at {frac}"] = triangle(p2=(frac * P1DES[0], frac * P1DES[1]), theta2=2.5)
    cases["p2 1e-12 m off the segment"] = triangle(p2=(mid[0] + 1e-12, mid[1] + 1e-12), theta2=0.0)
    for angle in (toward_leader, toward_leader + 0.8, toward_leader + math.pi):
        inner = on_level(l_in, G2.a_in, P1DES, angle)
        cases[f"p2 on the inside's a_in, ray {angle:.2f}"] = triangle_apart(inner)
        cases[f"p2 on the inside's b, ray {angle:.2f}"] = triangle_apart(on_level(l_in, G2.b, inner, angle))
    for angle in (beta10() + math.pi / 2, beta10() - math.pi / 2, beta10() - 2.5):
        cases[f"p2 on the outside's a_out, ray {angle:.2f}"] = triangle_apart(on_level(l_out, G2.a_out, mid, angle))
    for r in (0.1, 0.4, 1.0):  # ψ̃21 = ±π at three distances: inside and outside functions
        p2 = (P1DES[0] + r * math.cos(ridge), P1DES[1] + r * math.sin(ridge))
        cases[f"p2 on the ridge at {r} m"] = triangle_apart(p2)
    cases["p2 on the switching surface V_in = V_out"] = triangle_apart(switching_point())
    return cases


def switching_point():
    """A point where the inside and outside functions are equal, both finite (the switching rule (6))."""

    def gap(p):
        rel = (-p[0], -p[1], P1DES[0] - p[0], P1DES[1] - p[1])
        out, ins = N.evaluate_two_parents(*rel, G2, GAINS)
        return ins.V - out.V

    for k in range(36):
        angle = 2 * math.pi * k / 36
        ts = np.linspace(0.02, 1.0, 50)
        gaps = [gap((P2DES[0] + t * math.cos(angle), P2DES[1] + t * math.sin(angle))) for t in ts]
        for t0, t1, g0, g1 in zip(ts, ts[1:], gaps, gaps[1:]):
            if math.isfinite(g0) and math.isfinite(g1) and g0 * g1 < 0:
                return on_level(gap, 0.0, P2DES, angle, t0, t1)
    raise AssertionError("no switching surface found")


@pytest.mark.parametrize("case", list(follower_2_cases()))
def test_follower_2_recovers_from_singular_starts_and_converges(case):
    trace, infos = rollout(make_env(max_cycles=500), follower_2_cases()[case])
    assert_recovers_and_converges(trace, infos, max_recovery=FOLLOWER_2_RECOVERY)
    diags = trace["follower_2"]
    assert diags[-1].switches <= 2  # no chattering between the functions
    if "ridge" in case:
        assert steps_off_the_ridge(diags) <= RIDGE_STEPS
    if "segment" in case:
        assert diags[0].active != "outside"  # F_out is singular there: never used


def test_huge_distances_are_covered_at_full_speed_with_V_falling():
    """Followers 1 km out (§6): commands saturated onto the limit by one factor, V falling at every
    step for follower 1 (leader at rest) and for follower 2 once follower 1 is in place."""
    far_1 = [(0.0, 0.0, 0.0), (1e3, 2e2, math.pi), pose(P2DES, 0.0)]
    far_2 = [(0.0, 0.0, 0.0), pose(P1DES, 0.0), (-7e2, -7e2, -math.pi)]
    for poses, agent, name in ((far_1, "follower_1", "one"), (far_2, "follower_2", "outside")):
        # on float64 poses V falls at every step ...
        diags = pure_rollout(poses, 200)[agent]
        assert all(d.mode == "nf" and d.active == name and d.saturation < 1e-3 for d in diags)
        assert all(b.V[name] < a.V[name] for a, b in zip(diags, diags[1:]))
        # ... and on the env's float32 observations the follower closes in at a good share of
        # v_max (ṗ follows the chart gradient: a spiral from afar, §1). Follower 2's V jitters
        # there: l10 is the difference of two 1 km vectors rounded to 6e-5 m, and s = l10des / l10
        # scales that into l_out (12)
        trace, infos = rollout(make_env(max_cycles=200), poses)
        assert all(d.mode == "nf" and d.active == name and d.saturation < 1e-3 for d in trace[agent])
        k = int(agent[-1])
        start = math.dist(poses[k][:2], (P1DES, P2DES)[k - 1])
        assert start - infos[agent]["local_error"] > 0.3 * SMALL.v_max * 200 * 0.05


def test_robots_at_identical_poses_separate_and_converge():
    """Robots exactly on top of each other (refused by the env, so integrated directly as exact
    unicycle arcs, eq. (1)): every follower recovers and then converges."""
    for poses in (
        [(0.0, 0.0, 0.0)] * 3,
        [(0.0, 0.0, 0.0), (0.0, 0.0, math.pi), (0.0, 0.0, -math.pi / 2)],
        [(0.0, 0.0, 0.0), pose(P1DES, 0.0), pose(P1DES, 0.0)],
        [(0.0, 0.0, -math.pi), (0.0, 0.0, -math.pi), pose(P2DES, 0.0)],
    ):
        for agent, diags in pure_rollout(poses, 500).items():
            assert recovery_steps(diags) <= FOLLOWER_2_RECOVERY, (poses, agent)
            last = diags[-1]
            assert last.mode == "nf" and last.V[last.active] < 1e-10, (poses, agent)


# --- pymunk: a few of the same starts with real contacts ---------------------------------------


def pymunk_cases():
    c1 = centre_from_output_point(-0.1, 0.0, 0.0, IDEAL.d)  # follower 1 inside a1 = 2h + d, facing the leader
    return {
        "follower 1 inside its barrier": ([(0.0, 0.0, 0.0), (c1[0], c1[1], 0.0), (-0.9, -0.6, 0.0)], "triangle"),
        "follower 2 on the segment c0-p1": (triangle(p2=(0.5 * P1DES[0], 0.5 * P1DES[1]), theta2=2.5, d=IDEAL.d),
                                            "triangle"),
        "column follower 1 exactly on the ridge": ([(0.0, 0.0, 0.0), pose((0.5, 0.0), 0.0, IDEAL.d),
                                                    pose((-0.5, 0.0), 0.0, IDEAL.d)], "column"),
    }


@pytest.mark.parametrize("case", list(pymunk_cases()))
def test_pymunk_recoveries(case):
    """Rigid discs: the starts recover as in the kinematic world, and follower 1's barrier
    a1 = 2h + d keeps its body off the leader's throughout (§7)."""
    poses, formation = pymunk_cases()[case]
    env = make_env(formation, IDEAL, "pymunk", max_cycles=500)
    gaps = []  # leader–follower 1 centre distance at every step

    def record(env):
        c0, c1 = env.unwrapped.poses()[:2]
        gaps.append(math.dist(c0[:2], c1[:2]))

    trace, infos = rollout(env, poses, on_step=record)
    assert_recovers_and_converges(trace, infos, max_recovery=FOLLOWER_2_RECOVERY, error=1e-3)
    assert min(gaps) > 2 * IDEAL.body_radius
    if "ridge" in case:
        assert trace["follower_1"][0].psi_error == math.pi and steps_off_the_ridge(trace["follower_1"]) <= RIDGE_STEPS
