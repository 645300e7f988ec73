"""The one shape of every policy on ``leader_follower_v0`` observations.

A policy is built from an env, may keep state per follower, and answers every observed
follower with its command ``(v m/s, ω rad/s)``::

    policy = SomePolicy.for_env(env, **options)   # a classmethod: reads env.unwrapped.spec
    policy.reset(seed=0)                          # with every env.reset
    actions = policy(obs, infos)                  # {agent: float32 array (v, ω)}

:class:`Policy` states this as a ``typing.Protocol``; it is runtime-checkable, so
``isinstance(p, Policy)`` tells whether ``p`` has every member (not their signatures).
``label`` names the policy in tables (and says when it reads privileged data); ``diagnostics``
holds, per follower, what the policy did at its last call (empty for policies with nothing to
report). Only baselines with privileged feed-forward read ``infos``.

The policies are registered by name in :data:`baselines.POLICIES`, each as a factory
``f(env, seed=None, **options) -> Policy``.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    """What every policy is (see the module docstring)."""

    #: a name for tables and plots ("+ privileged feed-forward" where it reads infos)
    label: str
    #: per follower, what the policy did at its last call (empty if it reports nothing)
    diagnostics: Mapping[str, Any]

    @classmethod
    def for_env(cls, env: Any, **options: Any) -> Policy:
        """The policy for ``env`` (a ``leader_follower_v0`` env, any wrapper), with its options."""
        ...

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (call with the env's reset); ``seed`` reseeds a random policy."""
        ...

    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """``(v, ω)`` (m/s, rad/s, float32) of every follower in ``observations``; ``ValueError``
        naming the follower for an unknown agent or an observation it cannot act on."""
        ...


#: the shape of a registry entry: ``factory(env, seed=None, **options) -> Policy``
PolicyFactory = Callable[..., Policy]


def factory(cls: type, **fixed: Any) -> PolicyFactory:
    """The registry entry of a policy class: ``cls.for_env(env, **fixed, **options)``, the
    ``seed`` passed on only to a class whose ``for_env`` takes one (a random policy).

    An option ``for_env`` does not take is a ``TypeError`` naming the class and the options it
    takes (a ``for_env`` with ``**options`` checks its own)."""
    parameters = inspect.signature(cls.for_env).parameters
    takes_seed = "seed" in parameters
    open_ended = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    named = [n for n, p in parameters.items() if p.kind is not inspect.Parameter.VAR_KEYWORD][1:]  # after env
    allowed = [n for n in named if n not in fixed and n != "seed"]

    def make(env: Any, seed: int | None = None, **options: Any) -> Policy:
        unknown = sorted(set(options) - set(allowed))
        if unknown and not open_ended:
            raise TypeError(f"{cls.__name__}.for_env takes the options {allowed}, got {unknown}")
        if takes_seed:
            options["seed"] = seed
        return cls.for_env(env, **fixed, **options)

    make.__name__ = f"make_{cls.__name__}"
    make.__doc__ = f"``{cls.__name__}.for_env(env{''.join(f', {k}={v!r}' for k, v in fixed.items())}, **options)``"
    return make

