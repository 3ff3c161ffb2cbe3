"""Exact self-intersection test of triangle surfaces, and a bounded local smoothing that removes it.

Two faces intersect when they share a point other than along a shared edge or at a shared vertex
(vertices at the same position count as shared, so a triangle soup is not "self-intersecting" at
every seam). Candidate pairs come from overlapping bounding boxes on a uniform grid; each pair is
decided exactly up to a contact tolerance of CONTACT_REL of the bounding-box diagonal
(`_triangle_pairs_intersect` gives the argument).
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from foundation.geometry import checked_surface_arrays, degenerate_faces, sharp_fold_faces

DUPLICATE_REL = 1e-10   # coincident vertices: closer than this fraction of the bounding-box diagonal
CONTACT_REL = 1e-9      # plane-distance snapping in the intersection test, fraction of the diagonal
_PAIR_CHUNK = 200_000   # candidate face pairs tested per vectorised batch (bounds memory)


def self_intersecting_pairs(vertices: np.ndarray, faces: np.ndarray,
                            degenerate_area_rel: float = 1e-10) -> np.ndarray:
    """(K, 2) int64 indices (i < j) of the face pairs that intersect each other (the test that
    `check_surface` counts; edge neighbours and contact at a shared vertex excluded; degenerate
    faces left out). InputError on arrays that are not a triangle surface."""
    v, f = checked_surface_arrays(vertices, faces)
    scale = float(np.linalg.norm(np.ptp(v, axis=0)))
    return intersecting_pairs_among(v, f, coincident_vertex_labels(v, scale), degenerate_faces(v, f, degenerate_area_rel),
                                    scale)


def intersecting_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Sorted indices of the faces taking part in a self-intersection."""
    return np.unique(self_intersecting_pairs(vertices, faces).ravel())


def relax_self_intersections(vertices: np.ndarray, faces: np.ndarray, *, rounds: int, sweeps: int = 1,
                             max_displacement: float = np.inf, folds: bool = False
                             ) -> tuple[np.ndarray, dict[str, Any]]:
    """Laplacian smoothing of the faces that intersect, and of their one-ring only.

    Each round takes the vertices of the intersecting faces and their neighbours and moves them
    `sweeps` times halfway to their neighbours' mean, no vertex farther than `max_displacement`
    from where it started; the test runs again after each round, and the rounds stop when no
    pair is left. With `folds` the faces of sharp folds (`foundation.geometry.sharp_fold_faces`,
    150 degrees) are smoothed the same way, and the rounds stop when neither is left.
    Returns (vertices, {"rounds", "moved" (V,) bool, "remaining_pairs", "remaining_fold_faces"}).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adjacency = sparse.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]],
                                                             np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)).tocsr()
    adjacency.data[:] = 1.0
    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)
    start = v.copy()
    moved = np.zeros(n, dtype=bool)

    def defects(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self_intersecting_pairs(x, f), sharp_fold_faces(x, f) if folds else np.zeros(0, dtype=np.int64)

    pairs, folded = defects(v)
    done = 0
    for done in range(1, rounds + 1):
        if len(pairs) == 0 and len(folded) == 0:
            break
        involved = np.unique(f[np.concatenate([pairs.ravel(), folded])])
        region = np.zeros(n, dtype=bool)
        region[involved] = True
        region[adjacency[involved].indices] = True     # the one-ring gives the sheets room to part
        moved |= region
        for _ in range(sweeps):
            mean = (adjacency @ v) / degree[:, None]
            v = np.where(region[:, None], 0.5 * v + 0.5 * mean, v)
            offset = v - start
            length = np.linalg.norm(offset, axis=1)
            too_far = length > max_displacement
            v[too_far] = start[too_far] + offset[too_far] * (max_displacement / length[too_far])[:, None]
        pairs, folded = defects(v)
    return v, {"rounds": done, "moved": moved, "remaining_pairs": int(len(pairs)),
               "remaining_fold_faces": int(len(folded))}


def coincident_vertex_labels(v: np.ndarray, scale: float) -> np.ndarray:
    """(V,) label per vertex; coincident vertices (within 1e-10 of the size) share a label."""
    n_v = len(v)
    if n_v < 2:
        return np.arange(n_v)
    if scale == 0.0:
        return np.zeros(n_v, dtype=np.int64)
    pairs = cKDTree(v).query_pairs(r=DUPLICATE_REL * scale, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n_v)
    graph = sparse.coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])),
                              shape=(n_v, n_v))
    return connected_components(graph, directed=False)[1].astype(np.int64)



def intersecting_pairs_among(v: np.ndarray, f: np.ndarray, canonical: np.ndarray,
                             degenerate: np.ndarray, scale: float) -> np.ndarray:
    """(K, 2) face pairs that intersect other than along a shared edge or at a shared vertex.

    Vertices at the same position count as shared (a triangle soup is not "self-intersecting"
    at every seam; its duplicates are reported separately).  Degenerate faces have no plane and
    are left out (they are reported separately).
    """
    good = np.flatnonzero(~degenerate)
    found = [np.zeros((0, 2), dtype=np.int64)]
    if len(good) < 2:
        return found[0]
    tri = v[f[good]]
    pad = CONTACT_REL * scale
    i, j = _overlapping_boxes(tri.min(axis=1) - pad, tri.max(axis=1) + pad)
    cf = canonical[f[good]]                                # (G, 3) canonical vertex ids
    for s in range(0, len(i), _PAIR_CHUNK):
        a, b = i[s:s + _PAIR_CHUNK], j[s:s + _PAIR_CHUNK]
        hit = _triangle_pairs_intersect(tri[a], tri[b], cf[a], cf[b], pad)
        found.append(np.stack([good[a[hit]], good[b[hit]]], axis=1))
    return np.vstack(found)


def _overlapping_boxes(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (i < j) of axis-aligned boxes that overlap (closed), found with a uniform grid.

    lo, hi: (N, 3).  Each box is registered in every grid cell it touches; a pair is reported
    only in the cell holding the low corner of the boxes' intersection, so each pair once.
    """
    n = len(lo)
    extent = (hi - lo).max(axis=1)
    cell = max(float(np.median(extent)), 1e-12 * float(np.ptp(np.r_[lo, hi]) or 1.0))
    origin = lo.min(axis=0)
    for _ in range(40):                                   # coarsen until the registry stays small
        c_lo = np.floor((lo - origin) / cell).astype(np.int64)
        c_hi = np.floor((hi - origin) / cell).astype(np.int64)
        span = c_hi - c_lo + 1
        per_box = np.prod(span, axis=1)
        if per_box.sum() <= 16 * n + 64:
            break
        cell *= 1.5
    dims = c_hi.max(axis=0) + 1
    box = np.repeat(np.arange(n), per_box)
    local = np.arange(per_box.sum()) - np.repeat(np.cumsum(per_box) - per_box, per_box)
    sx, sy = span[box, 0], span[box, 1]
    cx = c_lo[box, 0] + local % sx
    cy = c_lo[box, 1] + (local // sx) % sy
    cz = c_lo[box, 2] + local // (sx * sy)
    key = (cz * dims[1] + cy) * dims[0] + cx
    order = np.argsort(key, kind="stable")
    key, box = key[order], box[order]
    group_start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    group_size = np.diff(np.r_[group_start, len(key)])
    rank = np.arange(len(key)) - np.repeat(group_start, group_size)
    later = np.repeat(group_size, group_size) - 1 - rank   # partners after each entry in its cell
    first = np.repeat(np.arange(len(key)), later)
    second = first + 1 + (np.arange(len(first)) - np.repeat(np.cumsum(later) - later, later))
    bi, bj = box[first], box[second]
    low = np.maximum(lo[bi], lo[bj])
    overlap = np.all(low <= np.minimum(hi[bi], hi[bj]), axis=1)
    c = np.floor((low - origin) / cell).astype(np.int64)
    home = ((c[:, 2] * dims[1] + c[:, 1]) * dims[0] + c[:, 0]) == key[first]
    keep = overlap & home
    bi, bj = bi[keep], bj[keep]
    return np.minimum(bi, bj), np.maximum(bi, bj)


def _triangle_pairs_intersect(ta: np.ndarray, tb: np.ndarray, ca: np.ndarray, cb: np.ndarray,
                              tol: float) -> np.ndarray:
    """(M,) bool: do triangles ta[m] and tb[m] (M, 3, 3) intersect beyond their shared vertices?

    ca, cb: (M, 3) vertex ids.  Pairs sharing an edge (two ids) are legitimate neighbours: False.
    Pairs sharing all three ids are duplicate faces: True.

    The test is exact up to the contact tolerance `tol` (a length): two triangles intersect iff
    an edge of one meets the other (for non-coplanar triangles the intersection is a segment on
    the planes' common line whose end points lie on edges; for coplanar ones either edges cross
    or one triangle contains the other, whose edges then lie inside it).  For a pair sharing one
    vertex s, the intersection is convex and contains s; a ray from s through any other common
    point leaves each triangle through its edge opposite s, so the pair intersects beyond s iff
    one triangle's edge opposite s meets the other triangle.
    """
    eq = ca[:, :, None] == cb[:, None, :]
    shared = eq.sum(axis=(1, 2))
    hit = shared >= 3
    rows = np.arange(len(ta))
    disjoint = np.flatnonzero(shared == 0)
    if len(disjoint):
        A, B = ta[disjoint], tb[disjoint]
        h = np.zeros(len(disjoint), dtype=bool)
        for k in range(3):
            h |= _segments_meet_triangles(A[:, k], A[:, (k + 1) % 3], B, tol)
            h |= _segments_meet_triangles(B[:, k], B[:, (k + 1) % 3], A, tol)
        hit[disjoint] = h
    one = np.flatnonzero(shared == 1)
    if len(one):
        sa = np.argmax(eq[one].any(axis=2), axis=1)        # index of the shared vertex in each
        sb = np.argmax(eq[one].any(axis=1), axis=1)
        A, B = ta[one], tb[one]
        r = rows[: len(one)]
        h = _segments_meet_triangles(A[r, (sa + 1) % 3], A[r, (sa + 2) % 3], B, tol)
        h |= _segments_meet_triangles(B[r, (sb + 1) % 3], B[r, (sb + 2) % 3], A, tol)
        hit[one] = h
    return hit


def _segments_meet_triangles(p: np.ndarray, q: np.ndarray, tri: np.ndarray, tol: float) -> np.ndarray:
    """(M,) bool: does the closed segment [p[m], q[m]] meet the closed triangle tri[m] (M, 3, 3)?

    Plane distances within `tol` are snapped to zero; a segment lying in the plane is tested in
    2-D (projection that drops the normal's largest axis).
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    nh = n / nn[:, None]
    dp = np.einsum("ij,ij->i", p - a, nh)
    dq = np.einsum("ij,ij->i", q - a, nh)
    dp[np.abs(dp) <= tol] = 0.0
    dq[np.abs(dq) <= tol] = 0.0
    hit = np.zeros(len(p), dtype=bool)
    coplanar = (dp == 0.0) & (dq == 0.0)
    crossing = ~coplanar & (dp * dq <= 0.0)
    k = np.flatnonzero(crossing)
    if len(k):
        t = (dp[k] / (dp[k] - dq[k]))[:, None]
        x = p[k] + t * (q[k] - p[k])
        ak, bk, ck, nk = a[k], b[k], c[k], nh[k]
        # Barycentric areas (signed, in units of the triangle's double area): all >= 0 inside.
        wa = np.einsum("ij,ij->i", np.cross(bk - x, ck - x), nk)
        wb = np.einsum("ij,ij->i", np.cross(ck - x, ak - x), nk)
        wc = np.einsum("ij,ij->i", np.cross(ak - x, bk - x), nk)
        slack = -tol * np.sqrt(nn[k])
        hit[k] = (wa >= slack) & (wb >= slack) & (wc >= slack)
    k = np.flatnonzero(coplanar)
    if len(k):
        hit[k] = _coplanar_segments_meet_triangles(p[k], q[k], tri[k], n[k], tol)
    return hit


_KEEP_AXES = np.array([[1, 2], [0, 2], [0, 1]])


def _orient2d(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _coplanar_segments_meet_triangles(p: np.ndarray, q: np.ndarray, tri: np.ndarray, n: np.ndarray,
                                      tol: float) -> np.ndarray:
    keep = _KEEP_AXES[np.argmax(np.abs(n), axis=1)]      # (M, 2)
    rows = np.arange(len(p))[:, None]
    p2, q2 = p[rows, keep], q[rows, keep]
    t2 = tri[rows[:, :, None], np.arange(3)[None, :, None], keep[:, None, :]]  # (M, 3, 2)
    a, b, c = t2[:, 0], t2[:, 1], t2[:, 2]
    sign = np.sign(_orient2d(a, b, c))
    def inside(x: np.ndarray) -> np.ndarray:
        slack = -tol * (np.linalg.norm(b - a, axis=1) + np.linalg.norm(c - a, axis=1))
        return ((sign * _orient2d(a, b, x) >= slack) & (sign * _orient2d(b, c, x) >= slack)
                & (sign * _orient2d(c, a, x) >= slack))
    hit = inside(p2) | inside(q2)
    for u, w in ((a, b), (b, c), (c, a)):
        hit |= _segments_meet_2d(p2, q2, u, w, tol)
    return hit


def _segments_meet_2d(p: np.ndarray, q: np.ndarray, u: np.ndarray, w: np.ndarray, tol: float) -> np.ndarray:
    """(M,) bool: do closed 2-D segments [p, q] and [u, w] meet (orientations within tol*length)?

    They meet where each straddles the other's line strictly, or where an end point lies on the
    other's line (orientation within tolerance) and inside that segment's box. Deciding the
    zero cases by the box, not by the sign products, matters with a tolerance: nearly collinear
    segments apart along their common line snap some orientations to zero and not others."""
    lpq = np.linalg.norm(q - p, axis=1)
    luw = np.linalg.norm(w - u, axis=1)
    o1 = _orient2d(p, q, u)
    o2 = _orient2d(p, q, w)
    o3 = _orient2d(u, w, p)
    o4 = _orient2d(u, w, q)
    for o, length in ((o1, lpq), (o2, lpq), (o3, luw), (o4, luw)):
        o[np.abs(o) <= tol * length] = 0.0

    def in_box(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.all((np.minimum(a, b) - tol <= x) & (x <= np.maximum(a, b) + tol), axis=1)

    strict = (o1 * o2 < 0) & (o3 * o4 < 0)
    return (strict | ((o1 == 0) & in_box(p, q, u)) | ((o2 == 0) & in_box(p, q, w))
            | ((o3 == 0) & in_box(u, w, p)) | ((o4 == 0) & in_box(u, w, q)))

