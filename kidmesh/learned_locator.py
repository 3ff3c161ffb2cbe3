"""The learned kidney locator: a small U-Net on the whole image at 4 mm proposes the kidneys and
their collecting systems, with scores.

    location = locate_with_network(volume)      # a `LearnedLocation`; its `distinct` candidates best first

Input: the image resampled onto an isotropic RAS grid of `LOCATOR_SPACING_MM` covering its whole
field of view (anti-aliased), clipped at its 0.5/99.5 percentiles and z-scored, padded to sides
divisible by 16 with the clip minimum. Output: two probability maps on that grid, channel 0
"kidney" (parenchyma, sinus and collecting system of either kidney) and channel 1 "collecting
system" (urine of either kidney). Trained on domain-randomised images of synthetic abdomens
(`kidmesh.train_locator`).

Candidates: every connected region of kidney probability > 0.5 of at least `MIN_KIDNEY_ML`, and
every region of collecting-system probability > 0.5 of at least `MIN_SYSTEM_ML` outside them (a
giant hydronephrosis may leave little parenchyma). Each is scored by the collecting-system volume
it holds (mL, the probability summed), so that the dilated system comes first, and placed at the
probability-weighted centroid of its system (of the kidney where the system is too small to
place it). `confidence` is the mean kidney probability over the best candidate's region: below
`LOW_CONFIDENCE` the caller should warn that the image may hold no kidney it can recognise.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy import ndimage

from foundation.errors import ComputationError, InputError
from kidmesh import SHIPPED_LOCATOR
from kidmesh.checkpoint import verify_checksum
from kidmesh.model.unet import UNet
from kidmesh.intensity import zscore
from kidmesh.resample import resample_to_grid
from kidmesh.volume_io import Volume

LOCATOR_SPACING_MM = 4.0
LOCATOR_CHANNELS = (8, 16, 32, 48, 64)
LOCATOR_FORMAT = "kidmesh-locator-v1"
MAX_LOCATOR_SIDE = 160          # voxels per side at 4 mm: 640 mm, more than any abdomen
MIN_KIDNEY_ML = 5.0
MIN_SYSTEM_ML = 0.5
LOW_CONFIDENCE = 0.6
#: Candidates whose centres lie closer than this (mm) are one structure.
DISTINCT_MM = 30.0


@dataclass
class LocatorCandidate:
    """One proposed kidney: where to centre the crop, and why it was ranked where it is."""

    center_mm: np.ndarray            # (3,) world RAS mm
    score: float                     # collecting-system volume it holds (mL): the ranking key
    system_mL: float
    kidney_mL: float
    confidence: float                # mean kidney (or system) probability over the region

    def to_json(self) -> dict[str, Any]:
        return {"center_mm": [float(v) for v in self.center_mm], "score": self.score,
                "system_mL": self.system_mL, "kidney_mL": self.kidney_mL, "confidence": self.confidence}


@dataclass
class LearnedLocation:
    """The locator's answer: `center_mm` of the best candidate, the distinct candidates best first."""

    center_mm: np.ndarray
    best: LocatorCandidate
    distinct: tuple[LocatorCandidate, ...] = ()
    weights: dict[str, Any] = field(default_factory=dict)

    @property
    def runner_up(self) -> LocatorCandidate | None:
        return self.distinct[1] if len(self.distinct) > 1 else None

    @property
    def ambiguous(self) -> bool:
        """A second kidney holds at least 80 % of the best one's system volume (bilateral dilation)."""
        return self.runner_up is not None and self.runner_up.score >= 0.8 * self.best.score

    @property
    def low_confidence(self) -> bool:
        return self.best.confidence < LOW_CONFIDENCE

    def to_json(self) -> dict[str, Any]:
        return {"method": "learned", "center_mm": [float(v) for v in self.center_mm],
                "best": self.best.to_json(), "candidates": [c.to_json() for c in self.distinct],
                "ambiguous": self.ambiguous, "low_confidence": self.low_confidence, "weights": self.weights}


# ------------------------------------------------------------------------------ input grid

def locator_grid(volume: Volume) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The 4 mm RAS grid over the image's whole field of view, sides padded up to multiples of
    16 around it -> (index_to_world (4, 4), shape). InputError if the image is larger than
    MAX_LOCATOR_SIDE voxels of 4 mm along an axis."""
    lo, hi = volume.bounds_mm()
    extent = hi - lo + volume.spacing_mm.max()
    n = np.ceil(extent / LOCATOR_SPACING_MM).astype(int) + 1
    padded = 16 * np.ceil(n / 16).astype(int)
    if (padded > MAX_LOCATOR_SIDE).any():
        raise InputError(f"the image spans {np.round(extent).astype(int).tolist()} mm, more than the locator's "
                         f"{MAX_LOCATOR_SIDE * LOCATOR_SPACING_MM:.0f} mm; crop it or give the kidney's centre with "
                         "--center", volume.path)
    centre = 0.5 * (lo + hi)
    m = np.eye(4)
    m[:3, :3] *= LOCATOR_SPACING_MM
    m[:3, 3] = centre - 0.5 * (padded - 1) * LOCATOR_SPACING_MM
    return m, tuple(int(v) for v in padded)  # type: ignore[return-value]


def locator_input(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """The network input -> (array (X, Y, Z) float32 z-scored, index_to_world (4, 4)). Voxels
    outside the image hold the clip minimum (as a crop does)."""
    grid, shape = locator_grid(volume)
    sampled = resample_to_grid(volume, grid, shape, fill=np.nan)
    inside = np.isfinite(sampled)
    if inside.sum() < 64:
        raise ComputationError("the image is too small for the kidney locator; give the centre with --center",
                               volume.path)
    values, record = zscore(sampled[inside])
    out = np.full(shape, (record["clip_low"] - record["mean"]) / record["std"], dtype=np.float32)
    out[inside] = values
    return out, grid


def locator_targets(labels_on_grid: dict[str, np.ndarray]) -> np.ndarray:
    """(2, X, Y, Z) float32 training targets from boolean kidney and system masks on the grid."""
    return np.stack([labels_on_grid["kidney"], labels_on_grid["system"]]).astype(np.float32)


# ------------------------------------------------------------------------------ the network

def build_locator() -> UNet:
    """The locator network (untrained): a residual U-Net with two output channels."""
    return UNet(LOCATOR_CHANNELS, in_channels=1, out_channels=2)


def locator_record(model: UNet, step: int, metrics: dict[str, float]) -> dict[str, Any]:
    return {"format": LOCATOR_FORMAT, "spacing_mm": LOCATOR_SPACING_MM, "channels": list(LOCATOR_CHANNELS),
            "model": model.state_dict(), "step": int(step), "metrics": {k: float(v) for k, v in metrics.items()}}


_LOCATOR_CACHE: dict[str, tuple[UNet, dict[str, Any]]] = {}


def load_locator(path: str | Path | None = None) -> tuple[UNet, dict[str, Any]]:
    """(model in eval mode, record) of a locator weights file (weights_only) or the shipped one,
    checked against its `<name>.sha256` (required for the shipped file). InputError naming the
    file when it is missing, corrupt or not a locator."""
    path = Path(path) if path is not None else SHIPPED_LOCATOR
    key = str(path.resolve())
    if key in _LOCATOR_CACHE:
        return _LOCATOR_CACHE[key]
    if not path.is_file():
        raise InputError("no kidney locator weights (train one with `kidmesh train-locator`, or give the "
                         "kidney's centre with --center)", path)
    digest = verify_checksum(path, required=path == SHIPPED_LOCATOR)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt files
        raise InputError(f"not a readable locator weights file: {type(err).__name__}", path) from None
    if not isinstance(data, dict) or data.get("format") != LOCATOR_FORMAT:
        raise InputError("not a KidMesh locator weights file", path)
    if float(data.get("spacing_mm", -1)) != LOCATOR_SPACING_MM or tuple(data.get("channels", ())) != LOCATOR_CHANNELS:
        raise InputError("the locator weights describe another network", path)
    model = build_locator()
    try:
        model.load_state_dict(data["model"])
    except (KeyError, RuntimeError) as err:
        raise InputError(f"the locator weights do not fit: {str(err).splitlines()[0][:200]}", path) from None
    model.eval()
    record = {"weights": str(path), "sha256": digest, "step": int(data.get("step", 0)),
              "metrics": data.get("metrics", {})}
    _LOCATOR_CACHE[key] = (model, record)
    return model, record


def locator_probabilities(model: UNet, array: np.ndarray) -> np.ndarray:
    """(2, X, Y, Z) float32 kidney and collecting-system probabilities of a locator input."""
    with torch.no_grad():
        _, seg = model(torch.as_tensor(array)[None, None])
    return torch.sigmoid(seg[-1][0]).numpy()


# ------------------------------------------------------------------------------ candidates

def _weighted_centre(weights: np.ndarray, grid: np.ndarray) -> np.ndarray:
    ijk = np.argwhere(weights > 0)
    w = weights[tuple(ijk.T)]
    centre = (ijk * w[:, None]).sum(axis=0) / w.sum()
    return centre @ grid[:3, :3].T + grid[:3, 3]


def candidates_from_probabilities(prob: np.ndarray, grid: np.ndarray) -> list[LocatorCandidate]:
    """Candidates (see the module docstring) from (2, X, Y, Z) probabilities on `grid`, best first,
    each more than DISTINCT_MM from every better one."""
    voxel_mL = float(abs(np.linalg.det(grid[:3, :3]))) / 1000.0
    kidney, system = prob[0], prob[1]
    labels, n = ndimage.label(kidney > 0.5, structure=np.ones((3, 3, 3)))
    found: list[LocatorCandidate] = []
    covered = np.zeros(kidney.shape, dtype=bool)
    for k in range(1, n + 1):
        region = labels == k
        if region.sum() * voxel_mL < MIN_KIDNEY_ML:
            continue
        near = ndimage.binary_dilation(region, iterations=2)
        covered |= near
        sys_w = np.where(near, system, 0.0) * (system > 0.5)
        system_mL = float(sys_w.sum()) * voxel_mL
        place = sys_w if system_mL >= MIN_SYSTEM_ML else np.where(region, kidney, 0.0)
        found.append(LocatorCandidate(_weighted_centre(place, grid), system_mL, system_mL,
                                      float(region.sum()) * voxel_mL, float(kidney[region].mean())))
    lone, m = ndimage.label((system > 0.5) & ~covered, structure=np.ones((3, 3, 3)))
    for k in range(1, m + 1):
        region = lone == k
        system_mL = float(system[region].sum()) * voxel_mL
        if system_mL >= MIN_SYSTEM_ML:
            found.append(LocatorCandidate(_weighted_centre(np.where(region, system, 0.0), grid), system_mL,
                                          system_mL, 0.0, float(system[region].mean())))
    found.sort(key=lambda c: (c.score, c.kidney_mL), reverse=True)
    distinct: list[LocatorCandidate] = []
    for c in found:
        if all(np.linalg.norm(c.center_mm - d.center_mm) > DISTINCT_MM for d in distinct):
            distinct.append(c)
    return distinct


def locate_with_network(volume: Volume, weights: str | Path | None = None) -> LearnedLocation:
    """The learned locator's candidates for `volume`. ComputationError naming the image when it
    finds no kidney (not an abdominal image, or a kidney it does not recognise): give the centre."""
    model, record = load_locator(weights)
    array, grid = locator_input(volume)
    found = candidates_from_probabilities(locator_probabilities(model, array), grid)
    if not found:
        raise ComputationError("the kidney locator found no kidney in the image (no abdomen in view, or a "
                               "sequence it does not recognise); give the kidney's centre with --center X,Y,Z "
                               "(world RAS mm)", volume.path)
    return LearnedLocation(found[0].center_mm, found[0], tuple(found),
                           {k: record[k] for k in ("weights", "sha256", "step")})
