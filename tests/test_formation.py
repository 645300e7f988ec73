"""Formation graphs and geometry: presets are served, bad graphs are refused with reasons."""

import math
import re

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from baselines import NavigationFunctionPolicy
from baselines.barriers import OneParentGeometry, one_parent_geometry, two_parent_geometry
from formation_env import PRESETS, FollowerSpec, FormationSpec, RobotParams, preset
from formation_env.formation import LEADER
from formation_env.leader_follower_v0 import parallel_env

PAPER_ROBOT = RobotParams(body_radius=0.05, d=0.04)


@pytest.mark.parametrize("name, robots", [("triangle", 3), ("line", 3), ("column", 3), ("wedge", 5), ("diamond", 4)])
def test_presets_are_valid_and_served(name, robots):
    spec = preset(name)
    assert spec.n_robots == robots
    assert spec.agents == tuple(f"follower_{k}" for k in range(1, robots))
    spec.check_robot(RobotParams())
    spec.check_robot(PAPER_ROBOT)
    policy = NavigationFunctionPolicy(spec, RobotParams())  # the baseline serves every preset
    for k, agent in enumerate(spec.agents, start=1):
        g = policy.controllers[agent].geometry
        goal = (g.l_des, g.psi_des) if isinstance(g, OneParentGeometry) else (g.l21des, g.psi21des)
        assert spec.chart_goal(k) == goal  # the library's chart goals are the controller's, bit for bit
    assert set(PRESETS) == {"triangle", "line", "column", "wedge", "diamond"}


def test_triangle_is_the_papers():
    spec = preset("triangle")
    assert spec.followers[0].desired == pytest.approx((-0.4330127, 0.25))
    assert spec.followers[1].desired == pytest.approx((-0.4330127, -0.25))
    assert spec.parents(1) == (LEADER,) and spec.parents(2) == (LEADER, 1)
    for a, b in [((0, 0), spec.followers[0].desired), ((0, 0), spec.followers[1].desired),
                 (spec.followers[0].desired, spec.followers[1].desired)]:
        assert math.dist(a, b) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "followers, message",
    [
        ([], "at least one"),
        ([FollowerSpec((), (-0.5, 0))], "second root"),
        ([FollowerSpec((0, 1, 2), (-0.5, 0))], "one or two"),
        ([FollowerSpec((0, 0), (-0.5, 0))], "same parent"),
        ([FollowerSpec((1,), (-0.5, 0))], "itself"),
        ([FollowerSpec((5,), (-0.5, 0))], "does not exist"),
        ([FollowerSpec((2,), (-0.5, 0)), FollowerSpec((1,), (-1.0, 0))], "cycle"),
        ([FollowerSpec((0,), (-0.5, 0)), FollowerSpec((3,), (-1.0, 0)), FollowerSpec((2,), (-1.5, 0))], "cycle"),
        ([FollowerSpec((2,), (-0.5, 0)), FollowerSpec((0,), (-1.0, 0))], "lower rank"),
        ([FollowerSpec((0,), (-0.5, 0)), FollowerSpec((0,), (-0.5, 0))], "coincides"),
        ([FollowerSpec((0,), (0.0, 0.0))], "coincides with the leader"),
        ([FollowerSpec((0,), (math.inf, 0.0))], "finite"),
    ],
)
def test_bad_graphs_are_refused_with_the_reason(followers, message):
    with pytest.raises(ValueError, match=message):
        FormationSpec(followers)


# formations whose geometry is valid but which the navigation functions cannot serve
UNSERVED = [
    (preset("triangle", side=0.2), r"follower_2.*inside function infeasible.*short by"),  # needs h < 0.2 L
    (FormationSpec([FollowerSpec((0,), (-0.12, 0.0))]), r"follower_1.*a1 = .* must be below.*short by"),
    # follower 2 almost on the segment between its parents: outside function impossible
    (
        FormationSpec([FollowerSpec((0,), (-1.0, 0.0)), FollowerSpec((0, 1), (-0.5, 0.11))]),
        r"follower_2.*outside function infeasible.*short by",
    ),
]


@pytest.mark.parametrize("spec, message", UNSERVED)
def test_the_env_accepts_geometry_the_baseline_cannot_serve_and_the_baseline_refuses_it(spec, message):
    """Validity is geometry only; the controller refuses at construction, naming follower and shortfall."""
    robot = RobotParams()
    spec.check_robot(robot)
    env = parallel_env(formation=spec, robot=robot)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        NavigationFunctionPolicy(spec, robot)
    with pytest.raises(ValueError, match=message):
        NavigationFunctionPolicy.for_env(env)


def test_overlapping_bodies_in_formation_are_refused():
    robot = RobotParams()
    with pytest.raises(ValueError, match=r"robots 0 and 1 overlap in formation .* < 2h"):
        FormationSpec([FollowerSpec((0,), (-0.05, 0.0))]).check_robot(robot)


@settings(max_examples=60, deadline=None)
@given(
    st.tuples(st.floats(-2, 2), st.floats(-2, 2)).filter(lambda o: math.hypot(*o) > 1e-3),
    st.tuples(st.floats(-2, 2), st.floats(-2, 2)).filter(lambda o: math.hypot(*o) > 1e-3),
)
def test_chart_goals_are_the_charts_at_the_desired_points(offset_a, offset_b):
    """chart_goal_* are the charts (3) and (6) evaluated at the desired shape (leader frame)."""
    from formation_env.geometry import (
        chart_goal_one_parent,
        chart_goal_two_parents,
        chart_one_parent,
        chart_two_parents,
    )

    l, psi = chart_one_parent(offset_a[0], offset_a[1], 0.0, 0.0, 0.0)
    l_des, psi_des = chart_goal_one_parent(offset_a)
    assert l_des == l and math.remainder(psi_des - psi, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    # parent a at the origin, parent b at o_a − o_b, the follower at o_a
    base = (offset_a[0] - offset_b[0], offset_a[1] - offset_b[1])
    if math.hypot(*base) > 1e-3:
        assert chart_goal_two_parents(offset_a, offset_b) == pytest.approx(
            chart_two_parents(offset_a[0], offset_a[1], 0.0, 0.0, base[0], base[1]), abs=1e-12
        )


def test_paper_constants_of_the_triangle():
    """docs/navigation-function.md §3 with h = 0.05, L = 0.5: a_in < l_indes < b, a_out = l10des + 2h."""
    spec = preset("triangle")
    g = two_parent_geometry(*spec.desired_offsets(2), h=0.05, d=0.04)
    assert g.l10des == pytest.approx(0.5) and g.l21des == pytest.approx(0.5)
    assert g.psi21des == pytest.approx(2 * math.pi / 3)
    assert g.a_out == pytest.approx(0.6) and g.l_outdes == pytest.approx(1.0)
    assert g.rc == pytest.approx(0.25) and g.l_indes == pytest.approx(0.75)
    assert g.a_in == pytest.approx(0.05 + math.hypot(-0.125 + 0.05, 0.25 * math.sin(2 * math.pi / 3)))
    assert g.a_in < g.l_indes < g.b
    one = one_parent_geometry(spec.desired_offsets(1)[0], h=0.05, d=0.04)
    assert one.a == pytest.approx(0.14)  # docs/navigation-function.md §10: a1 = 2h + d


def l_in_world(p, c0, p1, rc, psi21des):
    """l_in of docs/navigation-function.md §3 evaluated from world points (independent of the barrier code)."""
    beta10 = math.atan2(p1[1] - c0[1], p1[0] - c0[0])
    c = (p1[0] + rc * math.cos(beta10 + psi21des), p1[1] + rc * math.sin(beta10 + psi21des))
    return math.dist(p, c) + math.dist(p, p1)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(0.4, 1.2), st.floats(-math.pi, math.pi),  # follower 1: distance, bearing
    st.floats(0.4, 1.2), st.floats(0.6, 2.6),  # follower 2 from follower 1: distance, turn
    st.floats(0.02, 0.06), st.sampled_from(["paper", "safe"]),
)
def test_inside_barriers_are_l_in_at_the_clearance_points(l1, b1, l2, turn, h, clearance):
    d = 0.04
    p1 = (l1 * math.cos(b1), l1 * math.sin(b1))
    p2 = (p1[0] + l2 * math.cos(b1 + turn), p1[1] + l2 * math.sin(b1 + turn))
    try:
        g = two_parent_geometry((p2[0], p2[1]), (p2[0] - p1[0], p2[1] - p1[1]), h, d, True, clearance)
    except ValueError:
        return
    c0 = (0.0, 0.0)
    assert l_in_world(p2, c0, p1, g.rc, g.psi21des) == pytest.approx(g.l_indes)
    e = (-p1[0] / l1, -p1[1] / l1)  # unit vector from p1 toward the leader
    delta_b = h if clearance == "paper" else 2 * h + 2 * d
    delta_a = h if clearance == "paper" else 2 * h + d
    near_p1 = (p1[0] + delta_b * e[0], p1[1] + delta_b * e[1])
    near_c0 = (-delta_a * e[0], -delta_a * e[1])
    assert l_in_world(near_p1, c0, p1, g.rc, g.psi21des) == pytest.approx(g.a_in)
    assert l_in_world(near_c0, c0, p1, g.rc, g.psi21des) == pytest.approx(g.b)
    assert g.a_in < g.l_indes < g.b


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 10**6), st.booleans(), st.floats(0.1, 1.5), st.floats(-math.pi, math.pi)),
        min_size=1,
        max_size=4,
    )
)
def test_any_geometrically_valid_formation_runs_and_the_baseline_serves_it_or_names_the_follower(draws):
    """Validity is geometry only: the env accepts every formation with a DAG, distinct points and
    no overlapping bodies; the navigation functions serve it or refuse it naming a follower."""
    followers = []
    for k, (pick, two, r, angle) in enumerate(draws, start=1):
        parents = (pick % k, (pick // k) % k) if two and k > 1 else (pick % k,)
        parents = tuple(dict.fromkeys(parents))  # one parent if the two picks coincide
        followers.append(FollowerSpec(parents, (r * math.cos(angle), r * math.sin(angle))))
    robot = RobotParams()
    try:
        spec = FormationSpec(tuple(followers))
        spec.check_robot(robot)
    except ValueError as err:
        assert "coincides" in str(err) or "overlap in formation" in str(err)
        event("refused by geometry")
        return
    env = parallel_env(formation=spec, robot=robot, arena=None, dynamics="kinematic", max_cycles=3)
    env.reset(seed=0)
    env.step({a: np.zeros(2, dtype=np.float32) for a in env.agents})
    try:
        NavigationFunctionPolicy.for_env(env)
        event("served")
    except ValueError as err:
        assert re.search(r"follower_\d+: .*(short by|positive)", str(err)), str(err)
        event("accepted by the env, refused by the baseline")
