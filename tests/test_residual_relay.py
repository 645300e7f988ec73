"""The relayed gate (eq. R5' of ``docs/residual.md``): a follower parent's motion opens a follower's
gate only as far as that parent's own gate is open, one period late; the leader's motion counts
as it is. The formation moves only if the leader does, so with the leader at rest every follower
of every formation — at any depth, while its parents still approach their own goals — is the
navigation function, bit for bit.

The MLPs are random and strong (unit-scale weights) and the feedforward is on: any opening of a
gate where it must stay shut changes the commands, so the bit-for-bit checks would see it.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_residual import random_arrays, run

from baselines.nf_policy import NavigationFunctionPolicy
from baselines.policy_file import read_policy_arrays
from baselines.residual import GateOptions, ResidualCore, ResidualPolicy, relay_rows
from baselines.rl.general import random_formation
from formation_env import RobotParams, leader_follower_v0
from formation_env.formation import PRESETS, preset
from formation_env.leaders import StopAndGo

write_policy_npz = pytest.importorskip("baselines.rl.export", reason="the rl extra").write_policy_npz

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "12")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
WINDOW = GateOptions().window


def strong_file(tmp_path, relay: bool):
    arrays = random_arrays(gate=GateOptions(feedforward=True, relay=relay))  # unit-scale weights, δ_max (0.3, 3)
    return write_policy_npz(arrays, tmp_path / f"strong_{int(relay)}.npz")


@pytest.fixture(scope="module")
def relayed(tmp_path_factory):
    return strong_file(tmp_path_factory.mktemp("relay"), relay=True)


@pytest.fixture(scope="module")
def unrelayed(tmp_path_factory):
    return strong_file(tmp_path_factory.mktemp("no_relay"), relay=False)


# --- which gate a row reads ---------------------------------------------------------------------

def test_each_row_reads_its_follower_parents_rows_in_its_own_copy():
    wedge, column = preset("wedge"), preset("column")
    members = [(wedge, k) for _ in range(2) for k in range(1, 5)] + [(column, 1), (column, 2)]
    rows = relay_rows(members)
    # wedge: 1 ← leader, 2 ← (leader, 1), 3 ← 1, 4 ← 2; each copy its own rows
    np.testing.assert_array_equal(rows[:4], [[-1, -1], [-1, 0], [0, -1], [1, -1]])
    np.testing.assert_array_equal(rows[4:8], [[-1, -1], [-1, 4], [4, -1], [5, -1]])
    np.testing.assert_array_equal(rows[8:], [[-1, -1], [8, -1]])


@pytest.mark.parametrize("members", [
    [(preset("column"), 2)],  # the parent follower is not in the core
    [(preset("column"), 2), (preset("column"), 1)],  # out of order
    [(preset("column"), 1), (preset("wedge"), 2)],  # another formation where the parent should be
    [(preset("wedge"), 1), (preset("wedge"), 2), (preset("wedge"), 3)],  # a copy cut short, another begun
    [(preset("wedge"), 1), (preset("wedge"), 3)],  # a follower left out of its copy
])
def test_a_core_whose_rows_do_not_hold_a_parent_refuses_the_relay_naming_the_row(members):
    with pytest.raises(ValueError, match=r"row \d"):
        ResidualCore(members, RobotParams(), 0.05, gate=GateOptions(relay=True))
    ResidualCore(members, RobotParams(), 0.05, gate=GateOptions(relay=False))  # without it no parent is read


# --- the guarantee: leader at rest, every follower NF ---------------------------------------------

@FUZZ
@given(formation_seed=st.integers(0, 10_000), seed=st.integers(0, 10_000), latency=st.integers(0, 2))
def test_with_the_leader_at_rest_every_follower_of_any_formation_is_nf_bit_for_bit(relayed, formation_seed,
                                                                                   seed, latency):
    """Random valid formations (2–5 followers, parents any earlier robots, so chains and two-parent
    followers of followers), random starts, the leader stopped: while the followers below the first
    rank approach their moving parents, no gate opens, and every command equals NF's."""
    formation = random_formation(np.random.default_rng(formation_seed))
    env = leader_follower_v0.parallel_env(formation=formation, leader="stop", init="random", dynamics="kinematic",
                                          max_cycles=240, latency=latency)
    nf = run(env, NavigationFunctionPolicy.for_env(env), seed)[0]
    gates: list = []
    res = run(env, ResidualPolicy.for_env(env, relayed), seed, gates)[0]
    assert np.array_equal(res, nf)
    assert not np.any(gates)


@pytest.mark.parametrize("formation", ["column", "wedge", "diamond"])
def test_without_the_relay_a_follower_of_a_follower_acts_on_its_parents_approach(unrelayed, relayed, formation):
    """What eq. R5' removes: the same episodes with the unrelayed gate (files written before it)
    open the gate of a follower whose parent is a follower, and the commands leave NF's; with the
    relay and in the pymunk world they stay NF's."""
    env = leader_follower_v0.parallel_env(formation=formation, leader="stop", init="random", dynamics="kinematic",
                                          max_cycles=240)
    nf = run(env, NavigationFunctionPolicy.for_env(env), 3)[0]
    gates: list = []
    old = run(env, ResidualPolicy.for_env(env, unrelayed), 3, gates)[0]
    spec = preset(formation)
    deeper = [k - 1 for k in range(1, spec.n_followers + 1) if any(spec.parents(k))]  # a follower parent
    assert np.max(np.array(gates)[:, deeper]) > 0 and not np.array_equal(old, nf)
    pymunk = leader_follower_v0.parallel_env(formation=formation, leader="stop", init="random", dynamics="pymunk",
                                             max_cycles=240)
    assert np.array_equal(run(pymunk, ResidualPolicy.for_env(pymunk, relayed), 3)[0],
                          run(pymunk, NavigationFunctionPolicy.for_env(pymunk), 3)[0])


def test_with_noise_and_the_leader_at_rest_the_relayed_gates_stay_shut(relayed):
    env = leader_follower_v0.parallel_env(formation="wedge", leader="stop", init="random", dynamics="kinematic",
                                          max_cycles=600, pose_noise=0.005, heading_noise=0.02, latency=1)
    for seed in (0, 1):
        assert np.array_equal(run(env, ResidualPolicy.for_env(env, relayed), seed)[0],
                              run(env, NavigationFunctionPolicy.for_env(env), seed)[0])


# --- with a moving leader the gates open down the hierarchy, and shut when it stops ----------------

@pytest.mark.parametrize("formation", PRESETS.names())
def test_a_moving_leader_opens_every_gate_and_a_stopped_one_shuts_them_rank_by_rank(relayed, formation):
    """Stop-and-go leader (5 s on a circle, 6 s at rest) from the formation: every follower's gate
    opens while the leader moves; the gate of a follower whose parents are all followers never
    exceeds their gates of the step before (R5'); from one window plus one step per rank after the
    leader stops, every gate is shut and the command is NF's (δ = 0)."""
    spec = preset(formation)
    program = StopAndGo(v=0.1, radius=1.0, go=5.0, stop=6.0)
    env = leader_follower_v0.parallel_env(formation=spec, leader=program, init="formation", dynamics="kinematic",
                                          max_cycles=220)
    policy = ResidualPolicy.for_env(env, relayed)
    obs, _ = env.reset(seed=0)
    policy.reset()
    gates, deltas = [], []
    while env.agents:
        a = policy(obs)
        gates.append([policy.diagnostics[k]["gate"] for k in env.possible_agents])
        deltas.append([policy.diagnostics[k]["delta"] for k in env.possible_agents])
        obs, *_ = env.step(a)
    gates, deltas = np.array(gates), np.array(deltas)
    dt = env.unwrapped.spec.dt
    moving = slice(2 * WINDOW, int(5.0 / dt))
    # open on (nearly) every step of the motion for every follower: the strong random correction
    # moves the follower itself fast, which raises its threshold (R4'), so a gate may dip shut
    assert np.all(np.mean(gates[moving] > 0.0, axis=0) > 0.8) and np.all(gates[moving].max(axis=0) == 1.0)
    for k in range(1, spec.n_followers + 1):
        if all(spec.parents(k)):  # only follower parents: bounded by their gates of the step before
            above = np.max([gates[:-1, parent - 1] for parent in spec.parents(k)], axis=0)
            assert np.all(gates[1:, k - 1] <= above + 1e-12)
    depth = max(len(chain) for chain in [_chain(spec, k) for k in range(1, spec.n_followers + 1)])
    shut = int(5.0 / dt) + WINDOW + depth + 1
    assert np.all(gates[shut:int(11.0 / dt)] == 0.0)
    assert np.all(deltas[shut:int(11.0 / dt)] == 0.0)


def _chain(spec, k: int) -> list[int]:
    """The longest chain of follower parents above follower ``k`` (``k`` included)."""
    longest = [k]
    for parent in spec.parents(k):
        if parent:
            above = _chain(spec, parent) + [k]
            longest = max(longest, above, key=len)
    return longest


# --- files and training -------------------------------------------------------------------------

def test_a_file_without_the_relay_key_acts_unrelayed_and_train_writes_it(tmp_path, unrelayed):
    arrays = dict(read_policy_arrays(unrelayed))
    arrays.pop("gate_relay")
    env = leader_follower_v0.parallel_env(formation="column", leader="stop", init="random", dynamics="kinematic")
    assert ResidualPolicy(arrays, preset("column"), RobotParams(), 0.05).gate_options.relay is False
    from formation_env.apps.cli import main

    out = tmp_path / "run"
    assert main(["train", "--algo", "residual", "--formation", "column", "--timesteps", "200", "--n-envs", "4",
                 "--n-steps", "16", "--batch-size", "64", "--n-epochs", "1", "--max-cycles", "20",
                 "--eval-episodes", "0", "--out", str(out), "--quiet"]) == 0
    assert int(read_policy_arrays(out / "policy.npz")["gate_relay"]) == 1
    assert ResidualPolicy.for_env(env, out / "policy.npz").gate_options.relay is True
    assert ResidualPolicy.feedforward_only(env).gate_options.relay is True


def test_the_training_cores_relay_within_each_env_copy():
    """The residual's training env (a core per member, env copies × followers): each row reads its
    parent's row in its own copy."""
    from baselines.rl.general import GeneralTask, member_core
    from baselines.rl.vec_env import VectorFollowerVecEnv

    task = GeneralTask(seed=0)
    member = next(m for m in task.members() if m.formation.name == "wedge")
    venv = VectorFollowerVecEnv(env_kwargs=member.recipe(task.max_cycles, task.collision_penalty, task.error_scale,
                                                                 task.effort_weight).env_kwargs(), n_envs=8)
    core = member_core(member, venv, (0.3, 2.5), GateOptions(feedforward=True, relay=True))
    n = member.formation.n_followers
    single = relay_rows([(member.formation, k) for k in range(1, n + 1)])
    for copy in range(venv.n_copies):
        np.testing.assert_array_equal(core.parent_rows[copy * n:(copy + 1) * n],
                                      single + np.where(single >= 0, copy * n, 0))


def test_the_training_env_with_zero_corrections_is_nf_ff_est_through_its_restarts():
    """The residual's training env (one core over env copies × followers, episodes ending and
    restarting, the ended rows' last and first observations as it handles them) with the relay and
    the feedforward and a zero learned term gives every step the commands of ``nf+ff_est``'s batch
    on a twin vector env seeded alike: the relay crosses neither episodes nor copies."""
    from baselines.rl import general
    from baselines.rl.vec_env import VectorFollowerVecEnv

    kwargs = dict(formation="wedge", leader="straight", init="random", max_cycles=45)
    n_env = 3
    venv = general.residual_single_env(VectorFollowerVecEnv(env_kwargs=kwargs, n_envs=n_env), preset("wedge"),
                                       (0.3, 2.5), GateOptions(feedforward=True, relay=True))
    venv.seed(5)
    venv.reset()
    twin = leader_follower_v0.vector_env(n_env, **kwargs)
    obs, _ = twin.reset(seed=5)
    policy = ResidualPolicy.feedforward_only(leader_follower_v0.parallel_env(dynamics="kinematic", **kwargs))
    fresh, restarts, opened = np.ones(n_env, dtype=bool), 0, 0
    for _ in range(120):
        _, _, dones, _ = venv.step(np.zeros((venv.num_envs, 2), np.float32))
        actions = policy.batch(obs, fresh)
        opened += int((policy._batch_core.last_gate[2::4] > 0).sum())  # follower_3: its parent is follower_1
        obs, _, term, trunc, infos = twin.step(actions)
        fresh = term | trunc
        restarts += int(fresh.sum())
        mine = general._local_errors(venv)
        theirs = infos.get("final_info", infos)["local_error"].reshape(-1)
        # the batch answers in float32, the training env keeps float64: equal to float32 rounding;
        # a gate relayed across an episode or a copy would move a follower by millimetres
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-6)
    assert restarts >= 2 * n_env and opened > 0


def test_a_parent_missing_from_the_observations_relays_a_shut_gate():
    """A follower absent from one step's observations (a robot that reported nothing) passes its
    children a shut gate, so they fall back to the navigation function, not to a stale opening."""
    env = leader_follower_v0.parallel_env(formation="column", leader="straight", init="formation",
                                          dynamics="kinematic", max_cycles=200)
    policy = ResidualPolicy.feedforward_only(env)
    obs, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(80):
        obs, *_ = env.step(policy(obs))
    assert policy.diagnostics["follower_2"]["gate"] > 0.0
    policy({"follower_2": obs["follower_2"]})  # follower_1 not observed this period
    assert policy.diagnostics["follower_2"]["gate"] == 0.0
    assert policy.diagnostics["follower_2"]["delta"] == (0.0, 0.0)
