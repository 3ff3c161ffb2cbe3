"""Reconstruction metrics of the KidMesh paper (section IV), all distances in mm.

Surfaces are `(vertices (V, 3) float mm, faces (F, 3) int)` pairs (a `kidmesh.surface_io.Surface`
is one).  Masks are (I, J, K) arrays with a (4, 4) voxel-index -> world-mm affine.

  surface_distances   ASSD, HD, HD95 between two surfaces from dense area-weighted samples and
                      exact point-to-triangle distances ("mesh" metrics)
  p2sd                mean distance from the predicted mesh's vertices to the reference surface
  fraction_beyond     share of predicted vertices farther than 3.2 / 6.4 mm from the reference
  outer_distances     ASSD, HD, HD95 against the voxel boundary points of a reference mask
                      (centres of mask voxels with a background 6-neighbour: "outer" metrics)
  rasterize           closed surface -> voxel mask by an exact inside test at voxel centres
  dice, jaccard       overlap of two masks
  surface_report      all of the above plus the validity counts of `check_surface`

Sampling error: with n samples on a surface of area A, sample spacing is about sqrt(A / n);
ASSD converges as the mean of a smooth function (error far below the spacing), HD and HD95
may be underestimated by at most the sample spacing times the local slope of the distance.
"""
from __future__ import annotations

import itertools
from typing import Any, Sequence

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from foundation.errors import InputError
from foundation.surface_validity import check_surface

DEFAULT_SAMPLES = 50_000
DEFAULT_THRESHOLDS_MM = (3.2, 6.4)
_POINT_TRIANGLE_BATCH = 2_000_000     # point-triangle evaluations per vectorised batch

SurfaceLike = Sequence[np.ndarray]


def _arrays(surface: SurfaceLike, name: str = "surface") -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(surface[0], dtype=np.float64)
    f = np.asarray(surface[1], dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"{name}: expected vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"{name}: face indices out of range")
    if not np.isfinite(v).all():
        raise InputError(f"{name}: vertices with NaN or infinite coordinates")
    return v, f


# --- sampling and point-to-surface distance ----------------------------------------------------
def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n points uniformly distributed by area -> (points (n, 3) mm, face index (n,)); seeded."""
    v, f = _arrays((vertices, faces))
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        raise InputError("cannot sample a surface of zero area")
    rng = np.random.default_rng(seed)
    face = np.searchsorted(np.cumsum(area) / total, rng.random(n), side="right").clip(0, len(f) - 1)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    # Uniform on a triangle: (1 - sqrt r1) a + sqrt r1 (1 - r2) b + sqrt r1 r2 c
    pts = ((1 - s)[:, None] * tri[face, 0] + (s * (1 - r2))[:, None] * tri[face, 1]
           + (s * r2)[:, None] * tri[face, 2])
    return pts, face


def _closest_on_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    denom = np.einsum("...i,...i->...", ab, ab)
    t = np.einsum("...i,...i->...", p - a, ab) / np.where(denom > 0, denom, 1.0)
    return a + np.clip(t, 0.0, 1.0)[..., None] * ab


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, ab: np.ndarray, ac: np.ndarray) -> np.ndarray:
    """(M, 3) closest point of triangle m (corner a, edges ab = b - a, ac = c - a; all (M, 3))
    to point p[m].  Voronoi-region classification (Ericson, Real-Time Collision Detection 5.1.5);
    zero-area triangles fall back to the nearest of their three edges."""
    ap = p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = ap - ab
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = ap - ac
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        region = [(d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (vc <= 0) & (d1 >= 0) & (d3 <= 0),
                  (d6 >= 0) & (d5 <= d6), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
                  (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)]
        v = np.select(region, [0.0, 1.0, t_ab, 0.0, 0.0, 1.0 - t_bc], vb / denom)
        w = np.select(region, [0.0, 0.0, 0.0, 1.0, t_ac, t_bc], vc / denom)
    q = a + v[:, None] * ab + w[:, None] * ac
    bad = ~np.isfinite(q).all(axis=1)
    if bad.any():                                          # degenerate triangles only
        pb, ab_, b_, c_ = p[bad], a[bad], a[bad] + ab[bad], a[bad] + ac[bad]
        cands = np.stack([_closest_on_segments(pb, ab_, b_), _closest_on_segments(pb, b_, c_),
                          _closest_on_segments(pb, c_, ab_)], axis=1)
        pick = np.argmin(((cands - pb[:, None]) ** 2).sum(-1), axis=1)
        q[bad] = cands[np.arange(len(pick)), pick]
    return q


class TriangleDistance:
    """Exact distance from points to a triangle surface, reusable for many queries.

    The triangle of the nearest centroid gives an upper bound u on each point's distance; a
    triangle can only be closer if its centroid lies within u + R_f of the point (R_f: its
    centroid-to-corner radius), so the KD-tree ball of radius u + max R_f, filtered by each R_f,
    holds every candidate, and all candidates are evaluated exactly (vectorised, in batches).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        v, f = _arrays((vertices, faces))
        tri = v[f]
        self.a = np.ascontiguousarray(tri[:, 0])
        self.ab = np.ascontiguousarray(tri[:, 1] - tri[:, 0])
        self.ac = np.ascontiguousarray(tri[:, 2] - tri[:, 0])
        self.centroid = tri.mean(axis=1)
        self.radius = np.sqrt(((tri - self.centroid[:, None]) ** 2).sum(-1)).max(axis=1)
        self.r_max = float(self.radius.max())
        self.tree = cKDTree(self.centroid)

    def _closest(self, p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = closest_point_on_triangles(p, self.a[tri], self.ab[tri], self.ac[tri])
        return q, ((q - p) ** 2).sum(axis=1)

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (N, 3) mm -> (distance (N,) mm, closest point (N, 3), face index (N,))."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        _, face = self.tree.query(pts)
        closest, d2 = self._closest(pts, face)
        reach = np.sqrt(d2) + self.r_max
        reach = reach * (1 + 1e-12) + 1e-12
        n_cand = self.tree.query_ball_point(pts, reach, return_length=True)
        batch_of = (np.cumsum(n_cand) - 1) // _POINT_TRIANGLE_BATCH
        for sel in np.split(np.arange(len(pts)), np.flatnonzero(np.diff(batch_of)) + 1):
            if len(sel):
                self._refine(pts, sel, reach[sel], d2, closest, face)
        return np.sqrt(d2), closest, face

    def _refine(self, pts, sel, reach, d2, closest, face) -> None:
        lists = self.tree.query_ball_point(pts[sel], reach, return_sorted=False)
        counts = np.fromiter((len(c) for c in lists), dtype=np.int64, count=len(sel))
        cand = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(counts.sum()))
        owner = np.repeat(sel, counts)
        # keep triangles that could beat the current best: |p - c_f| - R_f <= current distance
        gap = np.sqrt(((pts[owner] - self.centroid[cand]) ** 2).sum(axis=1)) - self.radius[cand]
        keep = gap <= np.sqrt(d2[owner]) * (1 + 1e-12) + 1e-12
        cand, owner = cand[keep], owner[keep]
        if len(cand) == 0:
            return
        q, dd = self._closest(pts[owner], cand)
        order = np.lexsort((dd, owner))                       # per owner, smallest first
        first = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
        o = owner[first]
        better = dd[first] < d2[o]
        o, first = o[better], first[better]
        d2[o] = dd[first]
        closest[o] = q[first]
        face[o] = cand[first]


def point_to_surface(points: np.ndarray, surface: SurfaceLike) -> np.ndarray:
    """(N,) exact distances in mm from points (N, 3) to the triangle surface."""
    return TriangleDistance(*_arrays(surface))(points)[0]


# --- mesh metrics --------------------------------------------------------------------------------
def _symmetric(d_pr: np.ndarray, d_rp: np.ndarray) -> dict[str, float]:
    both = np.concatenate([d_pr, d_rp])
    return {"assd": float(both.mean()), "hd": float(both.max()), "hd95": float(np.percentile(both, 95)),
            "mean_pred_to_ref": float(d_pr.mean()), "mean_ref_to_pred": float(d_rp.mean())}


def surface_distances(pred: SurfaceLike, ref: SurfaceLike, n_samples: int = DEFAULT_SAMPLES,
                      seed: int = 0) -> dict[str, float]:
    """ASSD, HD, HD95 (mm) between two surfaces.

    n_samples area-weighted points on each surface (seeded), exact distance to the other.
    ASSD = mean of all 2n distances; HD = their maximum; HD95 = their 95th percentile.
    """
    pv, pf = _arrays(pred, "pred")
    rv, rf = _arrays(ref, "ref")
    sp, _ = sample_surface(pv, pf, n_samples, seed)
    sr, _ = sample_surface(rv, rf, n_samples, seed + 1)
    d_pr = TriangleDistance(rv, rf)(sp)[0]
    d_rp = TriangleDistance(pv, pf)(sr)[0]
    return _symmetric(d_pr, d_rp)


def p2sd(pred: SurfaceLike, ref: SurfaceLike) -> float:
    """Mean distance (mm) from the predicted mesh's vertices to the reference surface."""
    pv, _ = _arrays(pred, "pred")
    return float(point_to_surface(pv, ref).mean())


def fraction_beyond(pred: SurfaceLike, ref: SurfaceLike,
                    thresholds: Sequence[float] = DEFAULT_THRESHOLDS_MM) -> dict[float, float]:
    """{threshold mm: share of predicted vertices farther than it from the reference surface}."""
    pv, _ = _arrays(pred, "pred")
    d = point_to_surface(pv, ref)
    return {float(t): float((d > t).mean()) for t in thresholds}


# --- outer (voxel boundary) metrics -------------------------------------------------------------
def _check_mask(mask: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(mask)
    a = np.asarray(affine, dtype=np.float64)
    if m.ndim != 3:
        raise InputError(f"the mask must be 3-D, got shape {m.shape}")
    if a.shape != (4, 4) or not np.isfinite(a).all() or abs(np.linalg.det(a[:3, :3])) == 0:
        raise InputError("the mask affine must be a finite, invertible (4, 4) matrix")
    return m.astype(bool), a


def boundary_points(mask: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """(N, 3) world mm: centres of mask voxels with at least one background 6-neighbour
    (outside the array counts as background)."""
    m, a = _check_mask(mask, affine)
    inner = ndimage.binary_erosion(m, structure=ndimage.generate_binary_structure(3, 1), border_value=0)
    ijk = np.argwhere(m & ~inner).astype(np.float64)
    return ijk @ a[:3, :3].T + a[:3, 3]


def outer_distances(pred: SurfaceLike, mask: np.ndarray, affine: np.ndarray,
                    n_samples: int = DEFAULT_SAMPLES, seed: int = 0) -> dict[str, float]:
    """ASSD, HD, HD95 (mm) between the predicted surface and the mask's boundary points
    (samples of pred -> nearest boundary point; boundary points -> pred surface, exact).
    Keys: assd_outer, hd_outer, hd95_outer, mean_pred_to_boundary, mean_boundary_to_pred."""
    pv, pf = _arrays(pred, "pred")
    pts = boundary_points(mask, affine)
    if len(pts) == 0:
        raise InputError("the reference mask is empty: no boundary points")
    sp, _ = sample_surface(pv, pf, n_samples, seed)
    d_pr = cKDTree(pts).query(sp)[0]
    d_rp = TriangleDistance(pv, pf)(pts)[0]
    out = _symmetric(d_pr, d_rp)
    return {"assd_outer": out["assd"], "hd_outer": out["hd"], "hd95_outer": out["hd95"],
            "mean_pred_to_boundary": out["mean_pred_to_ref"], "mean_boundary_to_pred": out["mean_ref_to_pred"]}


def assd_outer(pred: SurfaceLike, mask: np.ndarray, affine: np.ndarray, **kw: Any) -> float:
    """ASSD (mm) against the voxel boundary points of `mask` (see `outer_distances`)."""
    return outer_distances(pred, mask, affine, **kw)["assd_outer"]


def hd_outer(pred: SurfaceLike, mask: np.ndarray, affine: np.ndarray, **kw: Any) -> float:
    """Hausdorff distance (mm) against the voxel boundary points of `mask`."""
    return outer_distances(pred, mask, affine, **kw)["hd_outer"]


# --- rasterisation and overlap ------------------------------------------------------------------
def rasterize(vertices: np.ndarray, faces: np.ndarray, shape: Sequence[int], affine: np.ndarray) -> np.ndarray:
    """Closed surface -> (I, J, K) uint8 mask: 1 where the voxel centre lies inside.

    Ray parity along the third array axis through every voxel centre, with exact ray-triangle
    hits.  Points on a projected edge or vertex are given to exactly one triangle by the
    top-left rule on edge functions evaluated in a canonical vertex order (bitwise the same for
    both faces of an edge), so shared edges are never counted twice or missed.  The surface must
    be closed (watertight); orientation does not matter.  Raises InputError otherwise.
    """
    v, f = _arrays((vertices, faces))
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise InputError(f"the grid shape must be 3 positive integers, got {shape}")
    _, a = _check_mask(np.zeros((1, 1, 1)), affine)
    report_edges = _boundary_edge_count(f)
    if report_edges:
        raise InputError(f"cannot rasterize an open surface: {report_edges} edges bound an odd number of "
                         "faces (holes)")
    inv = np.linalg.inv(a)
    q = v @ inv[:3, :3].T + inv[:3, 3]                    # continuous voxel indices
    n_i, n_j, n_k = shape
    counts = np.zeros(n_i * n_j * (n_k + 1), dtype=np.int64)
    x, y = q[:, 0], q[:, 1]
    lo_i = np.ceil(np.min(x[f], axis=1)).clip(0, n_i).astype(np.int64)
    hi_i = np.floor(np.max(x[f], axis=1)).clip(-1, n_i - 1).astype(np.int64)
    lo_j = np.ceil(np.min(y[f], axis=1)).clip(0, n_j).astype(np.int64)
    hi_j = np.floor(np.max(y[f], axis=1)).clip(-1, n_j - 1).astype(np.int64)
    ni = np.maximum(hi_i - lo_i + 1, 0)
    nj = np.maximum(hi_j - lo_j + 1, 0)
    per = ni * nj
    keep = np.flatnonzero(per > 0)
    # Batches of triangles whose column counts sum to a bounded number of evaluations.
    batch_of = (np.cumsum(per[keep]) - 1) // _POINT_TRIANGLE_BATCH
    for sel in np.split(keep, np.flatnonzero(np.diff(batch_of)) + 1):
        if len(sel):
            _rasterize_batch(q, f[sel], lo_i[sel], lo_j[sel], ni[sel], per[sel], shape, counts)
    crossings = counts.reshape(n_i, n_j, n_k + 1)[:, :, :n_k].astype(np.uint8)
    # parity of the number of crossings below each voxel centre (uint8 wrap keeps parity)
    return (np.cumsum(crossings, axis=2, dtype=np.uint8) & 1).astype(np.uint8)


def _boundary_edge_count(f: np.ndarray) -> int:
    e = np.sort(np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    _, count = np.unique(e[:, 0] * (f.max() + 1) + e[:, 1], return_counts=True)
    return int((count % 2 == 1).sum())


def _rasterize_batch(q, f, lo_i, lo_j, ni, per, shape, counts) -> None:
    n_i, n_j, n_k = shape
    tri = np.repeat(np.arange(len(f)), per)
    local = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)
    ci = lo_i[tri] + local % ni[tri]
    cj = lo_j[tri] + local // ni[tri]
    px, py = ci.astype(np.float64), cj.astype(np.float64)
    ft = f[tri]
    g = np.empty((len(tri), 3))
    owned = np.ones(len(tri), dtype=bool)
    p0, p1, p2 = q[ft[:, 0]], q[ft[:, 1]], q[ft[:, 2]]
    sigma = np.sign((p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0]))
    for k in range(3):
        u, w = ft[:, k], ft[:, (k + 1) % 3]
        s = np.where(u < w, 1.0, -1.0)
        lo, hi = np.minimum(u, w), np.maximum(u, w)
        ax, ay, bx, by = q[lo, 0], q[lo, 1], q[hi, 0], q[hi, 1]
        e = (bx - ax) * (py - ay) - (by - ay) * (px - ax)   # canonical edge function
        sign = sigma * s
        g[:, k] = sign * e
        dx, dy = sign * (bx - ax), sign * (by - ay)         # edge direction, triangle made CCW
        top_left = (dy < 0) | ((dy == 0) & (dx < 0))
        owned &= (g[:, k] > 0) | ((g[:, k] == 0) & top_left)
    owned &= sigma != 0
    total = g.sum(axis=1)
    owned &= total > 0
    lam = g[owned] / total[owned, None]                     # lam[:, k]: weight of vertex (k+2) % 3
    depth = lam[:, 0] * q[ft[owned, 2], 2] + lam[:, 1] * q[ft[owned, 0], 2] + lam[:, 2] * q[ft[owned, 1], 2]
    first_above = (np.floor(depth) + 1).clip(0, n_k).astype(np.int64)
    column = ci[owned] * n_j + cj[owned]
    counts += np.bincount(column * (n_k + 1) + first_above, minlength=len(counts))


def _same_shape(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a).astype(bool), np.asarray(b).astype(bool)
    if a.shape != b.shape:
        raise InputError(f"masks of different shapes {a.shape} and {b.shape} cannot be compared")
    return a, b


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """2|A n B| / (|A| + |B|) of two masks of the same shape (1.0 when both are empty)."""
    a, b = _same_shape(a, b)
    total = int(a.sum()) + int(b.sum())
    return 1.0 if total == 0 else 2.0 * int(np.count_nonzero(a & b)) / total


def jaccard(a: np.ndarray, b: np.ndarray) -> float:
    """|A n B| / |A u B| of two masks of the same shape (1.0 when both are empty)."""
    a, b = _same_shape(a, b)
    union = int(np.count_nonzero(a | b))
    return 1.0 if union == 0 else int(np.count_nonzero(a & b)) / union


# --- everything at once --------------------------------------------------------------------------
def surface_report(pred: SurfaceLike, ref: SurfaceLike | None = None, mask: np.ndarray | None = None,
                   affine: np.ndarray | None = None, thresholds: Sequence[float] = DEFAULT_THRESHOLDS_MM,
                   n_samples: int = DEFAULT_SAMPLES, seed: int = 0) -> dict[str, Any]:
    """The paper's evaluation of one predicted surface (mm), JSON-ready.

    Always: `validity` (the `check_surface` record) and the paper's validity counts
    (`watertight`, `n_self_intersecting_pairs`, `euler_characteristic`).
    With `ref` (a surface): ASSD/HD/HD95 "mesh", P2SD and the fractions of predicted vertices
    beyond each threshold.  With `mask` and `affine`: ASSD/HD/HD95 "outer", Dice and Jaccard of
    the rasterised prediction (null, with `dice_note`, when the prediction is not closed).
    """
    pv, pf = _arrays(pred, "pred")
    checks = check_surface(pv, pf)
    out: dict[str, Any] = {
        "units": "mm",
        "n_samples": int(n_samples), "seed": int(seed),
        "watertight": checks.watertight,
        "n_self_intersecting_pairs": checks.n_self_intersecting_pairs,
        "euler_characteristic": checks.euler_characteristic,
        "simulation_ready": checks.simulation_ready,
    }
    if ref is not None:
        rv, rf = _arrays(ref, "ref")
        mesh = surface_distances((pv, pf), (rv, rf), n_samples, seed)
        out.update({"assd_mesh": mesh["assd"], "hd_mesh": mesh["hd"], "hd95_mesh": mesh["hd95"],
                    "mean_pred_to_ref": mesh["mean_pred_to_ref"], "mean_ref_to_pred": mesh["mean_ref_to_pred"]})
        d_vert = point_to_surface(pv, (rv, rf))
        out["p2sd"] = float(d_vert.mean())
        for t in thresholds:
            out[f"fraction_vertices_beyond_{t:g}mm"] = float((d_vert > t).mean())
    if mask is not None:
        if affine is None:
            raise InputError("a mask needs its voxel-to-world affine")
        m, a = _check_mask(mask, affine)
        out.update(outer_distances((pv, pf), m, a, n_samples, seed))
        if checks.watertight:
            raster = rasterize(pv, pf, m.shape, a)
            out["dice"] = dice(raster, m)
            out["jaccard"] = jaccard(raster, m)
        else:
            out["dice"] = out["jaccard"] = None
            out["dice_note"] = "the predicted surface is not closed, so it has no inside to rasterise"
    out["validity"] = checks.to_dict()
    return out
