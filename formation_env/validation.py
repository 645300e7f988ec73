"""Checking numeric arguments, once for the whole package (imports nothing of ours)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def number(
    name: str,
    value: Any,
    *,
    positive: bool = False,
    minimum: float | None = None,
    maximum: float | None = None,
    unit: str = "",
) -> float:
    """``value`` as a float, or ``ValueError`` naming ``name``: not a number (bools are not),
    not finite, not ``> 0`` when ``positive``, below ``minimum``, above ``maximum``
    (``unit`` is appended to the bounds in the message)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be ≥ {minimum:g}{unit}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be ≤ {maximum:g}{unit}, got {value!r}")
    return value
