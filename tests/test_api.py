"""The env passes PettingZoo's own API checks and keeps its promises about spaces."""

import subprocess
import sys

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec

from formation_env import leader_follower_v0


@pytest.mark.parametrize("dynamics", ["pymunk", "kinematic"])
@pytest.mark.parametrize("formation", ["triangle", "wedge"])
def test_parallel_api(dynamics, formation):
    parallel_api_test(leader_follower_v0.parallel_env(dynamics=dynamics, formation=formation), num_cycles=300)


@pytest.mark.parametrize("dynamics", ["pymunk", "kinematic"])
def test_aec_api(dynamics):
    # the AEC api_test also checks that observations lie in their space and have its dtype
    api_test(leader_follower_v0.env(dynamics=dynamics, init="random"), num_cycles=300)


def test_max_cycles():
    max_cycles_test(leader_follower_v0)


def test_render():
    render_test(lambda render_mode=None: leader_follower_v0.env(render_mode=render_mode, max_cycles=5))


def test_aec_forms_share_the_parallel_env():
    aec = leader_follower_v0.env(formation="diamond")
    assert aec.unwrapped.spec.formation.name == "diamond"
    raw = leader_follower_v0.raw_env()
    assert raw.possible_agents == ["follower_1", "follower_2"]
    assert parallel_to_aec(leader_follower_v0.parallel_env()).possible_agents == raw.possible_agents


def test_spaces_are_cached_objects():
    env = leader_follower_v0.parallel_env()
    assert env.observation_space("follower_1") is env.observation_space("follower_1")
    assert env.observation_space("follower_1") is env.observation_space("follower_2")
    assert env.action_space("follower_2") is env.action_space("follower_2")
    with pytest.raises(ValueError, match="follower_9"):
        env.action_space("follower_9")


@pytest.mark.parametrize("dynamics", ["pymunk", "kinematic"])
@pytest.mark.parametrize("formation", ["triangle", "line", "column", "wedge", "diamond"])
def test_observations_and_state_stay_in_their_spaces(dynamics, formation):
    env = leader_follower_v0.parallel_env(
        dynamics=dynamics, formation=formation, init="random", leader="random", max_cycles=200,
        pose_noise=0.01, heading_noise=0.02, latency=2, terminate_on_collision=False,
    )
    rng = np.random.default_rng(1)
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        space = env.observation_space(env.possible_agents[0])
        steps = 0
        while env.agents:
            for agent, o in obs.items():
                assert o.dtype == np.float32 and o.shape == space.shape
                assert space.contains(o), (agent, o)
            state = env.state()
            assert env.state_space.contains(state), state
            actions = {a: rng.uniform(-1.5, 1.5, 2) * env.action_space(a).high for a in env.agents}
            obs, *_ = env.step(actions)
            steps += 1
        assert steps > 0


def test_importing_formation_env_does_not_import_torch_or_pygame():
    code = (
        "import sys, formation_env, baselines; "
        "print('torch' in sys.modules, 'pygame' in sys.modules, 'matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False", "False"]
