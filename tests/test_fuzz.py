"""Fuzzing the env the way a careless user would: random configurations and action streams.

Valid input never crashes, never yields a NaN and never leaves the spaces;
invalid input always raises the documented ``ValueError`` (``TypeError`` for an
unknown keyword) and leaves the env exactly as it was: a twin env that never saw
the bad input stays bit-identical to it.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from baselines import POLICIES
from formation_env import RobotParams, leader_follower_v0
from formation_env.formation import PRESETS, preset
from formation_env.leaders import LEADERS as LEADER_PROGRAMS
from formation_env.recipe import Recipe
from formation_env.starts import INITS as STARTS
from formation_env.starts import check_init_name
from formation_env.worlds import WORLDS

#: examples per fuzz test: bounded in CI; ``FUZZ_EXAMPLES=2000 pytest tests/test_fuzz.py`` digs deeper
FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

#: every registered leader program, start and world (read from the registries, never listed by hand)
LEADERS = LEADER_PROGRAMS.names()
INITS = STARTS.names()


@st.composite
def valid_configs(draw) -> dict:
    formation = draw(st.sampled_from(list(PRESETS)))
    init = draw(st.sampled_from(INITS))
    try:
        check_init_name(init, preset(formation))
    except ValueError:  # the paper's starts need the triangle
        init = "formation"
    arena = draw(st.one_of(st.none(), st.floats(3.0, 20.0)))
    dynamics = draw(st.sampled_from(WORLDS.names()))
    dt = draw(st.floats(0.01, 0.2))
    config = {
        "formation": formation,
        "leader": draw(st.sampled_from(LEADERS)),
        "init": init,
        "dynamics": dynamics,
        "max_cycles": draw(st.integers(1, 40)),
        "dt": dt,
        "physics_substeps": draw(st.integers(1, 8)) if dynamics == "kinematic" else None,
        "arena": arena,
        "walls": arena is not None and dynamics == "pymunk" and draw(st.booleans()),
        "pose_noise": draw(st.sampled_from((0.0, 0.0, 0.003, 0.05))),
        "heading_noise": draw(st.sampled_from((0.0, 0.0, 0.01, 0.2))),
        "latency": draw(st.integers(0, 3)),
        "error_scale": draw(st.floats(0.01, 10.0)),
        "effort_weight": draw(st.floats(0.0, 10.0)),
        "collision_penalty": draw(st.floats(0.0, 1000.0)),
        "terminate_on_collision": draw(st.booleans()),
        "robot": RobotParams(v_max=draw(st.floats(0.3, 0.5)), omega_max=draw(st.floats(1.5, 6.0))),
    }
    if dynamics == "pymunk":  # substeps of at most 0.05 s
        config["physics_substeps"] = draw(st.integers(max(1, math.ceil(dt / 0.05 - 1e-9)), 8))
    return config


#: every kind of number and non-number a robot command may arrive as
finite = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)
FLOAT32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
FLOAT16 = st.floats(width=16, allow_nan=False, allow_infinity=False)
valid_actions = st.one_of(
    st.tuples(finite, finite).map(lambda a: np.array(a, dtype=np.float64)),
    st.tuples(FLOAT32, FLOAT32).map(
        lambda a: np.array(a, dtype=np.float32)
    ),
    st.tuples(finite, finite).map(list),
    st.tuples(st.integers(-10**6, 10**6), st.integers(-10**6, 10**6)),
    st.tuples(FLOAT16, FLOAT16).map(lambda a: np.array(a, dtype=np.float16)),
)
bad_number = st.sampled_from((math.nan, math.inf, -math.inf))
invalid_actions = st.one_of(
    st.tuples(bad_number, finite).map(np.array),
    st.tuples(finite, bad_number).map(list),
    st.lists(finite, min_size=0, max_size=5).filter(lambda a: len(a) != 2).map(np.array),
    st.just(np.zeros((1, 2))),
    st.just(np.zeros((2, 1))),
    st.just(np.float64(0.3)),
    st.just(None),
    st.just("fast"),
    st.just(["0.1", "0.2"]),
    st.just(np.array([True, False])),
    st.just(np.array([1 + 2j, 0j])),
    st.just(np.array(["a", "b"])),
    st.just([[0.1], [0.2, 0.3]]),
    st.just({"v": 0.1, "omega": 0.0}),
)


def _assert_sane(env, obs, rewards=None, infos=None) -> None:
    """Observations inside their space, every number finite."""
    for agent, o in obs.items():
        space = env.observation_space(agent)
        assert o.dtype == np.float32 and o.shape == space.shape
        assert np.all(np.isfinite(o)), (agent, o)
        assert space.contains(o), (agent, o)
    for r in (rewards or {}).values():
        assert isinstance(r, float) and math.isfinite(r)
    for info in (infos or {}).values():
        for key in ("local_error", "global_error", "min_center_distance", "time"):
            assert math.isfinite(info[key]), (key, info[key])
        assert all(math.isfinite(x) for x in info["chart_error"])
        assert all(math.isfinite(x) for pair in info["parent_velocities"] for x in pair)
    state = env.state()
    assert np.all(np.isfinite(state)) and env.state_space.contains(state)


@FUZZ
@given(config=valid_configs(), seed=st.integers(0, 2**32 - 1), data=st.data())
def test_valid_configurations_and_actions_never_crash_nan_or_leave_the_spaces(config, seed, data):
    neighbours = data.draw(st.sampled_from((0, 0, 1, 3, 9)), label="neighbours")
    env = leader_follower_v0.parallel_env(**config, neighbours=neighbours)
    obs, infos = env.reset(seed=seed)
    _assert_sane(env, obs, infos=infos)
    n_other = len(env.possible_agents)  # the other robots each follower can see: n − 1
    for o in obs.values():  # slots filled up to the other robots there are, nearest first
        assert o[16::3].tolist() == [1.0] * min(neighbours, n_other) + [0.0] * max(0, neighbours - n_other)
        xs, ys = o[17::3][: min(neighbours, n_other)], o[18::3][: min(neighbours, n_other)]
        if not (np.abs(np.concatenate((xs, ys))) >= env._observer.bound).any():  # none clipped
            assert np.all(np.diff(np.hypot(xs, ys)) >= -1e-6), (xs, ys)  # rotation keeps distances
    steps = 0
    while env.agents:
        if config["leader"] == "external" and data.draw(st.booleans()):
            v_max, w_max = env.unwrapped.leader.v_bound, env.unwrapped.leader.omega_bound
            env.set_leader_input(data.draw(st.floats(-v_max, v_max)), data.draw(st.floats(-w_max, w_max)))
        actions = {agent: data.draw(valid_actions) for agent in env.agents}
        obs, rewards, terms, truncs, infos = env.step(actions)
        steps += 1
        _assert_sane(env, obs, rewards, infos)
        assert set(terms) == set(truncs) == set(obs)
        assert all(type(t) is bool for t in (*terms.values(), *truncs.values()))
    assert 1 <= steps <= config["max_cycles"]
    env.close()


def _twins(**kwargs):
    a, b = leader_follower_v0.parallel_env(**kwargs), leader_follower_v0.parallel_env(**kwargs)
    a.reset(seed=7)
    b.reset(seed=7)
    return a, b


def _same(a, b) -> None:
    assert a.poses() == b.poses() and a.cycle == b.cycle and a.agents == b.agents
    assert np.array_equal(a.state(), b.state())


@FUZZ
@given(stream=st.lists(st.tuples(st.booleans(), st.integers(0, 1), st.data()), min_size=1, max_size=25))
def test_a_bad_action_is_a_value_error_and_leaves_the_env_as_it_was(stream):
    env, twin = _twins(init="random", leader="random", max_cycles=1000)
    zero = np.zeros(2, dtype=np.float32)
    for bad, which, data in stream:
        good = {agent: data.draw(valid_actions) for agent in env.agents}
        if bad:
            actions = dict(good)
            actions[env.agents[which]] = data.draw(invalid_actions)
            with pytest.raises(ValueError, match=env.agents[which]):
                env.step(actions)
            _same(env, twin)
        else:
            out = env.step(good)
            again = twin.step(good)
            assert out[0].keys() == again[0].keys()
            for agent in out[0]:
                assert np.array_equal(out[0][agent], again[0][agent])
                assert out[1][agent] == again[1][agent]
            _same(env, twin)
    env.step({agent: zero for agent in env.agents})  # still usable


@pytest.mark.parametrize(
    "actions, message",
    [
        ({}, "missing actions"),
        ({"follower_1": np.zeros(2)}, "missing actions for \\['follower_2'\\]"),
        ({"follower_1": np.zeros(2), "follower_2": np.zeros(2), "leader": np.zeros(2)}, "unknown"),
        ({"follower_1": np.zeros(2), "follower_2": np.zeros(2), 3: np.zeros(2)}, "unknown"),
        ([np.zeros(2), np.zeros(2)], "dict"),
        (np.zeros((2, 2)), "dict"),
        (None, "dict"),
    ],
)
def test_wrong_keys_or_containers_are_value_errors_and_leave_the_env_as_it_was(actions, message):
    env, twin = _twins()
    with pytest.raises(ValueError, match=message):
        env.step(actions)
    _same(env, twin)
    good = {agent: np.array([0.1, 0.5], dtype=np.float32) for agent in env.agents}
    env.step(good)
    twin.step(good)
    _same(env, twin)


BAD_KWARGS = {
    "formation": ["hexagon", 3, None, ""],
    "leader": ["teleport", 5, None],
    "init": ["nowhere", 7],
    "robot": ["3pi", 1.0],
    "dynamics": ["mujoco", None, 1],
    "max_cycles": [0, -5, 2.5, math.nan, "10", True, 10**30 + 0.5],
    "dt": [0.0, -0.1, math.nan, math.inf, "0.05", None, True, 30.0, 1e-9],
    "physics_substeps": [0, -1, 1.5, "5", None, False, 10**9],
    "arena": [0.0, -1.0, math.nan, math.inf, "8", 0.3, 1e300],
    "walls": ["yes", 1, None],
    "pose_noise": [-0.1, math.nan, math.inf, "0", None, 1e308],
    "heading_noise": [-1e-9, math.inf, [0.1], 1e308],
    "latency": [-1, 0.5, "2", None, True, 10**12],
    "neighbours": [-1, 2.0, "3", None, True, [3]],
    "error_scale": [0.0, -1.0, math.nan, None, 1e-160, 1e-200, 1e300],
    "effort_weight": [-1.0, math.inf, "x", 1e308],
    "collision_penalty": [-1.0, math.nan, math.inf, 1e308],
    "terminate_on_collision": [1, "no", None],
    "render_mode": ["ascii", 3],
}


@FUZZ
@given(data=st.data())
def test_a_bad_keyword_value_is_a_value_error_naming_it(data):
    name = data.draw(st.sampled_from(sorted(BAD_KWARGS)))
    value = data.draw(st.sampled_from(BAD_KWARGS[name]))
    others = {k: v for k, v in data.draw(valid_configs()).items() if k != name and k not in ("walls",)}
    if name == "arena":
        others["walls"] = False
    with pytest.raises(ValueError) as err:
        leader_follower_v0.parallel_env(**others, **{name: value})
    text = str(err.value).lower()
    assert name.replace("_", " ") in text.replace("_", " ") or name in text or "fit" in text or "must" in text


@FUZZ
@given(name=st.text(min_size=1, max_size=12).filter(lambda s: s.isidentifier() and s not in {*BAD_KWARGS, "robot"}))
def test_an_unknown_keyword_is_a_type_error_naming_it(name):
    with pytest.raises(TypeError, match=name):
        leader_follower_v0.parallel_env(**{name: 1})


BAD_POSES = [
    [(0.0, 0.0, 0.0)],
    [(0.0, 0.0, 0.0), (math.nan, 0.0, 0.0), (0.0, 1.0, 0.0)],
    [(0.0, 0.0, 0.0), (1.0, 0.0, math.inf), (0.0, 1.0, 0.0)],
    [(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)],
    [(0.0, 0.0, 0.0)] * 3,
    "abc",
    None,
    [(0.0, 0.0, 0.0), ("a", 0.0, 0.0), (0.0, 1.0, 0.0)],
    [(0.0, 0.0, 0.0), (20.0, 0.0, 0.0), (0.0, 1.0, 0.0)],  # outside the arena
    {"a": 1},
    object(),
    [(0.0, 0.0, 0.0), (1.0 + 2j, 0.0, 0.0), (0.0, 1.0, 0.0)],
    np.array([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)], dtype=complex),
    [(0.0, 0.0, 0.0), (1.0, None, 0.0), (0.0, 1.0, 0.0)],
    [(0.0, 0.0, 0.0), {"x": 1.0}, (0.0, 1.0, 0.0)],
    [(False, False, False), (True, False, False), (False, True, False)],
]


@pytest.mark.parametrize("poses", BAD_POSES, ids=range(len(BAD_POSES)))
def test_bad_reset_poses_are_value_errors_and_the_episode_goes_on_untouched(poses):
    env, twin = _twins(init="random")
    good = {agent: np.array([0.2, -1.0], dtype=np.float32) for agent in env.agents}
    env.step(good)
    twin.step(good)
    with pytest.raises(ValueError):
        env.reset(options={"poses": poses})
    _same(env, twin)
    env.step(good)
    twin.step(good)
    _same(env, twin)
    env.reset()  # the next reset draws what the twin's draws: the failed one consumed nothing
    twin.reset()
    _same(env, twin)


@pytest.mark.parametrize("seed", [-1, 1.5, "7", True, [1, 2], math.nan])
def test_a_bad_seed_is_a_value_error_and_changes_nothing(seed):
    env, twin = _twins(init="random", leader="random")
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=seed)
    _same(env, twin)
    env.reset()
    twin.reset()
    _same(env, twin)


@pytest.mark.parametrize("options", [[("init", "random")], "poses", 3])
def test_options_that_are_not_a_dict_are_a_value_error(options):
    env, twin = _twins()
    with pytest.raises(ValueError, match="options"):
        env.reset(options=options)
    _same(env, twin)


@FUZZ
@given(v=st.one_of(finite, bad_number), omega=st.one_of(finite, bad_number))
def test_the_external_leader_input_is_checked(v, omega):
    env = leader_follower_v0.parallel_env(leader="external")
    env.reset(seed=0)
    program = env.unwrapped.leader
    ok = math.isfinite(v) and math.isfinite(omega) and abs(v) <= program.v_bound and abs(omega) <= program.omega_bound
    if ok:
        env.set_leader_input(v, omega)
        _, _, _, _, infos = env.step({a: np.zeros(2, dtype=np.float32) for a in env.agents})
        assert infos["follower_1"]["leader_input"] == (v, omega)
    else:
        before = env.poses()
        with pytest.raises(ValueError):
            env.set_leader_input(v, omega)
        assert env.poses() == before
        _, _, _, _, infos = env.step({a: np.zeros(2, dtype=np.float32) for a in env.agents})
        assert infos["follower_1"]["leader_input"] == (0.0, 0.0)


@FUZZ
@given(stream=st.lists(st.tuples(st.booleans(), st.data()), min_size=1, max_size=20))
def test_the_aec_form_rejects_a_bad_action_at_once_and_stays_usable(stream):
    """In the AEC form a bad action raises on the ``step`` that brings it, naming its agent,
    and nothing of it is kept: the cycle continues as if it had not been sent."""
    env, twin = leader_follower_v0.env(), leader_follower_v0.env()
    env.reset(seed=3)
    twin.reset(seed=3)
    for bad, data in stream:
        if not env.agents:
            break
        agent = env.agent_selection
        assert twin.agent_selection == agent
        if bad:
            with pytest.raises(ValueError, match=agent):
                env.step(data.draw(invalid_actions))
            assert env.agent_selection == agent
        else:
            action = data.draw(valid_actions)
            env.step(action)
            twin.step(action)
    assert np.array_equal(env.state(), twin.state())
    assert env.agent_selection == twin.agent_selection


@st.composite
def formations(draw):
    """Random formations of 1–4 followers: mostly well-formed (parents of higher rank, desired
    points 0.2–1.5 m from the leader), now and then with bad parents or a non-finite point."""
    n = draw(st.integers(1, 4))
    followers = []
    for k in range(1, n + 1):
        if draw(st.integers(0, 9)):
            parents = draw(st.lists(st.integers(0, k - 1), min_size=1, max_size=min(2, k), unique=True))
        else:
            parents = draw(st.lists(st.integers(-1, n + 1), min_size=0, max_size=3))
        r, angle = draw(st.floats(0.2, 1.5)), draw(st.floats(-math.pi, math.pi))
        point = (r * math.cos(angle), r * math.sin(angle))
        if not draw(st.integers(0, 19)):
            point = (draw(bad_number), point[1])
        followers.append((tuple(parents), point))
    return followers


@FUZZ
@given(followers=formations(), seed=st.integers(0, 2**32 - 1))
def test_a_random_formation_is_either_rejected_with_a_value_error_or_runs_cleanly(followers, seed):
    from formation_env import FollowerSpec, FormationSpec

    try:
        spec = FormationSpec(tuple(FollowerSpec(parents, point) for parents, point in followers))
        env = leader_follower_v0.parallel_env(formation=spec, init="random", max_cycles=20, dynamics="kinematic")
    except ValueError as err:
        assert str(err)
        return
    event("formation accepted")
    obs, infos = env.reset(seed=seed)
    _assert_sane(env, obs, infos=infos)
    while env.agents:
        obs, rewards, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        _assert_sane(env, obs, rewards, infos)


#: every registered policy that reads its observations (zero and random do not)
READING_POLICIES = tuple(name for name in POLICIES if name not in ("zero", "random"))
bad_observations = st.one_of(
    st.tuples(st.integers(0, 24), bad_number),
    st.sampled_from(("short", "long", "matrix", "strings", "complex")),
)


@FUZZ
@given(name=st.sampled_from(READING_POLICIES), which=st.integers(0, 1), bad=bad_observations, seed=st.integers(0, 99))
def test_policies_that_read_observations_reject_bad_ones_naming_the_follower(name, which, bad, seed):
    from baselines import make_policy, policy_neighbours

    env = leader_follower_v0.parallel_env(init="random", neighbours=policy_neighbours(name))
    obs, infos = env.reset(seed=seed)
    policy = make_policy(name, env)
    agent = env.agents[which]
    o = obs[agent].copy()
    if isinstance(bad, tuple):
        o[bad[0] % o.size] = bad[1]  # a filtered policy's observation has neighbour slots too
    else:
        o = {"short": o[:5], "long": np.concatenate([o, o]), "matrix": o.reshape(-1, 1)[: 16].reshape(4, 4),
             "strings": o.astype(str), "complex": o.astype(complex)}[bad]
    with pytest.raises(ValueError, match=agent):
        policy({**obs, agent: o}, infos)
    actions = policy(obs, infos)  # still usable, and its commands are finite
    assert all(np.all(np.isfinite(a)) for a in actions.values())


#: numbers from the tiny to the huge, for parameters a user may set to anything
def _magnitudes(low: float, high: float) -> st.SearchStrategy[float]:
    """Floats in ``[low, high]`` (the allowed range), its ends and powers of ten inside it;
    values outside are refused, as ``BAD_KWARGS`` and ``tests/test_robot.py`` test."""
    extremes = [v for v in (1e-300, 1e-160, 1e-9, 1e-6, 1e-3, 1e3, 1e6, 1e9, 1e100, 1e300) if low <= v <= high]
    return st.one_of(st.floats(low, high), st.sampled_from([low, high, *extremes]))


@st.composite
def extreme_configs(draw) -> dict:
    """Configurations far outside the usual ones: small arenas (< 3 m), tiny and huge reward
    weights, noise, latency, periods and robot parameters. The env must refuse them up front or
    run them cleanly; it may not crash later, hang or yield a NaN or an infinity."""
    config = draw(valid_configs())
    config["init"] = draw(st.sampled_from(("formation", "random", "random", config["init"])))
    config["arena"] = draw(st.one_of(st.none(), st.floats(0.2, 3.0), _magnitudes(0.2, 50.0)))
    config["walls"] = config["arena"] is not None and config["dynamics"] == "pymunk" and draw(st.booleans())
    config["dt"] = draw(_magnitudes(1e-4, 1.0))
    config["physics_substeps"] = draw(st.integers(1, 30))
    config["max_cycles"] = draw(st.integers(1, 15))
    config["pose_noise"] = draw(st.one_of(st.just(0.0), _magnitudes(0.0, 10.0)))
    config["heading_noise"] = draw(st.one_of(st.just(0.0), _magnitudes(0.0, 7.0)))
    config["latency"] = draw(st.one_of(st.integers(0, 5), st.just(1000)))
    config["neighbours"] = draw(st.sampled_from((0, 2, 50)))
    config["error_scale"] = draw(_magnitudes(1e-6, 1e3))
    config["effort_weight"] = draw(st.one_of(st.just(0.0), _magnitudes(0.0, 1e9)))
    config["collision_penalty"] = draw(st.one_of(st.just(0.0), _magnitudes(0.0, 1e9)))
    config["robot"] = {
        "v_max": draw(_magnitudes(0.01, 100.0)),
        "omega_max": draw(_magnitudes(0.01, 1000.0)),
        "wheel_speed_max": draw(st.one_of(st.just(0.5), _magnitudes(0.05, 100.0))),
        "motor_lag": draw(st.one_of(st.just(0.05), _magnitudes(0.0, 100.0))),
    }
    if config["leader"] in ("circle", "figure8", "stop_and_go", "random", "waypoints", "external"):
        config["leader"] = "straight"  # their default speeds may exceed a tiny v_max: a ValueError, tested above
    return config


@FUZZ
@given(config=extreme_configs(), seeds=st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=4), data=st.data())
def test_an_extreme_configuration_is_refused_up_front_or_runs_cleanly(config, seeds, data):
    try:
        config["robot"] = RobotParams(**config["robot"])
        env = leader_follower_v0.parallel_env(**config)
    except ValueError as err:  # refused up front, saying why
        named = [*config, "RobotParams", "physics_substeps", "leader program"]
        assert any(name in str(err) for name in named), err
        event("refused")
        return
    event("accepted")
    extreme = st.one_of(valid_actions, st.sampled_from(((1e300, -1e300), (-1e300, 1e300))))
    for seed in seeds:  # every reset of an accepted configuration works: auto-resets cannot crash
        obs, infos = env.reset(seed=seed)
        _assert_sane(env, obs, infos=infos)
        while env.agents:
            obs, rewards, _, _, infos = env.step({agent: data.draw(extreme) for agent in env.agents})
            _assert_sane(env, obs, rewards, infos)
    env.close()


@FUZZ
@given(config=valid_configs(), seed=st.integers(0, 2**32 - 1))
def test_every_follower_has_infos_of_one_shape_and_dtype(config, seed):
    env = leader_follower_v0.parallel_env(**config)
    _, infos = env.reset(seed=seed)
    *_, infos2 = env.step({a: env.action_space(a).sample() for a in env.agents})
    for batch in (infos, infos2):
        arrays = {agent: {key: np.asarray(value) for key, value in info.items()} for agent, info in batch.items()}
        first = next(iter(arrays.values()))
        for agent, info in arrays.items():
            assert info.keys() == first.keys()
            for key, value in info.items():
                assert (value.shape, value.dtype) == (first[key].shape, first[key].dtype), (agent, key)


#: anything a caller may pass as start poses: nested lists of numbers and non-numbers
junk_leaf = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30), st.complex_numbers(),
    st.none(), st.text(max_size=3), st.booleans(), st.just(object()),
    st.dictionaries(st.text(max_size=2), st.integers()),
)
junk_poses = st.recursive(junk_leaf, lambda inner: st.lists(inner, max_size=4), max_leaves=14)


@FUZZ
@given(poses=junk_poses)
def test_any_malformed_start_poses_are_a_value_error_never_another_error(poses):
    env = leader_follower_v0.parallel_env(formation="line", arena=None)
    env.reset(seed=1)
    before = env.poses()
    try:
        env.reset(options={"poses": poses})
    except ValueError:
        assert env.poses() == before
    else:  # only a valid start is taken
        assert len(env.poses()) == 3 and all(math.isfinite(v) for p in env.poses() for v in p)


@FUZZ
@given(config=valid_configs(), seed=st.integers(0, 2**32 - 1), data=st.data())
def test_a_recipe_of_any_valid_config_is_the_env_of_its_keywords_bit_for_bit(config, seed, data):
    """The one recipe type builds exactly the env its keywords build: same observations, rewards,
    infos and poses for the same seed and actions, in every world."""
    fields = {("world" if k == "dynamics" else k): v for k, v in config.items()}
    recipe = Recipe(**fields)
    assert recipe.replace() == recipe
    envs = (recipe.make_env(), leader_follower_v0.parallel_env(**config))
    firsts = [env.reset(seed=seed) for env in envs]
    assert _same(firsts[0], firsts[1])
    for _ in range(data.draw(st.integers(1, 6), label="steps")):
        if not envs[0].agents:
            break
        actions = {a: np.asarray(data.draw(st.tuples(st.floats(-0.5, 0.5), st.floats(-6.0, 6.0))), np.float32)
                   for a in envs[0].agents}
        outs = [env.step(actions) for env in envs]
        assert _same(outs[0], outs[1])
        assert envs[0].unwrapped.poses() == envs[1].unwrapped.poses()
        assert envs[0].agents == envs[1].agents


def _same(a, b) -> bool:
    """Equal bit for bit: dicts of arrays, floats, bools, nested."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b
