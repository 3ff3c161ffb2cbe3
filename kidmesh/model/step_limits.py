"""Limits on a deformation stage's step: no wall through another, no face turned over.

Walls (`wall_distances`). For a step along the vertex normal (`ModelConfig.displacement: normal`), the first crossing of
the mesh itself ahead of a vertex, inward (-n) and outward (+n), is where its step would make the
surface pass through another part of it: the opposite wall of a thin tube, a neighbouring calyx.
Bounding each step by a fraction below one half of that distance keeps two walls moving toward
each other from crossing (`ModelConfig.wall_step_fraction`).

Rays are tested only against the faces near the vertex (a KD-tree on face centres), with the
Moller-Trumbore ray-triangle test; the faces around the vertex itself are skipped.

Folds (`unfolded_displacement`). Vertices stepping differently turn the faces between them; a
face turned by more than `ModelConfig.max_face_turn_deg` is a fold on its way to a
self-intersection, so the step of its corners is halved until no face turns that far (at most
FOLD_HALVINGS times, then those corners do not move). That bounds each face against its own
start, not against its neighbour: two faces on an edge may each turn within the bound and still
meet at a sharp fold, and steps add up over a stage's steps. `ModelConfig.max_edge_fold_deg` bounds
the turn between the two faces of every edge after the step instead (an edge already sharper may
not get sharper), the same way.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from foundation.geometry import edge_face_pairs as face_pairs_of_edges

# Hits closer than this (in the mesh's units, relative to the mean edge) are the vertex's own faces.
SELF_HIT_EDGES = 1e-3
PAIR_CHUNK = 2_000_000
FOLD_HALVINGS = 6


def _ray_hits(origins: np.ndarray, directions: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray,
              eps: float) -> np.ndarray:
    """Distance t > eps along each ray (P, 3) to its paired triangle (P, 3 corners), inf if none."""
    e1, e2 = b - a, c - a
    p = np.cross(directions, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origins - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = np.einsum("ij,ij->i", directions, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > eps)
    return np.where(hit, t, np.inf)


def wall_distances(vertices: torch.Tensor, faces: torch.Tensor, normals: torch.Tensor,
                   reach: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(inward (V,), outward (V,)): distance from each vertex (V, 3) along -normal and +normal to
    the first face of the mesh (F, 3) it meets, in the units of `vertices`, at most `reach`
    (also where nothing is met). No gradient flows through it."""
    v = vertices.detach().cpu().double().numpy()
    f = faces.detach().cpu().numpy().astype(np.int64)
    n = normals.detach().cpu().double().numpy()
    tri = v[f]                                                    # (F, 3, 3)
    centres = tri.mean(axis=1)
    spread = float(np.linalg.norm(tri - centres[:, None], axis=2).max()) if len(f) else 0.0
    edge = float(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1).mean()) if len(f) else 1.0
    # every (vertex, face) pair within reach, as arrays (no per-vertex Python lists)
    near = cKDTree(v).sparse_distance_matrix(cKDTree(centres), reach + spread, output_type="ndarray")
    rows, cols = near["i"].astype(np.int64), near["j"].astype(np.int64)
    own = (f[cols] == rows[:, None]).any(axis=1)                 # the vertex's own faces
    rows, cols = rows[~own], cols[~own]
    result = []
    for sign in (-1.0, 1.0):
        best = np.full(len(v), float(reach))
        for start in range(0, len(rows), PAIR_CHUNK):
            r, c = rows[start:start + PAIR_CHUNK], cols[start:start + PAIR_CHUNK]
            t = _ray_hits(v[r], sign * n[r], tri[c, 0], tri[c, 1], tri[c, 2], SELF_HIT_EDGES * edge)
            np.minimum.at(best, r, np.minimum(t, reach))
        result.append(torch.as_tensor(best, dtype=vertices.dtype, device=vertices.device))
    return result[0], result[1]


def face_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unit normals (F, 3) of the faces (F, 3) of a mesh (V, 3)."""
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    n = torch.cross(v1 - v0, v2 - v0, dim=1)
    return n / n.norm(dim=1, keepdim=True).clamp(min=1e-12)


def edge_face_pairs(faces: torch.Tensor) -> torch.Tensor:
    """(E, 2) the two faces of every edge of a mesh (F, 3) that has exactly two
    (`foundation.geometry.edge_face_pairs`)."""
    pairs, _ = face_pairs_of_edges(faces.detach().cpu().numpy())
    return torch.as_tensor(pairs, device=faces.device)


def unfolded_displacement(vertices: torch.Tensor, faces: torch.Tensor, displacement: torch.Tensor,
                          max_turn_deg: float, max_edge_fold_deg: float = 0.0) -> torch.Tensor:
    """The displacement (V, 3) with the step of every corner of a face that would turn by more
    than `max_turn_deg` (0: no such bound) halved, and of both faces of an edge whose normals
    would then turn against each other by more than `max_edge_fold_deg` (0: no such bound) and
    by more than before the step; repeatedly (FOLD_HALVINGS times at most, then zero there).
    The scale is chosen without gradient; the gradient flows through the kept displacement."""
    with torch.no_grad():
        before = face_normals(vertices, faces)
        cos_max = float(np.cos(np.radians(max_turn_deg))) if max_turn_deg else -2.0
        if max_edge_fold_deg:
            pairs = edge_face_pairs(faces)
            cos_fold = float(np.cos(np.radians(max_edge_fold_deg)))
            cos_before = (before[pairs[:, 0]] * before[pairs[:, 1]]).sum(dim=1)
        scale = torch.ones(vertices.shape[0], dtype=vertices.dtype, device=vertices.device)
        for attempt in range(FOLD_HALVINGS + 1):
            after = face_normals(vertices + scale.unsqueeze(1) * displacement, faces)
            turned = (before * after).sum(dim=1) < cos_max
            if max_edge_fold_deg:
                cos_after = (after[pairs[:, 0]] * after[pairs[:, 1]]).sum(dim=1)
                sharp = (cos_after < cos_fold) & (cos_after < cos_before - 1e-9)
                turned[pairs[sharp].reshape(-1)] = True
            if not turned.any():
                break
            corners = torch.unique(faces[turned].reshape(-1))
            scale[corners] = 0.0 if attempt == FOLD_HALVINGS - 1 else scale[corners] * 0.5
    return scale.unsqueeze(1) * displacement
