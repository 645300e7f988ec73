"""The episode metrics give the known answers on synthetic signals and refuse bad input."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import metrics as M

T = np.linspace(0.0, 60.0, 6001)  # 0.01 s steps


def test_error_norm_is_euclidean_or_max_over_followers():
    e = np.array([[3.0, 4.0], [0.0, 0.0], [1.0, 0.5]])
    np.testing.assert_allclose(M.error_norm(e), [5.0, 0.0, math.hypot(1.0, 0.5)])
    np.testing.assert_allclose(M.error_norm(e, "max"), [4.0, 0.0, 1.0])


def test_constant_error_has_that_mean_peak_and_steady_value():
    e = np.full(T.size, 0.03)
    assert M.mean_error(T, e) == pytest.approx(0.03)
    assert M.peak_error(e) == pytest.approx(0.03)
    assert M.steady_state_error(T, e) == pytest.approx(0.03)
    assert M.settling_time(T, e) == 0.0


def test_mean_error_is_a_time_average():
    t = np.array([0.0, 1.0, 3.0])
    e = np.array([0.0, 1.0, 1.0])  # trapezoids: 0.5 + 2.0 over 3 s
    assert M.mean_error(t, e) == pytest.approx(2.5 / 3.0)
    assert M.mean_error([2.0], [0.4]) == pytest.approx(0.4)


def test_steady_state_error_averages_the_final_window():
    e = np.where(T < 50.0, 1.0, 0.2)
    assert M.steady_state_error(T, e, window=10.0) == pytest.approx(0.2)
    assert M.steady_state_error(T, e, window=20.0) == pytest.approx(0.6, abs=1e-3)


@pytest.mark.parametrize("lam", [0.3, 1.0, 2.5])
@pytest.mark.parametrize("offset", [0.0, 0.02])
def test_exponential_decay_gives_its_rate_and_settling_time(lam, offset):
    e = offset + 0.5 * np.exp(-lam * T)
    assert M.decay_rate(T, e, offset=offset) == pytest.approx(lam, rel=1e-6)
    band = max(0.05 * e.max(), 0.01)
    expected = math.log(0.5 / band) / lam  # |e − offset| = band
    assert M.settling_time(T, e, target=offset) == pytest.approx(expected, abs=1e-4)
    assert M.settling_time(T, e) == pytest.approx(expected, abs=1e-3)  # target: the steady state
    assert M.peak_error(e) == pytest.approx(0.5 + offset)


def test_a_signal_that_settles_at_a_known_time():
    e = np.where(T < 12.5, 0.4, 0.05)
    assert M.settling_time(T, e) == pytest.approx(12.5, abs=0.01)
    # to zero: the level 0.05 m is outside the band max(5 % of 0.4, 0.01) = 0.02 m
    assert math.isnan(M.settling_time(T, e, target=0.0))
    assert M.settling_time(T, e, target=0.0, abs_tol=0.06) == pytest.approx(12.5, abs=0.01)


def test_settling_needs_the_error_to_stay_in_the_band():
    rising = 0.01 * T  # grows to the end: never settles
    assert math.isnan(M.settling_time(T, rising))
    late = np.where(T < 58.0, 1.0, 0.0)  # enters the band 2 s before the end
    assert math.isnan(M.settling_time(T, late))
    assert M.settling_time(T, late, hold=1.0, window=1.0) == pytest.approx(58.0, abs=0.01)


def test_gamma_hat_of_a_constant_offset():
    e = 0.02 + 0.5 * np.exp(-2.0 * T)
    u0 = np.hypot(0.1, 0.1) * np.ones(T.size)
    assert M.lfs_gain(T, e, u0) == pytest.approx(0.02 / math.hypot(0.1, 0.1), rel=1e-6)
    assert M.lfs_gain(T, e, math.hypot(0.1, 0.1)) == pytest.approx(0.02 / math.hypot(0.1, 0.1), rel=1e-6)
    # the supremum after T_s = max(settling time, min_start)
    late = np.where(T < 30.0, 0.02, 0.05)
    assert M.lfs_gain(T, late, 0.1, settle=0.0) == pytest.approx(0.5)


def test_gamma_hat_uses_the_steady_state_start():
    e = np.where(T < 15.0, 1.0, 0.01)  # settles at 15 s > 10 s
    assert M.settling_time(T, e) == pytest.approx(15.0, abs=0.01)
    assert M.lfs_gain(T, e, 0.2) == pytest.approx(0.05)
    assert M.steady_start(3.0) == 10.0 and M.steady_start(15.0) == 15.0 and M.steady_start(math.nan) == 10.0


def test_gamma_hat_is_nan_for_a_stopped_leader_or_a_short_record():
    e = np.full(T.size, 0.01)
    assert math.isnan(M.lfs_gain(T, e, np.zeros(T.size)))
    assert math.isnan(M.lfs_gain(T[:500], e[:500], 0.1))  # ends at 5 s, before T_s = 10 s


def test_input_norm_mixes_si_numbers():
    np.testing.assert_allclose(M.input_norm([[0.3, 0.4], [0.0, 0.0]]), [0.5, 0.0])


def test_decay_rate_is_nan_when_it_cannot_be_fitted():
    assert math.isnan(M.decay_rate(T, np.full(T.size, 0.3), offset=0.3))  # no transient above the offset
    assert math.isnan(M.decay_rate(T, 0.01 * T))  # peak at the end
    t = np.linspace(0.0, 0.2, 5)
    assert math.isnan(M.decay_rate(t, np.exp(-t)))  # too short a span
    with pytest.raises(ValueError, match="min_points"):
        M.decay_rate(T, np.exp(-T), min_points=1)


def test_collisions_separation_effort_and_saturation():
    collision = np.zeros((10, 2), bool)
    collision[3, 0] = collision[3, 1] = collision[7, 1] = True
    assert M.collision_stats(collision) == (2, True)
    assert M.collision_stats(np.zeros((4, 2), bool)) == (0, False)
    assert M.min_separation([[0.5, 0.6], [0.3, 0.7]]) == pytest.approx(0.3)
    actions = np.array([[[0.25, 3.0], [1.0, -12.0]]])  # the second is clipped to (0.5, −6)
    assert M.control_effort(actions, 0.5, 6.0) == pytest.approx((0.25 + 0.25 + 1.0 + 1.0) / 2)
    assert math.isnan(M.control_effort(np.zeros((0, 2, 2)), 0.5, 6.0))
    assert M.saturation_share([[True, False], [False, False]]) == pytest.approx(0.25)
    assert M.saturation_share([[1, 0], [1, 1]]) == pytest.approx(0.75)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: M.mean_error([0.0, 1.0], [0.1]), "samples"),
        (lambda: M.mean_error([1.0, 0.0], [0.1, 0.1]), "non-decreasing"),
        (lambda: M.mean_error([0.0, math.nan], [0.1, 0.1]), "NaN"),
        (lambda: M.mean_error([], []), "T ≥ 1"),
        (lambda: M.peak_error([0.1, -0.2]), "non-negative"),
        (lambda: M.peak_error([0.1, math.inf]), "NaN or infinite"),
        (lambda: M.steady_state_error([0.0, 1.0], [0.1, 0.1], window=0.0), "window"),
        (lambda: M.settling_time([0.0, 1.0], [0.1, 0.1], rel=-0.1), "rel"),
        (lambda: M.settling_time([0.0, 1.0], [0.1, 0.1], hold="long"), "hold"),
        (lambda: M.error_norm(np.zeros(3)), "shape"),
        (lambda: M.error_norm(np.zeros((3, 2)), norm="l1"), "norm"),
        (lambda: M.input_norm(np.zeros((3, 3))), "shape"),
        (lambda: M.lfs_gain([0.0, 1.0], [0.1, 0.1], -1.0), "u0_norm"),
        (lambda: M.control_effort(np.zeros((3, 2)), 0.5, 6.0), "shape"),
        (lambda: M.control_effort(np.zeros((3, 2, 2)), 0.0, 6.0), "v_max"),
        (lambda: M.saturation_share([[0.5, 1.0]]), "booleans"),
        (lambda: M.collision_stats([True, False]), "shape"),
        (lambda: M.min_separation([[0.1, math.nan]]), "non-negative"),
    ],
)
def test_bad_inputs_are_value_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


class _Trace:
    """A synthetic episode: two followers decaying at 1/s to 0.03 and 0.04 m, leader on a circle."""

    def __init__(self, n=1201, dt=0.05):
        self.t = np.arange(n) * dt
        decay = np.exp(-self.t)[:, None]
        self.local_error = np.array([0.03, 0.04]) + np.array([0.3, 0.4]) * decay
        self.leader_input = np.tile([0.1, 0.1], (n, 1))
        self.leader_input[0] = 0.0
        self.min_center_distance = np.full((n, 2), 0.5)
        self.min_center_distance[100, 1] = 0.12
        self.collision = np.zeros((n, 2), bool)
        self.saturated = np.zeros((n, 2), bool)
        self.saturated[1:121, 0] = True
        self.actions = np.tile([0.25, 0.0], (n - 1, 2, 1))
        self.v_max, self.omega_max = 0.5, 6.0


def test_episode_metrics_of_a_synthetic_episode():
    m = M.episode_metrics(_Trace())
    assert set(k for k, _, _ in M.METRICS) <= set(m)
    assert m["duration"] == pytest.approx(60.0)
    assert m["peak_error"] == pytest.approx(0.55)  # ‖(0.33, 0.44)‖
    assert m["steady_error"] == pytest.approx(0.05, abs=1e-9)
    assert m["decay_rate"] == pytest.approx(1.0, rel=1e-6)
    assert m["gamma_hat"] == pytest.approx((0.05 + 0.5 * math.exp(-10.0)) / math.hypot(0.1, 0.1), rel=1e-9)
    assert m["settling_time"] == pytest.approx(math.log(0.5 / 0.0275), abs=0.01)
    assert m["collision_steps"] == 0 and m["collided"] is False
    assert m["min_separation"] == pytest.approx(0.12)
    assert m["effort"] == pytest.approx(0.25)
    assert m["time_saturated"] == pytest.approx(120 / 2400)


def test_episode_metrics_of_a_bare_record_gives_error_metrics_only():
    class Bare:
        t = T
        local_error = np.full((T.size, 1), 0.02)

    m = M.episode_metrics(Bare())
    assert m["mean_error"] == pytest.approx(0.02)
    assert math.isnan(m["gamma_hat"]) and math.isnan(m["effort"]) and m["collided"] is None


def test_episode_metrics_of_a_real_episode():
    from baselines import make_policy
    from formation_env import leader_follower_v0
    from formation_env.apps.rollout import run_episode

    env = leader_follower_v0.parallel_env(leader="circle", init="paper_outside", max_cycles=400)
    result = run_episode(env, make_policy("nf", env), seed=0)
    m = M.episode_metrics(result)
    assert m == M.episode_metrics(result.trace)
    assert result.trace.n_steps == result.steps == 400
    np.testing.assert_array_equal(result.trace.local_error, result.record.local_error)
    assert M.input_norm(result.trace.leader_input).max() == pytest.approx(env.unwrapped.leader_input_sup["norm"])
    assert m["collided"] is False and m["min_separation"] > 2 * env.unwrapped.spec.robot.body_radius
    assert 0.0 < m["steady_error"] < 0.1 and 0.0 < m["gamma_hat"] < 1.0 and m["decay_rate"] > 0.1
    assert 0.0 < m["effort"] < 2.0 and 0.0 <= m["time_saturated"] <= 1.0


@settings(max_examples=50, deadline=None)
@given(
    lam=st.floats(0.1, 5.0),
    amplitude=st.floats(0.05, 2.0),
    offset=st.floats(0.0, 0.2),
)
def test_decay_rate_recovers_any_exponential(lam, amplitude, offset):
    t = np.linspace(0.0, 40.0, 801)
    e = offset + amplitude * np.exp(-lam * t)
    assert M.decay_rate(t, e, offset=offset, floor=0.01 * amplitude) == pytest.approx(lam, rel=1e-6)


@settings(max_examples=50, deadline=None)
@given(
    values=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=50),
    u=st.floats(0.01, 1.0),
)
def test_metrics_are_ordered_and_scale_with_the_error(values, u):
    e = np.array(values)
    t = np.arange(e.size) * 0.5
    mean, peak = M.mean_error(t, e), M.peak_error(e)
    assert -1e-12 <= mean <= peak + 1e-9
    assert M.steady_state_error(t, e) <= peak + 1e-9
    gamma = M.lfs_gain(t, e, u, settle=0.0, min_start=0.0)
    assert gamma == pytest.approx(peak / u)
    assert M.lfs_gain(t, 2.0 * e, u, settle=0.0, min_start=0.0) == pytest.approx(2.0 * gamma)
    settle = M.settling_time(t, e, hold=0.0)
    assert math.isnan(settle) or t[0] <= settle <= t[-1]


def test_wheel_sign_changes_count_every_reversal_of_every_wheel_per_second():
    base = 0.1
    # one follower: forward, turning left hard (right wheel +, left wheel −), forward, backward
    actions = [[(0.1, 0.0)], [(0.0, 4.0)], [(0.1, 0.0)], [(-0.1, 0.0)]]
    # right wheel: + + + −  → 1 change; left wheel: + − + −  → 3 changes; over 4 steps of 0.5 s
    assert M.wheel_sign_changes(actions, base, 0.5) == pytest.approx(4 / 2.0)
    # a wheel at exactly zero is neither sign: no reversal through it is counted
    assert M.wheel_sign_changes([[(0.0, 0.0)], [(0.1, 0.0)], [(0.0, 0.0)]], base, 1.0) == 0.0
    # followers add up; no step: nan
    two = [[(0.1, 0.0), (0.1, 0.0)], [(-0.1, 0.0), (0.1, 0.0)]]
    assert M.wheel_sign_changes(two, base, 1.0) == pytest.approx(2 / 2.0)
    assert math.isnan(M.wheel_sign_changes(np.zeros((0, 2, 2)), base, 0.05))
    for bad in (np.zeros((3, 2)), [[(math.nan, 0.0)]]):
        with pytest.raises(ValueError, match="actions"):
            M.wheel_sign_changes(bad, base, 0.05)
    with pytest.raises(ValueError, match="dt"):
        M.wheel_sign_changes(two, base, 0.0)
