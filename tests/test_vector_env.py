"""The vector env is the single kinematic env N times over, to 1e-9.

For random configurations (preset and random formations, every leader program, every
start, noise, latency, robot parameters with lag, dead band and saturation), the same
seeds and the same actions, every env of a batch matches a single kinematic env over
1000 steps with resets: observations, rewards, terminations, truncations and every
figure of the infos. The array twins of the scalar drive model, arcs and leader
programs are held equal to them on their own as well.
"""

from __future__ import annotations

import copy
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from test_frame import formations

from formation_env import RobotParams, leader_follower_v0
from formation_env.geometry import unicycle_arc, unicycle_arcs
from formation_env.leaders import (
    Arc,
    BatchedLeader,
    Circle,
    External,
    FigureEight,
    MixedLeader,
    RandomSmooth,
    StopAndGo,
    Waypoints,
    make_leader,
)
from formation_env.robot import DriveModel, drive_step_array, lag_factor
from formation_env.starts import INITS as STARTS
from formation_env.starts import check_init_name, check_random_start
from formation_env.vector_env import HEADING_REFRESH, MIN_NOISE_BLOCK, NOISE_BLOCK, NOISE_BUDGET, noise_block

TOL = 1e-9
#: examples of the twin test: each runs a batch for 1000 steps beside as many single envs
TWIN = settings(
    max_examples=int(os.environ.get("VECTOR_EXAMPLES", "8")), deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
LEADERS = ("stop", "straight", "circle", "figure8", "stop_and_go", "random", "waypoints", "external")
INITS = STARTS.names()  # every registered start


def _members():
    """Leader programs as instances with other parameters, and as a callable."""
    return st.one_of(
        st.builds(FigureEight, v=st.floats(0.05, 0.2), radius=st.floats(0.2, 1.0)),
        st.builds(StopAndGo, go=st.floats(0.1, 3.0), stop=st.floats(0.1, 3.0)),
        st.builds(RandomSmooth, modes=st.integers(1, 6), f_max=st.floats(0.05, 1.0), omega_amp=st.floats(0.0, 1.0)),
        st.builds(
            Waypoints,
            points=st.sampled_from((((0.5, 0.0), (0.5, 0.5), (0.0, 0.2)), ((0.0, 0.0),), ((0.3, 0.0), (0.31, 0.0)))),
            tolerance=st.floats(0.05, 0.3), loop=st.booleans(), omega_max=st.floats(0.1, 1.5),
        ),
        st.builds(Arc, v=st.floats(-0.2, 0.2), omega=st.floats(-1.0, 1.0)),
    )


def _programs():
    """Leader programs by name, as instances, mixtures of them (``MixedLeader``, nested once),
    and a callable."""
    members = st.one_of(st.sampled_from(LEADERS[:-1]).map(make_leader_named), _members())
    mixed = st.builds(MixedLeader, st.lists(members, min_size=1, max_size=4))
    return st.one_of(
        st.sampled_from(LEADERS),
        _members(),
        mixed,
        st.builds(MixedLeader, st.lists(st.one_of(members, mixed), min_size=1, max_size=3)),
        st.just(lambda t: (0.1, 0.3 * math.sin(t))),
    )


def make_leader_named(name: str):
    return make_leader(name, 0.5, 6.0)


@st.composite
def vector_configs(draw) -> dict:
    formation = draw(formations)
    init = draw(st.sampled_from(INITS))
    robot = RobotParams(
        wheel_speed_max=draw(st.floats(0.2, 0.6)), v_max=draw(st.floats(0.3, 0.5)),
        omega_max=draw(st.floats(1.5, 6.0)), motor_lag=draw(st.sampled_from((0.0, 0.02, 0.3))),
        dead_band=draw(st.sampled_from((0.0, 0.01, 0.1))), d=draw(st.floats(0.01, 0.08)),
    )
    arena = draw(st.one_of(st.none(), st.floats(4.0, 10.0)))
    try:
        check_init_name(init, formation)
        if init == "random":
            check_random_start(formation, robot, arena)
        formation.check_robot(robot)
    except ValueError:
        assume(False)
    return {
        "formation": formation,
        "leader": draw(_programs()),
        "init": init,
        "robot": robot,
        "arena": arena,
        "max_cycles": draw(st.integers(1, 300)),
        "dt": draw(st.floats(0.01, 0.2)),
        "pose_noise": draw(st.sampled_from((0.0, 0.003, 0.05))),
        "heading_noise": draw(st.sampled_from((0.0, 0.01, 0.2))),
        "latency": draw(st.integers(0, 3)),
        "error_scale": draw(st.floats(0.01, 10.0)),
        "effort_weight": draw(st.floats(0.0, 10.0)),
        "collision_penalty": draw(st.floats(0.0, 100.0)),
        "terminate_on_collision": draw(st.booleans()),
        "shape": draw(st.sampled_from(("parent", "leader"))),
        "relay_latency": draw(st.integers(0, 3)),
        "neighbours": draw(st.sampled_from((0, 0, 1, 4))),
    }


def _same(vec, single, what: str) -> None:
    vec, single = np.asarray(vec, dtype=float), np.asarray(single, dtype=float)
    assert vec.shape == single.shape, f"{what}: shape {vec.shape} != {single.shape}"
    assert np.allclose(vec, single, rtol=0.0, atol=TOL), f"{what}: vector {vec} != single {single}"


#: the infos' figures per follower, in the order of the rows compared
FOLLOWER_KEYS = ("local_error", "global_error", "chart_error", "min_center_distance", "collision",
                 "saturated", "parent_velocities", "parent_mask")
#: what a row holds, entry by entry (for the failure message)
def _labels(agents, size: int = 16) -> list[str]:
    sizes = {"chart_error": 2, "parent_velocities": 4, "parent_mask": 2}
    labels = []
    for agent in agents:
        labels += [f"{agent} obs[{j}]" for j in range(size)]
        for key in FOLLOWER_KEYS:
            labels += [f"{agent} {key}"] * sizes.get(key, 1)
    return labels + ["leader_input v0", "leader_input w0", "time"]


def _vector_rows(obs, infos) -> np.ndarray:
    """Every env's observations and figures as one flat row: ``(num_envs, F)``."""
    n_env, m = obs.shape[:2]
    parts = [obs.astype(float)] + [np.asarray(infos[key], dtype=float).reshape(n_env, m, -1) for key in FOLLOWER_KEYS]
    per_agent = np.concatenate(parts, axis=-1).reshape(n_env, -1)
    return np.concatenate((per_agent, infos["leader_input"], infos["time"][:, None]), axis=-1)


def _single_row(obs, infos, agents) -> np.ndarray:
    """The same row of one single env."""
    parts = []
    for agent in agents:
        info = infos[agent]
        parts.append(obs[agent].astype(float))
        parts += [np.asarray(info[key], dtype=float).ravel() for key in FOLLOWER_KEYS]
    info = infos[agents[0]]
    parts.append(np.array([*info["leader_input"], info["time"]]))
    return np.concatenate(parts)


def _compare(vec_rows, single_rows, labels, what: str) -> None:
    """Every entry within :data:`TOL`; an observation entry (float32) within one float32 step more:
    two float64 values equal to 1e-16 can round to neighbouring float32 numbers."""
    vec_rows, single_rows = np.array(vec_rows), np.array(single_rows)
    assert vec_rows.shape == single_rows.shape, what
    observed = np.array([" obs[" in label for label in labels])
    tol = TOL + np.where(observed, np.spacing(np.abs(single_rows).astype(np.float32)).astype(float), 0.0)
    bad = ~(np.abs(vec_rows - single_rows) <= tol)
    if bad.any():
        step, env, j = np.argwhere(bad)[0]
        pytest.fail(f"{what}: record {step}, env {env}, {labels[j]}: vector {vec_rows[step, env, j]!r} "
                    f"!= single {single_rows[step, env, j]!r}")


def _run_twins(config: dict, seeds: list[int], steps: int, action_seed: int, per_env: dict | None = None) -> int:
    """Step a batch and one single env per seed side by side; returns the episodes ended.
    ``per_env``: keywords given as one element per env (``{"leader": [...], "init": [...]}``),
    single env ``i`` built with element ``i``."""
    n_env = len(seeds)
    per_env = per_env or {}
    vec = leader_follower_v0.vector_env(n_env, **config, **per_env)
    singles = [leader_follower_v0.parallel_env(dynamics="kinematic", **config, **{k: v[i] for k, v in per_env.items()})
               for i in range(n_env)]
    agents = singles[0].possible_agents
    labels = _labels(agents, vec.single_observation_space.shape[0])
    obs, infos = vec.reset(seed=seeds)
    vec_rows = [_vector_rows(obs, infos)]
    single_rows = [[_single_row(*env.reset(seed=seed), agents) for env, seed in zip(singles, seeds)]]
    vec_rewards, single_rewards, vec_flags, single_flags = [], [], [], []
    vec_resets, single_resets = [], []
    rng = np.random.default_rng(action_seed)
    high = vec.single_action_space.high
    ended = 0
    for _ in range(steps):
        actions = (rng.uniform(-1.2, 1.2, (n_env, len(agents), 2)) * high).astype(np.float32)
        obs, rewards, terms, truncs, infos = vec.step(actions)
        rows = _vector_rows(obs, infos)
        done = terms | truncs
        if done.any():
            assert np.array_equal(infos["_final_obs"], done)
            final = _vector_rows(infos["final_obs"], infos["final_info"])
            vec_resets.append(rows[done])
            rows = np.where(done[:, None], final, rows)
        vec_rows.append(rows)
        vec_rewards.append(rewards)
        vec_flags.append(np.stack((terms, truncs), axis=-1))
        step_rows, step_rewards, step_flags = [], [], []
        for i, env in enumerate(singles):
            s_obs, s_rew, s_terms, s_truncs, s_infos = env.step({a: actions[i, k] for k, a in enumerate(agents)})
            step_rows.append(_single_row(s_obs, s_infos, agents))
            step_rewards.append([s_rew[a] for a in agents])
            step_flags.append((s_terms[agents[0]], s_truncs[agents[0]]))
            if not env.agents:  # the vector env reset env i within this step
                single_resets.append(_single_row(*env.reset(), agents))
                ended += 1
        single_rows.append(step_rows)
        single_rewards.append(step_rewards)
        single_flags.append(step_flags)
    assert np.array_equal(np.array(vec_flags), np.array(single_flags)), "terminations / truncations"
    _compare(vec_rows, single_rows, labels, "observations and infos")
    _compare(np.array(vec_rewards)[..., None], np.array(single_rewards)[..., None], ["reward"], "rewards")
    if ended:
        _compare(np.concatenate(vec_resets)[None], np.array(single_resets)[None], labels, "autoreset episodes")
    return ended


@TWIN
@given(config=vector_configs(), seed=st.integers(0, 2**32), n_env=st.integers(1, 3))
def test_every_env_of_the_batch_is_the_single_kinematic_env(config, seed, n_env):
    """1000 steps with resets; more than one noise block, so the blocks are the single draws."""
    _run_twins(config, [seed + 7 * i for i in range(n_env)], 1000, seed)


def _valid_inits(config: dict) -> list[str]:
    """The registered starts the configuration's formation, robot and arena admit."""
    valid = []
    for init in INITS:
        try:
            check_init_name(init, config["formation"])
            if init == "random":
                check_random_start(config["formation"], config["robot"], config["arena"])
        except ValueError:
            continue
        valid.append(init)
    return valid


@TWIN
@given(config=vector_configs(), seed=st.integers(0, 2**32), n_env=st.integers(2, 5), data=st.data())
def test_every_env_with_its_own_leader_and_start_is_the_single_env_with_them(config, seed, n_env, data):
    """``leader=[...]``, ``init=[...]``: each env its own program (names, instances, mixtures,
    callables; some envs sharing one object) and start, 1000 steps with resets, each env within
    1e-9 of a single env built with its program and start."""
    pool = data.draw(st.lists(_programs(), min_size=1, max_size=3))
    leaders = data.draw(st.lists(st.sampled_from(pool), min_size=n_env, max_size=n_env))
    inits = data.draw(st.lists(st.sampled_from(_valid_inits(config)), min_size=n_env, max_size=n_env))
    per_env = {"leader": leaders, "init": tuple(inits)}
    config = {key: value for key, value in config.items() if key not in per_env}
    _run_twins(config, [seed + 7 * i for i in range(n_env)], 1000, seed, per_env)


def test_per_env_leaders_and_starts_mix_programs_and_starts_with_resets():
    """A fixed run: four programs (two envs share the "random" one), three starts, noise, latency,
    short episodes (resets continue each env's own program)."""
    shared = RandomSmooth()
    leaders = ["circle", shared, "stop", shared, Waypoints(((0.5, 0.0), (0.5, 0.5)), loop=True), "figure8"]
    inits = ["random", "formation", "random", "paper_inside", "random", "formation"]
    config = {"formation": "triangle", "pose_noise": 0.01, "heading_noise": 0.02, "latency": 1, "max_cycles": 120}
    vec = leader_follower_v0.vector_env(6, leader=leaders, init=inits, **config)
    assert len(vec._leader._members) == 5  # the shared program is one batched member
    assert _run_twins(config, list(range(6)), 1000, 4, {"leader": leaders, "init": inits}) >= 6 * (1000 // 120)


@pytest.mark.parametrize("per_env, match", [
    ({"leader": ["circle", "no_such", "stop"]}, "leader of env 1: unknown leader program 'no_such'"),
    ({"init": ["random", "formation", "nowhere"]}, "init of env 2: .*nowhere"),
    ({"leader": ["circle"] * 2}, r"leader must list one entry per env \(3 envs\), got 2"),
    ({"init": ("random",) * 4}, r"init must list one entry per env \(3 envs\), got 4"),
    ({"leader": ["circle", Circle(v=9.0), "stop"]}, "leader of env 1: .*exceeds the robot's limits"),
    ({"leader": ["stop", 3.5, "stop"]}, "leader of env 1: leader must be a program name"),
])
def test_bad_per_env_leaders_and_starts_name_the_env(per_env, match):
    with pytest.raises(ValueError, match=match):
        leader_follower_v0.vector_env(3, **per_env)


def test_per_env_programs_check_each_envs_own_bounds():
    """A program returning more than its own bounds is refused naming its env, even where another
    env's program has larger bounds."""
    vec = leader_follower_v0.vector_env(2, leader=[lambda t: (0.1, 0.0), Circle(v=0.05, radius=0.5)])
    vec.reset(seed=0)
    vec._leader._members[1].program.v = 0.3  # env 1's circle now exceeds its own v bound (0.05)
    with pytest.raises(ValueError, match="in env 1"):
        vec.step(np.zeros((2, 2, 2)))
    with pytest.raises(RuntimeError, match="external"):
        vec.set_leader_input(0.1, 0.0)


def test_the_twin_run_has_resets_noise_latency_and_contacts():
    """One fixed run with every feature on, long episodes and short ones: resets happen."""
    config = {"formation": "diamond", "leader": "random", "init": "random", "pose_noise": 0.02,
              "heading_noise": 0.05, "latency": 2, "max_cycles": 150, "terminate_on_collision": True}
    assert _run_twins(config, [3, 4, 5], 1000, 11) >= 3 * (1000 // 150)
    assert 1000 > 2 * NOISE_BLOCK


@pytest.mark.parametrize("neighbours", [1, 3, 7])
def test_the_batch_with_neighbours_is_the_single_env_with_them(neighbours):
    """``neighbours=K`` passes through to the batch's observations: the single env's, resets and noise
    included (K = 7 exceeds diamond's 4 other robots: masked slots)."""
    config = {"formation": "diamond", "leader": "random", "init": "random", "pose_noise": 0.02,
              "latency": 1, "max_cycles": 120, "neighbours": neighbours}
    vec = leader_follower_v0.vector_env(2, **config)
    assert vec.single_observation_space.shape == (16 + 3 * neighbours,)
    assert _run_twins(config, [5, 6], 300, 2) >= 2


def test_an_integer_seed_seeds_env_i_with_seed_plus_i_and_runs_repeat_bit_for_bit():
    config = {"formation": "wedge", "leader": "random", "init": "random", "pose_noise": 0.01, "latency": 1}
    runs = []
    for _ in range(2):
        vec = leader_follower_v0.vector_env(4, **config)
        obs, _ = vec.reset(seed=10)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(80):
            out.append(vec.step(rng.uniform(-0.3, 0.3, vec.action_space.shape))[0])
        runs.append(np.stack(out))
    assert np.array_equal(runs[0], runs[1])
    single = leader_follower_v0.parallel_env(dynamics="kinematic", **config)
    obs, _ = single.reset(seed=12)
    _same(runs[0][0, 2], np.stack([obs[a] for a in single.possible_agents]), "env 2 seeded 12")


def test_spaces_and_autoreset_mode_follow_gymnasium_vector_conventions():
    from gymnasium.vector import AutoresetMode

    vec = leader_follower_v0.vector_env(5, formation="wedge")
    assert vec.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    assert vec.num_envs == 5 and vec.single_observation_space.shape == (16,)
    assert vec.observation_space.shape == (5, 4, 16) and vec.action_space.shape == (5, 4, 2)
    obs, infos = vec.reset(seed=0)
    assert vec.observation_space.contains(obs)
    obs, rewards, terms, truncs, infos = vec.step(vec.action_space.sample())
    assert rewards.shape == (5, 4) and terms.shape == truncs.shape == (5,)
    assert infos["chart_error"].shape == (5, 4, 2) and infos["parent_velocities"].shape == (5, 4, 2, 2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dynamics": "pymunk"}, "kinematic"),
        ({"render_mode": "rgb_array"}, "render_mode"),
        ({"dt": -1.0}, "dt"),
    ],
)
def test_bad_keywords_raise_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        leader_follower_v0.vector_env(2, **kwargs)


@pytest.mark.parametrize("num_envs", [0, -1, 2.0, True, "3"])
def test_bad_num_envs_raise(num_envs):
    with pytest.raises(ValueError, match="num_envs"):
        leader_follower_v0.vector_env(num_envs)


def test_bad_actions_and_seeds_name_what_is_wrong():
    vec = leader_follower_v0.vector_env(3, formation="triangle")
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((3, 2, 2)))
    vec.reset(seed=0)
    before = vec.poses()
    actions = np.zeros((3, 2, 2))
    actions[1, 1, 0] = np.nan
    with pytest.raises(ValueError, match="follower_2 in env 1"):
        vec.step(actions)
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="numeric"):
        vec.step(np.full((3, 2, 2), "a"))
    assert np.array_equal(vec.poses(), before)  # nothing moved
    with pytest.raises(ValueError, match="one seed per env"):
        vec.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="seed of env 2 must be an integer ≥ 0, got -3"):
        vec.reset(seed=[1, 2, -3])
    with pytest.raises(ValueError, match="seed of env 1 must be an integer"):
        vec.reset(seed=[1, 2.0, 3])
    with pytest.raises(ValueError, match="seed of env 0 must be an integer"):
        vec.reset(seed=(True, 2, 3))
    with pytest.raises(ValueError, match="seed must be an integer ≥ 0, got -1"):
        vec.reset(seed=-1)
    with pytest.raises(ValueError, match="seed must be None, an integer"):
        vec.reset(seed="7")
    assert vec.reset(seed=[None, np.int64(5), 6])[0].shape == vec.observation_space.shape


# --- the array twins of the scalar functions ---------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    v=st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4),
    w=st.lists(st.floats(-20.0, 20.0), min_size=4, max_size=4),
    lag=st.sampled_from((0.0, 0.05, 1.0)),
    band=st.sampled_from((0.0, 0.01, 0.2)),
    steps=st.integers(1, 5),
)
def test_drive_step_array_is_the_drive_model(v, w, lag, band, steps):
    robot = RobotParams(motor_lag=lag, dead_band=band)
    model = DriveModel(robot, 4, 0.05)
    right = left = np.zeros(4)
    for _ in range(steps):
        vb, wb = model.step(v, w)
        alpha = lag_factor(robot, 0.05)
        right, left, va, wa, sat = drive_step_array(robot, alpha, right, left, np.array(v), np.array(w))
        assert np.array_equal(va, vb) and np.array_equal(wa, wb)
        assert sat.tolist() == model.saturated


@settings(max_examples=200, deadline=None)
@given(
    pose=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-7, 7)),
    v=st.floats(-1, 1),
    w=st.one_of(st.floats(-10, 10), st.floats(-1e-7, 1e-7), st.just(0.0)),
    dt=st.floats(1e-4, 1.0),
)
def test_unicycle_arcs_are_unicycle_arc(pose, v, w, dt):
    """Also at ``ω dt/2`` around the 1e-9 switch to the series (no 0/0 in the array form)."""
    single = unicycle_arc(*pose, v, w, dt)
    batched = unicycle_arcs(*(np.array([p]) for p in pose), np.array([v]), np.array([w]), dt)
    assert np.allclose([b[0] for b in batched], single, rtol=0.0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    pose=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-50, 50)),
    v=st.floats(-1, 1),
    w=st.one_of(st.floats(-10, 10), st.floats(-1e-7, 1e-7), st.just(0.0)),
    dt=st.floats(1e-4, 1.0),
)
def test_unicycle_arcs_from_a_known_heading_are_unicycle_arc(pose, v, w, dt):
    """Given ``(cos θ, sin θ)``, the arc by angle addition is the direct one to rounding, and the
    new heading's cos/sin it hands back are those of ``θ + ω dt``."""
    single = unicycle_arc(*pose, v, w, dt)
    theta = np.array([pose[2]])
    turned = (np.zeros(1), np.zeros(1))
    batched = unicycle_arcs(np.array([pose[0]]), np.array([pose[1]]), theta, np.array([v]), np.array([w]), dt,
                            heading=(np.cos(theta), np.sin(theta)), new_heading=turned)
    assert np.allclose([b[0] for b in batched], single, rtol=0.0, atol=1e-12)
    assert abs(turned[0][0] - math.cos(single[2])) < 1e-12 and abs(turned[1][0] - math.sin(single[2])) < 1e-12


def test_the_carried_headings_stay_those_of_the_poses_and_are_refreshed():
    """The true headings' cos/sin that the world turns on step by step stay within 1e-13 of
    cos θ, sin θ over many refresh periods, and are computed from θ again every HEADING_REFRESH steps."""
    vec = leader_follower_v0.vector_env(8, formation="wedge", leader="random", init="random", max_cycles=10**6)
    vec.reset(seed=3)
    rng = np.random.default_rng(0)
    worst = 0.0
    for step in range(1, 5 * HEADING_REFRESH + 3):
        vec.step(rng.uniform(-1.0, 1.0, vec.action_space.shape) * vec.single_action_space.high)
        theta = vec.poses()[..., 2]
        worst = max(worst, np.abs(vec._heading[0] - np.cos(theta)).max(), np.abs(vec._heading[1] - np.sin(theta)).max())
        if step % (HEADING_REFRESH + 1) == 0:  # the refresh step: exactly cos θ, sin θ
            assert np.array_equal(vec._heading[0], np.cos(theta)) and np.array_equal(vec._heading[1], np.sin(theta))
    assert 0.0 < worst < 1e-13


@pytest.mark.parametrize("num_envs, n", [(1, 3), (3, 5), (1024, 3), (4096, 3), (1 << 20, 50)])
def test_the_noise_block_keeps_to_its_budget(num_envs, n):
    block = noise_block(num_envs, n)
    assert MIN_NOISE_BLOCK <= block <= NOISE_BLOCK
    assert block * 3 * n * num_envs <= NOISE_BUDGET or block == MIN_NOISE_BLOCK


@settings(max_examples=100, deadline=None)
@given(program=_programs(), seed=st.integers(0, 2**32), times=st.lists(st.floats(0.0, 200.0), min_size=3, max_size=3))
def test_batched_leader_is_the_program_in_every_env(program, seed, times):
    program = make_leader(program, 0.5, 6.0)
    batched = BatchedLeader(program, 3)
    rngs = [np.random.default_rng(seed + i) for i in range(3)]
    batched.reset(np.arange(3), rngs)
    copies = [copy.deepcopy(program) for _ in range(3)]
    for i, twin in enumerate(copies):
        twin.reset(np.random.default_rng(seed + i))
    pose = np.array([[0.1, 0.2, 0.3]] * 3)
    v, w = batched(np.array(times), pose)
    for i in range(3):
        _same((v[i], w[i]), copies[i](times[i], tuple(pose[i])), f"env {i} of {program!r}")


@settings(max_examples=60, deadline=None)
@given(program=_programs(), seed=st.integers(0, 2**32), n_env=st.integers(1, 5))
def test_batched_leader_is_the_program_over_a_trajectory_with_resets(program, seed, n_env):
    """Stateful programs (waypoints, mixtures of them) over 300 calls of a leader that drives
    through the waypoints (some reached, laps of reached points held), envs reset at random
    times: every env's input is its own copy's, as the single env's program gives it."""
    program = make_leader(program, 0.5, 6.0)
    batched = BatchedLeader(program, n_env)
    rng = np.random.default_rng(seed)
    twins = [copy.deepcopy(program) for _ in range(n_env)]
    envs = np.arange(n_env)
    seeds = rng.integers(0, 2**32, n_env)
    batched.reset(envs, [np.random.default_rng(s) for s in seeds])
    for twin, s in zip(twins, seeds):
        twin.reset(np.random.default_rng(s))
    pose = np.zeros((n_env, 3))
    t = np.zeros(n_env)
    for step in range(300):
        v, w = batched(t, pose)
        for i, twin in enumerate(twins):
            _same((v[i], w[i]), twin(float(t[i]), tuple(map(float, pose[i]))), f"env {i} at step {step}: {program!r}")
        pose[:, 0] += 0.1 * np.cos(pose[:, 2])  # drive with the input: waypoints get reached
        pose[:, 1] += 0.1 * np.sin(pose[:, 2])
        pose[:, 2] += 0.5 * w
        pose[:, :2] += rng.normal(scale=0.02, size=(n_env, 2))
        t += 0.05
        again = np.flatnonzero(rng.random(n_env) < 0.02)
        if len(again):
            seeds = rng.integers(0, 2**32, len(again))
            batched.reset(again, [np.random.default_rng(s) for s in seeds])
            for i, s in zip(again, seeds):
                twins[i].reset(np.random.default_rng(s))
            t[again] = 0.0


def test_an_external_leader_in_the_batch_holds_each_envs_input():
    batched = BatchedLeader(External(0.3, 1.5), 3)
    batched.reset(np.arange(3), [np.random.default_rng(i) for i in range(3)])
    v, w = batched(np.zeros(3), np.zeros((3, 3)))
    assert v.tolist() == w.tolist() == [0.0, 0.0, 0.0]
    batched.set_inputs(np.array([0.1, 0.2, 0.3]), np.array([1.0, -1.0, 0.0]))
    v, w = batched(np.ones(3), np.zeros((3, 3)))
    assert v.tolist() == [0.1, 0.2, 0.3] and w.tolist() == [1.0, -1.0, 0.0]
    with pytest.raises(ValueError, match="env 2"):
        batched.set_inputs(np.array([0.1, 0.2, 0.4]), np.zeros(3))
    assert batched(np.ones(3), np.zeros((3, 3)))[0].tolist() == [0.1, 0.2, 0.3]  # nothing set
    batched.reset(np.array([1]), [np.random.default_rng(0)])  # a reset starts at (0, 0)
    assert batched(np.ones(3), np.zeros((3, 3)))[0].tolist() == [0.1, 0.0, 0.3]


def test_no_program_of_the_module_is_called_env_by_env(monkeypatch):
    """Every program of ``leaders`` (and mixtures of them) runs in numpy: no program's
    ``__call__`` runs per env; a callable's does."""
    from formation_env import leaders

    calls = []
    for cls in (leaders.LeaderProgram, *(cls for _, cls in leaders.LEADERS.items()), MixedLeader):
        if "__call__" in vars(cls):
            monkeypatch.setattr(cls, "__call__", lambda self, t, pose: calls.append(self) or (0.0, 0.0))
    programs = [make_leader_named(name) for name in LEADERS]
    programs += [Arc(), MixedLeader([Circle(), Waypoints(), RandomSmooth(), MixedLeader([Waypoints(), External()])])]
    for program in programs:
        batched = BatchedLeader(program, 4)
        batched.reset(np.arange(4), [np.random.default_rng(i) for i in range(4)])
        batched(np.ones(4), np.zeros((4, 3)))
        assert not calls, f"{program!r} was called env by env"
    monkeypatch.undo()
    callable_leader = BatchedLeader(make_leader(lambda t: (0.1, 0.0), 0.5, 6.0), 3)
    assert callable_leader(np.ones(3), np.zeros((3, 3)))[0].tolist() == [0.1] * 3


def test_circle_in_the_batch_is_constant():
    batched = BatchedLeader(Circle(v=0.2, radius=0.5), 2)
    v, w = batched(np.array([0.0, 9.0]), np.zeros((2, 3)))
    assert v.tolist() == [0.2, 0.2] and w.tolist() == [0.4, 0.4]


@settings(max_examples=50, deadline=None)
@given(formation=formations, seed=st.integers(0, 2**32), batch=st.integers(1, 4))
def test_reward_with_precomputed_errors_and_distances_is_the_reward(formation, seed, batch):
    from formation_env.reward import RewardWeights, local_error, nearest_distances, reward

    rng = np.random.default_rng(seed)
    robot = RobotParams()
    poses = rng.normal(scale=0.5, size=(batch, formation.n_robots, 3))
    action = rng.normal(scale=0.2, size=(batch, formation.n_robots, 2))
    weights = RewardWeights()
    plain = reward(formation, poses, action, robot, weights, 0.05)
    given_ = reward(formation, poses, action, robot, weights, 0.05,
                    errors=local_error(formation, poses, robot.d), nearest=nearest_distances(poses))
    assert np.array_equal(plain, given_)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_a_noise_block_is_the_single_envs_draws_step_by_step(n):
    """What makes the block draw valid: one call for K steps gives the K calls' numbers."""
    one = np.random.default_rng(9).standard_normal((NOISE_BLOCK, 3, n))
    rng = np.random.default_rng(9)
    steps = np.stack([rng.standard_normal((3, n)) for _ in range(NOISE_BLOCK)])
    assert np.array_equal(one, steps)
    # the ring's draws: a reset's two measurements at once, then a block in two parts (its tail
    # slots first), are the same consecutive numbers
    rng = np.random.default_rng(9)
    parts = [np.empty((2, 3, n)), np.empty((NOISE_BLOCK - 7, 3, n)), np.empty((5, 3, n))]
    for part in parts:
        rng.standard_normal(out=part)
    assert np.array_equal(np.concatenate(parts), steps)


def test_returned_arrays_are_not_changed_by_later_steps_and_resets():
    vec = leader_follower_v0.vector_env(3, formation="triangle", init="random", max_cycles=2, pose_noise=0.01)
    obs, infos = vec.reset(seed=1)
    kept_obs, kept = obs.copy(), {k: np.array(v, copy=True) for k, v in infos.items()}
    actions = np.full(vec.action_space.shape, 0.3, dtype=np.float32)
    out = vec.step(actions)
    kept_step = [np.array(a, copy=True) for a in out[:4]] + [{k: np.array(v, copy=True) for k, v in out[4].items()
                                                               if not isinstance(v, dict)}]
    for _ in range(3):  # steps and autoresets
        vec.step(actions)
    assert np.array_equal(obs, kept_obs)
    assert all(np.array_equal(infos[k], kept[k]) for k in kept)
    assert all(np.array_equal(a, b) for a, b in zip(out[:4], kept_step[:4]))
    assert all(np.array_equal(out[4][k], kept_step[4][k]) for k in kept_step[4])


def test_reset_refuses_options():
    vec = leader_follower_v0.vector_env(2)
    with pytest.raises(ValueError, match="options"):
        vec.reset(seed=0, options={"init": "random"})


def test_an_external_leader_takes_per_env_inputs_as_the_single_env():
    vec = leader_follower_v0.vector_env(2, leader="external")
    single = leader_follower_v0.parallel_env(dynamics="kinematic", leader="external")
    vec.reset(seed=0)
    single.reset(seed=1)
    vec.set_leader_input([0.1, 0.2], 0.5)
    single.set_leader_input(0.2, 0.5)
    zero = {a: np.zeros(2, dtype=np.float32) for a in single.possible_agents}
    for _ in range(5):
        _, _, _, _, infos = vec.step(np.zeros(vec.action_space.shape))
        single.step(zero)
    _same(infos["leader_input"], [[0.1, 0.5], [0.2, 0.5]], "leader inputs")
    _same(vec.poses()[1], single.poses(), "env 1 against the single env")
    with pytest.raises(ValueError, match="env 1"):
        vec.set_leader_input([0.1, 9.0], 0.0)
    assert vec._leader.copies[0]._u == (0.1, 0.5)  # nothing set by the refused call
    with pytest.raises(RuntimeError, match="external"):
        leader_follower_v0.vector_env(1).set_leader_input(0.1, 0.0)


@pytest.mark.parametrize("bad", [(float("nan"), 0.0), (0.0, float("inf")), (0.9, 0.0), (0.1, -7.0)])
def test_a_leader_input_not_finite_or_out_of_bounds_raises_naming_the_env(bad):
    """As the single env: a program that breaks its declared bounds (or returns a non-finite
    input) raises ``ValueError`` at the step it does, naming the env and the time."""
    vec = leader_follower_v0.vector_env(2, leader=lambda t: bad if t > 0.12 else (0.1, 0.0))
    vec.reset(seed=0)
    zero = np.zeros(vec.action_space.shape)
    for _ in range(3):
        vec.step(zero)
    with pytest.raises(ValueError, match=r"in env 0: not finite or outside its declared bounds"):
        vec.step(zero)


@settings(max_examples=150, deadline=None)
@given(formation=formations, seed=st.integers(0, 2**32), batch=st.integers(1, 6),
       shape=st.sampled_from(("parent", "leader")), arena=st.one_of(st.none(), st.floats(0.5, 3.0)),
       coincide=st.booleans())
def test_the_batch_frame_is_the_reference_functions(formation, seed, batch, shape, arena, coincide):
    """``BatchFrame`` (env axis last) against the references it is the twin of: the observation's
    first 16 entries, the local, global and chart errors, separations, arena check, reward and
    parent velocities, on random poses (some robots on top of each other: coincident parents)."""
    from formation_env.geometry import lengths
    from formation_env.observation import observe, parent_velocities
    from formation_env.reward import (
        RewardWeights,
        chart_error,
        global_error,
        local_error,
        nearest_distances,
        outside,
        reward,
    )
    from formation_env.vector_env import BatchFrame, _env_first

    rng = np.random.default_rng(seed)
    robot = RobotParams()
    n = formation.n_robots
    poses = rng.normal(scale=1.0, size=(batch, n, 3)) * [1.0, 1.0, 4.0]
    if coincide:  # every follower at one pose: parents that are followers coincide
        poses[..., 2:, :] = poses[..., 1:2, :]
    last = rng.normal(scale=0.3, size=(batch, n, 2))
    body = rng.normal(scale=0.3, size=(batch, n, 2))
    weights = RewardWeights(error_scale=float(rng.uniform(0.05, 1.0)), effort_weight=float(rng.uniform(0, 2)))
    frame = BatchFrame(formation, robot, 1.5, shape, weights, 0.05, arena)
    p, g = frame.geometry(poses)
    ref = dict(
        obs=observe(formation, poses, last, robot.d, 1.5)[..., :16],
        local=local_error(formation, poses, robot.d, shape), glob=global_error(formation, poses, robot.d),
        chart=chart_error(formation, poses, robot.d, shape), nearest=nearest_distances(poses),
        outside=outside(poses, arena), pv=parent_velocities(formation, body),
        reward=reward(formation, poses, last, robot, weights, 0.05, shape=shape),
    )
    rows = last.transpose(2, 1, 0)
    lx, ly, gx, gy = frame.goals(p, g)
    errors = _env_first(lengths(g[2, 1:] - lx, g[3, 1:] - ly))
    nearest = frame.nearest(p)
    twin = dict(
        obs=frame.observe(g, rows), local=errors, glob=_env_first(lengths(g[2, 1:] - gx, g[3, 1:] - gy)),
        chart=_env_first(frame.chart(p, g, gx, gy)), nearest=_env_first(nearest), outside=frame.outside(p),
        pv=frame.parent_velocities(body.transpose(2, 1, 0)),
        reward=_env_first(frame.reward(errors.T, rows, nearest[1:] < frame.two_h)),
    )
    for key, value in ref.items():
        assert twin[key].shape == value.shape, key
        if value.dtype == bool:
            assert np.array_equal(twin[key], value), key
        else:
            assert np.allclose(twin[key], value, rtol=1e-12, atol=1e-12), f"{key}: {twin[key]} != {value}"


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32), n_env=st.integers(1, 6), modes=st.integers(1, 6),
       f_max=st.floats(0.05, 2.0), dt=st.floats(0.001, 0.5))
def test_a_stepped_random_leader_is_the_program_over_many_refresh_periods(seed, n_env, modes, f_max, dt):
    """``random`` called with ``dt`` turns its phases on by angle addition: over five refresh
    periods, with envs reset at random times and some times that are not the last plus ``dt``,
    every env's input stays within 1e-12 of its own scalar program's, and is the direct
    evaluation exactly at each refresh."""
    from formation_env.leaders import RANDOM_REFRESH

    program = RandomSmooth(modes=modes, f_max=f_max)
    batched = BatchedLeader(program, n_env)
    rng = np.random.default_rng(seed)
    twins = [copy.deepcopy(program) for _ in range(n_env)]
    seeds = rng.integers(0, 2**32, n_env)
    batched.reset(np.arange(n_env), [np.random.default_rng(s) for s in seeds])
    for twin, s in zip(twins, seeds):
        twin.reset(np.random.default_rng(s))
    cycle = np.zeros(n_env, dtype=np.int64)
    pose = np.zeros((n_env, 3))
    worst, turned = 0.0, 0
    for _ in range(5 * RANDOM_REFRESH + 7):
        t = cycle * dt
        v, w = batched(t, pose, dt)
        turned += batched._carried > 0
        if batched._carried == 0:  # a refresh: the phases are computed from t
            direct = batched._evaluate(t, pose, slice(None))
            assert np.array_equal(v, direct[0]) and np.array_equal(w, direct[1])
        for i, twin in enumerate(twins):
            want = twin(float(t[i]), (0.0, 0.0, 0.0))
            worst = max(worst, abs(v[i] - want[0]), abs(w[i] - want[1]))
        cycle += 1
        again = np.flatnonzero(rng.random(n_env) < 0.03)
        if len(again):  # reset: a new program, time 0
            seeds = rng.integers(0, 2**32, len(again))
            batched.reset(again, [np.random.default_rng(s) for s in seeds])
            for i, s in zip(again, seeds):
                twins[i].reset(np.random.default_rng(s))
            cycle[again] = 0
        jump = rng.random(n_env) < 0.02  # not the last time plus dt
        cycle[jump] += 5
    assert turned > 4 * RANDOM_REFRESH  # the angle addition ran
    assert worst <= 1e-12, worst


@pytest.mark.parametrize("chunk", [1, 2, 3])
def test_noise_blocks_drawn_a_few_envs_at_a_time_are_the_single_envs_draws(monkeypatch, chunk):
    """The blocks are drawn ``REFILL_ENVS`` envs at a time (runs of envs scaled straight into the
    blocks, scattered envs through a copy): with small chunks, five envs over more than two blocks,
    with resets at different steps, are still the single envs."""
    from formation_env import vector_env

    monkeypatch.setattr(vector_env, "REFILL_ENVS", chunk)
    config = {"formation": "wedge", "leader": "random", "init": "random", "pose_noise": 0.02,
              "heading_noise": 0.05, "latency": 1, "max_cycles": 97}
    assert _run_twins(config, [1, 2, 3, 4, 5], 2 * NOISE_BLOCK + 40, 3) >= 5 * 5


def test_the_batch_frame_keeps_the_leader_frame_where_two_parents_coincide():
    """Diamond's follower 3 has parents 1 and 2: where they stand on one pose (some envs) the turn
    onto their base is undefined and the reference keeps the leader frame; the twin's two paths
    (all apart, some coincident) give the reference's goals and errors in every env."""
    from formation_env.reward import RewardWeights, chart_error, local_error
    from formation_env.vector_env import BatchFrame, _env_first

    env = leader_follower_v0.vector_env(1, formation="diamond")
    formation, robot = env.spec.formation, env.spec.robot
    poses = np.random.default_rng(0).normal(size=(4, formation.n_robots, 3))
    poses[1:3, 2] = poses[1:3, 1]  # envs 1 and 2: follower 2 on follower 1's pose
    frame = BatchFrame(formation, robot, 2.0, "parent", RewardWeights(), 0.05, None)
    for batch in (poses, poses[[0, 3]]):  # with coincident parents, and without
        p, g = frame.geometry(batch)
        lx, ly, gx, gy = frame.goals(p, g)
        errors = _env_first(np.sqrt((g[2, 1:] - lx) ** 2 + (g[3, 1:] - ly) ** 2))
        assert np.allclose(errors, local_error(formation, batch, robot.d), rtol=0.0, atol=1e-12)
        assert np.allclose(_env_first(frame.chart(p, g, gx, gy)), chart_error(formation, batch, robot.d),
                           rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("shape, neighbours", [("leader", 0), ("leader", 2), ("parent", 2)])
@pytest.mark.parametrize("measured", [{}, {"latency": 1}, {"heading_noise": 0.05}])
def test_the_leader_frame_and_neighbour_blocks_with_and_without_measurement(shape, neighbours, measured):
    """The blocks the references append (relayed leader frame, neighbours) read the measured headings:
    the latency ring's when the env measures, the true ones carried by the arcs when it does not."""
    config = {"formation": "diamond", "leader": "random", "init": "random", "max_cycles": 70, "shape": shape,
              "neighbours": neighbours, **measured}
    assert _run_twins(config, [8, 9], 150, 1) >= 2
