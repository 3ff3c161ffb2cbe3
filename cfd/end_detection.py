"""Where the flow enters and leaves: tube ends of the lumen, their radii, and their roles.

Method: the closed surface is rasterised (ray parity, `cfd.lumen.voxelize_closed`) at a
spacing of about 1/160 of its size (0.2-0.5 mm), thinned to a curve skeleton
(`skimage.morphology.skeletonize`, Lee 1994), and the skeleton is read as a graph whose
degree-1 voxels are the ends and whose distance-transform values are the local radius. Where
the tube ends found are thin for that spacing (fewer than three voxels across their median
radius), the whole extraction is repeated at the spacing that gives three (at least 0.2 mm):
thinning leaves no branch to a bulb on a short neck at the side of a tube only two voxels wide
(a minor calyx branching just below its bulb). The finer result is used only if it keeps every
end of the first, because thinning can drop a whole branch at one grid alignment. Every
skeleton end is a candidate, with a score (`TubeEnd.score`): how far it reaches beyond its
parent body in radii of its tube, the larger of two readings: its route to the pelvis outside
the pelvis body (the pelvis' inscribed sphere and whatever joins it at least 0.6 of its radius
wide), and its terminal branch beyond its first junction's inscribed ball (a tube as wide as
the pelvis counts there). A candidate scoring at least
`min_tube_radii` is a flow boundary unless it is a spur that thinning leaves on a bulge: its
tip ball lies inside the ball of the junction where its route meets a deeper boundary's.
Scoring from the pelvis rather than from the end's first junction keeps the calyces whose ends
are cups or clubs on short minor calyces (two minors branch a few millimetres below their
bulbs, so neither branch is long beyond that junction), and the ball test keeps two such
neighbours apart (each bulb is wider than the junction between them). Thinning stops a tube's
skeleton short of its wall (one to three radii); a ray from each tube end along its tangent
measures how far the wall lies beyond (`TubeEnd.extension_mm`), so that cuts can be placed from
the wall rather than from the skeleton's end.

Anatomy: the pelvis is the widest part (largest inscribed sphere). The outlet is the end of
the longest unbranched tube leaving the collecting system (the ureter): among the ends
narrower than the pelvis, the largest tube length (the terminal branch's length outside its
parent body). Path length from the pelvis is not used: in a small, post-operative pelvis the
calyces of a long kidney reach farther from it than a short imaged ureter, but each calyx
branches off an infundibulum after a few millimetres. Two candidates of similar tube length
(within 15 %) and radius (within 33 %) are ambiguous, and a longest tube shorter than four
of its radii is no ureter (a reconstruction that lost it at a narrow junction):
ComputationError lists the candidates so that the user can pass landmarks. The other tube ends are the inlets (calyces), or with
`single_inlet` the widest calyx only, or, when there is no calyx, a cut through the pelvis
opposite the ureteropelvic junction.
All coordinates and lengths are world millimetres.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.morphology import skeletonize

from cfd.lumen import voxelize_closed
from foundation.errors import ComputationError, InputError

MAX_VOXELS = 40_000_000
# a route point at least this fraction of the pelvis' radius wide still belongs to the pelvis body
BODY_FRACTION = 0.6
# thinning drops the side branch of a bulb on a tube only a few voxels wide (a minor calyx on a
# short neck): the centerline is extracted again with this many voxels across the tube ends'
# median radius, when that is finer than RESAMPLE_BELOW of the first spacing
TUBE_VOXELS = 3.0
RESAMPLE_BELOW = 0.9
MIN_SPACING_MM = 0.2


@dataclass
class TubeEnd:
    """One end of the centerline. `points` (k, 3) mm run from the tip along the skeleton to the
    pelvis, with arc length `arc_mm` (k,) from the tip and local lumen radius `radii_mm` (k,);
    the terminal branch (the tube itself) is the part with arc below `length_mm` plus the
    parent's radius. Thinning stops the skeleton about a radius short of the wall:
    `extension_mm` is how far the surface lies beyond the skeleton tip along its tangent (0
    when unknown), and negative distances of `frame_at` reach out there."""

    tip: np.ndarray
    radius_mm: float
    length_mm: float
    path_length_mm: float
    points: np.ndarray
    arc_mm: np.ndarray
    radii_mm: np.ndarray
    significant: bool
    extension_mm: float = 0.0
    protrusion_mm: float = 0.0
    score: float = 0.0
    spur_of: np.ndarray | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"tip_mm": [round(float(c), 3) for c in self.tip],
                "radius_mm": round(self.radius_mm, 3), "tube_length_mm": round(self.length_mm, 3),
                "path_length_from_pelvis_mm": round(self.path_length_mm, 3),
                "tip_extension_mm": round(self.extension_mm, 3),
                "protrusion_mm": round(self.protrusion_mm, 3), "score": round(self.score, 3)}

    def candidate_dict(self) -> dict[str, Any]:
        """The end as a candidate: its record, whether it is a flow boundary, and for a
        thinning spur the tip (mm) of the end whose junction ball holds it."""
        spur = None if self.spur_of is None else [round(float(c), 3) for c in self.spur_of]
        return {**self.as_dict(), "significant": self.significant, "spur_of_tip_mm": spur}

    def frame_at(self, distance_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """(point, unit tangent pointing towards the tip) of the centerline `distance_mm` in
        from the skeleton tip; the tangent is the principal axis of the centerline within a
        radius. A negative distance gives the point that far beyond the tip along the tip's
        tangent (the centerline extended towards the wall), with that tangent."""
        if distance_mm < 0:
            tip, axis = self.frame_at(0.0)
            return tip - float(distance_mm) * axis, axis
        distance_mm = float(np.clip(distance_mm, 0.0, self.arc_mm[-1]))
        i = int(np.argmin(np.abs(self.arc_mm - distance_mm)))
        step = 2.5 * float(np.median(np.diff(self.arc_mm))) if len(self.arc_mm) > 1 else 1.0
        window = max(self.radius_mm, float(self.radii_mm[i]), step)
        near = np.abs(self.arc_mm - distance_mm) <= window
        pts = self.points[near]
        if len(pts) < 3:
            pts = self.points[: max(3, i + 2)]
        centred = pts - pts.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        axis = vt[0]
        towards_tip = self.points[0] - self.points[min(i + 2, len(self.points) - 1)] if i == 0 \
            else self.points[0] - self.points[i]
        if np.dot(towards_tip, axis) < 0:
            axis = -axis
        return self.points[i].copy(), axis / np.linalg.norm(axis)


@dataclass
class Centerline:
    """Skeleton summary of a lumen; `ends` sorted by decreasing path length from the pelvis."""

    ends: list[TubeEnd]
    pelvis_centre: np.ndarray
    pelvis_radius_mm: float
    spacing_mm: float
    n_skeleton_voxels: int
    diagnostics: dict[str, Any] = field(default_factory=dict)

    @property
    def tube_ends(self) -> list[TubeEnd]:
        return [e for e in self.ends if e.significant]


def auto_spacing(vertices: np.ndarray) -> float:
    extent = float(np.max(np.ptp(vertices, axis=0)))
    return _within_voxel_budget(vertices, float(np.clip(extent / 160.0, 0.2, 0.5)))


def _within_voxel_budget(vertices: np.ndarray, spacing: float) -> float:
    """`spacing` (mm), coarsened where the surface's box would need more than MAX_VOXELS voxels."""
    volume = np.prod(np.ptp(vertices, axis=0) / spacing + 8)
    if volume > MAX_VOXELS:
        spacing *= (volume / MAX_VOXELS) ** (1 / 3)
    return float(spacing)


def _skeleton_graph(skeleton: np.ndarray) -> tuple[np.ndarray, coo_matrix]:
    """Voxel indices (n, 3) of the skeleton and its 26-neighbour graph (edge length in voxels)."""
    idx = np.argwhere(skeleton)
    lookup = np.full(np.array(skeleton.shape) + 2, -1, dtype=np.int64)
    lookup[idx[:, 0] + 1, idx[:, 1] + 1, idx[:, 2] + 1] = np.arange(len(idx))
    offsets = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) > (0, 0, 0)])
    rows, cols, lengths = [], [], []
    for off in offsets:  # 13 half-neighbourhood offsets, vectorised over voxels
        nb = lookup[idx[:, 0] + 1 + off[0], idx[:, 1] + 1 + off[1], idx[:, 2] + 1 + off[2]]
        ok = nb >= 0
        rows.append(np.flatnonzero(ok))
        cols.append(nb[ok])
        lengths.append(np.full(int(ok.sum()), np.linalg.norm(off)))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(lengths)
    graph = coo_matrix((np.r_[w, w], (np.r_[r, c], np.r_[c, r])), shape=(len(idx), len(idx)))
    return idx, graph.tocsr()


def extract_centerline(vertices: np.ndarray, faces: np.ndarray, spacing_mm: float | None = None,
                       min_tube_radii: float = 2.5) -> Centerline:
    """Centerline ends of a closed, outward-oriented surface (mm). See the module docstring.

    Thinning a very symmetric shape can collapse its skeleton to a few voxels at one grid
    alignment; when no tube end is found the rasterisation is repeated at four other spacings
    (x1.13, x0.89, x1.27, x0.79) before concluding that the lumen has no tubular end."""
    base = auto_spacing(vertices) if spacing_mm is None else float(spacing_mm)
    result = _centerline_retrying(vertices, faces, base, min_tube_radii)
    if spacing_mm is not None or not result.tube_ends:
        return result
    finer = fine_spacing(vertices, result)
    if finer >= RESAMPLE_BELOW * result.spacing_mm:
        return result
    result.diagnostics["finer_spacing_tried_mm"] = []
    for factor in (1.0, 1.13):  # thinning can drop a whole branch at one grid alignment
        spacing = min(finer * factor, result.spacing_mm)
        result.diagnostics["finer_spacing_tried_mm"].append(round(spacing, 4))
        try:
            refined = _centerline_at(vertices, faces, spacing, min_tube_radii)
        except ComputationError:
            continue
        if _keeps_every_end(refined, result):
            refined.diagnostics["first_spacing_mm"] = round(result.spacing_mm, 4)
            refined.diagnostics["finer_spacing_tried_mm"] = result.diagnostics["finer_spacing_tried_mm"]
            return refined
    return result


def _keeps_every_end(refined: Centerline, first: Centerline) -> bool:
    """Whether every tube end of `first` has one of `refined` within max(3 mm, 2 radii)."""
    tips = np.array([e.tip for e in refined.tube_ends]).reshape(-1, 3)
    return len(tips) > 0 and all(
        float(np.min(np.linalg.norm(tips - e.tip, axis=1))) <= max(3.0, 2.0 * e.radius_mm)
        for e in first.tube_ends)


def fine_spacing(vertices: np.ndarray, centerline: Centerline) -> float:
    """Spacing (mm) that puts TUBE_VOXELS voxels across the median radius of the tube ends
    found at the first spacing, within [MIN_SPACING_MM, that spacing] and the voxel budget."""
    typical = float(np.median([e.radius_mm for e in centerline.tube_ends]))
    spacing = _within_voxel_budget(vertices, max(typical / TUBE_VOXELS, MIN_SPACING_MM))
    return min(spacing, centerline.spacing_mm)


def _centerline_retrying(vertices: np.ndarray, faces: np.ndarray, base: float,
                         min_tube_radii: float) -> Centerline:
    result = None
    factors = (1.0, 1.13, 0.89, 1.27, 0.79)
    for factor in factors:
        try:
            result = _centerline_at(vertices, faces, base * factor, min_tube_radii)
        except ComputationError:
            if factor == factors[-1] and result is None:
                raise
            continue
        if result.tube_ends:
            return result
    return result


def _centerline_at(vertices: np.ndarray, faces: np.ndarray, spacing: float,
                   min_tube_radii: float) -> Centerline:
    mask, grid = voxelize_closed(vertices, faces, spacing)
    labels, count = ndimage.label(mask)
    if count == 0:
        raise ComputationError(f"the surface encloses no voxel at {spacing:.3g} mm spacing")
    if count > 1:
        sizes = ndimage.sum_labels(mask, labels, index=np.arange(1, count + 1))
        mask = labels == 1 + int(np.argmax(sizes))
    edt = ndimage.distance_transform_edt(mask) * spacing
    skeleton = skeletonize(mask).astype(bool)
    idx, graph = _skeleton_graph(skeleton)
    if len(idx) < 2:
        raise ComputationError("the lumen has no centerline (it is a blob without tubes: no inlet "
                               "or outlet can be placed; pass a surface with tubular ends)")
    n_comp, comp = connected_components(graph, directed=False)
    if n_comp > 1:
        main = np.argmax(np.bincount(comp))
        keep = np.flatnonzero(comp == main)
        idx = idx[keep]
        graph = graph[keep][:, keep]
    # local radius: the distance transform at the voxel centre overestimates by half a voxel
    radius = np.maximum(edt[idx[:, 0], idx[:, 1], idx[:, 2]] - 0.5 * spacing, 0.5 * spacing)
    points = grid.centres(idx)
    degree = np.diff(graph.indptr)
    # the pelvis: the largest inscribed sphere of the lumen (thinning need not pass its centre);
    # path lengths are measured from the skeleton voxel nearest to it
    peak = np.unravel_index(int(np.argmax(edt)), edt.shape)
    pelvis_centre = grid.centres(np.array(peak)[None])[0]
    pelvis_radius = float(edt[peak] - 0.5 * spacing)
    pelvis = int(np.argmin(np.linalg.norm(points - pelvis_centre, axis=1)))
    path, predecessor = dijkstra(graph, directed=False, indices=pelvis, return_predecessors=True)
    path = path * spacing

    junction = degree >= 3
    tips = np.flatnonzero(degree == 1)
    # branches: the skeleton without its junction voxels
    keep = np.flatnonzero(~junction)
    sub = graph[keep][:, keep]
    _, branch_of = connected_components(sub, directed=False)
    branch = np.full(len(idx), -1)
    branch[keep] = branch_of
    ends, routes, beyond = [], [], []
    for tip in tips:  # one iteration per skeleton end (a handful), not per voxel
        members = np.flatnonzero(branch == branch[tip])
        local = graph[members][:, members]
        arc = dijkstra(local, directed=False, indices=int(np.flatnonzero(members == tip)[0])) * spacing
        order = np.argsort(arc)
        members, arc = members[order], arc[order]
        neighbours = graph[members].indices
        joints = np.unique(neighbours[junction[neighbours]])
        if len(joints):
            joint = joints[np.argmax(radius[joints])]
            base_arc = arc[-1] + spacing
            body_radius = float(radius[joint])
        else:  # no junction: the skeleton is one curve through the pelvis, which is the body
            base_arc = float(path[tip])
            body_radius = pelvis_radius
        inside = arc <= base_arc
        tube_radius = float(np.median(radius[members][inside]))
        outside_parent = base_arc - body_radius
        # an end inside the pelvis' inscribed sphere is the pelvis itself, not a tube
        in_pelvis = np.linalg.norm(points[tip] - pelvis_centre) < pelvis_radius
        beyond.append(outside_parent / tube_radius if outside_parent >= 3 * spacing and not in_pelvis else 0.0)
        route = _route_to(predecessor, int(tip))
        ends.append(TubeEnd(tip=points[tip], radius_mm=tube_radius, length_mm=float(outside_parent),
                            path_length_mm=float(path[tip]), points=points[route],
                            arc_mm=path[tip] - path[route], radii_mm=radius[route],
                            significant=False))
        routes.append(route)
    _score_ends(ends, routes, beyond, points, radius, pelvis_centre, pelvis_radius, spacing, min_tube_radii)
    for end in ends:  # a handful of ends, one ray each, vectorised over the faces
        if end.significant:
            origin, axis = end.frame_at(0.0)
            end.extension_mm = _ray_exit_mm(vertices, faces, origin, axis, 4.0 * max(end.radius_mm, spacing))
    ends.sort(key=lambda e: -e.path_length_mm)
    return Centerline(ends=ends, pelvis_centre=pelvis_centre, pelvis_radius_mm=pelvis_radius,
                      spacing_mm=spacing, n_skeleton_voxels=int(len(idx)),
                      diagnostics={"n_skeleton_ends": int(len(tips)),
                                   "n_junction_voxels": int(junction.sum())})


def _protrusion(end: TubeEnd, pelvis_centre: np.ndarray, pelvis_radius: float) -> tuple[float, int]:
    """(mm, index) where the end's route leaves the pelvis body, walking out from the pelvis:
    the body is the pelvis' inscribed sphere and whatever joins it at least BODY_FRACTION of its
    radius wide. The protrusion is that point's arc length from the skeleton tip (0 for an end
    inside the body); `end.points[: index + 1]` is the part outside."""
    distance = np.linalg.norm(end.points - pelvis_centre, axis=1)
    body = (distance < pelvis_radius) | (end.radii_mm >= BODY_FRACTION * pelvis_radius)
    outside = np.flatnonzero(~body)
    if len(outside) == 0:
        return 0.0, 0
    # the route runs tip -> pelvis: its last point outside the body is the first one out, seen from the pelvis
    first_out = int(outside[-1])
    return float(end.arc_mm[first_out]), first_out


def _score_ends(ends: list[TubeEnd], routes: list[np.ndarray], beyond: list[float], points: np.ndarray,
                radius: np.ndarray, pelvis_centre: np.ndarray, pelvis_radius: float, spacing: float,
                min_tube_radii: float) -> None:
    """Mark the flow boundaries among the skeleton ends (in place): see the module docstring.

    score = how many tube radii the end reaches beyond its parent body, the larger of two
    readings: beyond the pelvis body (protrusion / the median radius outside it) and beyond
    its first junction's ball (`beyond`, its tube length in its own radii: a tube as wide as
    the pelvis, e.g. an aorta's inflow or a dilated ureter, counts there). An end scoring at
    least `min_tube_radii` is a boundary unless it is a thinning spur of a deeper one: its tip
    ball lies inside the ball of the junction where the two routes meet (|tip - junction| +
    r_tip <= r_junction + max(2 voxels, r_junction / 4))."""
    order = []
    for i, end in enumerate(ends):
        reach, last = _protrusion(end, pelvis_centre, pelvis_radius)
        tube_radius = float(np.median(end.radii_mm[: last + 1]))
        end.protrusion_mm = reach
        by_pelvis = reach / max(tube_radius, 0.5 * spacing) if reach >= 3 * spacing else 0.0
        end.score = max(by_pelvis, beyond[i])
        if end.score >= min_tube_radii:
            order.append(i)
    kept: list[int] = []
    for i in sorted(order, key=lambda k: -ends[k].protrusion_mm):  # a handful of ends
        end, route = ends[i], routes[i]
        for k in kept:
            on_other = np.isin(route, routes[k])
            junction = int(route[int(np.argmax(on_other))])
            r_junction = float(radius[junction])
            reach = float(np.linalg.norm(points[junction] - end.tip)) + float(end.radii_mm[0])
            if reach <= r_junction + max(2.0 * spacing, 0.25 * r_junction):
                end.spur_of = ends[k].tip.copy()
                break
        else:
            end.significant = True
            kept.append(i)


def _ray_exit_mm(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, direction: np.ndarray,
                 limit_mm: float) -> float:
    """Distance (mm) along the unit `direction` from `origin` (inside the surface) to the
    nearest surface crossing (Moller-Trumbore against every face); 0 when there is none
    within `limit_mm`, so that a ray that escapes sideways extends nothing."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12 * np.maximum(np.einsum("ij,ij->i", e1, e1), 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    w = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0) & (t <= limit_mm)
    return float(t[hit].min()) if np.any(hit) else 0.0


def _route_to(predecessor: np.ndarray, node: int) -> np.ndarray:
    """Skeleton voxels from `node` back to the source of the shortest-path tree (inclusive)."""
    route = [node]
    while predecessor[route[-1]] >= 0:
        route.append(int(predecessor[route[-1]]))
    return np.array(route, dtype=np.int64)


@dataclass
class BoundarySpec:
    """A flow boundary to cut and cap: a named face with its role and the end it caps.
    `end` is None for a cut through the pelvis (single-inlet setting without a calyx);
    then `origin`, `normal` and `radius_hint_mm` define it directly."""

    name: str
    role: str
    end: TubeEnd | None
    origin: np.ndarray | None = None
    normal: np.ndarray | None = None
    radius_hint_mm: float = 0.0
    landmark: list[float] | None = None

    def as_dict(self) -> dict[str, Any]:
        record: dict[str, Any] = {"name": self.name, "role": self.role}
        if self.end is not None:
            record.update(self.end.as_dict())
        if self.landmark is not None:
            record["landmark_mm"] = self.landmark
        return record


def _describe(ends: list[TubeEnd]) -> str:
    return "; ".join(f"end at ({e.tip[0]:.1f}, {e.tip[1]:.1f}, {e.tip[2]:.1f}) mm, radius "
                     f"{e.radius_mm:.2f} mm, tube length {e.length_mm:.1f} mm, path length "
                     f"{e.path_length_mm:.1f} mm" for e in ends)


def detect_outlet(centerline: Centerline, similar_length: float = 0.15,
                  similar_radius: float = 0.33, min_ureter_radii: float = 4.0) -> TubeEnd:
    """The ureteral end: the longest unbranched tube narrower than the pelvis (see the module
    docstring)."""
    tubes = centerline.tube_ends
    if not tubes:
        raise ComputationError("no tubular end found on the surface (e.g. a closed blob): "
                               "there is nowhere to put an outlet; check the surface or pass "
                               "--outlet X,Y,Z and --inlet X,Y,Z landmarks at tube ends")
    narrow = [e for e in tubes if e.radius_mm < centerline.pelvis_radius_mm] or tubes
    narrow.sort(key=lambda e: (-e.length_mm, -e.path_length_mm))
    best = narrow[0]
    if best.length_mm < min_ureter_radii * best.radius_mm:
        raise ComputationError("no tube is long enough to be the ureter: the longest, "
                               + _describe([best]) + f", is shorter than {min_ureter_radii:g} of its "
                               "radii. A reconstruction may have lost the ureter at a narrow "
                               "ureteropelvic junction; check the surface, or pass --outlet X,Y,Z "
                               "(world mm) at the ureteral end")
    rivals = [e for e in narrow[1:]
              if e.length_mm >= (1 - similar_length) * best.length_mm
              and abs(np.log(e.radius_mm / best.radius_mm)) <= np.log(1 + similar_radius)]
    if rivals:
        raise ComputationError("ambiguous outlet: several tubes of similar length and radius could "
                               "be the ureter: " + _describe([best] + rivals) +
                               ". Pass --outlet X,Y,Z (world mm) at the ureteral end")
    return best


def _snap(landmark: np.ndarray, ends: list[TubeEnd], what: str) -> TubeEnd:
    if not ends:
        raise ComputationError(f"no tube end to snap the {what} landmark to")
    d = [float(np.linalg.norm(e.tip - landmark)) for e in ends]
    return ends[int(np.argmin(d))]


def landmark_distance_to_surface(vertices: np.ndarray, faces: np.ndarray,
                                 points: np.ndarray) -> np.ndarray:
    """(k,) distance in mm from each landmark (k, 3) to the surface."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, np.asarray(points, dtype=float).reshape(-1, 3))
    return np.asarray(dist)


def check_landmarks(vertices: np.ndarray, faces: np.ndarray, landmarks: dict[str, np.ndarray],
                    max_distance_mm: float) -> None:
    """InputError if any landmark (world mm) lies farther than `max_distance_mm` from the surface."""
    if not landmarks:
        return
    names = list(landmarks)
    dist = landmark_distance_to_surface(vertices, faces, np.array([landmarks[n] for n in names]))
    far = [f"{n} ({', '.join(f'{c:.1f}' for c in landmarks[n])}) is {d:.1f} mm away"
           for n, d in zip(names, dist) if d > max_distance_mm]
    if far:
        raise InputError("landmark too far from the surface (limit "
                         f"{max_distance_mm:g} mm; are the coordinates world RAS mm?): " + "; ".join(far))


def assign_boundaries(centerline: Centerline, outlets: list[np.ndarray] | None = None,
                      inlets: list[np.ndarray] | None = None, single_inlet: bool = False
                      ) -> list[BoundarySpec]:
    """Roles and names of the flow boundaries: `outlet` (or `outlet_1`, ... for several),
    `inlet_1`, `inlet_2`, ... Landmarks (world mm) snap to the nearest tube end; without them
    the anatomy rule of the module docstring applies."""
    tubes = centerline.tube_ends
    if not tubes:
        raise ComputationError("no tubular end found on the surface (e.g. a closed blob): there is "
                               "nowhere to put an outlet or inlet")
    used: dict[int, str] = {}

    def take(end: TubeEnd, what: str) -> TubeEnd:
        key = id(end)
        if key in used:
            raise InputError(f"the {what} landmark snaps to the same tube end as the {used[key]} "
                             f"landmark ({_describe([end])}); give landmarks at distinct ends")
        used[key] = what
        return end

    if outlets:
        outlet_ends = [take(_snap(np.asarray(p, float), tubes, "outlet"), f"outlet {i + 1}")
                       for i, p in enumerate(outlets)]
    else:
        outlet_ends = [take(detect_outlet(centerline), "outlet")]
    rest = [e for e in tubes if id(e) not in used]
    specs = [BoundarySpec(name="outlet" if len(outlet_ends) == 1 else f"outlet_{i + 1}",
                          role="outlet", end=e,
                          landmark=None if not outlets else [float(c) for c in outlets[i]])
             for i, e in enumerate(outlet_ends)]
    if inlets:
        inlet_ends = [take(_snap(np.asarray(p, float), tubes, "inlet"), f"inlet {i + 1}")
                      for i, p in enumerate(inlets)]
        specs += [BoundarySpec(name=f"inlet_{i + 1}", role="inlet", end=e,
                               landmark=[float(c) for c in inlets[i]]) for i, e in enumerate(inlet_ends)]
        return specs
    if single_inlet:
        if rest:
            widest = max(rest, key=lambda e: e.radius_mm)
            return specs + [BoundarySpec(name="inlet_1", role="inlet", end=widest)]
        return specs + [_pelvis_inlet(centerline, outlet_ends[0])]
    if not rest:
        return specs + [_pelvis_inlet(centerline, outlet_ends[0])]
    rest.sort(key=lambda e: (-e.radius_mm, tuple(e.tip)))
    return specs + [BoundarySpec(name=f"inlet_{i + 1}", role="inlet", end=e) for i, e in enumerate(rest)]


def _pelvis_inlet(centerline: Centerline, outlet: TubeEnd) -> BoundarySpec:
    """A cut through the pelvis opposite the ureteropelvic junction, half a pelvis radius out
    from the pelvis centre, normal pointing away from the junction."""
    # the junction: where the ureter's centerline enters the pelvis' inscribed sphere
    dist = np.linalg.norm(outlet.points - centerline.pelvis_centre, axis=1)
    upj = outlet.points[int(np.argmin(np.abs(dist - centerline.pelvis_radius_mm)))]
    direction = centerline.pelvis_centre - upj
    norm = np.linalg.norm(direction)
    if norm < 1e-9:
        raise ComputationError("cannot place a pelvis inlet: the ureteropelvic junction coincides "
                               "with the pelvis centre")
    n = direction / norm
    origin = centerline.pelvis_centre + 0.5 * centerline.pelvis_radius_mm * n
    return BoundarySpec(name="inlet_1", role="inlet", end=None, origin=origin, normal=n,
                        radius_hint_mm=centerline.pelvis_radius_mm)
