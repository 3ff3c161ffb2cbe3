"""Flow extensions: a straight tube swept from a cut end along its cap normal, blending from
the loop's shape to a circle of the same area. Coordinates are world millimetres.
"""
from __future__ import annotations

import numpy as np

from cfd.planar_polygon import plane_basis, polygon_area, polygon_centroid_3d


def extend_loop(v: np.ndarray, loop: np.ndarray, n: np.ndarray, radii: float, base: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A straight flow extension of `radii` effective radii along `n` from the loop.

    Rings are spaced by the loop's mean edge length; over the first half of the length the
    ring blends (smoothstep) from the loop's shape to a circle of equal area about the loop's
    centroid. Returns (new vertices, wall faces, vertex ids of the last ring)."""
    pts = v[loop]
    u, w = plane_basis(n)
    centre = polygon_centroid_3d(pts, n)
    rel = pts - centre
    p2 = np.stack([rel @ u, rel @ w], axis=1)
    area = abs(polygon_area(p2))
    r_eff = np.sqrt(area / np.pi)
    length = radii * r_eff
    h = float(np.mean(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)))
    n_rings = max(2, int(np.ceil(length / h)))
    angle = np.arctan2(p2[:, 1], p2[:, 0])
    circle = centre + r_eff * (np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * w)
    k = len(loop)
    rings, faces = [], []
    prev = loop
    for j in range(1, n_rings + 1):  # one iteration per ring (tens), vectorised over the loop
        t = j / n_rings
        blend = np.clip(2 * t, 0, 1)
        blend = blend * blend * (3 - 2 * blend)
        ring = (1 - blend) * pts + blend * circle + (t * length) * n
        ids = base + (j - 1) * k + np.arange(k)
        rings.append(ring)
        nxt_prev, nxt_ids = np.roll(prev, -1), np.roll(ids, -1)
        # the surface traverses loop edges a->b; the new strip must traverse them b->a
        faces.append(np.stack([nxt_prev, prev, ids], 1))
        faces.append(np.stack([nxt_prev, ids, nxt_ids], 1))
        prev = ids
    return np.vstack(rings), np.vstack(faces), prev
