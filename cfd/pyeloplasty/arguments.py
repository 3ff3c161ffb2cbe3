"""The options of a virtual pyeloplasty, checked before any file is read (no heavy imports)."""
from __future__ import annotations

import math

from foundation.errors import InputError

MAX_REDUCE_PELVIS = 0.5      # at most half the pelvis radius is trimmed


def check_options(radius_mm: float | None, reduce_pelvis: float, radius_name: str = "radius_mm",
                  reduce_name: str = "reduce_pelvis") -> None:
    """InputError unless `radius_mm` (the anastomosis radius, mm) is None or a positive finite
    number and `reduce_pelvis` (a fraction of the pelvis radius) lies in [0, MAX_REDUCE_PELVIS];
    the names are those the user typed (e.g. "--radius-mm")."""
    if radius_mm is not None and (isinstance(radius_mm, bool) or not math.isfinite(radius_mm) or radius_mm <= 0):
        raise InputError(f"{radius_name} must be a positive number of mm, got {radius_mm!r}")
    if isinstance(reduce_pelvis, bool) or not (math.isfinite(reduce_pelvis) and 0.0 <= reduce_pelvis <= MAX_REDUCE_PELVIS):
        raise InputError(f"{reduce_name} must be a fraction of the pelvis radius in [0, {MAX_REDUCE_PELVIS}], "
                         f"got {reduce_pelvis!r}")
