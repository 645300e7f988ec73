"""The scenario library: named starts and settings that benchmarks and comparisons run.

A :class:`Scenario` is a name, a description and a
:class:`~formation_env.recipe.Recipe` (a formation, a leader program, a start and
a length); ``scenario.make_env(**overrides)`` builds the ``leader_follower_v0``
parallel env for it. Units: metres, seconds, radians.

=================== ==========================================================================
name                what it probes
=================== ==========================================================================
``paper_outside``   the paper's Fig. 12 start (follower 2 outside first), leader on a circle
``paper_inside``    the paper's Fig. 13 start (follower 2 through the gap), leader on a circle
``mirror``          follower 2 at the mirror image of its goal across the line through its
                    two references: both distances are right, the formation is not
``near_line``       follower 2 8 mm from the line through its two references, beyond
                    follower 1: the l–l law is nearly singular there
``column_on_line``  a column whose last robot has parents (leader, follower 1): its goal lies
                    on the line through them, so the l–l law is singular at the goal itself
=================== ==========================================================================

In the last three the leader drives straight at 0.1 m/s, so feed-forward of its
motion matters.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from formation_env.formation import FollowerSpec, FormationSpec
from formation_env.geometry import centre_from_output_point
from formation_env.recipe import Recipe
from formation_env.robot import RobotParams

Pose = tuple[float, float, float]


def _start(follower_2: Callable[[FormationSpec], tuple[float, float]], theta2: float = 0.0):
    """An ``init`` callable: leader at the origin heading +x, follower 1 at its goal, follower 2's
    output point where ``follower_2(formation)`` says."""

    def init(rng: np.random.Generator, formation: FormationSpec, robot: RobotParams) -> list[Pose]:
        p1 = formation.followers[0].desired
        c1 = centre_from_output_point(*p1, 0.0, robot.d)
        c2 = centre_from_output_point(*follower_2(formation), theta2, robot.d)
        return [(0.0, 0.0, 0.0), (c1[0], c1[1], 0.0), (c2[0], c2[1], theta2)]

    return init


def mirror_point(formation: FormationSpec) -> tuple[float, float]:
    """Follower 2's goal reflected across the line through the leader's centre and follower 1's goal."""
    (p1x, p1y), (p2x, p2y) = formation.followers[0].desired, formation.followers[1].desired
    n = math.hypot(p1x, p1y)
    ux, uy = p1x / n, p1y / n
    along = p2x * ux + p2y * uy
    return 2.0 * along * ux - p2x, 2.0 * along * uy - p2y


def near_line_point(formation: FormationSpec, beyond: float = 0.4, off: float = 0.008) -> tuple[float, float]:
    """A point ``beyond`` m past follower 1's goal on the line from the leader through it, ``off`` m
    to the side of follower 2's goal."""
    (p1x, p1y), (p2x, p2y) = formation.followers[0].desired, formation.followers[1].desired
    n = math.hypot(p1x, p1y)
    ux, uy = p1x / n, p1y / n
    nx, ny = -uy, ux
    if nx * p2x + ny * p2y < 0:
        nx, ny = -nx, -ny
    return p1x + beyond * ux + off * nx, p1y + beyond * uy + off * ny


#: a column whose last robot has parents (leader, follower 1): its goal is on their line
COLUMN_ON_LINE = FormationSpec(
    (FollowerSpec((0,), (-0.5, 0.0)), FollowerSpec((0, 1), (-1.0, 0.0))), name="column_on_line"
)


@dataclass(frozen=True)
class Scenario:
    """A named experiment setting (see the module docstring): its env is ``recipe``."""

    name: str
    description: str
    recipe: Recipe

    @property
    def formation(self) -> str | FormationSpec:
        return self.recipe.formation

    @property
    def leader(self) -> Any:
        return self.recipe.leader

    @property
    def init(self) -> Any:
        """The start: a name of :data:`formation_env.starts.INITS` or an ``init`` callable."""
        return self.recipe.init

    @property
    def max_cycles(self) -> int:
        return self.recipe.max_cycles

    def make_env(self, **overrides: Any):
        """The ``leader_follower_v0`` parallel env of this scenario; keywords override its settings."""
        return self.recipe.make_env(**overrides)


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("paper_outside", "the paper's Fig. 12 start, leader on a circle",
                 Recipe(leader="circle", init="paper_outside")),
        Scenario("paper_inside", "the paper's Fig. 13 start, leader on a circle",
                 Recipe(leader="circle", init="paper_inside")),
        Scenario("mirror", "follower 2 at the mirror image of its goal",
                 Recipe(leader="straight", init=_start(mirror_point))),
        Scenario("near_line", "follower 2 8 mm from the line through its references",
                 Recipe(leader="straight", init=_start(near_line_point))),
        Scenario(
            "column_on_line",
            "a column whose last robot's goal lies on the line through its two parents",
            Recipe(formation=COLUMN_ON_LINE, leader="straight",
                   init=_start(lambda f: (f.followers[1].desired[0], f.followers[1].desired[1] + 0.1))),
        ),
    )
}

#: the scenarios where the navigation function and the conventional laws differ (``docs/navigation-function.md`` §9)
SINGULAR_SCENARIOS: tuple[str, ...] = ("mirror", "near_line", "column_on_line")


def scenario(name: str) -> Scenario:
    """A scenario by name; ``ValueError`` listing the names otherwise."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}")
    return SCENARIOS[name]
