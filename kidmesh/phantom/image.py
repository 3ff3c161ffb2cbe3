"""T2-weighted MRU look of the synthetic phantom: tissues -> partial-volume image -> bias -> Rician noise.

Each tissue is a signed-distance field (mm, negative inside) sampled by trilinear interpolation
from a grid that may sit in another rigid frame (the collecting system lives on its fine
body-frame grid).  A voxel whose centre is farther than `band_factor` x half its diagonal from
every tissue boundary is one tissue (the field is 1-Lipschitz, so its whole box is); the other
voxels are split into s_x x s_y x s_z sub-samples (s_i = ceil(spacing_i / (min spacing /
supersample))), each sub-sample takes the highest-priority tissue it lies in, and the voxel
averages their intensities: partial volume, thick slices included.  Then a smooth
multiplicative bias field and Rician noise of standard deviation sigma = urine signal / SNR.
Intensities are relative to urine = 1 (multiplied by `scale` on output).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from kidmesh.phantom.shapes import Grid


@dataclass(frozen=True)
class ImageGeometry:
    """Voxel (i, j, k) centre at world RAS origin + (i, j, k) * spacing (mm), axes along RAS."""

    shape: tuple[int, int, int]
    spacing: np.ndarray
    origin: np.ndarray

    def affine(self) -> np.ndarray:
        a = np.diag(np.r_[self.spacing, 1.0])
        a[:3, 3] = self.origin
        return a

    def upper(self) -> np.ndarray:
        return self.origin + (np.asarray(self.shape) - 1) * self.spacing

    def box_of(self, lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice, slice] | None:
        """Voxel index slices whose centres lie in the world box [lo, hi]."""
        return Grid(self.origin, self.spacing, self.shape).index_box(lo, hi)

    def centres(self, box: tuple[slice, ...]) -> np.ndarray:
        """World centres (n, 3) of the voxels of an index box, C order."""
        axes = [self.origin[d] + np.arange(s.start, s.stop) * self.spacing[d] for d, s in enumerate(box)]
        g = np.meshgrid(*axes, indexing="ij")
        return np.stack([a.ravel() for a in g], axis=1)


@dataclass(frozen=True)
class Field:
    """An SDF on a grid in a frame placed in the world by world = rotation @ x + translation."""

    grid: Grid
    values: np.ndarray
    far: float
    rotation: np.ndarray
    translation: np.ndarray

    def world_bbox(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.grid.origin, self.grid.upper()
        corners = np.array([[(lo, hi)[b >> d & 1][d] for d in range(3)] for b in range(8)])
        w = corners @ self.rotation.T + self.translation
        return w.min(axis=0), w.max(axis=0)

    def sample(self, points: np.ndarray) -> np.ndarray:
        """SDF (n,) float32 at world points (n, 3); outside the grid: +far."""
        return self.sample_around(points, np.zeros((1, 3))).ravel()

    def sample_around(self, centres: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """SDF (n, S) float32 at centres (n, 3) + offsets (S, 3), world mm (trilinear).

        The map to grid coordinates is affine, so centres and offsets are carried separately.
        When every centre is a grid node (world-aligned grid refining the voxel lattice) the
        trilinear weights are the same for every centre: gather the K nodes around each centre
        once and apply the (K, S) weight matrix, instead of interpolating n * S points."""
        c = ((centres - self.translation) @ self.rotation - self.grid.origin) / self.grid.spacing
        o = (offsets @ self.rotation) / self.grid.spacing
        out = np.empty((len(centres), len(offsets)), dtype=np.float32)
        nodes = np.rint(c)
        fast = np.zeros(len(centres), dtype=bool)
        if np.allclose(self.rotation, np.eye(3)) and len(centres):
            fast = np.all(np.abs(c - nodes) < 1e-4, axis=1)
            lo_off = np.floor(o + 1e-9).astype(int)
            fast &= np.all(nodes + lo_off.min(axis=0) >= 0, axis=1)
            fast &= np.all(nodes + lo_off.max(axis=0) + 1 <= np.asarray(self.grid.shape) - 1, axis=1)
        if fast.any():
            out[fast] = self._gather(nodes[fast].astype(np.int64), o)
        slow = ~fast
        if slow.any():
            coords = c[slow].T[:, :, None] + o.T[:, None, :]
            out[slow] = ndimage.map_coordinates(self.values, coords.reshape(3, -1), order=1, mode="constant",
                                                cval=self.far, prefilter=False).reshape(int(slow.sum()), len(o))
        return out

    def _gather(self, nodes: np.ndarray, o: np.ndarray) -> np.ndarray:
        floor = np.floor(o + 1e-9)
        frac = o - floor
        corners = np.array([[(b >> d) & 1 for d in range(3)] for b in range(8)])        # (8, 3)
        node_off = (floor.astype(int)[:, None, :] + corners[None]).reshape(-1, 3)        # (S*8, 3)
        weight = np.prod(np.where(corners[None] == 1, frac[:, None, :], 1 - frac[:, None, :]), axis=2)
        unique, inverse = np.unique(node_off, axis=0, return_inverse=True)
        w = np.zeros((len(o), len(unique)))
        np.add.at(w, (np.repeat(np.arange(len(o)), 8), inverse.ravel()), weight.ravel())
        strides = np.array([self.grid.shape[1] * self.grid.shape[2], self.grid.shape[2], 1])
        base = nodes @ strides
        flat = self.values.reshape(-1)
        gathered = flat[base[:, None] + (unique @ strides)[None, :]]                      # (n, K)
        return (gathered @ w.T.astype(np.float32)).astype(np.float32, copy=False)

    def at_voxel_centres(self, geometry: "ImageGeometry", box: tuple[slice, ...]) -> np.ndarray:
        """SDF at the centres of the voxels of `box` (block shape): a strided view when the grid
        nodes include those centres (world-aligned grid refining the voxel lattice), else
        interpolated."""
        if np.array_equal(self.rotation, np.eye(3)) and not np.any(self.translation):
            q = geometry.spacing / self.grid.spacing
            start = (geometry.origin + np.array([b.start for b in box]) * geometry.spacing
                     - self.grid.origin) / self.grid.spacing
            qi, si = np.rint(q).astype(int), np.rint(start).astype(int)
            stop = si + (np.array([b.stop - b.start for b in box]) - 1) * qi
            if (np.allclose(q, qi, atol=1e-6) and np.allclose(start, si, atol=1e-4) and np.all(si >= 0)
                    and np.all(stop < self.grid.shape)):
                return self.values[si[0]:stop[0] + 1:qi[0], si[1]:stop[1] + 1:qi[1], si[2]:stop[2] + 1:qi[2]]
        return self.sample(geometry.centres(box)).reshape(tuple(b.stop - b.start for b in box))


@dataclass(frozen=True)
class Tissue:
    """Inside = field + offset < 0.  `texture`: relative amplitude of the smooth spatial texture."""

    name: str
    field: Field
    intensity: float
    texture: float = 0.0
    offset: float = 0.0


def smooth_random_field(geometry: ImageGeometry, rng: np.random.Generator, n_waves: int,
                        wavelength_mm: tuple[float, float]) -> np.ndarray:
    """Sum of `n_waves` plane cosine waves with random directions, phases and wavelengths in
    `wavelength_mm`, in world coordinates, scaled to unit RMS: (nx, ny, nz) float32."""
    axes = [geometry.origin[d] + np.arange(geometry.shape[d]) * geometry.spacing[d] for d in range(3)]
    out = np.zeros(geometry.shape, dtype=np.float32)
    for _ in range(n_waves):
        k = rng.normal(size=3)
        k *= 2 * np.pi / (np.linalg.norm(k) * rng.uniform(*wavelength_mm))
        phase = rng.uniform(0, 2 * np.pi)
        ex, ey, ez = (np.exp(1j * k[d] * axes[d]).astype(np.complex64) for d in range(3))
        plane = (ex[:, None] * ey[None, :]) * np.complex64(np.exp(1j * phase))
        out += (plane[:, :, None] * ez[None, None, :]).real
    return out * np.float32(np.sqrt(2.0 / n_waves))


def subsample_offsets(spacing: np.ndarray, supersample: int) -> np.ndarray:
    """Sub-sample offsets (S, 3) mm from the voxel centre, a regular lattice filling the voxel."""
    target = float(np.min(spacing)) / supersample
    per_axis = [max(int(np.ceil(s / target - 1e-9)), 1) for s in spacing]
    axes = [((np.arange(n) + 0.5) / n - 0.5) * s for n, s in zip(per_axis, spacing)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def partial_volume_labels(geometry: ImageGeometry, tissues: list[Tissue], supersample: int,
                          band_factor: float = 1.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tissue composition of every voxel.

    tissues: highest priority first (label t + 1; 0 is background).
    Returns (labels (nx, ny, nz) uint8 at the voxel centres, band (n_b,) flat indices of the
    mixed voxels, counts (n_b, T + 1) float32 fractions of each label over the sub-samples).
    """
    shape = geometry.shape
    half_diag = 0.5 * float(np.linalg.norm(geometry.spacing))
    band_mm = band_factor * half_diag
    n_t = len(tissues)
    labels = np.zeros(shape, dtype=np.uint8)
    inside_full = []
    band_masks = []
    band_any = np.zeros(shape, dtype=bool)
    for t in tissues:
        lo, hi = t.field.world_bbox()
        box = geometry.box_of(lo - half_diag, hi + half_diag)
        inside = np.zeros(shape, dtype=bool)
        near = np.zeros(shape, dtype=bool)
        if box is not None:
            d = t.field.at_voxel_centres(geometry, box) + t.offset
            inside[box] = d < 0
            near[box] = np.abs(d) < band_mm
        inside_full.append(inside)
        band_masks.append(near)
        band_any |= near
    for t in range(n_t - 1, -1, -1):            # lowest priority first, higher ones overwrite
        labels[inside_full[t]] = t + 1

    band = np.flatnonzero(band_any)
    offsets = subsample_offsets(geometry.spacing, supersample)
    n_s = len(offsets)
    if len(band) == 0:
        return labels, band, np.zeros((0, n_t + 1), dtype=np.float32)
    ijk = np.stack(np.unravel_index(band, shape), axis=1)
    centres = geometry.origin + ijk * geometry.spacing
    sub_label = np.zeros((len(band), n_s), dtype=np.uint8)
    decided = np.zeros((len(band), n_s), dtype=bool)
    for t, tissue in enumerate(tissues):
        inside_sub = np.repeat(inside_full[t].ravel()[band][:, None], n_s, axis=1)
        rows = np.flatnonzero(band_masks[t].ravel()[band])
        if len(rows):
            d = tissue.field.sample_around(centres[rows], offsets) + tissue.offset
            inside_sub[rows] = d < 0
        take = inside_sub & ~decided
        sub_label[take] = t + 1
        decided |= inside_sub
    flat = (np.arange(len(band))[:, None] * (n_t + 1) + sub_label).ravel()
    counts = np.bincount(flat, minlength=len(band) * (n_t + 1)).reshape(len(band), n_t + 1)
    return labels, band, (counts / np.float32(n_s)).astype(np.float32)


def synthesize(geometry: ImageGeometry, tissues: list[Tissue], background: float,
               background_texture: float, snr: float, rng: np.random.Generator, supersample: int,
               bias_amplitude: float, scale: float, band_factor: float = 1.2) -> dict[str, np.ndarray | float]:
    """The MRU volume.  Returns image (nx, ny, nz) float32 (urine = `scale` before bias and
    noise), urine_fraction (partial-volume fraction of tissue 0, float32), labels (uint8, at
    voxel centres), bias (float32), noise_sigma (in output units)."""
    labels, band, fractions = partial_volume_labels(geometry, tissues, supersample, band_factor)
    base = np.array([background] + [t.intensity for t in tissues], dtype=np.float32)
    amp = np.array([background_texture] + [t.texture for t in tissues], dtype=np.float32)
    texture = smooth_random_field(geometry, rng, 6, (12.0, 45.0))
    np.clip(texture, -2.0, 2.0, out=texture)
    clean = base[labels] * (1.0 + amp[labels] * texture)
    if len(band):
        tex_b = texture.ravel()[band]
        clean.ravel()[band] = fractions @ base + tex_b * (fractions @ (base * amp))
    urine = (labels == 1).astype(np.float32)
    if len(band):
        urine.ravel()[band] = fractions[:, 1]
    bias = np.exp(np.float32(bias_amplitude) * np.clip(smooth_random_field(geometry, rng, 3, (150.0, 400.0)), -1.5, 1.5))
    sigma = 1.0 / snr
    signal = clean * bias
    n1 = rng.standard_normal(geometry.shape, dtype=np.float32)
    n2 = rng.standard_normal(geometry.shape, dtype=np.float32)
    image = np.sqrt((signal + np.float32(sigma) * n1) ** 2 + (np.float32(sigma) * n2) ** 2)
    return {"image": (image * np.float32(scale)).astype(np.float32), "urine_fraction": urine,
            "labels": labels, "bias": bias.astype(np.float32), "noise_sigma": float(sigma * scale)}
