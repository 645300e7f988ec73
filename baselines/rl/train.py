"""``formation-env train`` (being written)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    pass


def run_from_args(args: argparse.Namespace) -> int:
    raise SystemExit("formation-env train is not available yet")
