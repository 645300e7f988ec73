"""The batched navigation-function policy (``NavigationFunctionPolicy.batch``, the twin module
``baselines/nf_batch.py``) against the per-follower reference (``FollowerController`` on the
math of ``baselines/navigation.py``): actions, float64 commands, the whole switching state and
the diagnostics, on random observations (every preset and random formations, every option,
near and far from the goals) and on observations visited by the vector env (random leaders,
starts, noise and latency, episodes restarting in between)."""

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines import navigation as ref
from baselines import nf_batch
from baselines.barriers import TwoParentGeometry, two_parent_geometry
from baselines.navigation import Gains
from baselines.nf_policy import NO_FUNCTION, BatchFollowerController, NavigationFunctionPolicy, goal_floor
from baselines.observations import SLOTS, ChartGoal, chart_goal, observed_parents, observed_slot
from formation_env import FollowerSpec, FormationSpec, leader_follower_v0, leader_follower_v1
from formation_env.apps.compare.batched import plan, run_group
from formation_env.apps.jobs import Job, run_job
from formation_env.formation import PRESETS, preset
from formation_env.observation import (
    HEADING,
    LEADER_FRAME,
    LEADER_FRAME_SIZE,
    LEADER_HEADING,
    MASK,
    NEIGHBOUR_SIZE,
    OBS_SIZE,
    REF,
    SLOT_ESTIMATE,
)
from formation_env.robot import RobotParams

TOL = 1e-9
FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- configurations ---------------------------------------------------------------------------


def random_formation(rng: np.random.Generator) -> FormationSpec:
    """A valid random formation of 1–5 followers (parents earlier in the list), drawn until valid."""
    while True:
        n = int(rng.integers(1, 6))
        followers = []
        for k in range(1, n + 1):
            parents = tuple(sorted(rng.choice(k, size=min(k, int(rng.integers(1, 3))), replace=False).tolist()))
            r, angle = rng.uniform(0.3, 1.5), rng.uniform(-math.pi, math.pi)
            followers.append(FollowerSpec(parents, (r * math.cos(angle), r * math.sin(angle))))
        try:
            spec = FormationSpec(tuple(followers), name="random")
            spec.check_robot(RobotParams())
            NavigationFunctionPolicy(spec, RobotParams())  # the law's charts must be feasible too
            return spec
        except ValueError:
            continue


def random_options(rng: np.random.Generator) -> dict:
    """Every option of ``NFOptions`` drawn (the defaults among them)."""
    pick = lambda *values: values[int(rng.integers(len(values)))]  # noqa: E731
    rest_within = pick(3e-4, 0.0, 2e-3, 0.02)
    return {
        "clearance": pick("paper", "safe"),
        "inside_rate": pick("product", "gradient"),
        "a_in": pick("paper", "uniform"),
        "scaling": pick(True, False),
        "saturation": pick("scale", "clip", "none"),
        "k1": pick(3.0, float(rng.uniform(0.2, 8.0))),
        "k2": pick(3.0, float(rng.uniform(0.2, 8.0))),
        "ka": pick(0.05, 0.0, float(rng.uniform(0.0, 0.2))),
        "kb": pick(0.02, 0.0, float(rng.uniform(0.0, 0.1))),
        "a1": pick(None, None, 0.12),
        "ridge_delta": pick(0.0, 0.05, 0.5),
        "recovery_speed": pick(0.1, 0.0, 0.3),
        "dead_band": pick("lift", "none"),
        "lift_margin": pick(1.2, 1.0, 3.0),
        "rest_within": rest_within,
        "wake_beyond": rest_within + pick(5e-4, 0.0, 0.01),
        "rest_share": pick(0.2, 0.0, 1.0),
    }


def random_robot(rng: np.random.Generator) -> RobotParams:
    """The 3pi, or one with other limits and dead band (saturation and lifting both matter)."""
    if rng.random() < 0.5:
        return RobotParams()
    return RobotParams(v_max=rng.uniform(0.05, 0.5), omega_max=rng.uniform(0.5, 6.0),
                       dead_band=float(rng.choice([0.0, 0.01, 0.05])), wheel_speed_max=rng.uniform(0.1, 0.5))


def random_policy(
    rng: np.random.Generator, formation: FormationSpec, shape: str = "parent"
) -> NavigationFunctionPolicy:
    """A policy with random options and robot; options the formation cannot take are drawn again
    (the defaults after 50 draws: ``random_formation`` makes them feasible)."""
    for _ in range(50):
        try:
            return NavigationFunctionPolicy(formation, random_robot(rng), shape=shape, **random_options(rng))
        except ValueError:  # an infeasible chart (clearance, a1) for this formation
            continue
    return NavigationFunctionPolicy(formation, RobotParams(), shape=shape)


def formation_of(index: int, rng: np.random.Generator) -> FormationSpec:
    names = PRESETS.names()
    return preset(names[index]) if index < len(names) else random_formation(rng)


# --- observations -------------------------------------------------------------------------------


def _one_parent_near_goal(rng, g, n, scale):
    """Parent points whose local goal (:func:`baselines.navigation.goal_distance`) lies ``~scale`` m
    from the output point: ``r = −l_des (cos(θ_p + ψ_des), sin(θ_p + ψ_des)) + noise``."""
    heading = rng.uniform(-math.pi, math.pi, n)
    angle = heading + g.psi_des
    x = -g.l_des * np.cos(angle) + scale * rng.normal(size=n)
    y = -g.l_des * np.sin(angle) + scale * rng.normal(size=n)
    return [(x, y, np.cos(heading), np.sin(heading))]


def _two_parents_near_goal(rng, g, n, scale):
    """Parents whose goal ``r_b + l21des (cos(β10 + ψ21des), …)`` lies ``~scale`` m away (§3)."""
    base = rng.uniform(-math.pi, math.pi, n)
    angle = base + g.psi21des
    bx = -g.l21des * np.cos(angle) + scale * rng.normal(size=n)
    by = -g.l21des * np.sin(angle) + scale * rng.normal(size=n)
    l10 = g.l10des * (1.0 + scale * rng.normal(size=n))
    ax, ay = bx - l10 * np.cos(base), by - l10 * np.sin(base)
    return [(ax, ay) + _heading(rng, n), (bx, by) + _heading(rng, n)]


def _heading(rng, n):
    h = rng.uniform(-math.pi, math.pi, n)
    return np.cos(h), np.sin(h)


def random_observations(policy: NavigationFunctionPolicy, rng: np.random.Generator, n_env: int,
                        neighbours: int = 0) -> np.ndarray:
    """``(n_env, n_followers, 16 + 3 K)`` float32 observations with masks as the formation says:
    per row, parents near the goal (from 1e-6 m to 1 m off, log-uniform: rest, lift and the
    barriers all happen), uniform anywhere within 2 m, on top of the output point, or two
    parents on one point (the charts' singular places)."""
    size = OBS_SIZE + NEIGHBOUR_SIZE * neighbours
    obs = rng.uniform(-2.0, 2.0, (n_env, len(policy.agents), size))
    for index, agent in enumerate(policy.agents):
        geometry = policy.controllers[agent].geometry
        n_parents = policy._n_parents[agent]
        scale = 10.0 ** rng.uniform(-6.0, 0.0, n_env)
        near = (_two_parents_near_goal if n_parents == 2 else _one_parent_near_goal)(rng, geometry, n_env, scale)
        kind = rng.random(n_env)
        for slot, (x, y, c, s) in enumerate(near):
            base = SLOTS[slot]
            far = kind < 0.25
            obs[:, index, base + MASK] = 1.0
            obs[:, index, base + REF] = np.where(far, obs[:, index, base + REF], x)
            obs[:, index, base + REF + 1] = np.where(far, obs[:, index, base + REF + 1], y)
            heading = rng.uniform(-math.pi, math.pi, n_env)
            obs[:, index, base + HEADING] = np.where(far, np.cos(heading), c)
            obs[:, index, base + HEADING + 1] = np.where(far, np.sin(heading), s)
            on_top = (kind > 0.97) & (slot == 0)
            obs[on_top, index, base + REF: base + REF + 2] = 0.0
        if n_parents == 2:  # both parents on one point: the scaling's l10 = 0
            same = kind > 0.95
            obs[same, index, SLOTS[1] + REF: SLOTS[1] + REF + 2] = obs[same, index, REF: REF + 2]
        for slot in range(n_parents, len(SLOTS)):
            obs[:, index, SLOTS[slot] + MASK] = 0.0
    return obs.astype(np.float32)


def leader_observations(policy: NavigationFunctionPolicy, rng: np.random.Generator, n_env: int,
                        neighbours: int = 0) -> np.ndarray:
    """:func:`random_observations` with the relayed leader frame (``20 + 3 K`` entries): per row a
    slot estimate ``~scale`` m from the output point (the parents sit near the formation's goal,
    so the chart goal is near it: rest and lift happen), anywhere within 2 m, on the first parent
    (a one-parent goal under the floor), or, with two parents, on their segment or on parent b
    (an infeasible triangle: the formation's constants are kept)."""
    base = random_observations(policy, rng, n_env, neighbours).astype(np.float64)
    n_fol = base.shape[1]
    block = np.empty((n_env, n_fol, LEADER_FRAME_SIZE))
    for index in range(n_fol):
        scale = 10.0 ** rng.uniform(-6.0, 0.0, n_env)
        slot = scale[:, None] * rng.normal(size=(n_env, 2))
        a, b = base[:, index, REF: REF + 2], base[:, index, SLOTS[1] + REF: SLOTS[1] + REF + 2]
        kind = rng.random(n_env)
        slot = np.where((kind < 0.2)[:, None], rng.uniform(-2.0, 2.0, (n_env, 2)), slot)
        slot = np.where(((kind >= 0.2) & (kind < 0.35))[:, None], a + 0.01 * rng.normal(size=(n_env, 2)), slot)
        if policy._n_parents[policy.agents[index]] == 2:
            on_segment = a + rng.uniform(0.0, 1.0, (n_env, 1)) * (b - a)
            slot = np.where(((kind >= 0.35) & (kind < 0.5))[:, None], on_segment, slot)
            slot = np.where(((kind >= 0.5) & (kind < 0.55))[:, None], b, slot)
        heading = rng.uniform(-math.pi, math.pi, n_env)
        block[:, index, SLOT_ESTIMATE: SLOT_ESTIMATE + 2] = slot
        block[:, index, LEADER_HEADING], block[:, index, LEADER_HEADING + 1] = np.cos(heading), np.sin(heading)
    obs = np.concatenate((base[..., :LEADER_FRAME], block, base[..., LEADER_FRAME:]), axis=-1)
    return obs.astype(np.float32)


def goal_kinds(policy: NavigationFunctionPolicy, sequence: np.ndarray) -> set[str]:
    """Which of the per-call goal rules the scalar reference applies on ``sequence``: ``"floor"``
    (a one-parent ``l`` raised to :func:`goal_floor`), ``"fallback"`` (an infeasible two-parent
    triangle, the formation's constants kept), ``"goal"`` (a two-parent goal's own constants)."""
    kinds = set()
    for row in sequence.reshape(-1, *sequence.shape[-2:]):
        for k, agent in enumerate(policy.agents):
            controller = policy.controllers[agent]
            parents = observed_parents(agent, row[k], policy._n_parents[agent])
            goal = chart_goal(parents, observed_slot(agent, row[k]))
            g = controller.geometry
            if not controller.two:
                kinds |= {"floor"} if goal.l < goal_floor(g.a, g.l_des) else set()
            else:
                kinds.add("fallback" if controller.goal_geometry(parents, goal)[0] is g else "goal")
    return kinds


# --- the reference, env by env --------------------------------------------------------------------


def compare_sequence(policy: NavigationFunctionPolicy, sequence: np.ndarray, fresh: np.ndarray) -> int:
    """Run ``policy.batch`` over ``sequence[t]`` (restarting the envs of ``fresh[t]``) and the
    per-follower reference env by env (reset where ``fresh``), and assert that actions, float64
    commands, switching state and diagnostics agree at every step; the number of comparisons."""
    steps, n_env = sequence.shape[:2]
    policy.reset_batch()
    batched, diagnostics = [], []
    for t in range(steps):
        batched.append(policy.batch(sequence[t], fresh=fresh[t]))
        diagnostics.append(policy.batch_diagnostics)
    count = 0
    for i in range(n_env):
        for t in range(steps):
            if t == 0 or fresh[t, i]:
                policy.reset()
            obs = {agent: sequence[t, i, k] for k, agent in enumerate(policy.agents)}
            for k, agent in enumerate(policy.agents):
                controller = policy.controllers[agent]
                before = (controller.active, controller.previous_psi, controller.resting, controller.last_lift)
                parents = observed_parents(agent, obs[agent], policy._n_parents[agent], policy.shape)
                goal = chart_goal(parents, observed_slot(agent, obs[agent])) if policy.shape == "leader" else None
                v, w, diag = controller.command(parents, goal)
                where = f"env {i}, step {t}, {agent} (state before: {before})"
                same_diagnostics(diagnostics[t][agent], i, diag, (v, w), where)
                sent = np.array((v, w), dtype=np.float32)  # what the dict interface sends
                np.testing.assert_allclose(batched[t][i, k], sent, rtol=0, atol=TOL, err_msg=where)
                count += 1
    return count


def same_diagnostics(batch, i: int, diag, command: tuple[float, float], where: str) -> None:
    """The batch's row ``i`` of one follower is the reference's command and :class:`Diagnostics`."""
    np.testing.assert_allclose(batch.command[i], command, rtol=0, atol=TOL, err_msg=where)
    assert bool(batch.recovery[i]) == (diag.mode == "recovery"), where
    active = None if batch.active[i] == NO_FUNCTION else batch.names[batch.active[i]]
    assert active == diag.active, where
    np.testing.assert_allclose(batch.V[:, i], [diag.V[name] for name in batch.names], rtol=TOL, atol=TOL,
                               err_msg=where)
    np.testing.assert_allclose(batch.psi_error[i], diag.psi_error, rtol=0, atol=TOL, err_msg=where)
    np.testing.assert_allclose(batch.commanded[i], diag.commanded, rtol=0, atol=TOL, err_msg=where)
    np.testing.assert_allclose(
        [batch.saturation[i], batch.lift[i]], [diag.saturation, diag.lift], rtol=TOL, atol=TOL, err_msg=where
    )
    assert (bool(batch.resting[i]), int(batch.switches[i])) == (diag.resting, diag.switches), where


# --- 10k random observations --------------------------------------------------------------------


@pytest.mark.parametrize("part", range(4))
def test_batch_equals_the_per_follower_policy_on_10k_random_observations(part):
    """Every preset and random formations, every option drawn, 2 500+ follower-observations a part
    (10 000+ over the four), sequences of 6 steps with restarts so the state carries over."""
    rng = np.random.default_rng(100 + part)
    count, kinds = 0, set()
    for case in range(12):
        formation = formation_of(case % (len(PRESETS.names()) + 2), rng)
        policy = random_policy(rng, formation)
        n_env, steps = 36, 6
        neighbours = int(rng.integers(0, 3))
        sequence = np.stack([random_observations(policy, rng, n_env, neighbours) for _ in range(steps)])
        fresh = rng.random((steps, n_env)) < 0.15
        count += compare_sequence(policy, sequence, fresh)
        for diag in policy.batch_diagnostics.values():
            kinds |= {("recovery" if r else "nf") for r in diag.recovery} | {"lift" for x in diag.lift if x > 1.0}
            kinds |= {"rest" for r in diag.resting if r}
    assert count >= 2500
    assert kinds == {"nf", "recovery", "lift", "rest"}  # the observations reach every branch


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), n_env=st.integers(1, 5), steps=st.integers(1, 5),
       formation=st.integers(0, len(PRESETS.names()) + 1))
def test_batch_equals_the_per_follower_policy_property(seed, n_env, steps, formation):
    rng = np.random.default_rng(seed)
    policy = random_policy(rng, formation_of(formation, rng))
    sequence = np.stack([random_observations(policy, rng, n_env) for _ in range(steps)])
    compare_sequence(policy, sequence, rng.random((steps, n_env)) < 0.3)


# --- 10k visited observations -------------------------------------------------------------------


VISITED = [  # (formation, leader, init, pose noise, heading noise, latency, dead band)
    ("triangle", "random", "random", 0.0, 0.0, 0, 0.01),
    ("triangle", "circle", "paper_outside", 0.003, 0.01, 2, 0.01),
    ("wedge", "random", "random", 0.002, 0.0, 1, 0.01),
    ("diamond", "stop", "random", 0.0, 0.0, 0, 0.01),
    ("column", "figure8", "random", 0.0, 0.02, 3, 0.0),
    ("line", "stop", "formation", 0.0005, 0.0, 0, 0.01),
    ("random", "random", "random", 0.003, 0.01, 1, 0.01),
]


@pytest.mark.parametrize("formation, leader, init, pose_noise, heading_noise, latency, band", VISITED)
def test_batch_equals_the_per_follower_policy_on_visited_observations(
    formation, leader, init, pose_noise, heading_noise, latency, band
):
    """The batch drives the vector env (episodes of 40 steps, restarting: ``_final_obs`` is the
    batch's ``fresh``); the reference replays every env's observations. Over the cases: 10k+."""
    rng = np.random.default_rng(len(formation) + latency)
    spec = random_formation(rng) if formation == "random" else formation
    robot = RobotParams(dead_band=band)
    env = leader_follower_v0.vector_env(16, formation=spec, leader=leader, init=init, pose_noise=pose_noise,
                                        heading_noise=heading_noise, latency=latency, max_cycles=40, robot=robot,
                                        terminate_on_collision=False)
    policy = NavigationFunctionPolicy.for_env(env.single_env)
    obs, _ = env.reset(seed=7)
    sequence, fresh = [obs], [np.ones(16, dtype=bool)]
    policy.reset_batch()
    for _ in range(99):
        obs, _, _, _, infos = env.step(policy.batch(sequence[-1], fresh=fresh[-1]))
        sequence.append(obs)
        fresh.append(infos.get("_final_obs", np.zeros(16, dtype=bool)))
    sequence, fresh = np.stack(sequence), np.stack(fresh)
    assert fresh[1:].any()  # episodes ended and restarted on the way
    count = compare_sequence(policy, sequence, fresh)
    assert count == 100 * 16 * len(policy.agents) >= 3200


# --- the state, its restarts, bad input ---------------------------------------------------------


def test_fresh_rows_restart_their_state_and_only_theirs():
    policy = NavigationFunctionPolicy(preset("triangle"), RobotParams(), ridge_delta=0.5)
    rng = np.random.default_rng(5)
    sequence = np.stack([random_observations(policy, rng, 50) for _ in range(4)])
    policy.reset_batch()
    for t in range(3):
        policy.batch(sequence[t])
    state = {a: c.active.copy() for a, c in policy._batch_controllers.items()}
    fresh = np.arange(50) % 2 == 0
    restarted = policy.batch(sequence[3], fresh=fresh)
    policy.reset_batch()
    alone = policy.batch(sequence[3])  # every env afresh
    np.testing.assert_array_equal(restarted[fresh], alone[fresh])
    assert any((state[a][~fresh] != NO_FUNCTION).any() for a in state)
    carried = np.stack([policy.batch_diagnostics[a].active for a in policy.agents])
    assert carried.shape == (2, 50)
    # without the restart the carried state gives other commands somewhere
    policy.reset_batch()
    for t in range(3):
        policy.batch(sequence[t])
    assert not np.array_equal(policy.batch(sequence[3])[fresh], restarted[fresh])


def test_a_batch_of_another_size_starts_afresh():
    policy = NavigationFunctionPolicy(preset("triangle"), RobotParams())
    rng = np.random.default_rng(6)
    first, second = random_observations(policy, rng, 8), random_observations(policy, rng, 3)
    policy.batch(first)
    got = policy.batch(second)
    policy.reset_batch()
    np.testing.assert_array_equal(got, policy.batch(second))


@pytest.mark.parametrize("change, message", [
    (lambda o: o[:, :1], r"shape \(num_envs, 2, 16 \+ 3 K\), got shape \(4, 1, 16\)"),
    (lambda o: o[..., :15], r"got shape \(4, 2, 15\)"),
    (lambda o: o[0], r"got shape \(2, 16\)"),
    (lambda o: o.astype(str), r"numeric"),
    (lambda o: _set(o, (2, 1, 3), np.nan), r"env 2: observation of follower_2 is not finite"),
    (lambda o: _set(o, (3, 0, SLOTS[1] + MASK), 1.0), r"env 3: observation of follower_1 has mask entries"),
    (lambda o: _set(o, (1, 1, SLOTS[1] + MASK), 0.0), r"env 1: observation of follower_2 has mask entries"),
])
def test_bad_batch_observations_are_value_errors_naming_env_and_follower_and_change_nothing(change, message):
    policy = NavigationFunctionPolicy(preset("triangle"), RobotParams())
    obs = random_observations(policy, np.random.default_rng(1), 4)
    policy.batch(obs)
    state = {a: (c.active.copy(), c.previous_psi.copy()) for a, c in policy._batch_controllers.items()}
    with pytest.raises(ValueError, match=message):
        policy.batch(change(obs.copy()))
    for agent, (active, psi) in state.items():
        np.testing.assert_array_equal(policy._batch_controllers[agent].active, active)
        np.testing.assert_array_equal(policy._batch_controllers[agent].previous_psi, psi)


@pytest.mark.parametrize("fresh", [np.ones(3, dtype=bool), np.ones((4, 1), dtype=bool), ["yes"] * 4])
def test_bad_fresh_is_a_value_error(fresh):
    policy = NavigationFunctionPolicy(preset("triangle"), RobotParams())
    obs = random_observations(policy, np.random.default_rng(1), 4)
    with pytest.raises(ValueError, match=r"fresh must be 4 booleans"):
        policy.batch(obs, fresh=fresh)


def _set(obs: np.ndarray, index: tuple[int, ...], value: float) -> np.ndarray:
    obs[index] = value
    return obs


# --- the twin functions one by one ---------------------------------------------------------------


@FUZZ
@given(l=st.floats(-1.0, 3.0), a=st.floats(0.0, 1.0), gap=st.floats(1e-6, 2.0), ka=st.floats(0.0, 0.5),
       kb=st.floats(0.0, 0.5), outer=st.floats(1e-6, 2.0))
def test_the_twin_barriers_are_the_reference_entrywise(l, a, gap, ka, kb, outer):
    l_des, b = a + gap, a + gap + outer
    arr = lambda x: np.array([x])  # noqa: E731
    with np.errstate(all="ignore"):
        pairs = [
            (nf_batch.lower_barrier(arr(l), arr(a), arr(l_des), ka), ref.lower_barrier(l, a, l_des, ka)),
            (nf_batch.ring_barrier(arr(l), arr(a), arr(b), arr(l_des), ka, kb),
             ref.ring_barrier(l, a, b, l_des, ka, kb)),
        ]
        if l > a:
            pairs.append((nf_batch.lower_barrier_rate(arr(l), arr(a), arr(l_des), ka),
                          ref.lower_barrier_rate(l, a, l_des, ka)))
        if a < l < b:
            for form in ("product", "gradient"):
                pairs.append((nf_batch.ring_barrier_rate(arr(l), arr(a), arr(b), arr(l_des), ka, kb, form),
                              ref.ring_barrier_rate(l, a, b, l_des, ka, kb, form)))
    for got, want in pairs:
        np.testing.assert_allclose(got[0], want, rtol=TOL, atol=TOL)


def test_gains_reach_the_batch():
    """A gain changes the batch's commands as it changes the reference's (no constant left behind)."""
    rng = np.random.default_rng(2)
    obs = random_observations(NavigationFunctionPolicy(preset("triangle"), RobotParams()), rng, 20)
    slow = NavigationFunctionPolicy(preset("triangle"), RobotParams(), k1=0.5, saturation="none")
    fast = NavigationFunctionPolicy(preset("triangle"), RobotParams(), k1=5.0, saturation="none")
    assert not np.array_equal(slow.batch(obs), fast.batch(obs))
    assert Gains(k1=0.5) == slow.options.gains


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), n_env=st.integers(1, 6), formation=st.integers(0, len(PRESETS.names()) + 1),
       bad=st.sampled_from((math.nan, math.inf, -math.inf, "mask")), data=st.data())
def test_any_bad_entry_is_a_value_error_naming_its_env_and_follower(seed, n_env, formation, bad, data):
    """A non-finite entry anywhere, or a mask flipped in any slot, is refused with the env and
    follower named (the first bad row in env-major order), and the state is left as it was."""
    rng = np.random.default_rng(seed)
    policy = random_policy(rng, formation_of(formation, rng))
    obs = random_observations(policy, rng, n_env)
    policy.batch(obs)
    before = {a: c.active.copy() for a, c in policy._batch_controllers.items()}
    i = data.draw(st.integers(0, n_env - 1))
    k = data.draw(st.integers(0, len(policy.agents) - 1))
    bad_obs = obs.copy()
    if bad == "mask":
        slot = data.draw(st.integers(0, len(SLOTS) - 1))
        bad_obs[i, k, SLOTS[slot] + MASK] = 1.0 - bad_obs[i, k, SLOTS[slot] + MASK]
        expected = "has mask entries"
    else:
        bad_obs[i, k, data.draw(st.integers(0, OBS_SIZE - 1))] = bad
        expected = "is not finite"
    with pytest.raises(ValueError, match=rf"^env {i}: observation of {policy.agents[k]} {expected}"):
        policy.batch(bad_obs)
    for agent, active in before.items():
        np.testing.assert_array_equal(policy._batch_controllers[agent].active, active)


# --- shape="leader": chart goals read from the relayed leader frame at every call (§12) -----------


@pytest.mark.parametrize("part", range(4))
def test_leader_mode_batch_equals_the_per_follower_policy_on_10k_random_observations(part):
    """As the parent-mode test, with a leader frame per row: goals near the formation's, anywhere,
    under the one-parent floor and infeasible two-parent triangles (the fallback); 2 500+ a part."""
    rng = np.random.default_rng(200 + part)
    count, kinds, rules = 0, set(), set()
    for case in range(12):
        formation = formation_of(case % (len(PRESETS.names()) + 2), rng)
        policy = random_policy(rng, formation, shape="leader")
        n_env, steps = 36, 6
        neighbours = int(rng.integers(0, 3))
        sequence = np.stack([leader_observations(policy, rng, n_env, neighbours) for _ in range(steps)])
        fresh = rng.random((steps, n_env)) < 0.15
        count += compare_sequence(policy, sequence, fresh)
        rules |= goal_kinds(policy, sequence)
        for diag in policy.batch_diagnostics.values():
            kinds |= {("recovery" if r else "nf") for r in diag.recovery} | {"lift" for x in diag.lift if x > 1.0}
            kinds |= {"rest" for r in diag.resting if r}
    assert count >= 2500
    assert kinds == {"nf", "recovery", "lift", "rest"}
    assert rules == {"floor", "fallback", "goal"}  # every per-call goal rule is exercised


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), n_env=st.integers(1, 5), steps=st.integers(1, 5),
       formation=st.integers(0, len(PRESETS.names()) + 1))
def test_leader_mode_batch_equals_the_per_follower_policy_property(seed, n_env, steps, formation):
    rng = np.random.default_rng(seed)
    policy = random_policy(rng, formation_of(formation, rng), shape="leader")
    sequence = np.stack([leader_observations(policy, rng, n_env) for _ in range(steps)])
    compare_sequence(policy, sequence, rng.random((steps, n_env)) < 0.3)


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), formation=st.integers(0, len(PRESETS.names()) + 1))
def test_the_batch_goal_geometry_is_the_reference_row_by_row(seed, formation):
    """:meth:`BatchFollowerController.goal_geometry` (the floor and the fallback vectorised) gives
    every row the constants and goal point of :meth:`FollowerController.goal_geometry`."""
    rng = np.random.default_rng(seed)
    policy = random_policy(rng, formation_of(formation, rng), shape="leader")
    obs = leader_observations(policy, rng, 30).astype(np.float64)
    for k, agent in enumerate(policy.agents, start=1):
        controller = policy.controllers[agent]
        n_parents = policy._n_parents[agent]
        batch = BatchFollowerController(policy._rows(k, 30), policy.robot, policy.options,
                                        controller.first_parent_is_leader)
        parents = [tuple(obs[:, k - 1, base + o] for o in (REF, REF + 1, HEADING, HEADING + 1))
                   for base in SLOTS[:n_parents]]
        goals = [chart_goal(observed_parents(agent, row, n_parents), observed_slot(agent, row))
                 for row in obs[:, k - 1]]
        l, psi = np.array([g.l for g in goals]), np.array([g.psi for g in goals])
        with np.errstate(all="ignore"):
            rows, point = batch.goal_geometry(parents, (l, psi))
        for i, goal in enumerate(goals):
            want, want_point = controller.goal_geometry(observed_parents(agent, obs[i, k - 1], n_parents), goal)
            got = [float(getattr(rows, name)[i]) for name in type(rows)._fields]
            np.testing.assert_allclose(got, [getattr(want, name) for name in type(rows)._fields],
                                       rtol=TOL, atol=TOL, err_msg=f"row {i}, {agent}")
            np.testing.assert_allclose([point[0][i], point[1][i]], want_point, rtol=0, atol=TOL)


@FUZZ
@given(ax=st.floats(-2, 2), ay=st.floats(-2, 2), bx=st.floats(-2, 2), by=st.floats(-2, 2),
       leader=st.booleans(), clearance=st.sampled_from(("paper", "safe")), a_in=st.sampled_from(("paper", "uniform")))
def test_the_twin_two_parent_rows_are_the_reference_and_feasible_where_it_returns(
    ax, ay, bx, by, leader, clearance, a_in
):
    """``two_parent_rows_of`` is :func:`baselines.barriers.two_parent_geometry` entrywise, and
    its feasibility mask is true exactly where the reference returns rather than raising."""
    h, d = RobotParams().body_radius, RobotParams().d
    rows, feasible = nf_batch.two_parent_rows_of((np.array([ax]), np.array([ay])), (np.array([bx]), np.array([by])),
                                                 h, d, leader, clearance, a_in)
    try:
        want = two_parent_geometry((ax, ay), (bx, by), h, d, leader, clearance, a_in)
    except ValueError:
        assert not feasible[0]
        return
    assert feasible[0]
    got = [float(x[0]) for x in rows]
    np.testing.assert_allclose(got, [getattr(want, name) for name in nf_batch.TwoParentRows._fields],
                               rtol=TOL, atol=TOL)
    assert isinstance(want, TwoParentGeometry)


VISITED_LEADER = [  # (formation, leader, init, pose noise, heading noise, latency, relay latency, dead band)
    ("triangle", "random", "random", 0.0, 0.0, 0, 0, 0.01),
    ("triangle", "circle", "paper_outside", 0.003, 0.01, 2, 1, 0.01),
    ("wedge", "random", "random", 0.002, 0.0, 1, 2, 0.01),
    ("diamond", "stop", "random", 0.0, 0.0, 0, 1, 0.01),
    ("column", "figure8", "random", 0.0, 0.02, 3, 0, 0.0),
    ("line", "stop", "formation", 0.0005, 0.0, 0, 3, 0.01),
    ("random", "random", "random", 0.003, 0.01, 1, 2, 0.01),
]


@pytest.mark.parametrize("formation, leader, init, pose_noise, heading_noise, latency, relay, band", VISITED_LEADER)
def test_leader_mode_batch_equals_the_per_follower_policy_on_visited_observations(
    formation, leader, init, pose_noise, heading_noise, latency, relay, band
):
    """The batch drives ``leader_follower_v1.vector_env`` (relayed leader frame with its latency,
    the v1 default neighbours, episodes of 40 steps restarting); the reference replays every env
    step by step, state compared. Over the cases: 10k+."""
    rng = np.random.default_rng(len(formation) + latency + 10 * relay + 1)
    spec = random_formation(rng) if formation == "random" else formation
    robot = RobotParams(dead_band=band)
    env = leader_follower_v1.vector_env(16, formation=spec, leader=leader, init=init, pose_noise=pose_noise,
                                        heading_noise=heading_noise, latency=latency, relay_latency=relay,
                                        max_cycles=40, robot=robot, terminate_on_collision=False)
    policy = NavigationFunctionPolicy.for_env(env.single_env)
    assert policy.shape == "leader"
    obs, _ = env.reset(seed=11)
    assert obs.shape[-1] == LEADER_FRAME + LEADER_FRAME_SIZE + NEIGHBOUR_SIZE * 3
    sequence, fresh = [obs], [np.ones(16, dtype=bool)]
    policy.reset_batch()
    for _ in range(99):
        obs, _, _, _, infos = env.step(policy.batch(sequence[-1], fresh=fresh[-1]))
        sequence.append(obs)
        fresh.append(infos.get("_final_obs", np.zeros(16, dtype=bool)))
    sequence, fresh = np.stack(sequence), np.stack(fresh)
    assert fresh[1:].any()
    count = compare_sequence(policy, sequence, fresh)
    assert count == 100 * 16 * len(policy.agents) >= 3200


@pytest.mark.parametrize("shape, size, message", [
    ("leader", OBS_SIZE, r"shape='leader' reads 20 \+ 3 K entries per follower; got shape \(4, 2, 16\) "
                         r"\(the layout of shape='parent'\)"),
    ("leader", OBS_SIZE + 3, r"shape='leader' reads 20 \+ 3 K .*\(the layout of shape='parent'\)"),
    ("parent", OBS_SIZE + LEADER_FRAME_SIZE, r"shape='parent' reads 16 \+ 3 K .*\(the layout of shape='leader'\)"),
    ("leader", OBS_SIZE + 2, r"shape='leader' reads 20 \+ 3 K .*\(no layout\)"),
])
def test_a_layout_of_the_other_shape_mode_is_a_value_error_saying_which_layout(shape, size, message):
    policy = NavigationFunctionPolicy(preset("triangle"), RobotParams(), shape=shape)
    obs = np.zeros((4, 2, size), dtype=np.float32)
    with pytest.raises(ValueError, match=message):
        policy.batch(obs)


def test_leader_mode_bad_rows_name_env_and_follower():
    policy = NavigationFunctionPolicy(preset("wedge"), RobotParams(), shape="leader")
    obs = leader_observations(policy, np.random.default_rng(3), 5)
    obs[3, 1, LEADER_FRAME + SLOT_ESTIMATE] = np.nan  # the slot estimate itself
    with pytest.raises(ValueError, match=r"^env 3: observation of follower_2 is not finite"):
        policy.batch(obs)


def test_leader_mode_goals_change_the_batch_commands():
    """The slot estimate is read: moving it changes the commands (the leader frame reaches the law)."""
    policy = NavigationFunctionPolicy(preset("triangle"), RobotParams(), shape="leader", dead_band="none")
    obs = leader_observations(policy, np.random.default_rng(4), 20)
    first = policy.batch(obs, fresh=np.ones(20, dtype=bool))
    moved = obs.copy()
    moved[..., LEADER_FRAME + SLOT_ESTIMATE] += 0.05
    assert not np.allclose(policy.batch(moved, fresh=np.ones(20, dtype=bool)), first)
    assert isinstance(chart_goal([(0.1, 0.0, 1.0, 0.0)], (0.0, 0.0)), ChartGoal)


# --- compare's batched cells with leader-mode recipes ------------------------------------------------


@dataclass(frozen=True)
class LeaderJob(Job):
    """A comparison job whose recipe is in ``shape="leader"`` (relayed leader frame, neighbours)."""

    def recipe(self):
        return super().recipe().replace(shape="leader", neighbours=3, relay_latency=2)


def test_compare_batched_cells_run_leader_mode_recipes_as_the_per_episode_path():
    """A leader-mode recipe's kinematic cells run through ``run_group`` (the vector env of the
    recipe's keywords, the NF batch in leader mode) give every episode's metrics and error series
    of the per-episode path (``run_job``) within 1e-9."""
    jobs = [LeaderJob("nf", "nf", False, leader, start, seed, 60, "kinematic", False, formation)
            for formation in ("triangle", "wedge") for leader, start in (("stop", "random"), ("random", "formation"))
            for seed in range(3)]
    assert jobs[0].recipe().shape == "leader"
    groups, serial = plan(jobs)
    assert serial == [] and len(groups) == 2
    assert all(group.policy.shape == "leader" for group in groups)
    for group in groups:
        for job, batched in zip(group.jobs, run_group(group)):
            alone = run_job(job)
            assert (batched.steps, batched.terminated) == (alone.steps, alone.terminated)
            for key in alone.metrics:
                np.testing.assert_allclose(batched.metrics[key], alone.metrics[key], rtol=1e-9, atol=1e-9,
                                           err_msg=f"{job}: {key}")
            np.testing.assert_allclose(batched.error, alone.error, rtol=0, atol=1e-9)
            np.testing.assert_allclose(batched.global_error, alone.global_error, rtol=0, atol=1e-9)


@FUZZ
@given(shape=st.sampled_from(("parent", "leader")), size=st.integers(0, 40), n_env=st.integers(1, 3),
       seed=st.integers(0, 2**32 - 1))
def test_the_batch_accepts_exactly_the_layouts_the_dict_interface_accepts(shape, size, n_env, seed):
    """Any observation length, either mode: ``batch`` answers where the per-follower ``__call__``
    answers (and the same actions), and refuses with a ``ValueError`` naming the mode's layout
    where it refuses — no layout is silently read as the other one."""
    rng = np.random.default_rng(seed)
    policy = NavigationFunctionPolicy(preset("triangle"), RobotParams(), shape=shape)
    template = (leader_observations if shape == "leader" else random_observations)(policy, rng, n_env, 4)
    obs = np.zeros((n_env, len(policy.agents), size), dtype=np.float32)
    obs[..., : min(size, template.shape[-1])] = template[..., :size]
    want = []
    try:
        for i in range(n_env):  # each env from a fresh state, as the batch's first call
            policy.reset()
            want.append(policy({a: obs[i, k] for k, a in enumerate(policy.agents)}))
    except ValueError:
        want = None
    if want is None:
        with pytest.raises(ValueError, match=rf"env 0: observation of follower_\d|shape={shape!r} reads"):
            policy.batch(obs)
        return
    got = policy.batch(obs)
    for i in range(n_env):
        for k, agent in enumerate(policy.agents):
            np.testing.assert_allclose(got[i, k], want[i][agent], rtol=0, atol=TOL)
