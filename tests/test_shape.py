"""Every preset keeps its shape in the leader's frame (``shape="leader"``, ``leader_follower_v1``).

* the relayed leader frame of the observation is the honest relay: each follower composes its
  measurement of its first parent with that parent's estimate of ``relay_latency`` steps ago,
  exact with true poses at rest (after one latency per hop), exact at once with no latency;
* in ``shape="leader"`` local and global errors coincide by definition, the chart error is the
  slot's, the reward uses it; ``shape="parent"`` (v0's default) is left as it was;
* the navigation-function and Desai policies read their chart goals from the block: from 100
  random starts with the leader stopped every preset ends below 1 cm of its leader-frame shape,
  and with a moving leader v1's global error is within 20 % of v0's local error (one link of the law).
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
from test_frame import formations  # noqa: E402
from test_vector_env import _run_twins  # noqa: E402

from baselines import NavigationFunctionPolicy, make_policy  # noqa: E402
from baselines.nf_policy import FollowerController, NFOptions, follower_geometry  # noqa: E402
from baselines.observations import (  # noqa: E402
    ChartGoal,
    Parent,
    chart_goal,
    chart_goal_point,
    observed_slot,
    parents_from_poses,
    slot_from_poses,
)
from formation_env import PRESETS, RobotParams, leader_follower_v0, leader_follower_v1, preset  # noqa: E402
from formation_env.geometry import frame_geometry  # noqa: E402
from formation_env.observation import (  # noqa: E402
    LEADER_FRAME,
    LEADER_FRAME_SIZE,
    OBS_SIZE,
    check_observation,
    layout_of_size,
    leader_estimates,
    leader_frame_block,
    neighbour_start,
    observation_layout,
    observe,
)
from formation_env.reward import chart_error, global_error, global_goal, local_error, local_goal, reward  # noqa: E402

PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ROBOT = RobotParams()


def _depth(formation, k: int) -> int:
    """Hops from the leader to follower ``k`` along first parents."""
    return 0 if k == 0 else 1 + _depth(formation, formation.parents(k)[0])


def _true_block(formation, poses, d):
    """``R(θ_k)ᵀ (g_k − p_k)`` and ``(cos, sin)(θ0 − θ_k)`` of every follower, from the poses."""
    g = frame_geometry(poses, d)
    goals = global_goal(formation, g)
    th = poses[..., 1:, 2]
    dx, dy = goals[..., 0] - g.rx[..., 1:], goals[..., 1] - g.ry[..., 1:]
    c, s = np.cos(th), np.sin(th)
    rel = poses[..., :1, 2] - th
    return np.stack((c * dx + s * dy, c * dy - s * dx, np.cos(rel), np.sin(rel)), axis=-1)


def _poses(rng, n, scale=2.0):
    return np.column_stack((rng.uniform(-scale, scale, (n, 2)), rng.uniform(-7.0, 7.0, n)))


# --- the layout ---------------------------------------------------------------------------------


def test_v0_keeps_the_parents_goals_and_v1_defaults_to_the_leader_frame():
    v0 = leader_follower_v0.parallel_env(formation="wedge")
    v1 = leader_follower_v1.parallel_env(formation="wedge")
    assert (v0.spec.shape, v1.spec.shape) == ("parent", "leader")
    assert v0.spec.relay_latency == v1.spec.relay_latency == 1
    assert v0.observation_space("follower_1").shape == (16,)
    assert v1.observation_space("follower_1").shape == (16 + 4 + 3 * 3,)
    layout = observation_layout(3, "leader")
    assert (layout.leader_frame, layout.neighbour_start, layout.size) == (16, 20, 29)
    assert neighbour_start("parent") == OBS_SIZE and neighbour_start("leader") == OBS_SIZE + LEADER_FRAME_SIZE
    # the block's bounds: positions within the observation bound, cos and sin within ±1
    space = v1.observation_space("follower_1")
    assert space.low[LEADER_FRAME + 2] == -1.0 and space.high[LEADER_FRAME + 3] == 1.0
    assert space.high[LEADER_FRAME] == space.high[1] > 1.0


@pytest.mark.parametrize("neighbours", [0, 1, 5])
@pytest.mark.parametrize("shape", ["parent", "leader"])
def test_the_layout_is_found_again_from_the_length(neighbours, shape):
    layout = observation_layout(neighbours, shape)
    assert layout_of_size(layout.size) == layout
    check_observation("follower_1", np.zeros(layout.size, dtype=np.float32))


@pytest.mark.parametrize("size", [15, 17, 18, 21, 24])
def test_a_length_of_neither_layout_is_refused_naming_the_agent(size):
    with pytest.raises(ValueError, match="follower_2"):
        check_observation("follower_2", np.zeros(size, dtype=np.float32))
    with pytest.raises(ValueError, match="leader frame"):
        layout_of_size(size)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"shape": "global"}, r"shape must be one of \['parent', 'leader'\]"), ({"shape": 1}, "shape must be"),
     ({"relay_latency": -1}, "relay_latency"), ({"relay_latency": 1.5}, "relay_latency"),
     ({"relay_latency": 10**6}, "relay_latency")],
)
def test_bad_shape_keywords_are_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        leader_follower_v1.parallel_env(**kwargs)


# --- the relay ----------------------------------------------------------------------------------


@PROPERTY
@given(formation=formations, seed=st.integers(0, 2**31 - 1))
def test_with_no_latency_and_true_poses_the_block_is_the_true_slot(formation, seed):
    """Anywhere, headings far outside (−π, π]: the composition down the hierarchy is exact."""
    poses = _poses(np.random.default_rng(seed), formation.n_robots)
    g = frame_geometry(poses, ROBOT.d)
    estimates = leader_estimates(formation, g)
    block = leader_frame_block(formation, estimates, math.inf)
    assert np.allclose(block, _true_block(formation, poses, ROBOT.d), atol=1e-9)
    assert np.allclose(estimates[0], (0.0, 0.0, 1.0, 0.0))
    obs = observe(formation, g, np.zeros((formation.n_robots, 2)), ROBOT.d, 1e9, 2, "leader")
    assert np.array_equal(obs[:, LEADER_FRAME:LEADER_FRAME + 4], block)
    parent_mode = observe(formation, g, np.zeros((formation.n_robots, 2)), ROBOT.d, 1e9)
    assert np.array_equal(obs[:, :OBS_SIZE], parent_mode[:, :OBS_SIZE])
    for k in range(1, formation.n_robots):  # the policies' own true slot
        pose_list = [tuple(p) for p in poses]
        assert np.allclose(slot_from_poses(pose_list, formation, ROBOT.d, k), block[k - 1, :2], atol=1e-9)


@PROPERTY
@given(formation=formations, latency=st.integers(1, 3), seed=st.integers(0, 2**31 - 1))
def test_each_hop_adds_one_relay_latency_and_at_rest_the_estimate_becomes_exact(formation, latency, seed):
    """A reference relay run by hand: ``E(t) = M(t) ∘ E_parent(t − L)``, the reset's estimate before.
    Poses that stop moving give the true slot after ``L`` steps per hop, not before (a hop of
    stale estimate shows while the poses still move)."""
    rng = np.random.default_rng(seed)
    n = formation.n_robots
    moving = [_poses(rng, n) for _ in range(6)]
    still = moving[-1]
    depth = max(_depth(formation, k) for k in range(1, n))
    history = [leader_estimates(formation, frame_geometry(moving[0], ROBOT.d))] * latency
    for t, poses in enumerate(moving[1:] + [still] * (depth * latency + 1), start=1):
        g = frame_geometry(poses, ROBOT.d)
        estimates = leader_estimates(formation, g, history[-latency])
        history.append(estimates)
        truth = _true_block(formation, poses, ROBOT.d)
        block = leader_frame_block(formation, estimates, math.inf)
        at_rest_for = t - (len(moving) - 1)
        for k in range(1, n):
            hops = _depth(formation, k)
            if hops == 1:  # a child of the leader measures it directly
                assert np.allclose(block[k - 1], truth[k - 1], atol=1e-9)
            elif at_rest_for >= (hops - 1) * latency:
                assert np.allclose(block[k - 1], truth[k - 1], atol=1e-9), (k, at_rest_for)
            elif at_rest_for < 0:  # random jumps of every pose: the stale estimate is visibly wrong
                assert not np.allclose(block[k - 1], truth[k - 1], atol=1e-9)


@pytest.mark.parametrize("latency", [0, 1, 3])
def test_the_env_relays_what_the_reference_relay_gives(latency):
    """The env's blocks over a moving, noisy episode are the reference relay on the env's measurements."""
    env = leader_follower_v1.parallel_env(formation="wedge", leader="figure8", init="random", dynamics="kinematic",
                                          pose_noise=0.01, heading_noise=0.02, latency=1, relay_latency=latency,
                                          max_cycles=60, neighbours=0)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    formation = env.spec.formation
    history = None
    while True:
        measured = env._history[0]  # the refs the observation was built from: (rx, ry, c, s)
        rx, ry, c, s = (np.array(v) for v in measured)
        th = np.arctan2(s, c)
        centres = np.column_stack((rx - np.r_[0.0, [ROBOT.d] * (len(rx) - 1)] * c,
                                   ry - np.r_[0.0, [ROBOT.d] * (len(ry) - 1)] * s, th))
        seen = frame_geometry(centres, ROBOT.d)
        received = None if (history is None or latency == 0) else history[-latency]
        estimates = leader_estimates(formation, seen, received)
        history = [estimates] * latency if history is None else history + [estimates]
        block = leader_frame_block(formation, estimates, env._observer.bound)
        got = np.stack([obs[a][LEADER_FRAME:LEADER_FRAME + 4] for a in env.possible_agents])
        assert np.allclose(got, block, atol=1e-6)
        if not env.agents:
            break
        obs, *_ = env.step({a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents})


def test_the_relay_is_no_privileged_state():
    """What is relayed is built from measurements: with heading noise the block is off the true
    slot by about the noise, and the same seed gives the same block bit for bit."""
    def blocks(noise, seed):
        env = leader_follower_v1.parallel_env(formation="column", leader="stop", dynamics="kinematic",
                                              heading_noise=noise, max_cycles=5)
        obs, _ = env.reset(seed=seed)
        return np.stack([obs[a][LEADER_FRAME:LEADER_FRAME + 2] for a in env.possible_agents])

    exact, noisy = blocks(0.0, 1), blocks(0.05, 1)
    assert np.allclose(exact, 0.0, atol=1e-6)  # in formation, at the slot
    assert 1e-4 < np.abs(noisy).max() < 0.2
    assert np.array_equal(noisy, blocks(0.05, 1))


# --- the metrics --------------------------------------------------------------------------------


@PROPERTY
@given(formation=formations, seed=st.integers(0, 2**31 - 1))
def test_in_leader_mode_local_is_global_and_the_chart_error_is_the_slots(formation, seed):
    rng = np.random.default_rng(seed)
    poses = _poses(rng, formation.n_robots)
    d = ROBOT.d
    assert np.array_equal(local_error(formation, poses, d, "leader"), global_error(formation, poses, d))
    assert np.array_equal(local_goal(formation, poses, d, "leader"), global_goal(formation, poses))
    action = rng.uniform(-1, 1, (formation.n_robots, 2))
    weights = leader_follower_v1.parallel_env().spec.reward
    expected = reward(formation, poses, action, ROBOT, weights, 0.05, errors=global_error(formation, poses, d))
    assert np.array_equal(reward(formation, poses, action, ROBOT, weights, 0.05, shape="leader"), expected)
    # every follower on its slot (the slots depend on the leader alone): no local or chart error, whatever
    # the headings; a step of ε from the slot away from its last parent is the chart error (ε, 0)
    at = _slot_poses(formation, poses)
    assert np.allclose(chart_error(formation, at, d, "leader"), 0.0, atol=1e-9)
    g = frame_geometry(at, d)
    b = np.array([formation.parents(k)[-1] for k in range(1, formation.n_robots)])
    away = g.points[1:] - g.points[b]
    unit = away / np.linalg.norm(away, axis=-1, keepdims=True)
    eps = 0.01
    k = formation.n_robots - 1  # the last follower is nobody's parent: moving it moves no slot bearing
    moved = at.copy()
    moved[k, :2] += eps * unit[k - 1]
    chart = chart_error(formation, moved, d, "leader")
    assert np.allclose(chart[k - 1], (eps, 0.0), atol=1e-9)
    # a follower at its slot has zero local error whatever its parents' headings
    assert np.allclose(local_error(formation, _slot_poses(formation, poses), d, "leader"), 0.0, atol=1e-9)


def _slot_poses(formation, poses):
    """Every follower's output point moved onto its slot (headings kept)."""
    out = poses.copy()
    g = frame_geometry(out, ROBOT.d)
    slots = global_goal(formation, g)
    out[1:, 0] = slots[:, 0] - ROBOT.d * np.cos(out[1:, 2])
    out[1:, 1] = slots[:, 1] - ROBOT.d * np.sin(out[1:, 2])
    return out


def test_the_infos_of_leader_mode_measure_against_the_slot():
    env = leader_follower_v1.parallel_env(formation="column", leader="circle", init="random", dynamics="kinematic",
                                          max_cycles=30)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    while env.agents:
        _, rewards, _, _, infos = env.step({a: rng.uniform(-0.2, 0.2, 2).astype(np.float32) for a in env.agents})
        for info in infos.values():
            assert info["local_error"] == info["global_error"]
            assert abs(info["chart_error"][0]) <= info["local_error"] + 1e-12  # |l − l_des| ≤ |p − g|


def test_shape_parent_ignores_the_relay_latency_bit_for_bit():
    """v0's meaning is untouched: ``relay_latency`` changes nothing in ``shape="parent"``."""
    runs = []
    for latency in (0, 1, 4):
        env = leader_follower_v0.parallel_env(formation="wedge", leader="random", init="random", pose_noise=0.01,
                                              dynamics="kinematic", max_cycles=40, relay_latency=latency)
        obs, _ = env.reset(seed=5)
        trace = [np.concatenate(list(obs.values()))]
        rng = np.random.default_rng(2)
        while env.agents:
            obs, r, *_ , infos = env.step({a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents})
            trace.append(np.concatenate(list(obs.values()) + [list(r.values())]
                                        + [[i["local_error"], i["global_error"]] for i in infos.values()]))
        runs.append(trace)
    for other in runs[1:]:
        assert all(np.array_equal(a, b) for a, b in zip(runs[0], other))


# --- the vector env -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "config",
    [
        {"formation": "wedge", "leader": "random", "init": "random", "pose_noise": 0.01, "latency": 2,
         "max_cycles": 120, "shape": "leader", "relay_latency": 2, "neighbours": 3},
        {"formation": "diamond", "leader": "circle", "init": "random", "max_cycles": 90, "shape": "leader",
         "relay_latency": 0},
        {"formation": "column", "leader": "figure8", "init": "random", "heading_noise": 0.05, "max_cycles": 100,
         "shape": "leader", "relay_latency": 1},
    ],
)
def test_the_batch_in_leader_mode_is_the_single_env(config):
    """Observations (the block included), rewards and infos of every env of the batch are the single
    kinematic env's within 1e-9 over 300 steps with resets (the relay history reset with each env)."""
    assert _run_twins(config, [1, 2, 3], 300, 4) >= 3


def test_v1_vector_env_defaults_to_the_leader_frame():
    venv = leader_follower_v1.vector_env(2, formation="triangle")
    assert venv.spec.shape == "leader" and venv.single_observation_space.shape == (29,)


# --- the policies -------------------------------------------------------------------------------


@PROPERTY
@given(
    parents=st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-math.pi, math.pi)), min_size=1,
                     max_size=2),
    slot=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
)
def test_chart_goal_and_its_point_are_inverse(parents, slot):
    seen = [Parent(x, y, math.cos(a), math.sin(a)) for x, y, a in parents]
    if len(seen) == 2 and math.hypot(seen[1].x - seen[0].x, seen[1].y - seen[0].y) < 1e-6:
        return  # no base direction
    goal = chart_goal(seen, slot)
    assert goal.l >= 0.0 and -math.pi <= goal.psi <= math.pi
    assert np.allclose(chart_goal_point(seen, goal), slot, atol=1e-9)


@pytest.mark.parametrize("name", PRESETS.names())
def test_with_the_nominal_slot_the_leader_mode_controller_is_the_papers(name):
    """A follower whose slot is the point its parents' actual poses ask for (and whose two parents
    keep their desired spacing) gets the paper's command: the per-call goal is the constant one."""
    formation = preset(name)
    opts = NFOptions()
    rng = np.random.default_rng(0)
    for k in range(1, formation.n_robots):
        for _ in range(50):
            controller = FollowerController(follower_geometry(formation, k, ROBOT, opts), ROBOT, opts,
                                            formation.parents(k)[0] == 0)
            twin = FollowerController(follower_geometry(formation, k, ROBOT, opts), ROBOT, opts,
                                      formation.parents(k)[0] == 0)
            g = controller.geometry
            angle = rng.uniform(-math.pi, math.pi)
            if controller.two:  # parents at their desired spacing, anywhere around the follower
                ax, ay = rng.uniform(-1, 1, 2)
                a = Parent(ax, ay, 1.0, 0.0)
                b = Parent(ax + g.l10des * math.cos(angle), ay + g.l10des * math.sin(angle), 1.0, 0.0)
                seen = [a, b]
                nominal = ChartGoal(g.l21des, g.psi21des)
            else:
                x, y = rng.uniform(-1, 1, 2)
                seen = [Parent(x, y, math.cos(angle), math.sin(angle))]
                nominal = ChartGoal(g.l_des, g.psi_des)
            slot = chart_goal_point(seen, nominal)
            v, w, _ = controller.command(seen, chart_goal(seen, slot))
            v2, w2, _ = twin.command(seen)
            assert np.allclose((v, w), (v2, w2), atol=1e-9, rtol=1e-9), (name, k)


def test_nf_in_leader_mode_refuses_an_observation_without_the_block():
    env = leader_follower_v0.parallel_env(formation="column")
    obs, _ = env.reset(seed=0)
    policy = NavigationFunctionPolicy(env.spec.formation, env.spec.robot, shape="leader")
    with pytest.raises(ValueError, match="follower_1 has 16 entries, the layout of shape='parent'"):
        policy(obs)
    with pytest.raises(ValueError, match="shape must be one of"):
        NavigationFunctionPolicy(env.spec.formation, env.spec.robot, shape="slot")
    with pytest.raises(ValueError, match="follower_2.*no relayed leader frame"):
        observed_slot("follower_2", obs["follower_2"])


@pytest.mark.parametrize("policy", ["nf", "ll", "lpsi"])
def test_a_policy_reads_only_its_own_modes_layout(policy):
    """A parent-mode policy given a leader-mode observation (or a vector of a leader-mode length,
    such as two v0 observations end to end: 32 = 20 + 3·4) refuses it naming the follower, rather
    than reading the block as neighbours; and the other way round."""
    v0 = leader_follower_v0.parallel_env(formation="triangle", dynamics="kinematic")
    v1 = leader_follower_v1.parallel_env(formation="triangle", dynamics="kinematic")
    obs0, _ = v0.reset(seed=0)
    obs1, _ = v1.reset(seed=0)
    parent_mode, leader_mode = make_policy(policy, v0), make_policy(policy, v1)
    with pytest.raises(ValueError, match="follower_1 has 29 entries, the layout of shape='leader'"):
        parent_mode({**obs0, "follower_1": obs1["follower_1"]})
    with pytest.raises(ValueError, match="follower_2 has 32 entries"):
        parent_mode({**obs0, "follower_2": np.concatenate([obs0["follower_2"]] * 2)})
    with pytest.raises(ValueError, match="follower_1 has 16 entries, the layout of shape='parent'"):
        leader_mode({**obs1, "follower_1": obs0["follower_1"]})
    assert set(parent_mode(obs0)) == set(leader_mode(obs1)) == {"follower_1", "follower_2"}


def _final_global(module, formation, leader, seed, steps, policy="nf", **kwargs):
    env = module.parallel_env(formation=formation, leader=leader, init="random", dynamics="kinematic",
                              max_cycles=steps, terminate_on_collision=False, **kwargs)
    pol = make_policy(policy, env)
    obs, infos = env.reset(seed=seed)
    pol.reset()
    local, glob = [], []
    while env.agents:
        obs, _, _, _, infos = env.step(pol(obs, infos))
        local.append([i["local_error"] for i in infos.values()])
        glob.append([i["global_error"] for i in infos.values()])
    return np.array(local), np.array(glob)


@pytest.mark.parametrize("name", PRESETS.names())
def test_leader_stopped_every_preset_keeps_its_shape_from_100_random_starts(name):
    """NF on v1, kinematic world, 20 s: every follower's leader-frame error below 1 cm at the end
    (v0 leaves column and wedge rotated by up to ~1 m; contacts between non-parents are another
    matter, so robots are not stopped by them here)."""
    worst = max(_final_global(leader_follower_v1, name, "stop", seed, 400)[1][-1].max() for seed in range(100))
    assert worst < 0.01, f"{name}: final global error {worst:.4f} m"


@pytest.mark.slow
@pytest.mark.parametrize("name", PRESETS.names())
def test_leader_stopped_every_preset_keeps_its_shape_in_pymunk(name):
    """The same in the pymunk world, 20 random starts per preset, 30 s (contacts push, not stop)."""
    worst = 0.0
    for seed in range(20):
        env = leader_follower_v1.parallel_env(formation=name, leader="stop", init="random", max_cycles=600,
                                              terminate_on_collision=False)
        policy = make_policy("nf", env)
        obs, infos = env.reset(seed=seed)
        while env.agents:
            obs, _, _, _, infos = env.step(policy(obs))
        worst = max(worst, max(i["global_error"] for i in infos.values()))
    assert worst < 0.01, f"{name}: final global error {worst:.4f} m"


def test_v0_leaves_the_column_rotated_where_v1_does_not():
    """The defect this mode removes: a one-parent follower whose parent is a follower."""
    _, g0 = _final_global(leader_follower_v0, "column", "stop", 1, 400)
    _, g1 = _final_global(leader_follower_v1, "column", "stop", 1, 400)
    assert g0[-1].max() > 0.1 and g1[-1].max() < 0.01


@pytest.mark.parametrize("name", PRESETS.names())
def test_moving_leader_v1_global_error_is_within_20_percent_of_one_link_of_the_law(name):
    """Circle, mean over the steps after 400: v1's global error against v0's (paper frame) local error."""
    l0, _ = _final_global(leader_follower_v0, name, "circle", 0, 1200)
    _, g1 = _final_global(leader_follower_v1, name, "circle", 0, 1200)
    ratio = g1[400:].mean() / l0[400:].mean()
    assert ratio < 1.2, f"{name}: v1 global / v0 local = {ratio:.3f}"


@pytest.mark.parametrize("policy", ["ll", "lpsi"])
def test_desai_laws_keep_the_shape_in_leader_mode(policy):
    """l–l and l–ψ read the slot too: the wedge from a random start ends in its leader-frame shape
    (within the dead band's few millimetres) where v0 leaves it rotated."""
    _, g0 = _final_global(leader_follower_v0, "wedge", "stop", 1, 600, policy)
    _, g1 = _final_global(leader_follower_v1, "wedge", "stop", 1, 600, policy)
    assert g0[-1].max() > 0.1 and g1[-1].max() < 0.01


def test_act_from_poses_in_leader_mode_is_the_policy_on_exact_observations():
    """The host computing the slot centrally (``act_from_poses``) gives what the relay gives once the
    estimates are exact (no noise, no relay latency)."""
    env = leader_follower_v1.parallel_env(formation="wedge", leader="circle", init="random", dynamics="kinematic",
                                          relay_latency=0, max_cycles=50)
    obs, _ = env.reset(seed=2)
    a, b = make_policy("nf", env), make_policy("nf", env)
    for _ in range(50):
        from_obs = a(obs)
        from_poses = b.act_from_poses(env.unwrapped.poses())
        for agent in env.possible_agents:
            assert np.allclose(from_obs[agent], from_poses[agent], atol=1e-4)
        obs, *_ = env.step(from_obs)
    # the parents the host sees are the observation's
    poses = env.unwrapped.poses()
    seen = parents_from_poses(poses, env.spec.formation, env.spec.robot.d, 3)
    assert np.allclose(seen[0][:2], obs["follower_3"][1:3], atol=1e-5)


# --- fuzz: arbitrary observations, random formations ---------------------------------------------

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


@FUZZ
@given(name=st.sampled_from(PRESETS.names()), policy=st.sampled_from(["nf", "ll", "lpsi"]), data=st.data())
def test_leader_mode_policies_answer_any_observation_inside_the_space(name, policy, data):
    """Any v1 observation with the formation's masks, its slot estimate anywhere inside the space
    (on a parent, between two parents, at the bound, on the follower): a finite command inside
    the action box for every follower, never a NaN or a raise (the infeasible goals take the rule
    of docs §12)."""
    env = leader_follower_v1.parallel_env(formation=name, dynamics="kinematic", neighbours=0)
    obs, _ = env.reset(seed=0)
    controller = make_policy(policy, env)
    bound = float(env.observation_space("follower_1").high[1])
    special = st.sampled_from((0.0, bound, -bound, 1e-9))
    for agent, o in obs.items():
        o = o.copy()
        for i in (1, 2, 8, 9, LEADER_FRAME, LEADER_FRAME + 1):
            o[i] = data.draw(st.one_of(special, st.floats(-bound, bound, width=32)), label=f"{agent}[{i}]")
        if data.draw(st.booleans(), label="slot on a parent"):
            o[LEADER_FRAME:LEADER_FRAME + 2] = o[1:3]
        if data.draw(st.booleans(), label="parents coincide") and o[7] == 1.0:
            o[8:10] = o[1:3]
        angle = data.draw(st.floats(-math.pi, math.pi), label="heading")
        o[3:5] = (math.cos(angle), math.sin(angle))
        obs[agent] = o
        assert env.observation_space(agent).contains(o)
    actions = controller(obs)
    for agent, a in actions.items():
        assert np.all(np.isfinite(a)) and env.action_space(agent).contains(a), (agent, a)


@st.composite
def served_formations(draw):
    """Random formations (``test_frame.formations``) that the NF policy serves, spread enough that a
    random start stays inside the arena."""
    formation = draw(formations)
    try:
        NavigationFunctionPolicy(formation, ROBOT)
    except ValueError:
        reject()
    return formation


@settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "12")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(formation=served_formations(), seed=st.integers(0, 2**31 - 1), latency=st.integers(0, 2))
def test_random_formations_keep_their_shape_in_the_leader_frame(formation, seed, latency):
    """The class of the defect: any hierarchy (chains of one-parent followers, two parents that are
    followers), leader stopped, a random start: v1 ends with every follower's leader-frame error
    below 1 cm — v0 on such chains ends turned by up to metres."""
    try:
        env = leader_follower_v1.parallel_env(formation=formation, leader="stop", init="random", dynamics="kinematic",
                                              max_cycles=800, terminate_on_collision=False, relay_latency=latency,
                                              arena=20.0)
    except ValueError:  # random starts the formation cannot have (goals too close)
        return
    policy = make_policy("nf", env)
    obs, infos = env.reset(seed=seed)
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs))
    worst = max(i["global_error"] for i in infos.values())
    assert worst < 0.01, f"{formation}: final global error {worst:.4f} m"


def test_the_real_robot_env_keeps_the_shape_in_leader_mode():
    """The hardware env is v0's class: ``shape="leader"`` passes through to it, the observation has
    the block, and NF forms the column in the leader's frame through emulated robots."""
    pytest.importorskip("serial")
    from formation_env.hardware.harness import emulated_run

    with emulated_run(formation="column", leader="stop", init="random", seed=1, max_cycles=400,
                      shape="leader") as run:
        env = run.env
        assert env.spec.shape == "leader" and env.observation_space("follower_1").shape == (20,)
        policy = NavigationFunctionPolicy.for_env(env)
        obs, infos = env.reset(seed=1)
        while env.agents:
            obs, _, _, _, infos = env.step(policy(obs))
        worst = max(i["global_error"] for i in infos.values())
        assert worst < 0.02, worst


def test_leader_mode_is_deterministic_and_a_copy_continues_bit_for_bit():
    """Same seed, same trajectory; a deep copy mid-episode carries the relay history with it."""
    import copy

    def run(env, steps, seed=None):
        if seed is not None:
            env.reset(seed=seed)
        rng = np.random.default_rng(9)
        out = []
        for _ in range(steps):
            obs, r, *_ = env.step({a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents})
            out.append(np.concatenate(list(obs.values()) + [list(r.values())]))
        return np.array(out)

    make = lambda: leader_follower_v1.parallel_env(formation="diamond", leader="random", init="random",  # noqa: E731
                                                   pose_noise=0.01, latency=1, relay_latency=2, max_cycles=500,
                                                   dynamics="kinematic")
    a, b = make(), make()
    assert np.array_equal(run(a, 50, seed=4), run(b, 50, seed=4))
    twin = copy.deepcopy(a)
    assert np.array_equal(run(a, 30), run(twin, 30))


def test_infeasible_per_call_goals_take_the_documented_rule():
    """docs §12: a one-parent goal on top of its parent keeps l_des half the nominal gap above the
    barrier; a two-parent goal on the parents' segment (outside function infeasible) keeps the
    formation's constants for that call; a feasible one gets the triangle's, l10des the formation's."""
    formation = preset("triangle")
    opts = NFOptions()
    one = FollowerController(follower_geometry(formation, 1, ROBOT, opts), ROBOT, opts, True)
    parent = [Parent(0.4, 0.1, 1.0, 0.0)]
    geometry, point = one.goal_geometry(parent, chart_goal(parent, (0.4, 0.1)))
    nominal = one.geometry
    assert geometry.l_des == pytest.approx(nominal.a + 0.5 * (nominal.l_des - nominal.a))
    assert geometry.a == nominal.a and point == pytest.approx((0.4, 0.1))
    two = FollowerController(follower_geometry(formation, 2, ROBOT, opts), ROBOT, opts, True)
    parents = [Parent(0.5, 0.2, 1.0, 0.0), Parent(0.5, -0.3, 1.0, 0.0)]
    on_segment = chart_goal(parents, (0.5, 0.0))
    assert two.goal_geometry(parents, on_segment)[0] is two.geometry
    parents = [Parent(0.5, 0.2, 1.0, 0.0), Parent(0.5, -0.6, 1.0, 0.0)]  # 0.8 m apart: scaled by 0.5 / 0.8
    feasible = chart_goal(parents, (0.0, -0.2))
    geometry, _ = two.goal_geometry(parents, feasible)
    assert geometry.l21des == pytest.approx(0.5 / 0.8 * feasible.l)
    assert geometry is not two.geometry and geometry.l10des == pytest.approx(two.geometry.l10des)
    assert geometry.psi21des == pytest.approx(feasible.psi)
    v, w, diag = two.command(parents, on_segment)  # and the law answers with the nominal constants
    assert math.isfinite(v) and math.isfinite(w)


@PROPERTY
@given(name=st.sampled_from(PRESETS.names()), seed=st.integers(0, 2**31 - 1))
def test_the_row_chart_goals_are_the_per_follower_ones(name, seed):
    """``chart_goals`` on rows of observations (for batched policies) is ``observed_chart_goal``
    follower by follower, within 1e-12, on visited and on random observations."""
    from baselines.observations import chart_goals, observed_chart_goal

    env = leader_follower_v1.parallel_env(formation=name, leader="random", init="random", dynamics="kinematic",
                                          pose_noise=0.01, max_cycles=30, terminate_on_collision=False)
    obs, _ = env.reset(seed=seed % 1000)
    rng = np.random.default_rng(seed)
    rows, two, expected = [], [], []
    for step in range(29):
        for k, agent in enumerate(env.possible_agents, start=1):
            o = obs[agent].copy()
            if step % 2:  # a random observation with the formation's masks
                o[1:3], o[8:10], o[LEADER_FRAME:LEADER_FRAME + 2] = rng.uniform(-2, 2, (3, 2))
                angle = rng.uniform(-4, 4)
                o[3:5] = (math.cos(angle), math.sin(angle))
            n_parents = len(env.spec.formation.parents(k))
            rows.append(o)
            two.append(n_parents == 2)
            expected.append(observed_chart_goal(agent, o, n_parents))
        obs, *_ = env.step({a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents})
    l, psi = chart_goals(np.array(rows), np.array(two))
    assert np.allclose(l, [g.l for g in expected], rtol=0, atol=1e-12)
    diff = np.abs(psi - [g.psi for g in expected])
    assert np.all((diff <= 1e-12) | (np.abs(diff - 2 * math.pi) <= 1e-12))
