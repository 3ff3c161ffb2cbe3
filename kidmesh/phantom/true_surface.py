"""The exact true surface of a shape: its SDF on a fine lattice grid and the marching-cubes
zero level set, closed and wound outwards (mm)."""
from __future__ import annotations

import numpy as np
from skimage.measure import marching_cubes

from foundation.geometry import signed_volume
from kidmesh.phantom.shapes import Grid, Shape, render


def field_on_grid(shape: Shape, resolution_mm: float, far: float) -> tuple[Grid, np.ndarray]:
    """SDF of `shape` on a grid of `resolution_mm` covering its bounding box plus `far` + one
    node on every side (so the zero level set is closed inside the grid).  The nodes lie on
    the global lattice (multiples of the resolution), so the surface does not depend on `far`."""
    lo, hi = shape.bbox()
    pad = far + 2 * resolution_mm
    lo = np.floor((lo - pad) / resolution_mm) * resolution_mm
    grid = Grid.covering(lo, hi + pad, resolution_mm)
    return grid, render(shape, grid, far)


def surface_from_field(grid: Grid, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the zero level set: vertices (V, 3) float64 mm in the grid's frame,
    faces (F, 3) int64 wound so that right-hand normals point out of the solid (SDF < 0)."""
    # A node (almost) on the level set gives vertices that coincide with it, i.e. slivers
    # whose float32 coordinates can fold over each other; keep every node at least 1 um off
    # the level set, on its own side (so the topology is unchanged).
    tiny = np.float32(1e-3)
    v = np.where(np.abs(values) < tiny, np.where(values < 0, -tiny, tiny), values)
    verts, faces, _, _ = marching_cubes(v, level=0.0, spacing=tuple(grid.spacing), method="lewiner",
                                        allow_degenerate=False)
    verts = verts.astype(np.float64) + grid.origin
    faces = faces.astype(np.int64)
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces
