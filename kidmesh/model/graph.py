"""Sparse mesh-graph operations: edge lists from faces and a GraphConv layer.

Everything is an index list (no dense N x N adjacency): aggregation over one-ring neighbours
is one `index_add_` over the directed edge list, so memory and time are O(V + E).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class MeshTopology:
    """Connectivity of one closed triangle mesh (all long tensors on the mesh's device).

    faces: (F, 3) vertex indices, counter-clockwise seen from outside.
    edges: (E, 2) unique undirected edges, edges[:, 0] < edges[:, 1].
    face_edges: (F, 3) index into `edges` of face edge (v0,v1), (v1,v2), (v2,v0).
    edge_faces: (E, 2) the two faces incident to each edge (closed manifold meshes only).
    src, dst: (2E,) directed edges in both directions, for neighbour aggregation.
    degree: (V,) float number of neighbours of each vertex.
    """

    n_vertices: int
    faces: torch.Tensor
    edges: torch.Tensor
    face_edges: torch.Tensor
    edge_faces: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    degree: torch.Tensor


def mesh_topology(faces: torch.Tensor, n_vertices: int) -> MeshTopology:
    """Build the edge structures of a closed, manifold triangle mesh from its faces (F, 3).

    Raises ValueError if an edge is not shared by exactly two faces (not closed/manifold)."""
    faces = faces.long()
    f_count = faces.shape[0]
    a = faces[:, [0, 1, 2]].reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    key = lo * n_vertices + hi
    unique_key, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    if bool((counts != 2).any()):
        raise ValueError(f"mesh is not a closed 2-manifold: {int((counts != 2).sum())} edges are not "
                         "shared by exactly two faces")
    edges = torch.stack([unique_key // n_vertices, unique_key % n_vertices], dim=1)
    face_edges = inverse.reshape(f_count, 3)
    face_of_slot = torch.arange(f_count, device=faces.device).repeat_interleave(3)
    order = torch.argsort(inverse, stable=True)
    edge_faces = face_of_slot[order].reshape(-1, 2)
    src = torch.cat([edges[:, 0], edges[:, 1]])
    dst = torch.cat([edges[:, 1], edges[:, 0]])
    degree = torch.zeros(n_vertices, device=faces.device).index_add_(
        0, dst, torch.ones_like(dst, dtype=torch.float32))
    return MeshTopology(n_vertices, faces, edges, face_edges, edge_faces, src, dst, degree)


def neighbour_mean(x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    """Mean of each vertex's one-ring neighbours' rows of x (V, C) -> (V, C)."""
    summed = torch.zeros_like(x).index_add_(0, topo.dst, x[topo.src])
    return summed / topo.degree.clamp(min=1.0).unsqueeze(1).to(x.dtype)


class GraphConv(nn.Module):
    """y_i = W0 x_i + W1 mean_{j in N(i)} x_j + b (degree-normalised, so the layer behaves the
    same at every mesh resolution and vertex valence)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.self_linear = nn.Linear(in_channels, out_channels)
        self.neighbour_linear = nn.Linear(in_channels, out_channels, bias=False)

    def forward(self, x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
        return self.self_linear(x) + self.neighbour_linear(neighbour_mean(x, topo))


class GraphConvBlock(nn.Module):
    """GraphConv -> BatchNorm over the vertices of the mesh -> ReLU.

    The normalisation statistics are always the current mesh's own (track_running_stats=False),
    in training and at inference alike: a graph layer's batch is the vertex set of one mesh, and
    running averages over meshes of different sizes and positions make the evaluated network
    deform differently from the trained one."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = GraphConv(in_channels, out_channels)
        self.norm = nn.BatchNorm1d(out_channels, track_running_stats=False)

    def forward(self, x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
        return torch.relu(self.norm(self.conv(x, topo)))


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (V, 3) of a mesh with outward CCW faces."""
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = torch.cross(v1 - v0, v2 - v0, dim=1)
    normals = torch.zeros_like(vertices)
    for k in range(3):
        normals = normals.index_add(0, faces[:, k], fn)
    return normals / normals.norm(dim=1, keepdim=True).clamp(min=1e-12)
