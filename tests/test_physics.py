"""The pymunk world behaves like a differential-drive robot, and robots really collide."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import RobotParams, leader_follower_v0
from formation_env.geometry import unicycle_arc
from formation_env.robot import DriveModel
from formation_env.worlds import KinematicWorld, PymunkWorld

ROBOT = RobotParams()


def drive_alone(v, omega, seconds, dt=0.05, substeps=5, robot=ROBOT):
    """One robot driven free with a constant command; poses after every control step."""
    world = PymunkWorld(robot, 1, dt, substeps)
    world.reset([(0.0, 0.0, 0.0)])
    drive = DriveModel(robot, 1, dt)
    poses = [(0.0, 0.0, 0.0)]
    for _ in range(int(round(seconds / dt))):
        world.step(*drive.step([v], [omega]))
        poses.append((world.x[0], world.y[0], world.theta[0]))
    return np.array(poses), drive


def fit_circle(points):
    a = np.c_[2 * points, np.ones(len(points))]
    b = (points**2).sum(axis=1)
    cx, cy, k = np.linalg.lstsq(a, b, rcond=None)[0]
    return (cx, cy), math.sqrt(k + cx * cx + cy * cy)


envelope = st.tuples(
    st.floats(-ROBOT.v_max, ROBOT.v_max), st.floats(-ROBOT.omega_max, ROBOT.omega_max)
)


@settings(max_examples=25, deadline=None)
@given(envelope)
def test_free_driving_does_not_slip_sideways(command):
    """Sideways slip (velocity across the heading it is integrated with) < 1 % of forward speed."""
    v, omega = command
    robot = ROBOT
    world = PymunkWorld(robot, 1, 0.01, 1)
    world.reset([(0.0, 0.0, 0.3)])
    drive = DriveModel(robot, 1, 0.01)
    body = world.bodies[0]
    for step in range(150):
        world.step(*drive.step([v], [omega]))
        if step < 2:
            continue
        # Chipmunk moves the body next substep with this velocity while the heading turns by ω h
        vx, vy = body.velocity
        mid = body.angle + 0.5 * body.angular_velocity * world.h
        forward = vx * math.cos(mid) + vy * math.sin(mid)
        sideways = -vx * math.sin(mid) + vy * math.cos(mid)
        assert abs(sideways) <= 0.01 * abs(forward) + 1e-12


@settings(max_examples=20, deadline=None)
@given(st.floats(0.05, 0.5), st.floats(0.4, 6.0), st.sampled_from([1, 5]))
def test_constant_command_traces_a_circle_of_radius_v_over_omega(v, omega, substeps):
    right, left = v + omega * ROBOT.wheel_base / 2, v - omega * ROBOT.wheel_base / 2
    scale = min(1.0, ROBOT.wheel_speed_max / max(abs(right), abs(left)))
    if min(abs(right), abs(left)) * scale < 2 * ROBOT.dead_band:
        return  # a wheel inside the dead band stops: not a constant-curvature command
    laps = 1.5
    seconds = max(1.0, laps * 2 * math.pi / (omega * scale)) + 1.0
    poses, _ = drive_alone(v, omega, seconds, substeps=substeps)
    settled = poses[int(1.0 / 0.05):, :2]  # motor lag τ = 0.05 s has settled after 1 s
    _, radius = fit_circle(settled)
    assert radius == pytest.approx(v / omega, rel=0.01)


def test_heading_and_speed_match_the_drive_model():
    poses, drive = drive_alone(0.2, 1.0, 3.0)
    speeds = np.hypot(*np.diff(poses[-20:, :2], axis=0).T) / 0.05
    assert speeds == pytest.approx(np.full(len(speeds), 0.2), rel=2e-3)
    turn = np.diff(poses[-20:, 2]) / 0.05
    assert turn == pytest.approx(np.full(len(turn), 1.0), rel=1e-6)


@pytest.mark.parametrize("substeps", [5, 10])  # the default is 5: substeps of 10 ms
@pytest.mark.parametrize("angle", [0.0, 0.4, 0.8, 1.2])
def test_robots_driven_into_each_other_do_not_interpenetrate(angle, substeps):
    robot = ROBOT
    world = PymunkWorld(robot, 2, 0.05, substeps)
    # head-on (angle 0) and oblique approaches at full speed
    world.reset([(-0.3, 0.0, angle), (0.3, 0.0, math.pi - angle)])
    drive = DriveModel(robot, 2, 0.05)
    closest = math.inf
    for _ in range(80):
        world.step(*drive.step([robot.v_max] * 2, [0.0, 0.0]))
        closest = min(closest, math.hypot(world.x[1] - world.x[0], world.y[1] - world.y[0]))
    assert closest < 2 * robot.body_radius + 1e-3  # they did meet
    assert closest > 2 * robot.body_radius - 0.003  # ... and overlap by less than 3 mm


def test_a_pushed_robot_moves_with_bounded_force():
    """A robot driving into a stopped one pushes it, but slower than it drives free."""
    robot = ROBOT
    world = PymunkWorld(robot, 2, 0.05, 5)
    world.reset([(0.0, 0.0, 0.0), (2 * robot.body_radius + 0.01, 0.0, math.pi / 2)])
    drive = DriveModel(robot, 2, 0.05)
    for _ in range(60):
        world.step(*drive.step([0.3, 0.0], [0.0, 0.0]))
    pushed = world.x[1] - (2 * robot.body_radius + 0.01)
    assert pushed > 0.05  # the stopped robot was shoved along x ...
    assert world.x[0] < 0.3 * 3.0 * 0.95  # ... and the pusher was slowed by it
    assert abs(world.theta[0]) < 0.2
    for vx, vy, _ in world.speeds():
        assert math.hypot(vx, vy) < robot.v_max + 1e-6


def test_walls_keep_robots_inside_the_arena():
    env = leader_follower_v0.parallel_env(
        arena=1.0, walls=True, leader="straight", terminate_on_collision=False, max_cycles=400
    )
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.array([0.5, 0.0], np.float32) for a in env.agents})
    for x, y, _ in env.unwrapped.poses():
        assert max(abs(x), abs(y)) < 1.0 - env.unwrapped.spec.robot.body_radius + 0.01


def test_kinematic_world_is_the_exact_arc():
    world = KinematicWorld(1, 0.05)
    world.reset([(0.0, 0.0, 0.0)])
    v, omega, steps = 0.3, 1.7, 173
    for _ in range(steps):
        world.step([v], [omega])
    t = steps * 0.05
    radius = v / omega
    assert world.x[0] == pytest.approx(radius * math.sin(omega * t), abs=1e-12)
    assert world.y[0] == pytest.approx(radius * (1 - math.cos(omega * t)), abs=1e-12)
    assert world.theta[0] == pytest.approx(omega * t, abs=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.floats(-1, 1), st.floats(-8, 8), st.floats(-math.pi, math.pi), st.floats(0.001, 0.2))
def test_unicycle_arc_matches_fine_integration(v, omega, theta, dt):
    x, y, th = 0.0, 0.0, theta
    n = 2000
    for _ in range(n):  # midpoint rule on a fine grid
        h = dt / n
        x += v * h * math.cos(th + 0.5 * omega * h)
        y += v * h * math.sin(th + 0.5 * omega * h)
        th += omega * h
    ex, ey, eth = unicycle_arc(0.0, 0.0, theta, v, omega, dt)
    # the fine midpoint rule itself is off by about v dt (ω dt / n)² / 24 ≈ 1e-9 m
    assert ex == pytest.approx(x, abs=1e-7) and ey == pytest.approx(y, abs=1e-7)
    assert eth == pytest.approx(th, abs=1e-9)


def test_every_reset_builds_a_new_space():
    env = leader_follower_v0.parallel_env()
    env.reset(seed=0)
    first = env.unwrapped._world.space
    env.reset(seed=0)
    assert env.unwrapped._world.space is not first


def test_kinematic_robots_pass_through_each_other_but_contact_is_detected():
    env = leader_follower_v0.parallel_env(
        dynamics="kinematic", formation="column", leader="stop", terminate_on_collision=False, max_cycles=60
    )
    env.reset(seed=0)
    hits = []
    while env.agents:
        _, rewards, _, _, infos = env.step(
            {"follower_1": np.array([0.3, 0.0], np.float32), "follower_2": np.zeros(2, np.float32)}
        )
        hits.append(infos["follower_1"]["collision"])
    assert any(hits)
    x1 = env.unwrapped.poses()[1][0]
    assert x1 > 0.2  # drove straight through the leader at the origin


def attribute_reference_step(world, v, omega):
    """The world's substep written with plain body attributes only (no batched calls)."""
    h = world.h
    for _ in range(world.substeps):
        for i, (body, control) in enumerate(zip(world.bodies, world.controls)):
            half = omega[i] * 0.5 * h
            mid = body.angle + body.angular_velocity * h + half
            chord = v[i] * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
            control.velocity = (chord * math.cos(mid), chord * math.sin(mid))
            control.angular_velocity = omega[i]
        world.space.step(h)


@pytest.mark.parametrize("substeps", [1, 3])
def test_batched_world_step_equals_the_attribute_version_bit_for_bit(substeps):
    poses = [(0.0, 0.0, 0.0), (-0.3, 0.05, 0.2), (0.3, -0.04, 3.0)]  # they will collide
    fast = PymunkWorld(ROBOT, 3, 0.05, substeps, arena=0.6, walls=True)
    slow = PymunkWorld(ROBOT, 3, 0.05, substeps, arena=0.6, walls=True)
    fast.reset(poses)
    slow.reset(poses)
    rng = np.random.default_rng(0)
    for _ in range(300):
        v = rng.uniform(-0.5, 0.5, 3).tolist()
        w = rng.uniform(-6, 6, 3).tolist()
        fast.step(v, w)
        attribute_reference_step(slow, v, w)
        for i, body in enumerate(slow.bodies):
            assert (fast.x[i], fast.y[i], fast.theta[i]) == (body.position.x, body.position.y, body.angle)


@pytest.mark.parametrize("version", ["6.9.0", "8.0.0", "8.1.2", "7", "dev", ""])
def test_a_pymunk_outside_the_tested_range_is_refused_with_a_clear_message(version, monkeypatch):
    import pymunk

    from formation_env.worlds import physics

    assert physics.pymunk_problem(pymunk.version) is None  # the installed one is in range
    monkeypatch.setattr(pymunk, "version", version)
    problem = physics.pymunk_problem(version)
    assert problem is not None and f"found pymunk {version}" in problem and "<8.0" in problem
    with pytest.raises(RuntimeError, match="pymunk world needs pymunk >= 7.0, < 8.0"):
        leader_follower_v0.parallel_env(dynamics="pymunk")
    leader_follower_v0.parallel_env(dynamics="kinematic").reset(seed=0)  # needs no private pymunk


@pytest.mark.parametrize("version", ["7.0.0", "7.4.0", "7.10.1"])
def test_every_pymunk_7_is_accepted(version):
    from formation_env.worlds import physics

    assert physics.pymunk_problem(version) is None
