"""The fast kernel (:class:`formation_env.frame.FrameKernel`) is the twin of the readable reference
(:func:`formation_env.observation.observe`, :func:`formation_env.reward.reward` and the errors of
:mod:`formation_env.reward`).

Equal means: every flag (masks, contact, outside, collision, saturation, parent mask) and every
pass-through value (leader input, time, commands) exactly; every computed float within
``TOL = 1e-12`` (absolute, and relative for the reward). Not bit for bit because the two compute
the same formula in different ways: the kernel uses the angle-difference identities
(``cos θj cos θk + sin θj sin θk`` for ``cos(θj − θk)``), folds ``dt / error_scale²`` into one
constant, and calls ``math`` where the reference calls numpy's ufuncs; each differs by a few ulps.
A flag decided by a distance is compared exactly unless that distance lies within ``TOL`` of its
threshold (where a few ulps may honestly flip it).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, reject, settings
from hypothesis import strategies as st

import formation_env.leader_follower_v0 as lf
from formation_env import PRESETS, FollowerSpec, FormationSpec, RobotParams, preset
from formation_env.frame import ONE_PARENT, TWO_PARENTS, FrameKernel, true_refs
from formation_env.geometry import frame_geometry
from formation_env.observation import (
    NEIGHBOUR_SIZE,
    OBS_SIZE,
    ObservationModel,
    leader_estimates,
    observation_layout,
    observation_size,
    observe,
    parent_velocities,
)
from formation_env.reward import (
    RewardWeights,
    chart_error,
    global_error,
    global_goal,
    in_contact,
    local_error,
    local_goal,
    nearest_distances,
    outside,
    reward,
)

TOL = 1e-12
INFO_KEYS = {
    "local_error", "global_error", "chart_error", "min_center_distance", "collision", "saturated",
    "leader_input", "parent_velocities", "parent_mask", "time",
}
TWIN = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def random_formations(draw) -> FormationSpec:
    """Valid random formations of 1–6 followers: parents earlier in the list, desired points
    spread so that no two bodies overlap in formation (drawn until one is valid)."""
    n = draw(st.integers(1, 6))
    followers = []
    for k in range(1, n + 1):
        parents = tuple(draw(st.lists(st.integers(0, k - 1), min_size=1, max_size=min(2, k), unique=True)))
        r, angle = draw(st.floats(0.3, 2.0)), draw(st.floats(-math.pi, math.pi))
        followers.append(FollowerSpec(parents, (r * math.cos(angle), r * math.sin(angle))))
    try:
        spec = FormationSpec(tuple(followers), name="random")
        spec.check_robot(RobotParams())
    except ValueError:  # coincident points or overlapping bodies: draw another
        reject()
    return spec


formations = st.one_of(st.sampled_from(PRESETS.names()).map(preset), random_formations())


def _close(a, b, what: str, rel: bool = False) -> None:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, what
    rtol = TOL if rel else 0.0
    assert np.allclose(a, b, rtol=rtol, atol=TOL), f"{what}: kernel {a} != reference {b}"


def _flag(kernel_flag, reference_flag, distance, threshold, what: str) -> None:
    if abs(distance - threshold) > TOL:
        assert bool(kernel_flag) == bool(reference_flag), what


def _near_tie(observed, d, k: int, neighbours: int) -> bool:
    """Follower ``k``'s K-th and (K+1)-th (or any two of its first K + 1) nearest other robots are
    at distances within a few ulps: the two computations may honestly order them differently."""
    g = frame_geometry(observed, d)
    rx, ry = g.rows[2], g.rows[3]
    dist = np.sort(np.delete(np.hypot(rx - rx[k], ry - ry[k]), k))[: neighbours + 1]
    return bool(np.any(np.diff(dist) <= 1e-9 * (1.0 + dist[1:])))


def _check_neighbours(kernel_obs, obs, observed, d, neighbours, start=OBS_SIZE) -> None:
    """The neighbour block: equal slot by slot, or as a set of slots at a near-tie of distances."""
    n_other = kernel_obs.shape[0]  # n − 1 other robots for each follower
    for k in range(kernel_obs.shape[0]):
        a = kernel_obs[k, start:].reshape(neighbours, NEIGHBOUR_SIZE)
        b = obs[k, start:].astype(np.float32).reshape(neighbours, NEIGHBOUR_SIZE)
        found = min(neighbours, n_other)
        assert (a[:, 0] == b[:, 0]).all() and (a[:found, 0] == 1.0).all() and not a[found:].any()
        if _near_tie(observed, d, k + 1, neighbours):
            a, b = a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])]
        assert np.allclose(a, b, rtol=2e-7, atol=1e-9), (k, a, b)


def _check_frame(
    spec, robot, weights, dt, arena, bound, frame, state, neighbours=0, shape="parent", received=None
) -> None:
    """Every field of the kernel's ``frame`` against the reference on ``state``; with
    ``shape="leader"`` also the relayed estimates (``received``: what the kernel was handed)."""
    poses, observed, action, body, saturated, u0, t = state
    m = spec.n_followers
    layout = observation_layout(neighbours, shape)
    estimates = None
    if shape == "leader":
        estimates = leader_estimates(spec, frame_geometry(np.asarray(observed, dtype=float), robot.d), received)
        _close(frame.estimates, estimates, "the relayed estimates of the leader frame")
    else:
        assert frame.estimates is None
    obs = observe(spec, observed, action, robot.d, bound, neighbours, shape, estimates)
    assert obs.shape == (m, observation_size(neighbours, shape))
    assert obs.shape == (m, layout.neighbour_start + NEIGHBOUR_SIZE * neighbours)
    kernel_obs = np.stack([frame.observations[a] for a in spec.agents])
    assert kernel_obs.dtype == np.float32
    # float32 rounding of values within TOL may differ by one float32 ulp: compare in float32 terms
    start = layout.neighbour_start
    assert np.allclose(kernel_obs[:, :start], obs[:, :start].astype(np.float32), rtol=2e-7, atol=TOL), (
        kernel_obs, obs
    )
    _check_neighbours(kernel_obs, obs, observed, robot.d, neighbours, start)
    for k in range(m):  # the masks exactly, and the absent slot exactly zero
        assert kernel_obs[k, 0] == obs[k, 0] == 1.0 and kernel_obs[k, 7] == obs[k, 7]
        if obs[k, 7] == 0.0:
            assert not kernel_obs[k, 7:14].any()
    rewards = reward(spec, poses, action, robot, weights, dt, shape=shape)
    nearest = nearest_distances(poses)
    two_h = 2.0 * robot.body_radius
    local, glob, chart = local_error(spec, poses, robot.d, shape), global_error(spec, poses, robot.d), chart_error(
        spec, poses, robot.d, shape
    )
    velocities = parent_velocities(spec, body)
    assert list(frame.observations) == list(frame.rewards) == list(frame.infos) == list(spec.agents)
    for k, agent in enumerate(spec.agents):
        info = frame.infos[agent]
        assert set(info) == INFO_KEYS  # a new infos entry must be added to the twin test
        hit = nearest[k + 1] < two_h
        if abs(nearest[k + 1] - two_h) > TOL:
            _close(frame.rewards[agent], rewards[k], f"reward of {agent}", rel=True)
        _flag(info["collision"], hit, nearest[k + 1], two_h, f"collision of {agent}")
        _close(info["local_error"], local[k], f"local_error of {agent}")
        _close(frame.local_errors[k], local[k], f"Frame.local_errors of {agent}")
        _close(info["global_error"], glob[k], f"global_error of {agent}")
        l_err, psi_err = info["chart_error"]
        _close(l_err, chart[k, 0], f"chart l of {agent}")
        if abs(abs(chart[k, 1]) - math.pi) > TOL:  # at the ridge ±π are one angle
            _close(psi_err, chart[k, 1], f"chart ψ of {agent}")
        assert -math.pi < psi_err <= math.pi
        _close(info["min_center_distance"], nearest[k + 1], f"min_center_distance of {agent}")
        assert info["saturated"] == saturated[k + 1]
        assert info["leader_input"] == u0 and info["time"] == t
        _close(info["parent_velocities"], velocities[k], f"parent_velocities of {agent}")
        assert info["parent_mask"] == (TWO_PARENTS if len(spec.parents(k + 1)) == 2 else ONE_PARENT)
    _flag(frame.contact, in_contact(poses, robot), nearest.min(), two_h, "contact")
    if arena is not None:
        edge = np.abs(poses[:, :2]).max()
        _flag(frame.outside, outside(poses, arena), edge, arena, "outside")
    else:
        assert not frame.outside and not outside(poses, None)


class Recorder:
    """Wraps ``true_refs`` to remember the poses each measured ``Refs`` came from."""

    def __init__(self) -> None:
        self.poses: dict[int, np.ndarray] = {}

    def __call__(self, x, y, theta, d):
        refs = true_refs(x, y, theta, d)
        self.poses[id(refs)] = np.column_stack((x, y, theta)).astype(float)
        return refs


def _env_state(env, recorder):
    w = env._world
    poses = np.column_stack((w.x, w.y, w.theta)).astype(float)
    observed = recorder.poses[id(env._history[0])] if env._measured else poses
    action = np.column_stack((env._last_v, env._last_w)).astype(float)
    body = np.column_stack((env._v_body, env._w_body)).astype(float)
    return poses, observed, action, body, list(env._drive.saturated), env._u0, env._cycle * env._dt


@TWIN
@given(
    spec=formations,
    dynamics=st.sampled_from(("pymunk", "kinematic")),
    noise=st.sampled_from(((0.0, 0.0, 0), (0.01, 0.05, 0), (0.0, 0.0, 2), (0.02, 0.1, 3))),
    arena=st.sampled_from((None, 4.0, 8.0)),
    weights=st.tuples(st.floats(0.01, 1.0), st.floats(0.0, 5.0), st.floats(0.0, 100.0)),
    seed=st.integers(0, 2**31 - 1),
    neighbours=st.sampled_from((0, 1, 3, 8)),
    shape=st.sampled_from(("parent", "leader")),
    relay_latency=st.integers(0, 3),
)
def test_the_kernel_is_the_twin_of_the_reference_in_both_worlds(
    spec, dynamics, noise, arena, weights, seed, neighbours, shape, relay_latency
):
    """Envs driven by random actions (random starts, noise and latency, both shape modes, every relay
    latency); after the reset and every step the kernel's frame equals the reference on the env's
    state, the relayed estimates the reference's from what the kernel received."""
    pose_noise, heading_noise, latency = noise
    recorder = Recorder()
    mp = pytest.MonkeyPatch()
    mp.setattr(lf, "true_refs", recorder)
    try:
        env = lf.parallel_env(
            formation=spec,
            dynamics=dynamics,
            init="random" if arena is not None else "formation",
            arena=arena,
            max_cycles=15,
            pose_noise=pose_noise,
            heading_noise=heading_noise,
            latency=latency,
            error_scale=weights[0],
            effort_weight=weights[1],
            collision_penalty=weights[2],
            neighbours=neighbours,
            shape=shape,
            relay_latency=relay_latency,
        )
    except ValueError as err:  # e.g. a random formation too large for the arena's random starts
        mp.undo()
        assert "arena" in str(err) or "random" in str(err)
        event("refused by the env")
        return
    try:
        args = (spec, env.spec.robot, env.spec.reward, env.spec.dt, arena, env._observer.bound)
        env.reset(seed=seed)
        assert env.observation_space(spec.agents[0]).shape == (observation_size(neighbours, shape),)
        _check_frame(*args, env._frame, _env_state(env, recorder), neighbours, shape)
        rng = np.random.default_rng(seed)
        while env.agents:
            actions = {a: rng.uniform(-1.0, 1.0, 2).astype(np.float32) * [0.6, 8.0] for a in env.agents}
            received = env._received()  # what the kernel receives in this step
            env.step(actions)
            _check_frame(*args, env._frame, _env_state(env, recorder), neighbours, shape, received)
            assert all(env.observation_space(a).contains(o) for a, o in env._frame.observations.items())
        event(f"steps checked: {env._cycle}")
    finally:
        mp.undo()
        env.close()


@st.composite
def states(draw, n: int, count: int):
    """``count`` random states of ``n`` robots: poses, observed poses, commands, body velocities."""
    scale = draw(st.sampled_from((0.3, 2.0, 50.0)))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    poses = np.concatenate((rng.uniform(-scale, scale, (count, n, 2)), rng.uniform(-10, 10, (count, n, 1))), -1)
    observed = poses + rng.normal(0.0, draw(st.sampled_from((0.0, 0.01, 1.0))), poses.shape)
    action = rng.uniform(-2.0, 2.0, (count, n, 2))
    body = rng.uniform(-2.0, 2.0, (count, n, 2))
    return poses, observed, action, body


@TWIN
@given(spec=formations, data=st.data())
def test_the_kernel_is_the_twin_of_the_batched_reference_at_random_states(spec, data):
    """Random poses anywhere (headings far outside (−π, π]), observed refs, commands, both shape modes
    with random received estimates of the leader frame (or none: no relay latency): the reference
    evaluated once on the batch equals the kernel called on each state."""
    robot = RobotParams()
    weights, dt, arena, bound = RewardWeights(0.1, 0.5, 7.0), 0.05, 20.0, 30.0
    count = 8
    neighbours = data.draw(st.sampled_from((0, 1, 2, 3, 8)))
    shape = data.draw(st.sampled_from(("parent", "leader")))
    poses, observed, action, body = data.draw(states(spec.n_robots, count))
    received = None
    if shape == "leader" and data.draw(st.booleans()):  # estimates as sent some steps ago: any pose
        angle = np.random.default_rng(count).uniform(-9.0, 9.0, (count, spec.n_robots))
        offset = np.random.default_rng(count + 1).uniform(-3.0, 3.0, (count, spec.n_robots, 2))
        received = np.concatenate((offset, np.cos(angle)[..., None], np.sin(angle)[..., None]), axis=-1)
        received[:, 0] = (0.0, 0.0, 1.0, 0.0)
    model = ObservationModel(spec, robot, bound, neighbours, shape)
    kernel = FrameKernel(spec, robot, weights, dt, model, arena)
    seen = frame_geometry(observed, robot.d)
    estimates = leader_estimates(spec, seen, received) if shape == "leader" else None
    obs = observe(spec, observed, action, robot.d, bound, neighbours, shape, estimates)  # one call for the batch
    rewards = reward(spec, poses, action, robot, weights, dt, shape=shape)
    for b in range(count):
        x, y, th = (poses[b, :, i].tolist() for i in range(3))
        refs = true_refs(*(observed[b, :, i].tolist() for i in range(3)), robot.d)
        saturated = [bool(i % 2) for i in range(spec.n_robots)]
        sent = None if received is None else [tuple(row) for row in received[b].tolist()]
        frame = kernel(
            x, y, th, action[b, :, 0].tolist(), action[b, :, 1].tolist(), saturated,
            body[b, :, 0].tolist(), body[b, :, 1].tolist(), (0.1, -0.2), 1.5, refs, sent,
        )
        state = (poses[b], observed[b], action[b], body[b], saturated, (0.1, -0.2), 1.5)
        _check_frame(spec, robot, weights, dt, arena, bound, frame, state, neighbours, shape, sent)
        # the batched call is the per-state call
        single = None if estimates is None else estimates[b]
        assert np.array_equal(obs[b], observe(spec, observed[b], action[b], robot.d, bound, neighbours, shape, single))
        assert np.array_equal(rewards[b], reward(spec, poses[b], action[b], robot, weights, dt, shape=shape))


def test_the_reference_reward_is_the_formula():
    """A hand-computed case: one follower 0.1 m behind its goal, full-scale commands, in contact."""
    spec = FormationSpec([FollowerSpec((0,), (-0.5, 0.0))])
    robot = RobotParams()
    weights = RewardWeights(error_scale=0.1, effort_weight=0.01, collision_penalty=10.0)
    d = robot.d
    poses = np.array([[0.0, 0.0, 0.0], [-0.6 - d, 0.0, 0.0]])
    action = np.array([[0.0, 0.0], [robot.v_max, robot.omega_max]])
    assert local_error(spec, poses, d)[0] == pytest.approx(0.1, abs=1e-15)
    expected = -((0.1 / 0.1) ** 2 + 0.01 * 2.0) * 0.05
    assert reward(spec, poses, action, robot, weights, 0.05)[0] == pytest.approx(expected, abs=1e-15)
    touching = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])  # centres 0.05 m < 2h apart
    no_penalty = RewardWeights(error_scale=0.1, effort_weight=0.01, collision_penalty=0.0)
    def r(state, w):
        return reward(spec, state, action, robot, w, 0.05)[0]

    assert r(touching, no_penalty) - r(touching, weights) == pytest.approx(10.0, abs=1e-12)
    assert in_contact(touching, robot) and not in_contact(poses, robot)
    assert r(poses, no_penalty) == r(poses, weights)  # no contact, no penalty


def test_a_missing_second_parent_is_zero_and_the_wrap_is_bit_for_bit():
    from formation_env.geometry import wrap_angle, wrap_angles

    angles = np.array([-math.pi, math.pi, 3 * math.pi, -3 * math.pi, 1e6, -1e6, 0.0, -0.0, 7.5, 2 * math.pi])
    angles = np.concatenate((angles, np.random.default_rng(0).uniform(-1e3, 1e3, 1000)))
    assert [wrap_angle(a) for a in angles.tolist()] == wrap_angles(angles).tolist()
    spec = preset("line")
    obs = observe(spec, np.zeros((3, 3)) + [[0, 0, 0], [0, 1, 0], [0, -1, 0]], np.zeros((3, 2)), 0.04, 10.0)
    assert not obs[:, 7:14].any() and (obs[:, 0] == 1.0).all()


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda s, r: observe(s, np.zeros((2, 3)), np.zeros((3, 2)), r.d, 1.0), r"poses must have shape .*3, 3"),
        (lambda s, r: observe(s, np.zeros((3, 3)), np.zeros((3,)), r.d, 10.0), r"last_action must have shape"),
        (lambda s, r: observe(s, np.full((3, 3), np.nan), np.zeros((3, 2)), r.d, 10.0), "poses is not finite"),
        (lambda s, r: reward(s, np.zeros((3, 3)), [["fast", 0]] * 3, r, RewardWeights(), 0.05), "action must be"),
        (lambda s, r: local_error(s, np.zeros((4, 3)), r.d), r"poses must have shape \(\.\.\., 3, 3\), got \(4, 3\)"),
        (lambda s, r: nearest_distances(np.zeros(3)), r"poses must have shape \(\.\.\., 1, 3\)"),
        (lambda s, r: outside(np.zeros((3, 2)), 4.0), r"poses must have shape"),
        (lambda s, r: parent_velocities(s, np.zeros((3, 3))), r"body_velocities must have shape \(\.\.\., 3, 2\)"),
    ],
)
def test_the_reference_refuses_bad_arrays_naming_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call(preset("triangle"), RobotParams())


@TWIN
@given(spec=formations, data=st.data())
def test_one_shared_frame_geometry_gives_what_each_function_computes_alone(spec, data):
    """The frame's geometry computed once (``frame_geometry``) and handed to every reference
    function gives bit for bit what each computes from the poses on its own, and
    ``nearest_distances`` (each pair measured once) is the brute-force minimum over all pairs."""
    robot = RobotParams()
    poses, observed, action, _ = data.draw(states(spec.n_robots, 5))
    d, bound = robot.d, 30.0
    seen, true = frame_geometry(observed, d), frame_geometry(poses, d)
    assert np.array_equal(observe(spec, seen, action, d, bound), observe(spec, observed, action, d, bound))
    for fn in (local_error, global_error, chart_error, local_goal):
        assert np.array_equal(fn(spec, true, d), fn(spec, poses, d)), fn.__name__
    assert np.array_equal(global_goal(spec, true), global_goal(spec, poses))
    weights = RewardWeights(0.1, 0.5, 7.0)
    shared, alone = (reward(spec, state, action, robot, weights, 0.05) for state in (true, poses))
    assert np.array_equal(shared, alone)
    assert np.array_equal(outside(true, 4.0), outside(poses, 4.0))
    gaps = np.hypot(*np.moveaxis(poses[:, :, None, :2] - poses[:, None, :, :2], -1, 0))
    gaps[:, np.arange(spec.n_robots), np.arange(spec.n_robots)] = np.inf
    assert np.array_equal(nearest_distances(true), gaps.min(axis=-1))
    assert np.array_equal(nearest_distances(poses), gaps.min(axis=-1))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 9), seed=st.integers(0, 2**31 - 1))
def test_nearest_distances_is_the_minimum_over_all_pairs_for_any_number_of_robots(n, seed):
    poses = np.random.default_rng(seed).uniform(-1.0, 1.0, (4, n, 3))
    gaps = np.hypot(*np.moveaxis(poses[:, :, None, :2] - poses[:, None, :, :2], -1, 0))
    gaps[:, np.arange(n), np.arange(n)] = np.inf
    assert np.array_equal(nearest_distances(poses), gaps.min(axis=-1))


def test_a_frame_geometry_of_another_formation_or_d_is_refused():
    spec, robot = preset("triangle"), RobotParams()
    g = frame_geometry(np.zeros((3, 3)), robot.d)
    with pytest.raises(ValueError, match=r"poses is the geometry of 3 robots, expected 4"):
        local_error(_four(), g, robot.d)
    with pytest.raises(ValueError, match=r"poses is the geometry for d = 0.04 m, expected d = 0.05 m"):
        observe(spec, frame_geometry(np.zeros((3, 3)), 0.04), np.zeros((3, 2)), 0.05, 10.0)


def _four() -> FormationSpec:
    followers = (FollowerSpec((0,), (-0.5, 0.3)), FollowerSpec((0,), (-0.5, -0.3)), FollowerSpec((1, 2), (-1.0, 0.0)))
    return FormationSpec(list(followers))


@settings(max_examples=40, deadline=None)
@given(shape=st.lists(st.integers(1, 5), min_size=1, max_size=3), seed=st.integers(0, 2**31 - 1))
def test_the_short_axis_reductions_are_numpys(shape, seed):
    from formation_env.geometry import last_axis_max, last_axis_min

    values = np.random.default_rng(seed).normal(size=shape)
    values[values > 1.5] = np.inf
    assert np.array_equal(last_axis_min(values), values.min(axis=-1))
    assert np.array_equal(last_axis_max(values), values.max(axis=-1))
