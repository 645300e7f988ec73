"""Reproduce the paper's simulations (Figs. 12–14) and check them against ``docs/navigation-function.md`` §10.

A thin wrapper around :mod:`formation_env.apps.paper` (also ``formation-env reproduce-paper``):
runs the Fig. 12 and Fig. 13 starts with the leader on the circle (R = 1 m, 0.1 m/s)
and stopped, in the kinematic and pymunk dynamics, with the navigation-function
controller at the paper's gains; writes the figures (PNG) and ``paper_table.md`` /
``paper_table.csv`` to ``--out`` (default ``paper_results/``) and prints the checks.
Units: metres, seconds, radians. The exit code is 0 even when a check fails.

Run from the repository root::

    python benchmarks/reproduce_paper.py                       # 8 runs of 60 s
    python benchmarks/reproduce_paper.py --dynamics kinematic --steps 600 --out /tmp/paper
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from formation_env.apps import paper


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (``--out DIR``, ``--steps N``, ``--dynamics kinematic|pymunk|both``, ``--quiet``) and run."""
    return paper.main(argv)


if __name__ == "__main__":
    sys.exit(main())
