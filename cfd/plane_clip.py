"""Cut a tube end off a closed surface with a plane.

`clip_plane` cuts along the one intersection loop nearest to a given point (a plane through
the ureter may also cross the pelvis far away) and removes the side beyond the plane. The cut
is exact: the crossing triangles of the whole loop are split (also those larger than the search
ball: on a coarse surface one triangle can span a thin tube) and every new boundary vertex lies
on the plane; no vertex of the surface moves. The plane is first shifted along its normal, by at most a quarter
edge, into the widest gap between the heights of the nearby vertices, so that the split makes
no needle triangles. Coordinates are world millimetres.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.sparse.csgraph import connected_components

from cfd.surface_faces import face_adjacency, triangle_areas
from foundation.errors import ComputationError
from foundation.geometry import face_volume_contributions

# largest turn from a wall face onto the cap at its rim (90 for a cut normal to a straight
# tube); kept below the surface validator's 150-degree fold limit
MAX_RIM_TURN_DEG = 135.0


def _point_text(o: np.ndarray) -> str:
    return f"({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f}) mm"


def clip_plane(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, normal: np.ndarray,
               radius_hint_mm: float, face_ids: np.ndarray | None = None,
               protected: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict[str, Any]]:
    """Cut along the plane loop nearest `origin` (within 2.5 `radius_hint_mm`) and drop the part
    on the side `normal` points to. `protected` (n,) bool marks vertices that must survive (the
    rims of earlier cuts): a cut that would remove one fails. Returns (vertices, faces,
    face_ids, info) with info holding the removed area (mm2) and volume (mm3: the part cut off,
    closed by the plane), the plane's shift along its normal and the plane origin used (mm);
    info["removed_points"] (j, 3) are the removed vertices."""
    v = np.asarray(vertices, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64)
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    o = np.asarray(origin, dtype=np.float64)
    ball = 2.5 * radius_hint_mm
    local_faces, h, shift, s, margin = _shifted_plane(v, f, o, n, ball)
    o = o + shift * n
    in_loop = _nearest_loop(v, f, s, local_faces, o, ball)
    v, new_faces, blocked = _split_faces(v, f[in_loop], s)
    keep = np.ones(len(f), dtype=bool)
    keep[in_loop] = False
    f2 = np.vstack([f[keep], new_faces])
    ids2 = None if face_ids is None else np.concatenate([face_ids[keep], np.tile(face_ids[in_loop], 3)])
    remove = _beyond_the_cut(v, f2, len(new_faces), blocked, o, n)
    areas = triangle_areas(v, f2)
    if areas[remove].sum() >= areas[~remove].sum():
        raise ComputationError(f"the cut at {_point_text(o)} would remove most of the surface; the end is "
                               "not a tube")
    f3 = f2[~remove]
    used, inverse = np.unique(f3, return_inverse=True)
    # original vertices that only removed faces used
    gone_old = np.zeros(len(vertices), dtype=bool)
    dropped = np.unique(f2[remove])
    gone_old[dropped[dropped < len(vertices)]] = True
    gone_old[used[used < len(vertices)]] = False
    if protected is not None and np.any(gone_old & np.asarray(protected, dtype=bool)):
        raise ComputationError(f"the cut at {_point_text(o)} would remove an earlier cap")
    _check_rim(v, f3[np.any(f3 >= len(vertices), axis=1)], n, o)
    # the part cut off is closed by a planar cap through o, whose tetrahedra about o are flat:
    # its volume is that of the removed faces alone
    removed_volume = float(face_volume_contributions(v, f2[remove], centre=o).sum())
    info = {"removed_area_mm2": float(areas[remove].sum()), "removed_volume_mm3": removed_volume,
            "plane_shift_mm": float(shift),
            "closest_vertex_to_plane_mm": margin, "edge_length_mm": h, "plane_origin_mm": o.tolist(),
            "removed_points": v[: len(vertices)][gone_old]}
    return v[used], inverse.reshape(-1, 3), None if ids2 is None else ids2[~remove], info


def section_centroid(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, normal: np.ndarray,
                     radius_hint_mm: float) -> np.ndarray:
    """Centroid (3,) mm of the section of the surface by the plane (origin, normal) along its
    loop nearest `origin`: the length-weighted centroid of the section curve, i.e. the local
    axis point of a tube. ComputationError, as for `clip_plane`, when no loop crosses near
    `origin` or the loop leaves 2.5 `radius_hint_mm` of it. Nothing is cut."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    o = np.asarray(origin, dtype=np.float64)
    ball = 2.5 * radius_hint_mm
    s = (v - o) @ n
    tri = f[_nearest_loop(v, f, s, _local_faces(v, f, o, ball)[0], o, ball)]
    a, b = v[tri], v[np.roll(tri, -1, axis=1)]
    sa, sb = s[tri], s[np.roll(tri, -1, axis=1)]
    crosses = (sa > 0) != (sb > 0)
    t = np.where(crosses, sa / np.where(crosses, sa - sb, 1.0), 0.0)
    hits = a + t[..., None] * (b - a)                      # (k, 3 edges, 3)
    first_two = np.argsort(~crosses, axis=1, kind="stable")[:, :2]
    rows = np.arange(len(tri))
    p, q = hits[rows, first_two[:, 0]], hits[rows, first_two[:, 1]]
    length = np.linalg.norm(q - p, axis=1)
    return (0.5 * (p + q) * length[:, None]).sum(axis=0) / max(float(length.sum()), 1e-300)


def _local_faces(v: np.ndarray, f: np.ndarray, o: np.ndarray, ball: float) -> tuple[np.ndarray, np.ndarray]:
    """(F,) bool: the faces near the ball of radius `ball` about o, and every face's edge
    lengths (F, 3), mm. A triangle can cross the ball with no vertex in it (edges longer than
    the tube is wide), so the ball is widened by the longest edge found in it."""
    dist = np.linalg.norm(v - o, axis=1)
    edge_len = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
    in_ball = np.any(dist[f] <= ball, axis=1)
    if not np.any(in_ball):
        raise ComputationError(f"no surface near the cut at {_point_text(o)}")
    return np.any(dist[f] <= ball + float(edge_len[in_ball].max()), axis=1), edge_len


def _shifted_plane(v: np.ndarray, f: np.ndarray, o: np.ndarray, n: np.ndarray, ball: float
                   ) -> tuple[np.ndarray, float, float, np.ndarray, float]:
    """The plane (o, n) shifted, by at most a quarter edge, into the widest gap between the
    heights of the vertices near it, so that no vertex lies almost on the plane: the split
    then makes no near-degenerate triangles, and no vertex of the surface moves.
    Returns (faces within `ball` of o (F,) bool, their median edge h, the shift, every
    vertex's height (V,) above the shifted plane, half the gap), lengths in mm."""
    local_faces, edge_len = _local_faces(v, f, o, ball)
    h = float(np.median(edge_len[local_faces]))
    s = (v - o) @ n
    around = np.zeros(len(v), dtype=bool)
    around[f[local_faces].ravel()] = True
    band = np.sort(s[around & (np.abs(s) < 0.25 * h)])
    stops = np.concatenate([[-0.25 * h], band, [0.25 * h]])
    gaps = np.diff(stops)
    best = int(np.argmax(gaps))
    shift = 0.5 * (stops[best] + stops[best + 1])
    return local_faces, h, shift, s - shift, 0.5 * float(gaps[best])


def _nearest_loop(v: np.ndarray, f: np.ndarray, s: np.ndarray, local_faces: np.ndarray,
                  o: np.ndarray, ball: float) -> np.ndarray:
    """Indices of the faces crossing the plane (vertex heights `s`) along the intersection
    loop nearest `o`, the whole loop even where it runs through faces outside `local_faces`
    (a loop split only in part leaves a crack, and a wall vertex off the plane on the cap's
    rim); ComputationError when none crosses near `o` or that loop leaves the ball."""
    pos = s > 0
    crossing = pos[f].any(axis=1) & (~pos[f]).any(axis=1)
    if not np.any(crossing & local_faces):
        raise ComputationError(f"the cut plane at {_point_text(o)} does not cross the surface near its end")
    # group crossing faces into loops (they share crossing edges) and keep the loop nearest o
    cf = np.flatnonzero(crossing)
    sub = f[cf]
    adj = face_adjacency(sub)
    crossing_edge = pos[sub] != pos[np.roll(sub, -1, axis=1)]
    _, group = connected_components(adj, directed=False)
    # intersection points of every crossing edge, to rank the loops by distance to o
    a_idx, b_idx = sub[crossing_edge], np.roll(sub, -1, axis=1)[crossing_edge]
    t = s[a_idx] / (s[a_idx] - s[b_idx])
    hits = v[a_idx] + t[:, None] * (v[b_idx] - v[a_idx])
    hit_group = np.repeat(group[:, None], 3, axis=1)[crossing_edge]
    n_groups = int(group.max()) + 1
    centres = np.array([hits[hit_group == g].mean(axis=0) for g in range(n_groups)])
    near_o = np.zeros(n_groups, dtype=bool)
    near_o[group[local_faces[cf]]] = True
    chosen = int(np.argmin(np.where(near_o, np.linalg.norm(centres - o, axis=1), np.inf)))
    loop_hits = hits[hit_group == chosen]
    if np.max(np.linalg.norm(loop_hits - o, axis=1)) > ball:
        raise ComputationError(f"the cut at {_point_text(o)} does not close within {ball:.1f} mm of the "
                               "centerline: the tube is not well formed there")
    return cf[group == chosen]


def _split_faces(v: np.ndarray, tri: np.ndarray, s: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the crossing triangles `tri` (k, 3) at the plane (vertex heights `s`): each becomes
    one triangle on its lone vertex's side and two on the other. Returns (vertices with the new
    points on the plane appended, the 3k new faces, the new boundary edges (k, 2))."""
    side = s[tri] > 0
    # rotate each triangle so that its lone vertex (other side) comes first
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
    return v, new_faces, np.stack([m_ab, m_ac], axis=1)


def _beyond_the_cut(v: np.ndarray, f2: np.ndarray, n_new: int, blocked: np.ndarray,
                    o: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(F,) bool: the faces of the part cut off, the component (not crossing the cut's edges
    `blocked`) of the new faces (the last `n_new`) beyond the plane; ComputationError unless the
    cut separates that part from the body."""
    _, comp = connected_components(face_adjacency(f2, blocked), directed=False)
    centroid_side = ((v[f2].mean(axis=1) - o) @ n) > 0
    new_range = np.arange(len(f2) - n_new, len(f2))
    tip_comp = np.unique(comp[new_range][centroid_side[new_range]])
    body_comp = np.unique(comp[new_range][~centroid_side[new_range]])
    if len(tip_comp) != 1 or len(body_comp) != 1 or tip_comp[0] == body_comp[0]:
        raise ComputationError(f"the cut at {_point_text(o)} does not separate the end from the body (the "
                               "surface is not genus 0 there)")
    return comp == tip_comp[0]


def _check_rim(v: np.ndarray, rim: np.ndarray, n: np.ndarray, o: np.ndarray) -> None:
    """The cap (outward normal n) must not fold against the wall it meets: a wall face at the
    rim (`rim` (k, 3), the faces touching the cut) whose outward normal points against n means
    the plane grazes a widening wall."""
    a, b, c = (v[rim[:, i]] for i in range(3))
    rim_normals = np.cross(b - a, c - a)
    rim_normals /= np.maximum(np.linalg.norm(rim_normals, axis=1, keepdims=True), 1e-300)
    worst = float((rim_normals @ n).min()) if len(rim) else 1.0
    if worst < np.cos(np.radians(MAX_RIM_TURN_DEG)):
        raise ComputationError(f"the cut at {_point_text(o)} grazes the wall: the surface would turn by "
                               f"{np.degrees(np.arccos(worst)):.0f} degrees from the wall onto the cap "
                               f"(limit {MAX_RIM_TURN_DEG:g})")
