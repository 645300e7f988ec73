"""Leader programs keep their declared bounds and are seeded from the env."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import leader_follower_v0
from formation_env.leaders import PROGRAMS, Circle, External, FigureEight, RandomSmooth, StopAndGo, Waypoints


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(sorted(PROGRAMS)), st.lists(st.floats(0, 600), min_size=1, max_size=30), st.integers(0, 2**32))
def test_programs_stay_within_their_declared_bounds(name, times, seed):
    program = PROGRAMS[name]()
    program.reset(np.random.default_rng(seed))
    for t in times:
        v, w = program(t, (0.3, -0.2, 1.0))
        assert abs(v) <= program.v_bound + 1e-12 and abs(w) <= program.omega_bound + 1e-12


def test_random_program_is_seeded_smooth_and_varied():
    a, b, c = RandomSmooth(), RandomSmooth(), RandomSmooth()
    a.reset(np.random.default_rng(5))
    b.reset(np.random.default_rng(5))
    c.reset(np.random.default_rng(6))
    ts = np.arange(0, 60, 0.05)
    ua = np.array([a(t, None) for t in ts])
    assert np.array_equal(ua, [b(t, None) for t in ts])
    assert not np.array_equal(ua, [c(t, None) for t in ts])
    # smooth: the largest change per step is bounded by amplitude × 2π f_max × dt
    jumps = np.abs(np.diff(ua, axis=0)).max(axis=0)
    assert jumps[0] <= a.v_amp * 2 * math.pi * a.f_max * 0.05 + 1e-12
    assert jumps[1] <= a.omega_amp * 2 * math.pi * a.f_max * 0.05 + 1e-12
    assert ua[:, 1].std() > 0.05 and ua[:, 0].std() > 0.005


def test_env_seeds_the_random_leader():
    def leader_path(seed):
        env = leader_follower_v0.parallel_env(leader="random", dynamics="kinematic", max_cycles=100)
        env.reset(seed=seed)
        while env.agents:
            env.step({a: np.zeros(2, np.float32) for a in env.agents})
        return env.unwrapped.poses()[0]

    assert leader_path(1) == leader_path(1) != leader_path(2)


def test_circle_leader_closes_its_circle():
    env = leader_follower_v0.parallel_env(leader=Circle(v=0.2, radius=0.5), dynamics="kinematic",
                                          formation="column", max_cycles=int(round(2 * math.pi * 0.5 / 0.2 / 0.05)))
    env.reset(seed=0)
    xs = []
    while env.agents:
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
        xs.append(env.unwrapped.poses()[0][:2])
    xs = np.array(xs)
    assert len(xs) == 314
    assert np.abs(xs[:, 1]).max() == pytest.approx(1.0, abs=0.01)  # diameter 1 m, to the left
    assert np.hypot(*xs[-1]) < 0.02  # lag delays the start by a few centimetres at most


def test_figure8_and_stop_and_go_shapes():
    f = FigureEight(v=0.1, radius=0.5)
    assert f(0.1, None)[1] > 0 and f(f.lap + 0.1, None)[1] < 0 and f(2 * f.lap + 0.1, None)[1] > 0
    s = StopAndGo(go=2.0, stop=1.0)
    assert s(1.0, None)[0] > 0 and s(2.5, None) == (0.0, 0.0) and s(3.5, None)[0] > 0


def test_waypoints_leader_visits_its_points():
    pts = [(1.0, 0.0), (1.0, 1.0)]
    env = leader_follower_v0.parallel_env(
        leader=Waypoints(pts, v=0.2, omega_max=1.0, loop=False), dynamics="kinematic", max_cycles=600,
        formation="column",
    )
    env.reset(seed=0)
    visited = [False, False]
    while env.agents:
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
        x, y, _ = env.unwrapped.poses()[0]
        for i, p in enumerate(pts):
            visited[i] |= math.dist((x, y), p) < 0.1
    assert visited == [True, True]
    assert env.unwrapped.leader_input_sup["v"] == pytest.approx(0.2)


def test_external_leader_takes_set_input_and_checks_it():
    env = leader_follower_v0.parallel_env(leader="external", dynamics="kinematic", robot=None)
    env.reset(seed=0)
    env.unwrapped.set_leader_input(0.1, 0.5)
    _, _, _, _, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert infos["follower_1"]["leader_input"] == (0.1, 0.5)
    assert env.unwrapped.leader_input_sup == {"v": 0.1, "omega": 0.5, "norm": pytest.approx(math.hypot(0.1, 0.5))}
    with pytest.raises(ValueError, match="bounds"):
        env.unwrapped.set_leader_input(5.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        env.unwrapped.set_leader_input(math.nan, 0.0)
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert infos["follower_1"]["leader_input"] == (0.0, 0.0)  # reset clears the input


def test_set_leader_input_needs_an_external_leader():
    env = leader_follower_v0.parallel_env(leader="circle")
    with pytest.raises(RuntimeError, match="external"):
        env.unwrapped.set_leader_input(0.1, 0.0)


def test_callable_leader():
    env = leader_follower_v0.parallel_env(leader=lambda t: (0.1, 0.0 if t < 1 else 0.2), dynamics="kinematic")
    env.reset(seed=0)
    for _ in range(30):
        *_, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert infos["follower_1"]["leader_input"] == (0.1, 0.2)
    assert isinstance(External().reset(None), type(None))


@pytest.mark.parametrize("loop", [True, False])
@pytest.mark.parametrize("points", [[(0.0, 0.0)], [(0.0, 0.0), (0.05, 0.0)], [(0.02, 0.0), (0.0, 0.03), (0.0, 0.0)]])
def test_waypoints_all_within_tolerance_hold_the_leader_still(points, loop):
    """One waypoint on a loop (or all within tolerance of the leader) used to spin forever."""
    program = Waypoints(points=points, loop=loop)
    assert program(0.0, (0.0, 0.0, 0.0)) == (0.0, 0.0)
    env = leader_follower_v0.parallel_env(leader=Waypoints(points=points, loop=loop), max_cycles=5)
    env.reset(seed=0)
    while env.agents:
        *_, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        assert infos["follower_1"]["leader_input"] == (0.0, 0.0)


@settings(max_examples=60, deadline=None)
@given(
    points=st.lists(st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), min_size=1, max_size=5),
    pose=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-math.pi, math.pi)),
    tolerance=st.floats(0.01, 1.0),
    loop=st.booleans(),
)
def test_waypoints_answer_at_once_and_within_bounds_anywhere(points, pose, tolerance, loop):
    program = Waypoints(points=points, tolerance=tolerance, loop=loop)
    for t in range(3):
        v, w = program(float(t), pose)
        assert abs(v) <= program.v_bound and abs(w) <= program.omega_bound


def test_one_program_object_in_two_envs_drives_each_env_on_its_own():
    program = Waypoints()
    a = leader_follower_v0.parallel_env(leader=program, max_cycles=400)
    b = leader_follower_v0.parallel_env(leader=program, max_cycles=400)
    assert a.unwrapped.leader is not program and a.unwrapped.leader is not b.unwrapped.leader
    a.reset(seed=0)
    b.reset(seed=0)
    zero = np.zeros(2, np.float32)
    while a.agents:
        a.step({k: zero for k in a.agents})
        b.step({k: zero for k in b.agents})
        assert a.poses()[0] == b.poses()[0]  # the same program, run twice, not once shared
    assert math.hypot(*a.poses()[0][:2]) > 1.0  # the leader did leave the origin


def test_a_callable_leader_returning_junk_is_a_value_error():
    env = leader_follower_v0.parallel_env(leader=lambda t: ("fast", None))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="two real numbers"):
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
