"""Checks of single values given by a user or a caller, each failing with one InputError."""
from __future__ import annotations

import math
from typing import Any

from foundation.errors import InputError


def positive_finite(value: Any, what: str) -> float:
    """`value` as a float if it is a finite number > 0, else InputError naming `what` (with its
    unit, e.g. "viscosity mu (Pa.s)"). Booleans and text are not numbers."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        raise InputError(f"{what} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0:
        raise InputError(f"{what} must be a positive finite number, got {value!r}")
    return number
