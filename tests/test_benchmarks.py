"""The benchmark scripts find the peers they compare against."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture
def step_throughput(load_bench):
    return load_bench("step_throughput.py")


def test_spread_peer_is_found_under_either_name(step_throughput):
    pytest.importorskip("mpe2")
    module, name = step_throughput.load_spread()
    assert name in ("simple_spread_v4", "simple_spread_v3")
    env = module.parallel_env(N=3, max_cycles=5, continuous_actions=False)
    env.reset(seed=0)
    assert len(env.agents) == 3
    env.close()
    # whichever name this mpe2 lacks is passed over, not an error
    module2, name2 = step_throughput.load_spread(("simple_spread_v999", "simple_spread_v4", "simple_spread_v3"))
    assert (module2, name2) == (module, name)


def test_missing_spread_is_a_skip_note_naming_the_versions(step_throughput):
    pytest.importorskip("mpe2")
    module, note = step_throughput.load_spread(("simple_spread_v998", "simple_spread_v999"))
    assert module is None
    assert note.startswith("MPE2 skipped") and "simple_spread_v998" in note and "simple_spread_v999" in note


def test_mpe_system_says_which_env_it_runs(step_throughput):
    pytest.importorskip("mpe2")
    system, note = step_throughput.mpe2_system()
    _, name = step_throughput.load_spread()
    assert name in system.name and f"mpe2.{name}" in note
    assert system.block(3) > 0 and not system.ended()


@pytest.fixture
def neighbours_bench(load_bench):
    return load_bench("neighbours.py", "neighbours_bench")


@pytest.mark.parametrize("n", [2, 5, 10, 50])
def test_the_neighbours_benchmark_grid_is_a_valid_formation_of_n_followers(neighbours_bench, n):
    spec = neighbours_bench.grid_formation(n)
    assert spec.n_followers == n
    assert all(max(spec.parents(k)) < k for k in range(1, n + 1))
    env = neighbours_bench.make_env(n, 3, "kinematic")
    assert env.observation_space("follower_1").shape == (16 + 9,)
    assert neighbours_bench.time_steps(env, 3) > 0.0 and env.agents  # stopped leader, zero commands: no contact


def test_the_neighbours_benchmark_reports_a_ratio_per_world_and_k(neighbours_bench):
    per_step = {(w, n, k): 1e-6 * n * (2.0 if n == 2 else 1.0)
                for w in neighbours_bench.WORLDS for n in neighbours_bench.SIZES for k in neighbours_bench.KS}
    assert neighbours_bench.ratio(per_step, "kinematic", 3) == pytest.approx(0.5)
    lines = neighbours_bench.report({"per_step": per_step, "search": {n: 1e-6 for n in neighbours_bench.SIZES}})
    assert sum(line.startswith("| kinematic") or line.startswith("| pymunk") for line in lines) == 4
    assert "NOT met" not in "\n".join(lines)



def _per_env(contacts_bench, name, env, obs):
    """The commands of one fresh policy per env, called on its observation dict."""
    import numpy as np

    out = np.empty(obs.shape[:2] + (2,), dtype=np.float32)
    for i in range(obs.shape[0]):
        policy = contacts_bench.build(name, env)
        policy.reset(0)
        view = obs[i] if not hasattr(policy, "obs_size") else obs[i, :, : policy.obs_size]
        actions = policy({a: view[k] for k, a in enumerate(env.possible_agents)})
        out[i] = [actions[a] for a in env.possible_agents]
    return out


@pytest.mark.parametrize("shape", ["parent", "leader"])
@pytest.mark.parametrize("name", ["nf", "nf+filter"])
def test_the_contacts_runner_batches_where_the_policy_takes_the_batch_and_says_why_not(contacts_bench, shape, name):
    """NF's batch takes the paper's goals; where it refuses v1's leader-frame goals with a
    ValueError (until its leader mode is batched), the runner falls back to one policy per env and
    records the refusal: either way the commands are the per-env policies'."""
    import numpy as np

    from formation_env import leader_follower_v1

    kwargs = contacts_bench.env_kwargs("wedge", 20, shape)
    env = leader_follower_v1.parallel_env(**kwargs)
    obs, _ = leader_follower_v1.vector_env(3, **kwargs).reset(seed=4)
    runner = contacts_bench.Runner(name, env, 3, obs)
    assert runner.batch is not None or shape == "leader"
    assert (runner.why == "") == (runner.batch is not None) and (runner.batch or "16 + 3 K" in runner.why), runner.why
    np.testing.assert_allclose(runner(obs, np.ones(3, dtype=bool)), _per_env(contacts_bench, name, env, obs),
                               atol=1e-6)


@pytest.mark.parametrize("shape", ["parent", "leader"])
def test_the_contacts_timing_crowds_the_neighbour_slot_in_either_layout(contacts_bench, shape):
    """The filter's timing puts a neighbour inside the barrier: in the leader-frame layout the
    slot comes after the relayed leader frame, which must stay as observed (writing at the v0
    length overwrote that block and left the neighbour slots as they were)."""
    from baselines import make_policy
    from formation_env import leader_follower_v1

    env = leader_follower_v1.parallel_env(formation="wedge", init="formation", dynamics="kinematic", shape=shape)
    obs, _ = env.reset(seed=0)
    crowded = {a: contacts_bench.crowd(x.copy(), shape) for a, x in obs.items()}
    for a in obs:  # everything before the slot is as observed
        start = contacts_bench.neighbour_start(shape)
        assert (crowded[a][:start] == obs[a][:start]).all()
    filt = make_policy("nf+filter", env)
    filt(obs)
    assert filt.counters.acted == 0  # in formation, nobody inside the barrier
    filt(crowded)
    assert filt.counters.acted == len(obs)  # every follower's command changed


@pytest.fixture
def residual_cells(load_bench):
    return load_bench("residual_cells.py")


def _episodes_csv(folder: Path, rows: list[tuple]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    head = ("policy,formation,leader,start,seed,mean_error,steady_error,gamma_hat,collided,min_separation,"
            "global_mean_error")
    lines = [head] + [",".join(map(str, (*r, "nan", 0, 0.5, 0.1))) for r in rows]
    (folder / "compare_episodes.csv").write_text("\n".join(lines) + "\n")
    return folder


def test_the_residual_cells_judge_each_cell_against_nf(residual_cells, tmp_path, capsys):
    """A moving cell 40 % lower (met), one 20 % lower (missed), a stopped cell 2 mm off at rest
    (missed, and worse), a stopped cell at exact rest for both (met, not worse); means over seeds."""
    folder = _episodes_csv(tmp_path / "cmp", [
        ("nf", "column", "circle_0.1", "random", 0, 0.10, 0.05),
        ("nf", "column", "circle_0.1", "random", 1, 0.20, 0.05),
        ("res", "column", "circle_0.1", "random", 0, 0.06, 0.01),
        ("res", "column", "circle_0.1", "random", 1, 0.12, 0.01),
        ("nf", "wedge", "random", "random", 0, 0.10, 0.05), ("res", "wedge", "random", "random", 0, 0.08, 0.01),
        ("nf", "wedge", "stop", "random", 0, 0.010, 0.0003), ("res", "wedge", "stop", "random", 0, 0.010, 0.0023),
        ("nf", "line", "stop", "formation", 0, 0.0, 0.0), ("res", "line", "stop", "formation", 0, 0.0, 0.0),
    ])
    assert residual_cells.main([str(folder), "--residual", "res", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "| column | circle_0.1 | random |" in out and "moving: 40 % lower met" in out
    assert "moving: 20 % lower NOT met" in out
    assert "stopped: Δsteady +2.00 mm NOT met; > 5 % worse" in out
    assert "stopped: Δsteady +0.00 mm met |" in out
    assert "1 of 2 cells" in out and "3 of 4 cells (worse: wedge/stop/random)" in out
    assert residual_cells.main([str(folder), "--residual", "other", "--quick"]) == 2  # a label it does not have


def test_a_cell_verdict_of_zero_errors_is_not_worse_and_any_error_beside_zero_is(residual_cells):
    assert not residual_cells.verdict("stop", (0.0, 0.0), (0.0, 0.0))["worse"]
    assert not residual_cells.verdict("stop", (1.1e-16, 5e-17), (5.5e-17, 5e-17))["worse"]  # rounding at rest
    assert residual_cells.verdict("stop", (1e-6, 0.0), (0.0, 0.0))["worse"]
    moving = residual_cells.verdict("circle_0.1", (0.06, 0.01), (0.1, 0.05))
    assert moving["met"] and moving["gain"] == pytest.approx(0.4) and not moving["worse"]
    assert residual_cells.verdict("circle_0.1", (0.1, 0.0526), (0.1, 0.05))["worse"]  # steady 5.2 % above


def test_the_lfs_plot_draws_gains_over_decades_and_zero_at_its_floor(load_bench, tmp_path):
    """γ̂ from 0 (an exact feedforward) to seconds (a plain policy) on one log axis, zero at the floor."""
    pytest.importorskip("matplotlib")
    lfs = load_bench("lfs_gains.py")
    rows = [{"policy": p, "formation": f, "leader": "straight", "gamma_hat_n": 2, "gamma_hat_median": g,
             "gamma_hat_min": g, "gamma_hat_max": 1.1 * g}
            for f in ("triangle", "line") for p, g in (("nf", 0.5), ("ppo_general", 7.0), ("nf+ff_est", 0.0))]
    path = lfs.plot(rows, {"triangle": ["straight"], "line": ["straight"]}, tmp_path / "g.png")
    assert path.stat().st_size > 10_000
