"""One closed lumen from pieces: voxelize, fill, marching cubes, smooth.

Two sources of pieces:
  * triangle meshes (e.g. the HuBMAP renal pelvis, calyces and ureter, which overlap and are
    not all closed): `lumen_from_meshes` rasterises every shell at `spacing_mm`, closes the small
    gaps by a morphological closing, fills the enclosed space and extracts one surface;
  * tubes given by axis segments and radii (an analytic collecting system: a pelvis with a
    ureter and calyces): `lumen_from_tubes` evaluates a smooth union of rounded cones.

Also `voxelize_closed`: inside/outside of a closed surface on a grid by ray parity, used by
the centerline extraction of `cfd.end_detection`.
All coordinates are world millimetres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage.measure import marching_cubes

from foundation.errors import ComputationError, InputError


@dataclass
class Grid:
    """A regular grid: voxel (i, j, k) has its centre at origin + spacing * (i, j, k), in mm."""

    origin: np.ndarray
    spacing: float
    shape: tuple[int, int, int]

    def centres(self, index: np.ndarray) -> np.ndarray:
        """(n, 3) integer voxel indices -> (n, 3) centre coordinates in mm."""
        return self.origin + self.spacing * np.asarray(index, dtype=np.float64)


def grid_around(points: np.ndarray, spacing: float, margin: float) -> Grid:
    """A grid covering the bounding box of `points` (n, 3) plus `margin` mm on every side."""
    lo = points.min(axis=0) - margin
    hi = points.max(axis=0) + margin
    shape = tuple(int(n) for n in np.ceil((hi - lo) / spacing).astype(int) + 1)
    return Grid(origin=lo, spacing=float(spacing), shape=shape)


def voxelize_closed(vertices: np.ndarray, faces: np.ndarray, spacing: float,
                    margin_voxels: int = 3) -> tuple[np.ndarray, Grid]:
    """Inside mask of a closed triangle surface by ray parity along z.

    vertices (n, 3) mm, faces (m, 3). Every (i, j) column of voxel centres is intersected with
    all triangles; crossings toggle inside/outside. The grid is shifted by an irrational fraction
    of a voxel so that no ray passes exactly through a vertex or an edge.
    Returns (mask (nx, ny, nz) bool, grid).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    grid = grid_around(v, spacing, margin_voxels * spacing)
    grid.origin = grid.origin + spacing * np.array([0.1234567, 0.2718281, 0.0])
    nx, ny, nz = grid.shape
    local = (v - grid.origin) / spacing                     # voxel-index coordinates
    tri = local[f]                                          # (m, 3, 3)
    lo = np.ceil(tri[:, :, :2].min(axis=1)).astype(np.int64)
    hi = np.floor(tri[:, :, :2].max(axis=1)).astype(np.int64)
    lo = np.clip(lo, 0, [nx - 1, ny - 1])
    hi = np.clip(hi, -1, [nx - 1, ny - 1])
    cx = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    cy = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = cx * cy
    owner = np.repeat(np.arange(len(f)), counts)
    if len(owner) == 0:
        raise InputError("the surface is smaller than one voxel of the rasterisation grid")
    start = np.cumsum(counts) - counts
    rank = np.arange(len(owner)) - np.repeat(start, counts)
    ix = lo[owner, 0] + rank % cx[owner]
    iy = lo[owner, 1] + rank // cx[owner]
    a, b, c = tri[owner, 0], tri[owner, 1], tri[owner, 2]
    px, py = ix.astype(np.float64), iy.astype(np.float64)
    # Barycentric coordinates of the column (px, py) in the projected triangle.
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-14
    det = np.where(ok, det, 1.0)
    l1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])) / det
    l2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    l0 = 1.0 - l1 - l2
    hit = ok & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    z = l0 * a[:, 2] + l1 * b[:, 2] + l2 * c[:, 2]
    ix, iy, z = ix[hit], iy[hit], z[hit]
    # A crossing at height z switches the state of every voxel centre above it.
    k = np.clip(np.ceil(z).astype(np.int64), 0, nz)
    toggles = np.zeros((nx, ny, nz + 1), dtype=np.int32)
    np.add.at(toggles, (ix, iy, k), 1)
    inside = (np.cumsum(toggles, axis=2)[:, :, :nz] % 2).astype(bool)
    return inside, grid


def _surface_points(vertices: np.ndarray, faces: np.ndarray, step: float) -> np.ndarray:
    """Points on every triangle no farther than `step` apart (vectorised barycentric sampling)."""
    tri = vertices[faces]
    longest = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    n = np.maximum(np.ceil(longest / step).astype(np.int64), 1)
    total = (n + 1) ** 2
    owner = np.repeat(np.arange(len(faces)), total)
    r = np.arange(owner.size) - np.repeat(np.cumsum(total) - total, total)
    nn = n[owner]
    i, j = r // (nn + 1), r % (nn + 1)
    keep = i + j <= nn
    owner, i, j, nn = owner[keep], i[keep], j[keep], nn[keep]
    u, w = i / nn, j / nn
    a, b, c = tri[owner, 0], tri[owner, 1], tri[owner, 2]
    return a + (b - a) * u[:, None] + (c - a) * w[:, None]


def mask_to_surface(mask: np.ndarray, grid: Grid, smoothing_iterations: int = 20,
                    keep_largest: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of a binary mask and Taubin smoothing (volume-preserving, no shrinkage).

    Returns (vertices (n, 3) mm, faces (m, 3)) of a closed, outward-oriented surface.
    """
    if keep_largest:
        labels, count = ndimage.label(mask)
        if count == 0:
            raise ComputationError("the lumen mask is empty")
        sizes = ndimage.sum_labels(np.ones_like(labels), labels, index=np.arange(1, count + 1))
        mask = labels == (1 + int(np.argmax(sizes)))
    padded = np.pad(mask.astype(np.float32), 1)
    smooth = ndimage.gaussian_filter(padded, 0.6)
    verts, faces, _, _ = marching_cubes(smooth, level=0.5)
    verts = grid.origin + grid.spacing * (verts - 1.0)
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if smoothing_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=-0.53, iterations=smoothing_iterations)
    return _closed_outward(mesh)


def lumen_from_meshes(pieces: list[tuple[np.ndarray, np.ndarray]], spacing_mm: float = 0.3,
                      closing_mm: float = 0.6, smoothing_iterations: int = 20,
                      crop_min: np.ndarray | None = None, crop_max: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Union of overlapping, possibly open triangle shells as one closed lumen.

    pieces: [(vertices (n, 3) mm, faces (m, 3)), ...]. Each shell is sampled densely and
    rasterised at `spacing_mm`; a closing of radius `closing_mm` seals gaps between pieces and
    small holes; the enclosed space is filled; an opening of the same radius removes the thin
    webs that the closing spans between neighbouring pieces (they would be handles); the
    largest component is kept. Tubes thinner than the closing radius are lost: keep it below
    the narrowest radius. `crop_min/max`
    (mm) restrict the lumen to a box (e.g. the first centimetres of a long ureter).
    Returns (vertices, faces) of a closed surface.
    """
    if not pieces:
        raise InputError("no pieces to build a lumen from")
    if not 0.05 <= spacing_mm <= 2.0:
        raise InputError(f"voxel spacing {spacing_mm} mm is outside 0.05-2 mm")
    points = np.vstack([_surface_points(np.asarray(v, float), np.asarray(f, np.int64), spacing_mm / 2)
                        for v, f in pieces])
    if crop_min is not None:
        points = points[np.all(points >= np.asarray(crop_min) - 2 * closing_mm, axis=1)]
    if crop_max is not None:
        points = points[np.all(points <= np.asarray(crop_max) + 2 * closing_mm, axis=1)]
    if len(points) == 0:
        raise InputError("no part of the pieces lies inside the crop box")
    r = max(1, int(round(closing_mm / spacing_mm)))
    grid = grid_around(points, spacing_mm, (r + 3) * spacing_mm)
    shell = np.zeros(grid.shape, dtype=bool)
    idx = np.rint((points - grid.origin) / spacing_mm).astype(np.int64)
    shell[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    ball = _ball(r)
    closed = ndimage.binary_closing(shell, structure=ball, border_value=0)
    solid = ndimage.binary_fill_holes(closed)
    if solid.sum() <= shell.sum() * 1.05:
        raise ComputationError("the pieces do not enclose a volume at this spacing: their shells "
                               "leave gaps wider than the closing radius "
                               f"({closing_mm} mm); increase closing_mm")
    # the closing bridges neighbouring pieces (calyces) with thin webs, which make handles;
    # an opening of the same radius removes webs thinner than the closing's ball
    solid = ndimage.binary_opening(solid, structure=ball, border_value=0)
    if crop_min is not None or crop_max is not None:
        centres = grid.origin + spacing_mm * np.stack(np.indices(grid.shape), axis=-1)
        keep = np.ones(grid.shape, dtype=bool)
        if crop_min is not None:
            keep &= np.all(centres >= np.asarray(crop_min), axis=-1)
        if crop_max is not None:
            keep &= np.all(centres <= np.asarray(crop_max), axis=-1)
        solid &= keep
    return mask_to_surface(solid, grid, smoothing_iterations)


def _ball(radius_voxels: int) -> np.ndarray:
    r = radius_voxels
    x, y, z = np.ogrid[-r:r + 1, -r:r + 1, -r:r + 1]
    return x * x + y * y + z * z <= r * r + 1e-9


@dataclass
class Tube:
    """A rounded cone from `start` to `end` (mm) with radii `r_start`, `r_end` (mm)."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    r_start: float
    r_end: float


def _rounded_cone_sdf(p: np.ndarray, tube: Tube) -> np.ndarray:
    """Signed distance (approximate beyond the tube, exact for equal radii) of points (n, 3)."""
    a, b = np.asarray(tube.start, float), np.asarray(tube.end, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
    radius = tube.r_start + (tube.r_end - tube.r_start) * t
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - radius


def lumen_from_tubes(tubes: list[Tube], spacing_mm: float = 0.25, blend_mm: float = 1.0,
                     smoothing_iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """An analytic lumen: the smooth union (polynomial smooth-min with width `blend_mm`) of
    rounded cones, extracted by marching cubes at `spacing_mm`. Returns (vertices, faces)."""
    if not tubes:
        raise InputError("no tubes given")
    ends = np.array([t.start for t in tubes] + [t.end for t in tubes], dtype=float)
    rmax = max(max(t.r_start, t.r_end) for t in tubes)
    grid = grid_around(ends, spacing_mm, rmax + blend_mm + 3 * spacing_mm)
    # an irrational shift keeps grid points off the zero level (marching cubes would leave
    # a crack where a sample is exactly on the surface)
    grid.origin = grid.origin + spacing_mm * np.array([0.1234567, 0.2718281, 0.3141592])
    centres = grid.origin + spacing_mm * np.stack(np.indices(grid.shape), axis=-1).reshape(-1, 3)
    d = _rounded_cone_sdf(centres, tubes[0])
    k = max(blend_mm, 1e-9)
    for tube in tubes[1:]:
        e = _rounded_cone_sdf(centres, tube)
        h = np.clip(0.5 + 0.5 * (e - d) / k, 0.0, 1.0)
        d = e + (d - e) * h - k * h * (1.0 - h)
    field = d.reshape(grid.shape)
    verts, faces, _, _ = marching_cubes(field, level=0.0)
    verts = grid.origin + spacing_mm * verts
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if smoothing_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=-0.53, iterations=smoothing_iterations)
    return _closed_outward(mesh)


def collecting_system_tubes(ureter_length_mm: float = 40.0, pelvis_radius_mm: float = 8.0,
                            ureter_radius_mm: float = 1.5, calyx_radius_mm: float = 2.5,
                            n_calyces: int = 3) -> list[Tube]:
    """A simple hydronephrotic collecting system: a spherical pelvis centred at the origin, a
    ureter leaving downwards (-z) and `n_calyces` short calyx tubes pointing up and outwards."""
    r = pelvis_radius_mm
    tubes = [Tube((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), r, r),
             Tube((0.0, 0.0, -0.7 * r), (0.0, 0.0, -0.7 * r - ureter_length_mm), ureter_radius_mm,
                  ureter_radius_mm)]
    for i in range(n_calyces):
        phi = 2.0 * np.pi * i / n_calyces
        direction = np.array([np.cos(phi) * 0.8, np.sin(phi) * 0.8, 0.6])
        direction /= np.linalg.norm(direction)
        tubes.append(Tube(tuple(0.6 * r * direction), tuple((r + 7.0) * direction),
                          calyx_radius_mm, calyx_radius_mm))
    return tubes


def _closed_outward(mesh) -> tuple[np.ndarray, np.ndarray]:
    if not mesh.is_watertight:
        raise ComputationError("the extracted lumen surface is not closed (marching cubes touched "
                               "the grid border or a degenerate sample); change the spacing")
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
