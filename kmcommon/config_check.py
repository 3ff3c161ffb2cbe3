"""Checks of the workflow configuration that JSON Schema cannot express."""
from __future__ import annotations

import math
from typing import Any

from kmcommon.errors import InputError


def non_finite_numbers(config: Any, where: str = "") -> list[str]:
    """Dotted paths of every NaN or infinite number in a nested config (dicts and lists)."""
    if isinstance(config, dict):
        return [p for key, value in config.items()
                for p in non_finite_numbers(value, f"{where}.{key}" if where else str(key))]
    if isinstance(config, list):
        return [p for i, value in enumerate(config) for p in non_finite_numbers(value, f"{where}[{i}]")]
    if isinstance(config, float) and not math.isfinite(config):
        return [where]
    return []


def check_finite(config: dict, source: str = "config.yaml") -> None:
    """Raise InputError naming every NaN/inf value: every comparison with NaN is false, so a
    schema's minimum and maximum let `.nan` through."""
    bad = non_finite_numbers(config)
    if bad:
        raise InputError(f"non-finite number(s) at {', '.join(bad)}", source)
