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

from foundation.atomic import write_text_atomic
from foundation.errors import ComputationError, InputError
from foundation.json_file import read_json
from kidmesh.intensity import CLIP_PERCENTILES, zscore  # noqa: F401  (CLIP_PERCENTILES re-exported)
from kidmesh.locator_choice import LocatorChoice
from kidmesh.resample import resample_to_grid, source_inside_mask
from kidmesh.volume_io import Volume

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
        record = read_json(path, "crop transform")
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


def inside_image_fraction(volume: Volume, transform: CropTransform) -> float:
    """Fraction of crop voxel centres lying inside the image (see `source_inside_mask`)."""
    return float(source_inside_mask(volume, transform.index_to_world, transform.size).mean())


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
    location:            the locator's answer (`LocatorChoice.locate`) when located automatically.
    """

    array: np.ndarray
    transform: CropTransform
    center_mm: np.ndarray
    located_automatically: bool
    inside_fraction: float = 1.0
    normalization: dict[str, float] = field(default_factory=dict)
    location: Any = None


def zoom_constants(mode: str, first: dict[str, float]) -> dict[str, Any] | None:
    """The normalisation constants of a zoomed model's second crop (`model.zoom_normalization`),
    given the first crop's (`zscore`'s record): None for "crop" (its own z-score); the first
    crop's for "first_crop"; for "first_crop_scale" the first crop's mean and spread with the
    second crop's own clip bounds. Why the last: the first crop's upper clip (its 99.5th
    percentile) can lie below the urine of a small system, which "first_crop" then flattens to
    one value together with every bright neighbour."""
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
               normalization: dict[str, float] | None = None, locator: LocatorChoice | None = None
               ) -> Preprocessed:
    """Crop `volume` around the kidney onto an isotropic RAS grid and z-score it.

    spacing_mm: crop voxel size (mm); size: voxels per axis (int or 3 ints);
    center_mm: (3,) world RAS mm of the crop centre (e.g. a landmark); None locates the
    kidney automatically (by `locator`, default the hand rules); normalization: the intensity constants of another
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
        location = (locator or LocatorChoice()).locate(volume)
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
