"""Template placement from the segmentation: exact moments, and the template lands on the structure."""
from __future__ import annotations

import math

import torch

from kidmesh.model.config import ModelConfig
from kidmesh.model.kidmesh_net import build_model
from kidmesh.start_mesh.template_placement import closed_mesh_moments, place_template, segmentation_moments
from kidmesh.templates import ellipsoid_template


def test_solid_ellipsoid_moments_are_exact():
    # A fine icosphere-based ellipsoid of semi-axes (a, b, c): centroid 0, std = a / sqrt(5) ...
    v, f = ellipsoid_template(642, axes=(0.5, 0.3, 0.2))
    v = torch.as_tensor(v, dtype=torch.float64) + torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    centre, spread = closed_mesh_moments(v, torch.as_tensor(f))
    torch.testing.assert_close(centre, torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64), atol=1e-3, rtol=0)
    expected = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64) / math.sqrt(5.0)
    torch.testing.assert_close(spread, expected, rtol=0.02, atol=0)     # polyhedron inside the ellipsoid


def test_segmentation_moments_of_a_voxel_box():
    size = 33
    prob = torch.zeros(size, size, size)
    prob[4:9, 10:21, 16:17] = 0.9          # 5 x 11 x 1 voxels
    centre, spread = segmentation_moments(prob)
    step = 2.0 / (size - 1)
    torch.testing.assert_close(centre, torch.tensor([6 * step - 1, 15 * step - 1, 16 * step - 1]))
    # std of 5 consecutive integers is sqrt(2); of 11, sqrt(10); one voxel is clamped to a voxel.
    torch.testing.assert_close(spread, torch.tensor([math.sqrt(2) * step, math.sqrt(10) * step, step]))
    assert segmentation_moments(torch.zeros(size, size, size)) is None


def test_placed_template_has_the_target_moments():
    v, f = ellipsoid_template(162)
    v, f = torch.as_tensor(v, dtype=torch.float64), torch.as_tensor(f)
    target = (torch.tensor([0.3, -0.4, 0.1], dtype=torch.float64), torch.tensor([0.05, 0.1, 0.2], dtype=torch.float64))
    placed = place_template(v, closed_mesh_moments(v, f), target)
    centre, spread = closed_mesh_moments(placed, f)
    torch.testing.assert_close(centre, target[0])
    torch.testing.assert_close(spread, target[1])
    assert place_template(v, closed_mesh_moments(v, f), None) is v


def test_network_starts_from_the_segmented_structure():
    cfg = ModelConfig(input_size=32, channels=(4, 8, 16, 32, 64), template_vertices=56, vu_steps=0,
                      stage_levels=[[0]], template_placement="segmentation")
    model = build_model(cfg).eval()
    logits = torch.full((32, 32, 32), -5.0)
    logits[20:28, 4:10, 12:20] = 5.0
    start = model.start_vertices(logits)
    centre, _ = closed_mesh_moments(start.double(), model.template_faces)
    expected = torch.tensor([23.5, 6.5, 15.5], dtype=torch.float64) * (2.0 / 31) - 1
    torch.testing.assert_close(centre, expected, atol=1e-5, rtol=0)
    fixed = build_model(ModelConfig(input_size=32, channels=(4, 8, 16, 32, 64), template_vertices=56,
                                    vu_steps=0, stage_levels=[[0]])).eval()
    assert torch.equal(fixed.start_vertices(logits), fixed.template_vertices)
    out = model(torch.randn(1, 1, 32, 32, 32))
    assert out.final[0].vertices.shape == (56, 3)
