"""Masks out and back in: a reconstruction as a mask on the image's grid, and a user's own (or
corrected) mask as a surface.

    mask = surface_mask(vertices, faces, image)           # uint8 Volume on the image's grid
    vertices, faces, info = surface_from_mask(mask)        # the classical method's post-processing

`surface_mask` marks the voxels whose centre lies inside the closed surface (exact ray parity,
`kidmesh.metrics.rasterize`), so that the reconstruction opens over the image in ITK-SNAP or 3D
Slicer, where it can be corrected. `surface_from_mask` takes such a mask back: its foreground
box (plus a margin) is resampled to an isotropic grid (linear interpolation of the 0/1 mask,
cut at 0.5, so that thick slices give a smooth surface instead of steps), and then runs the
classical method's post-processing and surface checks (`kidmesh.classical.voxel_mask_to_surface`:
largest component, holes filled, closing, Gaussian smoothing, marching cubes, outward faces).
World RAS millimetres throughout.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from foundation.errors import InputError
from kidmesh.classical import CLOSING_MM, SIGMA_MM, voxel_mask_to_surface
from kidmesh.metrics import rasterize
from kidmesh.resample import resample_to_grid
from kidmesh.volume_io import Volume

#: Finest default grid of `surface_from_mask` (mm): the classical method's crop spacing.
DEFAULT_SPACING_MM = 1.0
#: Background kept around the mask's foreground box (mm): the closing and the smoothing reach.
MARGIN_MM = 4.0


def surface_mask(vertices: np.ndarray, faces: np.ndarray, image: Volume) -> Volume:
    """(I, J, K) uint8 mask on `image`'s grid: 1 where the voxel centre lies inside the closed
    surface (vertices (V, 3) world mm, faces (F, 3)). InputError for an open surface."""
    data = rasterize(vertices, faces, image.shape, image.affine)
    return Volume(data=data.astype(np.uint8), affine=image.affine.copy())


def isotropic_grid(mask: Volume, spacing_mm: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The grid of `spacing_mm` with the axes of `mask` over its foreground box grown by
    MARGIN_MM: ((4, 4) index -> world affine, shape)."""
    fg = np.argwhere(mask.data > 0)
    lo_world = mask.index_to_world(fg.min(axis=0))[0]
    axes = mask.affine[:3, :3] / mask.spacing_mm
    extent = (fg.max(axis=0) - fg.min(axis=0)) * mask.spacing_mm
    margin = MARGIN_MM + mask.spacing_mm.max()
    shape = tuple(int(n) for n in np.ceil((extent + 2 * margin) / spacing_mm).astype(int) + 1)
    affine = np.eye(4)
    affine[:3, :3] = axes * spacing_mm
    affine[:3, 3] = lo_world - axes @ np.full(3, margin)
    return affine, shape  # type: ignore[return-value]


def surface_from_mask(mask: Volume, spacing_mm: float | None = None, *, sigma_mm: float = SIGMA_MM,
                      closing_mm: float = CLOSING_MM) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Closed, outward surface (vertices (V, 3) world RAS mm, faces (F, 3) int64) of a 0/1 mask
    `Volume`, with `info` (grid, post-processing, surface checks, seconds).

    spacing_mm: the isotropic grid (default: the mask's finest voxel size, at most
    DEFAULT_SPACING_MM). InputError for an empty mask; ComputationError when nothing survives."""
    t0 = time.perf_counter()
    if not np.any(mask.data > 0):
        raise InputError("the mask is empty (no foreground voxel)", mask.path)
    if spacing_mm is None:
        spacing_mm = float(min(DEFAULT_SPACING_MM, mask.spacing_mm.min()))
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise InputError(f"the grid spacing must be a positive number of mm, got {spacing_mm}")
    affine, shape = isotropic_grid(mask, spacing_mm)
    if int(np.prod(np.asarray(shape, dtype=np.float64))) > 512 ** 3:
        raise InputError(f"the mask's foreground spans {shape} voxels of {spacing_mm:g} mm; give a coarser "
                         "--spacing", mask.path)
    field = resample_to_grid(Volume(mask.data.astype(np.float32), mask.affine), affine, shape, order=1,
                             fill=0.0, anti_aliasing=False)
    region = field >= 0.5
    vertices, faces, post = voxel_mask_to_surface(region, affine, opening_mm=0.0, closing_mm=closing_mm,
                                                  sigma_mm=sigma_mm, keep="largest")
    info = {"method": "mask",
            "mask": {"path": mask.path, "shape": list(mask.shape), "spacing_mm": mask.spacing_mm.tolist(),
                     "foreground_voxels": int(np.count_nonzero(mask.data)),
                     "foreground_mL": float(np.count_nonzero(mask.data) * np.prod(mask.spacing_mm) / 1000.0)},
            "grid": {"spacing_mm": float(spacing_mm), "shape": list(shape), "voxels_inside": int(region.sum())},
            "postprocessing": {k: v for k, v in post.items() if k != "surface"},
            "surface": post.get("surface"),
            "seconds": {"total": time.perf_counter() - t0}}
    return vertices, faces, info
