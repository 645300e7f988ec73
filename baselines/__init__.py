"""Policies that act on ``leader_follower_v0`` observations: ``policy(obs, infos=None) -> actions``.

Every policy is built from an env with ``Policy.for_env(env)`` and may keep
state per follower; ``reset(seed)`` starts a new episode. Only baselines with
privileged feed-forward read ``infos`` (and say so in their ``label``).
"""

from __future__ import annotations

from typing import Any

from baselines.desai import SeparationBearingPolicy, SeparationSeparationPolicy
from baselines.nf_policy import NavigationFunctionPolicy
from baselines.simple import RandomPolicy, ZeroPolicy

#: policies by the name the command line uses; "+ff" marks privileged feed-forward
POLICIES: dict[str, type] = {
    "nf": NavigationFunctionPolicy,
    "ll": SeparationSeparationPolicy,
    "ll+ff": SeparationSeparationPolicy,
    "lpsi": SeparationBearingPolicy,
    "lpsi+ff": SeparationBearingPolicy,
    "zero": ZeroPolicy,
    "random": RandomPolicy,
}


def make_policy(name: str, env: Any, seed: int | None = None) -> Any:
    """A policy by name for ``env``; raises ``ValueError`` for an unknown name."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose from {sorted(POLICIES)}")
    cls = POLICIES[name]
    if cls is RandomPolicy:
        return cls.for_env(env, seed=seed)
    if name.endswith("+ff"):
        return cls.for_env(env, feedforward="privileged")
    return cls.for_env(env)


__all__ = [
    "POLICIES",
    "NavigationFunctionPolicy",
    "RandomPolicy",
    "SeparationBearingPolicy",
    "SeparationSeparationPolicy",
    "ZeroPolicy",
    "make_policy",
]
