"""Clip the tube ends, cap them with planar triangulations, frame the caps, extend them.

`clip_plane` cuts a closed surface with a plane, but only along the one intersection loop
nearest to a given point (a plane through the ureter may also cross the pelvis far away),
and removes the side beyond the plane. The cut is exact: the crossing triangles are split and
every new boundary vertex lies on the plane; no vertex of the surface moves. The plane is
first shifted along its normal, by at most a quarter edge, into the widest gap between the
heights of the nearby vertices, so that the split makes no needle triangles.

`cap_loop` triangulates a planar boundary loop: interior points on a triangular lattice of the
loop's edge length, a 2D Delaunay triangulation, triangles outside the loop removed; it checks
that every loop edge is kept and the area equals the polygon's, and falls back to a fan from
the centroid for a star-shaped loop. `extend_loop` sweeps the loop along the cap normal into a
straight tube that blends from the loop's shape to a circle of the same area.

Tags: per-triangle face ids, 1 = wall and 2, 3, ... for the caps in the order given.
All coordinates are world millimetres.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from foundation.errors import ComputationError

WALL_ID = 1
# largest turn from a wall face onto the cap at its rim (90 for a cut normal to a straight
# tube); kept below the surface validator's 150-degree fold limit
MAX_RIM_TURN_DEG = 135.0


@dataclass
class CapFrame:
    """A planar cap: `normal` is the outward unit normal; lengths in mm."""

    name: str
    role: str
    id: int
    centroid: np.ndarray
    normal: np.ndarray
    area_mm2: float
    loop_max_radius_mm: float
    loop_2d: np.ndarray | None = None
    planarity_mm: float = 0.0

    @property
    def radius_mm(self) -> float:
        """Effective radius sqrt(area / pi)."""
        return float(np.sqrt(self.area_mm2 / np.pi))

    def basis(self) -> tuple[np.ndarray, np.ndarray]:
        return _plane_basis(self.normal)

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "role": self.role, "id": int(self.id),
                "centroid": [float(c) for c in self.centroid],
                "normal": [float(c) for c in self.normal], "area_mm2": float(self.area_mm2),
                "radius_mm": self.radius_mm, "loop_planarity_mm": float(self.planarity_mm)}


@dataclass
class CappedSurface:
    """A closed, outward-oriented triangle surface with per-triangle face ids."""

    vertices: np.ndarray
    faces: np.ndarray
    face_ids: np.ndarray
    caps: list[CapFrame]

    def volume_mm3(self) -> float:
        return float(signed_volume(self.vertices, self.faces))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (mm^3), positive for an outward-oriented closed surface."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _edges_with_faces(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique undirected edges (e, 2), the index of each face's three edges (m, 3), counts."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return uniq, inverse.reshape(3, -1).T, counts


def _face_adjacency(faces: np.ndarray, blocked_edges: np.ndarray | None = None) -> coo_matrix:
    """Face graph through shared edges, optionally not crossing `blocked_edges` (k, 2)."""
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


def clip_plane(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, normal: np.ndarray,
               radius_hint_mm: float, face_ids: np.ndarray | None = None,
               protected: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict[str, Any]]:
    """Cut along the plane loop nearest `origin` (within 2.5 `radius_hint_mm`) and drop the part
    on the side `normal` points to. `protected` (n,) bool marks vertices that must survive (the
    rims of earlier cuts): a cut that would remove one fails. Returns (vertices, faces,
    face_ids, info) with info holding the removed area, the plane's shift along its normal and
    the plane origin used (mm); info["removed_points"] (j, 3) are the removed vertices."""
    v = np.asarray(vertices, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64)
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    o = np.asarray(origin, dtype=np.float64)
    ball = 2.5 * radius_hint_mm
    near = np.linalg.norm(v - o, axis=1) <= ball + 0.0
    edge_len = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
    local_faces = np.any(near[f], axis=1)
    if not np.any(local_faces):
        raise ComputationError(f"no surface near the cut at ({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm")
    h = float(np.median(edge_len[local_faces]))
    # shift the plane (by at most a quarter edge) into the widest gap between the vertex
    # heights near it, so that no vertex lies almost on the plane: the split then makes no
    # near-degenerate triangles, and no vertex of the surface moves
    s = (v - o) @ n
    around = np.zeros(len(v), dtype=bool)
    around[f[local_faces].ravel()] = True
    band = np.sort(s[around & (np.abs(s) < 0.25 * h)])
    stops = np.concatenate([[-0.25 * h], band, [0.25 * h]])
    gaps = np.diff(stops)
    best = int(np.argmax(gaps))
    shift = 0.5 * (stops[best] + stops[best + 1])
    o = o + shift * n
    s = s - shift
    margin = 0.5 * float(gaps[best])
    pos = s > 0
    crossing = local_faces & (pos[f].any(axis=1) & (~pos[f]).any(axis=1))
    if not np.any(crossing):
        raise ComputationError(f"the cut plane at ({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm does not "
                               "cross the surface near its end")
    # group crossing faces into loops (they share crossing edges) and keep the loop nearest o
    cf = np.flatnonzero(crossing)
    sub = f[cf]
    adj = _face_adjacency(sub)
    crossing_edge = pos[sub] != pos[np.roll(sub, -1, axis=1)]
    _, group = connected_components(adj, directed=False)
    # intersection points of every crossing edge, to rank the loops by distance to o
    a_idx, b_idx = sub[crossing_edge], np.roll(sub, -1, axis=1)[crossing_edge]
    t = s[a_idx] / (s[a_idx] - s[b_idx])
    hits = v[a_idx] + t[:, None] * (v[b_idx] - v[a_idx])
    hit_group = np.repeat(group[:, None], 3, axis=1)[crossing_edge]
    centres = np.array([hits[hit_group == g].mean(axis=0) for g in range(group.max() + 1)])
    chosen = int(np.argmin(np.linalg.norm(centres - o, axis=1)))
    in_loop = cf[group == chosen]
    loop_hits = hits[hit_group == chosen]
    if np.max(np.linalg.norm(loop_hits - o, axis=1)) > ball:
        raise ComputationError(f"the cut at ({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm does not close "
                               f"within {ball:.1f} mm of the centerline: the tube is not well "
                               "formed there")

    # split the chosen faces; rotate each so that its lone vertex (other side) comes first
    tri = f[in_loop]
    side = pos[tri]
    lone = np.where(side[:, 0] != side[:, 1], np.where(side[:, 0] != side[:, 2], 0, 1), 2)
    rot = (lone[:, None] + np.arange(3)[None, :]) % 3
    tri = np.take_along_axis(tri, rot, axis=1)
    ab = np.sort(tri[:, [0, 1]], axis=1)
    ac = np.sort(tri[:, [0, 2]], axis=1)
    cut_edges, inv = np.unique(np.vstack([ab, ac]), axis=0, return_inverse=True)
    p, q = cut_edges[:, 0], cut_edges[:, 1]
    tt = s[p] / (s[p] - s[q])
    new_points = v[p] + tt[:, None] * (v[q] - v[p])
    base = len(v)
    v = np.vstack([v, new_points])
    m_ab = base + inv[: len(tri)]
    m_ac = base + inv[len(tri):]
    A, B, C = tri[:, 0], tri[:, 1], tri[:, 2]
    new_faces = np.vstack([np.stack([A, m_ab, m_ac], 1), np.stack([m_ab, B, C], 1),
                           np.stack([m_ab, C, m_ac], 1)])
    keep = np.ones(len(f), dtype=bool)
    keep[in_loop] = False
    f2 = np.vstack([f[keep], new_faces])
    ids2 = None if face_ids is None else np.concatenate([face_ids[keep], np.tile(face_ids[in_loop], 3)])

    blocked = np.stack([m_ab, m_ac], axis=1)
    _, comp = connected_components(_face_adjacency(f2, blocked), directed=False)
    centroid_side = ((v[f2].mean(axis=1) - o) @ n) > 0
    new_range = np.arange(len(f2) - len(new_faces), len(f2))
    tip_comp = np.unique(comp[new_range][centroid_side[new_range]])
    body_comp = np.unique(comp[new_range][~centroid_side[new_range]])
    if len(tip_comp) != 1 or len(body_comp) != 1 or tip_comp[0] == body_comp[0]:
        raise ComputationError(f"the cut at ({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm does not separate "
                               "the end from the body (the surface is not genus 0 there)")
    remove = comp == tip_comp[0]
    areas = triangle_areas(v, f2)
    if areas[remove].sum() >= areas[~remove].sum():
        raise ComputationError(f"the cut at ({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm would remove "
                               "most of the surface; the end is not a tube")
    f3 = f2[~remove]
    used, inverse = np.unique(f3, return_inverse=True)
    # original vertices that only removed faces used
    gone_old = np.zeros(len(vertices), dtype=bool)
    dropped = np.unique(f2[remove])
    gone_old[dropped[dropped < len(vertices)]] = True
    gone_old[used[used < len(vertices)]] = False
    if protected is not None and np.any(gone_old & np.asarray(protected, dtype=bool)):
        raise ComputationError(f"the cut at ({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm would remove an "
                               "earlier cap")
    # the cap (outward normal n) must not fold against the wall it meets: a wall face at the
    # rim whose outward normal points against n means the plane grazes a widening wall
    rim = f3[np.any(f3 >= len(vertices), axis=1)]
    a, b, c = (v[rim[:, i]] for i in range(3))
    rim_normals = np.cross(b - a, c - a)
    rim_normals /= np.maximum(np.linalg.norm(rim_normals, axis=1, keepdims=True), 1e-300)
    worst = float((rim_normals @ n).min()) if len(rim) else 1.0
    if worst < np.cos(np.radians(MAX_RIM_TURN_DEG)):
        raise ComputationError(f"the cut at ({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm grazes the wall: the "
                               f"surface would turn by {np.degrees(np.arccos(worst)):.0f} degrees from the "
                               f"wall onto the cap (limit {MAX_RIM_TURN_DEG:g})")
    info = {"removed_area_mm2": float(areas[remove].sum()), "plane_shift_mm": float(shift),
            "closest_vertex_to_plane_mm": margin, "edge_length_mm": h, "plane_origin_mm": o.tolist(),
            "removed_points": v[: len(vertices)][gone_old]}
    return v[used], inverse.reshape(-1, 3), None if ids2 is None else ids2[~remove], info


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def triangulate_planar_loop(loop_2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a simple counter-clockwise polygon (k, 2): returns (extra interior points
    (j, 2), triangles (t, 3) indexing [loop; extra], counter-clockwise)."""
    from matplotlib.path import Path as MplPath
    from scipy.spatial import Delaunay

    k = len(loop_2d)
    seg = np.roll(loop_2d, -1, axis=0) - loop_2d
    h = float(np.mean(np.linalg.norm(seg, axis=1)))
    area = _polygon_area(loop_2d)
    lo, hi = loop_2d.min(axis=0), loop_2d.max(axis=0)
    ny = int(np.ceil((hi[1] - lo[1]) / (h * np.sqrt(3) / 2))) + 1
    nx = int(np.ceil((hi[0] - lo[0]) / h)) + 2
    jj, ii = np.mgrid[0:ny, 0:nx]
    lattice = np.stack([lo[0] + h * (ii + 0.5 * (jj % 2)), lo[1] + jj * h * np.sqrt(3) / 2], -1).reshape(-1, 2)
    path = MplPath(loop_2d)
    inside = path.contains_points(lattice)
    lattice = lattice[inside]
    if len(lattice):
        # distance of lattice points to the loop segments: keep those at least 0.6 h inside
        rel = lattice[:, None, :] - loop_2d[None, :, :]
        tseg = np.clip(np.einsum("pkd,kd->pk", rel, seg) / np.einsum("kd,kd->k", seg, seg), 0, 1)
        dist = np.linalg.norm(rel - tseg[..., None] * seg[None], axis=2).min(axis=1)
        lattice = lattice[dist >= 0.6 * h]
    pts = np.vstack([loop_2d, lattice])
    if len(pts) >= 3:
        tri = Delaunay(pts).simplices
        cen = pts[tri].mean(axis=1)
        tri = tri[path.contains_points(cen)]
        tri = _ccw(pts, tri)
        if _is_disc_with_boundary(tri, k) and np.all(_tri_signed_area_2d(pts, tri) > 0):
            return lattice, tri
    # fallback: a fan from the centroid, valid when the loop is star-shaped about it
    centre = loop_2d.mean(axis=0)
    fan = np.stack([np.arange(k), np.roll(np.arange(k), -1), np.full(k, k)], axis=1)
    pts = np.vstack([loop_2d, centre[None]])
    if np.all(_tri_signed_area_2d(pts, fan) > 0):
        return centre[None], fan
    return np.zeros((0, 2)), ear_clip(loop_2d)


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
        def angle(p, q, r):  # noqa: E306
            u, w = q - p, r - p
            cosv = np.einsum("ij,ij->i", u, w) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1), 1e-300)
            return np.arccos(np.clip(cosv, -1, 1))
        quality = np.minimum(np.minimum(angle(a, b, c), angle(b, c, a)), angle(c, a, b))
        best = int(np.argmax(np.where(ear, quality, -1.0)))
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


def _tri_signed_area_2d(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))


def _tri_area_2d(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.abs(_tri_signed_area_2d(p, t))


def _ccw(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = t.copy()
    neg = _tri_signed_area_2d(p, t) < 0
    t[neg] = t[neg][:, [0, 2, 1]]
    return t


def _cap_faces(v: np.ndarray, loop: np.ndarray, n: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """New vertices and triangles closing `loop` (vertex ids, wound as the surface sees it) with
    outward normal `n`. Returns (new vertices, faces, 2D loop, area)."""
    u, w = _plane_basis(n)
    pts = v[loop]
    centre = pts.mean(axis=0)
    loop_2d = np.stack([(pts - centre) @ u, (pts - centre) @ w], axis=1)
    reverse = _polygon_area(loop_2d) < 0
    ordered = loop[::-1] if reverse else loop
    loop_2d = loop_2d[::-1] if reverse else loop_2d
    extra_2d, tri = triangulate_planar_loop(loop_2d)
    extra = centre + extra_2d[:, :1] * u + extra_2d[:, 1:2] * w
    index = np.concatenate([ordered, len(v) + np.arange(len(extra))])
    faces = index[tri]  # counter-clockwise in (u, w): normal u x w = n, outward
    return extra, faces, loop_2d, float(_polygon_area(loop_2d))


def cap_boundary_loops(vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray,
                       loops: list[tuple[np.ndarray, str, str, int]],
                       extension_radii: float = 0.0) -> CappedSurface:
    """Close every boundary loop with a planar cap (optionally after a flow extension).

    loops: [(vertex ids of the loop, name, role, face id), ...]; the caps' outward normals are
    the best-fit plane normals pointing away from the surface. Returns a CappedSurface.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    ids = np.asarray(face_ids, dtype=np.int64)
    all_v, all_f, all_ids, caps = [v], [f], [ids], []
    count = len(v)
    for loop, name, role, fid in loops:
        pts = v[loop]
        centre = pts.mean(axis=0)
        _, sv, vt = np.linalg.svd(pts - centre, full_matrices=False)
        n = vt[2]
        planarity = float(np.max(np.abs((pts - centre) @ n)))
        # outward: the loop as the surface winds it is clockwise seen from outside
        ring = np.cross(pts - centre, np.roll(pts, -1, axis=0) - centre).sum(axis=0)
        if np.dot(ring, n) > 0:
            n = -n
        cap_loop = loop
        stack_v = np.vstack(all_v)
        if extension_radii > 0:
            ext_v, ext_f, cap_loop = extend_loop(stack_v, loop, n, extension_radii, count)
            all_v.append(ext_v)
            all_f.append(ext_f)
            all_ids.append(np.full(len(ext_f), WALL_ID))
            count += len(ext_v)
            stack_v = np.vstack(all_v)
        extra, cap_f, loop_2d, area = _cap_faces(stack_v, cap_loop, n)
        extra = extra.reshape(-1, 3)
        cap_f = np.where(cap_f >= len(stack_v), cap_f - len(stack_v) + count, cap_f)
        all_v.append(extra)
        all_f.append(cap_f)
        all_ids.append(np.full(len(cap_f), fid))
        count += len(extra)
        stack_v = np.vstack(all_v)
        cap_pts = stack_v[cap_loop]
        cap_centre = _polygon_centroid_3d(cap_pts, n)
        caps.append(CapFrame(name=name, role=role, id=int(fid), centroid=cap_centre,
                             normal=n, area_mm2=area,
                             loop_max_radius_mm=float(np.max(np.linalg.norm(cap_pts - cap_centre, axis=1))),
                             loop_2d=None, planarity_mm=planarity))
        caps[-1].loop_2d = _project(cap_pts, caps[-1])
    return CappedSurface(np.vstack(all_v), np.vstack(all_f), np.concatenate(all_ids), caps)


def _project(points: np.ndarray, cap: CapFrame) -> np.ndarray:
    u, w = cap.basis()
    rel = points - cap.centroid
    return np.stack([rel @ u, rel @ w], axis=1)


def _polygon_centroid_3d(pts: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Area centroid of a planar polygon (k, 3) with normal n."""
    u, w = _plane_basis(n)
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


def extend_loop(v: np.ndarray, loop: np.ndarray, n: np.ndarray, radii: float, base: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A straight flow extension of `radii` effective radii along `n` from the loop.

    Rings are spaced by the loop's mean edge length; over the first half of the length the
    ring blends (smoothstep) from the loop's shape to a circle of equal area about the loop's
    centroid. Returns (new vertices, wall faces, vertex ids of the last ring)."""
    pts = v[loop]
    u, w = _plane_basis(n)
    centre = _polygon_centroid_3d(pts, n)
    rel = pts - centre
    p2 = np.stack([rel @ u, rel @ w], axis=1)
    area = abs(_polygon_area(p2))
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


def _match_loops(v: np.ndarray, loops: list[np.ndarray], origins: list[np.ndarray]) -> list[int]:
    """For each cut origin, the index of the boundary loop whose centroid is nearest."""
    centres = np.array([v[loop].mean(axis=0) for loop in loops])
    chosen = [int(np.argmin(np.linalg.norm(centres - o, axis=1))) for o in origins]
    if len(set(chosen)) != len(chosen):
        raise ComputationError("two cuts produced the same boundary loop; the ends are too close "
                               "to each other")
    return chosen


def _cut_distances(end, clip_radii: float, pelvis_centre: np.ndarray | None,
                   pelvis_radius_mm: float) -> list[float]:
    """Where to try the cut on `end`, in mm from its tip: `clip_radii` local radii in (then 1.6
    and 2.2 times that, within half the tube), then on along the centerline towards the pelvis
    in steps of half the local radius, stopping where the centerline enters the pelvis."""
    tries = [min(k * clip_radii * end.radius_mm, 0.5 * end.length_mm) for k in (1.0, 1.6, 2.2)]
    arc, radii, pts = end.arc_mm, end.radii_mm, end.points
    if pelvis_centre is None:
        stop = float(arc[-1])
    else:
        inside = np.flatnonzero(np.linalg.norm(pts - pelvis_centre, axis=1) < pelvis_radius_mm + radii)
        stop = float(arc[inside[0]]) if len(inside) else float(arc[-1])
    d = max(tries)
    while True:
        d += 0.5 * max(float(np.interp(d, arc, radii)), 0.1)
        if d >= stop:
            break
        tries.append(d)
    return list(dict.fromkeys(round(t, 6) for t in tries if t > 0))


def clip_and_cap(vertices: np.ndarray, faces: np.ndarray, specs: list, clip_radii: float = 1.0,
                 extension_radii: float = 0.0, pelvis_centre: np.ndarray | None = None,
                 pelvis_radius_mm: float = 0.0) -> tuple[CappedSurface, list[dict[str, Any]]]:
    """Clip every boundary of `specs` (`cfd.end_detection.BoundarySpec`) and cap it.

    A tube end is cut `clip_radii` local radii in from the end of its centerline, normal to the
    local centerline. Where that cut does not give one clean section around the tube (a flared
    end, or a cupped calyx whose rim wraps around a papilla) the cut moves on along the
    centerline towards the pelvis (`_cut_distances`) until it closes within 2.5 local radii,
    e.g. at the infundibulum. A cut that takes away the tips of later ends (two horns of one
    cupped calyx are two skeleton ends) serves them too: those specs are merged into it and
    listed under "merged". A cut may never remove an earlier cap. A pelvis cut uses the spec's
    own plane. Face ids: wall 1, then 2, 3, ... in the order of the kept specs.
    Returns the capped surface and one record per cut (plane, removed area, shift, attempts).
    """
    order = list(specs)
    for _ in range(len(specs) + 1):
        try:
            return _clip_and_cap_in_order(vertices, faces, order, clip_radii, extension_radii,
                                          pelvis_centre, pelvis_radius_mm)
        except _CutsAnEarlierCap as blocked:
            # a later end can only be cut deeper than an earlier end of the same calyx: cut it
            # first, so that its cut takes the earlier one's tip with it (merged)
            first = next(i for i, s in enumerate(order) if s.role == blocked.spec.role)
            if order[first] is blocked.spec:
                break
            order.remove(blocked.spec)
            order.insert(first, blocked.spec)
    raise ComputationError("cannot order the end cuts so that none removes another's cap")


class _CutsAnEarlierCap(ComputationError):
    def __init__(self, spec, message: str):
        super().__init__(message)
        self.spec = spec


def _clip_and_cap_in_order(vertices, faces, specs, clip_radii, extension_radii, pelvis_centre,
                           pelvis_radius_mm) -> tuple[CappedSurface, list[dict[str, Any]]]:
    from cfd.surface import boundary_loops

    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    records, origins, kept = [], [], []
    pending = list(specs)
    while pending:
        spec = pending.pop(0)
        protected = np.zeros(len(v), dtype=bool)
        for loop in boundary_loops(f):
            protected[loop] = True
        if spec.end is not None:
            end = spec.end
            distances = _cut_distances(end, clip_radii, pelvis_centre, pelvis_radius_mm)
            failures = []
            for attempt, distance in enumerate(distances):
                origin, normal = end.frame_at(distance)
                local = float(np.interp(distance, end.arc_mm, end.radii_mm))
                hint = max(end.radius_mm, local, 1e-3)
                try:
                    v_new, f_new, _, info = clip_plane(v, f, origin, normal, hint, protected=protected)
                    break
                except ComputationError as err:
                    failures.append(str(err))
            else:
                blocking = [m for m in failures if "would remove an earlier cap" in m]
                if blocking and kept and any(k.role == spec.role for k in kept):
                    raise _CutsAnEarlierCap(spec, blocking[0])
                raise ComputationError(f"cannot cut the {spec.name} end at ({end.tip[0]:.1f}, "
                                       f"{end.tip[1]:.1f}, {end.tip[2]:.1f}) mm: none of "
                                       f"{len(distances)} planes along its centerline gives one "
                                       f"clean section (first: {failures[0]}; last: {failures[-1]}). "
                                       "Pass landmarks at well-formed tube ends")
            v, f = v_new, f_new
            info["attempt"] = attempt + 1
        else:
            origin, normal, hint = spec.origin, spec.normal, spec.radius_hint_mm
            distance = 0.0
            v, f, _, info = clip_plane(v, f, origin, normal, hint, protected=protected)
        removed = info.pop("removed_points")
        merged = [p for p in pending if p.end is not None and p.role == spec.role
                  and _tip_removed(p.end, removed, origin, normal)]
        pending = [p for p in pending if not any(p is m for m in merged)]
        origins.append(origin)
        kept.append(spec)
        records.append({"name": spec.name, "role": spec.role, "plane_origin_mm": origin.tolist(),
                        "plane_normal": normal.tolist(), "distance_from_centerline_end_mm": distance,
                        "merged": [m.name for m in merged], **info})
    loops = boundary_loops(f)
    if len(loops) != len(kept):
        raise ComputationError(f"after cutting {len(kept)} ends the surface has {len(loops)} "
                               "boundary loops; a cut was not clean")
    chosen = _match_loops(v, loops, origins)
    ids = np.full(len(f), WALL_ID, dtype=np.int64)
    names = _renumber([s.name for s in kept], [s.role for s in kept])
    capped = cap_boundary_loops(v, f, ids, [(loops[c], name, s.role, i + 2)
                                            for i, (c, s, name) in enumerate(zip(chosen, kept, names))],
                                extension_radii)
    for record, spec, name in zip(records, kept, names):
        record["name"] = name
        record["boundary"] = {**spec.as_dict(), "name": name}
    return capped, records


def _tip_removed(end, removed_points: np.ndarray, origin: np.ndarray, normal: np.ndarray) -> bool:
    """Whether a cut (plane `origin`, `normal`, removed surface vertices) took away this end:
    its tip lies beyond the plane with removed wall within two tube radii of it."""
    if len(removed_points) == 0 or float((end.tip - origin) @ normal) <= 0:
        return False
    return bool(np.min(np.linalg.norm(removed_points - end.tip, axis=1)) <= 2.0 * end.radius_mm + 1e-9)


def _renumber(names: list[str], roles: list[str]) -> list[str]:
    """inlet_1, inlet_2, ... again after merged ends dropped out (other names unchanged)."""
    out, count = [], 0
    for name, role in zip(names, roles):
        if role == "inlet" and name.startswith("inlet_"):
            count += 1
            out.append(f"inlet_{count}")
        else:
            out.append(name)
    return out


def close_open_ends(vertices: np.ndarray, faces: np.ndarray) -> tuple[CappedSurface, list[np.ndarray]]:
    """Cap every open boundary loop of a surface (the ends of a VMTK/SimVascular-style open
    model), with provisional names `cap_1`, `cap_2`, ... and ids 2, 3, ...; the caller names
    them. Raises ComputationError for a loop that is not nearly planar (not an end cut)."""
    from cfd.surface import boundary_loops

    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    loops = boundary_loops(f)
    if not loops:
        raise ComputationError("the surface has no open ends to cap")
    capped = cap_boundary_loops(v, f, np.full(len(f), WALL_ID, dtype=np.int64),
                                [(loop, f"cap_{i + 1}", "inlet", i + 2) for i, loop in enumerate(loops)])
    for cap in capped.caps:
        if cap.planarity_mm > 0.1 * cap.radius_mm:
            raise ComputationError(f"open boundary loop {cap.name} at ({cap.centroid[0]:.1f}, "
                                   f"{cap.centroid[1]:.1f}, {cap.centroid[2]:.1f}) mm is not planar "
                                   f"(deviation {cap.planarity_mm:.2f} mm for radius "
                                   f"{cap.radius_mm:.2f} mm): it is a hole, not a cut end")
    return capped, loops


def rename_caps(capped: CappedSurface, names: dict[int, tuple[str, str]]) -> CappedSurface:
    """Give caps (by current id) new (name, role) and renumber ids 2, 3, ... in the order of
    `names`; caps not listed are an error."""
    if set(names) != {c.id for c in capped.caps}:
        raise ComputationError("every cap needs a name and a role")
    new_ids = {old: i + 2 for i, old in enumerate(names)}
    face_ids = capped.face_ids.copy()
    for old, new in new_ids.items():
        face_ids[capped.face_ids == old] = new
    caps = []
    for old, (name, role) in names.items():
        cap = next(c for c in capped.caps if c.id == old)
        caps.append(CapFrame(name=name, role=role, id=new_ids[old], centroid=cap.centroid,
                             normal=cap.normal, area_mm2=cap.area_mm2,
                             loop_max_radius_mm=cap.loop_max_radius_mm, loop_2d=cap.loop_2d,
                             planarity_mm=cap.planarity_mm))
    return CappedSurface(capped.vertices, capped.faces, face_ids, caps)
