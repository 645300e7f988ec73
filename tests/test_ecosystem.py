"""The env through other libraries' routes: SuperSuit's vector envs feeding Stable-Baselines3.

Skipped without the ``supersuit`` extra (``pip install -e .[supersuit]``, which brings SB3).
"""

from __future__ import annotations

import numpy as np
import pytest

from formation_env import leader_follower_v0

ss = pytest.importorskip("supersuit")
pytest.importorskip("stable_baselines3")


def _vector(copies: int, **kwargs):
    env = leader_follower_v0.parallel_env(init="random", leader="random", max_cycles=30, **kwargs)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(vec, copies, num_cpus=0, base_class="stable_baselines3")


def _copies(obs: np.ndarray, copies: int) -> list[bytes]:
    """The observations of each copy (its followers' rows), as bytes."""
    return [block.tobytes() for block in np.split(obs, copies)]


def test_supersuit_copies_of_one_env_are_distinct_and_sb3_trains_on_them():
    """Every copy used to carry one random stream: N identical copies."""
    from stable_baselines3 import PPO

    copies = 3
    vec = _vector(copies)
    obs = vec.reset()
    assert obs.shape == (copies * 2, 16)
    assert len(set(_copies(obs, copies))) == copies
    # SB3 seeds through VecEnv.seed, which SuperSuit's concatenated env lacks: seed=None
    model = PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, verbose=0)
    model.learn(300)
    assert model.num_timesteps >= 300
    obs, rewards, dones, infos = vec.step(np.zeros((copies * 2, 2), np.float32))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
    assert len(set(_copies(obs, copies))) == copies
    vec.close()


def test_a_seeded_supersuit_reset_gives_distinct_reproducible_copies():
    copies = 3
    first, second = _vector(copies), _vector(copies)
    a, _ = first.venv.reset(seed=11)  # ConcatVecEnv seeds copy i with seed + i
    b, _ = second.venv.reset(seed=11)
    assert np.array_equal(a, b) and len(set(_copies(a, copies))) == copies
    actions = np.tile(np.array([[0.2, 0.5]], np.float32), (copies * 2, 1))
    for _ in range(40):  # through the auto-reset at max_cycles
        oa, ra, *_ = first.venv.step(actions)
        ob, rb, *_ = second.venv.step(actions)
        assert np.array_equal(oa, ob) and np.array_equal(ra, rb)
