"""The TorchRL route: ``torchrl.envs.PettingZooWrapper`` around the env.

TorchRL stacks every observation and info entry across the agents of a group, so these tests
need every follower's entries to have one shape and dtype. Skipped without the ``torchrl``
extra (``pip install -e .[torchrl]``).
"""

from __future__ import annotations

import warnings

import pytest

from formation_env import leader_follower_v0

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from torchrl.envs import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import MarlGroupMapType, check_env_specs  # noqa: E402

MAX_CYCLES = 5
GROUPINGS = {"default": {}, "one_group_per_agent": {"group_map": MarlGroupMapType.ONE_GROUP_PER_AGENT}}


def _wrapped(grouping: str, formation: str = "diamond") -> PettingZooWrapper:
    env = leader_follower_v0.parallel_env(formation=formation, init="random", leader="random", max_cycles=MAX_CYCLES)
    with warnings.catch_warnings():  # TorchRL names the PettingZoo release it was tested with
        warnings.simplefilter("ignore", UserWarning)
        return PettingZooWrapper(env=env, **GROUPINGS[grouping])


@pytest.mark.parametrize("formation", ["triangle", "diamond", "wedge"])
@pytest.mark.parametrize("grouping", sorted(GROUPINGS))
def test_the_wrapper_builds_and_its_specs_hold(grouping, formation):
    """The default grouping (all followers in one group) used to fail at the first reset: one- and
    two-parent followers had parent_velocities of different shapes."""
    env = _wrapped(grouping, formation)
    expected = ["follower"] if grouping == "default" else list(env.possible_agents)
    assert list(env.group_map) == expected
    check_env_specs(env, seed=0)


@pytest.mark.parametrize("grouping", sorted(GROUPINGS))
def test_a_rollout_truncates_at_max_cycles_and_resets(grouping):
    env = _wrapped(grouping)
    env.set_seed(0)
    steps = 2 * MAX_CYCLES + 2
    td = env.rollout(steps, break_when_any_done=False)
    assert td.batch_size == torch.Size([steps])
    truncated, terminated = td["next", "truncated"].squeeze(-1), td["next", "terminated"].squeeze(-1)
    assert truncated.tolist() == [(t + 1) % MAX_CYCLES == 0 for t in range(steps)]
    assert not terminated.any()
    for group in env.group_map:
        info = td["next", group, "info"]
        assert info["parent_velocities"].shape[-2:] == (2, 2)
        masks = info["parent_mask"].reshape(steps, -1, 2)[0]  # the diamond: follower_1 has one parent
        agents = [a for a in env.possible_agents if a.startswith(group)] if group == "follower" else [group]
        expected = {"follower_1": [1, 0], "follower_2": [1, 1], "follower_3": [1, 1]}
        assert masks.tolist() == [expected[a] for a in agents]
        # time restarts after each truncation: the env was reset
        times = info["time"].reshape(steps, -1)[:, 0]
        assert times[MAX_CYCLES].item() == pytest.approx(0.05)
        assert torch.isfinite(td["next", group, "reward"]).all()


@pytest.mark.parametrize("grouping", sorted(GROUPINGS))
def test_seeding_replays_and_different_seeds_differ(grouping):
    def observations(seed: int):
        env = _wrapped(grouping)
        env.set_seed(seed)
        torch.manual_seed(seed)  # the rollout's random actions come from torch's generator
        td = env.rollout(2 * MAX_CYCLES, break_when_any_done=False)
        return torch.cat([td["next", g, "observation"].flatten() for g in env.group_map])

    assert torch.equal(observations(3), observations(3))
    assert not torch.equal(observations(3), observations(4))


def test_serial_env_of_wrapped_envs_runs():
    from torchrl.envs import SerialEnv

    env = SerialEnv(2, lambda: _wrapped("default"))
    env.set_seed(0)
    torch.manual_seed(0)
    td = env.rollout(MAX_CYCLES + 1, break_when_any_done=False)
    assert td.batch_size == torch.Size([2, MAX_CYCLES + 1])
    obs = td["next", "follower", "observation"]
    assert not torch.equal(obs[0], obs[1])  # the two envs got different seeds
    env.close()
