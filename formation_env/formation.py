"""Formation specifications: the leader–follower hierarchy and the desired shape.

A formation has a leader (index 0, the unique root) and ``n`` followers
(indices ``1..n``, agents ``follower_1 .. follower_n``). Every follower names
one or two parents of higher rank (a smaller index) and its desired output
point in the leader's body frame (metres; ``x`` forward, ``y`` to the left).
The leader is referenced by its centre, followers by their output points
(``docs/navigation-function.md`` §1, §8).

Presets (side or spacing 0.5 m):

========== ======= ==================================================================
name       robots  shape
========== ======= ==================================================================
triangle   3       the paper's equilateral triangle; follower 2 has parents (0, 1)
line       3       abreast: one follower on each side of the leader, parent 0 each
column     3       single file: each robot follows the one ahead
wedge      5       a V: the triangle plus one robot behind each outer vertex
diamond    4       the triangle plus a tail with parents (1, 2)
========== ======= ==================================================================

They are the entries of :data:`PRESETS` (a registry of factories ``f(side) -> followers``);
``preset(name)`` and ``formation="name"`` read it, and one ``PRESETS.register`` line adds one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from formation_env.geometry import chart_goal_one_parent, chart_goal_two_parents, overlapping_pair
from formation_env.registry import Registry

if TYPE_CHECKING:
    from formation_env.robot import RobotParams

LEADER = 0

_S3 = math.sqrt(3.0) / 2.0  # cos 30°


@dataclass(frozen=True)
class FollowerSpec:
    """One follower: its parents (robot indices, 0 = leader) and desired output point (m)."""

    parents: tuple[int, ...]
    desired: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))
        object.__setattr__(self, "desired", (float(self.desired[0]), float(self.desired[1])))


@dataclass(frozen=True)
class FormationSpec:
    """A validated leader–follower formation.

    ``followers[k - 1]`` describes ``follower_k``. Construction checks the graph:
    1 or 2 distinct parents per follower, no cycles, every parent of higher rank
    (a smaller index), every follower reachable from the leader, distinct desired
    points. :meth:`check_robot` checks that bodies of a robot's size do not overlap in formation.
    """

    followers: tuple[FollowerSpec, ...]
    name: str = "custom"

    def __post_init__(self) -> None:
        followers = tuple(
            f if isinstance(f, FollowerSpec) else FollowerSpec(*f) for f in self.followers
        )
        object.__setattr__(self, "followers", followers)
        _validate_graph(followers)

    # --- structure ---------------------------------------------------------------
    @property
    def n_followers(self) -> int:
        return len(self.followers)

    @property
    def n_robots(self) -> int:
        return len(self.followers) + 1

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(f"follower_{k}" for k in range(1, self.n_robots))

    def parents(self, k: int) -> tuple[int, ...]:
        """Parents of robot ``k`` (``k ≥ 1``)."""
        return self.followers[k - 1].parents

    def desired_reference_point(self, k: int) -> tuple[float, float]:
        """Desired reference point of robot ``k`` in the leader frame (m): the leader's is its
        centre ``(0, 0)``, a follower's its desired output point."""
        return (0.0, 0.0) if k == LEADER else self.followers[k - 1].desired

    def desired_offsets(self, k: int) -> tuple[tuple[float, float], ...]:
        """For each parent of follower ``k``: ``p_k,des − r_parent,des`` (m, leader frame)."""
        px, py = self.followers[k - 1].desired
        out = []
        for j in self.parents(k):
            rx, ry = self.desired_reference_point(j)
            out.append((px - rx, py - ry))
        return tuple(out)

    # --- geometry ------------------------------------------------------------------
    def desired_centres(self, d: float) -> list[tuple[float, float]]:
        """Body centres of every robot (leader first) in formation, leader frame (m)."""
        return [(0.0, 0.0)] + [(f.desired[0] - d, f.desired[1]) for f in self.followers]

    def chart_goal(self, k: int) -> tuple[float, float]:
        """Desired chart of follower ``k`` (m, rad): ``(l_des, ψ_des)`` for one parent (eq. (3)),
        ``(l21des, ψ21des)`` for two (eq. (6)), from its desired offsets (docs §2–§3)."""
        offsets = self.desired_offsets(k)
        return chart_goal_one_parent(offsets[0]) if len(offsets) == 1 else chart_goal_two_parents(*offsets)

    def check_robot(self, robot: RobotParams) -> None:
        """Raise ``ValueError`` if robots of this size overlap in formation.

        Geometry only: whether a controller can serve the formation is that controller's
        business (the navigation-function baseline raises at construction)."""
        two_h = 2.0 * robot.body_radius
        pair = overlapping_pair(self.desired_centres(robot.d), two_h)
        if pair is not None:
            i, j, gap = pair
            raise ValueError(
                f"formation {self.name!r}: robots {i} and {j} overlap in formation "
                f"(centre distance {gap:.4f} m < 2h = {two_h:.4f} m)"
            )


class ParentTable(NamedTuple):
    """A formation's parents as arrays over followers ``k = 1..n`` (row ``k − 1``) and parent slots,
    for batched code. A follower with one parent repeats it in slot 2, masked out."""

    parents: np.ndarray  #: ``(n, 2)`` int: robot index of each slot's parent
    mask: np.ndarray  #: ``(n, 2)`` bool: the slot holds a parent
    offsets: np.ndarray  #: ``(n, 2, 2)`` desired offsets ``p_des − r_des`` (m, leader frame), zero if masked
    desired: np.ndarray  #: ``(n, 2)`` desired output points ``p_des`` (m, leader frame)
    chart_goals: np.ndarray  #: ``(n, 2)`` :meth:`FormationSpec.chart_goal` (m, rad)


@lru_cache(maxsize=64)
def parent_table(formation: FormationSpec) -> ParentTable:
    """The :class:`ParentTable` of ``formation`` (read-only arrays, cached per formation)."""
    m = formation.n_followers
    parents = np.zeros((m, 2), dtype=np.intp)
    mask = np.zeros((m, 2), dtype=bool)
    offsets = np.zeros((m, 2, 2))
    for k in range(1, m + 1):
        ks = formation.parents(k)
        parents[k - 1] = (ks[0], ks[-1])
        mask[k - 1, : len(ks)] = True
        offsets[k - 1, : len(ks)] = formation.desired_offsets(k)
    desired = np.array([f.desired for f in formation.followers], dtype=float)
    goals = np.array([formation.chart_goal(k) for k in range(1, m + 1)], dtype=float)
    table = ParentTable(parents, mask, offsets, desired, goals)
    for array in table:
        array.flags.writeable = False
    return table


def _validate_graph(followers: tuple[FollowerSpec, ...]) -> None:
    n_robots = len(followers) + 1
    if not followers:
        raise ValueError("a formation needs at least one follower")
    for k, f in enumerate(followers, start=1):
        if not 1 <= len(f.parents) <= 2:
            what = "no parent (a second root)" if not f.parents else f"{len(f.parents)} parents"
            raise ValueError(f"follower_{k} has {what}: every follower needs one or two parents")
        if len(set(f.parents)) != len(f.parents):
            raise ValueError(f"follower_{k} names the same parent twice: {f.parents}")
        for j in f.parents:
            if not 0 <= j < n_robots:
                raise ValueError(f"follower_{k}: parent {j} does not exist (robots are 0..{n_robots - 1})")
            if j == k:
                raise ValueError(f"follower_{k} names itself as parent")
        if not all(math.isfinite(c) for c in f.desired):
            raise ValueError(f"follower_{k}: desired point {f.desired} is not finite")
    cycle = _find_cycle(followers)
    if cycle:
        raise ValueError(
            "the formation graph has a cycle (no unique root): "
            + " → ".join(f"follower_{k}" for k in cycle)
        )
    for k, f in enumerate(followers, start=1):
        for j in f.parents:
            if j > k:
                raise ValueError(
                    f"follower_{k} names follower_{j} as parent, which has lower rank: "
                    "parents must come earlier in the list (the leader is 0)"
                )
    points = [(0.0, 0.0)] + [f.desired for f in followers]
    for i in range(n_robots):
        for j in range(i + 1, n_robots):
            if math.dist(points[i], points[j]) < 1e-9:
                who = "the leader" if i == 0 else f"follower_{i}"
                raise ValueError(f"follower_{j}'s desired point coincides with {who}'s")


def _find_cycle(followers: tuple[FollowerSpec, ...]) -> list[int]:
    """A cycle among followers (list of indices, first repeated at the end), or ``[]``."""
    state: dict[int, int] = {}  # 1 = on the stack, 2 = done

    def visit(k: int, stack: list[int]) -> list[int]:
        state[k] = 1
        stack.append(k)
        for j in followers[k - 1].parents:
            if j == LEADER:
                continue
            if state.get(j) == 1:
                return stack[stack.index(j):] + [j]
            if j not in state:
                found = visit(j, stack)
                if found:
                    return found
        stack.pop()
        state[k] = 2
        return []

    for k in range(1, len(followers) + 1):
        if k not in state:
            found = visit(k, [])
            if found:
                return found
    return []


def _triangle_points(side: float) -> tuple[tuple[float, float], tuple[float, float]]:
    return (-_S3 * side, 0.5 * side), (-_S3 * side, -0.5 * side)


#: builds the followers of a preset of side ``side`` (m), leader-frame offsets as in the module docstring
PresetFactory = Callable[[float], tuple[FollowerSpec, ...]]

#: the preset formations by name; ``preset(name)`` and ``formation="name"`` read it
PRESETS: Registry[PresetFactory] = Registry("formation preset")


@PRESETS.register("triangle", summary="two followers, the second keeps to the leader and the first")
def _triangle(side: float) -> tuple[FollowerSpec, ...]:
    p1, p2 = _triangle_points(side)
    return FollowerSpec((0,), p1), FollowerSpec((0, 1), p2)


@PRESETS.register("line", summary="two followers abreast of the leader")
def _line(side: float) -> tuple[FollowerSpec, ...]:
    return FollowerSpec((0,), (0.0, side)), FollowerSpec((0,), (0.0, -side))


@PRESETS.register("column", summary="two followers in single file behind the leader")
def _column(side: float) -> tuple[FollowerSpec, ...]:
    return FollowerSpec((0,), (-side, 0.0)), FollowerSpec((1,), (-2.0 * side, 0.0))


@PRESETS.register("wedge", summary="four followers in a V behind the leader")
def _wedge(side: float) -> tuple[FollowerSpec, ...]:
    p1, p2 = _triangle_points(side)
    return (
        FollowerSpec((0,), p1),
        FollowerSpec((0, 1), p2),
        FollowerSpec((1,), (2.0 * p1[0], 2.0 * p1[1])),
        FollowerSpec((2,), (2.0 * p2[0], 2.0 * p2[1])),
    )


@PRESETS.register("diamond", summary="three followers, a rhombus with the leader ahead")
def _diamond(side: float) -> tuple[FollowerSpec, ...]:
    p1, p2 = _triangle_points(side)
    return FollowerSpec((0,), p1), FollowerSpec((0, 1), p2), FollowerSpec((1, 2), (-2.0 * _S3 * side, 0.0))


def preset(name: str, side: float = 0.5) -> FormationSpec:
    """A preset formation of :data:`PRESETS` by name (see the module docstring); ``side`` in metres."""
    if not (isinstance(side, (int, float)) and math.isfinite(side) and side > 0):
        raise ValueError(f"side must be a positive length in metres, got {side!r}")
    if name not in PRESETS:
        raise ValueError(f"unknown formation {name!r}; presets are {PRESETS.names()} or a FormationSpec")
    return FormationSpec(tuple(PRESETS[name](side)), name=name)
