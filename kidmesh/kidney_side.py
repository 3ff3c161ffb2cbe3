"""Which kidney: the patient's side of a located candidate, for `--side left|right`.

    midline = body_midline_x_mm(volume)                 # world RAS x (mm) of the body's centre
    kept = candidates_on_side(candidates, "left", midline)

In world RAS coordinates +x points to the patient's right (an LPS file is read into RAS first),
so the right kidney lies at x > midline and the left one at x < midline. The midline is the
x-centroid of the body: the largest connected region brighter than the image's Otsu threshold
at 4 mm. Where the learned locator found both kidneys, the midpoint between them is used instead
(`kidney_pair_midline_x_mm`): it does not move when the field of view cuts the body. Without
both kidneys, an image whose body reaches its left or right edge (a crop around one kidney, a
cut flank) does not show the body's width to centre the midline in: that is an error, not a guess.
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
#: A body within this distance (mm, plus one coarse voxel) of the image's edge reaches that edge.
_FLANK_MARGIN_MM = 4.0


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
    x = coarse.index_to_world(np.argwhere(labels == 1 + int(np.argmax(sizes))).astype(np.float64))[:, 0]
    corners = np.array(np.meshgrid(*[(0, s - 1) for s in coarse.shape], indexing="ij")).reshape(3, -1).T
    edge_x = coarse.index_to_world(corners.astype(np.float64))[:, 0]
    margin = _FLANK_MARGIN_MM + float(coarse.spacing_mm.max())
    if x.min() <= edge_x.min() + margin or x.max() >= edge_x.max() - margin:
        raise ComputationError("--side needs the body's midline, but the body reaches the image's "
                               f"{'left' if x.min() <= edge_x.min() + margin else 'right'} edge (a crop around one "
                               "kidney, or a flank out of view); leave --side out, or give the kidney's centre with "
                               "--center", volume.path)
    return float(x.mean())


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
