"""The deformation's start from the segmentation's own surface: closed, genus 0, outward, on the
structure; a segmentation with a handle falls back to the placed template."""
from __future__ import annotations

import numpy as np
import torch

from kidmesh.metrics import dice, rasterize
from kidmesh.model.config import ModelConfig
from kidmesh.model.kidmesh_net import build_model
from kidmesh.start_mesh.segmentation_surface import segmentation_surface
from foundation.surface_validity import check_surface

SIZE = 48


def _grid():
    g = np.arange(SIZE, dtype=float)
    return np.meshgrid(g, g, g, indexing="ij")


def _pelvis_with_ureter() -> np.ndarray:
    """A blob (semi-axes 9, 7, 6 voxels) with a bent tube 3 voxels wide leaving it: the shape a
    template cannot be carried into by small displacements."""
    x, y, z = _grid()
    blob = ((x - 16) / 9) ** 2 + ((y - 24) / 7) ** 2 + ((z - 24) / 6) ** 2 <= 1
    t = np.linspace(0, 1, 200)
    path = np.stack([16 + 26 * t, 24 + 8 * np.sin(2 * t), 24 + 0 * t], axis=1)
    points = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    from scipy.spatial import cKDTree

    tube = (cKDTree(path).query(points)[0] <= 1.6).reshape(x.shape)
    return blob | tube


def _to_logits(mask: np.ndarray) -> torch.Tensor:
    return torch.where(torch.as_tensor(mask), 6.0, -6.0)


def test_surface_of_a_pelvis_with_ureter_is_closed_genus0_and_on_the_mask():
    mask = _pelvis_with_ureter()
    v, f = segmentation_surface(torch.sigmoid(_to_logits(mask)), 400)
    v, f = v.double().numpy(), f.numpy()
    assert 200 <= len(v) <= 1200
    index = (v + 1.0) * (SIZE - 1) / 2.0
    report = check_surface(index, f)
    assert report.watertight and report.genus == 0 and report.outward
    assert report.n_self_intersecting_pairs == 0
    assert dice(rasterize(index, f, (SIZE,) * 3, np.eye(4)), mask) > 0.85
    # the tube is followed to its end (x up to 42), not left out
    assert index[:, 0].max() > 40.0


def test_a_segmentation_with_a_handle_gives_no_surface_and_the_network_falls_back():
    x, y, z = _grid()
    ring = (np.hypot(x - 24, y - 24) - 12) ** 2 + (z - 24) ** 2 <= 4.0 ** 2      # a torus: genus 1
    assert segmentation_surface(torch.sigmoid(_to_logits(ring)), 400) is None
    assert segmentation_surface(torch.sigmoid(_to_logits(np.zeros_like(ring))), 400) is None
    cfg = ModelConfig(input_size=32, channels=(4, 8, 16, 32, 64), template_vertices=56, vu_steps=0,
                      stage_levels=[[0]], template_placement="segmentation_surface", surface_start_vertices=100)
    model = build_model(cfg).eval()
    xs = np.arange(32, dtype=float)
    a, b, c = np.meshgrid(xs, xs, xs, indexing="ij")
    torus = (np.hypot(a - 16, b - 16) - 8) ** 2 + (c - 16) ** 2 <= 3.0 ** 2
    v, f = model.start_mesh(_to_logits(torus))
    assert torch.equal(f, model.template_faces) and v.shape == (56, 3)             # the placed template
    ball = (a - 12) ** 2 + (b - 18) ** 2 + (c - 16) ** 2 <= 6.0 ** 2
    v, f = model.start_mesh(_to_logits(ball))
    assert not torch.equal(f, model.template_faces)
    centre = ((v.double() + 1.0) * 31 / 2).mean(dim=0)
    torch.testing.assert_close(centre, torch.tensor([12.0, 18.0, 16.0], dtype=torch.float64), atol=0.6, rtol=0)
    # an untrained network (zero heads) returns that start mesh as its output
    out = model(torch.randn(1, 1, 32, 32, 32))
    assert out.final[0].vertices.shape[1] == 3


def test_a_handle_the_fem_is_less_sure_of_is_cut_there():
    """A torus whose sector of 40 degrees the FEM segments at probability 0.7 (the rest at 0.998):
    no faithful surface is genus 0, so the surface is taken at a higher probability level, which
    cuts the ring in that sector and keeps the rest of it."""
    x, y, z = _grid()
    ring = (np.hypot(x - 24, y - 24) - 12) ** 2 + (z - 24) ** 2 <= 4.0 ** 2
    angle = np.degrees(np.arctan2(y - 24, x - 24))
    unsure = ring & (np.abs(angle) < 20)
    probability = np.where(ring, 0.998, 0.002)
    probability[unsure] = 0.7
    v, f = segmentation_surface(torch.as_tensor(probability, dtype=torch.float32), 400)
    index = (v.double().numpy() + 1.0) * (SIZE - 1) / 2.0
    report = check_surface(index, f)
    assert report.simulation_ready and report.genus == 0 and report.outward
    kept = ring & ~unsure
    assert dice(rasterize(index, f, (SIZE,) * 3, np.eye(4)), kept) > 0.8
    # the cut lies in the unsure sector: every other direction of the ring is still there
    around = np.degrees(np.arctan2(index[:, 1] - 24, index[:, 0] - 24))
    assert np.histogram(around, bins=18, range=(-180, 180))[0][[0, 4, 8, 12, 16]].min() > 0
    assert not np.any(np.abs(around) < 5)


def test_the_probability_places_the_surface_between_voxels():
    """A sphere whose radius falls between voxel centres: the start surface follows the FEM's
    probability (a logistic edge at the true radius) to a few hundredths of a voxel, where the
    binary mask alone leaves it 0.05-0.07 voxel out."""
    x, y, z = _grid()
    centre = np.array([23.6, 24.2, 23.9])
    r = np.sqrt((x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (z - centre[2]) ** 2)
    for radius in (8.3, 10.7):
        probability = torch.as_tensor(1.0 / (1.0 + np.exp(-(radius - r) / 0.6)), dtype=torch.float32)
        v, f = segmentation_surface(probability, 400)
        index = (v.double().numpy() + 1.0) * (SIZE - 1) / 2.0
        error = np.linalg.norm(index - centre, axis=1) - radius
        assert abs(error.mean()) < 0.04 and np.abs(error).max() < 0.25


def test_a_field_at_exactly_the_level_gives_a_surface_not_an_error():
    """Marching cubes puts a crossing on a grid point whose value is the level itself; merging
    those points collapses triangles into lines and vertices, which the decimation refused (a
    training run's validation died of it at step 250)."""
    from kidmesh.start_mesh.segmentation_surface import _surface_of

    S = 24
    r = np.linalg.norm(np.indices((S, S, S)).transpose(1, 2, 3, 0) - S / 2 + 0.5, axis=-1)
    field = (r < 6).astype(np.float32)
    field[(r >= 6) & (r < 7)] = 0.5
    v, f = _surface_of(field, 0.5, 100, torch.zeros(S, S, S))
    assert 80 <= len(v) <= 300 and f.shape[1] == 3
    radius = ((v.numpy() + 1.0) * (S - 1) / 2.0 - (S - 1) / 2.0)     # voxel units about the centre
    assert np.abs(np.linalg.norm(radius, axis=1) - 6.5).max() < 1.0
