"""The residual core's batched navigation function (``baselines.residual.GroupedNF``: the batched
twin of the law, one controller per kind of follower) against the scalar law per row
(``ScalarNF``), and ``ResidualPolicy.batch`` against one dict-calling policy per env.

Both evaluations must give the same ``u_NF``, gate and features within 1e-9 on visited
observations of mixed formations (the rows of the presets interleaved, as a training env mixes
them), with episodes ending and restarting row by row, on subsets of the rows (the training env
observes the restarted rows alone), and on random observations far from any formation.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines import residual
from baselines.nf_policy import Diagnostics, NFOptions
from baselines.policy_file import mlp_arrays
from baselines.residual import (
    FEATURE_SIZE,
    GateOptions,
    GroupedNF,
    ResidualCore,
    ResidualPolicy,
    ScalarNF,
    residual_file_arrays,
)
from formation_env import RobotParams, leader_follower_v0
from formation_env.formation import PRESETS, preset
from formation_env.observation import GOAL, HEADING, LAST_ACTION, MASK, OBS_SIZE, REF, SLOT_SIZE

write_policy_npz = pytest.importorskip("baselines.rl.export", reason="the rl extra").write_policy_npz

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "12")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
KEYS = ("u_nf", "gate", "motion", "threshold", "velocity", "features")
TOL = 1e-9


def random_policy_arrays(seed: int = 0, hidden: int = 16) -> dict:
    """A residual policy file's arrays with a random, strong MLP (unit-scale weights)."""
    rng = np.random.default_rng(seed)
    mlp = mlp_arrays([(rng.normal(0, 1, (hidden, FEATURE_SIZE)).astype(np.float32), np.zeros(hidden, np.float32)),
                      (rng.normal(0, 1, (2, hidden)).astype(np.float32), np.zeros(2, np.float32))])
    mlp.update(obs_norm=np.int64(0), env_json=np.str_("{}"), meta_json=np.str_("{}"))
    return residual_file_arrays(mlp, delta_max=(0.3, 3.0), gate=GateOptions(window=8, feedforward=True, relay=True))


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    return write_policy_npz(random_policy_arrays(), tmp_path_factory.mktemp("residual_batch") / "residual.npz")


def cores(members, **kwargs) -> tuple[ResidualCore, ResidualCore]:
    """The scalar-law core and the batched core of the same rows and settings."""
    kwargs = {"robot": RobotParams(), "dt": 0.05, "gate": GateOptions(window=8), "delta_max": (0.3, 3.0), **kwargs}
    scalar, batched = ResidualCore(members, scalar=True, **kwargs), ResidualCore(members, scalar=False, **kwargs)
    assert isinstance(scalar.nf, ScalarNF) and isinstance(batched.nf, GroupedNF)
    return scalar, batched


def assert_same(a: dict, b: dict, where: str) -> None:
    for key in KEYS:
        np.testing.assert_allclose(b[key], a[key], rtol=0, atol=TOL, err_msg=f"{key} {where}")


def test_the_batched_core_equals_the_scalar_core_on_visited_observations_of_mixed_formations():
    """Every preset's vector env (random starts and leader, pose noise, one step of latency, short
    episodes so that many end and restart), the rows of all presets interleaved in one core; the
    envs driven by the scalar core's commands with a random correction through the gate. At an
    episode's end, as the training env does: the ended rows' last observation with their old
    state, then a restart and their first observation alone (a subset of the rows)."""
    rng = np.random.default_rng(1)
    n_env, steps = 8, 130
    envs, rows = {}, []
    for name in PRESETS.names():
        envs[name] = leader_follower_v0.vector_env(n_env, formation=name, leader="random", init="random",
                                                   max_cycles=35, pose_noise=0.003, heading_noise=0.01, latency=1)
        rows += [(name, i, k) for i in range(n_env) for k in range(1, preset(name).n_followers + 1)]
    order = rng.permutation(len(rows))  # the formations' rows interleaved
    formations = {name: preset(name) for name in envs}
    members = [(formations[rows[r][0]], rows[r][2]) for r in order]
    scalar, batched = cores(members, latency=1, pose_noise=0.003, heading_noise=0.01,
                            options=NFOptions(ridge_delta=0.05))
    assert len(batched.nf.groups) == 4  # one parent or two, the first the leader or a follower
    place = np.argsort(order)  # row r of the formations' (env, follower) order sits at place[r] in the core
    where = {name: place[[r for r, row in enumerate(rows) if row[0] == name]] for name in envs}

    def gather(per_formation: dict) -> np.ndarray:
        out = np.empty((len(rows), OBS_SIZE))
        for name, o in per_formation.items():
            out[where[name]] = o[:, :, :OBS_SIZE].reshape(-1, OBS_SIZE)
        return out

    obs = gather({name: env.reset(seed=7)[0] for name, env in envs.items()})
    everyone = np.arange(len(rows))
    seen = [core.observe(everyone, obs) for core in (scalar, batched)]
    visited, restarts = 0, 0
    for t in range(steps):
        assert_same(*seen, f"at step {t}")
        visited += len(rows)
        u = scalar.compose(seen[0]["u_nf"], seen[0]["gate"], rng.uniform(-1, 1, (len(rows), 2)))
        nxt, last, ended = {}, {}, np.zeros(len(rows), dtype=bool)
        for name, env in envs.items():
            o, _, _, _, infos = env.step(u[where[name]].reshape(n_env, -1, 2).astype(np.float32))
            done = infos.get("_final_obs", np.zeros(n_env, dtype=bool))
            nxt[name] = o
            last[name] = np.where(done[:, None, None], infos["final_obs"], o) if done.any() else o
            ended[where[name]] = np.repeat(done, preset(name).n_followers)
        seen = [core.observe(everyone, gather(last)) for core in (scalar, batched)]
        if ended.any():
            assert_same(*seen, f"on the last observations at step {t}")
            visited += len(rows)
            idx = np.flatnonzero(ended)
            restarts += len(idx)
            fresh_obs = gather(nxt)[idx]
            for core, s in zip((scalar, batched), seen):
                core.restart(idx)
                first = core.observe(idx, fresh_obs)
                for key in KEYS:
                    s[key][idx] = first[key]
    assert visited >= 10_000 and restarts >= 100
    assert (seen[0]["gate"] > 0).any()  # the correction acted somewhere


def random_rows(rng: np.random.Generator, members, spread: float) -> np.ndarray:
    """Random observations of the members' followers: their masks, parents anywhere within
    ``spread`` m (on top of the output point, inside barriers and beyond them), any headings and
    last commands within the limits."""
    robot = RobotParams()
    out = np.zeros((len(members), OBS_SIZE))
    for j, (formation, k) in enumerate(members):
        for slot in range(len(formation.parents(k))):
            base = slot * SLOT_SIZE
            out[j, base + MASK] = 1.0
            out[j, base + REF:base + REF + 2] = rng.uniform(-spread, spread, 2)
            angle = rng.uniform(-np.pi, np.pi)
            out[j, base + HEADING:base + HEADING + 2] = np.cos(angle), np.sin(angle)
            out[j, base + GOAL:base + GOAL + 2] = formation.desired_offsets(k)[slot]
    out[:, LAST_ACTION] = rng.uniform(-robot.v_max, robot.v_max, len(members))
    out[:, LAST_ACTION + 1] = rng.uniform(-robot.omega_max, robot.omega_max, len(members))
    return out


@FUZZ
@given(seed=st.integers(0, 2**31 - 1), spread=st.sampled_from([0.05, 0.6, 2.5]), latency=st.integers(0, 2))
def test_the_batched_core_equals_the_scalar_core_on_random_observations_and_subsets(seed, spread, latency):
    """Random observations (a random walk from a random start, so the switching, recovery and
    rest states change) on random subsets of the rows, with random restarts in between."""
    rng = np.random.default_rng(seed)
    formations = [preset(name) for name in PRESETS.names()]
    members = [(f, k) for f in formations for k in range(1, f.n_followers + 1) for _ in range(3)]
    members = [members[i] for i in rng.permutation(len(members))]
    scalar, batched = cores(members, latency=latency, pose_noise=0.002)
    obs = random_rows(rng, members, spread)
    for step in range(40):
        idx = np.sort(rng.choice(len(members), size=int(rng.integers(1, len(members) + 1)), replace=False))
        if rng.random() < 0.2:
            again = rng.choice(len(members), size=int(rng.integers(1, 6)), replace=False)
            scalar.restart(again), batched.restart(again)
        walk = random_rows(rng, members, spread)
        obs = np.where(rng.random((len(members), 1)) < 0.1, walk, obs + 0.02 * (walk - obs))
        obs[:, [MASK, SLOT_SIZE + MASK]] = walk[:, [MASK, SLOT_SIZE + MASK]]
        assert_same(scalar.observe(idx, obs[idx]), batched.observe(idx, obs[idx]), f"at step {step}")


def run_both(policy_path, formation: str, n_env: int, steps: int, **kwargs) -> int:
    """``ResidualPolicy.batch`` on a vector env against one policy per env called with each env's
    dict, closed loop (the batch's commands drive the env); the number of episodes restarted."""
    settings_ = {"formation": formation, "leader": "random", "init": "random", **kwargs}
    venv = leader_follower_v0.vector_env(n_env, **settings_)
    single = leader_follower_v0.parallel_env(dynamics="kinematic", **settings_)
    batch = ResidualPolicy.for_env(single, policy_path)
    ones = [ResidualPolicy.for_env(single, policy_path) for _ in range(n_env)]
    obs, _ = venv.reset(seed=11)
    batch.batch(obs, np.ones(n_env, dtype=bool))
    assert isinstance(batch._batch_core.nf, GroupedNF if residual.SCALAR_ROWS <= n_env * obs.shape[1] else ScalarNF)
    batch.reset_batch()
    fresh = np.ones(n_env, dtype=bool)
    agents = single.possible_agents
    restarted = 0
    for _ in range(steps):
        a = batch.batch(obs, fresh)
        for i, p in enumerate(ones):
            if fresh[i]:
                p.reset()
            b = p({k: obs[i, j] for j, k in enumerate(agents)})
            np.testing.assert_allclose(a[i], np.array([b[k] for k in agents]), rtol=0, atol=TOL)
            # the dict call keeps the scalar law's diagnostics per follower
            assert all(isinstance(p.diagnostics[k]["nf"], Diagnostics) for k in agents)
        obs, _, term, trunc, _ = venv.step(a)
        fresh = term | trunc
        restarted += int(fresh.sum())
    return restarted


@pytest.mark.parametrize("formation", PRESETS.names())
def test_the_policy_batch_equals_one_dict_policy_per_env_in_closed_loop(policy_path, formation, monkeypatch):
    """The batch on the batched twin (however few its rows) against the dict call's scalar law."""
    monkeypatch.setattr(residual, "SCALAR_ROWS", 0)
    assert run_both(policy_path, formation, 5, 120, max_cycles=50, pose_noise=0.002, heading_noise=0.01,
                    latency=2) >= 10


def test_a_bad_mask_in_the_batch_names_the_env_and_follower_and_changes_nothing(policy_path):
    """A mask that contradicts the formation (a second parent the follower does not have) is
    refused as the dict call refuses it, naming the env; the batch's state is untouched."""
    venv = leader_follower_v0.vector_env(3, formation="triangle", leader="circle", init="random")
    single = leader_follower_v0.parallel_env(formation="triangle", dynamics="kinematic")
    policy, twin = (ResidualPolicy.for_env(single, policy_path) for _ in range(2))
    obs, _ = venv.reset(seed=2)
    actions = policy.batch(obs)
    assert np.array_equal(actions, twin.batch(obs))
    obs, *_ = venv.step(actions)
    bad = obs.copy()
    bad[2, 0, SLOT_SIZE + MASK] = 1.0  # follower_1 has one parent
    with pytest.raises(ValueError, match=r"env 2: observation of follower_1 has mask entries"):
        policy.batch(bad)
    bad = obs.copy()
    bad[1, 1, REF] = np.nan
    with pytest.raises(ValueError, match=r"env 1: .*follower_2"):
        policy.batch(bad)
    for _ in range(30):  # the refused calls left the gate and switching state as they were
        actions = policy.batch(obs)
        assert np.array_equal(actions, twin.batch(obs))
        obs, *_ = venv.step(actions)


# --- benchmarks/contacts.py: the residual and leader-frame rows run batched ----------------------

@pytest.mark.parametrize("shape, name", [("parent", "residual"), ("parent", "residual+filter"),
                                         ("leader", "nf"), ("leader", "nf+filter")])
def test_the_contacts_rows_of_the_residual_and_of_leader_frame_goals_run_batched(contacts_bench, policy_path,
                                                                                  shape, name):
    """The rows that ran one policy per env (or a scalar loop inside the batch) now take the batch
    path, and its commands over a few closed-loop steps are those of one policy per env."""
    from formation_env import leader_follower_v1

    contacts_bench.RESIDUAL["path"] = str(policy_path)
    kwargs = contacts_bench.env_kwargs("wedge", 30, shape)
    env = leader_follower_v1.parallel_env(**kwargs)
    venv = leader_follower_v1.vector_env(3, **kwargs)
    obs, _ = venv.reset(seed=4)
    runner = contacts_bench.Runner(name, env, 3, obs)
    assert runner.batch is not None and runner.why == ""
    ones = [contacts_bench.build(name, env) for _ in range(3)]
    for p in ones:
        p.reset(0)
    agents = env.possible_agents
    fresh = np.ones(3, dtype=bool)
    for _ in range(12):
        actions = runner(obs, fresh)
        fresh = None
        for i, p in enumerate(ones):
            view = obs[i] if not hasattr(p, "obs_size") else obs[i, :, : p.obs_size]
            mine = p({a: view[k] for k, a in enumerate(agents)})
            np.testing.assert_allclose(actions[i], [mine[a] for a in agents], rtol=0, atol=1e-6)
        obs, *_ = venv.step(actions)
    if name.startswith("residual"):  # the file of --residual, not the shipped one
        inner = runner.batch.policy if hasattr(runner.batch, "policy") else runner.batch
        assert inner.source == str(policy_path)


def test_contacts_takes_a_residual_file_and_refuses_one_that_is_not(contacts_bench, policy_path, tmp_path, capsys):
    not_residual = Path(__file__).resolve().parents[1] / "baselines" / "trained" / "ppo_triangle.npz"
    for bad, message in ((tmp_path / "missing.npz", "--residual: "), (not_residual, "not a residual policy")):
        with pytest.raises(SystemExit) as exit_:
            contacts_bench.main(["--residual", str(bad), "--quick", "--contacts-only", "--episodes", "2"])
        assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert contacts_bench.main(["--residual", str(policy_path), "--episodes", "2", "--steps", "3", "--formation",
                                "triangle", "--shape", "parent", "--policy", "residual", "--contacts-only",
                                "--quick"]) == 0
    out = capsys.readouterr().out
    assert "triangle parent residual: " in out and contacts_bench.RESIDUAL["path"] == str(policy_path)


@pytest.mark.parametrize("scalar", [True, False])
def test_restart_takes_a_mask_as_the_rows_it_marks_and_refuses_rows_it_does_not_have(scalar):
    """A bool mask restarts the rows it marks (it was read as the indices 0 and 1); rows out of
    range, not integers, or repeated in one observation are refused naming the call."""
    members = [(preset("diamond"), k) for _ in range(4) for k in range(1, 4)]
    by_mask, by_index = (ResidualCore(members, RobotParams(), 0.05, gate=GateOptions(window=4), scalar=scalar)
                         for _ in range(2))
    rng = np.random.default_rng(3)
    obs = random_rows(rng, members, 0.6)
    everyone = np.arange(len(members))
    for step in range(8):
        walk = obs + 0.01 * rng.normal(size=obs.shape)
        walk[:, [MASK, SLOT_SIZE + MASK]] = obs[:, [MASK, SLOT_SIZE + MASK]]
        if step == 5:
            mask = np.zeros(len(members), dtype=bool)
            mask[[4, 7, 11]] = True
            by_mask.restart(mask)
            by_index.restart([4, 7, 11])
        assert_same(by_mask.observe(everyone, walk), by_index.observe(everyone, walk), f"at step {step}")
    assert (by_mask.gate.count[[4, 7, 11]] < by_mask.gate.count[0]).all()
    for bad, message in (([len(members)], r"restart: rows must be indices in \[0, 12\)"), ([0.5], "indices"),
                         (np.ones(3, dtype=bool), r"shape \(12,\)")):
        with pytest.raises(ValueError, match=message):
            by_mask.restart(bad)
    with pytest.raises(ValueError, match="observe: rows must be distinct"):
        by_mask.observe(np.array([1, 1]), obs[:2])
    by_mask.restart([])  # nothing to restart


def test_a_core_takes_the_scalar_law_below_scalar_rows_and_the_twin_from_there():
    """The default evaluation by the number of rows; both kinds of core give the same commands."""
    members = [(preset("wedge"), k) for k in range(1, 5)]
    small = members * (residual.SCALAR_ROWS // 4 - 1) + members[: residual.SCALAR_ROWS % 4 + 3]
    large = small + members[:1]
    assert len(small) == residual.SCALAR_ROWS - 1 and len(large) == residual.SCALAR_ROWS
    assert isinstance(ResidualCore(small, RobotParams(), 0.05).nf, ScalarNF)
    assert isinstance(ResidualCore(large, RobotParams(), 0.05).nf, GroupedNF)
    with pytest.raises(TypeError, match="scalar must be True, False or None"):
        ResidualCore(small, RobotParams(), 0.05, scalar=1)


@FUZZ
@given(seed=st.integers(0, 2**31 - 1), latency=st.integers(0, 2))
def test_the_gate_of_every_row_at_once_equals_the_gate_of_its_rows_in_parts(seed, latency):
    """``MotionGate.update`` on every row in order shifts its windows in place; on a subset it
    gathers and scatters them. The same observations, all rows at once or split in two calls per
    step (with restarts in between), give the same gates, motions and velocities bit for bit."""
    rng = np.random.default_rng(seed)
    formations = [preset(name) for name in PRESETS.names()]
    members = [(f, k) for f in formations for k in range(1, f.n_followers + 1)]
    gates = [residual.MotionGate(len(members), RobotParams(), 0.05, latency, pose_noise=0.002,
                                 options=GateOptions(window=6, feedforward=True)) for _ in range(2)]
    obs = random_rows(rng, members, 0.6)
    every = np.arange(len(members))
    opened = 0
    for step in range(25):
        if rng.random() < 0.2:
            again = rng.choice(len(members), size=3, replace=False)
            for g in gates:
                g.restart(again)
        obs = obs + 0.01 * (random_rows(rng, members, 0.6) - obs)
        obs[:, [MASK, SLOT_SIZE + MASK]] = random_rows(rng, members, 0.6)[:, [MASK, SLOT_SIZE + MASK]]
        whole = gates[0].update(every, obs)
        part = rng.permutation(len(members))
        a, b = np.sort(part[: len(part) // 2]), np.sort(part[len(part) // 2:])
        first, second = gates[1].update(a, obs[a]), gates[1].update(b, obs[b])
        for key in ("gate", "motion", "threshold", "velocity", "feedforward", "turn"):
            split = np.empty_like(whole[key])
            split[a], split[b] = first[key], second[key]
            assert np.array_equal(whole[key], split), f"{key} at step {step}"
        opened += int((whole["gate"] > 0).sum())
    assert opened > 0  # the windows filled and the parents' motion opened gates: the fits were compared
