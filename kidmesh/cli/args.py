"""Argument types shared by the subcommands."""
from __future__ import annotations

import argparse


def point_mm(text: str) -> tuple[float, float, float]:
    """argparse type: 'X,Y,Z' in world RAS mm -> three finite floats."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(abs(v) < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in world RAS mm (three numbers), got {text!r}")
    return values  # type: ignore[return-value]
