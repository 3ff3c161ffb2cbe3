"""Sampling a `Volume` onto another grid: trilinear resampling with anti-aliasing, the mask of
target voxels inside the image, and block averaging. All grids are (4, 4) voxel-index ->
world RAS mm affines."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from kidmesh.volume_io import Volume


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
