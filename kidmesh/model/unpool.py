"""Vertex upsampling (VU): uniform unpool and the vertex filter.

Uniform unpool puts a new vertex at the midpoint of every edge and splits each face into four
with the parent's winding, so a closed, outward-oriented genus-0 mesh stays one.

The vertex filter runs after the next deformation stage has moved the new vertices. It drops
new vertices that barely left their parent edge (they add nothing that the coarse edge did not
already represent) or that left it by too much (spikes), and merges the faces around a
dropped vertex back: each coarse face is re-triangulated from the pattern of its kept edge
midpoints (none kept: the coarse face; one: bisection; two: three triangles, shorter diagonal;
three: the four unpooled faces). Because a midpoint is kept or dropped for both faces of its
edge at once, the result is conforming, closed, consistently oriented and of the same genus;
no convex hull is ever used.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from kidmesh.model.graph import MeshTopology


@dataclass(frozen=True)
class UnpoolRecord:
    """What the vertex filter needs to undo part of one unpool.

    n_coarse: number of vertices before unpooling (they keep indices 0..n_coarse-1).
    coarse_faces: (F, 3) faces before unpooling.
    face_edges: (F, 3) edge index (= new vertex n_coarse + e) of face edges (v0v1, v1v2, v2v0).
    parents: (E, 2) the two coarse vertices of the edge each new vertex was born on.
    """

    n_coarse: int
    coarse_faces: torch.Tensor
    face_edges: torch.Tensor
    parents: torch.Tensor


def uniform_unpool(vertices: torch.Tensor, topo: MeshTopology) -> tuple[torch.Tensor, torch.Tensor, UnpoolRecord]:
    """Split every face into four. vertices (V, 3) -> (V + E, 3), faces (4F, 3)."""
    n = vertices.shape[0]
    mid = 0.5 * (vertices[topo.edges[:, 0]] + vertices[topo.edges[:, 1]])
    new_vertices = torch.cat([vertices, mid], dim=0)
    a, b, c = topo.faces[:, 0], topo.faces[:, 1], topo.faces[:, 2]
    m_ab, m_bc, m_ca = (n + topo.face_edges[:, k] for k in range(3))
    faces = torch.cat([torch.stack(t, dim=1) for t in
                       ((a, m_ab, m_ca), (m_ab, b, m_bc), (m_ca, m_bc, c), (m_ab, m_bc, m_ca))], dim=0)
    return new_vertices, faces, UnpoolRecord(n, topo.faces, topo.face_edges, topo.edges)


def unpool_features(features: torch.Tensor, record: UnpoolRecord) -> torch.Tensor:
    """Carry per-vertex features (V, C) through an unpool: new vertices get their parents' mean."""
    return torch.cat([features, 0.5 * (features[record.parents[:, 0]] + features[record.parents[:, 1]])])


def edge_deviation(vertices: torch.Tensor, record: UnpoolRecord) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance of each new vertex from the midpoint of its (moved) parent edge, and that edge's
    length, both (E,) in the units of `vertices` (V + E, 3)."""
    pa, pb = vertices[record.parents[:, 0]], vertices[record.parents[:, 1]]
    new = vertices[record.n_coarse:]
    return (new - 0.5 * (pa + pb)).norm(dim=1), (pa - pb).norm(dim=1)


def two_sided_keep(vertices: torch.Tensor, record: UnpoolRecord, low: float, high: float) -> torch.Tensor:
    """Keep a new vertex iff low * L < deviation <= high * L, L its parent edge length."""
    deviation, length = edge_deviation(vertices.detach(), record)
    return (deviation > low * length) & (deviation <= high * length)


def fraction_keep(vertices: torch.Tensor, displacement: torch.Tensor, record: UnpoolRecord,
                  fraction: float) -> torch.Tensor:
    """The released code's rule: drop the `fraction` of new vertices whose own displacement
    (V + E, 3) was smallest; keep the rest."""
    moved = displacement.detach()[record.n_coarse:].norm(dim=1)
    n_drop = int(round(fraction * moved.shape[0]))
    keep = torch.ones_like(moved, dtype=torch.bool)
    if n_drop > 0:
        keep[torch.argsort(moved, stable=True)[:n_drop]] = False
    return keep


def _rotate(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Row-wise cyclic shift: out[i, j] = x[i, (j + shift[i]) % 3]."""
    idx = (torch.arange(3, device=x.device).unsqueeze(0) + shift.unsqueeze(1)) % 3
    return torch.gather(x, 1, idx)


def filter_vertices(vertices: torch.Tensor, record: UnpoolRecord, keep: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Drop the new vertices with keep == False and re-triangulate the coarse faces around them.

    vertices: (V + E, 3) after deformation; keep: (E,) bool.
    Returns kept vertices (V + K, 3), faces (F', 3) (F' = 2 (V + K) - 4 on a genus-0 mesh) and
    `index` (V + K,) of the kept rows in `vertices` (to carry features along)."""
    n, device = record.n_coarse, vertices.device
    keep_all = torch.cat([torch.ones(n, dtype=torch.bool, device=device), keep])
    index = torch.nonzero(keep_all).squeeze(1)
    remap = torch.full((keep_all.shape[0],), -1, dtype=torch.long, device=device)
    remap[index] = torch.arange(index.shape[0], device=device)

    corners = record.coarse_faces
    mids = n + record.face_edges
    kept_edge = keep[record.face_edges]                                    # (F, 3)
    n_kept = kept_edge.sum(dim=1)
    out = []
    zero = n_kept == 0
    out.append(corners[zero])
    full = n_kept == 3
    if bool(full.any()):
        a, b, c = corners[full].unbind(1)
        m0, m1, m2 = mids[full].unbind(1)
        out += [torch.stack(t, 1) for t in ((a, m0, m2), (m0, b, m1), (m2, m1, c), (m0, m1, m2))]
    one = n_kept == 1
    if bool(one.any()):
        shift = torch.argmax(kept_edge[one].int(), dim=1)                  # kept edge -> edge 0
        a, b, c = _rotate(corners[one], shift).unbind(1)
        m0 = _rotate(mids[one], shift)[:, 0]
        out += [torch.stack((a, m0, c), 1), torch.stack((m0, b, c), 1)]
    two = n_kept == 2
    if bool(two.any()):
        shift = torch.argmin(kept_edge[two].int(), dim=1)                  # dropped edge -> edge 0
        a, b, c = _rotate(corners[two], shift).unbind(1)
        m = _rotate(mids[two], shift)
        m1, m2 = m[:, 1], m[:, 2]
        # Quad a, b, m1, m2 (plus corner triangle m2, m1, c): cut along its shorter diagonal.
        d_am1 = (vertices[a] - vertices[m1]).norm(dim=1)
        d_bm2 = (vertices[b] - vertices[m2]).norm(dim=1)
        use_a = (d_am1 <= d_bm2).unsqueeze(1)
        t1 = torch.where(use_a, torch.stack((a, b, m1), 1), torch.stack((a, b, m2), 1))
        t2 = torch.where(use_a, torch.stack((a, m1, m2), 1), torch.stack((b, m1, m2), 1))
        out += [t1, t2, torch.stack((m2, m1, c), 1)]
    faces = remap[torch.cat(out, dim=0)]
    return vertices[index], faces, index

