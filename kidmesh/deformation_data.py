"""The stage trainer's cache: per training crop and augmented copy, the frozen FEM's feature maps
(only the levels the stages sample, float16), the start mesh and samples of the exact surface.

A deformation step then costs only the graph part. One cache file (uncompressed npz) per crop
and copy, named by a key of everything that made it (the crop, the FEM weights' checksum, the
copy's augmentation, the start-mesh settings, the sample count), written atomically: a killed
build resumes where it stopped and a changed setting never reads a stale file.

Copy 0 is the crop itself; copies 1.. are augmentations whose map of crop points is known
exactly, so that the exact surface can follow the image: x -> A x + e(x) - t gives the source
position of each output point (A = R^T / s: rotation and scale, e: a trilinear field on an
`elastic_grid`^3 lattice, t: a shift; the parameters of `kidmesh.augment`), and a surface point
p of the source moves to the x solving A x + e(x) - t = p (fixed-point iteration, which
converges while the field's slope is below about 1 / |A^-1|: keep `elastic_magnitude_mm` small).
A copy whose iteration does not converge is rebuilt as the unaugmented crop.

Coordinates are the network's normalised crop frame (`kidmesh.preprocess.CropTransform`).
"""
from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from foundation.atomic import atomic_file
from kidmesh.augment import rotation_matrix, warp
from kidmesh.losses import TargetSamples
from kidmesh.model.config import KidMeshConfig
from kidmesh.model.kidmesh_net import KidMeshNet
from kidmesh.model.vertex_sampling import sample_volume
from kidmesh.preprocess import CropTransform

FIXED_POINT_ITERATIONS = 60
#: Largest residual (crop voxels) of a mapped surface point accepted.
FIXED_POINT_TOLERANCE_VOXELS = 1e-3


@dataclass(frozen=True)
class CropWarp:
    """An invertible augmentation of a crop: source(x) = x A + e(x) - shift for row points x
    (normalised, axis order); A (3, 3), shift (3,), control (3, g, g, g) or None (no elastic part)."""

    matrix: np.ndarray
    shift: np.ndarray
    control: torch.Tensor | None

    @staticmethod
    def identity() -> "CropWarp":
        return CropWarp(np.eye(3), np.zeros(3), None)

    @property
    def is_identity(self) -> bool:
        return self.control is None and np.array_equal(self.matrix, np.eye(3)) and not self.shift.any()

    def source(self, x: torch.Tensor) -> torch.Tensor:
        """Source positions (N, 3) float64 of output points x (N, 3)."""
        out = x @ torch.as_tensor(self.matrix, dtype=x.dtype) - torch.as_tensor(self.shift, dtype=x.dtype)
        if self.control is not None:
            out = out + sample_volume(self.control.to(x.dtype), x)
        return out

    def output(self, p: torch.Tensor, voxel: float) -> torch.Tensor | None:
        """The output points x (N, 3) with source(x) = p, or None when the iteration does not reach
        FIXED_POINT_TOLERANCE_VOXELS (voxel: one crop voxel in normalised units)."""
        p = p.to(torch.float64)
        inverse = torch.as_tensor(np.linalg.inv(self.matrix), dtype=torch.float64)
        shift = torch.as_tensor(self.shift, dtype=torch.float64)
        x = (p + shift) @ inverse
        for _ in range(FIXED_POINT_ITERATIONS if self.control is not None else 0):
            x = (p + shift - sample_volume(self.control.to(torch.float64), x)) @ inverse
        residual = (self.source(x) - p).norm(dim=1).max() if len(p) else torch.zeros(())
        return x if float(residual) <= FIXED_POINT_TOLERANCE_VOXELS * voxel else None

    def apply_to_image(self, image: np.ndarray) -> np.ndarray:
        """The crop (S, S, S) resampled at the source positions of its voxels."""
        size = image.shape[0]
        g = torch.linspace(-1.0, 1.0, size, dtype=torch.float64)
        grid = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), dim=-1).reshape(-1, 3)
        src = self.source(grid).reshape(size, size, size, 3)
        return warp(torch.as_tensor(image, dtype=torch.float32), src).numpy()


def random_warp(size: int, voxel_mm: float, tc, rng: np.random.Generator) -> CropWarp:
    """A warp with the augmentation ranges of a TrainConfig (rotation, scale, elastic, shift)."""
    rot = rotation_matrix(np.deg2rad(rng.uniform(-tc.rotation_deg, tc.rotation_deg, 3)))
    scale = rng.uniform(*tc.scale_range)
    voxel = 2.0 / (size - 1)
    control = None
    if tc.elastic_magnitude_mm > 0 and tc.elastic_grid >= 2:
        magnitude = tc.elastic_magnitude_mm / voxel_mm * voxel
        g = tc.elastic_grid
        control = torch.as_tensor(rng.uniform(-magnitude, magnitude, (3, g, g, g)))
    shift = rng.uniform(-tc.shift_mm, tc.shift_mm, 3) / voxel_mm * voxel if tc.shift_mm > 0 else np.zeros(3)
    return CropWarp(rot / scale, shift, control)


def stage_levels_used(config: KidMeshConfig) -> list[int]:
    """The FEM levels (0 = bottleneck .. 4 = finest) any deformation stage samples."""
    return sorted({i for levels in config.model.stage_levels for i in levels})


def cache_key(case_key: str, fem_digest: str, copy: int, config: KidMeshConfig, with_exact: bool) -> str:
    """Key of one cache file: everything that made it (the U-Net by the digest of its tensors)."""
    mc, tc, lc = config.model, config.train, config.loss
    parts = [case_key, fem_digest, str(copy), repr(stage_levels_used(config)), mc.template_placement,
             str(mc.surface_start_vertices), repr(mc.surface_bridge_voxels), str(lc.target_samples),
             str(tc.seed), str(with_exact), "v2"]
    if copy > 0:
        parts += [repr(v) for v in (tc.rotation_deg, tuple(tc.scale_range), tc.noise_sigma, tc.elastic_grid,
                                    tc.elastic_magnitude_mm, tc.shift_mm)]
    return hashlib.sha1("|".join(parts).encode()).hexdigest()[:16]


def surface_in_crop(vertices_mm: np.ndarray, index_to_world: np.ndarray, size: int) -> np.ndarray:
    """World RAS mm points (N, 3) -> the crop's normalised frame (N, 3)."""
    spacing = float(np.linalg.norm(np.asarray(index_to_world)[:3, 0]))
    return CropTransform(np.asarray(index_to_world), (size,) * 3, spacing).world_to_normalized(vertices_mm)


def sample_target(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """n area-weighted samples (n, 3) and their unit face normals of the faces whose centroid lies
    in the crop ([-1, 1]^3), float32; empty arrays when none does."""
    tri = vertices[faces]
    inside = (np.abs(tri.mean(axis=1)) <= 1.0).all(axis=1)
    tri = tri[inside]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if not len(tri) or not area.sum() > 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    face = np.searchsorted(np.cumsum(area) / area.sum(), rng.random(n), side="right").clip(0, len(tri) - 1)
    root, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.stack([1.0 - root, root * (1.0 - r2), root * r2], axis=1)
    points = np.einsum("nk,nkd->nd", w, tri[face])
    normals = cross[face] / np.maximum(np.linalg.norm(cross[face], axis=1, keepdims=True), 1e-30)
    return points.astype(np.float32), normals.astype(np.float32)


#: Bisection steps of the inscribed-ball radius: the range's log ratio over 2^steps (a factor
#: of 1.02 for radii from a tenth of a voxel to a quarter of the crop).
RADIUS_BISECTIONS = 8
#: A ball counts as empty while its nearest sample is at least this fraction of its radius away.
EMPTY_BALL_TOLERANCE = 0.98


def inscribed_radius(points: np.ndarray, normals: np.ndarray, r_min: float, r_max: float,
                     every: int = 1) -> np.ndarray:
    """Local radius (N,) of a closed surface at each of its samples: the radius of the largest ball
    inside it that touches the sample (points (N, 3), unit outward normals (N, 3)), by the
    shrinking-ball rule on the samples themselves: the ball of radius r centred at p - r n is
    empty of other samples; balls tangent at p nest, so bisection on log r is exact for the
    sample set. Clipped to [r_min, r_max] (units of `points`); a tube of radius R gives R.
    every > 1: the balls of every `every`-th sample only (each search is costly where balls are
    large), each other sample taking the radius of the nearest of those."""
    if len(points) == 0:
        return np.zeros(0)
    tree = cKDTree(points)
    centres, inward = points[::every], normals[::every]
    lo, hi = np.full(len(centres), np.log(r_min)), np.full(len(centres), np.log(r_max))

    def empty(log_r: np.ndarray) -> np.ndarray:
        r = np.exp(log_r)
        return tree.query(centres - r[:, None] * inward)[0] >= EMPTY_BALL_TOLERANCE * r

    lo = np.where(empty(hi), hi, lo)
    for _ in range(RADIUS_BISECTIONS):
        mid = 0.5 * (lo + hi)
        ok = empty(mid)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    if every == 1:
        return np.exp(lo)
    return np.exp(lo)[cKDTree(centres).query(points)[1]]


@torch.no_grad()
def build_entry(model: KidMeshNet, image: np.ndarray, index_to_world: np.ndarray, exact: tuple[np.ndarray, np.ndarray],
                config: KidMeshConfig, copy: int, rng: np.random.Generator, with_exact: bool = False
                ) -> dict[str, np.ndarray]:
    """The arrays of one cache file: crop (S, S, S) z-scored, its crop -> world affine, the exact
    surface (vertices (N, 3) world mm, faces); copy 0 is the crop itself, others a random warp.
    with_exact: also store the whole exact surface in the crop frame (validation)."""
    size = image.shape[0]
    spacing = float(np.linalg.norm(np.asarray(index_to_world)[:3, 0]))
    voxel = 2.0 / (size - 1)
    ev, ef = exact
    points = torch.as_tensor(surface_in_crop(ev, index_to_world, size))
    mapped, warped = points, image
    if copy > 0:
        crop_warp = random_warp(size, spacing, config.train, rng)
        moved = crop_warp.output(points, voxel)
        if moved is not None:
            mapped = moved
            warped = crop_warp.apply_to_image(image)
            if config.train.noise_sigma > 0:
                warped = warped + rng.normal(0.0, config.train.noise_sigma, warped.shape)
    warped = np.asarray(warped, dtype=np.float32)
    x = torch.as_tensor(warped)[None, None]
    features, seg = model.fem(x)
    start_v, start_f = model.start_mesh(seg[-1][0, 0], x[0, 0])
    tp, tn = sample_target(mapped.numpy(), np.asarray(ef), config.loss.target_samples, rng)
    # Radii in crop voxels, from a tenth of a voxel to a quarter of the crop.
    radius = inscribed_radius(tp.astype(np.float64), tn.astype(np.float64), 0.1 * voxel, 0.25 * 2.0, every=8) / voxel
    entry = {"image": warped.astype(np.float16), "start_vertices": start_v.numpy().astype(np.float32),
             "start_faces": start_f.numpy().astype(np.int32), "target_points": tp, "target_normals": tn,
             "target_radius_voxels": radius.astype(np.float32),
             "spacing_mm": np.float64(spacing), "warped": np.bool_(mapped is not points)}
    for level in stage_levels_used(config):
        entry[f"level_{level}"] = features[level][0].numpy().astype(np.float16)
    if with_exact:
        entry["exact_vertices"] = mapped.numpy().astype(np.float32)
        entry["exact_faces"] = np.asarray(ef, dtype=np.int32)
    return entry


@dataclass
class CachedCrop:
    """One cache file, ready for the stages: maps (five levels, coarse to fine, None where no stage
    samples it) (C, D, H, W) float32, the crop (S, S, S), the start mesh, the target samples, the
    crop's voxel size (mm) and, for validation, the exact surface in the crop frame."""

    name: str
    maps: list[torch.Tensor | None]
    image: torch.Tensor
    start_vertices: torch.Tensor
    start_faces: torch.Tensor
    target: TargetSamples
    spacing_mm: float
    exact: tuple[np.ndarray, np.ndarray] | None


def read_entry(path: Path, exact: bool = False) -> CachedCrop | None:
    """A cache file as a CachedCrop (with its exact surface, if it holds one, when `exact`); None
    when it is missing or damaged."""
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files if exact or not k.startswith("exact_")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    maps = [torch.as_tensor(arrays[f"level_{i}"].astype(np.float32)) if f"level_{i}" in arrays else None
            for i in range(5)]
    exact = ((arrays["exact_vertices"].astype(np.float64), arrays["exact_faces"].astype(np.int64))
             if "exact_vertices" in arrays else None)
    target = TargetSamples(torch.as_tensor(arrays["target_points"]), torch.as_tensor(arrays["target_normals"]),
                           torch.as_tensor(arrays["target_radius_voxels"]) if "target_radius_voxels" in arrays
                           else None)
    return CachedCrop(path.stem, maps, torch.as_tensor(arrays["image"].astype(np.float32)),
                      torch.as_tensor(arrays["start_vertices"]),
                      torch.as_tensor(arrays["start_faces"].astype(np.int64)), target, float(arrays["spacing_mm"]),
                      exact)


def write_entry(path: Path, entry: dict[str, np.ndarray]) -> None:
    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **entry)


@dataclass(frozen=True)
class CacheJob:
    """One cache file to have: where, and what makes it (the crop (S, S, S), its affine, the exact
    surface's file, the copy, the seed of its augmentation and samples)."""

    path: Path
    image: np.ndarray
    index_to_world: np.ndarray
    surface_path: Path
    copy: int
    seed: tuple[int, ...]
    with_exact: bool


def build_missing(model: KidMeshNet, jobs: list[CacheJob], config: KidMeshConfig, read_exact,
                  log: Callable[[str], None] = print) -> int:
    """Write every cache file of `jobs` that is not there yet (or is damaged); the number written.
    read_exact(path) -> (vertices (N, 3) world mm, faces (F, 3))."""
    todo = [j for j in jobs if not j.path.is_file() or read_entry(j.path) is None]
    if todo:
        log(f"stage cache: building {len(todo)} of {len(jobs)} files")
    model.fem.eval()
    for n, job in enumerate(todo, 1):
        rng = np.random.default_rng(list(job.seed))
        entry = build_entry(model, job.image, job.index_to_world, read_exact(job.surface_path), config, job.copy,
                            rng, job.with_exact)
        write_entry(job.path, entry)
        if n % 25 == 0 or n == len(todo):
            log(f"stage cache: {n} of {len(todo)} written")
    return len(todo)
