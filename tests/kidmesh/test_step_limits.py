"""Limits on a stage's step: distances along the vertex normals to the mesh itself, steps bounded
by them, and steps that would turn a face over held back."""
from __future__ import annotations

import numpy as np
import torch
import trimesh

from kidmesh.model.deformation import DeformationStage
from kidmesh.model.graph import mesh_topology, vertex_normals
from kidmesh.model.step_limits import edge_face_pairs, face_normals, unfolded_displacement, wall_distances


def _mesh(m: trimesh.Trimesh) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    v = torch.tensor(np.asarray(m.vertices), dtype=torch.float32)
    f = torch.tensor(np.asarray(m.faces), dtype=torch.long)
    return v, f, vertex_normals(v, f)


def test_a_sphere_meets_itself_one_diameter_inward_and_never_outward():
    v, f, n = _mesh(trimesh.creation.icosphere(3, radius=1.0))
    inward, outward = wall_distances(v, f, n, reach=3.0)
    assert torch.allclose(inward, torch.full_like(inward, 2.0), atol=0.01)
    assert torch.equal(outward, torch.full_like(outward, 3.0))        # nothing ahead: the reach
    near, _ = wall_distances(v, f, n, reach=0.5)
    assert torch.equal(near, torch.full_like(near, 0.5))              # the far wall is beyond reach


def test_the_opposite_wall_of_a_thin_tube_and_a_neighbour_outside():
    tube = trimesh.creation.cylinder(radius=0.2, height=2.0, sections=32).subdivide()
    v, f, n = _mesh(tube)
    inward, _ = wall_distances(v, f, n, reach=0.5)
    side = (v[:, 2].abs() < 0.9) & (n[:, 2].abs() < 0.2)              # vertices on the mantle
    assert side.any() and torch.allclose(inward[side], torch.full_like(inward[side], 0.4), atol=0.01)
    # a second tube 0.3 beside it: the facing mantle vertices meet it 0.1 outward
    other = tube.copy()
    other.apply_translation([0.5, 0.0, 0.0])
    both = trimesh.util.concatenate([tube, other])
    v2, f2, n2 = _mesh(both)
    _, outward = wall_distances(v2, f2, n2, reach=0.5)
    facing = (v2[:, 0] > 0.19) & (v2[:, 0] < 0.21) & (v2[:, 1].abs() < 1e-3) & (v2[:, 2].abs() < 0.9)
    assert facing.any() and torch.allclose(outward[facing], torch.full_like(outward[facing], 0.1), atol=0.01)


def test_limits_bound_a_normal_step_and_zero_limits_stop_it():
    v, f, n = _mesh(trimesh.creation.icosphere(2, radius=1.0))
    topo = mesh_topology(f, v.shape[0])
    stage = DeformationStage(8, displacement="normal", bound=0.5, normalization="none")
    torch.nn.init.constant_(stage.head.bias, 3.0)                     # wants to step out by ~0.5
    features = torch.randn(v.shape[0], 8)
    free = stage(features, v, topo, n)
    lo, hi = torch.full((v.shape[0],), -0.1), torch.full((v.shape[0],), 0.1)
    bounded = stage(features, v, topo, n, limits=(lo, hi))
    assert (free * n).sum(dim=1).min() > 0.45
    assert torch.allclose((bounded * n).sum(dim=1), hi, atol=1e-6)
    zero = torch.zeros(v.shape[0])
    assert torch.count_nonzero(stage(features, v, topo, n, limits=(zero, zero))) == 0


def test_a_step_that_would_fold_faces_is_held_back_and_others_are_kept():
    v, f, n = _mesh(trimesh.creation.icosphere(2, radius=1.0))
    step = 0.02 * n                                                   # a small, safe breathing step
    step[0] = -1.5 * n[0]                                             # vertex 0 pushed through the sphere
    held = unfolded_displacement(v, f, step, max_turn_deg=60.0)
    turn = (face_normals(v, f) * face_normals(v + held, f)).sum(dim=1)
    assert turn.min() >= np.cos(np.radians(60.0)) - 1e-6                # no face turned past the bound
    assert held[0].norm() < 0.5 * step[0].norm()                      # the folding step was cut back
    ring = set(f[(f == 0).any(dim=1)].reshape(-1).tolist())
    far = torch.tensor([i not in ring for i in range(v.shape[0])])
    assert torch.equal(held[far], step[far])                          # vertices away from the fold keep theirs
    assert torch.equal(unfolded_displacement(v, f, 0.02 * n, 60.0), 0.02 * n)


def _edge_turn_cos(v, f):
    """cos of the turn between the two faces of every edge."""
    pairs = edge_face_pairs(f)
    n = face_normals(v, f)
    return (n[pairs[:, 0]] * n[pairs[:, 1]]).sum(dim=1)


def test_a_step_that_would_make_a_sharp_edge_is_held_back():
    v, f, n = _mesh(trimesh.creation.icosphere(2, radius=1.0))
    assert len(edge_face_pairs(f)) == 3 * len(f) // 2                 # every edge of the closed mesh once
    i = 0
    j = int(next(k for k in f[(f == 0).any(dim=1)].reshape(-1).tolist() if k != i))
    step = 0.02 * n
    step[[i, j]] = 1.0 * n[[i, j]]                                     # one edge pulled out: a thin fin
    cos_fold = np.cos(np.radians(120.0))
    assert _edge_turn_cos(v + step, f).min() < cos_fold                 # unbounded, the fin is sharper than 120
    held = unfolded_displacement(v, f, step, max_turn_deg=0.0, max_edge_fold_deg=120.0)
    assert _edge_turn_cos(v + held, f).min() >= cos_fold - 1e-6        # no edge folded past the bound
    assert held[i].norm() < 0.5 * step[i].norm()
    near = set(f[(f == i).any(dim=1) | (f == j).any(dim=1)].reshape(-1).tolist())
    far = torch.tensor([k not in near for k in range(v.shape[0])])
    assert torch.equal(held[far], step[far])                           # the rest keeps its step
    assert torch.equal(unfolded_displacement(v, f, 0.02 * n, 0.0, 120.0), 0.02 * n)
