"""Training crops drawn afresh from a synthetic scene: a new random image at every step.

    region = scene_region(scene)                                    # once per scene (cached)
    first, second = draw_training_crops(region, model_config, rng)  # every step

The scene's labels around its collecting system (`SceneRegion`, 1 mm, `REGION_MM` on a side)
become an image through a random appearance and acquisition (`kidmesh.synth.appearance`); the
crops are then cut from that image by the real preprocessing (`kidmesh.preprocess.preprocess`,
resampling with anti-aliasing, percentile clip, z-score), exactly as at inference:
- the first crop at the model's `voxel_mm`, centred on the system's centre plus a random offset
  of up to `LOCATOR_ERROR_MM` (the locator's error: the crop must hold the system wherever the
  locator put it, within reason);
- for a zoomed model, the second crop framing the system as the first pass's segmentation
  frames it (`kidmesh.second_crop.zoom_from_mask` on the scene's urine voxels), scaled with the
  intensity constants `zoom_normalization` says.
Each crop's mask is the exact surface rasterised at the crop's own voxel centres, not a resampled
coarser mask, so that a sub-voxel narrowing is as wide in the target as it is in the truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from foundation.errors import ComputationError
from kidmesh.dataset import CropCase
from kidmesh.metrics import rasterize
from kidmesh.preprocess import preprocess, zoom_constants
from kidmesh.second_crop import zoom_from_mask
from kidmesh.synth.appearance import TRAINING_APPEARANCE, acquire, draw_appearance
from kidmesh.synth.labels import URINE

#: side (mm) of the label region kept around the system: the 128 mm first crop plus the
#: locator's error on both sides
REGION_MM = 176.0
LOCATOR_ERROR_MM = 16.0


@dataclass
class SceneRegion:
    """The labels of one scene around its collecting system, and the system's exact surface."""

    key: str
    split: str
    labels: np.ndarray            # (X, Y, Z) uint8, 1 mm
    urine_fraction: np.ndarray    # (X, Y, Z) float16 or float32
    affine: np.ndarray            # (4, 4) index -> world RAS mm
    system_vertices: np.ndarray   # (V, 3) world mm
    system_faces: np.ndarray      # (F, 3)
    system_centre_mm: np.ndarray  # (3,)


def scene_region(key: str, split: str, scene, side_mm: float = REGION_MM) -> SceneRegion:
    """The `side_mm` cube of `scene` (a `kidmesh.synth.scene.Scene`) centred on its system,
    cut to the scene's grid."""
    inv = np.linalg.inv(scene.affine)
    centre = np.asarray(scene.system_centre_mm, dtype=np.float64)
    spacing = float(np.linalg.norm(scene.affine[:3, 0]))
    c = np.rint(centre @ inv[:3, :3].T + inv[:3, 3]).astype(int)
    half = int(np.ceil(0.5 * side_mm / spacing))
    lo = np.maximum(c - half, 0)
    hi = np.minimum(c + half + 1, scene.labels.shape)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    affine = scene.affine.copy()
    affine[:3, 3] = scene.affine[:3, :3] @ lo + scene.affine[:3, 3]
    return SceneRegion(key, split, np.ascontiguousarray(scene.labels[box]),
                       np.ascontiguousarray(scene.urine_fraction[box], dtype=np.float32), affine,
                       np.asarray(scene.system_vertices, dtype=np.float64),
                       np.asarray(scene.system_faces, dtype=np.int64), centre)


def _crop_case(region: SceneRegion, pre, tag: str) -> CropCase:
    transform = pre.transform
    mask = rasterize(region.system_vertices, region.system_faces, transform.size, transform.index_to_world)
    return CropCase(f"{region.key}:{tag}", region.key, tag, region.split, pre.array, mask,
                    np.asarray(transform.index_to_world))


def draw_training_crops(region: SceneRegion, model_config, rng: np.random.Generator,
                        settings=TRAINING_APPEARANCE) -> tuple[CropCase, CropCase | None]:
    """One random image of the region -> (first crop, second crop or None for an unzoomed model),
    each with its exact mask. ComputationError when the drawn image leaves the crop featureless
    (the caller draws again)."""
    mc = model_config
    appearance = draw_appearance(rng, settings)
    volume = acquire(region.labels, region.urine_fraction.astype(np.float32), region.affine, appearance, rng)
    offset = rng.uniform(-1.0, 1.0, 3)
    offset *= LOCATOR_ERROR_MM * rng.uniform(0.0, 1.0) / max(float(np.linalg.norm(offset)), 1e-9)
    first = preprocess(volume, spacing_mm=mc.voxel_mm, size=mc.input_size, center_mm=region.system_centre_mm + offset)
    first_case = _crop_case(region, first, "first")
    if not mc.zoom:
        return first_case, None
    box = zoom_from_mask(region.labels == URINE, region.affine, mc.input_size, mc.zoom_fill, mc.zoom_min_mm,
                         mc.voxel_mm)
    if box is None:
        raise ComputationError("the scene holds no urine voxels")
    constants = zoom_constants(mc.zoom_normalization, first.normalization)
    second = preprocess(volume, spacing_mm=box.spacing_mm, size=mc.input_size, center_mm=box.center_mm,
                        normalization=constants)
    return first_case, _crop_case(region, second, "second")
