"""Policies that act on ``leader_follower_v0`` observations: ``policy(obs, infos=None) -> actions``.

Every policy has one shape, :class:`baselines.policy.Policy`: built from an env with the
classmethod ``for_env(env, **options)``, ``reset(seed)`` with every episode, then
``policy(obs, infos)``. Only baselines with privileged feed-forward read ``infos`` (and say so
in their ``label``). :data:`POLICIES` is the catalogue by name, which the command line and
every application read; :func:`make_policy` builds one from it.
"""

from __future__ import annotations

import inspect
import os
from pathlib import Path
from typing import Any

import numpy as np

from baselines.desai import SeparationBearingPolicy, SeparationSeparationPolicy
from baselines.learned import NumpyMLPPolicy
from baselines.nf_policy import NavigationFunctionPolicy
from baselines.policy import Policy, PolicyFactory, factory
from baselines.policy_file import RESIDUAL_FORMAT, PolicyFileError, file_format
from baselines.residual import ResidualPolicy
from baselines.safety_filter import SafetyFilter
from baselines.simple import RandomPolicy, ZeroPolicy
from formation_env.leader_follower_v1 import K_DEFAULT
from formation_env.registry import Registry

#: the learned policy the project ships (numpy weights; see baselines/trained/README.md)
SHIPPED_POLICY = Path(__file__).resolve().parent / "trained" / "ppo_triangle.npz"
#: the residual policy the project ships, if any (see baselines/trained/README.md)
SHIPPED_RESIDUAL = Path(__file__).resolve().parent / "trained" / "residual.npz"
#: the plain formation-general PPO policy the project ships for comparison (baselines/trained/README.md)
SHIPPED_PPO_GENERAL = Path(__file__).resolve().parent / "trained" / "ppo_general.npz"


def learned_file(path: str | os.PathLike[str]) -> Path:
    """``path`` as the path of an exported policy file; :class:`PolicyFileError` if there is none."""
    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"no learned policy at {path}")
    return path


def make_learned(env: Any, seed: int | None = None, *, allow_other_formation: bool = False) -> NumpyMLPPolicy:
    """The shipped learned policy (:data:`SHIPPED_POLICY`, read when called) for ``env``."""
    return NumpyMLPPolicy.for_env(env, learned_file(SHIPPED_POLICY), allow_other_formation=allow_other_formation)


def make_residual(env: Any, seed: int | None = None, path: str | os.PathLike[str] | None = None) -> ResidualPolicy:
    """The residual policy (NF plus a gated learned correction, :mod:`baselines.residual`) of the
    file at ``path`` (default :data:`SHIPPED_RESIDUAL`) for ``env``."""
    return ResidualPolicy.for_env(env, learned_file(SHIPPED_RESIDUAL if path is None else path))


#: policies by the name the command line uses, each a factory ``f(env, seed=None, **options)``;
#: "+ff" marks privileged feed-forward, "+ff_est" one estimated from the observations. Register
#: your own with one line (README, "Extending").
POLICIES: Registry[PolicyFactory] = Registry("policy")
POLICIES.register("nf", factory(NavigationFunctionPolicy), summary="navigation functions (the paper's law)")
POLICIES.register("ll", factory(SeparationSeparationPolicy), summary="separation-separation (l-l), no feed-forward")
POLICIES.register("ll+ff", factory(SeparationSeparationPolicy, feedforward="privileged"),
                  summary="l-l with privileged feed-forward of the parents' velocities")
POLICIES.register("lpsi", factory(SeparationBearingPolicy), summary="separation-bearing (l-psi), no feed-forward")
POLICIES.register("lpsi+ff", factory(SeparationBearingPolicy, feedforward="privileged"),
                  summary="l-psi with privileged feed-forward of the parents' velocities")
POLICIES.register("zero", factory(ZeroPolicy), summary="standing still")
POLICIES.register("random", factory(RandomPolicy), summary="uniform random commands, seeded")
POLICIES.register("learned", make_learned, summary="the shipped learned policy (triangle)")
def make_ppo_general(env: Any, seed: int | None = None) -> NumpyMLPPolicy:
    """The shipped plain formation-general PPO policy (:data:`SHIPPED_PPO_GENERAL`, read when
    called) for ``env``: any formation (its file records ``"general"``)."""
    policy = NumpyMLPPolicy.for_env(env, learned_file(SHIPPED_PPO_GENERAL))
    policy.label = "ppo_general"
    return policy


POLICIES.register("ppo_general", make_ppo_general,
                  summary="plain PPO trained on every preset and random formations (for comparison)")
def make_nf_ff_est(env: Any, seed: int | None = None) -> ResidualPolicy:
    """The navigation function plus the feedforward of its goal's estimated velocity, gated and
    bounded as in the residual policy, with no learned term (:meth:`ResidualPolicy.feedforward_only`)."""
    return ResidualPolicy.feedforward_only(env)


POLICIES.register("nf+ff_est", make_nf_ff_est,
                  summary="navigation functions plus the goal's velocity estimated from the observations, fed forward")
POLICIES.register("residual", make_residual,
                  summary="navigation functions plus a learned correction that vanishes with the parents at rest")

#: the suffix of a filtered policy's name: ``"nf+filter"`` is ``nf`` inside :class:`SafetyFilter`
FILTER_SUFFIX = "+filter"


def make_learned_inner(env: Any, seed: int | None = None, *, allow_other_formation: bool = False) -> NumpyMLPPolicy:
    """The shipped learned policy for the followers of ``env``, fed by the safety filter with the
    leading ``obs_size`` entries of a longer observation (the v0 layout is the prefix of v1's):
    bound to the followers without the length check of :meth:`NumpyMLPPolicy.bind_env`, with its
    formation check. ``ValueError`` if ``env``'s observations are shorter than the policy's."""
    return _mlp_inner(env, SHIPPED_POLICY, allow_other_formation)


def make_ppo_general_inner(env: Any, seed: int | None = None) -> NumpyMLPPolicy:
    """The shipped plain formation-general PPO policy fed by the safety filter as
    :func:`make_learned_inner` feeds the learned one (any formation: its file records ``"general"``)."""
    policy = _mlp_inner(env, SHIPPED_PPO_GENERAL, False)
    policy.label = "ppo_general"
    return policy


def _mlp_inner(env: Any, path: Path, allow_other_formation: bool) -> NumpyMLPPolicy:
    policy = NumpyMLPPolicy.load(learned_file(path))
    size = int(np.prod(env.observation_space(env.possible_agents[0]).shape))
    if size < policy.obs_size:
        raise ValueError(f"the policy {policy.source} takes observations of {policy.obs_size} entries; "
                         f"this env's have {size}")
    policy.check_formation(env.unwrapped.spec.formation, allow_other_formation=allow_other_formation)
    return policy.bind(list(env.possible_agents))


def filtered(make_inner: PolicyFactory, inner_options: tuple[str, ...] = ()) -> PolicyFactory:
    """The registry entry of ``make_inner``'s policy inside a :class:`SafetyFilter`: options named
    in ``inner_options`` go to ``make_inner``, every other to the filter
    (:class:`baselines.safety_filter.FilterOptions`)."""

    def make(env: Any, seed: int | None = None, **options: Any) -> SafetyFilter:
        inner = {k: options.pop(k) for k in inner_options if k in options}
        return SafetyFilter.for_env(env, make_inner(env, seed=seed, **inner), **options)

    make.__name__ = f"filtered_{getattr(make_inner, '__name__', 'policy')}"
    return make


for _name in ("nf", "ll", "lpsi"):
    POLICIES.register(_name + FILTER_SUFFIX, filtered(POLICIES[_name]),
                      summary=f"{_name} inside the safety filter (needs neighbours in the observation)")
POLICIES.register("learned" + FILTER_SUFFIX, filtered(make_learned_inner, ("allow_other_formation",)),
                  summary="the shipped learned policy inside the safety filter (needs neighbours)")
POLICIES.register("ppo_general" + FILTER_SUFFIX, filtered(make_ppo_general_inner),
                  summary="the plain formation-general PPO policy inside the safety filter (needs neighbours)")
POLICIES.register("nf+ff_est" + FILTER_SUFFIX, filtered(make_nf_ff_est),
                  summary="nf+ff_est inside the safety filter (needs neighbours)")
POLICIES.register("residual" + FILTER_SUFFIX, filtered(make_residual, ("path",)),
                  summary="the residual policy inside the safety filter (needs neighbours)")


def policy_neighbours(name: str | os.PathLike[str]) -> int:
    """The neighbour slots the policy named ``name`` needs in its observation: the default K of
    ``leader_follower_v1`` for a filtered policy (``...+filter``), 0 otherwise."""
    return K_DEFAULT if str(name).endswith(FILTER_SUFFIX) else 0


def make_policy(name: str | os.PathLike[str], env: Any, seed: int | None = None, **options: Any) -> Policy:
    """The policy registered as ``name`` in :data:`POLICIES` for ``env`` (``seed`` seeds a random
    one; ``options`` go to its factory), or the policy of an exported ``.npz`` file at the path
    ``name``. ``ValueError`` for anything else: an unknown name lists the known ones;
    :class:`~baselines.policy_file.PolicyFileError` (a ``ValueError``) for a missing or bad policy
    file, and for a learned policy trained on another formation than ``env``'s unless
    ``allow_other_formation=True`` (:meth:`baselines.learned.NumpyMLPPolicy.check_formation`)."""
    if name in POLICIES:
        make = POLICIES[name]
        _check_options(f"policy {name!r}", make, options, skip=("env", "seed"))
        return make(env, seed=seed, **options)
    if isinstance(name, (str, os.PathLike)) and str(name).endswith(".npz"):
        if file_format(learned_file(name)) == RESIDUAL_FORMAT:
            _check_options(f"policy {str(name)!r}", ResidualPolicy.for_env, options, skip=("env", "path"))
            return ResidualPolicy.for_env(env, name, **options)
        _check_options(f"policy {str(name)!r}", NumpyMLPPolicy.for_env, options, skip=("env", "path"))
        return NumpyMLPPolicy.for_env(env, learned_file(name), **options)
    raise ValueError(f"unknown policy {name!r}; choose one of {list(POLICIES)} or a .npz path")


def _check_options(what: str, function: Any, options: dict[str, Any], skip: tuple[str, ...]) -> None:
    """``TypeError`` naming ``what`` and the options ``function`` takes, for one it does not
    (a function with ``**options`` checks its own)."""
    parameters = inspect.signature(function).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    allowed = [n for n in parameters if n not in skip]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise TypeError(f"{what} takes the options {allowed}, got {unknown}")


__all__ = [
    "POLICIES",
    "SHIPPED_POLICY",
    "SHIPPED_PPO_GENERAL",
    "NavigationFunctionPolicy",
    "NumpyMLPPolicy",
    "Policy",
    "PolicyFileError",
    "RandomPolicy",
    "ResidualPolicy",
    "SafetyFilter",
    "SeparationBearingPolicy",
    "SeparationSeparationPolicy",
    "ZeroPolicy",
    "filtered",
    "make_policy",
    "policy_neighbours",
]
