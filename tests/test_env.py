"""What the env computes: observations, rewards, infos, episode ends."""

import math

import numpy as np
import pytest

from formation_env import RobotParams, leader_follower_v0
from formation_env.geometry import output_point, to_frame
from formation_env.observation import GOAL, HEADING, LAST_ACTION, MASK, REF, SLOT_SIZE

ZERO = np.zeros(2, np.float32)


def zeros(env):
    return {a: ZERO for a in env.agents}


def test_observation_fields_describe_the_true_geometry():
    env = leader_follower_v0.parallel_env(init="random", leader="random", formation="diamond")
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(20):
        actions = {a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents}
        obs, *_ = env.step(actions)
    base = env.unwrapped
    d = base.spec.robot.d
    poses = base.poses()
    refs = [poses[0][:2]] + [output_point(*p, d) for p in poses[1:]]
    for k, agent in enumerate(env.possible_agents, start=1):
        o = obs[agent]
        parents = base.spec.formation.parents(k)
        theta_k = poses[k][2]
        for slot in range(2):
            b = slot * SLOT_SIZE
            if slot >= len(parents):
                assert o[b:b + SLOT_SIZE].tolist() == [0.0] * SLOT_SIZE
                continue
            j = parents[slot]
            assert o[b + MASK] == 1.0
            expected = to_frame(*refs[j], *refs[k], theta_k)
            assert o[b + REF:b + REF + 2] == pytest.approx(expected, abs=1e-5)
            rel = poses[j][2] - theta_k
            assert o[b + HEADING:b + HEADING + 2] == pytest.approx((math.cos(rel), math.sin(rel)), abs=1e-6)
            assert o[b + GOAL:b + GOAL + 2] == pytest.approx(base.spec.formation.desired_offsets(k)[slot], abs=1e-6)
        assert o[LAST_ACTION:] == pytest.approx(np.clip(actions[agent], -base.spec.robot.v_max, 6.0), abs=1e-6)


def test_observations_at_the_start_in_formation_are_the_formation():
    env = leader_follower_v0.parallel_env()
    obs, infos = env.reset(seed=0)
    # follower 1 at (-0.433, 0.25) heading +x sees the leader's centre at (0.433, -0.25)
    assert obs["follower_1"][REF:REF + 2] == pytest.approx((0.4330127, -0.25), abs=1e-6)
    for info in infos.values():
        assert info["local_error"] < 1e-12 and info["global_error"] < 1e-12
        assert info["chart_error"] == pytest.approx((0.0, 0.0), abs=1e-12)


def test_reward_is_the_documented_formula():
    env = leader_follower_v0.parallel_env(leader="circle", error_scale=0.2, effort_weight=0.5, init="random")
    env.reset(seed=2)
    robot = env.unwrapped.spec.robot
    action = np.array([0.1, -0.7], np.float32)
    for _ in range(10):
        _, rewards, _, _, infos = env.step({a: action for a in env.agents})
    for agent, r in rewards.items():
        e = infos[agent]["local_error"]
        effort = (0.1 / robot.v_max) ** 2 + (0.7 / robot.omega_max) ** 2
        assert r == pytest.approx(-((e / 0.2) ** 2 + 0.5 * effort) * 0.05, rel=1e-5)


def test_local_error_follows_parents_but_global_error_follows_the_leader():
    """Follower 2 keeps its place relative to both parents while the whole group is off
    the leader: its local error is zero and its global error is not."""
    env = leader_follower_v0.parallel_env(leader="stop", dynamics="kinematic")
    d = env.unwrapped.spec.robot.d
    spec = env.unwrapped.spec.formation
    p1 = spec.followers[0].desired
    p2 = spec.followers[1].desired
    # rotate follower 1's place about the leader by 20°, and follower 2's triangle with it
    a = math.radians(20)
    rot = lambda p: (p[0] * math.cos(a) - p[1] * math.sin(a), p[0] * math.sin(a) + p[1] * math.cos(a))  # noqa: E731
    q1, q2 = rot(p1), rot(p2)
    poses = [(0.0, 0.0, 0.0), (q1[0] - d, q1[1], 0.0), (q2[0] - d, q2[1], 0.0)]
    _, infos = env.reset(seed=0, options={"poses": poses})
    assert infos["follower_2"]["local_error"] == pytest.approx(0.0, abs=1e-9)
    assert infos["follower_2"]["global_error"] == pytest.approx(2 * 0.5 * math.sin(a / 2), rel=1e-6)
    l_t, psi_t = infos["follower_1"]["chart_error"]
    assert l_t == pytest.approx(0.0, abs=1e-9) and psi_t == pytest.approx(a, rel=1e-6)


def test_collision_terminates_every_agent_and_is_penalised():
    env = leader_follower_v0.parallel_env(formation="column", leader="stop")
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, rewards, terms, truncs, infos = env.step({"follower_1": np.array([0.4, 0.0], np.float32),
                                                     "follower_2": ZERO})
        steps += 1
    assert steps < 100
    assert terms == {"follower_1": True, "follower_2": True}
    assert truncs == {"follower_1": False, "follower_2": False}
    assert infos["follower_1"]["collision"] and not infos["follower_2"]["collision"]
    assert infos["follower_1"]["min_center_distance"] < 2 * env.unwrapped.spec.robot.body_radius
    assert rewards["follower_1"] < -10.0 + 1e-9 < rewards["follower_2"]


def test_collision_need_not_end_the_episode():
    env = leader_follower_v0.parallel_env(formation="column", leader="stop", terminate_on_collision=False,
                                          max_cycles=100)
    env.reset(seed=0)
    hits = 0
    while env.agents:
        *_, infos = env.step({"follower_1": np.array([0.4, 0.0], np.float32), "follower_2": ZERO})
        hits += infos["follower_1"]["collision"]
    assert env.unwrapped.cycle == 100 and hits > 10


def test_leaving_the_arena_terminates():
    env = leader_follower_v0.parallel_env(arena=2.0, leader="straight", dynamics="kinematic")
    env.reset(seed=0)
    while env.agents:
        _, _, terms, truncs, _ = env.step(zeros(env))
    assert all(terms.values()) and not any(truncs.values())
    assert env.unwrapped.poses()[0][0] > 2.0
    assert env.unwrapped.cycle == pytest.approx(2.0 / 0.1 / 0.05, abs=3)


def test_truncation_exactly_at_max_cycles():
    env = leader_follower_v0.parallel_env(max_cycles=37, leader="stop")
    env.reset(seed=0)
    for step in range(1, 38):
        _, _, terms, truncs, infos = env.step(zeros(env))
        assert all(truncs.values()) == (step == 37)
        assert not any(terms.values())
    assert env.agents == []
    assert infos["follower_1"]["time"] == pytest.approx(37 * 0.05)


def test_latency_delays_the_observed_poses():
    kwargs = dict(init="random", leader="random", dynamics="kinematic")
    fresh = leader_follower_v0.parallel_env(**kwargs)
    late = leader_follower_v0.parallel_env(latency=3, **kwargs)
    fresh_obs = [fresh.reset(seed=5)[0]]
    late_obs = [late.reset(seed=5)[0]]
    rng = np.random.default_rng(1)
    for _ in range(10):
        actions = {a: rng.uniform(-0.2, 0.2, 2).astype(np.float32) for a in fresh.agents}
        fresh_obs.append(fresh.step(actions)[0])
        late_obs.append(late.step(actions)[0])
    for t in range(3, 11):
        for agent in fresh.possible_agents:
            # poses are three steps old; the last-action entries are current
            assert late_obs[t][agent][:LAST_ACTION].tobytes() == fresh_obs[t - 3][agent][:LAST_ACTION].tobytes()
            assert late_obs[t][agent][LAST_ACTION:].tobytes() == fresh_obs[t][agent][LAST_ACTION:].tobytes()
    assert late_obs[1]["follower_1"][:LAST_ACTION].tobytes() == late_obs[0]["follower_1"][:LAST_ACTION].tobytes()


def test_pose_noise_perturbs_observations_but_not_rewards():
    kwargs = dict(init="random", leader="circle")
    clean = leader_follower_v0.parallel_env(**kwargs)
    noisy = leader_follower_v0.parallel_env(pose_noise=0.01, heading_noise=0.02, **kwargs)
    clean.reset(seed=4)
    noisy.reset(seed=4)
    diffs = []
    for _ in range(50):
        a = clean.step(zeros(clean))
        b = noisy.step(zeros(noisy))
        assert a[1] == b[1]  # rewards use the true poses
        diffs.append(b[0]["follower_1"][REF:REF + 2] - a[0]["follower_1"][REF:REF + 2])
    diffs = np.array(diffs)
    # the relative position of two noisy points: std ≈ sqrt(2) × 1 cm per axis (plus heading noise)
    assert 0.008 < diffs.std() < 0.04
    assert abs(diffs.mean()) < 0.01


def test_paper_starts_are_the_papers():
    env = leader_follower_v0.parallel_env(init="paper_outside", robot=RobotParams(body_radius=0.05))
    env.reset(seed=0)
    assert env.unwrapped.poses() == [(0.0, 0.0, 0.0), (-0.8, 0.15, 0.0), (-0.9, -0.7, 0.3)]
    env = leader_follower_v0.parallel_env(init="paper_inside")
    env.reset(seed=0)
    poses = env.unwrapped.poses()
    d = env.unwrapped.spec.robot.d
    assert output_point(*poses[1], d) == pytest.approx((-0.4330127, 0.25))
    assert output_point(*poses[2], d) == pytest.approx((-0.30, 0.45))


def test_random_starts_are_seeded_and_never_overlap():
    env = leader_follower_v0.parallel_env(init="random", formation="wedge")
    h = env.unwrapped.spec.robot.body_radius
    seen = set()
    for seed in range(40):
        env.reset(seed=seed)
        poses = env.unwrapped.poses()
        seen.add(poses[1])
        for i in range(5):
            for j in range(i + 1, 5):
                assert math.dist(poses[i][:2], poses[j][:2]) >= 2 * h
    assert len(seen) == 40
    env.reset(seed=3)
    first = env.unwrapped.poses()
    env.reset(seed=3)
    assert env.unwrapped.poses() == first


def test_reset_options_choose_the_start():
    env = leader_follower_v0.parallel_env()
    env.reset(seed=0, options={"init": "paper_outside"})
    assert env.unwrapped.poses()[1] == (-0.8, 0.15, 0.0)
    with pytest.warns(UserWarning, match="unknown options"):
        env.reset(seed=0, options={"speed": 2})


def test_state_is_the_pose_and_velocity_of_every_robot():
    env = leader_follower_v0.parallel_env(formation="wedge", leader="circle", robot=RobotParams.ideal())
    env.reset(seed=0)
    for _ in range(3):
        env.step(zeros(env))
    state = env.state().reshape(5, 6)
    poses = env.unwrapped.poses()
    assert state[:, 0] == pytest.approx([p[0] for p in poses], abs=1e-6)
    assert state[:, 2] == pytest.approx([math.cos(p[2]) for p in poses], abs=1e-6)
    assert state[0, 4:] == pytest.approx([0.1, 0.1])  # the circle leader's (v0, ω0)
    assert env.state_space.shape == (30,)


def test_spec_exposes_what_a_policy_needs():
    env = leader_follower_v0.env(formation="wedge", dynamics="kinematic")
    spec = env.unwrapped.spec
    assert spec.formation.n_followers == 4 and spec.robot.d == 0.04 and spec.dt == 0.05
    assert spec.agents == tuple(env.possible_agents)


@pytest.mark.parametrize("arena", [0.8, 0.6])
def test_random_starts_in_a_small_arena_always_fit(arena):
    """arena=0.8 used to be accepted, then 15 of 60 random starts put a robot outside it."""
    env = leader_follower_v0.parallel_env(arena=arena, init="random", walls=True)
    room = arena - env.unwrapped.spec.robot.body_radius
    for seed in range(60):
        env.reset(seed=seed)
        assert all(abs(x) <= room and abs(y) <= room for x, y, _ in env.unwrapped.poses())


def test_a_fixed_start_that_leaves_the_arena_is_refused_when_the_env_is_made():
    """The paper's outside start puts follower 1 at (−0.8, 0.15) m: in an arena of half-width
    0.75 m the env refuses it when made, naming the start and the arena (it used to be accepted
    and fail at the first reset); in a larger arena it runs."""
    with pytest.raises(ValueError, match="init='paper_outside'.*arena"):
        leader_follower_v0.parallel_env(formation="triangle", init="paper_outside", arena=0.75)
    obs, _ = leader_follower_v0.parallel_env(formation="triangle", init="paper_outside", arena=1.5).reset(seed=0)
    assert len(obs) == 2


@pytest.mark.parametrize("init", ["paper_outside", "paper_inside", "formation"])
@pytest.mark.parametrize("arena", [0.5, 0.7, 0.75, 0.8, 0.85, 1.0, 1.3])
def test_a_fixed_start_is_refused_up_front_or_every_reset_runs(init, arena):
    try:
        env = leader_follower_v0.parallel_env(formation="triangle", init=init, arena=arena)
    except ValueError as err:
        assert "arena" in str(err)
        return
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        assert len(obs) == 2


def test_random_starts_in_a_large_arena_are_those_of_no_arena():
    """The arena only rejects draws that leave it: starts far from the walls do not change."""
    for seed in range(5):
        a = leader_follower_v0.parallel_env(arena=8.0, init="random")
        b = leader_follower_v0.parallel_env(arena=None, init="random")
        a.reset(seed=seed)
        b.reset(seed=seed)
        assert a.poses() == b.poses()


def test_a_formation_too_tight_for_random_starts_is_refused_up_front():
    """Goals closer than ``2h + RANDOM_MARGIN``: the formation start is fine, random ones are not."""
    from formation_env.formation import FormationSpec

    # two followers 0.1 m apart: they do not touch (2h = 0.095 m), but leave no margin
    tight = FormationSpec((((0,), (-0.3, 0.05)), ((0,), (-0.3, -0.05))))
    env = leader_follower_v0.parallel_env(formation=tight, leader="stop")
    with pytest.raises(ValueError, match="init='random': the goals of robots 1 and 2 are 0.100 m apart"):
        leader_follower_v0.parallel_env(formation=tight, leader="stop", init="random")
    env.reset(seed=0)
    before = env.poses()
    with pytest.raises(ValueError, match="init='random'"):
        env.reset(seed=0, options={"init": "random"})
    assert env.poses() == before


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"dt": 30.0, "dynamics": "kinematic"}, "dt must be ≤ 1 s"),
        ({"dt": 1e-9}, "dt must be ≥ 0.0001 s"),
        ({"latency": 10**12}, "latency must be an integer ≤ 1000"),
        ({"pose_noise": 1e308, "arena": None}, "pose_noise must be ≤ 10 m"),
        ({"heading_noise": 1e308}, "heading_noise must be ≤ 6.28319 rad"),
        ({"physics_substeps": 10**9}, "physics_substeps must be an integer ≤ 1000"),
        ({"arena": 1e300}, "arena must be ≤ 10000 m"),
        ({"error_scale": 1e-160}, "error_scale must be ≥ 1e-06 m"),
        ({"error_scale": 1e-200}, "error_scale"),
        ({"effort_weight": 1e308}, "effort_weight must be ≤ 1e\\+09"),
        ({"collision_penalty": 1e308}, "collision_penalty must be ≤ 1e\\+09"),
    ],
)
def test_unphysical_parameters_are_refused_with_their_bound(kwargs, message):
    with pytest.raises(ValueError, match=message):
        leader_follower_v0.parallel_env(**kwargs)


def test_extreme_but_allowed_weights_give_finite_rewards():
    robot = RobotParams(v_max=0.01, omega_max=0.01)
    env = leader_follower_v0.parallel_env(
        error_scale=1e-6, effort_weight=1e9, collision_penalty=1e9, robot=robot, leader="stop", init="random"
    )
    env.reset(seed=0)
    for _ in range(5):
        _, rewards, *_ = env.step({a: np.array([1e30, -1e30]) for a in env.agents})
        assert all(math.isfinite(r) and r < 0 for r in rewards.values())


def test_a_long_period_keeps_the_state_in_the_state_space():
    env = leader_follower_v0.parallel_env(dynamics="kinematic", dt=1.0, arena=3.0, leader="stop", max_cycles=50)
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.array([0.5, 0.0], np.float32) for a in env.agents})
        assert env.state_space.contains(env.state())


@pytest.mark.parametrize("method", ["state", "desired_points", "poses"])
def test_reading_before_the_first_reset_or_after_close_says_what_to_call(method):
    env = leader_follower_v0.parallel_env()
    with pytest.raises(RuntimeError, match=rf"{method}\(\) called before the first reset\(\): call reset\(\)"):
        getattr(env, method)()
    env.reset(seed=0)
    getattr(env, method)()
    env.close()
    with pytest.raises(RuntimeError, match=rf"{method}\(\) called after close\(\): call reset\(\)"):
        getattr(env, method)()
    env.reset(seed=0)  # a reset after close builds the world again
    assert len(getattr(env, method)()) > 0


@pytest.mark.parametrize("dynamics", ["pymunk", "kinematic"])
def test_step_before_reset_after_close_and_after_the_end_say_what_to_call(dynamics):
    env = leader_follower_v0.parallel_env(dynamics=dynamics, max_cycles=1)
    with pytest.raises(RuntimeError, match="before the first reset"):
        env.step({})
    env.reset(seed=0)
    env.step(zeros(env))
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step({})
    env.reset(seed=0)
    env.close()
    assert env.agents == []
    with pytest.raises(RuntimeError, match=r"after close\(\): call reset"):
        env.step({a: ZERO for a in env.possible_agents})
    env.reset(seed=0)
    env.step(zeros(env))


@pytest.mark.parametrize("formation", ["triangle", "line", "column", "wedge", "diamond"])
def test_parent_velocities_are_padded_to_two_rows_with_a_mask(formation):
    env = leader_follower_v0.parallel_env(formation=formation, robot=RobotParams.ideal())
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.array([0.2, 0.5], np.float32) for a in env.agents})
    spec = env.unwrapped.spec.formation
    state = env.state().reshape(-1, 6)
    for k, agent in enumerate(env.possible_agents, start=1):
        parents = spec.parents(k)
        velocities, mask = np.asarray(infos[agent]["parent_velocities"]), infos[agent]["parent_mask"]
        assert velocities.shape == (2, 2) and mask == tuple(i < len(parents) for i in range(2))
        for row, j in enumerate(parents):
            assert velocities[row] == pytest.approx(state[j, 4:6], rel=1e-6)
        assert np.all(velocities[len(parents):] == 0.0)
