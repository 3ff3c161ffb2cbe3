"""Where is the kidney? The automatic locator of the urine-filled collecting system in an MRU volume.

`locate_kidney(volume)` -> (3,) world RAS mm; `locate_kidney_details(volume)` -> the scored
candidates (`KidneyLocation`): bright, compact connected components of the smoothed image at
several thresholds, ranked by a plausibility score. No ground truth is used.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from foundation.errors import ComputationError
from kidmesh.resample import block_mean, resample_to_grid
from kidmesh.volume_io import Volume

#: Automatic location for the network (no --center): when the second crop around the locator's
#: choice lost the system, its next distinct candidates are tried, at most this many in all; the
#: training data's hard negatives come from the same candidates.
LOCATOR_CANDIDATES = 3


@dataclass
class KidneyCandidate:
    """A bright connected component scored by `locate_kidney_details`."""

    center_mm: np.ndarray            # (3,) world RAS mm (centroid)
    volume_mL: float
    elongation: float                # sqrt(largest / smallest second-moment eigenvalue)
    fill_ratio: float                # volume / volume of its moment ellipsoid (1 for an ellipsoid)
    contrast: float                  # (mean - image median) / robust std of the image
    threshold: float                 # intensity threshold of the smoothed image that produced it
    score: float

    def to_json(self) -> dict[str, Any]:
        return {"center_mm": [float(v) for v in self.center_mm], "volume_mL": self.volume_mL,
                "elongation": self.elongation, "fill_ratio": self.fill_ratio,
                "contrast": self.contrast, "threshold": self.threshold, "score": self.score}


#: Candidates whose centres lie closer than this (mm) are one structure seen at two thresholds.
DISTINCT_MM = 30.0


@dataclass
class KidneyLocation:
    center_mm: np.ndarray                              # (3,) world RAS mm of the best candidate
    best: KidneyCandidate
    # Distinct structures, best first: each candidate > DISTINCT_MM from every better one
    # (the best of each structure over all thresholds). distinct[0] is `best`.
    distinct: tuple[KidneyCandidate, ...] = ()
    n_components: int = 0

    @property
    def runner_up(self) -> KidneyCandidate | None:
        """The best candidate > DISTINCT_MM away from `best`, if any."""
        return self.distinct[1] if len(self.distinct) > 1 else None

    @property
    def ambiguous(self) -> bool:
        """True when a distinct second structure scores at least 80 % of the best."""
        return self.runner_up is not None and self.runner_up.score >= 0.8 * self.best.score

    def to_json(self) -> dict[str, Any]:
        return {"method": "rules", "center_mm": [float(v) for v in self.center_mm], "best": self.best.to_json(),
                "runner_up": None if self.runner_up is None else self.runner_up.to_json(),
                "ambiguous": self.ambiguous, "n_components": self.n_components}


#: Plausible urine-filled collecting-system volumes (mL): a mildly dilated child's pelvis to
#: a giant hydronephrosis. Score exponents: see `locate_kidney`.
KIDNEY_VOLUME_ML = (1.0, 1000.0)
_MAX_ELONGATION = 4.0
_MIN_FILL = 0.3
_MIN_CONTRAST = 3.0
_PERCENTILES = (90.0, 95.0, 97.5, 99.0, 99.5, 99.8)
_CONTRAST_POWER = 1.0
_VOLUME_POWER = 0.5


def _working_grid(volume: Volume) -> tuple[np.ndarray, tuple[int, int, int]]:
    """RAS-aligned isotropic grid over the image's bounding box, >= 2 mm, <= ~4 M voxels."""
    lo, hi = volume.bounds_mm()
    extent = hi - lo
    step = max(2.0, float(volume.spacing_mm.min()))
    step = max(step, float(np.cbrt(np.prod(extent) / 4e6)))
    shape = tuple(int(n) for n in np.floor(extent / step).astype(int) + 1)
    m = np.eye(4)
    m[:3, :3] *= step
    m[:3, 3] = lo
    return m, shape  # type: ignore[return-value]


def locate_kidney_details(volume: Volume) -> KidneyLocation:
    """Find the urine-filled collecting system without ground truth (see `locate_kidney`)."""
    grid, shape = _working_grid(volume)
    step = float(grid[0, 0])
    # Box-average blocks of source voxels first: a cheap anti-aliasing filter that also makes
    # the resampling of large images fast; the smoothing below does the rest.
    image = resample_to_grid(block_mean(volume, step), grid, shape, fill=np.nan, anti_aliasing=False)
    inside = np.isfinite(image)
    if inside.sum() < 1000:
        raise ComputationError("the image is too small to locate a kidney in it; give the centre "
                               "explicitly (center_mm / --center)", volume.path)
    raw = image[inside]
    median = float(np.median(raw))
    robust_std = 1.4826 * float(np.median(np.abs(raw - median)))
    if robust_std <= 0:
        robust_std = float(raw.std()) or 1.0
    filled = np.where(inside, image, median).astype(np.float32)
    smooth = ndimage.gaussian_filter(filled, sigma=1.0, mode="nearest")
    smooth_in = smooth[inside]
    # A threshold inside the bulk of the intensities (e.g. the 90th percentile when soft
    # tissue fills most of the field) makes noise patches percolate into blobs; urine must
    # stand out, so no threshold lies below the contrast floor.
    floor = median + _MIN_CONTRAST * robust_std
    thresholds = np.unique(np.maximum(np.percentile(smooth_in, _PERCENTILES), floor))
    box = ndimage.find_objects(inside.astype(np.int8))[0]
    inside_lo = np.array([s.start for s in box])
    inside_hi = np.array([s.stop for s in box])

    voxel_mL = step ** 3 / 1000.0
    candidates: list[KidneyCandidate] = []
    n_seen = 0
    for t in thresholds:
        labels, n = ndimage.label((smooth > t) & inside)
        if n == 0:
            continue
        n_seen += n
        candidates += _score_components(labels, n, filled, inside_lo, inside_hi, grid, voxel_mL,
                                        median, robust_std, float(t))
    if not candidates:
        raise ComputationError(
            "no plausible urine-filled collecting system found: no bright, compact structure of "
            f"{KIDNEY_VOLUME_ML[0]:g}-{KIDNEY_VOLUME_ML[1]:g} mL stands out of the image (pure noise, "
            "a non-T2 sequence or no kidney in the field of view?); give the centre explicitly "
            "(center_mm / --center X,Y,Z in world RAS mm)", volume.path)
    candidates.sort(key=lambda c: c.score, reverse=True)
    distinct: list[KidneyCandidate] = []
    for c in candidates:
        if all(np.linalg.norm(c.center_mm - d.center_mm) > DISTINCT_MM for d in distinct):
            distinct.append(c)
    best = distinct[0]
    return KidneyLocation(center_mm=best.center_mm, best=best, distinct=tuple(distinct), n_components=n_seen)


def _score_components(labels: np.ndarray, n: int, image: np.ndarray,
                      inside_lo: np.ndarray, inside_hi: np.ndarray,
                      grid: np.ndarray, voxel_mL: float, median: float, robust_std: float,
                      threshold: float) -> list[KidneyCandidate]:
    """Vectorised per-component statistics and the plausibility score."""
    flat = labels.ravel()
    fg = flat > 0
    lab = flat[fg]
    counts = np.bincount(lab, minlength=n + 1).astype(np.float64)
    vol_mL = counts * voxel_mL
    keep = (vol_mL >= KIDNEY_VOLUME_ML[0]) & (vol_mL <= KIDNEY_VOLUME_ML[1])
    keep[0] = False
    if not keep.any():
        return []
    ijk = np.stack(np.unravel_index(np.flatnonzero(fg), labels.shape), axis=1).astype(np.float64)
    step = float(grid[0, 0])
    xyz = ijk * step  # isotropic RAS-aligned grid: moments in mm up to the origin
    c = np.maximum(counts, 1.0)
    mean = np.stack([np.bincount(lab, xyz[:, a], n + 1) / c for a in range(3)], axis=1)
    d = xyz - mean[lab]
    cov = np.empty((n + 1, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(lab, d[:, a] * d[:, b], n + 1) / c
    # A voxel is a cube: add its own second moment so that tiny components are not degenerate.
    cov += np.eye(3) * step ** 2 / 12.0
    eig = np.clip(np.linalg.eigvalsh(cov), 1e-12, None)  # ascending
    elongation = np.sqrt(eig[:, 2] / eig[:, 0])
    ellipsoid_mm3 = 4.0 / 3.0 * np.pi * np.prod(np.sqrt(5.0 * eig), axis=1)
    fill = counts * step ** 3 / ellipsoid_mm3
    mean_intensity = np.bincount(lab, image.ravel()[fg], n + 1) / c
    contrast = (mean_intensity - median) / robust_std
    # Through-going structures (spinal canal, aorta, a bowel segment): the bounding box
    # reaches both ends of the sampled image along an axis along which the component is
    # also clearly longest. A kidney cut by a thin slab still passes (it is not tube-like).
    lo = np.full((n + 1, 3), np.inf)
    hi = np.full((n + 1, 3), -np.inf)
    np.minimum.at(lo, lab, ijk)
    np.maximum.at(hi, lab, ijk)
    extent = np.maximum(hi - lo + 1.0, 0.0)
    through = (lo <= inside_lo + 1) & (hi + 1 >= inside_hi - 1)
    others = np.stack([np.maximum(extent[:, 1], extent[:, 2]), np.maximum(extent[:, 0], extent[:, 2]),
                       np.maximum(extent[:, 0], extent[:, 1])], axis=1)
    spans = (through & (extent >= 1.5 * others)).any(axis=1)
    keep &= ~spans
    keep &= (elongation <= _MAX_ELONGATION) & (fill >= _MIN_FILL) & (contrast >= _MIN_CONTRAST)
    out = []
    for k in np.flatnonzero(keep):
        score = float(contrast[k] ** _CONTRAST_POWER * fill[k] / elongation[k] * vol_mL[k] ** _VOLUME_POWER)
        center = (grid[:3, :3] @ (mean[k] / step) + grid[:3, 3])
        out.append(KidneyCandidate(center_mm=center, volume_mL=float(vol_mL[k]),
                                   elongation=float(elongation[k]), fill_ratio=float(fill[k]),
                                   contrast=float(contrast[k]), threshold=threshold, score=score))
    return out


def locate_kidney(volume: Volume) -> np.ndarray:
    """(3,) world RAS mm: centre of the urine-filled collecting system, found without any
    ground truth, for T2-weighted MRU in which urine is the brightest structure.

    Heuristic: resample to an isotropic RAS grid (>= 2 mm), smooth (Gaussian, 1 voxel),
    threshold at several high percentiles of the bright tail (90-99.8 %, never below the
    median + 3 robust standard deviations, where noise patches percolate), label connected
    components, and keep those that are plausible collecting systems:
    volume 1-1000 mL; not running through the field of view (reaching both ends of the
    image along an axis along which it is 1.5 times longer than across: spinal canal,
    aorta; a kidney cut by a thin slab is not tube-like and stays); blob-like (elongation sqrt(l_max/l_min) of
    the second moments <= 4, rejects straight tubes; fill ratio volume / moment-ellipsoid
    volume >= 0.3, rejects thin curved bowel loops); bright (mean intensity >= 3 robust
    standard deviations above the image median, rejects noise). The score is
    contrast * fill / elongation * sqrt(volume mL): among bright blobs the largest wins (a
    hydronephrotic system is the largest urine-filled blob besides the bladder); at the lower
    thresholds it may be the whole kidney (collecting system merged with parenchyma), whose
    centroid is a few mm from the collecting system's. The centroid of the best component is
    returned. Raises `ComputationError` when no component qualifies (e.g. pure noise).

    Small (< 3 mL) systems beside a bright bowel loop are the hard cases (accuracy on the
    phantom: benchmarks/results_network.md, "Figures behind the constants"). Limitations: a full bladder is also a bright blob; bilateral hydronephrosis gives two
    candidates (see `KidneyLocation.ambiguous`). Pass the centre explicitly then.
    `locate_kidney_details` returns the scores and the runner-up.
    """
    return locate_kidney_details(volume).center_mm
