"""The Anderson-Hynes dismembered pyeloplasty as geometry: the narrowed UPJ segment replaced by a
wide, funnel-shaped anastomosis, optionally with a reduced (trimmed) redundant pelvis.

Method (independent of any phantom's model of the operation; it sees only the surface):
  1. the narrowing and the centerline path with its radii (`cfd.pyeloplasty.narrowing`);
  2. the closed surface rasterised (`cfd.lumen.voxelize_closed`) at a fifth of the smaller of
     the target and ureter radii (0.1-0.3 mm), so that what the result keeps narrow is at least
     five voxels in radius; the narrowing itself is replaced, so its own radius does not set it;
  3. optional pelvis reduction by a fraction F of the pelvis radius: the pelvis body (the part of
     the lumen that a ball of half the pelvis radius sweeps) is eroded by F x its radius; the
     lumen within F x radius + `PELVIS_COLLAR_MM` of the body (the tubes' bases and the crevices
     around them) goes with the removed shell, and each tube end's centerline is swept with its
     own radius across it, so that every calyx and the ureter stay joined to the smaller pelvis;
  4. the funnel added (union) as balls swept along the path: the target radius over the narrowed
     segment and beyond it until the ureter regains the target (the spatulated anastomosis,
     at least `SPATULATION_RADII` target radii long), a cosine taper to the ureter's own radius
     below, and above it a cosine funnel widening to `FUNNEL_TOP_RATIO` x the target where the
     lumen's inscribed radius is at least that / `WALL_CLEARANCE`, its wall no steeper than
     `FUNNEL_WALL_SLOPE` on average;
  5. the surface extracted (`cfd.lumen.mask_to_surface`, `SMOOTHING_ITERATIONS` Taubin steps); away from the voxels that changed
     (farther than `KEEP_FROM_VOXELS` voxels) each vertex is put back on the input surface (its
     nearest input vertex's tangent plane), so that the rest of the lumen keeps its exact shape;
  6. the result checked (`foundation.surface_validity.check_surface`): closed, genus 0, no
     self-intersection; if putting vertices back broke a check, the plain extracted surface is
     used; if that fails too, ComputationError;
  7. decimated back to the input's mean edge length, or half the target radius where that is
     finer (`cfd.volume_mesh.coarsen_surface`, which keeps the finer surface when a coarser one
     fails the checks), so that the virtual post meshes like the pre-operative surface.
Coordinates and lengths are world millimetres; volumes in the record are mL.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from cfd.lumen import Grid, mask_to_surface, voxelize_closed
from cfd.pyeloplasty.arguments import check_options
from cfd.pyeloplasty.narrowing import (
    STEP_MM,
    UPJNarrowing,
    find_upj_narrowing,
    section_radii,
)
from cfd.volume_mesh import coarsen_surface
from foundation.errors import ComputationError, InputError
from foundation.geometry import checked_surface_arrays, signed_volume
from foundation.surface_validity import check_surface

FUNNEL_TOP_RATIO = 2.0       # the funnel's radius at its pelvis end / the target radius
FUNNEL_WALL_SLOPE = 0.5      # steepest mean dr/ds of the funnel's wall
WALL_CLEARANCE = 0.8         # the funnel's top ball fills at most 80 % of the lumen's inscribed radius
SPATULATION_RADII = 2.0      # least length of the anastomosis beyond the narrowing, in target radii
TAPER_RADII = 2.0            # length of the taper to the ureter below, in target radii
REGAINED = 0.95              # the ureter has regained the target where its radius is 95 % of it
KEEP_FROM_VOXELS = 3.0       # vertices this far from any changed voxel go back on the input surface
BLEND_VOXELS = 3.0           # ... fully from this many voxels farther on
MAX_VOXELS = 30_000_000
OUTPUT_EDGE_FACTOR = 1.5     # `coarsen_surface` aims at edge / 1.5: this gives the wanted mean edge
PELVIS_COLLAR_MM = 1.0       # the pelvis reaches this far beyond its ball-swept body into the tubes' bases
VOXELS_PER_RADIUS = 5.0      # the spacing resolves the target and ureter radii by this many voxels
SMOOTHING_ITERATIONS = 5     # Taubin steps on the extracted surface: 20 narrow a 5-voxel tube by 8 %


def _spacing(vertices: np.ndarray, narrowing: UPJNarrowing, target: float, margin_mm: float) -> float:
    """Voxel spacing (mm): a fifth of the smaller of target and ureter radii, in 0.1-0.3 mm,
    coarsened to stay within MAX_VOXELS."""
    h = float(np.clip(min(target, narrowing.ureter_radius_mm) / VOXELS_PER_RADIUS, 0.1, 0.3))
    count = float(np.prod((np.ptp(vertices, axis=0) + 2 * margin_mm) / h))
    return h * max(1.0, (count / MAX_VOXELS) ** (1.0 / 3.0))


def _paint_balls(mask: np.ndarray, grid: Grid, centres: np.ndarray, radii: np.ndarray) -> None:
    """Set every voxel of `mask` whose centre lies in one of the balls (centres (k, 3) mm,
    radii (k,) mm); balls beyond the grid are clipped."""
    h, shape = grid.spacing, np.array(mask.shape)
    for c, r in zip(centres, radii):      # one small box per ball, vectorised inside it
        lo = np.maximum(np.floor((c - r - grid.origin) / h).astype(int), 0)
        hi = np.minimum(np.ceil((c + r - grid.origin) / h).astype(int) + 1, shape)
        if np.any(hi <= lo):
            continue
        axes = [grid.origin[d] + h * np.arange(lo[d], hi[d]) - c[d] for d in range(3)]
        inside = (axes[0][:, None, None] ** 2 + axes[1][None, :, None] ** 2 + axes[2][None, None, :] ** 2) <= r * r
        mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] |= inside


def _sample(volume: np.ndarray, grid: Grid, points: np.ndarray) -> np.ndarray:
    """Trilinear samples (k,) of a voxel array at `points` (k, 3) mm (nearest edge value outside)."""
    index = ((np.asarray(points) - grid.origin) / grid.spacing).T
    return ndimage.map_coordinates(volume.astype(np.float64), index, order=1, mode="nearest")


def _cosine(s: np.ndarray, s0: float, s1: float, r0: float, r1: float) -> np.ndarray:
    """r0 at s0 to r1 at s1 along a half cosine (zero slope at both ends)."""
    t = np.clip((s - s0) / max(s1 - s0, 1e-9), 0.0, 1.0)
    return r1 + (r0 - r1) * 0.5 * (1.0 + np.cos(np.pi * t))


def funnel_profile(narrowing: UPJNarrowing, target: float, inscribed_mm: np.ndarray,
                   step_mm: float) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Ball centres (k, 3) mm and radii (k,) mm every `step_mm` along the path, and the arc
    positions (mm from the pelvis) of the funnel's top, the anastomosis and the taper's end.
    `inscribed_mm` (stations,): the lumen's inscribed radius at each station (after any pelvis
    reduction), which places the funnel's top inside the pelvis."""
    path = narrowing.path
    s, r = path.s_mm, path.radius_mm
    last = len(s) - 1 - int(np.ceil(1.0 / STEP_MM))
    i_p = int(np.searchsorted(s, narrowing.s_start_mm))
    i_d = int(np.searchsorted(s, narrowing.s_end_mm))
    regained = np.flatnonzero((np.arange(len(s)) > i_d) & (r >= REGAINED * target))
    i_a = int(regained[0]) if len(regained) else i_d
    i_a = min(max(i_a, i_d + round(SPATULATION_RADII * target / STEP_MM)), last)
    i_e = min(i_a + round(TAPER_RADII * target / STEP_MM), last)
    top = FUNNEL_TOP_RATIO * target
    roomy = np.flatnonzero(inscribed_mm[:i_p] * WALL_CLEARANCE >= top)
    if len(roomy):
        i_f = int(roomy[-1])
    else:    # a pelvis too small for the full funnel: as wide as it allows
        i_f = int(np.argmax(inscribed_mm[:max(i_p, 1)]))
        top = max(target, WALL_CLEARANCE * float(inscribed_mm[i_f]))
    i_f = max(0, min(i_f, i_p - int(np.ceil((top - target) / FUNNEL_WALL_SLOPE / STEP_MM))))
    s_f, s_p, s_a, s_e = float(s[i_f]), float(s[i_p]), float(s[i_a]), float(s[i_e])
    bottom = min(target, float(r[i_e]))
    fine = np.arange(s_f, s_e + 1e-9, step_mm)
    radii = np.where(fine < s_p, _cosine(fine, s_f, s_p, top, target),
                     np.where(fine <= s_a, target, _cosine(fine, s_a, s_e, target, bottom)))
    centres = np.column_stack([np.interp(fine, s, path.points[:, d]) for d in range(3)])
    return centres, radii, {"funnel_top_arc_mm": s_f, "anastomosis_start_arc_mm": s_p,
                            "anastomosis_end_arc_mm": s_a, "taper_end_arc_mm": s_e,
                            "funnel_top_radius_mm": float(top), "taper_end_radius_mm": bottom}


def reduced_pelvis_mask(mask: np.ndarray, grid: Grid, narrowing: UPJNarrowing, fraction: float) -> np.ndarray:
    """The lumen mask with its pelvis eroded by `fraction` x the pelvis radius and every tube
    end's centerline swept across the removed shell with that tube's radius (see the module
    docstring, step 3). Returns a new mask."""
    h, r_p = grid.spacing, narrowing.pelvis_radius_mm
    depth = fraction * r_p
    core = ndimage.distance_transform_edt(mask) * h >= 0.5 * r_p
    near_body = ndimage.distance_transform_edt(~core) * h
    body = (near_body <= 0.5 * r_p) & mask
    labels, _ = ndimage.label(body)
    centre = np.clip(np.rint((narrowing.pelvis_centre_mm - grid.origin) / h).astype(int), 0, np.array(mask.shape) - 1)
    body = labels == labels[tuple(centre)]
    # the pelvis with the crevices where the tubes join it (a ball of half its radius misses them)
    pelvis = mask & (ndimage.distance_transform_edt(~body) * h <= depth + PELVIS_COLLAR_MM)
    kept = ndimage.distance_transform_edt(body) * h >= depth
    out = (mask & ~pelvis) | kept
    for end in narrowing.centerline.tube_ends:       # a handful of tube ends
        idx = np.clip(np.rint((end.points - grid.origin) / h).astype(int), 0, np.array(mask.shape) - 1)
        in_pelvis = pelvis[idx[:, 0], idx[:, 1], idx[:, 2]]
        if not in_pelvis.any():
            continue
        entry = int(np.argmax(in_pelvis))                 # the route runs tip -> pelvis
        inner = np.flatnonzero(kept[idx[:, 0], idx[:, 1], idx[:, 2]])
        radius = float(end.radii_mm[max(entry - 1, 0)])
        stop = len(end.points) if not len(inner) else min(len(end.points), int(inner[0]) + 1 + int(np.ceil(radius / h)))
        _paint_balls(out, grid, end.points[entry:stop], np.full(max(stop - entry, 0), radius))
    return out


def _keep_rest(new_v: np.ndarray, changed: np.ndarray, grid: Grid, vertices: np.ndarray,
               faces: np.ndarray) -> np.ndarray:
    """The new vertices (n, 3) with those away from the `changed` voxels put back on the input
    surface (their nearest input vertex's tangent plane; moves over 1.5 voxels are not made)."""
    h = grid.spacing
    distance = _sample(ndimage.distance_transform_edt(~changed), grid, new_v)      # in voxels
    weight = np.clip((distance - KEEP_FROM_VOXELS) / BLEND_VOXELS, 0.0, 1.0)
    weight = weight * weight * (3.0 - 2.0 * weight)
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    _, nearest = cKDTree(vertices).query(new_v)
    offset = np.einsum("ij,ij->i", new_v - vertices[nearest], normals[nearest])
    weight = np.where(np.abs(offset) <= 1.5 * h, weight, 0.0)
    return new_v - (weight * offset)[:, None] * normals[nearest]


def virtual_pyeloplasty(vertices: np.ndarray, faces: np.ndarray, radius_mm: float | None = None,
                        reduce_pelvis: float = 0.0, outlet_mm=None, source: str | Path | None = None
                        ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The virtual post-operative lumen of a pre-operative one (vertices (n, 3) mm, faces (m, 3),
    closed and outward). `radius_mm`: the anastomosis' radius (default the ureter's below the
    narrowing, at least the narrowest radius); `reduce_pelvis`: the pelvis radius removed, as a
    fraction in [0, 0.5] (`check_options`); `outlet_mm`: a (3,) landmark at the ureter's end. Returns (vertices,
    faces, record) with a JSON-ready record (see the module docstring). InputError for bad
    arguments, ComputationError (naming `source`) when there is no ureter or no narrowing, or the
    result fails the surface checks."""
    check_options(radius_mm, reduce_pelvis)
    v, f = checked_surface_arrays(vertices, faces)
    narrowing = find_upj_narrowing(v, f, outlet_mm, source)
    target = max(narrowing.ureter_radius_mm, narrowing.radius_mm) if radius_mm is None else float(radius_mm)
    if target <= narrowing.radius_mm:
        raise InputError(f"a target radius of {target:.3g} mm would not widen the narrowing (its radius is "
                         f"{narrowing.radius_mm:.3g} mm); give a larger --radius-mm", source)
    margin = FUNNEL_TOP_RATIO * target + 1.0
    h = _spacing(v, narrowing, target, margin)
    original, grid = voxelize_closed(v, f, h, margin_voxels=int(np.ceil(margin / h)) + 3)
    labels, count = ndimage.label(original)
    if count > 1:
        original = labels == 1 + int(np.argmax(ndimage.sum_labels(original, labels, np.arange(1, count + 1))))
    mask = reduced_pelvis_mask(original, grid, narrowing, reduce_pelvis) if reduce_pelvis > 0 else original.copy()
    inscribed = _sample(ndimage.distance_transform_edt(mask) * h, grid, narrowing.path.points)
    centres, radii, arcs = funnel_profile(narrowing, target, inscribed, 0.5 * h)
    _paint_balls(mask, grid, centres, radii)
    mask = ndimage.binary_fill_holes(mask)
    new_v, new_f = mask_to_surface(mask, grid, smoothing_iterations=SMOOTHING_ITERATIONS)
    kept_v = _keep_rest(new_v, mask ^ original, grid, v, f)
    report = check_surface(kept_v, new_f)
    kept = report.simulation_ready
    if not kept:
        kept_v, report = new_v, check_surface(new_v, new_f)
    if not report.simulation_ready:
        raise ComputationError("the virtual post-operative surface fails the surface checks: "
                               + "; ".join(report.reasons), source)
    # the voxels are far finer than the input; back to its edge length (finer at a narrow anastomosis)
    edge = min(mean_edge_mm(v, f), target / 2.0)
    out_v, out_f, decimation = coarsen_surface(kept_v, new_f, OUTPUT_EDGE_FACTOR * edge)
    report = check_surface(out_v, out_f)
    record = _record(narrowing, target, radii, arcs, h, v, f, out_v, out_f, report, kept, reduce_pelvis)
    record["target_from"] = "the ureter below the narrowing" if radius_mm is None else "given"
    record["output_edge_mm"] = round(edge, 3)
    record["decimation"] = decimation
    return out_v, out_f, record


def mean_edge_mm(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Mean edge length (mm) of a triangle mesh (vertices (n, 3) mm, faces (m, 3))."""
    corners = vertices[faces]
    return float(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).mean())


def _record(narrowing: UPJNarrowing, target: float, radii: np.ndarray, arcs: dict[str, float], h: float,
            v: np.ndarray, f: np.ndarray, new_v: np.ndarray, new_f: np.ndarray, report, kept: bool,
            fraction: float) -> dict[str, Any]:
    """The JSON-ready record of one virtual pyeloplasty (mm, mL)."""
    path = narrowing.path
    region = (path.s_mm >= arcs["anastomosis_start_arc_mm"]) & (path.s_mm <= arcs["anastomosis_end_arc_mm"])
    after, _ = section_radii(new_v, new_f, path.points[region], path.tangents[region])
    before_ml, after_ml = signed_volume(v, f) / 1000.0, signed_volume(new_v, new_f) / 1000.0
    checks = report.to_dict()
    return {
        "narrowing_before": narrowing.as_dict(),
        "target_radius_mm": round(target, 3),
        "funnel_length_mm": round(arcs["anastomosis_start_arc_mm"] - arcs["funnel_top_arc_mm"], 3),
        "anastomosis_length_mm": round(arcs["anastomosis_end_arc_mm"] - arcs["anastomosis_start_arc_mm"], 3),
        "arcs_from_pelvis_mm": {k: round(x, 3) for k, x in arcs.items()},
        "narrowest_radius_after_mm": round(float(np.nanmin(after)), 3) if np.isfinite(after).any() else None,
        "reduce_pelvis_fraction": fraction,
        "pelvis_reduction_mm": round(fraction * narrowing.pelvis_radius_mm, 3),
        "voxel_mm": round(h, 4),
        "rest_kept_on_input_surface": bool(kept),
        "volume_before_mL": round(before_ml, 4), "volume_after_mL": round(after_ml, 4),
        "volume_change_mL": round(after_ml - before_ml, 4),
        "surface_checks": {k: checks[k] for k in ("simulation_ready", "watertight", "outward", "genus",
                                                  "n_components", "n_self_intersecting_pairs",
                                                  "n_sharp_folds", "n_faces", "n_vertices", "reasons")},
        "funnel_max_radius_mm": round(float(radii.max()), 3),
    }
