"""The second, finer crop of a zoomed KidMesh model (`model.zoom: true`, ours; the paper crops once).

At one fixed field of view the collecting system may be 1 mL or 50 mL: at 2 mm a 1 mL system is
about five voxels across, too few for the template to be deformed onto. A zoomed model therefore
looks twice: the first crop (`voxel_mm`, the whole region around the located kidney) gives the
FEM's own segmentation; its bounding box sets a second crop of the same size, centred on the box,
whose spacing makes the box fill `zoom_fill` of the crop (never finer than `zoom_min_mm`, never
coarser than `voxel_mm`). The mesh is predicted on the second crop.

Training crops are cut the same way from the ground-truth mask's bounding box (the augmentation's
shift and scale stand for the first pass's error).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

# Components of the first-pass segmentation smaller than this (voxels) are left out of the box:
# single-voxel speckle on a distractor would otherwise stretch it.
MIN_COMPONENT_VOXELS = 3


@dataclass(frozen=True)
class ZoomCrop:
    """Centre (3,) world RAS mm and spacing (mm) of the second crop, and the box it frames."""

    center_mm: np.ndarray
    spacing_mm: float
    extent_mm: np.ndarray

    def to_json(self) -> dict:
        return {"center_mm": [float(c) for c in self.center_mm], "spacing_mm": float(self.spacing_mm),
                "box_extent_mm": [float(e) for e in self.extent_mm]}


def zoom_spacing(extent_mm: float, size: int, fill: float, min_mm: float, max_mm: float) -> float:
    """Spacing (mm) at which a box of largest side `extent_mm` spans `fill` of a `size`-voxel crop,
    clamped to [min_mm, max_mm]."""
    return float(np.clip(extent_mm / (fill * (size - 1)), min_mm, max_mm))


def zoom_from_mask(mask: np.ndarray, index_to_world: np.ndarray, size: int, fill: float, min_mm: float,
                   max_mm: float) -> ZoomCrop | None:
    """The zoom crop framing the voxels of a 0/1 `mask` (I, J, K) whose grid maps index -> world RAS
    mm by `index_to_world` (4, 4); None for an empty mask. The box is of the voxel cubes, not of
    their centres, so a one-voxel mask has the extent of one voxel."""
    ijk = np.argwhere(np.asarray(mask) > 0)
    if len(ijk) == 0:
        return None
    lo, hi = ijk.min(axis=0) - 0.5, ijk.max(axis=0) + 0.5
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    world = corners @ np.asarray(index_to_world)[:3, :3].T + np.asarray(index_to_world)[:3, 3]
    w_lo, w_hi = world.min(axis=0), world.max(axis=0)
    extent = w_hi - w_lo
    spacing = zoom_spacing(float(extent.max()), size, fill, min_mm, max_mm)
    return ZoomCrop(0.5 * (w_lo + w_hi), spacing, extent)


def segmentation_region(segmentation: np.ndarray) -> np.ndarray:
    """The first-pass segmentation (I, J, K) bool without components (26-connected) smaller than
    MIN_COMPONENT_VOXELS; the segmentation as it is when every component is that small."""
    seg = np.asarray(segmentation, dtype=bool)
    labels, n = ndimage.label(seg, structure=np.ones((3, 3, 3), dtype=bool))
    if n == 0:
        return seg
    sizes = np.bincount(labels.ravel())
    keep = np.flatnonzero(sizes >= MIN_COMPONENT_VOXELS)
    keep = keep[keep > 0]
    if len(keep) == 0:
        return seg
    return np.isin(labels, keep)
