"""KidMesh inference: MRU volume -> closed, outward-oriented surface in world RAS mm.

    vertices, faces, info = reconstruct_kidmesh(volume, weights_path=None, device="auto")

Steps: crop and z-score as in training (`kidmesh.preprocess`, the spacing and size recorded in
the weights), one forward pass (a zoomed model: two crops, and when the second loses the system
the locator's next structure or the first crop, see `_predict_on_crop`), final mesh normalised
-> world mm through the crop transform, orientation check (outward), surface checks
(`foundation.surface_validity.check_surface`). If a self-intersection or a sharp fold (over 150
degrees) survives, a bounded local fix runs: Laplacian smoothing of the vertices of the faces
concerned and their one-ring only (at most `FIX_ROUNDS` rounds of `FIX_SWEEPS` sweeps),
re-checked after every round; `info["local_fix"]` reports what was done and whether it worked.
Weights are read and checked by `kidmesh.checkpoint.load_weights`.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from foundation.errors import ComputationError, InputError
from foundation.geometry import signed_volume
from foundation.self_intersection import relax_self_intersections
from foundation.surface_validity import check_surface
from kidmesh.checkpoint import load_weights
from kidmesh.classical import voxel_mask_to_surface
from kidmesh.locate import LOCATOR_CANDIDATES
from kidmesh.locator_choice import LocatorChoice, location_warnings
from kidmesh.preprocess import preprocess, zoom_constants
from kidmesh.second_crop import segmentation_region, zoom_from_mask

# The local fix of a surviving self-intersection: rounds of Laplacian sweeps, re-checked each round.
FIX_ROUNDS = 10
FIX_SWEEPS = 3
# A zoomed crop whose own segmentation has fewer voxels than this, or less than this fraction of
# the first crop's segmented volume (mm^3), is discarded: the second pass has then lost the system
# the first pass found (a large pelvis can fool it), and the first crop is used.
ZOOM_MIN_VOXELS = 8
ZOOM_MIN_VOLUME_FRACTION = 0.25
# Automatic location (no --center) of a zoomed model: when the zoomed crop of the locator's choice
# lost the system (above), the next distinct structure (`KidneyLocation.distinct`) is tried before
# the first crop, at most LOCATOR_CANDIDATES in all. Another structure is taken only when its
# zoomed crop confirms its first pass: it keeps at least ZOOM_CONFIRMED_FRACTION of the first
# pass's segmented volume and at least ZOOM_CONFIRMED_MIN_ML (half the locator's smallest plausible
# system). Where the locator errs (a small system beside a brighter, rounder distractor), the
# first pass around the distractor segments it, and the finer second pass does not.
ZOOM_CONFIRMED_FRACTION = 0.5
ZOOM_CONFIRMED_MIN_ML = 0.5


def local_fix(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """Bounded local Laplacian smoothing around self-intersections and sharp folds (at most
    FIX_ROUNDS rounds of FIX_SWEEPS sweeps, `foundation.self_intersection.relax_self_intersections`):
    a fold of more than 150 degrees makes the surface unfit for meshing as surely as a crossing."""
    fixed, result = relax_self_intersections(v, f, rounds=FIX_ROUNDS, sweeps=FIX_SWEEPS, folds=True)
    shift = np.linalg.norm(fixed - v, axis=1)
    return fixed, {"applied": True, "rounds": result["rounds"], "vertices_moved": int(result["moved"].sum()),
                   "max_displacement_mm": float(shift.max()), "remaining_pairs": result["remaining_pairs"],
                   "remaining_fold_faces": result["remaining_fold_faces"]}


def _network_input(volume, weights_path, device: str, center_mm, log, zoom: bool = True):
    """Weights, the crop they predict on, and that crop as a network input: (model, preprocess
    result, image (1, 1, S, S, S) on the model's device, info record of the weights and the crop).
    A zoomed model (`model.zoom`) first segments the trained crop, then crops again around the
    segmentation (`kidmesh.second_crop`), with the intensity constants `model.zoom_normalization` names
    (`kidmesh.preprocess.zoom_constants`); the returned crop is that second one (zoom=False:
    the first). When the first pass's segmentation reaches a face of the first crop, that crop
    cut the system (a candidate centred beside it, or a system larger than the crop): the first
    crop is taken once more, centred on what was segmented (`crop["recentred_from_mm"]`)."""
    model, config, record = load_weights(weights_path, device, log)
    mc = config.model
    dev = next(model.parameters()).device
    pre = preprocess(volume, spacing_mm=mc.voxel_mm, size=mc.input_size, center_mm=center_mm)
    crop = {"center_mm": [float(c) for c in pre.center_mm], "spacing_mm": mc.voxel_mm,
            "size": mc.input_size, "located_automatically": pre.located_automatically,
            "inside_fraction": float(pre.inside_fraction)}
    image = torch.as_tensor(pre.array)[None, None].to(dev)
    if mc.zoom and zoom:
        box, first_mm3, cut = _zoom_box(model, image, pre, mc, volume)
        if cut:     # the first crop cut the system: look again, centred on what it segmented
            crop["recentred_from_mm"] = crop["center_mm"]
            pre = preprocess(volume, spacing_mm=mc.voxel_mm, size=mc.input_size, center_mm=box.center_mm)
            image = torch.as_tensor(pre.array)[None, None].to(dev)
            crop.update({"center_mm": [float(c) for c in pre.center_mm],
                         "inside_fraction": float(pre.inside_fraction)})
            box, first_mm3, _ = _zoom_box(model, image, pre, mc, volume)
        constants = zoom_constants(mc.zoom_normalization, pre.normalization)
        pre = preprocess(volume, spacing_mm=box.spacing_mm, size=mc.input_size, center_mm=box.center_mm,
                         normalization=constants)
        image = torch.as_tensor(pre.array)[None, None].to(dev)
        crop["zoom"] = {**box.to_json(), "inside_fraction": float(pre.inside_fraction),
                        "first_pass_volume_mL": first_mm3 / 1000.0, "normalization": mc.zoom_normalization}
    common = {"weights": {k: record[k] for k in ("weights", "sha256", "checksum_verified", "step", "metrics",
                                                 "device")},
              "crop": crop}
    return model, pre, image, common


def _zoom_box(model, image: torch.Tensor, pre, mc, volume):
    """The second crop of a zoomed model, from the FEM's finest segmentation of the first ->
    (ZoomCrop, segmented volume mm^3, whether the segmentation reaches the first crop's faces)."""
    with torch.no_grad():
        _, seg = model.fem(image)
    region = segmentation_region((seg[-1][0, 0] > 0).cpu().numpy())
    box = zoom_from_mask(region, pre.transform.index_to_world, mc.input_size, mc.zoom_fill, mc.zoom_min_mm,
                         mc.voxel_mm)
    if box is None:
        raise ComputationError("the network found no urine-filled collecting system in the crop around "
                               f"{[round(float(c), 1) for c in pre.center_mm]} mm (first pass of the zoomed "
                               "model); give the kidney's centre with --center", volume.path)
    faces = (region[0], region[-1], region[:, 0], region[:, -1], region[:, :, 0], region[:, :, -1])
    return box, float(region.sum()) * mc.voxel_mm ** 3, any(bool(f.any()) for f in faces)


def _zoom_kept_fraction(seg_logits: torch.Tensor, crop: dict) -> float:
    """Segmented volume of the zoomed crop's finest segmentation (1, 1, S, S, S logits) over the
    first pass's; 0 when it has fewer than ZOOM_MIN_VOXELS voxels, 1 for a crop without zoom."""
    zoom = crop.get("zoom")
    if zoom is None:
        return 1.0
    voxels = int((seg_logits > 0).sum())
    if voxels < ZOOM_MIN_VOXELS:
        return 0.0
    volume_mL = voxels * zoom["spacing_mm"] ** 3 / 1000.0
    return volume_mL / max(zoom["first_pass_volume_mL"], 1e-12)


def _predict_on_crop(volume, weights_path, device, center_mm, log, predict, locator=None):
    """Run `predict(model, image) -> (output, finest segmentation logits (1, 1, S, S, S))` on the
    crop the mesh is predicted on -> (pre, common, output, seconds spent in `predict`).

    The locator's choice (or `center_mm`) is kept unless its zoomed crop lost the system
    (ZOOM_MIN_VOLUME_FRACTION). Then, with `center_mm` None, the locator's next distinct candidates
    are tried until one's zoomed crop confirms it (ZOOM_CONFIRMED_FRACTION, LOCATOR_CANDIDATES at
    most); when none does, the first crop of the locator's choice is used.
    `common["crop"]["locator_tries"]` records every try. locator: a `LocatorChoice` (default the
    hand rules)."""
    automatic = center_mm is None
    location = (locator or LocatorChoice()).locate(volume) if automatic else None
    centres = [c.center_mm for c in location.distinct[:LOCATOR_CANDIDATES]] if automatic else [center_mm]
    tries, first_error, network_s = [], None, 0.0

    def timed(model, image):
        nonlocal network_s
        t = time.perf_counter()
        result = predict(model, image)
        network_s += time.perf_counter() - t
        return result

    for k, centre in enumerate(centres):
        try:
            model, pre, image, common = _network_input(volume, weights_path, device, centre, log)
        except ComputationError as err:     # the first pass segmented nothing around this candidate
            first_error = first_error or err
            continue
        common["crop"]["located_automatically"] = automatic
        out, seg = timed(model, image)
        kept = _zoom_kept_fraction(seg, common["crop"])
        if "zoom" not in common["crop"]:
            confirmed = True
        elif not tries:             # the locator's choice: kept unless the zoom lost the system
            confirmed = kept >= ZOOM_MIN_VOLUME_FRACTION
        else:
            confirmed = (kept >= ZOOM_CONFIRMED_FRACTION
                         and kept * common["crop"]["zoom"]["first_pass_volume_mL"] >= ZOOM_CONFIRMED_MIN_ML)
        tries.append((kept, k, centre, pre, common, out, confirmed))
        if confirmed:
            break
    if not tries:
        raise first_error
    kept, k, centre, pre, common, out, confirmed = tries[-1] if tries[-1][-1] else tries[0]
    record = [{"candidate": t[1], "center_mm": [float(c) for c in t[2]], "zoom_kept_fraction": t[0],
               "confirmed": t[6]} for t in tries]
    if len(tries) > 1:
        log(f"kidmesh: located structure {k + 1} of {len(centres)} confirmed by the zoomed crop (kept "
            f"{kept:.2f} of the first pass's segmented volume)" if confirmed else
            f"kidmesh: none of {len(tries)} located structures was confirmed by the zoomed crop; using the first")
    if kept < ZOOM_MIN_VOLUME_FRACTION:
        log("kidmesh: the zoomed crop's segmentation lost the collecting system; predicting on the first crop")
        discarded = common["crop"]["zoom"]
        model, pre, image, common = _network_input(volume, weights_path, device, centre, log, zoom=False)
        common["crop"]["located_automatically"] = automatic
        common["crop"]["zoom_discarded"] = discarded
        out, _ = timed(model, image)
    common["crop"]["locator_tries"] = record
    if location is not None:
        common["crop"]["locator"] = location.to_json()
        if location_warnings(location):
            common.setdefault("warnings", []).extend(location_warnings(location))
    return pre, common, out, network_s


def reconstruct_kidmesh(volume, weights_path: str | Path | None = None, device: str = "auto",
                        center_mm: np.ndarray | None = None, log=print, locator: LocatorChoice | None = None
                        ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """KidMesh surface of the collecting system in a `kidmesh.volume_io.Volume`.

    Returns vertices (V, 3) float64 world RAS mm, faces (F, 3) int64 outward, and `info`:
    weights record, crop (centre, spacing, size, how located), timings, the surface report and
    the local fix (if any)."""
    def predict(model, image):
        with torch.no_grad():
            out = model(image)
        return out, out.seg_logits[-1]

    t0 = time.perf_counter()
    pre, common, out, network_s = _predict_on_crop(volume, weights_path, device, center_mm, log, predict, locator)
    mesh = out.final[0]
    t2 = time.perf_counter()
    v = pre.transform.normalized_to_world(mesh.vertices.cpu().double().numpy())
    f = mesh.faces.cpu().numpy().astype(np.int64)
    flipped = signed_volume(v, f) < 0
    if flipped:       # the network emits outward meshes in the crop frame; a left-handed frame flips them
        f = f[:, [0, 2, 1]]
    report = check_surface(v, f)
    fix = {"applied": False}
    if report.n_self_intersecting_pairs > 0 or report.n_sharp_folds > 0:
        before, folds_before = report.n_self_intersecting_pairs, report.n_sharp_folds
        v, fix = local_fix(v, f)
        fix["pairs_before"], fix["folds_before"] = before, folds_before
        report = check_surface(v, f)
        log(f"kidmesh: {before} self-intersecting face pairs and {folds_before} sharp folds; local smoothing of "
            f"{fix['vertices_moved']} vertices left {report.n_self_intersecting_pairs} and {report.n_sharp_folds}")
    info = {"method": "kidmesh", **common,
            "n_vertices": int(len(v)), "n_faces": int(len(f)), "orientation_flipped": bool(flipped),
            "local_fix": fix, "surface": report.to_dict(),
            "seconds": {"preprocess": t2 - t0 - network_s, "network": network_s,
                        "total": time.perf_counter() - t0}}
    return v, f, info


def reconstruct_voxel(volume, weights_path: str | Path | None = None, device: str = "auto",
                      center_mm: np.ndarray | None = None, log=print, locator: LocatorChoice | None = None
                      ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The voxel baseline of the paper's Table 1: the network's own finest segmentation (the
    FEM's deep-supervision output, logit > 0) on the crop grid, through the paper's
    post-processing and marching cubes (`kidmesh.classical.voxel_mask_to_surface`).
    Returns vertices (V, 3) world RAS mm, faces (F, 3) outward, info as `reconstruct_kidmesh`."""
    def predict(model, image):
        with torch.no_grad():
            _, seg = model.fem(image)
        return seg[-1], seg[-1]

    t0 = time.perf_counter()
    pre, common, finest, network_s = _predict_on_crop(volume, weights_path, device, center_mm, log, predict, locator)
    mask = (finest[0, 0] > 0).cpu().numpy()
    t2 = time.perf_counter()
    v, f, post = voxel_mask_to_surface(mask, pre.transform)
    info = {"method": "kidmesh-voxel", **common,
            "segmented_voxels": int(mask.sum()), "postprocessing": post,
            "n_vertices": int(len(v)), "n_faces": int(len(f)),
            "seconds": {"preprocess": t2 - t0 - network_s, "network": network_s,
                        "total": time.perf_counter() - t0}}
    return v, f, info


def _check_crop_arguments(weights, device, log, spacing_mm, size, method: str) -> None:
    _, config, _ = load_weights(weights, device, log)
    mc = config.model
    if spacing_mm is not None and abs(float(spacing_mm) - mc.voxel_mm) > 1e-9:
        raise InputError(f"--spacing {spacing_mm} differs from the {mc.voxel_mm} mm the weights were trained with; "
                         f"omit --spacing for the {method} method")
    if size is not None and int(size) != mc.input_size:
        raise InputError(f"--size {size} differs from the {mc.input_size} voxels the weights were trained with; "
                         f"omit --size for the {method} method")


def reconstruct_for_cli(volume, *, spacing_mm, size, center_mm, weights, device, log, locator=None):
    """`kidmesh reconstruct --method kidmesh`: the crop is the one the weights were trained on;
    a different --spacing/--size is refused rather than silently ignored."""
    _check_crop_arguments(weights, device, log, spacing_mm, size, "kidmesh")
    return reconstruct_kidmesh(volume, weights, device, center_mm, log, locator)


def reconstruct_voxel_for_cli(volume, *, spacing_mm, size, center_mm, weights, device, log, locator=None):
    """`kidmesh reconstruct --method kidmesh-voxel`: as `reconstruct_for_cli`, voxel baseline."""
    _check_crop_arguments(weights, device, log, spacing_mm, size, "kidmesh-voxel")
    return reconstruct_voxel(volume, weights, device, center_mm, log, locator)
