"""The comparison's suites: leader configurations × starts × seeds, each cell a recipe."""

from __future__ import annotations

import os
from dataclasses import dataclass

from formation_env.apps.jobs import LEADERS
from formation_env.apps.jobs import recipe as job_recipe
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
    "compare_results.json", "gamma_hat.png", "errors_*.png", "trajectories_*.png",
)


@dataclass(frozen=True)
class Suite:
    """Leader programs × starts × seeds, episodes of ``max_cycles`` steps."""

    name: str
    leaders: tuple[str, ...]
    starts: tuple[str, ...]
    seeds: int
    max_cycles: int
    #: (leader, start) pairs whose paths are plotted
    representative: tuple[tuple[str, str], ...]

    def cells(self, dynamics: str = "pymunk", max_cycles: int | None = None) -> dict[tuple[str, str], Recipe]:
        """The suite's cells: one :class:`~formation_env.recipe.Recipe` per (leader, start), in the
        order the jobs run; ``max_cycles`` defaults to the suite's."""
        steps = self.max_cycles if max_cycles is None else max_cycles
        return {(lead, start): job_recipe(lead, start, steps, dynamics)
                for lead in self.leaders for start in self.starts}


SUITES: dict[str, Suite] = {
    "default": Suite("default", tuple(LEADERS), STARTS, 2, 1200,
                     (("circle_0.1", "paper_outside"), ("figure8", "random"))),
    "quick": Suite("quick", ("stop", "circle_0.1"), ("formation", "paper_outside"), 1, 240,
                   (("circle_0.1", "paper_outside"),)),
}
