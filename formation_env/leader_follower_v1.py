"""``leader_follower_v1``: the env of :mod:`formation_env.leader_follower_v0` in which every
follower keeps its slot in the leader's frame (``shape="leader"``) and whose observation
carries, by default, the relayed leader frame and the :data:`K_DEFAULT` nearest other robots
(the blocks of :mod:`formation_env.observation`).

The env is v0's class, not a copy: every keyword of v0 is accepted and means the same; only
the defaults of ``shape`` (``"leader"`` here, ``"parent"`` in v0) and ``neighbours``
(``K_DEFAULT`` here, 0 in v0) differ, and the metadata's name. An observation of
``16 + 4 + 3 K`` entries, ``float32``: v0's 16 (the parent slots and the last action), the
relayed leader frame (4: the follower's estimate of its slot ``g_k − p`` and of the leader's
relative heading), then the neighbours. In ``shape="leader"`` a follower's goal is its slot
``g_k = c0 + R(θ0) p_k``, so ``local_error`` (and the reward, and ``chart_error``) are measured
against that slot: local and global errors coincide by definition. The navigation-function and
Desai baselines read their chart goals from the block. v0 keeps the 16-entry layout and the
parents' goals of the shipped policy and old results (the PettingZoo convention: a changed
default observation is a new version).

Usage::

    from formation_env import leader_follower_v1
    env = leader_follower_v1.parallel_env(formation="wedge", neighbours=3)

Units: metres, seconds, radians.
"""

from __future__ import annotations

from typing import Any

from pettingzoo import AECEnv
from pettingzoo.utils.conversions import parallel_to_aec

from formation_env import leader_follower_v0
from formation_env.leader_follower_v0 import CheckedActions, LeaderFollowerEnv
from formation_env.vector_env import LeaderFollowerVectorEnv

#: neighbour slots of the default observation
K_DEFAULT = 3
#: the default shape mode: every follower's goal is its slot in the leader's frame
SHAPE_DEFAULT = "leader"


class LeaderFollowerV1Env(LeaderFollowerEnv):
    """:class:`~formation_env.leader_follower_v0.LeaderFollowerEnv` with ``neighbours``
    defaulting to :data:`K_DEFAULT` and ``shape`` to :data:`SHAPE_DEFAULT` (any keyword of v0
    otherwise)."""

    metadata = {**LeaderFollowerEnv.metadata, "name": "leader_follower_v1"}

    def __init__(
        self, *args: Any, neighbours: int = K_DEFAULT, shape: str = SHAPE_DEFAULT, **kwargs: Any
    ) -> None:
        super().__init__(*args, neighbours=neighbours, shape=shape, **kwargs)


def parallel_env(**kwargs: Any) -> LeaderFollowerV1Env:
    """The parallel env; keyword arguments as in :mod:`formation_env.leader_follower_v0`."""
    return LeaderFollowerV1Env(**kwargs)


def raw_env(**kwargs: Any) -> AECEnv:
    """The AEC form of the env (``parallel_to_aec``, actions checked on arrival)."""
    return CheckedActions(parallel_to_aec(LeaderFollowerV1Env(**kwargs)))


env = raw_env


def vector_env(num_envs: int, **kwargs: Any) -> LeaderFollowerVectorEnv:
    """``num_envs`` v1 envs stepped at once (:func:`formation_env.leader_follower_v0.vector_env`,
    kinematic world only; ``neighbours`` defaults to :data:`K_DEFAULT`, ``shape`` to
    :data:`SHAPE_DEFAULT`)."""
    kwargs.setdefault("neighbours", K_DEFAULT)
    kwargs.setdefault("shape", SHAPE_DEFAULT)
    return leader_follower_v0.vector_env(num_envs, **kwargs)
