"""Policies that act on ``leader_follower_v0`` observations: ``policy(obs) -> actions``.

Every policy is built from an env with ``Policy.for_env(env)`` and may keep
state per follower; ``reset(seed)`` starts a new episode.
"""

from __future__ import annotations

from typing import Any

from baselines.nf_policy import NavigationFunctionPolicy
from baselines.simple import RandomPolicy, ZeroPolicy

#: policies by the name the command line uses
POLICIES: dict[str, type] = {"nf": NavigationFunctionPolicy, "zero": ZeroPolicy, "random": RandomPolicy}


def make_policy(name: str, env: Any, seed: int | None = None) -> Any:
    """A policy by name for ``env``; raises ``ValueError`` for an unknown name."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose from {sorted(POLICIES)}")
    cls = POLICIES[name]
    return cls.for_env(env, seed=seed) if cls is RandomPolicy else cls.for_env(env)


__all__ = ["POLICIES", "NavigationFunctionPolicy", "RandomPolicy", "ZeroPolicy", "make_policy"]
