"""Faces of a triangle surface: their areas and the graph of faces joined by shared edges.

Surfaces are `vertices (V, 3) float` (mm) with `faces (F, 3) int`.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas (mm^2)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _edges_with_faces(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique undirected edges (e, 2), the index of each face's three edges (m, 3), counts."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return uniq, inverse.reshape(3, -1).T, counts


def face_adjacency(faces: np.ndarray, blocked_edges: np.ndarray | None = None) -> coo_matrix:
    """(F, F) symmetric graph of faces sharing an edge, optionally not across `blocked_edges`
    (k, 2) vertex pairs."""
    uniq, face_edges, _ = _edges_with_faces(faces)
    edge_id = face_edges.T.ravel()
    owner = np.tile(np.arange(len(faces)), 3)
    order = np.argsort(edge_id, kind="stable")
    edge_sorted, owner_sorted = edge_id[order], owner[order]
    same = edge_sorted[1:] == edge_sorted[:-1]
    a, b, shared = owner_sorted[:-1][same], owner_sorted[1:][same], edge_sorted[:-1][same]
    if blocked_edges is not None and len(blocked_edges):
        blocked = np.sort(blocked_edges, axis=1)
        keys = uniq[:, 0] * (uniq.max() + 1) + uniq[:, 1]
        bkeys = blocked[:, 0] * (uniq.max() + 1) + blocked[:, 1]
        ok = ~np.isin(keys[shared], bkeys)
        a, b = a[ok], b[ok]
    n = len(faces)
    return coo_matrix((np.ones(2 * len(a)), (np.r_[a, b], np.r_[b, a])), shape=(n, n))
