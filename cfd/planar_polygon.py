"""Polygons in a plane: a basis of the plane, signed area, area centroid, and the
triangulation of a cap.

`triangulate_planar_loop` fills a simple polygon: interior points on a triangular lattice of
the loop's edge length, a 2D Delaunay triangulation, triangles outside the loop removed; it
checks that every loop edge is kept and every triangle is counter-clockwise, and falls back to
a fan from the centroid for a star-shaped loop, then to ear clipping (`ear_clip`).
2D polygons are (k, 2) arrays of in-plane coordinates, counter-clockwise; lengths in mm.
"""
from __future__ import annotations

import numpy as np
from matplotlib.path import Path as MplPath
from scipy.spatial import Delaunay

from foundation.errors import ComputationError


def plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (u, w) spanning the plane of unit normal `n`, with u x w = n."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def polygon_area(p: np.ndarray) -> float:
    """Signed area of a polygon (k, 2): positive when counter-clockwise."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def polygon_centroid_3d(pts: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Area centroid (3,) of a planar polygon (k, 3) with normal n."""
    u, w = plane_basis(n)
    c0 = pts.mean(axis=0)
    p = np.stack([(pts - c0) @ u, (pts - c0) @ w], axis=1)
    x, y = p[:, 0], p[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    a = cross.sum() / 2
    if abs(a) < 1e-30:
        return c0
    cx = ((x + np.roll(x, -1)) * cross).sum() / (6 * a)
    cy = ((y + np.roll(y, -1)) * cross).sum() / (6 * a)
    return c0 + cx * u + cy * w


def tri_signed_area_2d(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(t,) signed areas of triangles `t` (t, 3) on 2D points `p`: positive counter-clockwise."""
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))


def _ccw(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = t.copy()
    neg = tri_signed_area_2d(p, t) < 0
    t[neg] = t[neg][:, [0, 2, 1]]
    return t


def distance_to_polygon(points: np.ndarray, loop_2d: np.ndarray) -> np.ndarray:
    """(p,) distance of 2D points (p, 2) to the edges of the closed polygon `loop_2d` (k, 2)."""
    seg = np.roll(loop_2d, -1, axis=0) - loop_2d
    rel = points[:, None, :] - loop_2d[None, :, :]
    t = np.clip(np.einsum("pkd,kd->pk", rel, seg) / np.einsum("kd,kd->k", seg, seg), 0, 1)
    return np.linalg.norm(rel - t[..., None] * seg[None], axis=2).min(axis=1)


def _interior_lattice(loop_2d: np.ndarray, h: float, path: MplPath) -> np.ndarray:
    """Points of a triangular lattice of spacing `h` inside the loop and at least 0.6 h from it."""
    lo, hi = loop_2d.min(axis=0), loop_2d.max(axis=0)
    ny = int(np.ceil((hi[1] - lo[1]) / (h * np.sqrt(3) / 2))) + 1
    nx = int(np.ceil((hi[0] - lo[0]) / h)) + 2
    jj, ii = np.mgrid[0:ny, 0:nx]
    lattice = np.stack([lo[0] + h * (ii + 0.5 * (jj % 2)), lo[1] + jj * h * np.sqrt(3) / 2], -1).reshape(-1, 2)
    lattice = lattice[path.contains_points(lattice)]
    if len(lattice):
        lattice = lattice[distance_to_polygon(lattice, loop_2d) >= 0.6 * h]
    return lattice


def triangulate_planar_loop(loop_2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a simple counter-clockwise polygon (k, 2): returns (extra interior points
    (j, 2), triangles (t, 3) indexing [loop; extra], counter-clockwise)."""
    k = len(loop_2d)
    h = float(np.mean(np.linalg.norm(np.roll(loop_2d, -1, axis=0) - loop_2d, axis=1)))
    path = MplPath(loop_2d)
    lattice = _interior_lattice(loop_2d, h, path)
    pts = np.vstack([loop_2d, lattice])
    if len(pts) >= 3:
        tri = Delaunay(pts).simplices
        cen = pts[tri].mean(axis=1)
        tri = tri[path.contains_points(cen)]
        tri = _ccw(pts, tri)
        if _is_disc_with_boundary(tri, k) and np.all(tri_signed_area_2d(pts, tri) > 0):
            return lattice, tri
    # fallback: a fan from the centroid, valid when the loop is star-shaped about it
    centre = loop_2d.mean(axis=0)
    fan = np.stack([np.arange(k), np.roll(np.arange(k), -1), np.full(k, k)], axis=1)
    pts = np.vstack([loop_2d, centre[None]])
    if np.all(tri_signed_area_2d(pts, fan) > 0):
        return centre[None], fan
    return np.zeros((0, 2)), ear_clip(loop_2d)


def _min_angles(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(k,) smallest angle (radians) of each triangle (a, b, c), corners (k, 2)."""
    def angle(p, q, r):
        u, w = q - p, r - p
        cosv = np.einsum("ij,ij->i", u, w) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1), 1e-300)
        return np.arccos(np.clip(cosv, -1, 1))
    return np.minimum(np.minimum(angle(a, b, c), angle(b, c, a)), angle(c, a, b))


def ear_clip(poly: np.ndarray) -> np.ndarray:
    """Triangulate a simple counter-clockwise polygon (k, 2) by ear clipping, taking at each step
    the ear with the largest smallest angle. Returns (k - 2, 3) counter-clockwise triangles.
    One step per removed vertex, each vectorised over the remaining vertices."""
    remaining = list(range(len(poly)))
    triangles = []
    while len(remaining) > 3:
        idx = np.array(remaining)
        a, b, c = poly[np.roll(idx, 1)], poly[idx], poly[np.roll(idx, -1)]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        convex = cross > 1e-14 * np.max(np.abs(poly)) ** 2
        # no other remaining vertex inside the candidate ear (a, b, c)
        pts = poly[idx]
        def side(p, q):  # noqa: E306
            return ((q[:, None, 0] - p[:, None, 0]) * (pts[None, :, 1] - p[:, None, 1])
                    - (q[:, None, 1] - p[:, None, 1]) * (pts[None, :, 0] - p[:, None, 0]))
        inside = (side(a, b) > 0) & (side(b, c) > 0) & (side(c, a) > 0)
        n = len(idx)
        own = np.zeros((n, n), dtype=bool)
        ar = np.arange(n)
        own[ar, ar] = own[ar, (ar - 1) % n] = own[ar, (ar + 1) % n] = True
        ear = convex & ~np.any(inside & ~own, axis=1)
        if not np.any(ear):
            raise ComputationError("cannot triangulate a cap: its boundary loop is not a simple polygon")
        best = int(np.argmax(np.where(ear, _min_angles(a, b, c), -1.0)))
        triangles.append((remaining[best - 1], remaining[best], remaining[(best + 1) % n]))
        remaining.pop(best)
    triangles.append(tuple(remaining))
    return np.array(triangles, dtype=np.int64)


def _is_disc_with_boundary(tri: np.ndarray, k: int) -> bool:
    """True if the triangles use every loop edge (i, i+1 mod k) exactly once, in loop order,
    and every other edge exactly twice in opposite directions (a disc bounded by the loop)."""
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    uniq, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    is_loop = ((uniq[:, 1] - uniq[:, 0]) == 1) | ((uniq[:, 0] == 0) & (uniq[:, 1] == k - 1))
    is_loop &= uniq[:, 1] < k
    if np.sum(is_loop) != k or np.any(counts[is_loop] != 1) or np.any(counts[~is_loop] != 2):
        return False
    # loop edges must run i -> i+1 (counter-clockwise with the polygon)
    loop_dir = directed[is_loop[inverse.ravel()]]
    return bool(np.all((loop_dir[:, 1] - loop_dir[:, 0]) % k == 1))
