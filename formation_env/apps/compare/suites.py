"""The comparison's suites: formations × leader configurations × starts × seeds, each cell a recipe.

A suite's first formation (its *main* one, the paper's ``triangle`` by default) runs the full
grid of leader programs × starts × seeds; the others run the suite's ``other`` :class:`Grid`
(fewer leader programs, starts and seeds) to keep the wall time of a comparison that covers
every preset of :data:`~formation_env.formation.PRESETS` reasonable.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace

from formation_env.apps.jobs import LEADERS
from formation_env.apps.jobs import recipe as job_recipe
from formation_env.formation import PRESETS
from formation_env.recipe import Recipe

STARTS: tuple[str, ...] = ("formation", "paper_outside", "paper_inside", "random")
DEFAULT_POLICIES: tuple[str, ...] = ("nf", "ll", "ll+ff", "learned", "zero", "random")
DEFAULT_OUT = "compare_results"


def default_workers() -> int:
    """The default number of worker processes: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


DEFAULT_WORKERS = default_workers()
#: the files a comparison writes into its folder (globs): cleared before a rerun writes there
OWNED_FILES: tuple[str, ...] = (
    "compare_table.md", "compare_episodes.csv", "compare_policies.csv", "compare_policy_leader.csv",
    "compare_policy_formation.csv",
    "compare_results.json", "gamma_hat.png", "errors_*.png", "trajectories_*.png",
)


@dataclass(frozen=True)
class Grid:
    """Leader programs × starts × seeds of the formations other than a suite's main one."""

    leaders: tuple[str, ...]
    starts: tuple[str, ...]
    seeds: int


@dataclass(frozen=True)
class Suite:
    """Formations (preset names of :data:`~formation_env.formation.PRESETS`) × leader programs ×
    starts × seeds, episodes of ``max_cycles`` steps (0.05 s each).

    ``formations[0]`` (the main formation) runs ``leaders × starts × seeds``; every other formation
    runs ``other`` (the same full grid if ``other`` is ``None``)."""

    name: str
    leaders: tuple[str, ...]
    starts: tuple[str, ...]
    seeds: int
    max_cycles: int
    #: (leader, start) pairs of the main formation whose paths are plotted
    representative: tuple[tuple[str, str], ...]
    formations: tuple[str, ...] = ("triangle",)
    other: Grid | None = None

    def __post_init__(self) -> None:
        if not self.formations:
            raise ValueError(f"suite {self.name!r}: give at least one formation; known: {PRESETS.names()}")
        for name in self.formations:
            if name not in PRESETS:
                raise ValueError(f"suite {self.name!r}: unknown formation {name!r}; known: {PRESETS.names()}")
        if len(set(self.formations)) != len(self.formations):
            raise ValueError(f"suite {self.name!r}: formations {list(self.formations)} repeat a name")

    @property
    def main(self) -> str:
        """The formation that runs the full grid (the first)."""
        return self.formations[0]

    def grid(self, formation: str, seeds: int | None = None) -> Grid:
        """The leader programs, starts and seeds of ``formation`` (``seeds`` overrides the suite's;
        for a formation on the smaller grid it caps that grid's seeds)."""
        if formation not in self.formations:
            raise ValueError(f"suite {self.name!r} has no formation {formation!r}; its formations: "
                             f"{list(self.formations)}")
        if formation == self.main or self.other is None:
            return Grid(self.leaders, self.starts, self.seeds if seeds is None else seeds)
        n = self.other.seeds if seeds is None else min(seeds, self.other.seeds)
        return Grid(self.other.leaders, self.other.starts, n)

    def select(self, formations: Sequence[str]) -> Suite:
        """This suite on ``formations`` only (in the suite's order; each keeps its grid).
        ``ValueError`` naming an unknown or absent formation."""
        wanted = list(formations)
        for name in wanted:
            if name not in PRESETS:
                raise ValueError(f"unknown formation {name!r}; known: {PRESETS.names()}")
            if name not in self.formations:
                raise ValueError(f"suite {self.name!r} has no formation {name!r}; its formations: "
                                 f"{list(self.formations)}")
        if not wanted:
            raise ValueError(f"give at least one formation; suite {self.name!r} has {list(self.formations)}")
        chosen = tuple(f for f in self.formations if f in wanted)
        if chosen[0] == self.main:
            return replace(self, formations=chosen)
        # the main formation is not chosen: every chosen formation keeps the smaller grid
        grid = self.other or Grid(self.leaders, self.starts, self.seeds)
        return replace(self, leaders=grid.leaders, starts=grid.starts, seeds=grid.seeds, formations=chosen,
                       other=grid, representative=())

    def cells(self, dynamics: str = "pymunk", max_cycles: int | None = None,
              formation: str | None = None) -> dict[tuple[str, str], Recipe]:
        """The cells of one formation (default the main one): one
        :class:`~formation_env.recipe.Recipe` per (leader, start), in the order the jobs run;
        ``max_cycles`` defaults to the suite's."""
        name = self.main if formation is None else formation
        grid = self.grid(name)
        steps = self.max_cycles if max_cycles is None else max_cycles
        return {(lead, start): job_recipe(lead, start, steps, dynamics, name)
                for lead in grid.leaders for start in grid.starts}

    def all_cells(self, dynamics: str = "pymunk",
                  max_cycles: int | None = None) -> dict[tuple[str, str, str], Recipe]:
        """Every cell of every formation, keyed (formation, leader, start), in the order the jobs run."""
        return {(name, lead, start): cell for name in self.formations
                for (lead, start), cell in self.cells(dynamics, max_cycles, name).items()}


#: the smaller grid of the default suite's other presets: the leader standing (shape from random
#: starts), the paper's circle and the random leader, from the formation and a random start
OTHER_GRID = Grid(("stop", "circle_0.1", "random"), ("formation", "random"), 1)

SUITES: dict[str, Suite] = {
    "default": Suite("default", tuple(LEADERS), STARTS, 2, 1200,
                     (("circle_0.1", "paper_outside"), ("figure8", "random")),
                     tuple(PRESETS.names()), OTHER_GRID),
    "quick": Suite("quick", ("stop", "circle_0.1"), ("formation", "paper_outside"), 1, 240,
                   (("circle_0.1", "paper_outside"),)),
}
