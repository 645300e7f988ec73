"""The neighbour block of the observation (``neighbours=K``) and ``leader_follower_v1``.

The block is held to its definition (hand-computed cases and a brute-force pure-Python
search over random robots), the kernel to the reference in ``tests/test_frame.py``; v0
with its default ``neighbours=0`` is bit for bit the env it was before the keyword existed
(digests over episodes in both worlds); the baselines that decode only the parent slots
drive v1 as they drive v0.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines import make_policy
from baselines.observations import decode_observation
from formation_env import FollowerSpec, FormationSpec, RobotParams, leader_follower_v0, leader_follower_v1
from formation_env.frame import FrameKernel, true_refs
from formation_env.geometry import frame_geometry
from formation_env.observation import (
    NEIGHBOUR_SIZE,
    OBS_SIZE,
    ObservationModel,
    check_observation,
    neighbour_block,
    observation_size,
    observe,
)
from formation_env.reward import RewardWeights

D = 0.03  # output-point distance of the default robot (m)


def _brute_force(poses: np.ndarray, d: float, k_max: int, bound: float) -> np.ndarray:
    """The definition on Python floats: sort the other robots by distance of their reference
    point from follower k's output point (stable: ties to the lower index), rotate into k's frame."""
    n = len(poses)
    ref = [(x, y) if i == 0 else (x + d * math.cos(t), y + d * math.sin(t)) for i, (x, y, t) in enumerate(poses)]
    rows = []
    for k in range(1, n):
        px, py = ref[k]
        c, s = math.cos(poses[k][2]), math.sin(poses[k][2])
        others = sorted((j for j in range(n) if j != k), key=lambda j: (ref[j][0] - px) ** 2 + (ref[j][1] - py) ** 2)
        row = []
        for j in others[:k_max]:
            dx, dy = ref[j][0] - px, ref[j][1] - py
            row += [1.0, min(bound, max(-bound, c * dx + s * dy)), min(bound, max(-bound, c * dy - s * dx))]
        rows.append(row + [0.0] * (NEIGHBOUR_SIZE * k_max - len(row)))
    return np.array(rows)


def test_a_hand_computed_block_nearest_first_in_the_followers_frame():
    """Leader at the origin; follower 1 at (1, 0) heading +y; follower 2 at (1, 0.5) heading +x.

    Follower 1's output point is (1, 0.03); in its frame (x along +y, y along −x) the leader
    (−1, −0.03) world-relative is (−0.03, 1.0) and follower 2's output point (1.03, 0.5) is
    (0.47, −0.03) — nearer, so first. Two slots of K = 3 are filled, the third masked."""
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [1.0, 0.5, 0.0]])
    block = neighbour_block(frame_geometry(poses, D), 3, 10.0).reshape(2, 3, NEIGHBOUR_SIZE)
    np.testing.assert_allclose(block[0], [[1.0, 0.47, -0.03], [1.0, -0.03, 1.0], [0.0, 0.0, 0.0]], atol=1e-12)
    # follower 2 at (1.03, 0.5), heading +x: follower 1's output point (1, 0.03) at (−0.03, −0.47),
    # the leader at (−1.03, −0.5)
    np.testing.assert_allclose(block[1], [[1.0, -0.03, -0.47], [1.0, -1.03, -0.5], [0.0, 0.0, 0.0]], atol=1e-12)


def test_ties_go_to_the_lower_index_and_positions_are_clipped():
    """Followers 1 and 2 at the same distance from follower 3: slot 1 is follower 1's."""
    poses = np.array([[5.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [-D, 0.0, 0.0]])
    block = neighbour_block(frame_geometry(poses, D), 3, 2.0)[2].reshape(3, NEIGHBOUR_SIZE)
    np.testing.assert_allclose(block, [[1.0, D, 1.0], [1.0, D, -1.0], [1.0, 2.0, 0.0]], atol=1e-12)  # 5 m → 2


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(2, 12),
    k_max=st.integers(0, 14),
    scale=st.sampled_from((0.05, 1.0, 30.0)),
    bound=st.sampled_from((0.5, 100.0)),
    seed=st.integers(0, 2**31 - 1),
    snap=st.booleans(),
)
def test_the_block_is_the_brute_force_definition(n, k_max, scale, bound, seed, snap):
    """Random robots (snapped to a coarse grid for exact ties when ``snap``), any K (more than
    the other robots too): the reference is the stable pure-Python search, and its batched
    call is its per-state call."""
    rng = np.random.default_rng(seed)
    poses = np.concatenate((rng.uniform(-scale, scale, (3, n, 2)), rng.uniform(-4, 4, (3, n, 1))), -1)
    if snap:
        poses[..., :2] = np.round(poses[..., :2] / scale * 2) * scale / 2
        poses[..., 2] = 0.0  # headings equal: equal output-point shifts keep the ties exact
    block = neighbour_block(frame_geometry(poses, D), k_max, bound)
    assert block.shape == (3, n - 1, NEIGHBOUR_SIZE * k_max)
    for b in range(3):
        np.testing.assert_allclose(block[b], _brute_force(poses[b].tolist(), D, k_max, bound), rtol=1e-12, atol=1e-12)
        assert np.array_equal(block[b], neighbour_block(frame_geometry(poses[b], D), k_max, bound))


def test_observe_appends_the_block_after_v0s_layout():
    spec = FormationSpec([FollowerSpec((0,), (-0.5, 0.0)), FollowerSpec((0, 1), (-0.5, 0.5))])
    rng = np.random.default_rng(1)
    poses, action = rng.uniform(-1, 1, (3, 3)), rng.uniform(-1, 1, (3, 2))
    plain = observe(spec, poses, action, D, 10.0)
    wide = observe(spec, poses, action, D, 10.0, neighbours=4)
    assert plain.shape == (2, OBS_SIZE) and wide.shape == (2, observation_size(4)) == (2, OBS_SIZE + 12)
    assert np.array_equal(wide[:, :OBS_SIZE], plain)
    assert np.array_equal(wide[:, OBS_SIZE:], neighbour_block(frame_geometry(poses, D), 4, 10.0))


@pytest.mark.parametrize("bad", [-1, 1.5, True, "3", None])
def test_a_bad_neighbours_keyword_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="neighbours"):
        leader_follower_v0.parallel_env(neighbours=bad)
    with pytest.raises(ValueError, match="neighbours"):
        leader_follower_v1.parallel_env(neighbours=bad)
    with pytest.raises(ValueError, match="neighbours"):
        observe(FormationSpec([FollowerSpec((0,), (-0.5, 0.0))]), np.zeros((2, 3)), np.zeros((2, 2)), D, 1.0, bad)


#: sha256 (first 16 hex digits) of observations, rewards and nearest distances of v0 episodes, recorded
#: before the ``neighbours`` keyword existed: ``(dynamics, formation, init, seed, extra keywords)``
V0_DIGESTS = {
    ("pymunk", "triangle", "formation", 0, ()): "9633e7b02f640501",
    ("pymunk", "wedge", "random", 1, ()): "d9fcd7e641b9e6c6",
    ("pymunk", "column", "random", 2, (("pose_noise", 0.01), ("latency", 2))): "a6a29d06c626ab11",
    ("kinematic", "triangle", "formation", 0, ()): "b6749b88cc2b5b02",
    ("kinematic", "wedge", "random", 1, ()): "1cf45294104cfb95",
    ("kinematic", "column", "random", 2, (("pose_noise", 0.01), ("latency", 2))): "1e4536810b70f000",
}


def _digest(module, dynamics, formation, init, seed, **kwargs) -> str:
    env = module.parallel_env(
        formation=formation, leader="circle", init=init, dynamics=dynamics, max_cycles=60, **kwargs
    )
    h = hashlib.sha256()
    obs, infos = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    while env.agents:
        for a in sorted(obs):
            h.update(np.asarray(obs[a]).tobytes())
        actions = {a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents}
        obs, rewards, _, _, infos = env.step(actions)
        for a in sorted(rewards):
            h.update(np.float64(rewards[a]).tobytes())
            h.update(np.float64(infos[a]["min_center_distance"]).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("key", list(V0_DIGESTS))
def test_v0_by_default_is_bit_for_bit_the_env_before_the_keyword(key):
    dynamics, formation, init, seed, extra = key
    assert _digest(leader_follower_v0, dynamics, formation, init, seed, **dict(extra)) == V0_DIGESTS[key]
    # and v1 with neighbours=0 and the parents' goals (shape="parent") is v0
    assert _digest(
        leader_follower_v1, dynamics, formation, init, seed, neighbours=0, shape="parent", **dict(extra)
    ) == V0_DIGESTS[key]


def test_v1_defaults_to_k_default_neighbours_and_names_itself():
    env = leader_follower_v1.parallel_env(formation="diamond", dynamics="kinematic")
    assert env.metadata["name"] == "leader_follower_v1" and leader_follower_v0.parallel_env().metadata["name"] == (
        "leader_follower_v0"
    )
    size = observation_size(leader_follower_v1.K_DEFAULT, leader_follower_v1.SHAPE_DEFAULT)
    assert env.spec.neighbours == leader_follower_v1.K_DEFAULT == 3
    obs, _ = env.reset(seed=0)
    assert env.observation_space("follower_1").shape == (size,)
    assert all(o.shape == (size,) and env.observation_space(a).contains(o) for a, o in obs.items())
    aec = leader_follower_v1.env(formation="triangle")
    aec.reset(seed=0)
    assert aec.observation_space("follower_1").shape == (size,)
    assert aec.observe("follower_1").shape == (size,)


@pytest.mark.parametrize("policy", ["nf", "ll", "lpsi"])
def test_policies_that_read_the_parent_slots_drive_v1_as_v0(policy):
    """The NF and Desai (l–l, l–ψ) policies decode slots 1–2 only: on v1 with the parents' goals
    (``shape="parent"``) they give v0's commands exactly, the neighbour block notwithstanding."""
    trajectories = []
    for module, shape in ((leader_follower_v0, {}), (leader_follower_v1, {"shape": "parent"})):
        env = module.parallel_env(
            formation="wedge", leader="circle", init="random", dynamics="kinematic", max_cycles=80, **shape
        )
        controller = make_policy(policy, env)
        obs, infos = env.reset(seed=4)
        commands = []
        while env.agents:
            actions = controller(obs, infos)
            commands.append(np.array([actions[a] for a in sorted(actions)]))
            obs, _, _, _, infos = env.step(actions)
        trajectories.append(np.array(commands))
    assert np.array_equal(trajectories[0], trajectories[1])


def test_the_decoder_takes_a_longer_observation_and_refuses_a_ragged_length():
    env = leader_follower_v1.parallel_env(formation="triangle", dynamics="kinematic", neighbours=2, shape="parent")
    obs, _ = env.reset(seed=0)
    decoded = decode_observation("follower_1", obs["follower_1"])
    assert decoded == decode_observation("follower_1", obs["follower_1"][:OBS_SIZE])
    assert len(check_observation("follower_1", obs["follower_1"])) == OBS_SIZE + 2 * NEIGHBOUR_SIZE
    for size in (OBS_SIZE - 1, OBS_SIZE + 1, OBS_SIZE + 2, OBS_SIZE + 5):  # OBS_SIZE + 4: the leader frame
        with pytest.raises(ValueError, match="follower_1.*per neighbour slot"):
            check_observation("follower_1", np.zeros(size, dtype=np.float32))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(2, 20),
    k_max=st.integers(1, 22),
    scale=st.sampled_from((0.05, 1.0, 30.0)),
    seed=st.integers(0, 2**31 - 1),
    snap=st.booleans(),
)
def test_the_kernels_python_and_numpy_searches_agree_bit_for_bit(n, k_max, scale, seed, snap):
    """Whichever search the kernel picks by formation size, the observation is the same bits
    (same float operations, stable order); both equal the reference's block."""
    spec = FormationSpec(tuple(FollowerSpec((k,), (-0.3 * (k + 1), 0.0)) for k in range(n - 1)))  # a column
    robot, bound = RobotParams(), 2.0
    kernel = FrameKernel(spec, robot, RewardWeights(), 0.05, ObservationModel(spec, robot, bound, k_max), None)
    rng = np.random.default_rng(seed)
    poses = np.concatenate((rng.uniform(-scale, scale, (n, 2)), rng.uniform(-4, 4, (n, 1))), -1)
    if snap:
        poses[:, :2] = np.round(poses[:, :2] / scale * 2) * scale / 2
    refs = true_refs(*(poses[:, i].tolist() for i in range(3)), robot.d)
    python, numpy_ = kernel._neighbour_rows_python(*refs), kernel._neighbour_rows_numpy(*refs)
    assert python == numpy_
    reference = neighbour_block(frame_geometry(poses, robot.d), k_max, bound)
    np.testing.assert_allclose(np.array(python), reference, rtol=1e-12, atol=1e-12)


def test_the_learned_policy_trained_on_v0_refuses_v1_saying_the_lengths():
    env = leader_follower_v1.parallel_env(formation="triangle", dynamics="kinematic")
    with pytest.raises(ValueError, match="16 entries; this env's have 29"):
        make_policy("learned", env)
    assert make_policy(
        "learned", leader_follower_v1.parallel_env(formation="triangle", neighbours=0, shape="parent")
    ) is not None
