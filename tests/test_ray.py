"""Ray (extra ``ray``): RLlib training of the shared follower policy and ``compare --ray``.

One local Ray instance (2 CPUs, no dashboard) is started for the module and shut
down at its end. Skipped without Ray; ``-m "not slow and not ray"`` skips it too.
"""

import math
import os
import sys

import numpy as np
import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report from the test's Ray
ray = pytest.importorskip("ray")
pytest.importorskip("ray.rllib")

from baselines.learned import NumpyMLPPolicy  # noqa: E402
from baselines.rl import rllib_train  # noqa: E402
from baselines.rl.tasks import Task  # noqa: E402
from formation_env.apps import compare, compare_ray  # noqa: E402
from formation_env.apps.cli import main  # noqa: E402

pytestmark = pytest.mark.ray

POLICIES = ["nf", "zero", "random"]
#: a tiny PPO run: 50-step episodes, 2 env copies × 2 followers × 100 steps per update
TINY = {"n_steps": 100, "batch_size": 100, "n_epochs": 2}


@pytest.fixture(scope="module")
def ray_session():
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="warning", log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_report():
    return compare.run_compare(POLICIES, suite="quick", out_dir=None, workers=1, progress=False, plots=False)


def _same_episodes(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        rx, ry = x.row(), y.row()
        assert rx.keys() == ry.keys()
        for key in rx:
            u, v = rx[key], ry[key]
            if isinstance(u, float) and math.isnan(u):
                assert isinstance(v, float) and math.isnan(v), key
            else:
                assert u == v, (key, u, v)
        np.testing.assert_array_equal(x.t, y.t)
        np.testing.assert_array_equal(x.error, y.error)


def test_rllib_trains_a_shared_policy_and_exports_it(ray_session, tmp_path):
    task = Task(max_cycles=50)
    res = rllib_train.train_rllib(task, timesteps=800, seed=0, num_env_runners=1, n_envs=2, params=TINY,
                                  out=tmp_path / "run", checkpoint_every=400)
    assert res["iterations"] == 2 and res["timesteps"] >= 800
    assert all(math.isfinite(row["episode_return_mean"]) for row in res["history"])
    assert math.isfinite(res["follower_return_mean"]) and res["follower_return_mean"] < 0
    # an episode's return sums its two followers', which share the one module
    assert res["episode_return_mean"] == pytest.approx(2 * res["follower_return_mean"])
    assert res["where"]["cpus"] == 2
    assert res["export_max_error"] < 1e-5
    run = tmp_path / "run"
    assert {"config.json", "progress.csv", "policy.npz", "checkpoint", "checkpoints"} <= {p.name for p in run.iterdir()}
    env = task.make_env()
    policy = NumpyMLPPolicy.for_env(env, run / "policy.npz")
    obs, _ = env.reset(seed=0)
    actions = policy(obs)
    assert set(actions) == set(env.possible_agents)
    assert all(env.action_space(a).contains(u) for a, u in actions.items())
    env.close()


def test_rllib_config_maps_every_follower_to_one_module():
    config = rllib_train.build_config(
        Task(formation="wedge"), num_env_runners=2, envs_per_runner=3,
        training=rllib_train.rllib_hyperparameters(
            {"learning_rate": 1e-3, "batch_size": 64, "n_epochs": 3, "gamma": 0.98, "gae_lambda": 0.9,
             "clip_range": 0.1, "ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 0.5}, 4096, 10_000),
    )
    assert config.enable_rl_module_and_learner and config.enable_env_runner_and_connector_v2
    assert set(config.policies) == {rllib_train.MODULE_ID}
    assert {config.policy_mapping_fn(f"follower_{i}", None) for i in range(1, 5)} == {rllib_train.MODULE_ID}
    assert (config.num_env_runners, config.num_envs_per_env_runner, config.count_steps_by) == (2, 3, "agent_steps")
    assert (config.lr, config.minibatch_size, config.num_epochs, config.lambda_, config.clip_param) == (
        1e-3, 64, 3, 0.9, 0.1)
    assert config.train_batch_size_per_learner == 4096 and config.vf_clip_param == math.inf


def test_train_command_with_the_rllib_backend(ray_session, tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(["train", "--backend", "rllib", "--num-env-runners", "0", "--n-envs", "1", "--max-cycles", "40",
                 "--timesteps", "160", "--n-steps", "80", "--batch-size", "80", "--n-epochs", "1",
                 "--eval-episodes", "1", "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "trained 160 timesteps in 1 iterations" in text and "Ray" in text
    assert (out / "policy.npz").exists() and (out / "evaluation.json").exists()
    assert main(["train", "--backend", "rllib", "--algo", "sac", "--out", str(tmp_path / "x")]) == 2
    assert "PPO only" in capsys.readouterr().err


def test_compare_on_ray_equals_the_local_run(ray_session, local_report):
    report = compare.run_compare(POLICIES, suite="quick", out_dir=None, progress=False, plots=False, ray=True)
    _same_episodes(local_report.episodes, report.episodes)
    assert report.table == local_report.table and report.gamma == local_report.gamma
    assert report.by_policy_leader.__repr__() == local_report.by_policy_leader.__repr__()
    where = report.settings["executor"]
    assert where["backend"] == "ray" and where["cpus"] == 2 and where["tasks"] > 1
    assert "executor" not in local_report.settings  # a local run's files do not depend on the workers
    assert "on Ray" in compare_ray.describe(where)


def test_any_batching_gives_the_same_episodes(ray_session, local_report):
    jobs = [compare.Job("zero", "zero", False, leader, start, 0, 30, "pymunk", False)
            for leader in ("stop", "circle_0.1", "straight") for start in ("formation", "random")]
    local = [compare.run_job(job) for job in jobs]
    for batch in (1, 4, 100):
        episodes, info = compare_ray.run_jobs(jobs, batch=batch)
        assert info["tasks"] == math.ceil(len(jobs) / batch)
        _same_episodes(local, episodes)
    assert compare_ray.batch_size(384, 2) == 32 and compare_ray.batch_size(12, 2) == 2
    assert compare_ray.batch_size(1, 8) == 1


def test_compare_command_with_ray_says_where_it_ran(ray_session, tmp_path, capsys):
    code = main(["compare", "--ray", "--suite", "quick", "--policy", "zero", "--max-cycles", "40",
                 "--out", str(tmp_path), "--no-plots", "--quiet"])
    text = capsys.readouterr().out
    assert code == 0
    assert "ran on Ray" in text and "2 CPUs" in text


def test_without_ray_the_message_says_what_to_install(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(compare_ray.RayNotInstalled, match=r"formation-env\[ray\]"):
        compare_ray.require_ray()
    assert main(["compare", "--ray", "--suite", "quick", "--policy", "zero", "--out", str(tmp_path),
                 "--no-plots", "--quiet"]) == 2
    assert "pip install 'formation-env[ray]'" in capsys.readouterr().err
    assert main(["train", "--backend", "rllib", "--out", str(tmp_path / "x")]) == 2
    assert "pip install 'formation-env[ray]'" in capsys.readouterr().err
