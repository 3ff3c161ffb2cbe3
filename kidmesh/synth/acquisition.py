"""The scanner's geometry for `kidmesh.synth.appearance`: the acquisition grid, the slice profile
and the sampling of a label-space image onto the grid, smooth random fields, and writing an
acquisition in any voxel orientation.

Acquisition grid. Slices are stacked along one world axis (`ORIENTATIONS`: sagittal slices along
R, coronal along A, axial along S), with square in-plane pixels of `in_plane_mm` and contiguous
slices `slice_mm` apart (spacing = thickness, no gap); the whole grid may be tilted by up to
`MAX_TILT_DEG` about an axis lying in the slice plane. The grid's array axes are kept in the order
closest to +R, +A, +S, as `kidmesh.volume_io.read_volume` returns every file, so its affine
(4, 4) = [rotation @ diag(spacing) | origin] is near-diagonal (exactly diagonal without tilt).
Other voxel orders (any axis codes) are made only by `write_acquisition`, in the file.

Partial-volume blur. Before the label-space image is point-sampled (trilinear) at the acquisition
voxel centres, it is convolved along each of its own axes with the profile of the acquisition
axis closest to that axis: in-plane a Gaussian of FWHM `fwhm_mm`, through-plane a box of the
slice thickness convolved with a Gaussian of `slab_sigma_mm` (the slab profile); each kernel is
integrated over the label voxel. Without tilt the blur and the sampling are one exact separable
linear map per axis (small dense matrices). With a tilt the kernels stay on the label axes, so
the slab profile is tilted by the tilt angle against the slices it averages.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from nibabel import orientations as nio
from scipy import ndimage
from scipy.special import ndtr

from foundation.errors import InputError
from kidmesh.volume_io import Volume, write_volume

#: slice orientation -> the world axis the slices are stacked along (0 = R, 1 = A, 2 = S)
ORIENTATIONS = ("sagittal", "coronal", "axial")
#: largest tilt of the slices (degrees); below 45 the grid's axes keep their closest world axis
MAX_TILT_DEG = 30.0
#: largest fraction of the region's extent that one cut edge of the field of view removes
MAX_FOV_CUT = 0.3
#: every voxel order a file can have (nibabel's codes: the direction each voxel axis increases to)
AXIS_CODES = tuple("".join(p[i][s] for i, s in zip(order, signs))
                   for p in [(("L", "R"), ("P", "A"), ("I", "S"))]
                   for order in itertools.permutations(range(3))
                   for signs in itertools.product((1, 0), repeat=3))


@dataclass(frozen=True)
class AcquisitionGeometry:
    """How one image is acquired (all mm or degrees).

    orientation:   "sagittal", "coronal" or "axial" (`ORIENTATIONS`).
    in_plane_mm:   pixel size in the slice plane; slice_mm: slice thickness = slice spacing.
    fwhm_mm:       FWHM of the in-plane Gaussian point-spread function.
    slab_sigma_mm: sigma of the Gaussian that softens the box slab profile.
    tilt_deg:      tilt of the slices, about an in-plane axis at `tilt_axis_deg` from the first
                   in-plane world axis (0 to MAX_TILT_DEG).
    grid_shift:    (3,) offset of the voxel lattice, fractions of a voxel in [-0.5, 0.5].
    fov_cuts:      ((world axis 0-2, side 0 = low / 1 = high, fraction 0-MAX_FOV_CUT), ...): edges
                   of the region missing from the field of view, one cut per (axis, side) at most.
    """

    orientation: str
    in_plane_mm: float
    slice_mm: float
    fwhm_mm: float
    slab_sigma_mm: float
    tilt_deg: float = 0.0
    tilt_axis_deg: float = 0.0
    grid_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fov_cuts: tuple[tuple[int, int, float], ...] = ()

    def __post_init__(self) -> None:
        if self.orientation not in ORIENTATIONS:
            raise InputError(f"orientation must be one of {ORIENTATIONS}, got {self.orientation!r}")
        for name in ("in_plane_mm", "slice_mm", "fwhm_mm"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"{name} must be a positive number of mm, got {getattr(self, name)!r}")
        if not (math.isfinite(self.slab_sigma_mm) and self.slab_sigma_mm >= 0):
            raise InputError(f"slab_sigma_mm must be >= 0, got {self.slab_sigma_mm!r}")
        if not (0.0 <= self.tilt_deg <= MAX_TILT_DEG and math.isfinite(self.tilt_axis_deg)):
            raise InputError(f"tilt_deg must lie in [0, {MAX_TILT_DEG}], got {self.tilt_deg!r}")
        shift = tuple(float(s) for s in self.grid_shift)
        if len(shift) != 3 or not all(-0.5 <= s <= 0.5 for s in shift):
            raise InputError(f"grid_shift must be 3 fractions of a voxel in [-0.5, 0.5], got {self.grid_shift!r}")
        cuts = tuple((int(a), int(s), float(f)) for a, s, f in self.fov_cuts)
        if any(a not in (0, 1, 2) or s not in (0, 1) or not 0.0 <= f <= MAX_FOV_CUT for a, s, f in cuts) \
                or len({(a, s) for a, s, _ in cuts}) != len(cuts):
            raise InputError(f"fov_cuts must be distinct (axis 0-2, side 0-1, fraction 0-{MAX_FOV_CUT}), "
                             f"got {self.fov_cuts!r}")
        object.__setattr__(self, "grid_shift", shift)
        object.__setattr__(self, "fov_cuts", cuts)

    @property
    def slice_axis(self) -> int:
        return ORIENTATIONS.index(self.orientation)

    def spacing_mm(self) -> np.ndarray:
        """(3,) voxel size along the grid's axes (in-plane, in-plane, slice, in world-axis order)."""
        spacing = np.full(3, float(self.in_plane_mm))
        spacing[self.slice_axis] = self.slice_mm
        return spacing

    def rotation(self) -> np.ndarray:
        """(3, 3) rotation whose columns are the grid's axes in world RAS (identity without tilt)."""
        p, q = (a for a in range(3) if a != self.slice_axis)
        phi, theta = np.deg2rad(self.tilt_axis_deg), np.deg2rad(self.tilt_deg)
        u = np.zeros(3)
        u[p], u[q] = np.cos(phi), np.sin(phi)
        cross = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
        return np.eye(3) + np.sin(theta) * cross + (1.0 - np.cos(theta)) * cross @ cross

    def to_json(self) -> dict[str, Any]:
        return {"orientation": self.orientation, "in_plane_mm": float(self.in_plane_mm),
                "slice_mm": float(self.slice_mm), "fwhm_mm": float(self.fwhm_mm),
                "slab_sigma_mm": float(self.slab_sigma_mm), "tilt_deg": float(self.tilt_deg),
                "tilt_axis_deg": float(self.tilt_axis_deg), "grid_shift": list(self.grid_shift),
                "fov_cuts": [list(c) for c in self.fov_cuts]}

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> AcquisitionGeometry:
        try:
            return cls(**{**record, "grid_shift": tuple(record["grid_shift"]),
                          "fov_cuts": tuple(tuple(c) for c in record["fov_cuts"])})
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"not an acquisition geometry record: {err}") from None


def cut_region(lo: np.ndarray, hi: np.ndarray, cuts: tuple[tuple[int, int, float], ...]
               ) -> tuple[np.ndarray, np.ndarray]:
    """The world box (lo, hi) (each (3,), mm) without its cut edges: a cut (axis, side, f) removes
    f times the box's extent along `axis` at its low (side 0) or high (side 1) end."""
    lo, hi = np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)
    extent = hi - lo
    for axis, side, fraction in cuts:
        if side == 0:
            lo[axis] += fraction * extent[axis]
        else:
            hi[axis] -= fraction * extent[axis]
    return lo, hi


def acquisition_grid(geometry: AcquisitionGeometry, lo: np.ndarray, hi: np.ndarray
                     ) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The grid (affine (4, 4) index -> world RAS mm, shape) whose voxels cover the world box
    [lo, hi] (each (3,), mm): centred on the box, tilted by the geometry's rotation, its lattice
    offset by `grid_shift` voxels."""
    rotation, spacing = geometry.rotation(), geometry.spacing_mm()
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    extent = np.abs(rotation).T @ (hi - lo)          # the box's extent along each grid axis
    shift = np.asarray(geometry.grid_shift)
    shape = np.maximum(2, np.ceil(extent / spacing + 2.0 * np.abs(shift) - 1e-9)).astype(int)
    affine = np.eye(4)
    affine[:3, :3] = rotation * spacing
    affine[:3, 3] = 0.5 * (lo + hi) - affine[:3, :3] @ ((shape - 1) / 2.0 - shift)
    return affine, tuple(int(n) for n in shape)


# --------------------------------------------------------------------------- blur and sampling

def profile_weights(box_voxels: float, sigma_voxels: float) -> np.ndarray:
    """(2r + 1,) float64 weights summing to 1: a box of `box_voxels` width convolved with a
    Gaussian of `sigma_voxels` (a pure Gaussian for box 0), integrated over each voxel."""
    sigma = max(float(sigma_voxels), 1e-3)
    half = 0.5 * float(box_voxels)
    radius = int(math.ceil(half + 4.0 * sigma + 0.5))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    if half < 1e-6:
        w = ndtr((x + 0.5) / sigma) - ndtr((x - 0.5) / sigma)
    else:
        def antiderivative(u: np.ndarray) -> np.ndarray:     # of Phi(u / sigma) du
            return u * ndtr(u / sigma) + sigma * np.exp(-0.5 * (u / sigma) ** 2) / math.sqrt(2.0 * math.pi)
        w = (antiderivative(x + 0.5 + half) - antiderivative(x - 0.5 + half)
             - antiderivative(x + 0.5 - half) + antiderivative(x - 0.5 - half))
    w = np.clip(w, 0.0, None)
    keep = np.flatnonzero(w > 1e-6 * w.max())
    r = int(max(abs(keep[0] - radius), abs(keep[-1] - radius)))
    w = w[radius - r:radius + r + 1]
    return w / w.sum()


@dataclass(frozen=True)
class SamplingPlan:
    """Where and how a label-space image is sampled onto an acquisition grid.

    box:        index slices of the label-space image the grid reaches (plus the kernels' reach).
    kernels:    per label axis, the (2r + 1,) blur weights along it.
    to_box:     (4, 4) acquisition index -> index in the box.
    shape:      the acquisition grid's shape.
    separable:  True when each grid axis runs along one label axis (the exact separable path).
    """

    box: tuple[slice, slice, slice]
    kernels: tuple[np.ndarray, np.ndarray, np.ndarray]
    to_box: np.ndarray
    shape: tuple[int, int, int]
    separable: bool


def plan_sampling(image_affine: np.ndarray, image_shape: tuple[int, int, int], geometry: AcquisitionGeometry,
                  grid_affine: np.ndarray, grid_shape: tuple[int, int, int]) -> SamplingPlan:
    """The `SamplingPlan` of a label-space image (its affine (4, 4) and shape) onto a grid."""
    to_image = np.linalg.inv(image_affine) @ grid_affine
    image_dirs = image_affine[:3, :3] / np.linalg.norm(image_affine[:3, :3], axis=0)
    grid_dirs = grid_affine[:3, :3] / np.linalg.norm(grid_affine[:3, :3], axis=0)
    nearest = np.argmax(np.abs(image_dirs.T @ grid_dirs), axis=1)     # label axis -> grid axis
    label_mm = np.linalg.norm(image_affine[:3, :3], axis=0)
    kernels = []
    for b in range(3):
        if nearest[b] == geometry.slice_axis:
            kernels.append(profile_weights(geometry.slice_mm / label_mm[b], geometry.slab_sigma_mm / label_mm[b]))
        else:
            kernels.append(profile_weights(0.0, geometry.fwhm_mm / (2.0 * math.sqrt(2.0 * math.log(2.0)))
                                           / label_mm[b]))
    corners = np.array(list(itertools.product(*[(0, n - 1) for n in grid_shape])), dtype=np.float64)
    reach = corners @ to_image[:3, :3].T + to_image[:3, 3]
    margin = np.array([len(k) // 2 + 2 for k in kernels])
    lo = np.clip(np.floor(reach.min(axis=0)) - margin, 0, np.asarray(image_shape) - 1).astype(int)
    hi = np.clip(np.ceil(reach.max(axis=0)) + margin + 1, lo + 1, np.asarray(image_shape)).astype(int)
    shift = np.eye(4)
    shift[:3, 3] = -lo
    matrix = to_image[:3, :3]
    separable = bool(np.allclose(matrix, np.diag(np.diag(matrix)), atol=1e-9 * np.abs(matrix).max()))
    return SamplingPlan(tuple(slice(int(a), int(b)) for a, b in zip(lo, hi)), tuple(kernels),
                        shift @ to_image, tuple(int(n) for n in grid_shape), separable)


def _axis_operator(kernel: np.ndarray, n_in: int, positions: np.ndarray | None) -> np.ndarray:
    """(n_out, n_in) float32: the kernel (edge values repeated beyond the ends), then linear
    interpolation at `positions` (fractional input indices; None: at the input voxels)."""
    r = len(kernel) // 2
    if positions is None:
        nodes, node_w = np.arange(n_in)[:, None], np.ones((n_in, 1))
    else:
        p = np.clip(positions, 0.0, n_in - 1.0)
        i0 = np.minimum(np.floor(p).astype(int), max(n_in - 2, 0))
        t = p - i0
        nodes = np.stack([i0, np.minimum(i0 + 1, n_in - 1)], axis=1)
        node_w = np.stack([1.0 - t, t], axis=1)
    taps = np.clip(nodes[:, :, None] + np.arange(-r, r + 1)[None, None, :], 0, n_in - 1)
    weights = node_w[:, :, None] * kernel[None, None, :]
    operator = np.zeros((len(nodes), n_in))
    rows = np.broadcast_to(np.arange(len(nodes))[:, None, None], taps.shape)
    np.add.at(operator, (rows.ravel(), taps.ravel()), weights.ravel())
    return operator.astype(np.float32)


def _apply_along(operator: np.ndarray, data: np.ndarray, axis: int) -> np.ndarray:
    """`operator` (m, n) applied along `axis` (of length n) of the 3-D float32 `data`."""
    if axis == 2:
        return data @ operator.T
    if axis == 1:
        return np.matmul(operator, data)
    n0, n1, n2 = data.shape
    return (operator @ data.reshape(n0, n1 * n2)).reshape(len(operator), n1, n2)


def sample_with_profile(plan: SamplingPlan, image: np.ndarray) -> np.ndarray:
    """The label-space `image` (the plan's box, float32) blurred by the slice profile and sampled
    at the acquisition voxel centres -> (plan.shape) float32."""
    data = np.ascontiguousarray(image, dtype=np.float32)
    m = plan.to_box
    if plan.separable:
        # Shrink the axes that lose most first: every later product is then smaller.
        ratios = [plan.shape[b] / data.shape[b] for b in range(3)]
        for b in np.argsort(ratios):
            positions = m[b, b] * np.arange(plan.shape[b]) + m[b, 3]
            data = _apply_along(_axis_operator(plan.kernels[b], data.shape[b], positions), data, int(b))
        return np.ascontiguousarray(data, dtype=np.float32)
    for b in range(3):
        if len(plan.kernels[b]) > 1:
            data = _apply_along(_axis_operator(plan.kernels[b], data.shape[b], None), data, b)
    return ndimage.affine_transform(data, m[:3, :3], offset=m[:3, 3], output_shape=plan.shape, order=1,
                                    mode="nearest", output=np.float32)


# --------------------------------------------------------------------------- smooth fields

def random_waves(rng: np.random.Generator, n_waves: int, wavelength_mm: float | np.ndarray
                 ) -> tuple[tuple[float, float, float, float], ...]:
    """`n_waves` plane waves ((kx, ky, kz) rad/mm, phase rad) with random directions and the given
    wavelengths (mm, one or one per wave)."""
    lengths = np.broadcast_to(np.asarray(wavelength_mm, dtype=np.float64), (n_waves,))
    waves = []
    for length in lengths:
        direction = rng.normal(size=3)
        k = direction * (2.0 * math.pi / (float(np.linalg.norm(direction)) * float(length)))
        waves.append((float(k[0]), float(k[1]), float(k[2]), float(rng.uniform(0.0, 2.0 * math.pi))))
    return tuple(waves)


def plane_wave_field(affine: np.ndarray, shape: tuple[int, int, int],
                     waves: tuple[tuple[float, float, float, float], ...]) -> np.ndarray:
    """Sum of cos(k . x + phase) over `waves` at the voxel centres x (world mm) of the grid
    (affine (4, 4), shape), scaled to unit RMS -> (shape) float32. Separable in the voxel
    indices for any affine: cos(a_i + b_j + c_k) from 2-D and 1-D tables."""
    out = np.zeros(shape, dtype=np.float32)
    if not waves:
        return out
    scratch = np.empty(shape, dtype=np.float32)
    steps = [np.arange(n, dtype=np.float64) for n in shape]
    for kx, ky, kz, phase in waves:
        k = np.array([kx, ky, kz])
        per_voxel = k @ affine[:3, :3]
        plane = phase + k @ affine[:3, 3] + per_voxel[0] * steps[0][:, None] + per_voxel[1] * steps[1][None, :]
        line = per_voxel[2] * steps[2]
        np.multiply(np.cos(plane).astype(np.float32)[:, :, None], np.cos(line).astype(np.float32), out=scratch)
        out += scratch
        np.multiply(np.sin(plane).astype(np.float32)[:, :, None], np.sin(line).astype(np.float32), out=scratch)
        out -= scratch
    out *= np.float32(math.sqrt(2.0 / len(waves)))
    return out


# --------------------------------------------------------------------------- files

def check_axis_codes(axis_codes: str) -> str:
    """`axis_codes` upper-cased if it is a voxel order of `AXIS_CODES` (e.g. "LPS", "PIL"), else InputError."""
    codes = str(axis_codes).upper()
    if codes not in AXIS_CODES:
        raise InputError(f"axis codes must name each of L/R, P/A, I/S once (e.g. RAS, LPS, PIL), got {axis_codes!r}")
    return codes


def write_acquisition(volume: Volume, path: str | Path, axis_codes: str) -> None:
    """Write `volume` as NIfTI (atomically) with its voxel axes permuted and flipped to `axis_codes`
    (nibabel's convention: "LPS" = the first voxel axis increases towards L, the second towards
    P, the third towards S). Every voxel keeps its world position: `read_volume` of the file gives
    back `volume` (its RAS-ordered array and affine)."""
    codes = check_axis_codes(axis_codes)
    data = np.asarray(volume.data)
    transform = nio.ornt_transform(nio.io_orientation(volume.affine), nio.axcodes2ornt(codes))
    reordered = np.ascontiguousarray(nio.apply_orientation(data, transform))
    affine = volume.affine @ nio.inv_ornt_aff(transform, data.shape)
    write_volume(Volume(reordered, affine), path)
