"""MRU-like images drawn at random from a label volume (SynthSeg, Billot et al. 2023).

    appearance = draw_appearance(rng, TRAINING_APPEARANCE)      # what the scanner and patient look like
    volume = acquire(labels, urine_fraction, affine, appearance, rng)

`acquire` returns the image as a scanner would have acquired it, on its own acquisition grid, so
that the caller runs the real preprocessing on it exactly as at inference. The steps:
1. intensity per label: a mean and a within-label spread (per-voxel Gaussian) for every label of
   `kidmesh.synth.labels.LABELS`, drawn independently per label from the range of its KIND; urine
   is bright on average, any other fluid and fat can be as bright or brighter, tissues mid-range,
   air and gas dark, blood dark (flow void) or bright; optionally a smooth texture field with a
   signed amplitude per label; with `free_contrast_probability`, every label but air is drawn
   from [0, 1] instead (any MR contrast, not only a urogram's: the locator's training);
2. partial volume of the urine: a voxel with 0 < urine_fraction < 1 mixes the urine with the
   tissue it borders (its own label, or for a urine voxel the nearest non-urine voxel within two
   voxels, the one least urine among equally near ones), so a sub-voxel ureter stays a faint chain;
3. acquisition (`kidmesh.synth.acquisition`): the slice profile blur and point sampling onto a
   grid of random orientation, resolution, slice thickness and tilt covering the region, with
   optionally one or two edges of the field of view missing;
4. a smooth multiplicative bias field exp(a * field) (the field of unit RMS clipped to +-1.5, as
   the phantom's, with larger a);
5. Rician noise (sigma = the urine's mean / SNR; magnitude of complex Gaussian noise), gamma
   (x ** exp(g) on the relative image, in which label means lie in [0, 1]), then a global scale
   and offset (scanner units).

Intensities before step 5 are relative: every label mean lies in [0, 1].
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from foundation.errors import InputError
from kidmesh.synth.acquisition import (MAX_FOV_CUT, MAX_TILT_DEG, ORIENTATIONS, AcquisitionGeometry,
                                       acquisition_grid, cut_region, plan_sampling, plane_wave_field,
                                       random_waves, sample_with_profile, write_acquisition)
from kidmesh.synth.labels import KIND_OF, LABELS, URINE
from kidmesh.volume_io import Volume

__all__ = ["AppearanceSettings", "TRAINING_APPEARANCE", "STRESS_APPEARANCE", "HELD_OUT", "Appearance",
           "draw_appearance", "acquire", "write_acquisition", "draw_in_bands", "in_bands", "bands_overlap"]

#: a union of closed intervals, sorted and disjoint: ((lo, hi), ...); draws are uniform over it
Bands = tuple[tuple[float, float], ...]
TEXTURE_WAVES = 3
BIAS_WAVES = 3
BIAS_CLIP = 1.5
_NEIGHBOUR_RADIUS = 2


def draw_in_bands(rng: np.random.Generator, bands: Bands) -> float:
    """A value drawn uniformly over the union of `bands` (by length; single points equally)."""
    lengths = np.array([hi - lo for lo, hi in bands], dtype=np.float64)
    if lengths.sum() <= 0:
        return float(bands[int(rng.integers(len(bands)))][0])
    u = float(rng.uniform(0.0, lengths.sum()))
    k = min(int(np.searchsorted(np.cumsum(lengths), u, side="right")), len(bands) - 1)
    return float(min(bands[k][0] + u - (np.cumsum(lengths)[k] - lengths[k]), bands[k][1]))


def in_bands(value: float, bands: Bands) -> bool:
    return any(lo <= value <= hi for lo, hi in bands)


def bands_overlap(a: Bands, b: Bands) -> bool:
    """True when `a` and `b` share an interval of positive length (touching ends do not count)."""
    return any(min(ah, bh) > max(al, bl) for al, ah in a for bl, bh in b)


# --------------------------------------------------------------------------- settings

@dataclass(frozen=True)
class AppearanceSettings:
    """Every range an appearance is drawn from (defaults: the training settings).

    Intensities (relative, [0, 1]): `urine_mean`; `fluid_mean` for every other fluid (the other
    kidney's urine, gallbladder, stomach, bowel fluid, CSF, cysts); `fat_mean`, `tissue_mean`,
    `air_mean` (air and bowel gas), `bone_mean`; blood bright with `blood_bright_probability`
    (`blood_bright_mean`) else a flow void (`blood_dark_mean`); with `free_contrast_probability`
    every label mean but air's is uniform in [0, 1] (a contrast that is not a urogram's; 0 draws
    nothing from the generator, so settings without it give the same draws); `spread`: the per-voxel standard
    deviation within a label. Texture: with `texture_probability`, a smooth field of
    TEXTURE_WAVES waves of `texture_wavelength_mm`, with a signed amplitude per label whose size
    lies in `texture_amplitude`.
    Acquisition: `orientation_probabilities` (sagittal, coronal, axial); `in_plane_mm`,
    `slice_mm`; in-plane FWHM = `fwhm_factor` x in_plane_mm; slab Gaussian sigma =
    `slab_sigma_factor` x slice_mm; with `tilt_probability` a tilt in `tilt_deg` (else none);
    `fov_cut_probabilities` of cutting 0, 1 or 2 edges of the region (two on different axes),
    each removing a fraction in `fov_cut_fraction` (at most MAX_FOV_CUT) of the region along its
    axis, so the region's centre always stays in the image.
    Image: bias amplitude a in `bias_amplitude`, wavelengths in `bias_wavelength_mm`; `snr`;
    log-gamma g ~ N(0, `log_gamma_sd`) restricted to `log_gamma`; output = `scale` x relative
    ** exp(g) + `offset`.
    Validated when built (InputError).
    """

    urine_mean: Bands = ((0.6, 0.78), (0.86, 1.0))
    fluid_mean: Bands = ((0.2, 1.0),)
    fat_mean: Bands = ((0.05, 0.55), (0.65, 1.0))
    tissue_mean: Bands = ((0.08, 0.3), (0.38, 0.55))
    air_mean: Bands = ((0.0, 0.06),)
    bone_mean: Bands = ((0.1, 0.6),)
    blood_dark_mean: Bands = ((0.0, 0.1),)
    blood_bright_mean: Bands = ((0.45, 0.95),)
    blood_bright_probability: float = 0.5
    free_contrast_probability: float = 0.0
    spread: Bands = ((0.0, 0.05),)
    texture_probability: float = 0.5
    texture_amplitude: Bands = ((0.0, 0.12),)
    texture_wavelength_mm: Bands = ((10.0, 50.0),)
    orientation_probabilities: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3)
    in_plane_mm: Bands = ((0.6, 1.1), (1.4, 2.0))
    slice_mm: Bands = ((1.0, 3.5), (4.5, 6.0))
    fwhm_factor: Bands = ((0.8, 1.2),)
    slab_sigma_factor: Bands = ((0.0, 0.15),)
    tilt_probability: float = 0.5
    tilt_deg: Bands = ((0.0, 6.0), (9.0, 15.0))
    fov_cut_probabilities: tuple[float, float, float] = (0.5, 0.3, 0.2)
    fov_cut_fraction: Bands = ((0.0, 0.25),)
    bias_amplitude: Bands = ((0.0, 0.3), (0.4, 0.6))
    bias_wavelength_mm: Bands = ((100.0, 400.0),)
    snr: Bands = ((5.0, 12.0), (16.0, 40.0))
    log_gamma_sd: float = 0.25
    log_gamma: Bands = ((-0.5, 0.5),)
    scale: Bands = ((100.0, 4000.0),)
    offset: Bands = ((0.0, 200.0),)

    def __post_init__(self) -> None:
        limits = {"fwhm_factor": (0.1, 5.0), "slab_sigma_factor": (0.0, 1.0), "in_plane_mm": (0.1, 10.0),
                  "slice_mm": (0.1, 20.0), "tilt_deg": (0.0, MAX_TILT_DEG), "fov_cut_fraction": (0.0, MAX_FOV_CUT),
                  "bias_amplitude": (0.0, 2.0), "bias_wavelength_mm": (1.0, 1e4), "snr": (0.5, 1e4),
                  "log_gamma": (-1.5, 1.5), "scale": (1e-6, 1e9), "offset": (-1e9, 1e9),
                  "spread": (0.0, 0.5), "texture_amplitude": (0.0, 0.5), "texture_wavelength_mm": (1.0, 1e4)}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name.endswith("_probability"):
                _check_probability(value, f.name)
            elif f.name.endswith("_probabilities"):
                _check_probabilities(value, f.name)
            elif f.name == "log_gamma_sd":
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                    raise InputError(f"appearance setting log_gamma_sd must be a positive number, got {value!r}")
            else:
                object.__setattr__(self, f.name, _checked_bands(value, f.name, *limits.get(f.name, (0.0, 1.0))))


def _check_probability(value: Any, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise InputError(f"appearance setting {name} must be a probability in [0, 1], got {value!r}")


def _check_probabilities(value: Any, name: str) -> None:
    try:
        ok = len(value) == 3 and all(0.0 <= float(p) <= 1.0 for p in value) and abs(sum(value) - 1.0) < 1e-9
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"appearance setting {name} must be 3 probabilities summing to 1, got {value!r}")


def _checked_bands(value: Any, name: str, lowest: float, highest: float) -> Bands:
    """`value` as sorted, disjoint, finite (lo, hi) pairs inside [lowest, highest], else InputError."""
    try:
        bands = tuple((float(lo), float(hi)) for lo, hi in value)
    except (TypeError, ValueError):
        bands = ()
    ok = bool(bands) and all(math.isfinite(lo) and math.isfinite(hi) and lowest <= lo <= hi <= highest
                             for lo, hi in bands)
    ok = ok and all(a[1] <= b[0] for a, b in zip(bands, bands[1:]))
    if not ok:
        raise InputError(f"appearance setting {name} must be sorted, disjoint (low, high) intervals inside "
                         f"[{lowest:g}, {highest:g}], got {value!r}")
    return bands


TRAINING_APPEARANCE = AppearanceSettings()

#: The frozen stress cohort's settings. Held-out bands that training never draws (`HELD_OUT`,
#: disjoint from the training bands): urine mean [0.78, 0.86], tissue mean [0.3, 0.38], fat mean
#: [0.55, 0.65], in-plane pixels [1.1, 1.4] mm, slices [3.5, 4.5] mm, tilts [6, 9] deg, bias
#: amplitude [0.3, 0.4], SNR [12, 16]. Harder but overlapping: the other fluids are bright
#: ([0.7, 1.0], as bright as urine or brighter) and blood bright more often (0.7); every tilt
#: probability, field-of-view cut, gamma, spread, texture and scale range is the training one.
STRESS_APPEARANCE = replace(
    TRAINING_APPEARANCE, urine_mean=((0.78, 0.86),), tissue_mean=((0.3, 0.38),), fat_mean=((0.55, 0.65),),
    in_plane_mm=((1.1, 1.4),), slice_mm=((3.5, 4.5),), tilt_deg=((6.0, 9.0),), bias_amplitude=((0.3, 0.4),),
    snr=((12.0, 16.0),), fluid_mean=((0.7, 1.0),), blood_bright_probability=0.7)

#: the settings whose stress bands are disjoint from the training bands
HELD_OUT = ("urine_mean", "tissue_mean", "fat_mean", "in_plane_mm", "slice_mm", "tilt_deg", "bias_amplitude", "snr")

_KIND_BANDS = {"fluid": "fluid_mean", "fat": "fat_mean", "tissue": "tissue_mean", "air": "air_mean",
               "bone": "bone_mean"}


# --------------------------------------------------------------------------- one draw

Waves = tuple[tuple[float, float, float, float], ...]


@dataclass(frozen=True)
class Appearance:
    """One draw: everything that makes the image but the voxel noise.

    label_mean, label_spread, label_texture: (len(LABELS),) relative mean, per-voxel standard
    deviation and signed texture amplitude of each label (index of `LABELS`).
    texture_waves, bias_waves: ((kx, ky, kz) rad/mm, phase rad) of the smooth fields' waves.
    geometry: the acquisition. snr: urine mean / noise sigma. log_gamma: g of x ** exp(g).
    scale, offset: output = scale * x ** exp(g) + offset.
    """

    label_mean: tuple[float, ...]
    label_spread: tuple[float, ...]
    label_texture: tuple[float, ...]
    texture_waves: Waves
    blood_bright: bool
    geometry: AcquisitionGeometry
    bias_amplitude: float
    bias_waves: Waves
    snr: float
    log_gamma: float
    scale: float
    offset: float

    def __post_init__(self) -> None:
        for name in ("label_mean", "label_spread", "label_texture"):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != len(LABELS) or not all(math.isfinite(v) for v in values):
                raise InputError(f"{name} must hold {len(LABELS)} finite values, one per label")
            object.__setattr__(self, name, values)
        for name in ("snr", "scale"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"{name} must be a positive number, got {getattr(self, name)!r}")
        if not (math.isfinite(self.bias_amplitude) and math.isfinite(self.log_gamma) and math.isfinite(self.offset)):
            raise InputError("bias_amplitude, log_gamma and offset must be finite")

    def to_json(self) -> dict[str, Any]:
        """JSON-ready record; `Appearance.from_json` reads it back exactly."""
        return {"labels": {name: {"mean": self.label_mean[k], "spread": self.label_spread[k],
                                  "texture": self.label_texture[k]} for k, name in enumerate(LABELS)},
                "texture_waves": [list(w) for w in self.texture_waves], "blood_bright": bool(self.blood_bright),
                "geometry": self.geometry.to_json(), "bias_amplitude": float(self.bias_amplitude),
                "bias_waves": [list(w) for w in self.bias_waves], "snr": float(self.snr),
                "log_gamma": float(self.log_gamma), "scale": float(self.scale), "offset": float(self.offset),
                "intensity_units": "relative before scale: label means in [0, 1]; output = scale * x ** exp(log_gamma) + offset"}

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> Appearance:
        try:
            per_label = [record["labels"][name] for name in LABELS]
            return cls(tuple(p["mean"] for p in per_label), tuple(p["spread"] for p in per_label),
                       tuple(p["texture"] for p in per_label), tuple(tuple(w) for w in record["texture_waves"]),
                       bool(record["blood_bright"]), AcquisitionGeometry.from_json(record["geometry"]),
                       float(record["bias_amplitude"]), tuple(tuple(w) for w in record["bias_waves"]),
                       float(record["snr"]), float(record["log_gamma"]), float(record["scale"]),
                       float(record["offset"]))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"not an appearance record: {err}") from None


def draw_appearance(rng: np.random.Generator, settings: AppearanceSettings = TRAINING_APPEARANCE) -> Appearance:
    """One random appearance from `settings` (the same rng state gives the same draw)."""
    s = settings
    blood_bright = bool(rng.random() < s.blood_bright_probability)
    free = s.free_contrast_probability > 0 and bool(rng.random() < s.free_contrast_probability)
    means = []
    for name in LABELS:
        if free and KIND_OF[name] != "air":
            bands = ((0.0, 1.0),)
        elif name == "urine":
            bands = s.urine_mean
        elif KIND_OF[name] == "blood":
            bands = s.blood_bright_mean if blood_bright else s.blood_dark_mean
        else:
            bands = getattr(s, _KIND_BANDS[KIND_OF[name]])
        means.append(draw_in_bands(rng, bands))
    spreads = [draw_in_bands(rng, s.spread) for _ in LABELS]
    texture, texture_waves = [0.0] * len(LABELS), ()
    if rng.random() < s.texture_probability:
        texture = [draw_in_bands(rng, s.texture_amplitude) * rng.choice((-1.0, 1.0)) for _ in LABELS]
        texture_waves = random_waves(rng, TEXTURE_WAVES, [draw_in_bands(rng, s.texture_wavelength_mm)
                                                          for _ in range(TEXTURE_WAVES)])
    bias_amplitude = draw_in_bands(rng, s.bias_amplitude)
    bias_waves = random_waves(rng, BIAS_WAVES, [draw_in_bands(rng, s.bias_wavelength_mm) for _ in range(BIAS_WAVES)])
    return Appearance(tuple(means), tuple(spreads), tuple(texture), texture_waves, blood_bright,
                      _draw_geometry(rng, s), bias_amplitude, bias_waves, draw_in_bands(rng, s.snr),
                      _draw_log_gamma(rng, s), draw_in_bands(rng, s.scale), draw_in_bands(rng, s.offset))


def _draw_geometry(rng: np.random.Generator, s: AppearanceSettings) -> AcquisitionGeometry:
    orientation = ORIENTATIONS[int(rng.choice(3, p=np.asarray(s.orientation_probabilities)))]
    in_plane, thickness = draw_in_bands(rng, s.in_plane_mm), draw_in_bands(rng, s.slice_mm)
    fwhm = in_plane * draw_in_bands(rng, s.fwhm_factor)
    slab_sigma = thickness * draw_in_bands(rng, s.slab_sigma_factor)
    tilt = draw_in_bands(rng, s.tilt_deg) if rng.random() < s.tilt_probability else 0.0
    tilt_axis = float(rng.uniform(0.0, 360.0))
    shift = tuple(float(v) for v in rng.uniform(-0.5, 0.5, 3))
    n_cuts = int(rng.choice(3, p=np.asarray(s.fov_cut_probabilities)))
    axes = rng.permutation(3)[:n_cuts]
    cuts = tuple((int(a), int(rng.integers(2)), draw_in_bands(rng, s.fov_cut_fraction)) for a in axes)
    return AcquisitionGeometry(orientation, in_plane, thickness, fwhm, slab_sigma, tilt, tilt_axis, shift, cuts)


def _draw_log_gamma(rng: np.random.Generator, s: AppearanceSettings) -> float:
    """N(0, log_gamma_sd) restricted to the bands (rejection; uniform over them if that keeps failing)."""
    for _ in range(100):
        g = float(rng.normal(0.0, s.log_gamma_sd))
        if in_bands(g, s.log_gamma):
            return g
    return draw_in_bands(rng, s.log_gamma)


# --------------------------------------------------------------------------- the image

def acquire(labels: np.ndarray, urine_fraction: np.ndarray | None, affine: np.ndarray, appearance: Appearance,
            rng: np.random.Generator, region_mm: tuple[np.ndarray, np.ndarray] | None = None) -> Volume:
    """The image of the label volume as acquired with `appearance`.

    labels: (X, Y, Z) integer indices of `LABELS`; urine_fraction: (X, Y, Z) float in [0, 1], the
    partial-volume fraction of URINE (labels == URINE where it is >= 0.5; None: the labels'
    own 0/1); affine: (4, 4) label voxel index -> world RAS mm; region_mm: (lo, hi) world box
    (mm) the acquisition covers, cut to the label volume (default: all of it), before the field
    of view's cut edges. rng: the voxel noise (within-label spread, then Rician noise).
    Returns a Volume (float32, scanner units) on the acquisition grid, its axes in the order
    closest to RAS (as `read_volume` returns any file; `write_acquisition` writes other orders);
    its affine may be tilted and anisotropic. InputError for inconsistent inputs.
    """
    labels, fraction, affine = _checked_inputs(labels, urine_fraction, affine)
    lo, hi = _region(labels.shape, affine, region_mm)
    lo, hi = cut_region(lo, hi, appearance.geometry.fov_cuts)
    grid_affine, grid_shape = acquisition_grid(appearance.geometry, lo, hi)
    plan = plan_sampling(affine, labels.shape, appearance.geometry, grid_affine, grid_shape)
    box_affine = affine.copy()
    box_affine[:3, 3] = affine[:3, :3] @ [b.start for b in plan.box] + affine[:3, 3]
    clean = label_space_image(labels[plan.box], fraction[plan.box] if fraction is not None else None,
                              box_affine, appearance, rng)
    signal = sample_with_profile(plan, clean)
    del clean
    np.maximum(signal, 0.0, out=signal)
    if appearance.bias_amplitude > 0:
        field = plane_wave_field(grid_affine, grid_shape, appearance.bias_waves)
        np.clip(field, -BIAS_CLIP, BIAS_CLIP, out=field)
        field *= np.float32(appearance.bias_amplitude)
        signal *= np.exp(field, out=field)
    sigma = np.float32(appearance.label_mean[URINE] / appearance.snr)
    image = rng.standard_normal(grid_shape, dtype=np.float32)
    image *= sigma
    image += signal
    quadrature = rng.standard_normal(grid_shape, dtype=np.float32)
    quadrature *= sigma
    np.hypot(image, quadrature, out=image)
    if appearance.log_gamma != 0.0:
        np.power(image, np.float32(math.exp(appearance.log_gamma)), out=image)
    image *= np.float32(appearance.scale)
    image += np.float32(appearance.offset)
    return Volume(image, grid_affine, path=None)


def label_space_image(labels: np.ndarray, fraction: np.ndarray | None, affine: np.ndarray,
                      appearance: Appearance, rng: np.random.Generator) -> np.ndarray:
    """Relative intensities (X, Y, Z) float32 of a label volume before acquisition: per-label mean
    plus per-voxel spread, the urine's partial volume mixed with the tissue it borders, and the
    texture field (affine: (4, 4) of this volume, for the field's world positions)."""
    mean = np.asarray(appearance.label_mean, dtype=np.float32)
    spread = np.asarray(appearance.label_spread, dtype=np.float32)
    amplitude = np.asarray(appearance.label_texture, dtype=np.float32)
    image = mean[labels]
    noise = None
    if spread.any():
        noise = rng.standard_normal(labels.shape, dtype=np.float32)
        image += spread[labels] * noise
    partial = np.empty(0, dtype=np.int64)
    if fraction is not None:
        partial = np.flatnonzero((fraction > 0) & (fraction < 1))
    if partial.size:
        f = fraction.ravel()[partial]
        other = _bordering_tissue(labels, fraction, partial)
        mixed = f * mean[URINE] + (1 - f) * mean[other]
        if noise is not None:
            mixed += (f * spread[URINE] + (1 - f) * spread[other]) * noise.ravel()[partial]
        np.put(image, partial, mixed)
    if appearance.texture_waves and amplitude.any():
        texture = plane_wave_field(affine, labels.shape, appearance.texture_waves)
        gain = amplitude[labels]
        if partial.size:
            np.put(gain, partial, f * amplitude[URINE] + (1 - f) * amplitude[other])
        gain *= texture
        gain += np.float32(1.0)
        image *= gain
    return image


def _neighbour_shells() -> list[np.ndarray]:
    """Offsets within _NEIGHBOUR_RADIUS voxels (the centre excluded), grouped by distance, nearest first."""
    r = _NEIGHBOUR_RADIUS
    offsets = np.array([(i, j, k) for i in range(-r, r + 1) for j in range(-r, r + 1) for k in range(-r, r + 1)
                        if (i, j, k) != (0, 0, 0)])
    squared = (offsets ** 2).sum(axis=1)
    return [offsets[squared == d] for d in np.unique(squared)]


_SHELLS = _neighbour_shells()


def _bordering_tissue(labels: np.ndarray, fraction: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """(n,) the label each partial-volume voxel (flat indices) mixes with: its own label if it is
    not URINE, else the nearest non-urine voxel's (the least urine one among equally near ones);
    URINE itself where none lies within _NEIGHBOUR_RADIUS voxels."""
    shape = np.asarray(labels.shape)
    ijk = np.stack(np.unravel_index(flat, labels.shape), axis=1)
    other = labels[tuple(ijk.T)].copy()
    need = np.flatnonzero(other == URINE)
    for shell in _SHELLS:
        if need.size == 0:
            break
        q = np.clip(ijk[need][:, None, :] + shell[None], 0, shape - 1)          # (n, S, 3)
        found = labels[q[..., 0], q[..., 1], q[..., 2]]
        score = np.where(found != URINE, fraction[q[..., 0], q[..., 1], q[..., 2]], np.inf)
        best = np.argmin(score, axis=1)
        ok = np.isfinite(score[np.arange(len(need)), best])
        other[need[ok]] = found[np.arange(len(need)), best][ok]
        need = need[~ok]
    return other


def _checked_inputs(labels: Any, urine_fraction: Any, affine: Any
                    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    labels = np.asarray(labels)
    if labels.ndim != 3 or labels.dtype.kind not in "iu" or min(labels.shape) < 1:
        raise InputError(f"labels must be a 3-D integer array, got {labels.dtype} of shape {labels.shape}")
    if labels.dtype != np.uint8:
        if labels.min() < 0 or labels.max() >= len(LABELS):
            raise InputError(f"labels must be indices 0-{len(LABELS) - 1} of kidmesh.synth.labels.LABELS")
        labels = labels.astype(np.uint8)
    elif labels.max() >= len(LABELS):
        raise InputError(f"labels must be indices 0-{len(LABELS) - 1} of kidmesh.synth.labels.LABELS")
    fraction = None
    if urine_fraction is not None:
        fraction = np.asarray(urine_fraction, dtype=np.float32)
        if fraction.shape != labels.shape:
            raise InputError(f"urine_fraction has shape {fraction.shape}, the labels {labels.shape}")
        if not (float(fraction.min()) >= 0.0 and float(fraction.max()) <= 1.0):
            raise InputError("urine_fraction must lie in [0, 1] (and be finite)")
    affine = np.asarray(affine, dtype=np.float64)
    if affine.shape != (4, 4) or not np.isfinite(affine).all() or abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise InputError("the label volume's affine must be a finite, invertible (4, 4) matrix")
    return labels, fraction, affine


def _region(shape: tuple[int, ...], affine: np.ndarray, region_mm: Any) -> tuple[np.ndarray, np.ndarray]:
    """The world box to acquire: `region_mm` cut to the label volume's voxel centres (default: those)."""
    corners = np.array([[(0, n - 1)[b >> d & 1] for d, n in enumerate(shape)] for b in range(8)], dtype=np.float64)
    world = corners @ affine[:3, :3].T + affine[:3, 3]
    lo, hi = world.min(axis=0), world.max(axis=0)
    if region_mm is None:
        return lo, hi
    try:
        r_lo, r_hi = (np.asarray(v, dtype=np.float64).reshape(3) for v in region_mm)
    except (TypeError, ValueError):
        raise InputError(f"region_mm must be (lo, hi), two world points (mm), got {region_mm!r}") from None
    if not (np.isfinite(r_lo).all() and np.isfinite(r_hi).all() and (r_hi > r_lo).all()):
        raise InputError(f"region_mm must be finite with hi > lo along every axis, got {region_mm!r}")
    lo, hi = np.maximum(lo, r_lo), np.minimum(hi, r_hi)
    if (hi <= lo).any():
        raise InputError("region_mm does not overlap the label volume")
    return lo, hi
