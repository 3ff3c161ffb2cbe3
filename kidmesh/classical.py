"""The classical reconstruction: threshold segmentation + the paper's voxel post-processing chain.

    vertices, faces = classical_reconstruct(volume)                 # world RAS mm, outward
    vertices, faces, info = classical_reconstruct_with_info(volume)  # + thresholds, timings, checks
    vertices, faces, info = voxel_mask_to_surface(mask, geometry)    # any voxel segmentation

Chain (paper section IV-C, "identical post-processing" of the voxel baselines):
  1. crop: `kidmesh.preprocess.preprocess` around the automatically located kidney (or the given
     centre), isotropic RAS grid, clipped and z-scored;
  2. threshold (this module's segmentation rule, documented in `threshold_segmentation`):
     the upper of the three-class Otsu thresholds (background / tissue / urine) gives a first
     urine region; the connected component nearest the crop centre is kept; a region that still
     holds a markedly brighter pool (a small pelvis inside the whole kidney) is split by Otsu;
     then the threshold is moved to the half-way level between the median intensity of that
     region's core and of a shell around it (the 50 % partial-volume level, where the true
     boundary lies), twice;
  3. post-processing (`voxel_mask_to_surface`): keep one connected component (the largest, as in
     the paper; the classical method passes its nearest-to-centre choice), fill interior holes,
     morphological opening then closing with a ball (the classical method skips the opening by
     default, see below), Gaussian smoothing of the binary mask,
     marching cubes at 0.5 (skimage, Lewiner), vertices mapped to world mm exactly through the
     grid's index->world affine, faces wound outward (signed volume > 0), only the surface
     component of largest volume kept (the others are counted in `info`), surface checks.

Defaults.  `voxel_mask_to_surface` runs the paper's chain: opening and closing with a 1 mm ball,
sigma 0.5 mm.  `classical_reconstruct` skips the opening by default (opening_mm=0; pass 1.0 for
the paper's exact chain): its component is already selected, so the opening has no isolated
cluster left to remove and only erodes thin parts; a 1 mm ball erases tubes narrower than
about three voxels, i.e. the UPJ and ureter, which are the CFD outlet.  Both were chosen on the
phantom's training and validation patients, never on the test split (the figures:
benchmarks/results_network.md, "Figures behind the constants").  Smoothing a binary mask moves the 0.5 level inward by about
sigma^2 * H (H: mean curvature), so a larger sigma also shrinks thin tubes.

Why the nearest component rather than the largest in step 2: in an abdominal MRU crop the largest
bright component is often the spinal canal or a bowel loop; the crop is centred on the located
collecting system, so the component nearest the centre is the kidney's.

Marching cubes detail: smoothed values within 1e-3 of the 0.5 level are pushed to 0.5 +- 1e-3
before extraction, so that no vertex lands within ~0.002 voxel of a grid point; otherwise float
round-off produces slivers that pinch the surface.  The
surface moves by at most 1e-3 / |gradient| (about 0.004 voxel for sigma = 1 voxel).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage.filters import threshold_multiotsu, threshold_otsu
from skimage.graph import MCP_Geometric
from skimage.measure import marching_cubes

from foundation.errors import ComputationError, InputError
from foundation.geometry import face_volume_contributions, signed_volume
from foundation.surface_validity import check_surface
from kidmesh.locator_choice import LocatorChoice, location_warnings
from kidmesh.preprocess import preprocess

OPENING_MM = 1.0
CLOSING_MM = 1.0
SIGMA_MM = 0.5
_LEVEL_GAP = 1e-3
_SIX = ndimage.generate_binary_structure(3, 1)


# --- geometry helpers -----------------------------------------------------------------------------
def _affine_of(geometry: Any) -> np.ndarray:
    """(4, 4) index->world mm from an array, a CropTransform (.index_to_world) or a Volume (.affine)."""
    if isinstance(geometry, np.ndarray) or isinstance(geometry, (list, tuple)):
        a = np.asarray(geometry, dtype=np.float64)
    elif isinstance(getattr(geometry, "index_to_world", None), np.ndarray):
        a = np.asarray(geometry.index_to_world, dtype=np.float64)
    elif getattr(geometry, "affine", None) is not None:
        a = np.asarray(geometry.affine, dtype=np.float64)
    else:
        raise InputError(f"cannot take a voxel-to-world affine from a {type(geometry).__name__}")
    if a.shape != (4, 4) or not np.isfinite(a).all() or abs(np.linalg.det(a[:3, :3])) < 1e-12:
        raise InputError("the voxel-to-world affine must be a finite, invertible (4, 4) matrix")
    return a


def ball(radius_mm: float, spacing_mm: np.ndarray) -> np.ndarray:
    """Boolean ball structuring element of `radius_mm` on a grid of `spacing_mm` (3,) per axis
    (an ellipsoid in voxels on anisotropic grids; at least the 6-neighbour cross)."""
    spacing = np.asarray(spacing_mm, dtype=np.float64)
    half = np.maximum(np.floor(radius_mm / spacing + 1e-9), 0).astype(int)
    axes = [np.arange(-h, h + 1) * s for h, s in zip(half, spacing)]
    g = np.meshgrid(*axes, indexing="ij")
    element = (g[0] ** 2 + g[1] ** 2 + g[2] ** 2) <= radius_mm ** 2 + 1e-9
    if element.size == 1:
        return _SIX.copy() if radius_mm > 0 else element
    return element


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 6-connected component of a boolean mask (empty stays empty)."""
    lab, n = ndimage.label(mask, structure=_SIX)
    if n <= 1:
        return lab > 0
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def component_nearest(mask: np.ndarray, point_index: np.ndarray) -> np.ndarray:
    """The 6-connected component of `mask` with a voxel nearest to `point_index` (3,) (index units)."""
    lab, n = ndimage.label(mask, structure=_SIX)
    if n <= 1:
        return lab > 0
    idx = np.argwhere(lab > 0)
    dist = np.linalg.norm(idx - np.asarray(point_index, dtype=np.float64), axis=1)
    nearest = np.full(n + 1, np.inf)
    np.minimum.at(nearest, lab[tuple(idx.T)], dist)
    return lab == int(np.argmin(nearest))


# --- segmentation -------------------------------------------------------------------------------
def threshold_segmentation(array: np.ndarray, *, iterations: int = 2, max_splits: int = 3,
                           bridge_gap_voxels: float = 6.0) -> tuple[np.ndarray, dict[str, Any]]:
    """Urine mask of a z-scored crop (S0, S1, S2) -> (bool mask, record of the thresholds).

    1. Three-class Otsu (upper threshold) and the component nearest the crop centre.
    2. Split test, up to `max_splits` times: when the region holds a markedly brighter
       sub-structure (99th percentile - median > (median - shell median) / 2, e.g. a small
       urine pool inside the whole kidney, whose parenchyma Otsu put in the bright class), it is
       re-thresholded by two-class Otsu of its own voxels and the nearest component kept.
    3. `iterations` times: threshold = (median of the region's core (eroded by one voxel) +
       median of a shell 2-3 voxels outside it) / 2, and the nearest component again.
    4. Tubes cut off at a junction thinner than a voxel are attached again
       (`bridge_thin_junctions`, gaps of at most `bridge_gap_voxels` voxels; 0 turns it off).
    Raises ComputationError when nothing bright is near the centre.
    """
    a = np.asarray(array, dtype=np.float32)
    centre = (np.asarray(a.shape) - 1) / 2.0
    try:
        first = float(threshold_multiotsu(a, classes=3)[1])
    except ValueError as err:
        raise ComputationError(f"the crop has too few intensity levels to threshold ({err})") from None
    region = component_nearest(a > first, centre)
    if not region.any():
        raise ComputationError("no bright structure in the crop: nothing to segment")
    record: dict[str, Any] = {"otsu3_upper": first, "splits": [], "half_levels": []}
    for _ in range(max_splits):
        values = a[region]
        shell = _shell(region)
        if len(values) < 64 or not shell.any():
            break
        median, top, dark = float(np.median(values)), float(np.percentile(values, 99)), float(np.median(a[shell]))
        if not top - median > 0.5 * (median - dark):
            break
        level = float(threshold_otsu(values))
        sub = component_nearest(region & (a > level), centre)
        if sub.sum() < 27:
            break
        record["splits"].append({"median": median, "p99": top, "surround": dark, "threshold": level,
                                 "voxels_before": int(region.sum()), "voxels_after": int(sub.sum())})
        region = sub
    for _ in range(iterations):
        core = ndimage.binary_erosion(region, structure=_SIX)
        core = core if core.sum() >= 8 else region
        shell = _shell(region)
        if not shell.any():
            break
        bright, dark = float(np.median(a[core])), float(np.median(a[shell]))
        level = 0.5 * (bright + dark)
        record["half_levels"].append({"urine": bright, "surround": dark, "threshold": level})
        region = component_nearest(a > level, centre)
        if not region.any():
            raise ComputationError("the half-way threshold left nothing near the crop centre")
    record["threshold"] = record["half_levels"][-1]["threshold"] if record["half_levels"] else first
    if bridge_gap_voxels > 0 and record["half_levels"]:
        bright = record["half_levels"][-1]["urine"]
        low = 0.5 * (bright + min(record["half_levels"][-1]["surround"], float(np.median(a))))
        region, record["bridges"] = bridge_thin_junctions(a, region, record["threshold"], low,
                                                          max_gap_voxels=bridge_gap_voxels)
    record["voxels"] = int(region.sum())
    return region, record


def bridge_thin_junctions(a: np.ndarray, region: np.ndarray, level: float, low: float, *,
                          max_gap_voxels: float = 6.0, min_voxels: int = 27, max_bridges: int = 3
                          ) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Reconnect tubes that a threshold cut off at a junction thinner than a voxel.

    A ureteropelvic junction narrower than a voxel is imaged below the urine level (partial
    volume), so the half-way threshold `level` separates the ureter from the pelvis although
    the image still shows a bright thread between them. Here every other component of
    `a > level` (at least `min_voxels`) that is joined to `region` through voxels above `low`
    (the half-way level against the dark fat around a ureter, not the brighter parenchyma
    around the pelvis) is attached along the brightest path (minimum cost, cost rising as the
    intensity falls below `level`), when that path runs at most `max_gap_voxels` voxels below
    `level`. The path is thickened by its 6-neighbours above `low`, so that it survives the
    0.5-voxel smoothing. Returns (the new region, one record per bridge).
    """
    above_low = ndimage.label(a > low, structure=_SIX)[0]
    keys = np.unique(above_low[region])
    keys = keys[keys > 0]
    if not len(keys):
        return region, []
    reach = np.isin(above_low, keys)
    others, n = ndimage.label((a > level) & reach & ~region, structure=_SIX)
    if n == 0:
        return region, []
    sizes = np.bincount(others.ravel())
    sizes[0] = 0
    candidates = [int(k) for k in np.argsort(sizes)[::-1][:max_bridges] if sizes[k] >= min_voxels]
    if not candidates:
        return region, []
    box = tuple(slice(max(int(i.min()) - 1, 0), int(i.max()) + 2) for i in np.nonzero(reach))
    sub = a[box]
    cost = np.where(reach[box], 1.0 + 4.0 * np.clip((level - sub) / max(level - low, 1e-9), 0, None), np.inf)
    out = region.copy()
    records = []
    for key in candidates:  # at most `max_bridges` components
        mcp = MCP_Geometric(cost)
        starts = np.argwhere(out[box])
        target_voxels = np.argwhere(others[box] == key)
        totals = mcp.find_costs(starts, target_voxels, find_all_ends=False)[0]
        reached = target_voxels[np.isfinite(totals[tuple(target_voxels.T)])]
        if not len(reached):
            continue
        end = reached[int(np.argmin(totals[tuple(reached.T)]))]
        path = np.array(mcp.traceback(tuple(end)))
        gap = int(np.count_nonzero(sub[tuple(path.T)] <= level))
        if gap > max_gap_voxels:
            records.append({"component_voxels": int(sizes[key]), "gap_voxels": gap, "attached": False})
            continue
        thread = np.zeros(sub.shape, dtype=bool)
        thread[tuple(path.T)] = True
        thread = ndimage.binary_dilation(thread, structure=_SIX) & reach[box]
        out[box] |= thread | (others[box] == key)
        records.append({"component_voxels": int(sizes[key]), "gap_voxels": gap, "attached": True,
                        "path_voxels": int(len(path))})
    return out, records


def _shell(region: np.ndarray) -> np.ndarray:
    """Voxels 2-3 steps (6-connected) outside a region."""
    outer = ndimage.binary_dilation(region, structure=_SIX, iterations=3)
    return outer & ~ndimage.binary_dilation(region, structure=_SIX, iterations=1)


# --- mask -> surface ------------------------------------------------------------------------------
def voxel_mask_to_surface(mask: np.ndarray, geometry: Any, *, opening_mm: float = OPENING_MM,
                          closing_mm: float = CLOSING_MM, sigma_mm: float = SIGMA_MM,
                          fill_holes: bool = True, keep: str = "largest", check: bool = True
                          ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The paper's post-processing of a voxel segmentation into a closed surface.

    mask: (I, J, K) bool / 0-1 array.  geometry: its (4, 4) index->world mm affine, a
    `CropTransform` or a `Volume`.  opening_mm / closing_mm: ball radii (0 skips);
    sigma_mm: Gaussian smoothing of the binary mask (0 skips); keep: "largest" keeps the
    largest 6-connected component first, "all" keeps every voxel.
    Returns vertices (V, 3) world mm, faces (F, 3) int64 wound outward, and `info` (steps,
    voxel counts, dropped surface components, orientation flip, surface checks, seconds).
    Raises InputError for a mask that is not 3-D, ComputationError when nothing is left.
    """
    t0 = time.perf_counter()
    m = np.asarray(mask)
    if m.ndim != 3:
        raise InputError(f"the mask must be 3-D, got shape {m.shape}")
    if keep not in ("largest", "all"):
        raise InputError(f"keep must be 'largest' or 'all', got {keep!r}")
    for name, value in (("opening_mm", opening_mm), ("closing_mm", closing_mm), ("sigma_mm", sigma_mm)):
        if not (np.isfinite(value) and value >= 0):
            raise InputError(f"{name} must be a non-negative number of mm, got {value}")
    affine = _affine_of(geometry)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    m = m.astype(bool)
    info: dict[str, Any] = {"parameters": {"opening_mm": opening_mm, "closing_mm": closing_mm,
                                           "sigma_mm": sigma_mm, "fill_holes": fill_holes, "keep": keep},
                            "voxels_in": int(m.sum())}
    if not m.any():
        raise ComputationError("the segmentation is empty: no surface to extract")
    # One voxel of background around everything, so that the surface closes at the grid edge.
    pad = 1 + int(np.ceil(3 * sigma_mm / spacing.min())) if sigma_mm > 0 else 1
    m = np.pad(m, pad)
    if keep == "largest":
        m = largest_component(m)
    if fill_holes:
        m = ndimage.binary_fill_holes(m, structure=_SIX)
    if opening_mm > 0:
        m = ndimage.binary_opening(m, structure=ball(opening_mm, spacing))
    if closing_mm > 0:
        m = ndimage.binary_closing(m, structure=ball(closing_mm, spacing))
    info["voxels_after_morphology"] = int(m.sum())
    if not m.any():
        raise ComputationError("the morphological opening removed the whole segmentation "
                               f"(structures thinner than {2 * opening_mm:g} mm)")
    field = ndimage.gaussian_filter(m.astype(np.float64), sigma=sigma_mm / spacing) if sigma_mm > 0 \
        else m.astype(np.float64)
    v_idx, faces = _marching_cubes(field)
    v_idx -= pad
    vertices = v_idx @ affine[:3, :3].T + affine[:3, 3]
    vertices, faces, dropped = _largest_volume_component(vertices, faces)
    volume = signed_volume(vertices, faces)
    flipped = volume < 0
    if flipped:
        faces = faces[:, [0, 2, 1]]
    info.update({"n_vertices": int(len(vertices)), "n_faces": int(len(faces)),
                 "dropped_surface_components": dropped, "orientation_flipped": bool(flipped),
                 "volume_mm3": abs(volume)})
    if check:
        info["surface"] = check_surface(vertices, faces).to_dict()
    info["seconds"] = time.perf_counter() - t0
    return vertices, faces.astype(np.int64), info


def _marching_cubes(field: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = field.copy()
    near = np.abs(f - 0.5) < _LEVEL_GAP
    f[near] = np.where(f[near] > 0.5, 0.5 + _LEVEL_GAP, 0.5 - _LEVEL_GAP)
    if not (f.max() > 0.5 > f.min()):
        raise ComputationError("the smoothed segmentation never reaches the 0.5 level "
                               "(the structure is thinner than the smoothing)")
    verts, faces, _, _ = marching_cubes(f, level=0.5, method="lewiner", allow_degenerate=False)
    return verts.astype(np.float64), faces.astype(np.int64)


def _largest_volume_component(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Keep the connected surface component enclosing the largest |volume|; -> (v, f, n dropped)."""
    n = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    _, lab = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                  directed=False)
    face_lab = lab[f[:, 0]]
    comps = np.unique(face_lab)
    if len(comps) == 1:
        return v, f, 0
    vol = np.abs(np.bincount(face_lab, weights=face_volume_contributions(v, f), minlength=lab.max() + 1))
    best = int(np.argmax(vol))
    keep_f = f[face_lab == best]
    used = np.unique(keep_f)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[keep_f], int(len(comps) - 1)


# --- the method -----------------------------------------------------------------------------------
def classical_reconstruct_with_info(volume: Any, spacing_mm: float = 1.0, size: int = 128,
                                    center_mm: np.ndarray | None = None, *, opening_mm: float = 0.0,
                                    closing_mm: float = CLOSING_MM, sigma_mm: float = SIGMA_MM,
                                    threshold_iterations: int = 2, locator: LocatorChoice | None = None
                                    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Classical surface of the collecting system in a `kidmesh.volume_io.Volume` (see the module doc).

    spacing_mm, size: crop grid (mm, voxels per axis); center_mm: (3,) world RAS mm crop centre
    or None to locate the kidney automatically (by `locator`, default the hand rules).  opening_mm: 0 by default (see the module
    docstring; 1.0 is the paper's chain).  Returns vertices (V, 3) world RAS mm, faces
    (F, 3) int64 outward, and `info` (crop, thresholds, post-processing, checks, seconds).
    """
    t0 = time.perf_counter()
    pre = preprocess(volume, spacing_mm=spacing_mm, size=size, center_mm=center_mm, locator=locator)
    t1 = time.perf_counter()
    region, record = threshold_segmentation(pre.array, iterations=threshold_iterations)
    t2 = time.perf_counter()
    # The nearest-to-centre component is already chosen: keep "all" of it (it is one component).
    v, f, post = voxel_mask_to_surface(region, pre.transform, opening_mm=opening_mm, closing_mm=closing_mm,
                                       sigma_mm=sigma_mm, keep="all")
    info = {"method": "classical",
            "crop": {"center_mm": [float(c) for c in pre.center_mm], "spacing_mm": float(spacing_mm),
                     "size": int(size) if np.ndim(size) == 0 else [int(s) for s in size],
                     "located_automatically": bool(pre.located_automatically),
                     "inside_fraction": float(pre.inside_fraction),
                     **({"locator": pre.location.to_json()} if pre.location is not None else {})},
            "segmentation": record, "postprocessing": {k: val for k, val in post.items() if k != "surface"},
            "surface": post.get("surface"),
            "seconds": {"preprocess": t1 - t0, "segmentation": t2 - t1,
                        "postprocessing": post["seconds"], "total": time.perf_counter() - t0}}
    if pre.location is not None and location_warnings(pre.location):
        info["warnings"] = location_warnings(pre.location)
    return v, f, info


def classical_reconstruct(volume: Any, spacing_mm: float = 1.0, size: int = 128,
                          center_mm: np.ndarray | None = None, **options: Any) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) world RAS mm, faces (F, 3) int64 outward): `classical_reconstruct_with_info`
    without the record."""
    v, f, _ = classical_reconstruct_with_info(volume, spacing_mm, size, center_mm, **options)
    return v, f
