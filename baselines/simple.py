"""Reference points for any comparison: standing still and acting at random."""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.checks import check_agents


class ZeroPolicy:
    """Commands ``(v, ω) = (0, 0)`` for every follower."""

    label = "zero"

    def __init__(self, agents, action_space=None) -> None:
        self.agents = list(agents)
        self.diagnostics: dict[str, Any] = {}  #: nothing to report

    @classmethod
    def for_env(cls, env: Any) -> ZeroPolicy:
        """Standing still for ``env``'s followers (no options)."""
        return cls(env.possible_agents)

    def reset(self, seed: int | None = None) -> None:
        pass

    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """``(0, 0)`` for every observed follower (observations are not read); ``ValueError``
        naming an agent the policy was not built for."""
        check_agents(self.agents, observations, "the zero policy")
        return {agent: np.zeros(2, dtype=np.float32) for agent in observations}


class RandomPolicy:
    """Uniform random ``(v, ω)`` within the action space, from its own seeded generator."""

    label = "random"

    def __init__(self, agents, action_space, seed: int | None = None) -> None:
        self.agents = list(agents)
        self.diagnostics: dict[str, Any] = {}  #: nothing to report
        self.low = np.asarray(action_space.low, dtype=np.float32)
        self.high = np.asarray(action_space.high, dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    @classmethod
    def for_env(cls, env: Any, seed: int | None = None) -> RandomPolicy:
        """Uniform commands in ``env``'s action space from a generator seeded with ``seed``."""
        agent = env.possible_agents[0]
        return cls(env.possible_agents, env.action_space(agent), seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """Uniform ``(v m/s, ω rad/s)`` for every observed follower (observations are not read);
        ``ValueError`` naming an agent the policy was not built for."""
        check_agents(self.agents, observations, "the random policy")
        return {
            agent: self.rng.uniform(self.low, self.high).astype(np.float32) for agent in observations
        }
