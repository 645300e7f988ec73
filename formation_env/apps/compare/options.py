"""The command-line options of ``formation-env compare``."""

from __future__ import annotations

import argparse

from formation_env.apps.compare.batched import AUTO_MIN_ENVS
from formation_env.apps.compare.suites import (
    DEFAULT_OUT,
    DEFAULT_POLICIES,
    DEFAULT_WORKERS,
    SUITES,
)
from formation_env.apps.options import add_world_option, int_option, positive_float
from formation_env.formation import PRESETS


# --- command line -----------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``formation-env compare``."""

    parser.add_argument("--policy", action="append", metavar="[LABEL=]NAME_OR_PATH",
                        help="policy to evaluate (repeatable, replaces the default set "
                             f"{', '.join(DEFAULT_POLICIES)}): a baselines name, 'learned' or a .npz file, "
                             "optionally labelled (ppo=runs/a/policy.npz); a file's default label is its "
                             "stem, or its folder when stems clash")
    parser.add_argument("--suite", default="default", choices=list(SUITES),
                        help="leader programs × starts (default: all; quick: a tiny suite for tests)")
    parser.add_argument("--formation", action="append", metavar="NAME", choices=list(PRESETS.names()),
                        help="formation preset to compare on (repeatable; default: every preset of the suite, "
                             f"of {', '.join(PRESETS.names())}); the suite's main formation runs the full grid, "
                             "the others a smaller one")
    parser.add_argument("--seeds", type=int_option(1), default=None,
                        help="seeds per leader program and start (default: 2, quick suite 1)")
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--max-cycles", type=int_option(1), default=None,
                        help="steps of 0.05 s per episode (default 1200 = 60 s, quick suite 240)")
    length.add_argument("--seconds", type=positive_float, default=None, help="episode length in seconds instead")
    add_world_option(parser, "pymunk")
    parser.add_argument("--out", default=DEFAULT_OUT,
                        help=f"output folder (default: {DEFAULT_OUT}); the files of an earlier comparison "
                             "there are replaced, nothing else is touched")
    parser.add_argument("--workers", type=int_option(1), default=None,
                        help=f"worker processes (default: the cores, here {DEFAULT_WORKERS}; results do not "
                             "depend on it)")
    parser.add_argument("--ray", nargs="?", const=True, default=False, metavar="ADDRESS",
                        help="run the episodes as Ray tasks (extra 'ray'): on ADDRESS (auto, host:port, "
                             "ray://host:10001, local), or with no ADDRESS Ray's default (RAY_ADDRESS, else a "
                             "new local instance); results are the same as a local run")
    parser.add_argument("--batch", choices=("auto", "on", "off"), default="auto",
                        help="run the kinematic cells of policies with a batch form (nf, learned) through the "
                             "vector env, the same episodes: on, off, or auto (default: a policy and formation's "
                             f"cells together when they hold at least {AUTO_MIN_ENVS} episodes, where it is faster)")
    parser.add_argument("--no-plots", action="store_true", help="write the tables only")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser
