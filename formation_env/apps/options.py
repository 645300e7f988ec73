"""Argument types of the command line (argparse turns their ``ArgumentTypeError`` into a usage
message and exit status 2)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from formation_env.validation import number
from formation_env.worlds import WORLDS

#: the ``--dynamics`` value that runs every registered world
EVERY_WORLD = "both"


def int_option(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ≥ ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer ≥ {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be ≥ {minimum}, got {value}")
        return value

    parse.__name__ = f"integer ≥ {minimum}"
    return parse


def positive_float(text: str) -> float:
    """An argparse ``type``: a finite number > 0 (checked by :func:`formation_env.validation.number`)."""

    try:
        return number("the value", float(text), positive=True)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}") from err


def add_world_option(parser: argparse.ArgumentParser | argparse._ArgumentGroup, default: str, *,
                     every: bool = False, help: str | None = None) -> None:
    """``--dynamics``: a world of :data:`formation_env.worlds.WORLDS` (read when the parser is built),
    or with ``every`` also :data:`EVERY_WORLD`."""
    choices = [*WORLDS, EVERY_WORLD] if every else list(WORLDS)
    if help is None:
        help = f"world (default: {default}; {EVERY_WORLD} runs every world)" if every else f"world (default: {default})"
    parser.add_argument("--dynamics", default=default, choices=choices, help=help)


def chosen_worlds(choice: str) -> tuple[str, ...]:
    """The worlds a ``--dynamics`` value names: every registered one for :data:`EVERY_WORLD`."""
    return tuple(WORLDS) if choice == EVERY_WORLD else (choice,)
