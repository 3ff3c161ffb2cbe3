"""Network input: an isotropic, RAS-aligned crop around the kidney, z-scored.

Crop grid. A crop is a regular grid of S0 x S1 x S2 voxels, isotropic with spacing `s` mm,
whose array axes run along world +R, +A, +S. `CropTransform.index_to_world` (4, 4) maps a crop
voxel index (i0, i1, i2) to world RAS mm. The image is sampled onto it through the image's
inverse affine with trilinear interpolation, which also resamples oblique, anisotropic and
thick-slice acquisitions; where the crop leaves the image the crop holds the image minimum.
When the crop is coarser than the image along an axis, the image is first smoothed with a
Gaussian of sigma = (s / spacing - 1) / 2 source voxels along it (anti-aliasing).

Normalised coordinates (the network's [-1, 1]^3 space, everybody relies on this):

    n_a = 2 * i_a / (S_a - 1) - 1        for crop array axis a = 0, 1, 2,

i.e. the centres of the first and last voxels along an axis are n = -1 and n = +1
(``align_corners=True``). Because the crop axes are RAS-aligned, n_0, n_1, n_2 increase
towards R, A, S. The crop centre (`center_mm`) is n = 0.

Torch: for a crop tensor of shape (B, C, S0, S1, S2) = (B, C, D, H, W),
``grid_sample(..., align_corners=True)`` reads ``grid[..., 0]`` along W (array axis 2) and
``grid[..., 2]`` along D (axis 0), so it needs (n2, n1, n0): use `normalized_to_grid_sample`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from kidmesh.volume_io import Volume
from foundation.atomic import write_text_atomic
from foundation.errors import ComputationError, InputError

#: Intensity percentiles clipped before z-scoring (robust to a few hot voxels).
CLIP_PERCENTILES = (0.5, 99.5)
#: Largest crop edge (voxels) accepted; 512^3 float32 is 512 MiB.
MAX_CROP_SIZE = 512
_CONVENTION = "n_a = 2*i_a/(S_a-1) - 1 (align_corners=True); crop axes along +R,+A,+S"


@dataclass(frozen=True)
class CropTransform:
    """Geometry of a crop: crop voxel index <-> world RAS mm <-> normalised [-1, 1]^3.

    index_to_world: (4, 4) float64, crop index (i0, i1, i2, 1) -> world RAS mm.
    size:           (S0, S1, S2) voxels.
    spacing_mm:     isotropic voxel size in mm.
    The normalised convention is in the module docstring (align_corners=True).
    """

    index_to_world: np.ndarray
    size: tuple[int, int, int]
    spacing_mm: float

    def __post_init__(self) -> None:
        m = np.array(self.index_to_world, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError("index_to_world must be a finite (4, 4) matrix")
        size = tuple(int(s) for s in np.broadcast_to(np.asarray(self.size), (3,)))
        if min(size) < 2:
            raise ValueError(f"crop size must be >= 2 along every axis, got {size}")
        m.setflags(write=False)
        object.__setattr__(self, "index_to_world", m)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "spacing_mm", float(self.spacing_mm))

    @classmethod
    def centered(cls, center_mm: np.ndarray, spacing_mm: float, size: int | tuple[int, int, int]) -> CropTransform:
        """RAS-aligned crop of `size` voxels at `spacing_mm` whose centre (n = 0) is `center_mm`."""
        size3 = np.broadcast_to(np.asarray(size, dtype=np.int64), (3,))
        m = np.eye(4)
        m[:3, :3] *= spacing_mm
        m[:3, 3] = np.asarray(center_mm, dtype=np.float64) - spacing_mm * (size3 - 1) / 2.0
        return cls(m, tuple(int(s) for s in size3), float(spacing_mm))

    # -- matrices -----------------------------------------------------------------------
    def normalized_to_index_matrix(self) -> np.ndarray:
        """(4, 4): normalised n -> crop index i = (n + 1) (S - 1) / 2."""
        half = (np.asarray(self.size, dtype=np.float64) - 1.0) / 2.0
        m = np.eye(4)
        m[:3, :3] = np.diag(half)
        m[:3, 3] = half
        return m

    def normalized_to_world_matrix(self) -> np.ndarray:
        """(4, 4): normalised n -> world RAS mm (for applying the map in torch)."""
        return self.index_to_world @ self.normalized_to_index_matrix()

    def world_to_normalized_matrix(self) -> np.ndarray:
        """(4, 4): world RAS mm -> normalised n."""
        return np.linalg.inv(self.normalized_to_world_matrix())

    # -- point maps (all (N, 3) float64) ---------------------------------------------------
    def index_to_world_points(self, ijk: np.ndarray) -> np.ndarray:
        """(N, 3) crop indices (fractional allowed) -> (N, 3) world RAS mm."""
        return _apply(self.index_to_world, ijk)

    def world_to_index_points(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) world RAS mm -> (N, 3) fractional crop indices."""
        return _apply(np.linalg.inv(self.index_to_world), xyz)

    def normalized_to_world(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) normalised (n0, n1, n2) -> (N, 3) world RAS mm."""
        return _apply(self.normalized_to_world_matrix(), points)

    def world_to_normalized(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world RAS mm -> (N, 3) normalised (n0, n1, n2)."""
        return _apply(self.world_to_normalized_matrix(), points)

    # -- serialisation --------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict; float64 values survive `json` exactly (shortest repr round trip)."""
        return {"index_to_world": [[float(v) for v in row] for row in self.index_to_world],
                "size": list(self.size), "spacing_mm": self.spacing_mm,
                "normalized_convention": _CONVENTION, "world_frame": "RAS mm"}

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> CropTransform:
        """Inverse of `to_json`; extra keys (e.g. those of a preprocess `transform.json`) are ignored."""
        try:
            return cls(np.asarray(record["index_to_world"], dtype=np.float64),
                       tuple(record["size"]), float(record["spacing_mm"]))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"not a crop transform record: {err}") from None

    def save(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        """Write the transform (plus `extra` top-level keys) as JSON, atomically."""
        record = {**(extra or {}), **self.to_json()}
        write_text_atomic(path, json.dumps(record, indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> CropTransform:
        """Read a transform written by `save` or by `kidmesh preprocess` (transform.json)."""
        path = Path(path)
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError("file not found", path) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise InputError(f"not a JSON crop transform: {err}", path) from None
        try:
            return cls.from_json(record)
        except InputError as err:
            raise InputError(err.problem, path) from None


def normalized_to_grid_sample(points):
    """(..., 3) normalised (n0, n1, n2) -> (..., 3) (n2, n1, n0), the order `torch.grid_sample`
    expects for a crop tensor (B, C, S0, S1, S2). A numpy array gives a numpy view; a torch
    tensor gives a torch tensor (``flip(-1)``, differentiable)."""
    if not isinstance(points, np.ndarray) and hasattr(points, "flip"):
        return points.flip(-1)
    return np.asarray(points)[..., ::-1]


def _apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p @ matrix[:3, :3].T + matrix[:3, 3]


# --------------------------------------------------------------------------- resampling

def resample_to_grid(volume: Volume, index_to_world: np.ndarray, shape: tuple[int, int, int],
                     order: int = 1, fill: float | None = None, anti_aliasing: bool = True) -> np.ndarray:
    """Sample `volume` on the grid `index_to_world` (4, 4) of `shape` voxels -> float32 array.

    Trilinear (`order=1`) by default. A voxel covers +-half a voxel around its centre, so the
    image extends half a voxel beyond its outer voxel centres (edge values there); beyond
    that the value is `fill` (default: the image minimum). With `anti_aliasing`, axes on
    which the target grid is coarser than the image are Gaussian-smoothed first
    (sigma = (ratio - 1) / 2 source voxels).
    """
    data = volume.data
    fill = float(data.min()) if fill is None else float(fill)
    index_to_world = np.asarray(index_to_world, dtype=np.float64)
    shape = tuple(int(n) for n in shape)
    target_to_source = np.linalg.inv(volume.affine) @ index_to_world
    matrix, offset = target_to_source[:3, :3], target_to_source[:3, 3]

    sigma = np.zeros(3)
    if anti_aliasing:
        target_step = np.linalg.norm(index_to_world[:3, :3], axis=0).min()
        sigma = np.maximum(0.0, (target_step / volume.spacing_mm - 1.0) / 2.0)
    # Only the source box that the target grid touches (plus the filter's reach) is processed.
    corners = np.array(np.meshgrid(*[[0, n - 1] for n in shape], indexing="ij")).reshape(3, -1).T
    src = corners @ matrix.T + offset
    margin = np.ceil(4.0 * sigma) + 2
    lo = np.clip(np.floor(src.min(axis=0) - margin), 0, np.asarray(data.shape)).astype(int)
    hi = np.clip(np.ceil(src.max(axis=0) + margin) + 1, 0, np.asarray(data.shape)).astype(int)
    inside = source_inside_mask(volume, index_to_world, shape)
    if (hi <= lo).any() or not inside.any():
        return np.full(shape, fill, dtype=np.float32)
    sub = data[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    if (sigma > 0).any():
        sub = ndimage.gaussian_filter(sub.astype(np.float32), sigma=sigma, mode="nearest")
    # A diagonal matrix (grid axes along the image axes) takes scipy's faster zoom/shift path.
    is_diagonal = not np.any(matrix - np.diag(np.diag(matrix)))
    out = ndimage.affine_transform(sub, np.diag(matrix) if is_diagonal else matrix,
                                   offset=offset - lo, output_shape=shape,
                                   order=order, mode="nearest", prefilter=order > 1, output=np.float32)
    out[~inside] = fill
    return out


def source_inside_mask(volume: Volume, index_to_world: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """(shape) bool: target voxel centres lying inside the image (within half a voxel of its
    outer voxel centres, i.e. inside the physical extent of the image's voxels)."""
    target_to_source = np.linalg.inv(volume.affine) @ np.asarray(index_to_world, dtype=np.float64)
    axes = [np.arange(n, dtype=np.float64) for n in shape]
    inside = np.ones(shape, dtype=bool)
    for a, n_src in enumerate(volume.shape):
        row = target_to_source[a]
        coord = (row[0] * axes[0][:, None, None] + row[1] * axes[1][None, :, None]
                 + row[2] * axes[2][None, None, :] + row[3])
        inside &= (coord >= -0.5) & (coord <= n_src - 0.5)
    return inside


def block_mean(volume: Volume, target_mm: float) -> Volume:
    """Average blocks of floor(target_mm / spacing) voxels along each axis (a box filter and
    subsampling in one); trailing voxels that do not fill a block are dropped. The affine
    places each block's value at the centre of its voxels, so world positions are kept."""
    factors = np.maximum(1, np.floor(target_mm / volume.spacing_mm + 1e-9)).astype(int)
    if (factors == 1).all():
        return volume
    n = np.asarray(volume.shape) // factors
    if (n < 2).any():
        return volume
    d = volume.data[:n[0] * factors[0], :n[1] * factors[1], :n[2] * factors[2]]
    d = d.reshape(n[0], factors[0], n[1], factors[1], n[2], factors[2]).mean(axis=(1, 3, 5), dtype=np.float32)
    scale = np.eye(4)
    scale[:3, :3] = np.diag(factors)
    scale[:3, 3] = (factors - 1) / 2.0
    return Volume(d, volume.affine @ scale, volume.path)


def inside_image_fraction(volume: Volume, transform: CropTransform) -> float:
    """Fraction of crop voxel centres lying inside the image (see `source_inside_mask`)."""
    return float(source_inside_mask(volume, transform.index_to_world, transform.size).mean())


# --------------------------------------------------------------------------- kidney location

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
        return {"center_mm": [float(v) for v in self.center_mm], "best": self.best.to_json(),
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

    Measured on 24 stages of the project's phantom (12 patients, seed 0, 2 mm, LPS, grades
    1-4): median error 8 mm to the collecting-system centroid; 20/24 within 15 mm, 23/24
    within 21 mm; the one gross miss (62 mm, a 3 mL post-operative system next to a bowel
    loop) was flagged `ambiguous`. Small (< 3 mL) systems are the hard cases.
    Limitations: a full bladder is also a bright blob; bilateral hydronephrosis gives two
    candidates (see `KidneyLocation.ambiguous`). Pass the centre explicitly then.
    `locate_kidney_details` returns the scores and the runner-up.
    """
    return locate_kidney_details(volume).center_mm


# --------------------------------------------------------------------------- preprocessing

@dataclass
class Preprocessed:
    """Network input and its geometry.

    array:               (S0, S1, S2) float32, clipped at the 0.5/99.5 percentiles of the crop,
                         then z-scored (mean 0, std 1 over the crop); or clipped and scaled
                         with the constants of another crop (`preprocess(normalization=...)`).
    transform:           the crop geometry (see the module docstring for the convention).
    center_mm:           (3,) world RAS mm of the crop centre.
    located_automatically: True if `center_mm` came from `locate_kidney`.
    inside_fraction:     fraction of the crop that lies inside the image.
    normalization:       clip bounds, mean/std used and the fill value outside the image
                         (source intensity units).
    location:            `locate_kidney_details` result when located automatically.
    """

    array: np.ndarray
    transform: CropTransform
    center_mm: np.ndarray
    located_automatically: bool
    inside_fraction: float = 1.0
    normalization: dict[str, float] = field(default_factory=dict)
    location: KidneyLocation | None = None


def zscore(array: np.ndarray, percentiles: tuple[float, float] = CLIP_PERCENTILES) -> tuple[np.ndarray, dict[str, float]]:
    """Clip at the given percentiles, then z-score -> (float32 array, record of the constants)."""
    lo, hi = (float(v) for v in np.percentile(array, percentiles))
    clipped = np.clip(array, lo, hi, dtype=np.float64) if hi > lo else array.astype(np.float64)
    mean, std = float(clipped.mean()), float(clipped.std())
    if not std > 0:
        raise ComputationError("the crop has a constant intensity (it lies in an empty part of the image?)")
    return ((clipped - mean) / std).astype(np.float32), {"clip_low": lo, "clip_high": hi,
                                                         "mean": mean, "std": std}


def zoom_constants(mode: str, first: dict[str, float]) -> dict[str, Any] | None:
    """The normalisation constants of a zoomed model's second crop (`model.zoom_normalization`),
    given the first crop's (`zscore`'s record): None for "crop" (its own z-score); the first
    crop's for "first_crop"; for "first_crop_scale" the first crop's mean and spread with the
    second crop's own clip bounds. Why the last: the first crop's upper clip (its 99.5th
    percentile) can lie below the urine of a small system, which "first_crop" then flattens to
    one value together with every bright neighbour (validation syn0071 pre: clip 521, urine
    766-967)."""
    if mode == "crop":
        return None
    if mode == "first_crop":
        return dict(first)
    if mode == "first_crop_scale":
        return {**first, "clip": "own"}
    raise ValueError(f"unknown zoom normalisation {mode!r}")


def normalize_with(array: np.ndarray, constants: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
    """Clip and scale with the constants of another crop (`zscore`'s record: clip_low,
    clip_high, mean, std, source intensity units) -> (float32 array, record of the constants).
    With constants["clip"] == "own" the clip bounds are the array's own percentiles
    (CLIP_PERCENTILES) and only mean and std are taken."""
    try:
        if constants.get("clip") == "own":
            lo, hi = (float(v) for v in np.percentile(array, CLIP_PERCENTILES))
            constants = {**constants, "clip_low": lo, "clip_high": hi}
        lo, hi, mean, std = (float(constants[k]) for k in ("clip_low", "clip_high", "mean", "std"))
    except (KeyError, TypeError, ValueError, AttributeError):
        raise InputError(f"normalisation constants need clip_low, clip_high, mean and std, got {constants!r}") from None
    if not (np.isfinite([lo, hi, mean, std]).all() and std > 0 and hi >= lo):
        raise InputError(f"normalisation constants must be finite with std > 0 and clip_high >= clip_low, "
                         f"got {constants!r}")
    out = (np.clip(array, lo, hi, dtype=np.float64) - mean) / std
    record = {"clip_low": lo, "clip_high": hi, "mean": mean, "std": std, "given": True}
    if constants.get("clip") == "own":
        record["clip"] = "own"
    return out.astype(np.float32), record


def preprocess(volume: Volume, spacing_mm: float = 1.0, size: int | tuple[int, int, int] = 128,
               center_mm: np.ndarray | None = None, anti_aliasing: bool = True,
               normalization: dict[str, float] | None = None) -> Preprocessed:
    """Crop `volume` around the kidney onto an isotropic RAS grid and z-score it.

    spacing_mm: crop voxel size (mm); size: voxels per axis (int or 3 ints);
    center_mm: (3,) world RAS mm of the crop centre (e.g. a landmark); None locates the
    kidney automatically (`locate_kidney`); normalization: the intensity constants of another
    crop (its `Preprocessed.normalization`) instead of the crop's own z-score. Raises `InputError` for bad parameters or a
    centre outside the image, `ComputationError` when the kidney cannot be located.
    """
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise InputError(f"crop spacing must be a positive number of mm, got {spacing_mm}")
    size3 = np.broadcast_to(np.asarray(size), (3,))
    if not np.issubdtype(size3.dtype, np.integer) or (size3 < 2).any() or (size3 > MAX_CROP_SIZE).any():
        raise InputError(f"crop size must be integers from 2 to {MAX_CROP_SIZE}, got {size}")
    location = None
    if center_mm is None:
        location = locate_kidney_details(volume)
        center = location.center_mm
    else:
        center = np.asarray(center_mm, dtype=np.float64).reshape(-1)
        if center.shape != (3,) or not np.isfinite(center).all():
            raise InputError(f"the crop centre must be 3 finite world coordinates (mm), got {center_mm}")
        idx = volume.world_to_index(center)[0]
        if ((idx < -0.5) | (idx > np.asarray(volume.shape) - 0.5)).any():
            lo, hi = volume.bounds_mm()
            raise InputError(
                f"the crop centre {center.round(2).tolist()} mm lies outside the image (world RAS box "
                f"{lo.round(1).tolist()} to {hi.round(1).tolist()} mm); coordinates are world RAS: if "
                "they come from an LPS viewer, negate x and y", volume.path)
    transform = CropTransform.centered(center, float(spacing_mm), tuple(int(s) for s in size3))
    crop = resample_to_grid(volume, transform.index_to_world, transform.size, anti_aliasing=anti_aliasing)
    try:
        array, record = zscore(crop) if normalization is None else normalize_with(crop, normalization)
        record["fill_value"] = float(volume.data.min())
    except ComputationError as err:
        raise ComputationError(err.problem, volume.path) from None
    return Preprocessed(array=array, transform=transform, center_mm=center,
                        located_automatically=center_mm is None,
                        inside_fraction=inside_image_fraction(volume, transform),
                        normalization=record, location=location)


def crop_mask(mask: Volume, transform: CropTransform) -> np.ndarray:
    """(S0, S1, S2) uint8 0/1: `mask` sampled on the crop grid (trilinear > 0.5, with the same
    anti-aliasing as the image; outside the mask's grid is background)."""
    frac = resample_to_grid(Volume(mask.data.astype(np.float32), mask.affine, mask.path),
                            transform.index_to_world, transform.size, fill=0.0, anti_aliasing=True)
    return (frac > 0.5).astype(np.uint8)
