"""Training and learned-policy inference on the vector env: ``NumpyMLPPolicy.batch``,
``VectorFollowerVecEnv`` and ``formation-env train --vector``."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.importorskip("stable_baselines3")

from baselines import SHIPPED_POLICY  # noqa: E402
from baselines.learned import NumpyMLPPolicy  # noqa: E402
from baselines.rl.tasks import DEFAULT_TASK, Task  # noqa: E402
from baselines.rl.vec_env import FollowerVecEnv, VectorFollowerVecEnv  # noqa: E402
from formation_env import leader_follower_v0  # noqa: E402
from formation_env.apps.cli import main  # noqa: E402
from formation_env.observation import LAST_ACTION, OBS_SIZE  # noqa: E402

FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
AGENTS = ["follower_1", "follower_2"]


def shipped() -> dict[str, np.ndarray]:
    with np.load(SHIPPED_POLICY, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def policy_of(history: int = 1, norm: bool = False, seed: int = 0) -> NumpyMLPPolicy:
    """The shipped policy's arrays, its first layer widened to ``history`` stacked observations
    (random weights, so every slot of the stack matters) and observation statistics if ``norm``."""
    arrays = shipped()
    rng = np.random.default_rng(seed)
    n_in = history * OBS_SIZE
    if history > 1:
        arrays["W0"] = rng.normal(0.0, 0.3, (arrays["W0"].shape[0], n_in)).astype(np.float32)
        arrays["history"] = np.array(history)
    if norm:
        arrays.update(obs_norm=np.array(1), obs_mean=rng.normal(0, 0.5, n_in).astype(np.float32),
                      obs_var=rng.uniform(0.1, 4.0, n_in).astype(np.float32), obs_eps=np.array(1e-8),
                      obs_clip=np.array(5.0))
    return NumpyMLPPolicy(arrays, "test").bind(AGENTS)


def per_follower(policy: NumpyMLPPolicy, sequence: np.ndarray, fresh: np.ndarray) -> np.ndarray:
    """The dict interface env by env: ``sequence[t, env, follower, obs]``, ``fresh[t, env]``."""
    out = np.zeros(sequence.shape[:3] + (2,), dtype=np.float32)
    for i in range(sequence.shape[1]):
        for t in range(sequence.shape[0]):
            if t == 0 or fresh[t, i]:
                policy.reset()
            actions = policy({a: sequence[t, i, k] for k, a in enumerate(AGENTS)})
            out[t, i] = [actions[a] for a in AGENTS]
    return out


def batched(policy: NumpyMLPPolicy, sequence: np.ndarray, fresh: np.ndarray) -> np.ndarray:
    policy.reset_batch()
    return np.stack([policy.batch(sequence[t], fresh=fresh[t]) for t in range(sequence.shape[0])])


def space_samples(shape: tuple[int, ...], seed: int) -> np.ndarray:
    space = leader_follower_v0.parallel_env().observation_space("follower_1")
    rng = np.random.default_rng(seed)
    low, high = np.maximum(space.low, -3.0), np.minimum(space.high, 3.0)  # the space is unbounded in places
    return rng.uniform(low, high, shape + (OBS_SIZE,)).astype(np.float32)


# --- batched inference ----------------------------------------------------------------------


@pytest.mark.parametrize("history, norm", [(1, False), (1, True), (3, False), (2, True)])
def test_batch_equals_the_per_follower_policy_on_10k_observations_of_the_space(history, norm):
    policy = policy_of(history, norm)
    steps = 1 if history == 1 else 5
    envs = 10_000 // (2 * steps)
    sequence = space_samples((steps, envs, 2), seed=history)
    fresh = np.random.default_rng(1).random((steps, envs)) < 0.2  # episodes restarting here and there
    got = batched(policy, sequence, fresh)
    assert got.shape == (steps, envs, 2, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got, per_follower(policy, sequence, fresh), rtol=0, atol=1e-9)
    if history > 1:  # the stacks matter: ignoring the restarts would give other actions
        assert not np.allclose(batched(policy, sequence, np.zeros_like(fresh))[fresh], got[fresh])


@pytest.mark.parametrize("history", [1, 3])
def test_batch_equals_the_per_follower_policy_on_10k_visited_observations(history):
    policy = policy_of(history, norm=history > 1)
    env = leader_follower_v0.vector_env(64, **DEFAULT_TASK.replace(max_cycles=30).env_kwargs())
    obs, infos = env.reset(seed=3)
    sequence, fresh = [obs], [np.ones(64, dtype=bool)]
    policy.reset_batch()
    for _ in range(79):  # the policy drives; episodes end and restart on the way
        obs, _, _, _, infos = env.step(policy.batch(sequence[-1], fresh=fresh[-1]))
        sequence.append(obs)
        fresh.append(infos.get("_final_obs", np.zeros(64, dtype=bool)))
    sequence, fresh = np.stack(sequence), np.stack(fresh)
    assert sequence.shape[:3] == (80, 64, 2) and fresh[1:].any()
    np.testing.assert_allclose(batched(policy, sequence, fresh), per_follower(policy, sequence, fresh),
                               rtol=0, atol=1e-9)


@FUZZ
@given(envs=st.integers(1, 6), steps=st.integers(1, 6), history=st.integers(1, 4), norm=st.booleans(),
       seed=st.integers(0, 2**31))
def test_batch_equals_the_per_follower_policy_property(envs, steps, history, norm, seed):
    policy = policy_of(history, norm, seed)
    sequence = space_samples((steps, envs, 2), seed)
    fresh = np.random.default_rng(seed).random((steps, envs)) < 0.3
    np.testing.assert_allclose(batched(policy, sequence, fresh), per_follower(policy, sequence, fresh),
                               rtol=0, atol=1e-9)


def test_batch_refuses_bad_observations_naming_the_env_and_follower():
    policy = policy_of(2)
    obs = space_samples((3, 2), 0)
    bad = obs.copy()
    bad[2, 1, 4] = np.nan
    with pytest.raises(ValueError, match=r"follower_2 in env 2 is not finite"):
        policy.batch(bad)
    for shape in [(3, OBS_SIZE), (3, 2, OBS_SIZE + 1), (0, 2, OBS_SIZE)]:
        with pytest.raises(ValueError, match=r"shape \(num_envs, n_followers, 16\)"):
            policy.batch(np.zeros(shape, dtype=np.float32))
    with pytest.raises(ValueError, match="numeric"):
        policy.batch(np.full((3, 2, OBS_SIZE), "x"))
    policy.batch(obs)
    with pytest.raises(ValueError, match="fresh must be 3 booleans"):
        policy.batch(obs, fresh=[True, False])


# --- the SB3 VecEnv over env × follower -----------------------------------------------------


def test_vector_adapter_spaces_shapes_and_vecenv_api():
    venv = VectorFollowerVecEnv(DEFAULT_TASK, n_envs=3)
    assert venv.num_envs == 6 and venv.n_agents == 2 and venv.n_copies == 3
    assert venv.observation_space.shape == (OBS_SIZE,) and venv.action_space.shape == (2,)
    assert np.all(venv.action_space.low == -1) and np.all(venv.action_space.high == 1)
    assert [venv.copy_of(i) for i in range(6)] == [0, 0, 1, 1, 2, 2]
    assert [venv.agent_of(i) for i in range(6)] == AGENTS * 3
    assert venv.seed(4) == [4, 4, 5, 5, 6, 6]
    obs = venv.reset()
    assert obs.shape == (6, OBS_SIZE) and obs.dtype == np.float32
    obs, rewards, dones, infos = venv.step(np.zeros((6, 2), dtype=np.float32))
    assert obs.shape == (6, OBS_SIZE) and rewards.shape == (6,) and dones.shape == (6,) and len(infos) == 6
    assert rewards.dtype == np.float32 and dones.dtype == bool and not dones.any()
    assert venv.last_infos["local_error"].shape == (3, 2)
    assert venv.get_attr("render_mode") == [None] * 6 and venv.render() is None
    assert venv.get_attr("num_envs", indices=[0, 5]) == [3, 3]
    assert venv.env_is_wrapped(object) == [True] * 6
    venv.close()


def test_vector_adapter_passes_sb3s_vecenv_checks():
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    venv = VectorFollowerVecEnv(Task(max_cycles=10), n_envs=2, history=2)
    assert venv.observation_space.shape == (2 * OBS_SIZE,)
    wrapped = VecNormalize(VecMonitor(venv), norm_obs=True, norm_reward=True)
    wrapped.seed(0)
    obs = wrapped.reset()
    assert obs.shape == (4, 2 * OBS_SIZE) and np.isfinite(obs).all()
    assert all(venv.observation_space.contains(row) for row in venv._history.buffer)  # SB3's space checks
    assert all(venv.action_space.contains(venv.action_space.sample()) for _ in range(5))
    episodes = 0
    for _ in range(25):
        obs, rewards, dones, infos = wrapped.step(np.ones((4, 2), dtype=np.float32) * 0.2)
        assert np.isfinite(obs).all() and np.isfinite(rewards).all()
        episodes += sum("episode" in i for i in infos)  # VecMonitor saw the episode ends
    assert episodes == 2 * 4  # two episodes of 10 steps for each of the four sub-envs


@pytest.mark.parametrize("history", [1, 2])
def test_vector_adapter_equals_the_follower_vec_env_step_for_step(history):
    """The same seeded task on both adapters: the same observations, rewards, dones, truncation flags
    and terminal observations, over several episodes with mixtures of leaders and starts."""
    task = DEFAULT_TASK.replace(max_cycles=25)
    a, b = FollowerVecEnv(task, n_envs=4, history=history), VectorFollowerVecEnv(task, n_envs=4, history=history)
    a.seed(11), b.seed(11)
    np.testing.assert_allclose(a.reset(), b.reset(), rtol=0, atol=1e-6)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(120):
        act = rng.uniform(-1, 1, (8, 2)).astype(np.float32)
        (oa, ra, da, ia), (ob, rb, db, ib) = a.step(act), b.step(act)
        np.testing.assert_allclose(oa, ob, rtol=0, atol=1e-6)
        np.testing.assert_allclose(ra, rb, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(da, db)
        for x, y in zip(ia, ib):
            assert ("terminal_observation" in x) == ("terminal_observation" in y)
            if "terminal_observation" in x:
                ends += 1
                assert x["TimeLimit.truncated"] is y["TimeLimit.truncated"]
                np.testing.assert_allclose(x["terminal_observation"], y["terminal_observation"], rtol=0, atol=1e-6)
    assert ends >= 8 * 4
    np.testing.assert_array_equal(a.episodes, b.episodes)


def test_vector_adapter_flags_truncation_and_gives_the_terminal_observation():
    venv = VectorFollowerVecEnv(env_kwargs={"leader": "circle", "max_cycles": 5}, n_envs=2, history=2)
    venv.seed(1)
    venv.reset()
    for step in range(1, 6):
        obs, rewards, dones, infos = venv.step(np.full((4, 2), 0.3, dtype=np.float32))
        if step < 5:
            assert not dones.any() and all(not i for i in infos)
            before = obs.copy()
    assert dones.all() and all(info["TimeLimit.truncated"] is True for info in infos)
    final = venv.last_infos["final_obs"].reshape(4, OBS_SIZE)
    for i, info in enumerate(infos):  # the stack of the last step, not the first of the new episode
        np.testing.assert_array_equal(info["terminal_observation"][:OBS_SIZE], before[i, OBS_SIZE:])
        np.testing.assert_array_equal(info["terminal_observation"][OBS_SIZE:], final[i])
        np.testing.assert_array_equal(obs[i, :OBS_SIZE], obs[i, OBS_SIZE:])  # restarted with repeats
    assert np.all(obs[:, LAST_ACTION:OBS_SIZE] == 0) and list(venv.episodes) == [1, 1]
    assert list(venv.episode_steps) == [0, 0]


def test_vector_adapter_a_collision_terminates_without_the_time_limit_flag():
    venv = VectorFollowerVecEnv(env_kwargs={"leader": "stop", "init": "random", "max_cycles": 400}, n_envs=16)
    venv.seed(0)
    venv.reset()
    towards = np.zeros((32, 2), dtype=np.float32)
    towards[:, 0] = 1.0  # full speed ahead: some robots run into each other
    for _ in range(200):
        obs, rewards, dones, infos = venv.step(towards)
        if dones.any():
            break
    assert dones.any() and not dones.all()
    for i in np.flatnonzero(dones):
        assert infos[i]["TimeLimit.truncated"] is False and "terminal_observation" in infos[i]
    assert all(not infos[i] for i in np.flatnonzero(~dones))


def test_vector_adapter_seeds_replay_and_each_env_has_its_own_stream():
    def run(seed, n_envs, steps=90):
        venv = VectorFollowerVecEnv(Task(max_cycles=40), n_envs=n_envs)
        venv.seed(seed)
        out = [venv.reset()]
        act = np.full((venv.num_envs, 2), 0.1, dtype=np.float32)
        for _ in range(steps):
            out.append(venv.step(act)[0])
        return np.stack(out)

    a = run(5, 2)
    np.testing.assert_array_equal(a, run(5, 2))  # replays over several episodes (auto-resets)
    assert not np.array_equal(a[:, :2], a[:, 2:])
    np.testing.assert_array_equal(a[:, 2:], run(6, 1))  # env 1 of seed 5 is env 0 of seed 6


def test_vector_adapter_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="kinematic world only"):
        VectorFollowerVecEnv(DEFAULT_TASK.replace(dynamics="pymunk"))
    with pytest.raises(ValueError, match="n_envs"):
        VectorFollowerVecEnv(DEFAULT_TASK, n_envs=0)
    with pytest.raises(ValueError, match="either task or env_kwargs"):
        VectorFollowerVecEnv(DEFAULT_TASK, env_kwargs={"leader": "stop"})
    venv = VectorFollowerVecEnv(DEFAULT_TASK, n_envs=1)
    venv.set_options({"poses": [(0, 0, 0)] * 3})
    with pytest.raises(ValueError, match="takes no options"):
        venv.reset()


# --- formation-env train on it --------------------------------------------------------------

SMALL = ["--n-envs", "2", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "2", "--eval-episodes", "0",
         "--quiet"]


def test_train_uses_the_vector_env_for_the_kinematic_world_and_records_it(tmp_path):
    import argparse

    from baselines.rl.train import add_arguments, build

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    kinds = {}
    for flags in ([], ["--no-vector"], ["--dynamics", "pymunk"], ["--vector"]):
        model, venv, *_ = build(parser.parse_args(SMALL + flags))
        kinds[tuple(flags)] = type(venv).__name__
        venv.close()
    assert kinds == {(): "VectorFollowerVecEnv", ("--no-vector",): "FollowerVecEnv",
                     ("--dynamics", "pymunk"): "FollowerVecEnv", ("--vector",): "VectorFollowerVecEnv"}
    for flags, vector in (([], True), (["--no-vector"], False)):
        out = tmp_path / str(vector)
        assert main(["train", "--timesteps", "500", "--out", str(out), *SMALL, *flags]) == 0
        config = json.loads((out / "config.json").read_text())
        assert config["vector_env"] is vector
        words = config["command"].split()
        assert ("--no-vector" in words) is not vector and ("--vector" in words) is vector


def test_train_refuses_vector_with_pymunk(tmp_path, capsys):
    assert main(["train", "--vector", "--dynamics", "pymunk", "--out", str(tmp_path), *SMALL]) == 2
    assert "--vector needs --dynamics kinematic" in capsys.readouterr().err


def test_two_seeded_ppo_runs_on_the_vector_env_give_identical_weights():
    import argparse

    from baselines.rl.train import add_arguments, build

    parser = argparse.ArgumentParser()
    add_arguments(parser)

    def weights(seed):
        model, venv, *_ = build(parser.parse_args(SMALL + ["--seed", str(seed)]))
        model.learn(1000)
        venv.close()
        return {k: v.detach().numpy().copy() for k, v in model.policy.state_dict().items()}

    a, b, c = weights(3), weights(3), weights(4)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert any(not np.array_equal(a[k], c[k]) for k in a)


@FUZZ
@given(formation=st.sampled_from(["triangle", "line", "column", "wedge", "diamond"]),
       leader=st.sampled_from(["stop", "straight", "circle", "figure8", "random", "stop_and_go", "waypoints"]),
       init=st.sampled_from(["formation", "random"]), noise=st.sampled_from([0.0, 0.005]),
       latency=st.integers(0, 2), max_cycles=st.integers(3, 15), n_envs=st.integers(1, 3),
       history=st.integers(1, 3), seed=st.integers(0, 2**20))
def test_vector_adapter_equals_the_follower_vec_env_property(formation, leader, init, noise, latency, max_cycles,
                                                              n_envs, history, seed):
    """Random configurations (every preset, leader program, start, noise, latency, history): the
    two adapters give the same observations, rewards, dones and end-of-episode infos."""
    kwargs = dict(formation=formation, leader=leader, init=init, pose_noise=noise, heading_noise=2 * noise,
                  latency=latency, max_cycles=max_cycles, dynamics="kinematic")
    a = FollowerVecEnv(env_kwargs=kwargs, n_envs=n_envs, history=history)
    b = VectorFollowerVecEnv(env_kwargs=kwargs, n_envs=n_envs, history=history)
    assert a.num_envs == b.num_envs and a.observation_space == b.observation_space
    a.seed(seed), b.seed(seed)
    np.testing.assert_allclose(a.reset(), b.reset(), rtol=0, atol=1e-5)
    rng = np.random.default_rng(seed)
    for _ in range(2 * max_cycles + 3):
        act = rng.uniform(-1, 1, (a.num_envs, 2)).astype(np.float32)
        (oa, ra, da, ia), (ob, rb, db, ib) = a.step(act), b.step(act)
        np.testing.assert_allclose(oa, ob, rtol=0, atol=1e-5)
        np.testing.assert_allclose(ra, rb, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(da, db)
        for x, y in zip(ia, ib):
            if "terminal_observation" in x:
                assert x["TimeLimit.truncated"] is y["TimeLimit.truncated"]
                np.testing.assert_allclose(x["terminal_observation"], y["terminal_observation"], rtol=0, atol=1e-5)
            else:
                assert "terminal_observation" not in y
