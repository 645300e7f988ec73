"""Same seed and actions: bit-identical trajectories (PettingZoo's seed test checks one step only)."""

import numpy as np
import pytest

from formation_env import leader_follower_v0


def rollout(steps, seed, **kwargs):
    env = leader_follower_v0.parallel_env(max_cycles=steps, **kwargs)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [np.stack([obs[a] for a in env.possible_agents])]
    rewards = []
    while env.agents:
        actions = {a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents}
        obs, rew, *_ = env.step(actions)
        if obs:
            trace.append(np.stack([obs[a] for a in obs]))
        rewards.append(list(rew.values()))
        trace.append(env.state())
    return trace, rewards


@pytest.mark.parametrize(
    "kwargs",
    [
        {"dynamics": "pymunk", "init": "random", "leader": "random", "terminate_on_collision": False},
        {"dynamics": "kinematic", "init": "random", "leader": "random", "pose_noise": 0.01, "latency": 1},
        {"dynamics": "pymunk", "formation": "wedge", "walls": True, "arena": 1.5, "terminate_on_collision": False},
    ],
)
def test_same_seed_same_trajectory_for_1000_steps(kwargs):
    a, ra = rollout(1000, 7, **kwargs)
    b, rb = rollout(1000, 7, **kwargs)
    assert len(a) == len(b) > 1000
    for x, y in zip(a, b):
        assert x.tobytes() == y.tobytes()
    assert ra == rb


def test_different_seeds_differ():
    a, _ = rollout(50, 1, init="random", leader="random")
    b, _ = rollout(50, 2, init="random", leader="random")
    assert a[0].tobytes() != b[0].tobytes()


def test_reset_with_the_same_seed_replays_after_a_different_episode():
    env = leader_follower_v0.parallel_env(init="random", leader="random", terminate_on_collision=False)
    actions = {a: np.array([0.2, 1.0], np.float32) for a in env.possible_agents}

    def episode(seed, n=200):
        env.reset(seed=seed)
        for _ in range(n):
            env.step(actions)
        return env.state()

    first = episode(3)
    episode(4, 57)
    assert episode(3).tobytes() == first.tobytes()


def _trace(env, actions):
    out = []
    for a in actions:
        if not env.agents:
            break
        obs, rewards, terms, truncs, infos = env.step(a)
        out.append((env.state().tobytes(), [o.tobytes() for o in obs.values()], list(rewards.values()),
                    [i["local_error"] for i in infos.values()], env.poses()))
    return out


@pytest.mark.parametrize("copier", ["deepcopy", "pickle"])
@pytest.mark.parametrize(
    "kwargs",
    [
        {"dynamics": "pymunk", "formation": "diamond", "leader": "random", "init": "random"},
        {"dynamics": "kinematic", "formation": "wedge", "leader": "waypoints", "pose_noise": 0.01, "latency": 2},
        # robots pushed into each other: the copy carries Chipmunk's cached contact impulses
        {"dynamics": "pymunk", "formation": "line", "leader": "stop", "terminate_on_collision": False,
         "walls": True, "arena": 0.6, "heading_noise": 0.05},
    ],
)
def test_a_copy_of_a_reset_env_continues_bit_for_bit(kwargs, copier):
    import copy
    import pickle

    env = leader_follower_v0.parallel_env(max_cycles=400, **kwargs)
    env.reset(seed=5)
    rng = np.random.default_rng(2)
    actions = [{a: rng.uniform(-0.5, 0.5, 2).astype(np.float32) for a in env.possible_agents} for _ in range(300)]
    if kwargs.get("leader") == "stop":  # both followers drive at the leader: they touch and keep pushing
        actions = [{"follower_1": np.array([0.0, 0.0], np.float32), "follower_2": np.array([0.0, 0.0], np.float32)}
                   for _ in range(5)] + actions
        env.reset(seed=5, options={"poses": [(0.0, 0.0, 0.0), (0.0, 0.2, -np.pi / 2), (0.0, -0.2, np.pi / 2)]})
        actions = [{a: np.array([0.3, 0.0], np.float32) for a in env.possible_agents} for _ in range(300)]
    _trace(env, actions[:50])
    if kwargs.get("leader") == "stop":
        assert min(env.state().reshape(-1, 6)[1:, 1] ** 2) < 0.1**2  # in contact now
    twin = copy.deepcopy(env) if copier == "deepcopy" else pickle.loads(pickle.dumps(env))
    ours, theirs = _trace(env, actions[50:]), _trace(twin, actions[50:])
    assert len(ours) > 40 and ours == theirs
    env.reset(seed=9)
    twin.reset(seed=9)
    assert _trace(env, actions[:30]) == _trace(twin, actions[:30])


def test_copies_made_before_the_first_reset_draw_their_own_streams():
    """A first reset(seed=None) seeds from entropy, so vectorised copies of one env are distinct."""
    import copy
    import pickle

    env = leader_follower_v0.parallel_env(init="random", leader="random")
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    starts = {tuple(c.reset()[0]["follower_1"].tobytes()) for c in [env, *copies]}
    assert len(starts) == 4
    # a seed still fixes everything, and a later unseeded reset continues the seeded stream
    first = [c.reset(seed=3)[0]["follower_1"].tobytes() for c in [env, *copies]]
    later = [c.reset()[0]["follower_1"].tobytes() for c in [env, *copies]]
    assert len(set(first)) == 1 and len(set(later)) == 1


def test_an_env_with_a_window_pickles_without_it():
    import pickle

    env = leader_follower_v0.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    twin = pickle.loads(pickle.dumps(env))
    assert twin._renderer is None and np.array_equal(twin.render(), frame)
