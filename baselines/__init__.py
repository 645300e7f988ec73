"""Policies that act on ``leader_follower_v0`` observations: ``policy(obs, infos=None) -> actions``.

Every policy is built from an env with ``Policy.for_env(env)`` and may keep
state per follower; ``reset(seed)`` starts a new episode. Only baselines with
privileged feed-forward read ``infos`` (and say so in their ``label``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from baselines.desai import SeparationBearingPolicy, SeparationSeparationPolicy
from baselines.learned import NumpyMLPPolicy
from baselines.nf_policy import NavigationFunctionPolicy
from baselines.policy_file import PolicyFileError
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


#: the learned policy the project ships (numpy weights; see baselines/trained/README.md)
SHIPPED_POLICY = Path(__file__).resolve().parent / "trained" / "ppo_triangle.npz"


def make_policy(name: str, env: Any, seed: int | None = None, *, allow_other_formation: bool = False) -> Any:
    """A policy for ``env`` by name (see :data:`POLICIES`), ``"learned"`` for the shipped learned
    policy, or the path of an exported ``.npz`` policy; ``ValueError`` for anything else
    (:class:`~baselines.policy_file.PolicyFileError`, a ``ValueError``, for a missing or bad
    policy file, and for a learned policy trained on another formation than ``env``'s unless
    ``allow_other_formation``: :meth:`baselines.learned.NumpyMLPPolicy.check_formation`)."""
    if name == "learned" or str(name).endswith(".npz"):
        path = SHIPPED_POLICY if name == "learned" else Path(name)
        if not path.is_file():
            raise PolicyFileError(f"no learned policy at {path}")

        return NumpyMLPPolicy.load(path).for_env(env, allow_other_formation=allow_other_formation)
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose from {sorted(POLICIES)}, 'learned' or a .npz path")
    cls = POLICIES[name]
    if cls is RandomPolicy:
        return cls.for_env(env, seed=seed)
    if name.endswith("+ff"):
        return cls.for_env(env, feedforward="privileged")
    return cls.for_env(env)


__all__ = [
    "POLICIES",
    "NavigationFunctionPolicy",
    "PolicyFileError",
    "RandomPolicy",
    "SeparationBearingPolicy",
    "SeparationSeparationPolicy",
    "ZeroPolicy",
    "make_policy",
]
