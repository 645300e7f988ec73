"""Constants of the navigation-function charts and the feasibility of a formation.

The barrier constants of ``docs/navigation-function.md`` §2, §3, §7 and §8, computed
from a follower's *desired offsets*: the vector from each parent's reference
point to the follower's desired output point, in the leader's frame (metres).
Those offsets are part of every observation, so a policy can rebuild these
constants from what it observes.

Clearances (§7): ``"paper"`` keeps the output point ``h`` from each parent's
reference point (the paper's ellipses; bodies may still touch), ``"safe"``
keeps ``2h + d`` from the leader's centre and ``2h + 2d`` from a follower's
output point, which guarantees that body discs of radius ``h`` never overlap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from formation_env.geometry import chart_goal_one_parent, chart_goal_two_parents

Clearance = Literal["paper", "safe"]
AInMode = Literal["paper", "uniform"]


@dataclass(frozen=True)
class OneParentGeometry:
    """Chart constants of a follower with one parent (eqs. (3), (5)); metres, radians."""

    l_des: float  #: desired distance to the parent's reference point, ``l10des``
    psi_des: float  #: desired bearing relative to the parent's heading, ``ψ10des``
    a: float  #: barrier ``a1``: V is infinite for ``l ≤ a``


@dataclass(frozen=True)
class TwoParentGeometry:
    """Chart constants of a follower with two parents a, b (eqs. (6)–(12)); metres, radians.

    Parent a plays the leader's role, parent b follower 1's (``docs/navigation-function.md`` §8).
    """

    l10des: float  #: desired distance between the parents' reference points
    l21des: float  #: desired distance from parent b
    l20des: float  #: desired distance from parent a
    psi21des: float  #: desired ``ψ21 = β21 − β10``
    l_outdes: float  #: ``l21des + l20des``
    a_out: float  #: outside barrier: V_out is infinite for ``l_out ≤ a_out``
    rc: float  #: offset of the inside ellipse's second focus from parent b
    l_indes: float  #: ``l21des + l10des / 2``
    a_in: float  #: inner barrier of the inside ring
    b: float  #: outer barrier of the inside ring


def clearances(h: float, d: float, parent_is_leader: bool, clearance: Clearance) -> float:
    """Distance (m) a follower's output point keeps from one parent's reference point."""
    if clearance == "paper":
        return h
    if clearance == "safe":
        return 2.0 * h + (d if parent_is_leader else 2.0 * d)
    raise ValueError(f"clearance must be 'paper' or 'safe', got {clearance!r}")


def one_parent_geometry(
    offset: tuple[float, float],
    h: float,
    d: float,
    parent_is_leader: bool = True,
    a1: float | None = None,
) -> OneParentGeometry:
    """Constants of §2 for the desired offset ``p_des − r_des`` (m, leader frame).

    ``a1`` defaults to ``2h + d`` for the leader as parent (its centre is the
    reference) and ``2h + 2d`` for a follower parent: the smallest barrier that
    keeps the body discs apart. Raises ``ValueError`` if ``0 < a1 < l_des`` fails.
    """
    l_des, psi_des = chart_goal_one_parent(offset)
    a = (2.0 * h + (d if parent_is_leader else 2.0 * d)) if a1 is None else float(a1)
    if not a > 0.0:
        raise ValueError(f"the barrier a1 must be positive, got {a:.6g} m")
    if not a < l_des:
        raise ValueError(
            f"one-parent chart infeasible: a1 = {a:.4f} m must be below the desired distance "
            f"l_des = {l_des:.4f} m (short by {a - l_des:.4f} m)"
        )
    return OneParentGeometry(l_des=l_des, psi_des=psi_des, a=a)


def two_parent_geometry(
    offset_a: tuple[float, float],
    offset_b: tuple[float, float],
    h: float,
    d: float,
    a_is_leader: bool = True,
    clearance: Clearance = "paper",
    a_in_mode: AInMode = "paper",
) -> TwoParentGeometry:
    """Constants of §3 from the desired offsets to parents a and b (m, leader frame).

    Raises ``ValueError`` naming the constraint that fails (outside function
    ``a_out < l_outdes``; inside function ``a_in < l_indes < b``) and by how much.
    """
    # parent b's reference point relative to parent a's, desired: r_b − r_a = (p − r_a) − (p − r_b)
    bax, bay = offset_a[0] - offset_b[0], offset_a[1] - offset_b[1]
    l10des = math.hypot(bax, bay)
    if l10des <= 0.0:
        raise ValueError("the two parents' desired reference points coincide")
    l21des, psi21des = chart_goal_two_parents(offset_a, offset_b)
    l20des = math.hypot(offset_a[0], offset_a[1])

    delta_a = clearances(h, d, a_is_leader, clearance)
    delta_b = clearances(h, d, False, clearance)
    l_outdes = l21des + l20des
    a_out = l10des + 2.0 * max(delta_a, delta_b)  # the ellipse's vertices lie (a_out − l10)/2 past each focus
    if not a_out < l_outdes:
        raise ValueError(
            f"outside function infeasible: a_out = {a_out:.4f} m must be below l_outdes = "
            f"{l_outdes:.4f} m (short by {a_out - l_outdes:.4f} m); the desired point lies too "
            "close to the segment between its parents"
        )

    rc = l21des - 0.5 * l10des
    l_indes = l21des + 0.5 * l10des  # exact identity, §3
    cx, cy = rc * math.cos(psi21des), rc * math.sin(psi21des)  # c − r_b in the frame of β10
    # l_in at the point delta_b from r_b toward r_a, and at the point delta_a from r_a toward r_b
    if a_in_mode == "paper":
        a_in = delta_b + math.hypot(cx + delta_b, cy)
    elif a_in_mode == "uniform":
        a_in = rc + 2.0 * h
    else:
        raise ValueError(f"a_in_mode must be 'paper' or 'uniform', got {a_in_mode!r}")
    b = (l10des - delta_a) + math.hypot(cx + l10des - delta_a, cy)
    if not a_in < l_indes:
        raise ValueError(
            f"inside function infeasible: a_in = {a_in:.4f} m must be below l_indes = "
            f"{l_indes:.4f} m (short by {a_in - l_indes:.4f} m); the formation is too small "
            f"for the clearance {delta_b:.4f} m"
        )
    if not l_indes < b:
        raise ValueError(
            f"inside function infeasible: l_indes = {l_indes:.4f} m must be below b = "
            f"{b:.4f} m (short by {l_indes - b:.4f} m); the formation is too small "
            f"for the clearance {delta_a:.4f} m"
        )
    return TwoParentGeometry(
        l10des=l10des,
        l21des=l21des,
        l20des=l20des,
        psi21des=psi21des,
        l_outdes=l_outdes,
        a_out=a_out,
        rc=rc,
        l_indes=l_indes,
        a_in=a_in,
        b=b,
    )
