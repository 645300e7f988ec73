"""Argument types of the command line (argparse turns their ``ArgumentTypeError`` into a usage
message and exit status 2)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from formation_env.validation import number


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
