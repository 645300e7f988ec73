"""The policies of a comparison: ``--policy`` options, labels, loading."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import baselines
from baselines.learned import NumpyMLPPolicy, OtherFormationWarning
from formation_env.apps.compare.suites import (
    Suite,
)
from formation_env.apps.jobs import make_env
from formation_env.formation import preset

# --- policies --------------------------------------------------------------------------------------
_LABEL_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_+-.")


@dataclass(frozen=True)
class PolicyChoice:
    """One ``--policy`` argument: ``spec`` (a ``baselines.make_policy`` name, ``learned`` or a ``.npz``
    path) and the ``label`` given to it with ``LABEL=SPEC`` (``None``: chosen by :func:`resolve_policies`)."""

    spec: str
    label: str | None = None


def parse_policy(text: str) -> PolicyChoice:
    """``NAME_OR_PATH`` or ``LABEL=NAME_OR_PATH`` as a :class:`PolicyChoice`; ``ValueError`` for an empty
    label or spec. A ``=`` belongs to the label only if what precedes it is a plain label (letters,
    digits, ``_+-.``) and not itself a ``.npz`` path."""
    text = str(text)
    head, sep, tail = text.partition("=")
    if sep and head and set(head) <= _LABEL_CHARS and not head.endswith(".npz"):
        if not tail:
            raise ValueError(f"--policy {text!r}: nothing after '='; give LABEL=NAME_OR_PATH")
        return PolicyChoice(tail, head)
    if sep and not head:
        raise ValueError(f"--policy {text!r}: empty label before '='; give LABEL=NAME_OR_PATH")
    if not text:
        raise ValueError("--policy '': give a policy name, 'learned' or a .npz path")
    return PolicyChoice(text)


def policy_spec(spec: str) -> tuple[str | None, str | None]:
    """``(make_policy spec, warning)``: ``learned`` becomes the path of ``baselines.SHIPPED_POLICY``;
    ``(None, warning)`` if that file does not exist."""

    if spec != "learned":
        return spec, None
    path = Path(baselines.SHIPPED_POLICY)
    if not path.exists():
        return None, (f"warning: skipping policy 'learned': no shipped learned policy at {path} "
                      "(baselines.SHIPPED_POLICY)")
    return str(path), None


def load_policy(spec: str, env: Any, seed: int | None = 0, name: str | None = None) -> Any:
    """``baselines.make_policy(spec, env, seed)`` with every loading failure as a ``ValueError``
    naming the policy ``name`` (default ``spec``): unknown names, missing, unreadable or corrupt
    files, a missing extra. The one policy lookup of ``compare`` and ``demo``."""

    name = spec if name is None else name
    try:
        return baselines.make_policy(spec, env, seed=seed)
    except ValueError as err:
        raise ValueError(str(err) if name == spec else f"policy {name!r}: {err}") from None
    except (ImportError, OSError) as err:
        raise ValueError(f"policy {name!r} cannot be loaded: {err}") from None


def _default_labels(choices: Sequence[PolicyChoice]) -> list[str]:
    """Labels for the choices: the given one, else the name, else a ``.npz`` file's stem, or its
    folder's name (the run folder) where stems clash."""
    stems = [Path(c.spec).stem if c.spec.endswith(".npz") else None for c in choices]
    labels = []
    for choice, stem in zip(choices, stems):
        if choice.label is not None:
            labels.append(choice.label)
        elif stem is None:
            labels.append(choice.spec)
        elif stems.count(stem) > 1 and Path(choice.spec).parent.name:
            labels.append(Path(choice.spec).parent.name)
        else:
            labels.append(stem)
    return labels


def resolve_policies(
    names: Sequence[str | PolicyChoice], suite: Suite, dynamics: str
) -> tuple[list[tuple[str, str, bool]], dict[str, str]]:
    """``(label, make_policy spec, privileged)`` of every policy that can run, and a warning line for
    each policy skipped (by name). Each name is ``NAME_OR_PATH`` or ``LABEL=NAME_OR_PATH``; a ``.npz``
    file is labelled by its stem, or by its folder when stems clash. ``ValueError`` for an unknown
    policy, a policy file that cannot be loaded or two policies with one label. The formations each
    runs on: :func:`resolve_runs`."""
    resolved, skipped, _ = resolve_runs(names, suite, dynamics)
    return resolved, skipped


def _formation_refusal(policy: Any, formation: str) -> str | None:
    """Why ``policy`` must not run on the preset ``formation`` (a learned policy whose file records
    another training formation, :meth:`baselines.learned.NumpyMLPPolicy.check_formation`), or ``None``."""
    check = getattr(policy, "check_formation", None)
    if check is None:
        return None
    try:
        with warnings.catch_warnings():  # a file that records no formation cannot be checked: it runs
            warnings.simplefilter("ignore", OtherFormationWarning)
            check(preset(formation))
    except ValueError:
        trained = getattr(policy, "trained_formation", None)
        return f"trained on {trained.name!r}" if trained is not None else "trained on another formation"
    return None


def resolve_runs(
    names: Sequence[str | PolicyChoice], suite: Suite, dynamics: str
) -> tuple[list[tuple[str, str, bool]], dict[str, str], dict[str, dict[str, str]]]:
    """:func:`resolve_policies` and, per label, the formations of ``suite`` the policy does *not*
    run on, each with the reason (a learned policy runs only on the formation its file records it
    was trained on). ``ValueError`` for a policy that runs on none of the suite's formations."""
    choices = [n if isinstance(n, PolicyChoice) else parse_policy(n) for n in names]
    labels = _default_labels(choices)
    seen: dict[str, str] = {}
    for choice, label in zip(choices, labels):
        if label in seen:
            raise ValueError(f"two policies are labelled {label!r} ({seen[label]!r} and {choice.spec!r}); "
                             "name them with --policy LABEL=NAME_OR_PATH")
        seen[label] = choice.spec
    resolved: list[tuple[str, str, bool]] = []
    skipped: dict[str, str] = {}
    not_run: dict[str, dict[str, str]] = {}
    for choice, label in zip(choices, labels):
        spec, warning = policy_spec(choice.spec)
        if spec is None:
            skipped[label] = str(warning)
            continue
        privileged, refused = _runs_of(spec, label, suite, dynamics)
        resolved.append((label, spec, privileged))
        if refused:
            not_run[label] = refused
    if not resolved:
        raise ValueError("no policy left to compare" + (f" ({'; '.join(skipped.values())})" if skipped else ""))
    return resolved, skipped, not_run


def _runs_of(spec: str, label: str, suite: Suite, dynamics: str) -> tuple[bool, dict[str, str]]:
    """``(privileged, {formation: reason})`` of one policy: loaded on every formation of ``suite``
    it may run on; ``ValueError`` if it cannot be loaded or runs on none of them."""
    refused = _file_refusals(spec, suite)
    privileged: bool | None = None
    first_error: ValueError | None = None
    for formation in suite.formations:
        if formation in refused:
            continue
        grid = suite.grid(formation)
        env = make_env(grid.leaders[0], grid.starts[0], 1, dynamics, formation, baselines.policy_neighbours(spec))
        try:
            try:
                policy = load_policy(spec, env, seed=0, name=label)
            except ValueError as err:
                loose = _load_loosely(spec, env)
                reason = None if loose is None else _formation_refusal(loose, formation)
                if reason is None:
                    raise
                refused[formation] = reason
                first_error = first_error or err
                continue
            privileged = bool(getattr(policy, "privileged", False))
        finally:
            env.close()
    if privileged is None:
        why = first_error or "; ".join(f"{name}: {reason}" for name, reason in refused.items())
        raise ValueError(f"policy {label!r} runs on none of the formations {list(suite.formations)}: {why}")
    return privileged, refused


def _file_refusals(spec: str, suite: Suite) -> dict[str, str]:
    """For a ``.npz`` policy file: the formations of ``suite`` it was not trained on (by what the
    file records, read without an env, so a file trained on a formation of another size is told
    apart from a broken one); ``{}`` for other policies or a file that cannot be read (its loading
    error comes when it is loaded)."""
    if not spec.endswith(".npz"):
        return {}
    try:
        policy = NumpyMLPPolicy.load(spec)
    except (ValueError, OSError):
        return {}
    refused = {}
    for formation in suite.formations:
        reason = _formation_refusal(policy, formation)
        if reason is not None:
            refused[formation] = reason
    return refused


def _load_loosely(spec: str, env: Any) -> Any:
    """The policy of ``spec`` bound to ``env`` despite another training formation (to ask it which
    formation it was trained on), or ``None`` if it cannot be loaded that way either."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OtherFormationWarning)
            return baselines.make_policy(spec, env, seed=0, allow_other_formation=True)
    except (ValueError, TypeError, ImportError, OSError):
        return None
