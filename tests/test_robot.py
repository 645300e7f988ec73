"""The drive model: wheel mapping, one common saturation factor, dead band, motor lag."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from formation_env.robot import (
    PHYSICAL_MAXIMA,
    DriveModel,
    RobotParams,
    body_velocity,
    saturate_common,
    wheel_speeds,
)


@given(st.floats(-2, 2), st.floats(-30, 30), st.floats(0.05, 0.2))
def test_wheel_speeds_and_body_velocity_are_inverse(v, w, base):
    r, l = wheel_speeds(v, w, base)
    assert body_velocity(r, l, base) == pytest.approx((v, w), abs=1e-9)


@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.1, 1))
def test_saturation_keeps_the_ratio_and_the_limit(a, b, limit):
    a2, b2, factor = saturate_common(a, b, limit)
    assert max(abs(a2), abs(b2)) <= limit + 1e-12
    assert a2 == pytest.approx(a * factor) and b2 == pytest.approx(b * factor)
    assert factor == 1.0 or max(abs(a2), abs(b2)) == pytest.approx(limit)


def apply(drive, v, w):
    (vb,), (wb,) = drive.step([v], [w])
    return vb, wb


@given(st.floats(-3, 3), st.floats(-60, 60))
def test_saturated_command_keeps_the_curvature(v, w):
    robot = RobotParams.ideal()
    drive = DriveModel(robot, 1, 0.05)
    vb, wb = apply(drive, v, w)
    r, l = wheel_speeds(vb, wb, robot.wheel_base)
    assert max(abs(r), abs(l)) <= robot.wheel_speed_max + 1e-12
    assert vb * w == pytest.approx(wb * v, abs=1e-9)  # same v : ω ratio
    assert drive.saturated[0] == (max(map(abs, wheel_speeds(v, w, robot.wheel_base))) > robot.wheel_speed_max)


def test_dead_band_stops_a_slow_wheel():
    robot = RobotParams(motor_lag=0.0, dead_band=0.02)
    drive = DriveModel(robot, 1, 0.05)
    assert apply(drive, 0.015, 0.0) == (0.0, 0.0)
    # only the slow (left) wheel stops: v_L = 0.05 - 0.5*0.08*1 = 0.01 < 0.02
    v, w = apply(drive, 0.05, 1.0)
    assert (drive.right[0], drive.left[0]) == pytest.approx((0.09, 0.0))
    assert (v, w) == pytest.approx((0.045, 0.09 / 0.08))


def test_motor_lag_is_a_first_order_step_response():
    robot = RobotParams(motor_lag=0.1, dead_band=0.0)
    drive = DriveModel(robot, 1, 0.05)
    for n in range(1, 11):
        v, _ = apply(drive, 0.3, 0.0)
        assert v == pytest.approx(0.3 * (1 - math.exp(-n * 0.05 / 0.1)), rel=1e-12)


def test_ideal_robot_responds_at_once():
    drive = DriveModel(RobotParams.ideal(), 1, 0.05)
    assert apply(drive, 0.2, 1.0) == pytest.approx((0.2, 1.0))
    assert apply(drive, 0.0, 0.0) == (0.0, 0.0)


def test_replace_validates_again():
    assert RobotParams().replace(mass=0.2).mass == 0.2
    with pytest.raises(ValueError, match="mass"):
        RobotParams().replace(mass=-1)


@given(
    st.lists(st.tuples(st.floats(-1, 1), st.floats(-20, 20)), min_size=1, max_size=4),
    st.integers(1, 6),
    st.floats(0.0, 0.2),
    st.floats(0.0, 0.05),
)
def test_the_fused_drive_equals_the_reference_functions(commands, repeats, lag, band):
    """DriveModel.step is wheel_speeds → saturate_common → dead band → lag → body_velocity."""
    robot = RobotParams(motor_lag=lag, dead_band=band)
    drive = DriveModel(robot, len(commands), 0.05)
    alpha = 1.0 if lag == 0 else 1 - math.exp(-0.05 / lag)
    wheels = [(0.0, 0.0)] * len(commands)
    for _ in range(repeats):
        got_v, got_w = drive.step([c[0] for c in commands], [c[1] for c in commands])
        for i, (v, w) in enumerate(commands):
            r, l, factor = saturate_common(*wheel_speeds(v, w, robot.wheel_base), robot.wheel_speed_max)
            assert drive.saturated[i] == (factor < 1.0)
            r, l = (0.0 if abs(r) < band else r), (0.0 if abs(l) < band else l)
            r0, l0 = wheels[i]
            wheels[i] = (r0 + alpha * (r - r0), l0 + alpha * (l - l0))
            expected = body_velocity(*wheels[i], robot.wheel_base)
            assert (got_v[i], got_w[i]) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(("field", "value", "bound"), [
    ("omega_max", 1e300, "≤ 1000 rad/s"), ("v_max", 1e6, "≤ 100 m/s"), ("body_radius", 50.0, "≤ 10 m"),
    ("wheel_speed_max", 1e308, "≤ 100 m/s"), ("mass", 1e9, "≤ 10000 kg"), ("motor_lag", 1e5, "≤ 100 s"),
])
def test_unphysical_robot_parameters_are_refused_with_their_bound(field, value, bound):
    with pytest.raises(ValueError, match=f"RobotParams.{field} must be {bound}"):
        RobotParams(**{field: value})


@given(field=st.sampled_from(sorted(PHYSICAL_MAXIMA)), scale=st.floats(1.001, 1e300))
def test_every_robot_field_has_a_finite_upper_bound(field, scale):
    upper, _ = PHYSICAL_MAXIMA[field]
    with pytest.raises(ValueError, match=f"RobotParams.{field}"):
        RobotParams(**{field: upper * scale})
