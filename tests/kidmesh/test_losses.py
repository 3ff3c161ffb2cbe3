"""Losses: zero/minimal where they should be, gradients that exist and match finite differences."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from kidmesh.losses import (GoldMesh, area_loss, chamfer, dice_loss, edge_loss, extraction_loss,
                            laplacian_loss, normal_loss, pseudo_gold, seal_loss)
from kidmesh.model.config import LossConfig
from kidmesh.model.graph import mesh_topology, vertex_normals
from kidmesh.templates import ellipsoid_template, sphere_topology


def sphere(n=162, dtype=torch.float64):
    v, f = sphere_topology(n)
    v = torch.as_tensor(v, dtype=dtype)
    return v, mesh_topology(torch.as_tensor(f), len(v))


def test_chamfer_zero_on_identical_sets_and_exact_on_a_shift():
    v, _ = sphere()
    value, idx = chamfer(v, v.clone())
    assert float(value) == 0.0 and torch.equal(idx, torch.arange(len(v)))
    shift = torch.tensor([1e-3, 0, 0], dtype=v.dtype)  # far below the point spacing
    mean, _ = chamfer(v, v + shift, "mean")
    total, _ = chamfer(v, v + shift, "sum")
    assert float(mean) == pytest.approx(2e-6, rel=1e-9)
    assert float(total) == pytest.approx(2e-6 * len(v), rel=1e-9)


def test_chamfer_gradient_matches_finite_differences():
    gen = torch.Generator().manual_seed(0)
    p = torch.rand(20, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    q = torch.rand(30, 3, generator=gen, dtype=torch.float64)
    # Nearest neighbours do not change under a 1e-6 perturbation for random points.
    assert torch.autograd.gradcheck(lambda x: chamfer(x, q, "mean")[0], (p,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("fn", [laplacian_loss, edge_loss, area_loss])
def test_regularisers_have_gradients(fn):
    v, topo = sphere(56)
    v = (v * torch.tensor([1.0, 0.7, 0.5], dtype=v.dtype)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: fn(x, topo), (v,), eps=1e-6, atol=1e-6)


def test_regularisers_are_positive_and_scale_as_their_formulas():
    # On a sphere every vertex sits off its neighbours' plane: positive. Scaling a mesh by s
    # scales edge/Laplacian by s^2 and area by s^4 (both checked to 1e-12 relative).
    v, topo = sphere(162)
    base = [float(f(v, topo)) for f in (laplacian_loss, edge_loss, area_loss)]
    scaled = [float(f(2 * v, topo)) for f in (laplacian_loss, edge_loss, area_loss)]
    assert all(b > 0 for b in base)
    np.testing.assert_allclose(np.array(scaled) / np.array(base), [4, 4, 16], rtol=1e-12)


def test_normal_loss_minimal_when_normals_agree_and_maximal_when_inverted():
    v, topo = sphere(642)
    true_normals = vertex_normals(v, topo.faces)
    good = float(normal_loss(v, topo, true_normals, "cosine"))
    bad = float(normal_loss(v, topo, -true_normals, "cosine"))
    assert good < 0.01          # faces of a 642-sphere deviate < ~8 deg from vertex normals
    assert bad > 1.99
    # Pixel2Mesh form: edges tangent to the normal.
    assert float(normal_loss(v, topo, true_normals, "edge")) < 0.01
    v2 = v.clone().requires_grad_(True)
    normal_loss(v2 * 1.1, topo, true_normals, "cosine").backward()
    assert torch.isfinite(v2.grad).all()


def test_seal_loss_penalises_collapse_and_folds_with_a_real_gradient():
    v, topo = sphere(162)
    smooth = float(seal_loss(v, topo))
    collapsed = v.clone()
    # Collapse one face: move its three vertices to their centroid.
    f0 = topo.faces[0]
    collapsed[f0] = collapsed[f0].mean(dim=0)
    assert float(seal_loss(collapsed, topo)) > smooth + 0.01
    folded = v.clone()
    folded[0] = -0.3 * folded[0]  # push a vertex through the surface: folds, inverted normals
    assert float(seal_loss(folded, topo)) > smooth + 0.01  # about 6 of 480 edge pairs fold
    x = collapsed.clone().requires_grad_(True)
    seal_loss(x, topo).backward()
    assert float(x.grad.norm()) > 0
    x2 = v.clone().requires_grad_(True)
    a0 = 0.1 * float(0.5 * torch.linalg.cross(v[topo.faces[:, 1]] - v[topo.faces[:, 0]], v[topo.faces[:, 2]] - v[topo.faces[:, 0]]).norm(dim=1).mean())
    assert torch.autograd.gradcheck(lambda y: seal_loss(y, topo, reference_area=a0), (x2,), eps=1e-6, atol=1e-6)


def test_dice_and_extraction_losses():
    mask = torch.zeros(1, 1, 8, 8, 8, dtype=torch.float64)
    mask[..., 2:6, 2:6, 2:6] = 1
    perfect = (mask * 2 - 1) * 50
    assert float(dice_loss(perfect, mask)) < 1e-6
    assert float(dice_loss(-perfect, mask)) > 0.98
    cfg = LossConfig()
    coarse = [torch.nn.functional.interpolate(perfect, size=(s, s, s)) for s in (2, 4)] + [perfect]
    assert float(extraction_loss([perfect] * 3, mask, cfg)) < 1e-6
    assert float(extraction_loss(coarse, mask, cfg)) > float(extraction_loss([perfect] * 3, mask, cfg))


def test_pseudo_gold_is_outward_in_normalised_coordinates():
    size = 32
    g = (np.arange(size) - (size - 1) / 2) * 2 / (size - 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    mask = (x ** 2 + y ** 2 + z ** 2 <= 0.5 ** 2).astype(np.uint8)
    v, f, n = pseudo_gold(mask)
    r = np.linalg.norm(v, axis=1)
    assert abs(r.mean() - 0.5) < 2 / (size - 1)  # within one voxel (staircase kept)
    assert (np.einsum("ij,ij->i", n, v / r[:, None]) > 0).mean() > 0.99  # outward normals


def test_pseudo_gold_cleaning_drops_small_islands_and_fills_holes():
    from kidmesh.losses import clean_mask

    mask = np.zeros((24, 24, 24), dtype=np.uint8)
    mask[4:16, 4:16, 4:16] = 1
    mask[8:10, 8:10, 8:10] = 0          # an internal hole (8 voxels)
    mask[19:22, 19:22, 19:22] = 1       # an island of 27 voxels < 50
    cleaned = clean_mask(mask)
    assert cleaned.sum() == 12 ** 3     # hole filled, island gone
    v_clean, _, _ = pseudo_gold(mask)
    v_raw, _, _ = pseudo_gold(mask, clean=False)
    assert len(v_raw) > len(v_clean)
    lone = np.zeros_like(mask)
    lone[2:4, 2:4, 2:4] = 1             # a single small component is kept, not erased
    assert clean_mask(lone).sum() == 8


# ------------------------------------------------------------------------------ refinement terms

def test_mesh_samples_lie_on_the_faces_with_outward_normals_and_carry_gradients():
    from kidmesh.losses import sample_mesh

    v, topo = sphere(642)
    x = v.clone().requires_grad_(True)
    points, normals = sample_mesh(x, topo.faces, 5000, torch.Generator().manual_seed(0))
    r = points.detach().norm(dim=1)
    assert float(r.max()) <= 1.0 + 1e-9 and float(r.min()) > 0.98      # on the chords of a unit sphere
    assert float((normals * points).sum(dim=1).min().detach()) > 0.9      # outward, unit
    torch.testing.assert_close(normals.norm(dim=1), torch.ones(5000, dtype=v.dtype))
    points.sum().backward()
    assert float(x.grad.abs().sum()) > 0
    again, _ = sample_mesh(v, topo.faces, 5000, torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, points.detach())                    # seeded


def _target(radius, n=40000):
    from kidmesh.losses import TargetSamples, sample_mesh

    v, topo = sphere(642)
    points, normals = sample_mesh(radius * v, topo.faces, n, torch.Generator().manual_seed(1))
    return TargetSamples(points, normals)


def test_surface_distance_is_the_mean_gap_in_voxels_and_pulls_towards_the_target():
    from kidmesh.losses import sample_mesh, surface_terms

    v, topo = sphere(642)
    target = _target(1.0)
    same, normal_same = surface_terms(*sample_mesh(v, topo.faces, 8000, torch.Generator().manual_seed(2)), target,
                                      delta=0.0, scale=10.0)
    assert float(same) < 0.02 and float(normal_same) < 1e-3
    x = (1.05 * v).requires_grad_(True)          # 0.05 units = 0.5 voxels out, in both directions
    gap, _ = surface_terms(*sample_mesh(x, topo.faces, 8000, torch.Generator().manual_seed(2)), target,
                           delta=0.0, scale=10.0)
    assert float(gap.detach()) == pytest.approx(1.0, abs=0.03)
    gap.backward()
    assert float((x.grad * v).sum(dim=1).mean()) > 0                      # descent moves the vertices in
    point, _ = surface_terms(*sample_mesh(1.05 * v, topo.faces, 8000, torch.Generator().manual_seed(2)), target,
                             mode="point_to_point", delta=0.0, scale=10.0)
    assert float(point) >= float(gap.detach()) - 1e-6


def test_length_weighting_gives_a_thin_part_the_weight_of_its_length():
    """A thin tube beside a wide one; the mesh's thin tube is one voxel too wide. Weighted by area,
    the gap counts by the thin tube's share of the area; weighted by radius^-1 (by length), by its
    share of area / radius, in each direction."""
    import trimesh

    from kidmesh.losses import TargetSamples, sample_mesh, surface_terms
    gen = torch.Generator().manual_seed(5)

    def tubes(r_thin):
        thin = trimesh.creation.cylinder(radius=r_thin, height=0.6, sections=32)
        wide = trimesh.creation.cylinder(radius=0.2, height=0.6, sections=64)
        wide.apply_translation([0.6, 0.0, 0.0])
        v = torch.as_tensor(np.concatenate([thin.vertices, wide.vertices]))
        f = torch.as_tensor(np.concatenate([thin.faces, wide.faces + len(thin.vertices)]))
        return v, f, thin.area, wide.area

    tv, tf, t_thin, t_wide = tubes(0.02)
    tp, tn = sample_mesh(tv, tf, 40000, gen)
    scale = 100.0                                               # voxels per unit: radii 2 and 20 voxels
    target = TargetSamples(tp, tn, torch.where(tp[:, 0].abs() < 0.1, 0.02, 0.2) * scale)
    mv, mf, m_thin, m_wide = tubes(0.03)
    points, normals = sample_mesh(mv, mf, 8000, gen)
    area, _ = surface_terms(points, normals, target, delta=0.0, scale=scale)
    length, _ = surface_terms(points, normals, target, delta=0.0, scale=scale, radius_power=1.0)
    gap = 0.01 * scale                                         # one voxel on the thin tube's side
    by_area = gap * (t_thin / (t_thin + t_wide) + m_thin / (m_thin + m_wide))
    by_length = gap * (t_thin / 0.02 / (t_thin / 0.02 + t_wide / 0.2) + m_thin / 0.02 / (m_thin / 0.02 + m_wide / 0.2))
    assert float(area) == pytest.approx(by_area, rel=0.15)
    assert float(length) == pytest.approx(by_length, rel=0.15)
    assert float(length) > 4 * float(area)


def test_huber_is_quadratic_below_its_threshold_and_unsquared_above():
    from kidmesh.losses import huber

    d = torch.tensor([0.0, 0.05, 0.1, 2.0], dtype=torch.float64)
    torch.testing.assert_close(huber(d, 0.1), torch.tensor([0.0, 0.0125, 0.05, 1.95], dtype=torch.float64))
    torch.testing.assert_close(huber(d, 0.0), d)


def test_displacement_regularisers_do_not_reward_shrinking():
    from kidmesh.losses import displacement_laplacian_loss, edge_stretch_loss

    v, topo = sphere(162)
    moved = v + torch.tensor([0.3, -0.1, 0.2], dtype=v.dtype)
    rot = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=v.dtype)
    assert float(displacement_laplacian_loss(moved, v, topo)) == pytest.approx(0.0, abs=1e-24)
    assert float(edge_stretch_loss(v @ rot.T + 0.5, v, topo)) == pytest.approx(0.0, abs=1e-24)
    # A shrunken mesh is penalised, not rewarded (the absolute terms' minimum is a point).
    assert float(edge_stretch_loss(0.8 * v, v, topo)) == pytest.approx(0.04, rel=1e-9)
    assert float(edge_loss(0.8 * v, topo)) < float(edge_loss(v, topo))
    bumpy = v.clone()
    bumpy[0] *= 1.1
    assert float(displacement_laplacian_loss(bumpy, v, topo, scale=10.0)) > 0
    x = (v * 1.01).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda y: edge_stretch_loss(y, v, topo), (x,), eps=1e-6, atol=1e-6)


def test_refinement_loss_sums_the_weighted_terms_and_the_defaults_keep_them_off():
    from kidmesh.losses import refinement_loss

    assert not LossConfig().refines
    cfg = LossConfig(surface_distance=1.0, edge_stretch=0.5, mesh_samples=2000)
    assert cfg.refines
    v, topo = sphere(642)
    total, log = refinement_loss(1.02 * v, topo, v, _target(1.0), cfg, 10.0, torch.Generator().manual_seed(0))
    assert log["sample_normal"] >= 0 and log["displacement_laplacian"] == 0.0
    assert float(total) == pytest.approx(log["surface_distance"] + 0.5 * log["edge_stretch"], rel=1e-9)
    with pytest.raises(Exception, match="surface_distance_mode"):
        LossConfig(surface_distance_mode="nearest").validate()
