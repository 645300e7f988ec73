"""Errors and rewards: the env's inlined error kernel equals the geometry it stands for."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import PRESETS, RobotParams, preset
from formation_env import geometry as G
from formation_env.observation import reference_points
from formation_env.reward import FormationErrors, RewardWeights, separations, step_rewards

ROBOT = RobotParams()


def reference_errors(formation, x, y, theta):
    """Errors written with the readable geometry functions."""
    c = [math.cos(t) for t in theta]
    s = [math.sin(t) for t in theta]
    rx, ry = reference_points(x, y, c, s, ROBOT.d)
    out = []
    for k in range(1, formation.n_robots):
        parents = formation.parents(k)
        offsets = formation.desired_offsets(k)
        if len(parents) == 1:
            (j,), ((ox, oy),) = parents, offsets
            goal = G.desired_one_parent(rx[j], ry[j], c[j], s[j], ox, oy)
            l, psi = G.chart_one_parent(rx[k], ry[k], rx[j], ry[j], theta[j])
            l_des, psi_des = math.hypot(ox, oy), math.atan2(oy, ox)
        else:
            (a, b), ((oax, oay), (obx, oby)) = parents, offsets
            goal = G.desired_two_parents(rx[a], ry[a], rx[b], ry[b], oax, oay, obx, oby)
            l, psi = G.chart_two_parents(rx[k], ry[k], rx[a], ry[a], rx[b], ry[b])
            l_des = math.hypot(obx, oby)
            psi_des = G.wrap_angle(math.atan2(oby, obx) - math.atan2(oay - oby, oax - obx))
        gx, gy = G.rotate(*formation.followers[k - 1].desired, c[0], s[0])
        out.append(
            (
                math.dist((rx[k], ry[k]), goal),
                math.dist((rx[k], ry[k]), (rx[0] + gx, ry[0] + gy)),
                (l - l_des, G.wrap_angle(psi - psi_des)),
            )
        )
    return out, (rx, ry, c, s)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(PRESETS), st.data())
def test_error_kernel_equals_the_geometry_functions(name, data):
    formation = preset(name)
    n = formation.n_robots
    coords = st.floats(-3, 3, allow_nan=False)
    x = data.draw(st.lists(coords, min_size=n, max_size=n))
    y = data.draw(st.lists(coords, min_size=n, max_size=n))
    theta = data.draw(st.lists(st.floats(-10, 10, allow_nan=False), min_size=n, max_size=n))
    expected, (rx, ry, c, s) = reference_errors(formation, x, y, theta)
    got = FormationErrors(formation, ROBOT).compute(rx, ry, theta, c, s)
    for k, (local, global_, (l_t, psi_t)) in enumerate(expected):
        assert got.local[k] == pytest.approx(local, abs=1e-12)
        assert got.global_[k] == pytest.approx(global_, abs=1e-12)
        assert got.chart[k][0] == pytest.approx(l_t, abs=1e-12)
        # ±π are the same angle; away from the ridge the wrapped errors agree
        assert math.cos(got.chart[k][1] - psi_t) == pytest.approx(1.0, abs=1e-12)
        assert -math.pi < got.chart[k][1] <= math.pi


@given(st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=2, max_size=6), st.floats(0.01, 0.5))
def test_separations_are_the_nearest_neighbour_distances(points, two_h):
    x, y = [p[0] for p in points], [p[1] for p in points]
    nearest, contact = separations(x, y, two_h)
    for i, p in enumerate(points):
        expected = min(math.dist(p, q) for j, q in enumerate(points) if j != i)
        assert nearest[i] == pytest.approx(expected, abs=1e-12)
        assert contact[i] == (expected < two_h)


def test_rewards_are_zero_in_formation_at_rest_and_fall_with_error_effort_and_contact():
    w = RewardWeights()
    robot = RobotParams()
    assert step_rewards([0.0], [0.0], [0.0], [False], w, robot, 0.05) == [0.0]
    base, err, effort, hit = (step_rewards(*args, w, robot, 0.05)[0] for args in [
        ([0.0], [0.0], [0.0], [False]),
        ([0.1], [0.0], [0.0], [False]),
        ([0.0], [0.5], [6.0], [False]),
        ([0.0], [0.0], [0.0], [True]),
    ])
    assert err == pytest.approx(-0.05)  # (0.1 m / 0.1 m)² per second × 0.05 s
    assert effort == pytest.approx(-0.01 * 2 * 0.05)
    assert hit == -10.0
    assert base > err and base > effort and base > hit


def test_reward_weights_are_validated():
    with pytest.raises(ValueError, match="error_scale"):
        RewardWeights(error_scale=-1.0)
    with pytest.raises(ValueError, match="effort_weight"):
        RewardWeights(effort_weight=math.nan)
