"""Argument types shared by the subcommands."""
from __future__ import annotations

import argparse
from pathlib import Path

from kidmesh.locator_choice import DEFAULT_LOCATOR, LOCATORS, SIDES


def point_mm(text: str) -> tuple[float, float, float]:
    """argparse type: 'X,Y,Z' in world RAS mm -> three finite floats."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(abs(v) < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in world RAS mm (three numbers), got {text!r}")
    return values  # type: ignore[return-value]


def add_locator_arguments(p: argparse.ArgumentParser) -> None:
    """--locator, --locator-weights and --side: which kidney locator centres the crop without
    --center, and on which of the patient's sides it looks."""
    p.add_argument("--locator", default=DEFAULT_LOCATOR, choices=LOCATORS,
                   help=f"kidney locator without --center (default {DEFAULT_LOCATOR}): 'rules' (hand rules "
                        "on intensity and shape), 'learned' (a network trained on whole abdomens; `kidmesh "
                        "train-locator`), or 'auto': learned on images at least a body wide, rules on narrower "
                        "crops around one kidney")
    p.add_argument("--locator-weights", type=Path, default=None, metavar="W",
                   help="with --locator learned or auto: its weights file (default the shipped one)")
    p.add_argument("--side", default=None, choices=SIDES,
                   help="the patient's side of the hydronephrotic kidney: the locator keeps only what it "
                        "finds on that side of the body (default: either side)")
