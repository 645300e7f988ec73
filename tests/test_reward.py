"""Errors and rewards: the step kernel equals the geometry and the reward formula it stands for."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import PRESETS, RobotParams, preset
from formation_env import geometry as G
from formation_env.frame import FrameKernel
from formation_env.observation import ObservationModel, reference_points
from formation_env.reward import RewardWeights, separations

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


def kernel_for(formation, weights=None):
    weights = RewardWeights() if weights is None else weights
    return FrameKernel(formation, ROBOT, weights, 0.05, ObservationModel(formation, ROBOT, 100.0))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(PRESETS.names()), st.data())
def test_kernel_errors_rewards_and_observations_equal_the_geometry_functions(name, data):
    formation = preset(name)
    n = formation.n_robots
    coords = st.floats(-3, 3, allow_nan=False)
    x = data.draw(st.lists(coords, min_size=n, max_size=n))
    y = data.draw(st.lists(coords, min_size=n, max_size=n))
    theta = data.draw(st.lists(st.floats(-10, 10, allow_nan=False), min_size=n, max_size=n))
    v = data.draw(st.lists(st.floats(-0.5, 0.5), min_size=n - 1, max_size=n - 1))
    w = data.draw(st.lists(st.floats(-6, 6), min_size=n - 1, max_size=n - 1))
    weights = RewardWeights(error_scale=0.2, effort_weight=0.3, collision_penalty=5.0)
    expected, (rx, ry, c, s) = reference_errors(formation, x, y, theta)
    frame = kernel_for(formation, weights)(x, y, theta, [0.1, *v], [0.2, *w], [False] * n,
                                                    [0.0] * n, [0.0] * n, (0.1, 0.2), 1.5)
    assert frame.local_errors == pytest.approx([e[0] for e in expected], abs=1e-12)
    nearest, _ = separations(x, y, 2 * ROBOT.body_radius)
    for k, (local, global_, (l_t, psi_t)) in enumerate(expected):
        info = frame.infos[f"follower_{k + 1}"]
        assert info["local_error"] == pytest.approx(local, abs=1e-12)
        assert info["global_error"] == pytest.approx(global_, abs=1e-12)
        assert info["chart_error"][0] == pytest.approx(l_t, abs=1e-12)
        # ±π are the same angle; away from the ridge the wrapped errors agree
        assert math.cos(info["chart_error"][1] - psi_t) == pytest.approx(1.0, abs=1e-12)
        assert -math.pi < info["chart_error"][1] <= math.pi
        hit = nearest[k + 1] < 2 * ROBOT.body_radius
        assert info["collision"] == hit and info["min_center_distance"] == nearest[k + 1]
        effort = (v[k] / ROBOT.v_max) ** 2 + (w[k] / ROBOT.omega_max) ** 2
        reward = -((local / 0.2) ** 2 + 0.3 * effort) * 0.05 - (5.0 if hit else 0.0)
        assert frame.rewards[f"follower_{k + 1}"] == pytest.approx(reward, abs=1e-9)
        assert info["leader_input"] == (0.1, 0.2) and info["time"] == 1.5
        # observation: each parent's reference point in the follower's frame about its output point
        obs = frame.observations[f"follower_{k + 1}"]
        for slot, j in enumerate(formation.parents(k + 1)):
            expected_ref = G.to_frame(rx[j], ry[j], rx[k + 1], ry[k + 1], theta[k + 1])
            assert obs[slot * 7 + 1: slot * 7 + 3] == pytest.approx(expected_ref, abs=1e-5)
        assert obs[14:].tolist() == pytest.approx([v[k], w[k]], abs=1e-6)


def test_observed_poses_feed_only_the_observations():
    formation = preset("triangle")
    kernel = kernel_for(formation)
    x, y, theta = [0.0, -0.47, -0.47], [0.0, 0.25, -0.25], [0.0, 0.1, -0.1]
    still = ([0.0] * 3, [0.0] * 3, [False] * 3, [0.0] * 3, [0.0] * 3, (0.0, 0.0), 0.0)
    truth = kernel(x, y, theta, *still)
    moved = [0.0, -0.40, -0.47]
    c = [math.cos(t) for t in theta]
    s = [math.sin(t) for t in theta]
    observed = (*reference_points(moved, y, c, s, ROBOT.d), c, s)
    seen = kernel(x, y, theta, *still, observed)
    assert seen.rewards == truth.rewards and seen.local_errors == truth.local_errors
    assert seen.observations["follower_1"][1] != truth.observations["follower_1"][1]


@given(st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=2, max_size=6), st.floats(0.01, 0.5))
def test_separations_are_the_nearest_neighbour_distances(points, two_h):
    x, y = [p[0] for p in points], [p[1] for p in points]
    nearest, contact = separations(x, y, two_h)
    for i, p in enumerate(points):
        expected = min(math.dist(p, q) for j, q in enumerate(points) if j != i)
        assert nearest[i] == pytest.approx(expected, abs=1e-12)
    assert contact == any(math.dist(p, q) < two_h for i, p in enumerate(points) for q in points[i + 1:])


def test_reward_is_zero_in_formation_at_rest():
    zero = [0.0] * 3
    frame = kernel_for(preset("column"))([0.0, -0.54, -1.04], zero, zero, zero, zero, [False] * 3, zero, zero,
                                         (0.0, 0.0), 0.0)
    assert frame.rewards == {"follower_1": 0.0, "follower_2": 0.0}
    assert not frame.contact


def test_reward_weights_are_validated():
    with pytest.raises(ValueError, match="error_scale"):
        RewardWeights(error_scale=-1.0)
    with pytest.raises(ValueError, match="effort_weight"):
        RewardWeights(effort_weight=math.nan)


@pytest.mark.parametrize(("weights", "message"), [
    ({"error_scale": 1e-160}, "error_scale must be ≥ 1e-06 m"),
    ({"error_scale": 1e-200}, "error_scale must be ≥ 1e-06 m"),  # was a ZeroDivisionError
    ({"error_scale": 1e300}, "error_scale must be ≤ 1000 m"),
    ({"effort_weight": 1e308}, "effort_weight must be ≤ 1e\\+09"),
    ({"collision_penalty": 1e308}, "collision_penalty must be ≤ 1e\\+09"),
])
def test_reward_weights_outside_their_range_are_refused(weights, message):
    with pytest.raises(ValueError, match=message):
        RewardWeights(**weights)


def _weight(low: float, high: float):
    return st.one_of(st.floats(low, high), st.sampled_from((low, high)))


@settings(max_examples=80, deadline=None)
@given(
    formation=st.sampled_from(PRESETS.names()),
    error_scale=_weight(1e-6, 1e3),
    effort_weight=_weight(0.0, 1e9),
    penalty=_weight(0.0, 1e9),
    spread=st.sampled_from((0.0, 1e-3, 1.0, 1e4)),
    data=st.data(),
)
def test_every_allowed_weight_gives_finite_rewards(formation, error_scale, effort_weight, penalty, spread, data):
    """Errors from 0 to 10 km, commands at the action box's corners, contacts: never NaN or ±inf."""
    spec = preset(formation)
    kernel = kernel_for(spec, RewardWeights(error_scale, effort_weight, penalty))
    n = spec.n_robots
    coords = st.floats(-spread, spread) if spread else st.just(0.0)
    x = [data.draw(coords) for _ in range(n)]
    y = [data.draw(coords) for _ in range(n)]
    theta = [data.draw(st.floats(-math.pi, math.pi)) for _ in range(n)]
    v = [data.draw(st.sampled_from((0.0, ROBOT.v_max, -ROBOT.v_max))) for _ in range(n)]
    w = [data.draw(st.sampled_from((0.0, ROBOT.omega_max, -ROBOT.omega_max))) for _ in range(n)]
    zero = [0.0] * n
    frame = kernel(x, y, theta, v, w, [False] * n, zero, zero, (0.0, 0.0), 0.0)
    assert all(math.isfinite(r) for r in frame.rewards.values())
