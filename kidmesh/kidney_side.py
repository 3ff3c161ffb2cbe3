"""Which kidney: the patient's side of a located candidate, for `--side left|right`.

    midline = body_midline_x_mm(volume)                 # world RAS x (mm) of the body's centre
    kept = candidates_on_side(candidates, "left", midline)

In world RAS coordinates +x points to the patient's right (an LPS file is read into RAS first),
so the right kidney lies at x > midline and the left one at x < midline. The midline is the
x-centroid of the body: the largest connected region brighter than the image's Otsu threshold
at 4 mm. Where the learned locator found both kidneys, the midpoint between them is used instead
(`kidney_pair_midline_x_mm`): it does not move when the field of view cuts the body.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from scipy import ndimage
from skimage.filters import threshold_otsu

from foundation.errors import ComputationError
from foundation.patients import SIDES
from kidmesh.resample import block_mean
from kidmesh.volume_io import Volume

_MIDLINE_GRID_MM = 4.0


def body_midline_x_mm(volume: Volume) -> float:
    """World RAS x (mm) of the centroid of the body (see the module docstring). ComputationError
    naming the image when no body stands out of the background."""
    coarse = block_mean(volume, _MIDLINE_GRID_MM)
    data = np.nan_to_num(np.asarray(coarse.data, dtype=np.float32))
    if data.size < 8 or float(data.max()) <= float(data.min()):
        raise ComputationError("the image is uniform: no body to tell left from right; give --center", volume.path)
    body = data > threshold_otsu(data)
    labels, n = ndimage.label(body)
    if n == 0:
        raise ComputationError("no body stands out of the background to tell left from right; give --center",
                               volume.path)
    sizes = ndimage.sum_labels(body, labels, index=np.arange(1, n + 1))
    ijk = np.argwhere(labels == 1 + int(np.argmax(sizes))).mean(axis=0)
    return float(coarse.index_to_world(ijk[None])[0, 0])


def kidney_pair_midline_x_mm(candidates: Sequence[Any], min_kidney_mL: float) -> float | None:
    """Mean world x of the two largest kidneys among learned-locator candidates (`kidney_mL` at
    least `min_kidney_mL`), when they lie on either side of each other by more than 40 mm; else None."""
    kidneys = sorted((c for c in candidates if getattr(c, "kidney_mL", 0.0) >= min_kidney_mL),
                     key=lambda c: c.kidney_mL, reverse=True)[:2]
    if len(kidneys) < 2 or abs(kidneys[0].center_mm[0] - kidneys[1].center_mm[0]) < 40.0:
        return None
    return float(0.5 * (kidneys[0].center_mm[0] + kidneys[1].center_mm[0]))


def candidates_on_side(candidates: Sequence[Any], side: str, midline_x_mm: float) -> list[Any]:
    """The candidates (each with `center_mm` (3,) world RAS mm) on the patient's `side`, in order."""
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    sign = 1.0 if side == "right" else -1.0
    return [c for c in candidates if sign * (float(c.center_mm[0]) - midline_x_mm) > 0.0]
