"""Surface files in, a simulation-readiness report out, and a bounded, fully reported repair.

The checks themselves (closure, manifoldness, orientation, genus, degenerate faces,
self-intersections, folds) are `foundation.surface_validity.check_surface`; this module adds
reading, a units sanity check and the repair, which never moves the surface by more than a
stated tolerance and lists every change it made.
Coordinates are world millimetres.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from foundation.errors import InputError, NotAcceptedError
from foundation.geometry import signed_volume, surface_topology
from foundation.self_intersection import relax_self_intersections

# The reader and the units check live in foundation (one implementation for cfd and kidmesh);
# the names are re-exported here.
from foundation.surface_read import MAX_EXTENT_MM, MIN_EXTENT_MM, SURFACE_SUFFIXES, size_problem  # noqa: F401
from foundation.surface_read import read_surface as _read_surface
from foundation.surface_validity import check_surface
from foundation.surface_write import surface_polydata, write_surface  # noqa: F401  (re-exported)


def read_surface(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle surface (.vtp .vtk .stl .ply .obj). Polygons are triangulated; lines or
    vertex cells stored with the polygons (a centerline) are dropped.

    Returns (vertices (n, 3) float64 mm, faces (m, 3) int64). Raises InputError for a missing,
    unreadable or empty file, non-finite coordinates, or a file without surface cells.
    The implementation is `foundation.surface_read.read_surface` (shared with kidmesh.surface_io).
    """
    return _read_surface(path, mixed_cells="drop")


def check(vertices: np.ndarray, faces: np.ndarray, fold_angle_deg: float = 150.0):
    """`foundation.surface_validity.check_surface` (the single implementation of the checks)."""
    return check_surface(vertices, faces, fold_angle_deg=fold_angle_deg)


def validation_report(vertices: np.ndarray, faces: np.ndarray, source: str | Path | None = None,
                      fold_angle_deg: float = 150.0) -> dict[str, Any]:
    """JSON-ready report: every check, the units check, `simulation_ready` and all `reasons`."""
    result = check(vertices, faces, fold_angle_deg)
    reasons = list(result.reasons)
    units = size_problem(vertices)
    if units:
        reasons.append(units)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return {
        "source": None if source is None else str(source),
        "simulation_ready": bool(result.simulation_ready and units is None),
        "reasons": reasons,
        "checks": result.to_dict(),
        "n_vertices": int(len(vertices)),
        "n_faces": int(len(faces)),
        "bounding_box_mm": {"min": lo.tolist(), "max": hi.tolist()},
        "units": "mm",
    }


def repair_hint(source: str | Path | None = None) -> str:
    """The sentence that names the command which repairs what can be repaired."""
    surface = "SURF" if source is None else Path(source).name
    return (f"`kidmesh validate -i {surface} --repair -o fixed.vtp` repairs what it can within stated limits "
            "(duplicate vertices, degenerate faces, small components and holes, the orientation, small "
            "self-intersections), lists every change, and writes fixed.vtp if it is then simulation-ready")


def require_simulation_ready(vertices: np.ndarray, faces: np.ndarray,
                             source: str | Path | None = None) -> dict[str, Any]:
    """The validation report; raises NotAcceptedError listing every reason, and the repair
    command unless the units are all that is wrong, if not ready."""
    report = validation_report(vertices, faces, source)
    if not report["simulation_ready"]:
        units = size_problem(vertices)
        hint = "" if report["reasons"] == [units] else "\n  to fix: " + repair_hint(source)
        raise NotAcceptedError("surface is not simulation-ready:\n  - " + "\n  - ".join(report["reasons"]) + hint,
                               source)
    return report


def wound_inward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True when the surface is closed (every edge in two faces), consistently wound, one
    component, and encloses a negative volume: re-winding every face (faces[:, ::-1]) then makes
    it outward and changes nothing else, so meshing may do it without asking."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    top = surface_topology(f, len(vertices))
    return bool(top["watertight"] and top["oriented"] and top["components"] == 1
                and signed_volume(np.asarray(vertices, dtype=np.float64), f) < 0)


# ---------------------------------------------------------------------------------------------
# Repair
# ---------------------------------------------------------------------------------------------

@dataclass
class RepairOptions:
    """Limits of `repair_surface`; lengths in mm."""

    merge_tolerance_mm: float = 1e-4
    min_component_area_fraction: float = 0.01
    max_hole_perimeter_mm: float = 10.0
    max_displacement_mm: float = 0.2
    self_intersection_passes: int = 10


@dataclass
class RepairResult:
    vertices: np.ndarray
    faces: np.ndarray
    changes: list[dict[str, Any]] = field(default_factory=list)
    max_displacement_mm: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"changes": self.changes, "max_displacement_mm": float(self.max_displacement_mm)}


def _merge_vertices(v: np.ndarray, f: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int, float]:
    pairs = cKDTree(v).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return v, f, 0, 0.0
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v), len(v)))
    _, label = connected_components(graph, directed=False)
    _, first = np.unique(label, return_index=True)    # label[first] == 0, 1, ..., k-1
    new_v, remap = v[first], label
    moved = float(np.max(np.linalg.norm(v - new_v[remap], axis=1)))
    return new_v, remap[f], len(v) - len(new_v), moved


def _drop_degenerate(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, int, int]:
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    scale = np.median(area2[~repeated]) if np.any(~repeated) else 1.0
    degenerate = repeated | (area2 <= 1e-12 * max(scale, 1e-300))
    kept = f[~degenerate]
    _, first = np.unique(np.sort(kept, axis=1), axis=0, return_index=True)
    duplicates = len(kept) - len(first)
    return kept[np.sort(first)], int(degenerate.sum()), int(duplicates)


def _compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used, inverse = np.unique(f, return_inverse=True)
    return v[used], inverse.reshape(-1, 3)


def repair_surface(vertices: np.ndarray, faces: np.ndarray,
                   options: RepairOptions | None = None) -> RepairResult:
    """Fix what can be fixed without moving the surface by more than the stated limits.

    In order: merge vertices closer than `merge_tolerance_mm`; drop degenerate and duplicate
    faces; remove components with less than `min_component_area_fraction` of the area; fill
    holes whose boundary is shorter than `max_hole_perimeter_mm` (new triangles, no vertex
    moves); make the winding consistent and outward; relax the vertices of self-intersecting
    triangles by local Laplacian smoothing, each vertex moving at most `max_displacement_mm`.
    Every change is listed in the result with counts; nothing else is altered.
    """
    opt = options or RepairOptions()
    v = np.asarray(vertices, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64).copy()
    result = RepairResult(v, f)
    changes = result.changes

    v, f, merged, moved = _merge_vertices(v, f, opt.merge_tolerance_mm)
    if merged:
        changes.append({"step": "merge_duplicate_vertices", "count": merged,
                        "tolerance_mm": opt.merge_tolerance_mm, "max_displacement_mm": moved})
    f, n_degenerate, n_duplicate = _drop_degenerate(v, f)
    if n_degenerate:
        changes.append({"step": "drop_degenerate_faces", "count": n_degenerate})
    if n_duplicate:
        changes.append({"step": "drop_duplicate_faces", "count": n_duplicate})
    v, f = _compact(v, f)

    label = _face_components(f, len(v))
    if label.max() > 0:
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        areas = np.bincount(label, weights=0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1))
        small = areas < opt.min_component_area_fraction * areas.sum()
        if np.any(small):
            changes.append({"step": "remove_small_components", "count": int(small.sum()),
                            "area_mm2": float(areas[small].sum()),
                            "threshold_fraction": opt.min_component_area_fraction})
            v, f = _compact(v, f[~small[label]])

    v, f, filled = _fill_small_holes(v, f, opt.max_hole_perimeter_mm)
    if filled:
        changes.append({"step": "fill_small_holes", "count": len(filled),
                        "perimeters_mm": [round(p, 3) for p in filled],
                        "max_perimeter_mm": opt.max_hole_perimeter_mm})

    mesh = trimesh.Trimesh(v, f, process=False)
    before = mesh.faces.copy()
    trimesh.repair.fix_winding(mesh)
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    flipped = int(np.sum(np.any(mesh.faces != before, axis=1)))
    if flipped:
        changes.append({"step": "fix_orientation", "count": flipped,
                        "detail": "faces re-wound for a consistent, outward orientation"})
    v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)

    start = v
    v, relaxation = relax_self_intersections(v, f, rounds=opt.self_intersection_passes,
                                             max_displacement=opt.max_displacement_mm)
    relaxed = int(relaxation["moved"].sum())
    disp = float(np.max(np.linalg.norm(v - start, axis=1))) if relaxed else 0.0
    if relaxed:
        changes.append({"step": "relax_self_intersections", "count": relaxed,
                        "max_displacement_mm": disp, "limit_mm": opt.max_displacement_mm})

    result.vertices, result.faces = v, f
    moved_total = [c.get("max_displacement_mm", 0.0) for c in changes]
    result.max_displacement_mm = float(max(moved_total, default=0.0))
    return result


def _boundary_loops(f: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops of the boundary edges (edges used by one face) of a surface."""
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[counts[inverse.ravel()] == 1]
    if len(boundary) == 0:
        return []
    nxt: dict[int, int] = {}
    for a, b in boundary.tolist():
        if a in nxt:  # a vertex where two boundary loops touch: not a simple hole
            return [np.array([-1])]
        nxt[a] = b
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, cur = [start], nxt[start]
        seen.add(start)
        while cur != start:
            if cur in seen or cur not in nxt:
                return [np.array([-1])]
            seen.add(cur)
            loop.append(cur)
            cur = nxt[cur]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered boundary loops (vertex indices, wound as the faces see them: the hole is on the
    right of a face's boundary edge a->b). Raises InputError if the boundary is not a set of
    simple loops (a non-manifold boundary vertex)."""
    loops = _boundary_loops(np.asarray(faces, dtype=np.int64))
    if loops and len(loops[0]) == 1 and loops[0][0] == -1:
        raise InputError("the surface boundary is not made of simple loops (non-manifold vertex "
                         "on an open edge)")
    return loops


def _fill_small_holes(v: np.ndarray, f: np.ndarray, max_perimeter: float
                      ) -> tuple[np.ndarray, np.ndarray, list[float]]:
    loops = _boundary_loops(f)
    if not loops or (len(loops[0]) == 1 and loops[0][0] == -1):
        return v, f, []
    new_v, new_f, filled = [v], [f], []
    n = len(v)
    for loop in loops:
        pts = v[loop]
        perimeter = float(np.sum(np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1)))
        if perimeter > max_perimeter or len(loop) < 3:
            continue
        centre = pts.mean(axis=0)
        new_v.append(centre[None])
        # a boundary edge a->b belongs to a face; the filling face must traverse it b->a
        a, b = loop, np.roll(loop, -1)
        new_f.append(np.stack([b, a, np.full(len(loop), n)], axis=1))
        n += 1
        filled.append(perimeter)
    return np.vstack(new_v), np.vstack(new_f), filled


def _face_components(f: np.ndarray, n_vertices: int) -> np.ndarray:
    """(m,) component label of every face (faces sharing a vertex are connected)."""
    rows = np.repeat(np.arange(len(f)), 3)
    incidence = coo_matrix((np.ones(rows.size), (rows, f.ravel())), shape=(len(f), n_vertices)).tocsr()
    _, label = connected_components(incidence @ incidence.T, directed=False)
    return label
