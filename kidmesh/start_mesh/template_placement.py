"""Template placement from the FEM's segmentation (`template_placement: segmentation`).

The paper deforms one template that sits where the mean training shape sits in the crop. With
our fixed field of view (128 mm at 2 mm for the CPU model) a collecting system may hold 1 mL or
50 mL and lie tens of mm from the crop centre, so the five displacement stages first have to
carry the template there. Placement does that step without learning: the template is moved and
scaled per axis so that its volume centroid and standard deviation equal those of the FEM's
finest segmentation (probability > 0.5). The placement is not differentiated: the FEM learns
its segmentation from the extraction loss, the deformation stages learn the shape.

Coordinates are the network's normalised ones: a crop of S voxels per axis spans [-1, 1],
voxel index i sits at 2 i / (S - 1) - 1, and vertex column k is array axis k.
"""
from __future__ import annotations

import torch

# Fewer segmented voxels than this and the moments say little: the template stays as stored.
MIN_SEGMENT_VOXELS = 8


def closed_mesh_moments(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact centroid (3,) and per-axis standard deviation (3,) of the solid bounded by a closed,
    consistently oriented triangle mesh (vertices (V, 3), faces (F, 3)), by summing the signed
    tetrahedra each face makes with the origin."""
    p = vertices.double()[faces]                      # (F, 3 corners, 3)
    vol = torch.linalg.det(p) / 6.0                   # signed volume of (0, a, b, c)
    total = vol.sum()
    corner_sum = p.sum(dim=1)                         # (F, 3)
    first = (vol[:, None] * corner_sum).sum(0) / 4.0
    # Second moment of a tetrahedron with one corner at the origin: V/20 (sum_k p_k^2 + (sum_k p_k)^2).
    second = (vol[:, None] * ((p ** 2).sum(dim=1) + corner_sum ** 2)).sum(0) / 20.0
    centroid = first / total
    var = (second / total - centroid ** 2).clamp_min(0.0)
    return centroid.to(vertices.dtype), var.sqrt().to(vertices.dtype)


def segmentation_moments(probability: torch.Tensor, min_voxels: int = MIN_SEGMENT_VOXELS
                         ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Centroid (3,) and per-axis standard deviation (3,), in normalised coordinates, of the
    voxels of a (S, S, S) probability map above 0.5; None when fewer than `min_voxels` are.
    The spread is at least one voxel per axis."""
    inside = probability > 0.5
    if int(inside.sum()) < min_voxels:
        return None
    size = probability.shape[0]
    idx = inside.nonzero().to(torch.float64)          # (N, 3) voxel indices
    points = idx * (2.0 / (size - 1)) - 1.0
    centroid = points.mean(dim=0)
    spread = points.std(dim=0, unbiased=False).clamp_min(2.0 / (size - 1))
    return centroid.float(), spread.float()


def place_template(vertices: torch.Tensor, template_moments: tuple[torch.Tensor, torch.Tensor],
                   target: tuple[torch.Tensor, torch.Tensor] | None) -> torch.Tensor:
    """Template vertices (V, 3) moved and scaled per axis from its own moments onto `target`'s
    (centroid, spread); unchanged when `target` is None."""
    if target is None:
        return vertices
    t_centre, t_spread = template_moments
    centre, spread = target
    return centre + (vertices - t_centre) * (spread / t_spread)
