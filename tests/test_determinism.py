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
