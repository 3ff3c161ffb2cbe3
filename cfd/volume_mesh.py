"""Tetrahedral mesh of a capped, tagged surface: pytetwild, face tagging, checks, quality.

fTetWild (pytetwild) remeshes the surface inside an envelope of width epsilon and returns no
face markers. The boundary triangles of the tet mesh are therefore tagged afterwards: a
triangle belongs to a cap when its centroid lies within the envelope of the cap plane
(2 epsilon + 1 % of the edge), its normal is within 30 degrees of the cap normal, and its
centroid is inside the cap's boundary loop grown by one edge length, and its centroid is no
farther from the cap than from the capped surface as a whole, give or take the envelope (where
the wall runs just behind a cap, a wall triangle passes the other tests); of those the largest
edge-connected patch is kept (a stray wall triangle at the rim stays wall); every other
boundary triangle is wall. Then: every boundary triangle carries exactly one tag, every cap is
one connected patch, cap areas and the enclosed volume agree with the capped surface within
`tolerance` (2 %), and no tetrahedron is inverted or degenerate (the orientation is measured,
not assumed; negative tetrahedra are re-ordered and counted).

Sizing: an absolute target edge length (default: half the narrowest tube radius of the
centerline, i.e. <= UPJ radius / 2, clipped to [0.1, 2] mm) plus a sizing field (pytetwild's
background mesh): near every cap the edge falls to 0.5 x the cap radius, in a slab either side
of the cap plane, and the envelope is a twentieth of the edge, so that a cap keeps its area
within the 2 % check; outside the lumen the field is 8 x coarser, because fTetWild
optimises its whole bounding box and the lumen fills little of it (`sizing_field`).
fTetWild runs in a fresh process with its random seed pinned (`cfd.tetwild_process`): the same
surface, options and seed give byte-identical meshes. All coordinates are world millimetres.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyvista as pv
from matplotlib.path import Path as MplPath
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from cfd.capping import WALL_ID, CappedSurface, clip_and_cap, close_open_ends, rename_caps
from cfd.end_detection import Centerline, TubeEnd, assign_boundaries, check_landmarks, extract_centerline
from cfd.meshdir import FaceInfo, TaggedMesh, boundary_faces_of_tets
from cfd.planar_polygon import distance_to_polygon
from cfd.surface import (boundary_loops, require_simulation_ready, surface_polydata, validation_report,
                         wound_inward)
from cfd.surface_faces import face_adjacency, triangle_areas
from cfd.tet_repair import repair_tetrahedra
from cfd.tetwild_process import run_tetwild
from foundation.errors import ComputationError, InputError
from foundation.geometry import (TET_FACES, orient_tets_positive, signed_volume, tet_dihedral_angles_deg,
                                 tet_face_area_vectors, tet_signed_volumes)
from foundation.surface_validity import check_surface

TOLERANCE = 0.02
# target edge at a cap rim, in cap radii; what keeps a cap's area within the check is the
# envelope (ENVELOPE_EDGES), which fTetWild may not cut a chord deeper than; the trade-off of
# both against time is in benchmarks/results_meshing.md
CAP_EDGE_RADII = 0.5
# fTetWild's envelope (the surface's allowed deviation) in units of the target edge
ENVELOPE_EDGES = 0.05
# ... and in units of the smallest cap radius
ENVELOPE_CAP_RADII = 0.02
# fTetWild runs per mesh before a failed tagging check is final (see `volume_mesh`)
MESH_ATTEMPTS = 2
# target edge outside the lumen, in units of the target edge (see `sizing_field`)
OUTSIDE_EDGE_FACTOR = 8.0
# fTetWild's tetrahedra with a dihedral angle below this get local flips (`cfd.tet_repair`)
FLIP_BELOW_DEG = 15.0
# fTetWild's own input simplification (edge collapses within the envelope) is off: on a refined
# network surface it took a fifth of fTetWild's time and slowed the rest, at about the same quality
# (benchmarks/results_meshing.md, "fTetWild's input simplification")
TETWILD_SIMPLIFY = False


@dataclass
class MeshOptions:
    """Meshing parameters; lengths in mm."""

    edge_mm: float | None = None
    epsilon_rel: float | None = None
    tolerance: float = TOLERANCE
    normal_tolerance_deg: float = 30.0
    stop_energy: float = 10.0
    # fewer passes than fTetWild's default, at the same minimum dihedral angle on our lumens
    # (benchmarks/results_meshing.md)
    num_opt_iter: int = 20
    num_threads: int = 0
    # fTetWild's seed (its triangle insertion order): the same seed, the same mesh
    seed: int = 0


def default_edge_mm(capped: CappedSurface, narrowest_radius_mm: float | None = None) -> float:
    """Half the narrowest tube radius (or, without a centerline, half the smallest cap radius),
    within [0.1, 2] mm; the caps are refined further by `sizing_field`."""
    radius = narrowest_radius_mm if narrowest_radius_mm is not None else min(c.radius_mm for c in capped.caps)
    return float(np.clip(0.5 * radius, 0.1, 2.0))


def sizing_field(capped: CappedSurface, edge_mm: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Background mesh for fTetWild: a regular grid of tetrahedra over the surface's box with
    the target edge at each grid point. It is `edge_mm` inside the lumen and within 1.5 grid
    steps of its wall, and at every cap (a slab one grid step either side of its plane) it falls
    to CAP_EDGE_RADII x the cap radius (so that the rims keep their area), growing back
    linearly over one more step. Everywhere else, i.e.
    outside the lumen, it is the coarse `outside_mm` returned with it.

    Why the coarse outside: fTetWild meshes and optimises the whole bounding box before it
    keeps the inside, and a branching collecting system fills little of its box; at one edge
    length everywhere most of the work goes into tetrahedra that are thrown away
    (benchmarks/results_meshing.md). Returns (points (n, 3) mm, tets (m, 4), values (n,) mm,
    outside_mm)."""
    v = capped.vertices
    lo, hi = v.min(axis=0) - 3 * edge_mm, v.max(axis=0) + 3 * edge_mm
    step = max(float(np.max(hi - lo)) / 40.0, 0.5 * edge_mm)
    outside_mm = OUTSIDE_EDGE_FACTOR * float(edge_mm)
    dims = np.maximum(np.ceil((hi - lo) / step).astype(int) + 1, 2)
    grid = pv.ImageData(dimensions=tuple(int(d) for d in dims), spacing=(step,) * 3, origin=tuple(lo))
    tet = grid.to_tetrahedra()
    pts = np.asarray(tet.points, dtype=np.float64)
    cells = np.asarray(tet.cells_dict[pv.CellType.TETRA], dtype=np.int32)
    surface = pv.PolyData(v, np.c_[np.full(len(capped.faces), 3), capped.faces].ravel())
    inside = np.asarray(pv.PolyData(pts).select_interior_points(surface, check_surface=False)
                        .point_data["selected_points"]).astype(bool)
    near_wall = cKDTree(v).query(pts)[0] < 1.5 * step
    values = np.where(inside | near_wall, float(edge_mm), outside_mm)
    for cap in capped.caps:  # a handful of caps, vectorised over background points
        # fine only in a slab one grid step either side of the cap plane (the background tets
        # interpolate, so the rim needs fine values on both sides); a whole ball around each
        # cap is slower for the same rims (benchmarks/results_meshing.md)
        fine = min(edge_mm, CAP_EDGE_RADII * cap.radius_mm)
        rel = pts - cap.centroid
        across = np.abs(rel @ cap.normal)
        radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - across ** 2, 0.0))
        ramp = np.maximum(across - step, radial - cap.loop_max_radius_mm - step) / step
        local = np.where(ramp < 1.0, fine + (edge_mm - fine) * np.clip(ramp, 0, 1), np.inf)
        values = np.minimum(values, local)
    return pts, cells, values, outside_mm


@contextlib.contextmanager
def private_working_directory() -> Iterator[str]:
    """Run the block in a fresh temporary working directory, removed afterwards. fTetWild
    writes a scratch file (__tracked_surface.stl) into the working directory: in a private one,
    two meshing jobs in one folder cannot overwrite each other's, and nothing lands in the
    user's folder."""
    with tempfile.TemporaryDirectory(prefix="kidmesh-tetwild-") as scratch:
        previous = os.getcwd()
        os.chdir(scratch)
        try:
            yield scratch
        finally:
            os.chdir(previous)


def tetrahedralize(capped: CappedSurface, edge_mm: float, epsilon_rel: float | None = None,
                   stop_energy: float = 10.0, num_threads: int = 0, num_opt_iter: int = 20,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """pytetwild on the capped surface, reproducibly: the same surface, options and `seed` give
    the same mesh (`cfd.tetwild_process`; any thread count in the measured runs). Returns
    (points (n, 3) mm, tets (m, 4) positively oriented, info with the envelope in mm, the seed,
    whether it was pinned and the number of re-ordered tetrahedra)."""
    if not 0.01 <= edge_mm <= 50:
        raise InputError(f"edge length {edge_mm} mm is outside 0.01-50 mm")
    v = capped.vertices
    diag = float(np.linalg.norm(np.ptp(v, axis=0)))
    if epsilon_rel is None:
        # envelope a twentieth of the edge and a fiftieth of the smallest cap radius (a cap loses
        # area in proportion to envelope / radius: benchmarks/results_meshing.md), and not looser
        # than twice fTetWild's default (1e-3 diag)
        smallest_cap = min((c.radius_mm for c in capped.caps), default=np.inf)
        envelope = min(ENVELOPE_EDGES * edge_mm, ENVELOPE_CAP_RADII * smallest_cap)
        epsilon_rel = float(min(2e-3, envelope / diag))
    bg_points, bg_tets, bg_values, outside_mm = sizing_field(capped, edge_mm)
    t0 = time.perf_counter()
    points, tets, pinned = run_tetwild(
        v, capped.faces, {"edge_length_abs": outside_mm, "epsilon": epsilon_rel, "stop_energy": stop_energy,
                          "num_threads": num_threads, "num_opt_iter": num_opt_iter,
                          "simplify": TETWILD_SIMPLIFY, "quiet": True},
        (bg_points, bg_tets, bg_values), seed)
    elapsed = time.perf_counter() - t0
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    if len(tets) == 0:
        raise ComputationError("pytetwild returned no tetrahedra")
    used, inverse = np.unique(tets, return_inverse=True)
    points, tets = points[used], inverse.reshape(-1, 4)
    vol = tet_signed_volumes(points, tets)
    scale = float(np.mean(np.abs(vol)))
    degenerate = np.abs(vol) <= 1e-10 * scale
    if np.any(degenerate):
        raise ComputationError(f"pytetwild produced {int(degenerate.sum())} degenerate tetrahedra")
    tets, negative = orient_tets_positive(points, tets)
    points, tets, repair = repair_tetrahedra(points, tets, FLIP_BELOW_DEG)
    return points, tets, {"edge_mm": float(edge_mm), "epsilon_rel": epsilon_rel,
                          "envelope_mm": epsilon_rel * diag, "reordered_tetrahedra": int(negative.sum()),
                          "repair": repair, "split_boundary_locked_tetrahedra": repair["split_locked"],
                          "outside_edge_mm": outside_mm, "tetwild_simplify": TETWILD_SIMPLIFY, "seed": int(seed),
                          "reproducible": pinned > 0, "tetwild_seconds": round(elapsed, 3)}


def tag_boundary(points: np.ndarray, tets: np.ndarray, capped: CappedSurface, envelope_mm: float,
                 edge_mm: float, normal_tolerance_deg: float = 30.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, dict[str, int]]]:
    """Boundary triangles (k, 3) outward, their owner tets (k,), face ids (k,), and per cap the
    numbers of triangles that passed its plane, normal and loop tests but were left to the wall:
    "nearer_the_wall" (the centroid is nearer another part of the capped surface than the cap,
    by more than the envelope) and "detached" (apart from the cap's patch)."""
    bfaces, owners = boundary_faces_of_tets(tets, points)
    tri = points[bfaces]
    centroid = tri.mean(axis=1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    ids = np.full(len(bfaces), WALL_ID, dtype=np.int64)
    claimed = np.zeros(len(bfaces), dtype=np.int64)
    detached: dict[str, int] = {}
    off_cap: dict[str, int] = {}
    input_surface = surface_polydata(capped.vertices, capped.faces)

    def distance_to(surface, triangles: np.ndarray) -> np.ndarray:
        _, closest = surface.find_closest_cell(centroid[triangles], return_closest_point=True)
        return np.linalg.norm(np.asarray(closest).reshape(-1, 3) - centroid[triangles], axis=1)

    plane_tol = 2.0 * envelope_mm + 0.01 * edge_mm
    cos_tol = np.cos(np.radians(normal_tolerance_deg))
    for cap in capped.caps:  # one pass per cap (a handful), vectorised over triangles
        rel = centroid - cap.centroid
        on_plane = np.abs(rel @ cap.normal) <= plane_tol
        aligned = normal @ cap.normal >= cos_tol
        u, w = cap.basis()
        cand = np.flatnonzero(on_plane & aligned)
        p2 = np.stack([rel[cand] @ u, rel[cand] @ w], axis=1)
        loop = MplPath(cap.loop_2d)
        inside = loop.contains_points(p2)
        if not np.all(inside):
            out = np.flatnonzero(~inside)
            inside[out] = distance_to_polygon(p2[out], cap.loop_2d) <= edge_mm
        # as near this cap as to anything on the capped surface (within the envelope, which
        # settles the ties at the rim), not nearer a wall that runs close behind it
        hit = cand[inside]
        if len(hit):
            cap_surface = surface_polydata(capped.vertices, capped.faces[capped.face_ids == cap.id])
            hit = hit[distance_to(cap_surface, hit) <= distance_to(input_surface, hit) + envelope_mm]
        off_cap[cap.name] = int(inside.sum() - len(hit))
        kept = _main_patch(points, bfaces, hit)
        detached[cap.name] = int(len(hit) - len(kept))
        hit = kept
        ids[hit] = cap.id
        claimed[hit] += 1
    if np.any(claimed > 1):
        raise ComputationError(f"{int((claimed > 1).sum())} boundary triangles match two caps; the "
                               "caps are too close for this edge length")
    return bfaces, owners, ids, {"nearer_the_wall": off_cap, "detached": detached}


def _main_patch(points: np.ndarray, bfaces: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """The triangles of `hit` (indices into bfaces) in its largest edge-connected patch by area.

    A cap is one planar disc. A wall triangle next to the rim can pass the plane, normal and
    loop tests where the wall meets the cap at a shallow angle; such a triangle touches the
    cap's patch at most at a vertex, so it stays wall (benchmarks/results_meshing.md,
    "Cap tags nearest the cap")."""
    if len(hit) < 2:
        return hit
    n_parts, label = connected_components(face_adjacency(bfaces[hit]), directed=False)
    if n_parts == 1:
        return hit
    area = np.bincount(label, weights=triangle_areas(points, bfaces[hit]), minlength=n_parts)
    return hit[label == int(np.argmax(area))]


def _patch_count(faces: np.ndarray) -> int:
    if len(faces) == 0:
        return 0
    return int(connected_components(face_adjacency(faces), directed=False)[0])


def mesh_quality(points: np.ndarray, tets: np.ndarray) -> dict[str, Any]:
    """Dihedral angles (deg: min, 1st percentile, median, max) and radius ratio
    3 r_in / r_circ (1 for the regular tetrahedron; min, 1st percentile, median)."""
    p = points[tets]                                      # (m, 4, 3)
    area = np.linalg.norm(tet_face_area_vectors(points, tets), axis=2)   # twice the face areas (m, 4)
    dihedral = tet_dihedral_angles_deg(points, tets)      # (m, 6)
    vol = np.abs(tet_signed_volumes(points, tets))
    r_in = 3 * vol / (0.5 * area.sum(axis=1))
    e = lambda i, j: np.linalg.norm(p[:, i] - p[:, j], axis=1)  # noqa: E731
    aa, bb, cc = e(0, 1) * e(2, 3), e(0, 2) * e(1, 3), e(0, 3) * e(1, 2)
    prod = (aa + bb + cc) * (aa + bb - cc) * (aa - bb + cc) * (-aa + bb + cc)
    r_circ = np.sqrt(np.maximum(prod, 0)) / (24 * np.maximum(vol, 1e-300))
    ratio = 3 * r_in / np.maximum(r_circ, 1e-300)
    edges = np.concatenate([e(0, 1), e(0, 2), e(0, 3), e(1, 2), e(1, 3), e(2, 3)])
    return {
        "dihedral_deg": {"min": float(dihedral.min()), "p01": float(np.percentile(dihedral, 1)),
                         "median": float(np.median(dihedral)), "max": float(dihedral.max())},
        "radius_ratio": {"min": float(ratio.min()), "p01": float(np.percentile(ratio, 1)),
                         "median": float(np.median(ratio))},
        "edge_mm": {"min": float(edges.min()), "median": float(np.median(edges)),
                    "max": float(edges.max())},
    }


@dataclass
class MeshResult:
    mesh: TaggedMesh
    report: dict[str, Any] = field(default_factory=dict)


def volume_mesh(capped: CappedSurface, options: MeshOptions | None = None,
                narrowest_radius_mm: float | None = None) -> MeshResult:
    """Tetrahedralize, tag and check. Raises ComputationError naming the failed check."""
    opt = options or MeshOptions()
    edge = opt.edge_mm if opt.edge_mm is not None else default_edge_mm(capped, narrowest_radius_mm)
    # now and then an fTetWild mesh leaves a cap in two patches; the next seed is another draw
    # (and the same one on every rerun). Failures are kept in the report; the error of the last
    # attempt is raised when every attempt fails.
    failed_attempts = []
    for attempt in range(1, MESH_ATTEMPTS + 1):
        points, tets, info = tetrahedralize(capped, edge, opt.epsilon_rel, opt.stop_energy, opt.num_threads,
                                            opt.num_opt_iter, opt.seed + attempt - 1)
        bfaces, owners, ids, left = tag_boundary(points, tets, capped, info["envelope_mm"], edge,
                                                 opt.normal_tolerance_deg)
        try:
            checks = check_tagged_mesh(points, tets, bfaces, ids, capped, opt.tolerance)
            break
        except ComputationError as err:
            if attempt == MESH_ATTEMPTS:
                raise
            failed_attempts.append(str(err))
    info["failed_attempts"] = failed_attempts
    info["cap_triangles_left_to_the_wall"] = left
    faces = [FaceInfo(name="wall", id=WALL_ID, role="wall",
                      area_mm2=float(triangle_areas(points, bfaces[ids == WALL_ID]).sum()),
                      centroid=points[bfaces[ids == WALL_ID]].mean(axis=(0, 1)).tolist(),
                      normal=[0.0, 0.0, 0.0], radius_mm=0.0)]
    for cap in capped.caps:
        sel = bfaces[ids == cap.id]
        area = float(triangle_areas(points, sel).sum())
        faces.append(FaceInfo(name=cap.name, id=cap.id, role=cap.role, area_mm2=area,
                              centroid=[float(c) for c in cap.centroid],
                              normal=[float(c) for c in cap.normal],
                              radius_mm=float(np.sqrt(area / np.pi))))
    quality = mesh_quality(points, tets)
    counts = {"points": int(len(points)), "tetrahedra": int(len(tets)),
              "boundary_triangles": int(len(bfaces)),
              "boundary_triangles_per_face": {f.name: int(np.sum(ids == f.id)) for f in faces}}
    report = {"tetrahedralization": info, "checks": checks, "quality": quality, "counts": counts,
              "caps": [c.as_dict() for c in capped.caps]}
    mesh = TaggedMesh(points_mm=points, tets=tets, boundary_faces=bfaces, boundary_face_ids=ids,
                      boundary_face_tets=owners, faces=faces)
    return MeshResult(mesh=mesh, report=report)


def check_tagged_mesh(points: np.ndarray, tets: np.ndarray, bfaces: np.ndarray, ids: np.ndarray,
                      capped: CappedSurface, tolerance: float = TOLERANCE) -> dict[str, Any]:
    """The checks of the module docstring; returns their measured values, raises
    ComputationError listing every failure."""
    failures = []
    vol = tet_signed_volumes(points, tets)
    if np.any(vol <= 0):
        failures.append(f"{int((vol <= 0).sum())} tetrahedra are inverted or degenerate")
    # one connected domain (through shared faces)
    key = np.sort(tets[:, TET_FACES].reshape(-1, 3), axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    owner = np.repeat(np.arange(len(tets)), 4)
    order = np.argsort(inv, kind="stable")
    same = inv[order][1:] == inv[order][:-1]
    a, b = owner[order][:-1][same], owner[order][1:][same]
    n_domains = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(len(tets),) * 2),
                                     directed=False)[0]
    if n_domains != 1:
        failures.append(f"the volume mesh has {n_domains} disconnected parts")
    mesh_volume = float(vol.sum())
    surface_volume = signed_volume(capped.vertices, capped.faces)
    vol_err = abs(mesh_volume - surface_volume) / surface_volume
    if vol_err > tolerance:
        failures.append(f"mesh volume {mesh_volume:.2f} mm3 differs from the surface's "
                        f"{surface_volume:.2f} mm3 by {100 * vol_err:.2f} % (> {100 * tolerance:g} %)")
    caps = {}
    for cap in capped.caps:
        sel = bfaces[ids == cap.id]
        area = float(triangle_areas(points, sel).sum())
        err = abs(area - cap.area_mm2) / cap.area_mm2
        patches = _patch_count(sel)
        caps[cap.name] = {"area_mm2": area, "surface_area_mm2": cap.area_mm2,
                          "relative_error": err, "triangles": int(len(sel)), "patches": patches}
        if len(sel) == 0:
            failures.append(f"cap {cap.name} received no boundary triangle")
        elif patches != 1:
            failures.append(f"cap {cap.name} is tagged in {patches} separate patches")
        if err > tolerance:
            failures.append(f"cap {cap.name} area {area:.3f} mm2 differs from the surface cap's "
                            f"{cap.area_mm2:.3f} mm2 by {100 * err:.2f} % (> {100 * tolerance:g} %)")
    if failures:
        raise ComputationError("the volume mesh failed its checks: " + "; ".join(failures) +
                               " (try a smaller --edge-mm)")
    return {"volume_mm3": mesh_volume, "surface_volume_mm3": surface_volume,
            "volume_relative_error": vol_err, "caps": caps, "tolerance": tolerance,
            "every_boundary_triangle_tagged_once": True, "inverted_or_degenerate_tetrahedra": 0}


def coarsen_surface(vertices: np.ndarray, faces: np.ndarray, edge_mm: float
                    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Quadric decimation (volume-preserving) of a surface much finer than the target edge, to
    about edge/1.5 mean edge length: fTetWild's time grows with the input size, not only with
    the output's. Returns (vertices, faces, info) with an upper bound of the deviation (mm): the
    largest distance of an original vertex to its nearest kept vertex.

    Decimation can fold a thin wall over (and capping then refuses the surface), so the
    result is checked: a surface that is not simulation-ready is decimated half as much, and
    failing that the input is meshed as it is (slower, never wrong); `info` says which."""
    poly = surface_polydata(vertices, faces)
    spacing = edge_mm / 1.5
    target = poly.area / (0.433 * spacing ** 2)
    reduction = 1.0 - target / len(faces)
    if reduction < 0.2:
        return vertices, faces, {"decimated": False}
    rejected = []
    for fraction in (min(reduction, 0.98), 0.5 * min(reduction, 0.98)):
        coarse = poly.decimate(float(fraction), volume_preservation=True)
        v = np.asarray(coarse.points, dtype=np.float64)
        f = np.asarray(coarse.faces, dtype=np.int64).reshape(-1, 4)[:, 1:]
        check = check_surface(v, f)
        if not check.simulation_ready:
            rejected.append({"reduction": float(fraction), "reasons": check.reasons})
            continue
        bound = float(cKDTree(v).query(vertices)[0].max())
        return v, f, {"decimated": True, "faces_before": int(len(faces)), "faces_after": int(len(f)),
                      "reduction": float(fraction), "rejected": rejected, "max_deviation_bound_mm": bound,
                      "volume_change_relative": float(abs(signed_volume(v, f) - signed_volume(vertices, faces))
                                                      / signed_volume(vertices, faces))}
    return vertices, faces, {"decimated": False, "rejected": rejected}


@dataclass
class PipelineOptions:
    """Everything `mesh_from_surface` needs; lengths in mm, landmarks world mm."""

    outlets: list[np.ndarray] = field(default_factory=list)
    inlets: list[np.ndarray] = field(default_factory=list)
    single_inlet: bool = False
    edge_mm: float | None = None
    extension_radii: float = 0.0
    clip_radii: float = 1.0
    cap_open_ends: bool = False
    max_landmark_distance_mm: float = 5.0
    coarsen: bool = True
    centerline_spacing_mm: float | None = None
    mesh: MeshOptions = field(default_factory=MeshOptions)


def mesh_from_surface(vertices: np.ndarray, faces: np.ndarray, options: PipelineOptions,
                      source: str | None = None) -> tuple[MeshResult, CappedSurface]:
    """Closed surface (or, with `cap_open_ends`, a surface with planar open ends) -> checked,
    tagged tetrahedral mesh. Raises NotAcceptedError for a surface that is not
    simulation-ready, InputError for bad landmarks, ComputationError for failed detection,
    cutting or meshing. The report lists every stage's measurements."""
    t0 = time.perf_counter()
    report: dict[str, Any] = {"source": source}
    landmarks = {**{f"outlet {i + 1}": p for i, p in enumerate(options.outlets)},
                 **{f"inlet {i + 1}": p for i, p in enumerate(options.inlets)}}
    open_loops = boundary_loops(faces) if options.cap_open_ends else []
    if open_loops:
        capped, centerline, specs = _capped_open_ends(vertices, faces, options, landmarks, source, report)
        cuts: list[dict[str, Any]] = []
    else:
        faces = _outward(vertices, faces, report)
        require_simulation_ready(vertices, faces, source)
        check_landmarks(vertices, faces, landmarks, options.max_landmark_distance_mm)
        centerline = extract_centerline(vertices, faces, options.centerline_spacing_mm)
        specs = assign_boundaries(centerline, options.outlets, options.inlets, options.single_inlet)
        if options.coarsen:
            narrow = min(e.radius_mm for e in centerline.tube_ends)
            target = min(options.edge_mm if options.edge_mm is not None else 0.5 * narrow,
                         CAP_EDGE_RADII * narrow * 2)
            vertices, faces, report["coarsening"] = coarsen_surface(vertices, faces, target)
        capped, cuts = clip_and_cap(vertices, faces, specs, options.clip_radii,
                                    options.extension_radii, centerline.pelvis_centre,
                                    centerline.pelvis_radius_mm)
    report["validation"] = validation_report(capped.vertices, capped.faces)
    if not report["validation"]["simulation_ready"]:
        raise ComputationError("the capped surface is not simulation-ready: "
                               + "; ".join(report["validation"]["reasons"]))
    report["centerline"] = {"spacing_mm": centerline.spacing_mm,
                            "pelvis_centre_mm": centerline.pelvis_centre.tolist(),
                            "pelvis_radius_mm": centerline.pelvis_radius_mm,
                            "tube_ends": [e.as_dict() for e in centerline.tube_ends],
                            "candidates": [e.candidate_dict() for e in centerline.ends],
                            **centerline.diagnostics}
    # cutting may merge ends (two skeleton ends of one cupped calyx share one cut)
    report["boundaries"] = [c.pop("boundary") for c in cuts] if cuts else [s.as_dict() for s in specs]
    report["cuts"] = cuts
    narrowest = min((e.radius_mm for e in centerline.tube_ends), default=None)
    mesh_opt = MeshOptions(**{**options.mesh.__dict__})
    if options.edge_mm is not None:
        mesh_opt.edge_mm = options.edge_mm
    edge = mesh_opt.edge_mm if mesh_opt.edge_mm is not None else default_edge_mm(capped, narrowest)
    mesh_opt.edge_mm = edge
    t_mesh = time.perf_counter()
    result = volume_mesh(capped, mesh_opt)
    result.report = {**report, **result.report,
                     "timing_s": {"surface_stages": round(t_mesh - t0, 3),
                                  "volume_mesh": round(time.perf_counter() - t_mesh, 3)}}
    return result, capped


def _outward(vertices: np.ndarray, faces: np.ndarray, report: dict[str, Any]) -> np.ndarray:
    """`faces`, re-wound when the surface is closed, manifold and wound inward (`wound_inward`:
    the re-winding loses nothing); `report["orientation"]` says whether that happened."""
    inward = wound_inward(vertices, faces)
    report["orientation"] = {"reoriented": inward}
    if not inward:
        return faces
    report["orientation"].update(
        signed_volume_before_mm3=float(signed_volume(vertices, faces)),
        detail="the surface was closed and manifold but wound inward (normals pointing into the lumen, "
               "as some tools write it); every face was re-wound, nothing else changed")
    return np.ascontiguousarray(np.asarray(faces)[:, ::-1])


def _capped_open_ends(vertices: np.ndarray, faces: np.ndarray, options: PipelineOptions,
                      landmarks: dict[str, np.ndarray], source: str | None, report: dict[str, Any]
                      ) -> tuple[CappedSurface, Centerline, list]:
    """The open ends capped as the flow boundaries and named by their roles (landmarks or the
    anatomy rule); an inward surface (judged once capped) is re-wound first."""
    pre, _ = close_open_ends(vertices, faces)
    if wound_inward(pre.vertices, pre.faces):
        _outward(pre.vertices, pre.faces, report)
        pre, _ = close_open_ends(vertices, np.ascontiguousarray(np.asarray(faces)[:, ::-1]))
    else:
        report["orientation"] = {"reoriented": False}
    require_simulation_ready(pre.vertices, pre.faces, source)
    check_landmarks(pre.vertices, pre.faces, landmarks, options.max_landmark_distance_mm)
    centerline = extract_centerline(pre.vertices, pre.faces, options.centerline_spacing_mm)
    ends = _cap_ends(pre, centerline)
    cap_centerline = Centerline(ends=list(ends.values()), pelvis_centre=centerline.pelvis_centre,
                                pelvis_radius_mm=centerline.pelvis_radius_mm,
                                spacing_mm=centerline.spacing_mm,
                                n_skeleton_voxels=centerline.n_skeleton_voxels)
    specs = assign_boundaries(cap_centerline, options.outlets, options.inlets, options.single_inlet)
    by_end = {id(e): cid for cid, e in ends.items()}
    names = {by_end[id(s.end)]: (s.name, s.role) for s in specs}
    if len(names) != len(pre.caps):
        missing = [c.name for c in pre.caps if c.id not in names]
        raise InputError(f"the surface has {len(pre.caps)} open ends but only {len(names)} got a "
                         f"role ({', '.join(missing)} left): give one landmark per open end", source)
    report["open_ends_capped"] = len(pre.caps)
    return rename_caps(pre, dict(sorted(names.items(), key=lambda kv: _role_order(kv[1])))), centerline, specs


def _role_order(name_role: tuple[str, str]) -> tuple[int, str]:
    return ({"outlet": 0, "inlet": 1}.get(name_role[1], 2), name_role[0])


def _cap_ends(capped: CappedSurface, centerline) -> dict[int, Any]:
    """One TubeEnd per open-end cap (tip at the cap centroid, radius the cap's), with the path
    length of the nearest centerline end, so that landmarks and the anatomy rule apply."""
    ends = {}
    for cap in capped.caps:
        d = [float(np.linalg.norm(e.tip - cap.centroid)) for e in centerline.ends]
        near = centerline.ends[int(np.argmin(d))] if d else None
        path = near.path_length_mm + min(d) if near is not None else 0.0
        # the tube length is that of the nearest centerline end: the anatomy rule compares them
        length = near.length_mm + min(d) if near is not None else 0.0
        ends[cap.id] = TubeEnd(tip=cap.centroid.copy(), radius_mm=cap.radius_mm, length_mm=length,
                               path_length_mm=path, points=cap.centroid[None], arc_mm=np.zeros(1),
                               radii_mm=np.array([cap.radius_mm]), significant=True)
    return ends
