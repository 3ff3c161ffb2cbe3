"""Is a triangle surface fit to be meshed and simulated?  Topology, orientation and geometry checks.

`check_surface(vertices, faces)` returns a `SurfaceReport`: counts of every defect the paper
tracks (dangling nodes, self-intersecting polygons, highly reflective edges / sharp folds, the
Euler characteristic) plus the checks a tetrahedral mesher needs (closed, manifold, outward,
one genus-0 component, no degenerate faces).  Each failed check becomes one sentence in
`reasons`; `simulation_ready` is true only when none failed: closed, edge- and vertex-manifold,
consistently and outward oriented, one component of genus 0, no degenerate faces, no duplicate
vertices, no self-intersections, no sharp folds.  Dangling vertices are only a note (they are not
part of the surface).

Definitions (V referenced vertices, E undirected edges, F faces; lengths in the input unit, mm):
  watertight              every edge is shared by exactly two faces
  edge_manifold           no edge is shared by more than two faces
  vertex_manifold         the faces around every vertex form one fan (a disk, or a half-disk
                          on a boundary): no two cones touching at a vertex
  consistently_oriented   every edge shared by two faces is traversed in opposite directions
  outward                 closed, consistently oriented, and every component encloses a positive
                          signed volume (right-hand normals point out)
  euler_characteristic    V - E + F;  genus per closed orientable component g = (2 - chi_c) / 2
  degenerate face         repeated vertex index, or area <= degenerate_area_rel * longest edge^2
  duplicate vertex        a vertex at the position of another one (within 1e-10 of the size)
  dangling vertex         referenced by no face
  self-intersecting pair  two faces that are not edge neighbours and share a point that is not a
                          common vertex (exact triangle-triangle test, see `_triangle_pairs_intersect`)
  sharp fold              two faces on one edge whose normals turn by more than fold_angle_deg
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from foundation.errors import InputError

_DUPLICATE_REL = 1e-10   # coincident vertices: closer than this fraction of the bounding-box diagonal
_CONTACT_REL = 1e-9      # plane-distance snapping in the intersection test, fraction of the diagonal
_PAIR_CHUNK = 200_000
_MAX_EXTENT = 1e12       # bounding-box limit: volumes (length^3) stay far from float overflow    # candidate face pairs tested per vectorised batch (bounds memory)


@dataclass
class SurfaceReport:
    """Result of `check_surface`; lengths in the input unit (mm), volume mm^3, area mm^2."""

    n_vertices: int
    n_faces: int
    n_edges: int
    watertight: bool
    n_boundary_edges: int
    edge_manifold: bool
    n_nonmanifold_edges: int
    vertex_manifold: bool
    n_nonmanifold_vertices: int
    consistently_oriented: bool
    n_misoriented_edges: int
    outward: bool
    volume: float
    signed_volume: float
    area: float
    euler_characteristic: int
    genus: int | None
    genus_per_component: list[int] | None
    n_components: int
    n_degenerate_faces: int
    n_duplicate_vertices: int
    n_dangling_vertices: int
    n_self_intersecting_pairs: int
    n_sharp_folds: int
    fold_angle_deg: float
    reasons: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    simulation_ready: bool = False

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (plain Python types)."""
        return asdict(self)


def check_surface(vertices: np.ndarray, faces: np.ndarray, *, fold_angle_deg: float = 150.0,
                  degenerate_area_rel: float = 1e-10) -> SurfaceReport:
    """Check a triangle surface.

    vertices: (V, 3) float, any length unit (world mm in KidMesh).  faces: (F, 3) int indices.
    fold_angle_deg: an edge is a sharp fold when its two face normals turn by more than this.
    degenerate_area_rel: a face is degenerate when area <= degenerate_area_rel * (longest edge)^2.
    Raises InputError (and nothing else) on arrays of the wrong shape or of anything but real
    numbers, non-finite coordinates or bad indices.
    """
    v, f = _validated(vertices, faces)
    n_v, n_f = len(v), len(f)
    scale = float(np.linalg.norm(np.ptp(v, axis=0))) if n_v else 0.0

    referenced = np.zeros(n_v, dtype=bool)
    referenced[f.ravel()] = True
    n_dangling = int(n_v - referenced.sum())

    tri = v[f]                                            # (F, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    longest_sq = np.max(np.stack([np.sum((tri[:, (k + 1) % 3] - tri[:, k]) ** 2, axis=1)
                                  for k in range(3)], axis=1), axis=1) if n_f else np.zeros(0)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = repeated | (0.5 * double_area <= degenerate_area_rel * longest_sq)
    area = float(0.5 * double_area.sum())

    # Topology on the faces that have three distinct vertices.
    tf = f[~repeated]
    topo = _topology(tf, n_v)
    canonical = _duplicate_labels(v, scale)
    n_duplicates = int(n_v - len(np.unique(canonical)))

    # Enclosed volume per component (divergence theorem about the centroid, for round-off).
    centre = v[referenced].mean(axis=0) if referenced.any() else np.zeros(3)
    t = v[tf] - centre
    signed_tet = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0
    comp_of_face = topo["vertex_component"][tf[:, 0]] if len(tf) else np.zeros(0, dtype=np.int64)
    comp_volume = np.bincount(comp_of_face, weights=signed_tet, minlength=topo["n_components"])
    signed_volume = float(signed_tet.sum())
    closed_oriented = topo["watertight"] and topo["edge_manifold"] and topo["consistent"]
    outward = bool(closed_oriented and len(tf) > 0 and np.all(comp_volume > 0))

    genus_per = None
    if closed_oriented and topo["n_components"] > 0:
        genus_per = [int(g) for g in (2 - topo["chi_per_component"]) // 2]

    kept = np.flatnonzero(~repeated)                      # topology face index -> input face index
    fa, fb, aligned = topo["pair_faces"]
    n_folds = _sharp_folds(cross, degenerate, kept[fa], kept[fb], aligned, fold_angle_deg)
    n_intersections = len(_self_intersecting_pairs(v, f, canonical, degenerate, scale))

    report = SurfaceReport(
        n_vertices=n_v, n_faces=n_f, n_edges=topo["n_edges"],
        watertight=topo["watertight"], n_boundary_edges=topo["n_boundary_edges"],
        edge_manifold=topo["edge_manifold"], n_nonmanifold_edges=topo["n_nonmanifold_edges"],
        vertex_manifold=topo["n_nonmanifold_vertices"] == 0,
        n_nonmanifold_vertices=topo["n_nonmanifold_vertices"],
        consistently_oriented=topo["consistent"], n_misoriented_edges=topo["n_misoriented_edges"],
        outward=outward, volume=abs(signed_volume), signed_volume=signed_volume, area=area,
        euler_characteristic=topo["chi"],
        genus=None if genus_per is None else int(sum(genus_per)), genus_per_component=genus_per,
        n_components=topo["n_components"], n_degenerate_faces=int(degenerate.sum()),
        n_duplicate_vertices=n_duplicates, n_dangling_vertices=n_dangling,
        n_self_intersecting_pairs=n_intersections, n_sharp_folds=n_folds,
        fold_angle_deg=float(fold_angle_deg))
    report.reasons = _reasons(report)
    if n_dangling:
        report.notes.append(f"{_plural(n_dangling, 'vertex is', 'vertices are')} referenced by no face "
                            "(dangling; ignored by meshing)")
    report.simulation_ready = not report.reasons
    return report


# ----------------------------------------------------------------------------------------------
def _real_array(values: Any, what: str) -> np.ndarray:
    """`values` as an array of real numbers (integer or float dtype), or InputError."""
    try:
        arr = np.asarray(values)
    except (ValueError, TypeError) as err:       # ragged nested lists
        raise InputError(f"{what} must be a rectangular array of numbers ({str(err).splitlines()[0][:120]})") from None
    if arr.dtype.kind == "O":
        try:
            arr = arr.astype(np.float64)
        except (ValueError, TypeError):
            raise InputError(f"{what} must hold numbers, found other objects") from None
    if arr.dtype.kind not in "iuf":
        raise InputError(f"{what} must hold real numbers, found values of type {arr.dtype}")
    return arr


def _index(x: Any) -> str:
    return f"{x:.0f}" if abs(float(x)) < 1e12 else f"{float(x):.3g}"


def _validated(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = _real_array(vertices, "vertices")
    f = _real_array(faces, "faces")
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"vertices must be an (V, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"faces must be an (F, 3) array of triangles, got shape {f.shape}")
    if len(f) == 0:
        raise InputError("the surface has no faces")
    if f.dtype.kind == "f" and not (np.isfinite(f).all() and np.all(f == np.round(f))):
        raise InputError("face indices must be integers")
    if f.min() < 0 or f.max() >= len(v):            # compared before the cast: no wrap-around
        raise InputError(f"face indices must lie in [0, {len(v) - 1}], found {_index(f.min())}..{_index(f.max())}")
    v = v.astype(np.float64, copy=False)
    f = f.astype(np.int64, copy=False)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{int((~np.isfinite(v).all(axis=1)).sum())} vertices have NaN or infinite coordinates")
    with np.errstate(over="ignore", invalid="ignore"):
        extent = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
    if not extent <= _MAX_EXTENT:
        raise InputError(f"the vertices span {extent:.3g} length units, beyond {_MAX_EXTENT:.0e}: not a surface "
                         "in mm (the checks would overflow); check the units")
    return v, f


def _topology(tf: np.ndarray, n_v: int) -> dict[str, Any]:
    """Edges, boundary, manifoldness, orientation, components and Euler characteristic."""
    n_tf = len(tf)
    heads = tf.ravel()                                    # half-edge h = 3*face + k: tf[f,k] -> tf[f,k+1]
    tails = np.roll(tf, -1, axis=1).ravel()
    lo, hi = np.minimum(heads, tails), np.maximum(heads, tails)
    key = lo * n_v + hi
    edge_keys, edge_of_half, edge_count = np.unique(key, return_inverse=True, return_counts=True)
    n_edges = len(edge_keys)
    directed_count = np.unique(heads * n_v + tails, return_inverse=True, return_counts=True)
    same_direction = directed_count[2][directed_count[1]] > 1          # (3F,) half-edge repeated
    manifold_pair = edge_count[edge_of_half] == 2
    n_misoriented = int(np.unique(edge_of_half[same_direction & manifold_pair]).size)

    # Pair up the two half-edges of each two-face edge.
    order = np.argsort(edge_of_half, kind="stable")
    grouped_edge = edge_of_half[order]
    first_in_group = np.ones(len(grouped_edge), dtype=bool)
    first_in_group[1:] = grouped_edge[1:] != grouped_edge[:-1]
    start = order[first_in_group]
    two = edge_count == 2
    h1 = start[two]
    h2 = order[np.flatnonzero(first_in_group)[two] + 1]

    # Corner graph: corner 3f+k sits at vertex tf[f,k]; the two faces on an edge join the
    # corners they have at each end of that edge.  One corner-component per vertex = one fan.
    def corners(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return h, 3 * (h // 3) + (h % 3 + 1) % 3
    s1, e1 = corners(h1)
    s2, e2 = corners(h2)
    aligned = heads[h1] == heads[h2]
    link_a = np.where(aligned, s2, e2)
    link_b = np.where(aligned, e2, s2)
    rows = np.r_[s1, e1]
    cols = np.r_[link_a, link_b]
    n_corners = 3 * n_tf
    graph = sparse.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_corners, n_corners))
    _, corner_label = connected_components(graph, directed=False)
    vertex_label = np.unique(heads.astype(np.int64) * n_corners + corner_label)
    fans_per_vertex = np.bincount(vertex_label // n_corners, minlength=n_v)
    n_nonmanifold_vertices = int((fans_per_vertex > 1).sum())

    # Connected components of the surface (faces joined through shared vertices).
    vgraph = sparse.coo_matrix((np.ones(len(heads), dtype=np.int8), (heads, tails)), shape=(n_v, n_v))
    _, vlabel = connected_components(vgraph, directed=False)
    used = np.zeros(n_v, dtype=bool)
    used[heads] = True
    used_labels, vertex_component = np.unique(vlabel[used], return_inverse=True)
    comp = np.full(n_v, -1, dtype=np.int64)
    comp[used] = vertex_component
    n_components = len(used_labels)
    edge_vertex = (edge_keys // n_v).astype(np.int64)
    chi_c = (np.bincount(comp[used], minlength=n_components)
             - np.bincount(comp[edge_vertex], minlength=n_components)
             + np.bincount(comp[tf[:, 0]], minlength=n_components)) if n_tf else np.zeros(0, np.int64)
    return {
        "n_edges": int(n_edges),
        "n_boundary_edges": int((edge_count == 1).sum()),
        "n_nonmanifold_edges": int((edge_count > 2).sum()),
        "watertight": bool(n_tf > 0 and np.all(edge_count == 2)),
        "edge_manifold": bool(np.all(edge_count <= 2)),
        "consistent": n_misoriented == 0,
        "n_misoriented_edges": n_misoriented,
        "n_nonmanifold_vertices": n_nonmanifold_vertices,
        "n_components": int(n_components),
        "vertex_component": comp,
        "chi": int(used.sum() - n_edges + n_tf),
        "chi_per_component": chi_c.astype(np.int64),
        "pair_faces": (h1 // 3, h2 // 3, aligned),
    }


def _duplicate_labels(v: np.ndarray, scale: float) -> np.ndarray:
    """(V,) label per vertex; coincident vertices (within 1e-10 of the size) share a label."""
    n_v = len(v)
    if n_v < 2:
        return np.arange(n_v)
    if scale == 0.0:
        return np.zeros(n_v, dtype=np.int64)
    pairs = cKDTree(v).query_pairs(r=_DUPLICATE_REL * scale, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n_v)
    graph = sparse.coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])),
                              shape=(n_v, n_v))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def _sharp_folds(cross: np.ndarray, degenerate: np.ndarray, fa: np.ndarray, fb: np.ndarray,
                 aligned: np.ndarray, fold_angle_deg: float) -> int:
    """Edges of two consistently oriented, non-degenerate faces whose normals turn > the angle."""
    keep = ~aligned & ~degenerate[fa] & ~degenerate[fb]
    na = cross[fa[keep]]
    nb = cross[fb[keep]]
    cos_turn = np.einsum("ij,ij->i", na, nb) / (np.linalg.norm(na, axis=1) * np.linalg.norm(nb, axis=1))
    return int((cos_turn < np.cos(np.radians(fold_angle_deg))).sum())


# --- self-intersections ---------------------------------------------------------------------------
def self_intersecting_pairs(vertices: np.ndarray, faces: np.ndarray,
                            degenerate_area_rel: float = 1e-10) -> np.ndarray:
    """(K, 2) int64 indices (i < j) of the face pairs that intersect each other (the test that
    `check_surface` counts: exact, contact tolerance 1e-9 of the bounding-box diagonal;
    edge neighbours and contact at a shared vertex excluded; degenerate faces left out)."""
    v, f = _validated(vertices, faces)
    scale = float(np.linalg.norm(np.ptp(v, axis=0)))
    tri = v[f]
    double_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    longest_sq = np.max(np.sum((tri - np.roll(tri, 1, axis=1)) ** 2, axis=2), axis=1)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = repeated | (0.5 * double_area <= degenerate_area_rel * longest_sq)
    return _self_intersecting_pairs(v, f, _duplicate_labels(v, scale), degenerate, scale)


def _self_intersecting_pairs(v: np.ndarray, f: np.ndarray, canonical: np.ndarray,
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
    pad = _CONTACT_REL * scale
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
    """(M,) bool: do closed 2-D segments [p, q] and [u, w] meet (orientations within tol*length)?"""
    lpq = np.linalg.norm(q - p, axis=1)
    luw = np.linalg.norm(w - u, axis=1)
    o1 = _orient2d(p, q, u)
    o2 = _orient2d(p, q, w)
    o3 = _orient2d(u, w, p)
    o4 = _orient2d(u, w, q)
    for o, length in ((o1, lpq), (o2, lpq), (o3, luw), (o4, luw)):
        o[np.abs(o) <= tol * length] = 0.0
    proper = (o1 * o2 <= 0) & (o3 * o4 <= 0)
    collinear = (o1 == 0) & (o2 == 0)
    # Collinear: the segments meet iff their projections on the longer axis overlap.
    axis = np.argmax(np.abs(q - p) + np.abs(w - u), axis=1)
    r = np.arange(len(p))
    pa, qa, ua, wa = p[r, axis], q[r, axis], u[r, axis], w[r, axis]
    overlap = np.maximum(np.minimum(pa, qa), np.minimum(ua, wa)) <= np.minimum(np.maximum(pa, qa),
                                                                               np.maximum(ua, wa)) + tol
    return np.where(collinear, overlap, proper)


# --- reasons -------------------------------------------------------------------------------------
def _plural(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def _reasons(r: SurfaceReport) -> list[str]:
    out = []
    if not r.watertight:
        out.append(f"not watertight: {_plural(r.n_boundary_edges, 'edge is', 'edges are')} used by only one face "
                   f"(the surface has holes)" if r.n_boundary_edges else "not watertight")
    if not r.edge_manifold:
        out.append(f"not edge-manifold: {_plural(r.n_nonmanifold_edges, 'edge is', 'edges are')} shared by "
                   "more than two faces")
    if not r.vertex_manifold:
        out.append(f"not vertex-manifold: {_plural(r.n_nonmanifold_vertices, 'vertex joins', 'vertices join')} "
                   "several separate fans of faces")
    if not r.consistently_oriented:
        out.append(f"inconsistent orientation: {_plural(r.n_misoriented_edges, 'edge is', 'edges are')} "
                   "traversed in the same direction by both faces")
    elif r.watertight and r.edge_manifold and not r.outward:
        out.append(f"oriented inward: a component encloses a negative signed volume "
                   f"(total {r.signed_volume:.6g}); normals must point out")
    if r.n_components != 1:
        out.append(f"{_plural(r.n_components, 'connected component', 'connected components')}; exactly one is required")
    if r.genus is not None and r.genus != 0:
        out.append(f"genus {r.genus} (Euler characteristic {r.euler_characteristic}): handles or tunnels; "
                   "a genus-0 surface is required")
    if r.n_degenerate_faces:
        out.append(f"{_plural(r.n_degenerate_faces, 'degenerate face', 'degenerate faces')} "
                   "(zero area or repeated vertex)")
    if r.n_duplicate_vertices:
        out.append(f"{_plural(r.n_duplicate_vertices, 'duplicate vertex', 'duplicate vertices')} "
                   "at the position of another vertex")
    if r.n_self_intersecting_pairs:
        out.append(f"{_plural(r.n_self_intersecting_pairs, 'pair', 'pairs')} of faces intersect each other")
    if r.n_sharp_folds:
        out.append(f"{_plural(r.n_sharp_folds, 'sharp fold', 'sharp folds')}: adjacent faces whose normals "
                   f"turn by more than {r.fold_angle_deg:g} degrees")
    return out
