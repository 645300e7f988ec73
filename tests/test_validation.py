"""Every keyword is validated; bad actions are rejected without touching the env."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formation_env import FollowerSpec, FormationSpec, RobotParams, leader_follower_v0
from formation_env.leaders import Circle
from formation_env.validation import flag, integer


def make(**kwargs):
    return leader_follower_v0.parallel_env(**kwargs)


def test_unknown_keyword_is_a_type_error_naming_it():
    with pytest.raises(TypeError, match="formaton"):
        make(formaton="triangle")
    with pytest.raises(TypeError, match="speed"):
        leader_follower_v0.env(speed=3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"formation": "hexagon"}, "triangle"),
        ({"formation": 3}, "FormationSpec"),
        ({"leader": "teleport"}, "circle"),
        ({"leader": 5}, "LeaderProgram"),
        ({"leader": Circle(v=2.0)}, "limits"),
        ({"init": "nowhere"}, "formation"),
        ({"init": "paper_outside", "formation": "wedge"}, "triangle"),
        ({"robot": "3pi"}, "RobotParams"),
        ({"dynamics": "mujoco"}, "kinematic"),
        ({"max_cycles": 0}, "max_cycles"),
        ({"max_cycles": 2.5}, "integer"),
        ({"dt": -0.1}, "dt"),
        ({"dt": math.nan}, "finite"),
        ({"physics_substeps": 0}, "physics_substeps"),
        ({"dt": 0.2, "physics_substeps": 3}, "pass through each other; use physics_substeps ≥ 4"),
        ({"arena": -1.0}, "arena"),
        ({"arena": 0.3}, "fit"),
        ({"walls": True, "arena": None}, "arena"),
        ({"walls": "yes"}, "True or False"),
        ({"pose_noise": -0.1}, "pose_noise"),
        ({"heading_noise": math.inf}, "finite"),
        ({"latency": -1}, "latency"),
        ({"error_scale": 0.0}, "error_scale"),
        ({"collision_penalty": -1.0}, "collision_penalty"),
        ({"terminate_on_collision": 1}, "True or False"),
        ({"render_mode": "ascii"}, "rgb_array"),
        ({"robot": RobotParams(body_radius=0.3)}, "overlap in formation"),
    ],
)
def test_bad_values_are_value_errors_saying_what_is_allowed(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make(**kwargs)


def test_bad_robot_parameters_are_rejected():
    with pytest.raises(ValueError, match="wheel_base"):
        RobotParams(wheel_base=0.0)
    with pytest.raises(ValueError, match="motor_lag"):
        RobotParams(motor_lag=-1.0)
    with pytest.raises(ValueError, match="dead_band"):
        RobotParams(dead_band=1.0)
    with pytest.raises(ValueError, match="mass"):
        RobotParams(mass=math.nan)


def test_a_formation_the_robots_overlap_in_is_rejected():
    spec = FormationSpec([FollowerSpec((0,), (-0.5, 0.0)), FollowerSpec((0,), (-0.5, 0.05))])
    with pytest.raises(ValueError, match="robots 1 and 2 overlap"):
        make(formation=spec)


def test_init_callable_results_are_validated():
    with pytest.raises(ValueError, match="3 poses"):
        make(init=lambda rng, f, r: [(0, 0, 0)]).reset(seed=0)
    with pytest.raises(ValueError, match="overlap"):
        make(init=lambda rng, f, r: [(0, 0, 0), (0.01, 0, 0), (-1, 0, 0)]).reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        make(init=lambda rng, f, r: [(0, 0, 0), (math.nan, 0, 0), (-1, 0, 0)]).reset(seed=0)


BAD_ACTIONS = [
    (np.array([np.nan, 0.0], np.float32), "not finite"),
    (np.array([0.1, np.inf]), "not finite"),
    (np.zeros(3, np.float32), "shape"),
    (np.zeros((2, 1)), "shape"),
    ([0.1], "shape"),
    ("go", "numeric"),
    (np.array(["a", "b"]), "numeric"),
    (None, "numeric"),
    ([[0.1, 0.2], [0.3]], "2 numbers"),
]


@pytest.mark.parametrize("bad, message", BAD_ACTIONS)
def test_bad_actions_are_rejected_naming_the_agent_and_change_nothing(bad, message):
    env = make(leader="random", init="random")
    good = make(leader="random", init="random")
    env.reset(seed=3)
    good.reset(seed=3)
    ok = {a: np.array([0.2, 0.5], np.float32) for a in env.possible_agents}
    for _ in range(5):
        env.step(ok)
        good.step(ok)
    before = env.state().copy()
    with pytest.raises(ValueError, match=rf"follower_2.*{message}|{message}.*follower_2"):
        env.step({"follower_1": ok["follower_1"], "follower_2": bad})
    assert env.state().tobytes() == before.tobytes()
    assert env.unwrapped.cycle == 5
    # the env keeps working, exactly as if the bad call never happened
    for _ in range(5):
        a = env.step(ok)
        b = good.step(ok)
    assert env.state().tobytes() == good.state().tobytes()
    assert a[1] == b[1]


def test_missing_and_unknown_agents_are_rejected():
    env = make()
    env.reset(seed=0)
    zero = np.zeros(2, np.float32)
    with pytest.raises(ValueError, match="missing.*follower_2"):
        env.step({"follower_1": zero})
    with pytest.raises(ValueError, match="unknown.*follower_7"):
        env.step({"follower_1": zero, "follower_2": zero, "follower_7": zero})
    with pytest.raises(ValueError, match="dict"):
        env.step([zero, zero])
    env.step({"follower_1": zero, "follower_2": zero})
    assert env.unwrapped.cycle == 1


def test_out_of_range_actions_are_clipped_to_the_box():
    env, ref = make(), make()
    env.reset(seed=0)
    ref.reset(seed=0)
    high = env.action_space("follower_1").high
    obs, *_ = env.step({a: np.array([10.0, -100.0]) for a in env.agents})
    obs_ref, *_ = ref.step({a: np.array([high[0], -high[1]], np.float32) for a in ref.agents})
    assert env.state().tobytes() == ref.state().tobytes()
    assert obs["follower_1"][14:].tolist() == pytest.approx([high[0], -high[1]])


def test_integer_and_list_actions_are_accepted():
    env = make()
    env.reset(seed=0)
    env.step({"follower_1": [0, 1], "follower_2": (0.1, -0.2)})
    assert env.unwrapped.cycle == 1


def test_stepping_a_finished_episode_asks_for_reset():
    env = make(max_cycles=1)
    env.reset(seed=0)
    env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_leader_breaking_its_declared_bounds_is_reported():
    from formation_env.leaders import FromCallable

    env = make(leader=FromCallable(lambda t: (0.4, 0.0), v_bound=0.2, omega_bound=0.1))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="declared bounds"):
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
    env = make(leader=lambda t: (math.nan, 0.0))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite"):
        env.step({a: np.zeros(2, np.float32) for a in env.agents})


@pytest.mark.parametrize("bad", [True, False, 2.0, 1.5, "3", None, np.float64(2.0), np.bool_(True), [1]])
def test_integer_refuses_what_is_not_an_integer_naming_it(bad):
    with pytest.raises(ValueError, match="^steps must be an integer"):
        integer("steps", bad, minimum=0)


@given(st.integers(-10**6, 10**6), st.integers(-100, 100), st.integers(0, 200))
def test_integer_accepts_exactly_the_integers_in_range(value, lo, width):
    hi = lo + width
    if lo <= value <= hi:
        assert integer("k", np.int64(value), minimum=lo, maximum=hi) == value
    else:
        with pytest.raises(ValueError, match="^k must be an integer [≥≤]"):
            integer("k", value, minimum=lo, maximum=hi)


@pytest.mark.parametrize("bad", [0, 1, "True", None, 1.0])
def test_flag_takes_only_true_or_false(bad):
    with pytest.raises(ValueError, match="^walls must be True or False"):
        flag("walls", bad)
    assert flag("walls", np.bool_(True)) is True
