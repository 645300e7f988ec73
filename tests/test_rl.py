"""The RL adapter, training, export and torch-free inference (needs the ``rl`` extra)."""

import json
import subprocess
import sys
from argparse import Namespace

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from baselines.learned import NumpyMLPPolicy  # noqa: E402
from baselines.rl.history import ObservationHistory  # noqa: E402
from baselines.rl.tasks import DEFAULT_TASK, MixedLeader, Task, mixed_leader  # noqa: E402
from baselines.rl.vec_env import FollowerVecEnv, to_normalised_action, to_robot_action  # noqa: E402
from formation_env import leader_follower_v0  # noqa: E402
from formation_env.apps.cli import main  # noqa: E402
from formation_env.observation import LAST_ACTION, OBS_SIZE  # noqa: E402

SMALL = ["--n-envs", "2", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "2", "--eval-episodes", "0"]


def recording_factory(**kwargs):
    """An env factory whose envs remember the observations of their last step."""

    def make():
        env = leader_follower_v0.parallel_env(**kwargs)
        step = env.step

        def recorded(actions):
            out = step(actions)
            env.last_step = out
            return out

        env.step = recorded
        return env

    return make


def args_for(**changes):
    """Parsed ``formation-env train`` options of a small run, with ``changes``."""
    import argparse

    from baselines.rl.train import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(SMALL + ["--quiet"])
    for key, value in changes.items():
        setattr(args, key, value)
    if args.algo == "sac":
        args.n_steps = args.n_epochs = None
    return args


# --- the adapter ----------------------------------------------------------------------------


def test_adapter_spaces_and_shapes():
    venv = FollowerVecEnv(DEFAULT_TASK, n_envs=3)
    assert venv.num_envs == 6 and venv.n_agents == 2
    assert venv.observation_space.shape == (OBS_SIZE,)
    assert venv.action_space.shape == (2,)
    assert np.all(venv.action_space.low == -1) and np.all(venv.action_space.high == 1)
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (6, OBS_SIZE) and obs.dtype == np.float32
    obs, rewards, dones, infos = venv.step(np.zeros((6, 2), dtype=np.float32))
    assert obs.shape == (6, OBS_SIZE) and rewards.shape == (6,) and dones.shape == (6,) and len(infos) == 6
    assert rewards.dtype == np.float32 and dones.dtype == bool and not dones.any()
    assert all("local_error" in info and "collision" in info for info in infos)
    assert venv.get_attr("render_mode") == [None] * 6
    assert venv.env_is_wrapped(object) == [True] * 6
    assert venv.env_method("state", indices=[0, 1, 2]) is not None
    assert venv.render() is None
    venv.set_attr("marker", 7, indices=[2])
    assert venv.get_attr("marker", indices=[2, 3]) == [7, 7]
    venv.close()


def test_followers_of_a_copy_end_together_and_truncation_is_flagged_at_max_cycles():
    venv = FollowerVecEnv(recording_factory(leader="circle", max_cycles=5), n_envs=2)
    venv.seed(1)
    venv.reset()
    for step in range(1, 6):
        obs, rewards, dones, infos = venv.step(np.zeros((4, 2), dtype=np.float32))
        if step < 5:
            assert not dones.any() and all("TimeLimit.truncated" not in i for i in infos)
    assert dones.all()
    assert all(info["TimeLimit.truncated"] is True for info in infos)
    # terminal_observation is the env's last observation; obs is the first one of the new episode
    for i, info in enumerate(infos):
        env = venv.envs[venv.copy_of(i)]
        last_obs = env.last_step[0][venv.agent_of(i)]
        np.testing.assert_array_equal(info["terminal_observation"], last_obs)
        assert not np.array_equal(obs[i], last_obs)
    assert list(venv.episodes) == [1, 1] and list(venv.episode_steps) == [0, 0]
    assert np.all(obs[:, LAST_ACTION:] == 0)  # a fresh episode: no previous command


def test_a_collision_terminates_without_the_time_limit_flag():
    venv = FollowerVecEnv(recording_factory(formation="triangle", leader="stop", max_cycles=200), n_envs=2)
    # copy 0: follower_1 right behind the leader, heading at it; copy 1: in formation
    behind = [(0.0, 0.0, 0.0), (-0.16, 0.0, 0.0), (-0.5, -0.6, 0.0)]
    in_formation = [(0.0, 0.0, 0.0), (-0.4730127, 0.25, 0.0), (-0.4730127, -0.25, 0.0)]
    venv.set_options([{"poses": behind}, {"poses": behind}, {"poses": in_formation}, {"poses": in_formation}])
    venv.seed(0)
    venv.reset()
    forward = np.zeros((4, 2), dtype=np.float32)
    forward[0] = (1.0, 0.0)  # follower_1 of copy 0: full speed ahead
    for _ in range(40):
        obs, rewards, dones, infos = venv.step(forward)
        if dones.any():
            break
    assert list(dones) == [True, True, False, False]
    assert infos[0]["collision"]
    assert infos[0]["TimeLimit.truncated"] is False and infos[1]["TimeLimit.truncated"] is False
    assert rewards[0] < -9.0  # the collision penalty
    last = venv.envs[0].last_step[0]
    np.testing.assert_array_equal(infos[0]["terminal_observation"], last["follower_1"])
    np.testing.assert_array_equal(infos[1]["terminal_observation"], last["follower_2"])
    assert "terminal_observation" not in infos[2]


def test_actions_are_normalised_to_the_robot_limits():
    venv = FollowerVecEnv(env_kwargs={"leader": "stop"}, n_envs=1)
    low, high = venv.robot_action_space.low, venv.robot_action_space.high
    assert tuple(high) == (0.5, 6.0) and tuple(low) == (-0.5, -6.0)
    venv.seed(0)
    venv.reset()
    actions = np.array([[1.0, -1.0], [0.5, 3.0]], dtype=np.float32)  # 3 is clipped to 1
    obs, *_ = venv.step(actions)
    np.testing.assert_allclose(obs[0, LAST_ACTION:], [0.5, -6.0])
    np.testing.assert_allclose(obs[1, LAST_ACTION:], [0.25, 6.0])
    a = np.random.default_rng(0).uniform(-1, 1, (100, 2)).astype(np.float32)
    si = to_robot_action(a, low, high)
    np.testing.assert_allclose(si, venv.to_robot(a))
    np.testing.assert_allclose(to_normalised_action(si, low, high), a, atol=1e-6)
    asym_low, asym_high = np.array([0.0, -1.0]), np.array([0.4, 3.0])
    np.testing.assert_allclose(to_robot_action([[-1, -1], [1, 1], [0, 0]], asym_low, asym_high),
                               [[0, -1], [0.4, 3], [0.2, 1]], atol=1e-6)


def test_history_stacks_oldest_first_and_restarts_with_repeats():
    venv = FollowerVecEnv(recording_factory(leader="straight", max_cycles=3), n_envs=1, history=3)
    assert venv.observation_space.shape == (3 * OBS_SIZE,)
    venv.seed(0)
    o0 = venv.reset()
    first = o0[:, :OBS_SIZE]
    assert all(np.array_equal(o0[:, k * OBS_SIZE:(k + 1) * OBS_SIZE], first) for k in range(3))
    act = np.full((2, 2), 0.3, dtype=np.float32)
    o1, *_ = venv.step(act)
    new1 = o1[:, 2 * OBS_SIZE:]
    np.testing.assert_array_equal(o1[:, :2 * OBS_SIZE], np.hstack([first, first]))
    o2, *_ = venv.step(act)
    np.testing.assert_array_equal(o2[:, :2 * OBS_SIZE], np.hstack([first, new1]))
    o3, _, dones, infos = venv.step(act)
    assert dones.all()
    np.testing.assert_array_equal(infos[0]["terminal_observation"][:OBS_SIZE], new1[0])
    restart = o3[:, :OBS_SIZE]
    assert all(np.array_equal(o3[:, k * OBS_SIZE:(k + 1) * OBS_SIZE], restart) for k in range(3))
    h = ObservationHistory(2, 1, 2)
    h.fill(slice(None), np.array([[1.0], [2.0]]))
    assert h.push(np.array([[3.0], [4.0]])).tolist() == [[1.0, 3.0], [2.0, 4.0]]


def test_seeding_gives_each_copy_its_own_replayable_stream():
    def run(seed, n_envs, steps=130):
        venv = FollowerVecEnv(Task(max_cycles=40), n_envs=n_envs)
        venv.seed(seed)
        out = [venv.reset()]
        act = np.full((venv.num_envs, 2), 0.1, dtype=np.float32)
        for _ in range(steps):
            out.append(venv.step(act)[0])
        return np.stack(out)

    a, b = run(5, 2), run(5, 2)
    np.testing.assert_array_equal(a, b)  # replays over several episodes (auto-resets)
    assert not np.array_equal(a[:, :2], a[:, 2:])  # the copies differ
    np.testing.assert_array_equal(a[:, 2:], run(6, 1))  # copy 1 of seed 5 is copy 0 of seed 6


def test_mixed_leader_picks_members_from_the_given_rng_within_its_bounds():
    program = mixed_leader()
    assert isinstance(program, MixedLeader)
    assert program.v_bound >= max(p.v_bound for p in program.programs)
    picks = []
    for seed in range(60):
        program.reset(np.random.default_rng(seed))
        picks.append(program.index)
        v, w = program(3.0, (0.0, 0.0, 0.0))
        assert abs(v) <= program.v_bound and abs(w) <= program.omega_bound
    assert len(set(picks)) >= 8
    program.reset(np.random.default_rng(3))
    first = program.index
    program.reset(np.random.default_rng(3))
    assert program.index == first
    env = DEFAULT_TASK.make_env()
    starts = set()
    for seed in range(30):
        env.reset(seed=seed)
        starts.add(env.unwrapped.init.last)
    assert starts == {"formation", "random", "paper_outside", "paper_inside"}


# --- training, export, inference ------------------------------------------------------------


def weights(model):
    return {k: v.detach().numpy().copy() for k, v in model.policy.state_dict().items()}


def test_two_seeded_ppo_runs_give_identical_weights():
    from baselines.rl.train import build

    results = []
    for _ in range(2):
        model, venv, *_ = build(args_for(seed=3))
        model.learn(2000)
        results.append(weights(model))
        venv.close()
    assert results[0].keys() == results[1].keys()
    for key in results[0]:
        np.testing.assert_array_equal(results[0][key], results[1][key])
    model, venv, *_ = build(args_for(seed=4))
    model.learn(2000)
    assert any(not np.array_equal(results[0][k], v) for k, v in weights(model).items())


def observations(venv, steps=60):
    rng = np.random.default_rng(0)
    venv.seed(2)
    out = [venv.reset()]
    for _ in range(steps):
        out.append(venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))[0])
    obs = np.concatenate(out)
    noise = rng.normal(0.0, 1.0, (200, obs.shape[1])).astype(np.float32)
    return np.concatenate([obs, noise])  # on and off the distribution


@pytest.mark.parametrize("algo, history, norm_obs", [("ppo", 1, False), ("ppo", 2, True), ("sac", 1, False)])
def test_numpy_inference_equals_sb3_predict(tmp_path, algo, history, norm_obs):
    from baselines.rl.export import export_policy
    from baselines.rl.train import build

    model, venv, wrapped, task, _ = build(args_for(algo=algo, history=history, norm_obs=norm_obs, seed=1))
    if algo == "ppo":
        model.learn(500)  # moves the weights and the normalisation statistics off their start
    obs = observations(venv)
    path = export_policy(model, tmp_path / "p.npz", action_low=venv.robot_action_space.low,
                         action_high=venv.robot_action_space.high, history=history, vec_normalize=wrapped,
                         env_settings=task.to_dict())
    policy = NumpyMLPPolicy.load(path)
    expected, _ = model.predict(wrapped.normalize_obs(obs) if norm_obs else obs, deterministic=True)
    np.testing.assert_allclose(policy.normalised_actions(obs), expected, atol=1e-5)
    np.testing.assert_allclose(policy.to_robot(policy.normalised_actions(obs)), venv.to_robot(expected), atol=1e-5)
    assert policy.history == history and policy.obs_norm == norm_obs and policy.algo == algo
    assert policy.env_settings["formation"] == "triangle"
    with np.load(path, allow_pickle=False) as data:  # plain arrays, no pickle
        assert "W0" in data.files

    # the dict interface, over an episode, in SI units and with the history stacked as in training
    env = task.make_env()
    policy.bind_env(env)
    policy.reset()
    o, _ = env.reset(seed=4)
    stack = ObservationHistory(2, OBS_SIZE, history)
    stack.fill(slice(None), np.stack([o[a] for a in env.possible_agents]))
    for _ in range(5):
        actions = policy(o)
        inputs = stack.buffer.copy()
        sb3 = venv.to_robot(model.predict(wrapped.normalize_obs(inputs) if norm_obs else inputs, deterministic=True)[0])
        for k, agent in enumerate(env.possible_agents):
            assert actions[agent].dtype == np.float32 and actions[agent].shape == (2,)
            np.testing.assert_allclose(actions[agent], sb3[k], atol=1e-5)
        o, *_ = env.step(actions)
        stack.push(np.stack([o[a] for a in env.possible_agents]))
    venv.close()


def test_learned_policy_refuses_an_env_it_does_not_fit(tmp_path):
    from baselines.rl.export import export_policy
    from baselines.rl.train import build

    model, venv, wrapped, *_ = build(args_for())
    path = export_policy(model, tmp_path / "p", action_low=[-0.5, -6], action_high=[0.5, 6])
    assert path.suffix == ".npz"
    policy = NumpyMLPPolicy.load(path)

    class Fake:
        possible_agents = ["follower_1"]

        def observation_space(self, agent):
            from gymnasium import spaces

            return spaces.Box(-1, 1, (12,))

    with pytest.raises(ValueError, match="16"):
        policy.bind_env(Fake())
    from baselines.learned import OtherFormationWarning

    with pytest.warns(OtherFormationWarning, match="records no training formation"):  # exported without a task
        assert policy.bind_env(leader_follower_v0.parallel_env()) is policy


def test_importing_the_learned_policy_does_not_import_torch():
    code = "import sys, baselines, baselines.learned; assert 'torch' not in sys.modules; print('ok')"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "ok\n"


def test_train_command_writes_model_config_logs_checkpoints_and_policy(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--timesteps", "2000", "--out", str(out), "--checkpoint-every", "1000", "--quiet", *SMALL]
    argv[argv.index("--eval-episodes") + 1] = "1"
    assert main(argv) == 0
    for name in ("model.zip", "config.json", "progress.csv", "policy.npz", "vecnormalize.pkl", "evaluation.json"):
        assert (out / name).exists(), name
    assert list(out.glob("events.out.tfevents.*"))
    assert sorted(p.name for p in (out / "checkpoints").glob("model_*_steps.zip"))
    config = json.loads((out / "config.json").read_text())
    assert config["arguments"]["timesteps"] == 2000 and config["hyperparameters"]["n_steps"] == 64
    assert config["task"]["dynamics"] == "kinematic"  # trained in the kinematic world by default …
    assert config["command"].startswith("formation-env train") and "--timesteps 2000" in config["command"]
    assert config["versions"]["stable-baselines3"] and config["task"]["formation"] == "triangle"
    assert config["results"]["timesteps"] >= 2000
    assert "progress" not in capsys.readouterr().err
    evaluation = json.loads((out / "evaluation.json").read_text())  # … and evaluated in pymunk
    from baselines import NavigationFunctionPolicy
    from baselines.rl.tasks import DEFAULT_TASK, evaluate

    nf = {}
    for dynamics in ("kinematic", "pymunk"):
        task = DEFAULT_TASK.replace(dynamics=dynamics)
        env = task.make_env()
        nf[dynamics] = evaluate(NavigationFunctionPolicy.for_env(env), task, 1, env=env).mean_local_error
    assert nf["kinematic"] != nf["pymunk"]
    assert evaluation["nf"]["mean_local_error"] == nf["pymunk"]
    from baselines import make_policy

    policy = make_policy(str(out / "policy.npz"), leader_follower_v0.parallel_env())
    assert isinstance(policy, NumpyMLPPolicy)


def test_train_rejects_bad_options(tmp_path, capsys):
    assert main(["train", "--timesteps", "0", "--out", str(tmp_path), "--quiet"]) == 2
    assert main(["train", "--algo", "sac", "--n-epochs", "3", "--out", str(tmp_path), "--quiet"]) == 2
    assert "PPO option" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--leader", "external"])


def test_task_namespace_round_trip():
    from baselines.rl.train import task_from_args

    task = task_from_args(Namespace(formation="line", leader="circle", init="random", dynamics="kinematic",
                                    max_cycles=100, error_scale=0.05, effort_weight=None, collision_penalty=300.0))
    env = task.make_env()
    spec = env.unwrapped.spec
    assert spec.reward.error_scale == 0.05 and spec.reward.collision_penalty == 300.0 and spec.max_cycles == 100
    assert task.to_dict()["leader"] == "circle"
