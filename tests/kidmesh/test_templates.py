"""Templates and vertex upsampling: counts, orientation and genus through every unpool/filter."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from kidmesh.model.graph import mesh_topology
from kidmesh.model.unpool import filter_vertices, fraction_keep, two_sided_keep, uniform_unpool
from kidmesh.templates import (TEMPLATE_SIZES, build_templates, ellipsoid_template, load_template,
                               save_template, sphere_topology, to_unit_sphere)


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(np.einsum("ij,ij->", np.cross(t[:, 1], t[:, 2]), t[:, 0]) / 6.0)


def euler(v, f) -> int:
    topo = mesh_topology(torch.as_tensor(f), len(v))  # raises unless closed 2-manifold
    return len(v) - topo.edges.shape[0] + len(f)


def assert_closed_outward_genus0(v, f):
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f)
    assert euler(v, f) == 2  # V - E + F = 2 - 2g with g = 0
    assert signed_volume(v, f) > 0  # outward winding
    # Consistent orientation: every directed edge occurs once (its twin runs the other way).
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert len(f) == 2 * len(v) - 4


@pytest.mark.parametrize("n", TEMPLATE_SIZES)
def test_sphere_topologies_have_the_papers_counts(n):
    v, f = sphere_topology(n)
    assert len(v) == n and len(f) == 2 * n - 4
    assert_closed_outward_genus0(v, f)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-9)


def _ellipsoid_mask(size, axes, centre_shift=(0, 0, 0)):
    g = (np.arange(size) - (size - 1) / 2) * 2 / (size - 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    c = np.asarray(centre_shift)
    return (((x - c[0]) / axes[0]) ** 2 + ((y - c[1]) / axes[1]) ** 2 + ((z - c[2]) / axes[2]) ** 2 <= 1).astype(np.uint8)


def test_templates_from_masks_follow_the_mean_shape():
    masks = [_ellipsoid_mask(32, (0.5 * s, 0.3, 0.25), shift) for s, shift in
             ((1.0, (0.1, 0, 0)), (1.1, (-0.1, 0.05, 0)), (0.9, (0, 0, 0.1)))]
    templates = build_templates(masks)
    for n, (v, f) in templates.items():
        assert len(v) == n
        assert_closed_outward_genus0(v, f)
        assert np.abs(v).max() <= 1.0
        # The masks are centred first, so the template's extent is the mean ellipsoid's,
        # (0.5, 0.3, 0.25) within two voxels (2 / 31 = 0.065) of marching cubes and smoothing.
        extent = v.max(axis=0)
        np.testing.assert_allclose(extent, [0.5, 0.3, 0.25], atol=0.065)
        np.testing.assert_allclose(v.mean(axis=0), 0.0, atol=0.03)


def test_template_file_round_trip_and_projection(tmp_path):
    v, f = ellipsoid_template(162)
    save_template(tmp_path / "t.npz", v, f, "test")
    v2, f2 = load_template(162, tmp_path / "t.npz")
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(f, f2)
    s = to_unit_sphere(v)
    r = np.linalg.norm(s, axis=1)
    np.testing.assert_allclose(r, r.mean(), rtol=1e-5)
    with pytest.raises(Exception, match="expected 56"):
        load_template(56, tmp_path / "t.npz")


@pytest.mark.parametrize("n", TEMPLATE_SIZES)
def test_counts_orientation_genus_through_unpool_and_filter(n):
    v, f = ellipsoid_template(n)
    v = torch.as_tensor(v, dtype=torch.float64)
    topo = mesh_topology(torch.as_tensor(f), len(v))
    gen = torch.Generator().manual_seed(n)
    for step in range(3):
        n_v, n_e, n_f = len(v), topo.edges.shape[0], topo.faces.shape[0]
        vu, fu, record = uniform_unpool(v, topo)
        assert vu.shape[0] == n_v + n_e and fu.shape[0] == 4 * n_f
        assert_closed_outward_genus0(vu.numpy(), fu.numpy())
        # Move the new vertices outward by a random amount (some stay, some spike), then filter.
        normal_dir = vu / vu.norm(dim=1, keepdim=True)
        amount = torch.zeros(len(vu), 1, dtype=vu.dtype)
        amount[n_v:] = torch.rand(n_e, 1, generator=gen, dtype=vu.dtype) * 0.05
        moved = vu + amount * normal_dir
        keep = two_sided_keep(moved, record, low=0.02, high=0.5)
        assert 0 < int(keep.sum()) < n_e  # the test exercises every filter pattern
        kv, kf, index = filter_vertices(moved, record, keep)
        assert kv.shape[0] == n_v + int(keep.sum())
        assert kf.shape[0] == 2 * kv.shape[0] - 4
        assert_closed_outward_genus0(kv.numpy(), kf.numpy())
        torch.testing.assert_close(kv, moved[index])
        v, topo = kv, mesh_topology(kf, kv.shape[0])


def test_filter_extremes_and_fraction_rule():
    v, f = ellipsoid_template(162)
    v = torch.as_tensor(v)
    topo = mesh_topology(torch.as_tensor(f), len(v))
    vu, fu, record = uniform_unpool(v, topo)
    none_kept = torch.zeros(record.parents.shape[0], dtype=torch.bool)
    kv, kf, _ = filter_vertices(vu, record, none_kept)
    torch.testing.assert_close(kv, v)
    assert torch.equal(kf, topo.faces)          # nothing kept: the coarse mesh comes back
    kv, kf, _ = filter_vertices(vu, record, ~none_kept)
    assert torch.equal(kf, fu)                  # everything kept: the unpooled mesh
    # Unmoved midpoints lie on their edge: the two-sided rule drops all of them.
    assert not bool(two_sided_keep(vu, record, 0.02, 0.5).any())
    disp = torch.zeros_like(vu)
    disp[len(v):, 0] = torch.arange(record.parents.shape[0], dtype=vu.dtype)
    keep = fraction_keep(vu + disp, disp, record, 0.3)
    assert int((~keep).sum()) == round(0.3 * record.parents.shape[0])
    assert not bool(keep[: int((~keep).sum())].any())  # the least-moved ones are the dropped ones
