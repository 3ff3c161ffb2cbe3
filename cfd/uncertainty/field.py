"""Vertex normals and areas of a triangle surface, and the smooth random field that moves it.

The field is a sum of plane waves, f(x) = sum_j a_j cos(2 pi / lambda_j d_j . x + phi_j), with
directions d_j uniform on the sphere, wavelengths lambda_j uniform in [10, 40] mm (longer than a
calyx or the UPJ is wide, shorter than the collecting system), phases uniform and weights a_j
standard normal: smooth on the scale of a voxel, so a sample bulges or narrows whole segments as
a reconstruction error does, and never roughens the wall. Lengths in mm.

An inward offset larger than the lumen's local radius would close a tube or turn it inside out,
which no reconstruction does (its error on a thin UPJ is a fraction of that radius), so each
inward offset is limited smoothly: d -> c tanh(d / c), with c = LIMIT_FRACTION times the
vertex's distance to the centerline (`lumen_radii`). Offsets well below c are unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

WAVELENGTH_MM = (10.0, 40.0)
N_WAVES = 8
NORMAL_RADIUS_MM = (0.2, 1.0)   # normals averaged over half the lumen radius, within these bounds
LIMIT_FRACTION = 0.5


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit outward normals: the area-weighted mean of the adjacent faces' normals
    (right-hand winding); a vertex in no face gets (0, 0, 0)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])      # twice the area, along the normal
    normals = np.zeros_like(vertices, dtype=float)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], cross)
    length = np.linalg.norm(normals, axis=1)
    return np.divide(normals, length[:, None], out=np.zeros_like(normals), where=length[:, None] > 0)


def smoothed_normals(vertices: np.ndarray, faces: np.ndarray, radius_mm: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: the area-weighted mean of the raw vertex normals within radius_mm (V,)
    of each vertex. An offset of a few tenths of a mm along the raw normals flips faces at the
    creases of the UPJ and of the calyx necks, where neighbouring normals differ by tens of degrees;
    along these the wall moves as a whole. Keep radius_mm below the lumen's radius, so that the
    opposite wall stays out of the mean."""
    raw = vertex_normals(vertices, faces) * vertex_areas(vertices, faces)[:, None]
    pairs = cKDTree(vertices).query_ball_point(vertices, np.asarray(radius_mm, dtype=float))
    rows = np.repeat(np.arange(len(vertices)), [len(p) for p in pairs])
    weights = sparse.csr_matrix((np.ones(len(rows)), (rows, np.concatenate(pairs).astype(np.int64))),
                                shape=(len(vertices), len(vertices)))
    normals = weights @ raw
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def sharp_fold_vertices(vertices: np.ndarray, faces: np.ndarray, fold_angle_deg: float = 150.0) -> np.ndarray:
    """Indices of the vertices of faces that meet a neighbour across an edge at a turn of their
    normals above fold_angle_deg (the sharp folds of `foundation.surface_validity`)."""
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    edges = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(faces)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    e, o = edges[order], owner[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    fa, fb = o[:-1][same], o[1:][same]
    turned = np.einsum("ij,ij->i", normals[fa], normals[fb]) < np.cos(np.radians(fold_angle_deg))
    return np.unique(faces[np.r_[fa[turned], fb[turned]]])


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) lumped area in mm^2: a third of every adjacent face's area (they sum to the surface's)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(vertices))


def weighted_rms(values: np.ndarray, weights: np.ndarray) -> float:
    """sqrt(sum w x^2 / sum w): the RMS of `values` (V,) over the surface with vertex areas `weights`."""
    return float(np.sqrt(np.sum(weights * values ** 2) / np.sum(weights)))


@dataclass(frozen=True)
class PlaneWaveField:
    """A sum of plane waves (module docstring): directions (n, 3) unit, wavenumbers (n,) rad/mm,
    phases (n,) rad, weights (n,)."""

    directions: np.ndarray
    wavenumbers: np.ndarray
    phases: np.ndarray
    weights: np.ndarray

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(N,) field values at points (N, 3) mm."""
        arg = (points @ self.directions.T) * self.wavenumbers + self.phases
        return np.cos(arg) @ self.weights


def random_field(rng: np.random.Generator, n_waves: int = N_WAVES,
                 wavelength_mm: tuple[float, float] = WAVELENGTH_MM) -> PlaneWaveField:
    """One draw of the plane-wave field from `rng` (module docstring); unnormalised."""
    directions = rng.normal(size=(n_waves, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wavelengths = rng.uniform(*wavelength_mm, size=n_waves)
    return PlaneWaveField(directions, 2.0 * np.pi / wavelengths, rng.uniform(0.0, 2.0 * np.pi, size=n_waves),
                          rng.normal(size=n_waves))


def lumen_radii(vertices: np.ndarray, axis_points: np.ndarray) -> np.ndarray:
    """(V,) distance in mm from every vertex to the nearest of `axis_points` (n, 3) mm, the
    lumen's centerline: the local lumen radius (R on a tube of radius R), continuous along the
    wall (a distance to a point set changes by at most the distance moved)."""
    return cKDTree(np.asarray(axis_points, dtype=float).reshape(-1, 3)).query(vertices)[0]


def limited_offsets(displacement_mm: np.ndarray, radius_mm: np.ndarray, fraction: float = LIMIT_FRACTION
                    ) -> np.ndarray:
    """(V,) the inward (negative) offsets of displacement_mm (V,) limited smoothly to `fraction`
    of the local lumen radius radius_mm (V,) (module docstring); outward offsets unchanged."""
    c = fraction * np.asarray(radius_mm, dtype=float)
    limited = np.where(c > 0, c * np.tanh(displacement_mm / np.where(c > 0, c, 1.0)), 0.0)
    return np.where(displacement_mm < 0, limited, displacement_mm)
