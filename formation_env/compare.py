"""``formation-env compare`` (being written): the benchmark suite of baselines and learned policies."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    pass


def run_from_args(args: argparse.Namespace) -> int:
    raise SystemExit("formation-env compare is not available yet")
