"""Clip the tube ends, cap them with planar triangulations, frame the caps, extend them.

`clip_and_cap` cuts every flow boundary's tube end normal to its axis, a radius in from the
wall at the end of its extended centerline (`cfd.plane_clip.clip_plane`; the volume each cut
takes is in its record), and `cap_boundary_loops` closes each boundary loop with a planar
triangulation (`cfd.planar_polygon.triangulate_planar_loop`), optionally after a flow extension
(`cfd.flow_extension.extend_loop`), and records the cap's frame (`CapFrame`: centroid, outward
normal, area). `close_open_ends` caps the planar open ends of an open model instead.

Tags: per-triangle face ids, 1 = wall and 2, 3, ... for the caps in the order given.
All coordinates are world millimetres.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cfd.flow_extension import extend_loop
from cfd.planar_polygon import plane_basis, polygon_area, polygon_centroid_3d, triangulate_planar_loop
from cfd.plane_clip import clip_plane, section_centroid
from cfd.surface import boundary_loops
from foundation.errors import ComputationError
from foundation.geometry import signed_volume

WALL_ID = 1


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
        return plane_basis(self.normal)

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


def _cap_faces(v: np.ndarray, loop: np.ndarray, n: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """New vertices and triangles closing `loop` (vertex ids, wound as the surface sees it) with
    outward normal `n`. Returns (new vertices, faces, 2D loop, area)."""
    u, w = plane_basis(n)
    pts = v[loop]
    centre = pts.mean(axis=0)
    loop_2d = np.stack([(pts - centre) @ u, (pts - centre) @ w], axis=1)
    reverse = polygon_area(loop_2d) < 0
    ordered = loop[::-1] if reverse else loop
    loop_2d = loop_2d[::-1] if reverse else loop_2d
    extra_2d, tri = triangulate_planar_loop(loop_2d)
    extra = centre + extra_2d[:, :1] * u + extra_2d[:, 1:2] * w
    index = np.concatenate([ordered, len(v) + np.arange(len(extra))])
    faces = index[tri]  # counter-clockwise in (u, w): normal u x w = n, outward
    return extra, faces, loop_2d, float(polygon_area(loop_2d))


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
        cap_centre = polygon_centroid_3d(cap_pts, n)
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
    """Where to try the cut on `end`, in mm in from its skeleton tip: `clip_radii` radii in
    from the wall at the end of the extended centerline (the skeleton tip plus
    `end.extension_mm`; negative distances lie on the extension), then 1.6 and 2.2 times that,
    within half the tube, then on along the centerline towards the pelvis in steps of half the
    local radius, stopping where the centerline enters the pelvis."""
    ext = float(end.extension_mm)
    tries = [min(k * clip_radii * end.radius_mm, 0.5 * (end.length_mm + ext)) - ext for k in (1.0, 1.6, 2.2)]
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
    return list(dict.fromkeys(round(t, 6) for t in tries if t > -ext))


def clip_and_cap(vertices: np.ndarray, faces: np.ndarray, specs: list, clip_radii: float = 1.0,
                 extension_radii: float = 0.0, pelvis_centre: np.ndarray | None = None,
                 pelvis_radius_mm: float = 0.0) -> tuple[CappedSurface, list[dict[str, Any]]]:
    """Clip every boundary of `specs` (`cfd.end_detection.BoundarySpec`) and cap it.

    A tube end is cut `clip_radii` radii in from the wall at the end of its centerline, which
    is first extended from the skeleton tip to the wall along its tangent (thinning stops it
    one to three radii short: `TubeEnd.extension_mm`), normal to the tube's axis
    (`_aimed_plane`); each record gives the angle between the cap normal and the axis below
    the cap (`axis_angle_deg`), and where the cut lies from the wall's tip
    (`distance_from_surface_tip_mm`) and from the skeleton's (`distance_from_centerline_end_mm`,
    negative on the extension). Where that cut does not give one clean section around the tube
    (a flared end, or a cupped calyx whose rim wraps around a papilla) the cut moves on along the
    centerline towards the pelvis (`_cut_distances`) until it closes within 2.5 local radii,
    e.g. at the infundibulum. A cut that takes away the tips of later ends (two horns of one
    cupped calyx are two skeleton ends) serves them too: those specs are merged into it and
    listed under "merged"; but an inlet cut that had to move in from its first plane and would
    take later inlet ends' tips is made after them (such a cut can take several calyces and a
    large part of the volume: `benchmarks/results_meshing.md`). A cut may never remove an
    earlier cap. An inlet end whose clean cuts would all do that, or that has no clean section
    anywhere along it, is merged into the nearest inlet cut (listed with its reason under that
    cut's "not_cut"), as long as another inlet remains. A pelvis cut uses the spec's own plane.
    Face ids: wall 1, then 2, 3, ... in the order of the kept specs.
    Returns the capped surface and one record per cut (plane, removed area and volume, the
    volume as a fraction of the closed surface's, shift, attempts); without flow extensions the
    removed volumes add up to the closed volume less the capped one.
    """
    order = list(specs)
    closed_volume = float(signed_volume(np.asarray(vertices, float), np.asarray(faces, np.int64)))
    folded, moved, deferred = [], set(), set()
    for _ in range(3 * len(specs) + 1):
        try:
            capped, records = _clip_and_cap_in_order(vertices, faces, order, clip_radii, extension_radii,
                                                     pelvis_centre, pelvis_radius_mm, deferred)
            for record in records:
                record["removed_volume_fraction"] = record["removed_volume_mm3"] / closed_volume
            _fold_into_nearest(folded, records)
            return capped, records
        except _TakesLaterEnds as failed:
            # its clean cut lies deep along its centerline and takes other calyces' tips with it:
            # those are cut first, so that this end gets a cut between them or their caps serve it
            deferred.add(id(failed.spec))
            order.remove(failed.spec)
            order.append(failed.spec)
            continue
        except _CannotCut as failed:
            spec = failed.spec
            if spec.role == "inlet" and sum(s.role == "inlet" for s in order) >= 2:
                # an inlet end with no clean section anywhere (a lobe rather than a tube), or
                # whose clean cuts would all take an earlier inlet's cap (two balls of one major
                # calyx a few mm apart): that neighbour's cap serves it. Cutting it first and
                # deeper instead, so that its cut takes the other's tip, removed more and served
                # fewer calyces on the validation split (benchmarks/results_meshing.md)
                order.remove(spec)
                folded.append((spec, str(failed)))
                continue
            if not isinstance(failed, _CutsAnEarlierCap):
                raise
            # an outlet (of several) blocked by an earlier one: cut it first
            first = next(i for i, s in enumerate(order) if s.role == spec.role)
            if order[first] is spec or id(spec) in moved:
                break
            moved.add(id(spec))
            order.remove(spec)
            order.insert(first, spec)
    raise ComputationError("cannot order the end cuts so that none removes another's cap")


def _fold_into_nearest(folded: list, records: list[dict[str, Any]]) -> None:
    """List each (inlet spec, reason) of `folded` (an end that could not be cut, or whose every
    clean cut took another inlet's cap) under "merged" of the inlet cut whose plane origin lies
    nearest to its tip, and with its tip and the reason under that cut's "not_cut"."""
    inlets = [r for r in records if r["role"] == "inlet"]
    for spec, reason in folded:
        near = min(inlets, key=lambda r: float(np.linalg.norm(np.array(r["plane_origin_mm"]) - spec.end.tip)))
        near["merged"].append(spec.name)
        near.setdefault("not_cut", []).append({"name": spec.name, "tip_mm": [round(float(c), 3) for c in spec.end.tip],
                                               "reason": reason[:300]})


class _CannotCut(ComputationError):
    """No plane along `spec`'s end gives one clean section."""

    def __init__(self, spec, message: str):
        super().__init__(message)
        self.spec = spec


class _CutsAnEarlierCap(_CannotCut):
    """Every clean section of `spec`'s end would remove an earlier cap."""


class _TakesLaterEnds(ComputationError):
    """`spec`'s first clean section lies deeper than its first plane and removes the tips of
    inlet ends not yet cut."""

    def __init__(self, spec):
        super().__init__(f"the {spec.name} cut takes the tips of later inlet ends")
        self.spec = spec


def _clip_and_cap_in_order(vertices, faces, specs, clip_radii, extension_radii, pelvis_centre,
                           pelvis_radius_mm, deferred: set[int] = frozenset()
                           ) -> tuple[CappedSurface, list[dict[str, Any]]]:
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
                local = float(np.interp(distance, end.arc_mm, end.radii_mm))
                hint = max(end.radius_mm, local, 1e-3)
                origin, normal = _aimed_plane(v, f, *end.frame_at(distance), hint)
                try:
                    v_new, f_new, _, info = clip_plane(v, f, origin, normal, hint, protected=protected)
                    break
                except ComputationError as err:
                    failures.append(str(err))
            else:
                blocking = [m for m in failures if "would remove an earlier cap" in m]
                if blocking and kept and any(k.role == spec.role for k in kept):
                    raise _CutsAnEarlierCap(spec, blocking[0])
                raise _CannotCut(spec, f"cannot cut the {spec.name} end at ({end.tip[0]:.1f}, "
                                       f"{end.tip[1]:.1f}, {end.tip[2]:.1f}) mm: none of "
                                       f"{len(distances)} planes along its centerline gives one "
                                       f"clean section (first: {failures[0]}; last: {failures[-1]}). "
                                       "Pass landmarks at well-formed tube ends")
            v, f = v_new, f_new
            info["attempt"] = attempt + 1
            moved_in = attempt > 0
            info["distance_from_surface_tip_mm"] = distance + float(end.extension_mm)
        else:
            origin, normal, hint = spec.origin, spec.normal, spec.radius_hint_mm
            distance, moved_in = 0.0, False
            v, f, _, info = clip_plane(v, f, origin, normal, hint, protected=protected)
        removed = info.pop("removed_points")
        merged = [p for p in pending if p.end is not None and p.role == spec.role
                  and _tip_removed(p.end, removed, origin, normal)]
        if spec.role == "inlet" and moved_in and merged and id(spec) not in deferred:
            raise _TakesLaterEnds(spec)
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
    for c, record, spec in zip(chosen, records, kept):
        _require_on_plane(v[loops[c]], record)
        if spec.end is not None:
            record["axis_angle_deg"] = _axis_angle_deg(v, f, record, spec.end.radius_mm)
    ids = np.full(len(f), WALL_ID, dtype=np.int64)
    names = _renumber([s.name for s in kept], [s.role for s in kept])
    capped = cap_boundary_loops(v, f, ids, [(loops[c], name, s.role, i + 2)
                                            for i, (c, s, name) in enumerate(zip(chosen, kept, names))],
                                extension_radii)
    for record, spec, name in zip(records, kept, names):
        record["name"] = name
        record["boundary"] = {**spec.as_dict(), "name": name}
    return capped, records


def _require_on_plane(loop_points: np.ndarray, record: dict[str, Any]) -> None:
    """ComputationError unless every point of a cut's boundary loop (k, 3) lies on its plane:
    a cap over a loop with a wall vertex off the plane is not flat, and the volume mesh then
    misses its area."""
    origin, normal = np.array(record["plane_origin_mm"]), np.array(record["plane_normal"])
    off = float(np.max(np.abs((loop_points - origin) @ normal)))
    if off > 1e-6 * max(1.0, float(np.max(np.abs(loop_points)))):
        raise ComputationError(f"the cut of {record['name']} at {_text(origin)} left a rim that is not on "
                               f"its plane (a wall vertex {off:.3g} mm off it): the cap would not be flat")


def _aimed_plane(v: np.ndarray, f: np.ndarray, origin: np.ndarray, normal: np.ndarray, radius_mm: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The cut plane through `origin` re-aimed along the tube's own axis, twice: through the
    centroid c0 of its section, normal to c0 - c1 where c1 is the centroid of the parallel
    section one radius deeper. The skeleton's tangent near a tip is noisy by a voxel; the
    section centroids are not. Kept as it is where a section does not close (a junction) or
    the axis would turn more than 30 degrees from the centerline's tangent."""
    o, n = np.asarray(origin, float), np.asarray(normal, float)
    for _ in range(2):
        try:
            c0 = section_centroid(v, f, o, n, radius_mm)
            c1 = section_centroid(v, f, o - radius_mm * n, n, radius_mm)
        except ComputationError:
            break
        axis = (c0 - c1) / max(float(np.linalg.norm(c0 - c1)), 1e-12)
        if axis @ normal < np.cos(np.radians(30.0)):
            break
        o, n = c0, axis
    return o, n


def _axis_angle_deg(v: np.ndarray, f: np.ndarray, record: dict[str, Any], radius_mm: float) -> float | None:
    """Angle (degrees) between a cut's plane normal and the local axis of the tube below it:
    the line through the centroids of the sections 0.5 and 1.5 radii below the cap, parallel
    to it, on the cut surface (v, f). None where a section does not close."""
    o, n = np.array(record["plane_origin_mm"]), np.array(record["plane_normal"])
    try:
        upper = section_centroid(v, f, o - 0.5 * radius_mm * n, n, radius_mm)
        lower = section_centroid(v, f, o - 1.5 * radius_mm * n, n, radius_mm)
    except ComputationError:
        return None
    axis = upper - lower
    cos = float(axis @ n) / max(float(np.linalg.norm(axis)), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _text(point: np.ndarray) -> str:
    return f"({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) mm"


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
