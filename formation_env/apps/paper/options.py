"""The command-line options of ``formation-env reproduce-paper``."""

from __future__ import annotations

import argparse

from formation_env.apps.options import EVERY_WORLD, add_world_option, int_option
from formation_env.apps.paper.runs import (
    DEFAULT_STEPS,
    PAPER_DT,
)


def _steps_option(text: str) -> int:

    return int_option(1)(text)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of the reproduction: ``--out``, ``--steps``, ``--dynamics``, ``--quiet``."""
    parser.add_argument("--out", default="paper_results", help="output directory (default: paper_results)")
    parser.add_argument(
        "--steps", type=_steps_option, default=DEFAULT_STEPS,
        help=f"steps of {PAPER_DT} s per run (default {DEFAULT_STEPS} = {DEFAULT_STEPS * PAPER_DT:g} s)",
    )
    add_world_option(parser, EVERY_WORLD, every=True)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser
