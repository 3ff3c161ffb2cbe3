"""The deformation's starting mesh from the FEM's own segmentation
(`template_placement: segmentation_surface`, ours; the paper deforms its fixed template).

Why: the U-Net segments well, but from the moment-placed kidney template the stages cannot
carry a blob down a long ureter by learned displacements in the CPU budget (figures:
benchmarks/results_network.md, "Figures behind the constants"). Starting from the segmentation's own closed surface, the
stages only refine it. The surface is the main 26-connected component of the finest
segmentation (probability > 0.5; the largest, unless that is a ball beside a tube: a cyst), made
face-connected where it hangs together by an edge, with the tube-like pieces a sub-voxel stenosis
split off joined back along the image's brightest path (`kidmesh.start_mesh.gap_bridging`; the main
component alone if that gives no acceptable surface), holes filled, marching cubes (of the mask
with the FEM's probability placing its boundary between voxels, or of that field smoothed, least
first, where the surface has handles), its largest piece, Taubin smoothing (shrink-free) and
quadric decimation to about `n_vertices`. It is used only if it is
simulation-ready (closed, manifold, free of self-intersections, degenerate faces and sharp
folds), genus 0 and outward, so every output keeps the
template's guarantees. When no attempt gives one, a handle is cut where the FEM is least sure
(`HANDLE_CUT_ATTEMPTS`); failing that (too few voxels, a handle segmented with full confidence)
the caller falls back to the moment-placed template.

Coordinates are the network's normalised ones (voxel index i at 2 i / (S - 1) - 1, vertex column
k = array axis k).
"""
from __future__ import annotations

import numpy as np
import pyvista as pv
import torch
from scipy import ndimage
from skimage.measure import marching_cubes

from foundation.geometry import signed_volume
from foundation.surface_validity import check_surface
from kidmesh.start_mesh.gap_bridging import bridge_gaps, main_component

MIN_VOXELS = 8
TAUBIN_ITERATIONS = 20
TAUBIN_PASS_BAND = 0.1
# (Gaussian sigma in voxels, iso-level) tried in turn, least smoothing first. The raw mask's
# surface is the most faithful, but diagonal voxel steps often give it handles or split it
# (marching cubes joins voxels by faces, the component by corners); smoothing removes those at the
# price of thin tubes, and a lower level keeps a tube two voxels wide; the steps between beat
# any single one.
SURFACE_ATTEMPTS = ((0.0, 0.5), (0.4, 0.45), (0.5, 0.45), (0.5, 0.4), (0.6, 0.4), (0.7, 0.35), (0.85, 0.35),
                    (1.0, 0.35))
# Tried after every attempt above failed on every solid: a handle that smoothing does not close
# (a loop the FEM segmented with confidence, e.g. a ureter fused with the pelvis it runs beside)
# is cut where the FEM is least sure, by taking the surface at a higher level of the lightly
# smoothed probability. The surface then lies up to about half a voxel inside the segmentation,
# which beats the moment-placed template, the only other start.
HANDLE_CUT_ATTEMPTS = ((0.5, 0.6), (0.5, 0.7), (0.5, 0.8), (0.5, 0.9))


def _closed_genus0(v: np.ndarray, f: np.ndarray) -> bool:
    report = check_surface(v, f)
    # simulation-ready: closed, manifold, no self-intersection, no degenerate face, no sharp fold
    return bool(report.simulation_ready and report.genus == 0 and report.outward)


def _surface_of(field: np.ndarray, level: float, n_vertices: int, probability: torch.Tensor):
    pad = 3
    try:
        v, f, _, _ = marching_cubes(np.pad(field, pad), level)
    except (ValueError, RuntimeError):
        return None
    v = v - float(pad)
    # merging the points of a level crossing at a grid point collapses its triangles into
    # lines and vertices, which the decimation refuses: keep the triangles only
    mesh = pv.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel()).clean()
    mesh = pv.PolyData(mesh.points, mesh.faces).clean() if mesh.n_lines or mesh.n_verts else mesh
    mesh = mesh.connectivity("largest").extract_surface(algorithm="dataset_surface")
    if mesh.n_points < 4:
        return None
    mesh = mesh.smooth_taubin(n_iter=TAUBIN_ITERATIONS, pass_band=TAUBIN_PASS_BAND)
    candidates = []
    if mesh.n_points > n_vertices:
        candidates.append(mesh.decimate(1.0 - n_vertices / mesh.n_points))
        if mesh.n_points > 2 * n_vertices:          # a gentler reduction if the target breaks the surface
            candidates.append(mesh.decimate(1.0 - 2 * n_vertices / mesh.n_points))
    if mesh.n_points <= 3 * n_vertices:
        candidates.append(mesh)
    size = probability.shape[0]
    for cand in candidates:
        if cand.n_points < 4 or not cand.is_all_triangles:
            continue
        pts = np.asarray(cand.points, dtype=np.float64)
        faces = np.asarray(cand.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
        if signed_volume(pts, faces) < 0:
            faces = faces[:, [0, 2, 1]]
        if not _closed_genus0(pts, faces):
            continue
        normalised = pts * (2.0 / (size - 1)) - 1.0
        return (torch.as_tensor(normalised, dtype=torch.float32, device=probability.device),
                torch.as_tensor(faces, dtype=torch.long, device=probability.device))
    return None


# The solid decides which voxels are inside; the FEM's probability places the surface between
# them, closer to the truth than the binary solid's half-voxel steps.
SOFT_MARGIN = 0.02


def _soft_solid(solid: np.ndarray, probability: np.ndarray) -> np.ndarray:
    """The solid (S, S, S) bool as a field whose 0.5 level has the solid's voxels inside and the
    rest outside, placed between voxels by the FEM's probability (S, S, S): inside voxels keep
    their probability, at least 0.5 + SOFT_MARGIN; the outside voxels next to the solid theirs, at
    most 0.5 - SOFT_MARGIN; every other voxel 0."""
    near = ndimage.binary_dilation(solid, structure=np.ones((3, 3, 3), dtype=bool)) & ~solid
    field = np.zeros(solid.shape, dtype=np.float32)
    field[solid] = np.clip(probability[solid], 0.5 + SOFT_MARGIN, 1.0)
    field[near] = np.clip(probability[near], 0.0, 0.5 - SOFT_MARGIN)
    return field


def segmentation_surface(probability: torch.Tensor, n_vertices: int, image: torch.Tensor | None = None,
                         bridge_voxels: float = 0.0) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Closed genus-0 mesh of the segmentation `probability` (S, S, S) > 0.5: vertices (V, 3)
    float32 normalised on `probability`'s device, faces (F, 3) int64 outward, V about
    `n_vertices` (at most 3 n_vertices); None when no acceptable surface exists.
    image: the z-scored crop (S, S, S); with bridge_voxels > 0 the pieces of the segmentation
    that close are first joined along its brightest path (`kidmesh.start_mesh.gap_bridging`); if no
    acceptable surface of the joined solid exists, the main component alone is tried."""
    p = probability.detach().cpu().numpy().astype(np.float32)
    seg = p > 0.5
    if int(seg.sum()) < MIN_VOXELS:
        return None
    if image is not None and bridge_voxels > 0:
        joined, n_joined = bridge_gaps(seg, image.detach().cpu().numpy(), bridge_voxels)
        # Without a join, `joined` is the main component itself.
        solids = [joined, main_component(seg)] if n_joined else [joined]
    else:
        solids = [main_component(seg)]
    fields: dict[int, np.ndarray] = {}       # built when first needed: most volumes stop at the first
    for attempts in (SURFACE_ATTEMPTS, HANDLE_CUT_ATTEMPTS):
        for k, solid in enumerate(solids):
            if k not in fields:
                fields[k] = _soft_solid(ndimage.binary_fill_holes(solid), p)
            soft = fields[k]
            for sigma, level in attempts:
                field = ndimage.gaussian_filter(soft, sigma) if sigma > 0 else soft
                surface = _surface_of(field, level, n_vertices, probability)
                if surface is not None:
                    return surface
    return None
