"""Checks every policy applies to what it is given, so that bad input is a ``ValueError`` naming
the follower, never an ``IndexError``, a ``KeyError`` or a NaN command.

A policy serves the followers it was built for, and the privileged ``infos`` can lack a
follower: these functions say so. An observation that contradicts the formation (a mask entry
of 0 where the follower has a parent) is refused by the decoder,
:func:`baselines.observations.observed_parents`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from formation_env.observation import MAX_PARENTS
from formation_env.validation import number


def check_agents(known: Sequence[str], observations: Mapping[str, Any], policy: str = "the policy") -> None:
    """``ValueError`` naming every agent of ``observations`` that is not among ``known`` (the
    followers ``policy`` was built for), and the ones allowed; ``ValueError`` too if
    ``observations`` is not a dict."""
    if not isinstance(observations, Mapping):
        raise ValueError(
            f"{policy} takes a dict {{agent: observation}}, got {type(observations).__name__}"
        )
    unknown = sorted(str(a) for a in observations if a not in known)
    if unknown:
        raise ValueError(f"{policy} serves the followers {list(known)}; got observations for {unknown}")


def parent_velocities(agent: str, infos: Any, n_parents: int) -> tuple[tuple[float, float], ...]:
    """``infos[agent]["parent_velocities"]``: one finite ``(v m/s, ω rad/s)`` per parent, or
    ``ValueError`` naming ``agent`` and what is missing or wrong.

    The env pads the entry to two rows for every follower (a one-parent follower's second row
    is zero, and ``parent_mask`` says so); a user's infos may also give one row per parent."""
    if not isinstance(infos, Mapping):
        raise ValueError(f"infos must be the env's dict of per-follower infos, got {type(infos).__name__}")
    if agent not in infos:
        raise ValueError(f"infos has no entry for {agent} (it has {sorted(map(str, infos))}): privileged "
                         "feed-forward reads its parents' velocities there")
    info = infos[agent]
    if not isinstance(info, Mapping) or "parent_velocities" not in info:
        raise ValueError(f"infos[{agent!r}] has no 'parent_velocities' (privileged feed-forward needs them)")
    raw = info["parent_velocities"]
    pairs = list(raw) if isinstance(raw, Iterable) and not isinstance(raw, (str, bytes)) else None
    if pairs is None or len(pairs) not in (n_parents, MAX_PARENTS):
        raise ValueError(
            f"infos[{agent!r}]['parent_velocities'] must hold {n_parents} (v, ω) pair(s), one per parent "
            f"(or {MAX_PARENTS}, padded with zero rows), got {raw!r}"
        )
    out = []
    for i, pair in enumerate(pairs):
        arr = np.asarray(pair, dtype=object) if not isinstance(pair, np.ndarray) else pair
        if arr.shape != (2,):
            raise ValueError(f"infos[{agent!r}]['parent_velocities'][{i}] must be (v m/s, ω rad/s), got {pair!r}")
        name = f"infos[{agent!r}]['parent_velocities'][{i}]"
        out.append((number(f"{name} v (m/s)", arr[0]), number(f"{name} ω (rad/s)", arr[1])))
    return tuple(out[:n_parents])
