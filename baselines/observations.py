"""The one decoder of ``leader_follower_v0`` observations into what a follower sees of its parents.

Every policy that reads observations (navigation functions, the conventional laws) and every
check of what a policy is given decode through here, so that an observation that is not 16
finite numbers, or whose mask entries contradict the formation, is the same ``ValueError``
naming the follower everywhere (never an ``IndexError`` or a NaN command).

The layout is :mod:`formation_env.observation`'s: per parent slot ``i`` (0, 1), at offset
``7 i``, the mask, the parent's reference point ``(x, y)`` (m, follower frame, origin at the
follower's output point), the cosine and sine of its heading relative to the follower's, and
the goal (the desired offset from that parent, m, leader frame); then the last command
``(v m/s, ω rad/s)``.

* :func:`observed_parents` — the parents only, checked against the formation's count (the fast
  path every policy call takes);
* :func:`decode_observation` — every field, as an :class:`Observation` record;
* :func:`parents_from_poses` — the same :class:`Parent` records from true poses (the check on the
  decoder, and what the real robots feed the law);
* :func:`observed_slot`, :func:`slot_from_poses` — the follower's slot in the leader's frame,
  ``g_k − p`` (m, follower frame), as the relayed leader frame of ``shape="leader"`` estimates it
  and as true poses give it;
* :func:`chart_goal`, :func:`chart_goal_point` — a slot as the chart goal of the follower's law
  and back: ``(l_des, ψ_des)`` for one parent, ``(l21des, ψ21des)`` for two (pure functions of
  the parents and the slot, for per-call goals); :func:`observed_chart_goal` both steps from one
  observation, :func:`chart_goals` the same on rows of observations at once (numpy).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from formation_env.formation import LEADER, FormationSpec
from formation_env.geometry import wrap_angle, wrap_angles
from formation_env.observation import (
    GOAL,
    HEADING,
    LAST_ACTION,
    LEADER_FRAME,
    LEADER_FRAME_SIZE,
    MASK,
    MAX_PARENTS,
    REF,
    SLOT_ESTIMATE,
    SLOT_SIZE,
    check_observation,
    layout_of_size,
)

#: a mask entry above this marks its slot as a parent (the env writes exactly 0 or 1)
MASK_THRESHOLD = 0.5
#: the first index of each parent slot
SLOTS = tuple(slot * SLOT_SIZE for slot in range(MAX_PARENTS))


class Parent(NamedTuple):
    """A parent as the follower sees it, in the follower's frame (origin at its output point):
    the parent's reference point ``(x, y)`` (m) and ``(cos, sin)`` of its heading minus the
    follower's. A tuple, so ``x, y, c, s = parent`` works."""

    x: float
    y: float
    cos: float
    sin: float


class Observation(NamedTuple):
    """One follower's observation, decoded: its parents (as many as marked), every slot's mask
    entry, the goals (desired offsets ``p_des − r_des`` from each parent, m, leader frame) and
    the command ``(v m/s, ω rad/s)`` it gave at the previous step."""

    parents: tuple[Parent, ...]
    masks: tuple[float, ...]
    goals: tuple[tuple[float, float], ...]
    last_action: tuple[float, float]


def _parent(values: Sequence[float], base: int) -> Parent:
    return Parent(values[base + REF], values[base + REF + 1], values[base + HEADING], values[base + HEADING + 1])


def _check_masks(agent: str, masks: Sequence[float], n_parents: int) -> None:
    """``ValueError`` naming ``agent`` unless slot ``i`` is marked exactly when ``i < n_parents``."""
    marked = [m > MASK_THRESHOLD for m in masks]
    expected = [slot < n_parents for slot in range(MAX_PARENTS)]
    if marked != expected:
        needed = " and ".join(
            f"mask_{slot + 1} {'>' if e else '≤'} {MASK_THRESHOLD}" for slot, e in enumerate(expected)
        )
        raise ValueError(
            f"observation of {agent} has mask entries {list(masks)} (indices {MASK} and {SLOT_SIZE + MASK}), "
            f"but {agent} has {n_parents} parent(s) in this formation, so it needs {needed}"
        )


def _check_count(agent: str, n_parents: Any) -> None:
    if type(n_parents) is not int or not 1 <= n_parents <= MAX_PARENTS:
        raise ValueError(f"{agent} must have 1 to {MAX_PARENTS} parents (an integer), got {n_parents!r}")


def observed_parents(agent: str, obs: Any, n_parents: int, shape: str | None = None) -> list[Parent]:
    """The ``n_parents`` parents follower ``agent`` sees in its observation ``obs``.

    ``ValueError`` naming ``agent`` unless ``obs`` is 16 finite numbers (plus 3 per neighbour slot, ignored here)
    (:func:`formation_env.observation.check_observation`) whose mask entries say what the
    formation says: slot ``i`` marked (mask > 0.5) exactly when ``i < n_parents``; with ``shape``,
    of that mode's layout (``"parent"``: ``16 + 3 K`` entries, ``"leader"``: ``20 + 3 K``).
    """
    values = check_observation(agent, obs, shape)
    _check_count(agent, n_parents)
    _check_masks(agent, [values[base + MASK] for base in SLOTS], n_parents)
    return [_parent(values, base) for base in SLOTS[:n_parents]]


def decode_observation(agent: str, obs: Any, n_parents: int | None = None) -> Observation:
    """Every field of follower ``agent``'s observation ``obs``.

    With ``n_parents`` (the formation's count), the masks are checked as in
    :func:`observed_parents`; without it, the parents are the marked slots, of which slot 1
    must be one (every follower has a parent) and slot 2 only with slot 1. ``ValueError``
    naming ``agent`` otherwise, or unless ``obs`` is 16 finite numbers (plus 3 per neighbour slot,
    ignored here)."""
    values = check_observation(agent, obs)
    masks = tuple(values[base + MASK] for base in SLOTS)
    if n_parents is None:
        n_parents = sum(m > MASK_THRESHOLD for m in masks)
        if n_parents == 0 or masks[0] <= MASK_THRESHOLD:
            raise ValueError(
                f"observation of {agent} has mask entries {list(masks)} (indices {MASK} and {SLOT_SIZE + MASK}): "
                f"mask_1 must be > {MASK_THRESHOLD} (every follower has a first parent)"
            )
    else:
        _check_count(agent, n_parents)
        _check_masks(agent, masks, n_parents)
    return Observation(
        parents=tuple(_parent(values, base) for base in SLOTS[:n_parents]),
        masks=masks,
        goals=tuple((values[base + GOAL], values[base + GOAL + 1]) for base in SLOTS[:n_parents]),
        last_action=(values[LAST_ACTION], values[LAST_ACTION + 1]),
    )


def parents_from_poses(
    poses: Sequence[tuple[float, float, float]], formation: FormationSpec, d: float, k: int
) -> list[Parent]:
    """The parents follower ``k`` sees, computed directly from every robot's true pose
    ``(x, y, θ)`` (leader first; m, rad) and the output-point distance ``d`` (m): what
    :func:`observed_parents` decodes from a noise-free observation.

    A reference point is the leader's centre or a follower's output point ``(x + d cos θ,
    y + d sin θ)``; it is rotated into follower ``k``'s frame by ``R(−θ_k)``."""

    def reference(j: int) -> tuple[float, float]:
        x, y, th = poses[j]
        return (x, y) if j == LEADER else (x + d * math.cos(th), y + d * math.sin(th))

    px, py = reference(k)
    th = poses[k][2]
    c, s = math.cos(th), math.sin(th)
    out = []
    for j in formation.parents(k):
        rx, ry = reference(j)
        dx, dy = rx - px, ry - py
        rel = poses[j][2] - th
        out.append(Parent(c * dx + s * dy, -s * dx + c * dy, math.cos(rel), math.sin(rel)))
    return out


class ChartGoal(NamedTuple):
    """A chart goal of the law: ``(l_des, ψ_des)`` of chart (3) for one parent (m, rad: distance
    from the parent's reference point, bearing from the parent's heading), ``(l21des, ψ21des)``
    of chart (6) for two (distance from parent b, bearing from the direction ``a → b``)."""

    l: float
    psi: float


def observed_slot(agent: str, obs: Any) -> tuple[float, float]:
    """The slot ``ĝ_k − p`` (m, follower frame) that follower ``agent``'s relayed leader frame
    estimates; ``ValueError`` naming the agent unless ``obs`` is a finite observation with the
    block (``shape="leader"``, ``20 + 3 K`` entries)."""
    values = check_observation(agent, obs)
    if layout_of_size(len(values)).leader_frame is None:
        raise ValueError(
            f"observation of {agent} has {len(values)} entries, no relayed leader frame: an env with "
            f"shape='leader' gives {LEADER_FRAME + LEADER_FRAME_SIZE} + 3 K"
        )
    base = LEADER_FRAME + SLOT_ESTIMATE
    return values[base], values[base + 1]


def slot_from_poses(
    poses: Sequence[tuple[float, float, float]], formation: FormationSpec, d: float, k: int
) -> tuple[float, float]:
    """Follower ``k``'s true slot ``g_k − p_k = R(θ_k)ᵀ (c0 + R(θ0) p_k,des − p_k)`` (m, its frame)
    from every robot's pose ``(x, y, θ)`` (leader first): what a host that sees every robot (the
    ceiling camera) computes centrally instead of the relay."""
    x0, y0, th0 = poses[0]
    gx, gy = formation.followers[k - 1].desired
    c0, s0 = math.cos(th0), math.sin(th0)
    x, y, th = poses[k]
    c, s = math.cos(th), math.sin(th)
    dx, dy = x0 + c0 * gx - s0 * gy - (x + d * c), y0 + s0 * gx + c0 * gy - (y + d * s)
    return c * dx + s * dy, c * dy - s * dx


def chart_goal(parents: Sequence[Parent], slot: tuple[float, float]) -> ChartGoal:
    """The chart goal that puts the follower's output point at ``slot`` (m, follower frame, as the
    parents): one parent ``r``, heading ``θ_r``: ``(|ĝ − r|, arg(ĝ − r) − θ_r)`` (eq. (3)); two
    parents ``a, b``: ``(|ĝ − r_b|, arg(ĝ − r_b) − arg(r_b − r_a))`` (eq. (6)); angles wrapped
    into ``(−π, π]``. The inverse of :func:`chart_goal_point`."""
    gx, gy = slot
    if len(parents) == 1:
        rx, ry, c, s = parents[0]
        return ChartGoal(math.hypot(gx - rx, gy - ry), wrap_angle(math.atan2(gy - ry, gx - rx) - math.atan2(s, c)))
    (ax, ay, _, _), (bx, by, _, _) = parents
    return ChartGoal(
        math.hypot(gx - bx, gy - by), wrap_angle(math.atan2(gy - by, gx - bx) - math.atan2(by - ay, bx - ax))
    )


def chart_goal_point(parents: Sequence[Parent], goal: ChartGoal) -> tuple[float, float]:
    """The point (m, follower frame) that the chart goal ``goal`` asks for, seen from ``parents``:
    ``r + l (cos, sin)(θ_r + ψ)`` for one parent, ``r_b + l (cos, sin)(arg(r_b − r_a) + ψ)`` for two."""
    if len(parents) == 1:
        rx, ry, c, s = parents[0]
        angle = math.atan2(s, c) + goal.psi
    else:
        (ax, ay, _, _), (rx, ry, _, _) = parents
        angle = math.atan2(ry - ay, rx - ax) + goal.psi
    return rx + goal.l * math.cos(angle), ry + goal.l * math.sin(angle)


def observed_chart_goal(agent: str, obs: Any, n_parents: int) -> ChartGoal:
    """Follower ``agent``'s chart goal read from its observation: :func:`chart_goal` of its observed
    parents and its relayed slot (``ValueError`` naming the agent as :func:`observed_parents` and
    :func:`observed_slot`)."""
    return chart_goal(observed_parents(agent, obs, n_parents, "leader"), observed_slot(agent, obs))


def chart_goals(observations: np.ndarray, two_parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`chart_goal` on rows of observations at once: ``observations[..., m]`` (``shape="leader"``
    layouts, already checked), ``two_parents[...]`` whether each row's follower has two parents;
    returns ``(l, ψ)`` arrays ``[...]`` (m, rad, ``ψ`` wrapped into ``(−π, π]``)."""
    obs = np.asarray(observations, dtype=np.float64)
    two = np.asarray(two_parents, dtype=bool)
    gx, gy = obs[..., LEADER_FRAME + SLOT_ESTIMATE], obs[..., LEADER_FRAME + SLOT_ESTIMATE + 1]
    ax, ay = obs[..., REF], obs[..., REF + 1]  # the first parent
    bx, by = obs[..., SLOT_SIZE + REF], obs[..., SLOT_SIZE + REF + 1]
    rx, ry = np.where(two, bx, ax), np.where(two, by, ay)  # the parent the goal is measured from
    base = np.where(two, np.arctan2(by - ay, bx - ax), np.arctan2(obs[..., HEADING + 1], obs[..., HEADING]))
    return np.hypot(gx - rx, gy - ry), wrap_angles(np.arctan2(gy - ry, gx - rx) - base)
