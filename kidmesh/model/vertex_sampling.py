"""Feature sampling module (FSM): volume features -> per-vertex feature vectors.

Per vertex, a GraphConv predicts 27 offsets (a 3x3x3 neighbourhood) around it; the FEM maps are
sampled there by trilinear `grid_sample(align_corners=True, padding_mode="border")`; a 3x3x3
kernel aggregates the 27 samples into one vector; GCN layers refine it; then a parameter-free
cosine self-attention across vertices adds global context.

Coordinates: vertices are in the normalised crop frame, n_a = 2 i_a / (S - 1) - 1 along array
axis a of the (B, C, D, H, W) maps; grid_sample wants (x, y, z) = (W, H, D), hence the flip.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from kidmesh.model.graph import GraphConv, GraphConvBlock, MeshTopology


def sample_volume(volume: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear samples of volume (C, D, H, W) at points (..., 3) in normalised (axis 0, 1, 2)
    order; returns (..., C)."""
    shape = points.shape[:-1]
    grid = points.reshape(1, -1, 1, 1, 3).flip(-1).to(volume.dtype)
    out = F.grid_sample(volume.unsqueeze(0), grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(volume.shape[0], -1).t().reshape(*shape, volume.shape[0])


def cosine_attention(f: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """g_m = sum_n A_mn f_n / sum_n A_mn with A_mn = cos(f_m, f_n), for f (N, C).

    Exact in O(N C^2) time and O(N C) memory by associativity: sum_n (u_m . u_n) f_n = u_m^T (U^T F)
    with u the unit rows; no N x N matrix is ever formed. With non-negative features (the input
    here follows a ReLU) every A_mn >= 0 and A_mm = 1, so the row normalisation is well defined."""
    u = f / f.norm(dim=1, keepdim=True).clamp(min=eps)
    numerator = u @ (u.t() @ f)
    row_sum = u @ u.sum(dim=0)
    return numerator / row_sum.clamp(min=eps).unsqueeze(1)


def cosine_attention_chunked(f: torch.Tensor, chunk: int = 1024, eps: float = 1e-8) -> torch.Tensor:
    """Reference implementation forming A one block of rows at a time (used to test the exact
    linear-time form); memory O(chunk N)."""
    u = f / f.norm(dim=1, keepdim=True).clamp(min=eps)
    rows = []
    for start in range(0, f.shape[0], chunk):
        a = u[start:start + chunk] @ u.t()
        rows.append((a @ f) / a.sum(dim=1, keepdim=True).clamp(min=eps))
    return torch.cat(rows, dim=0)


class MultiheadVertexAttention(nn.Module):
    """The released code's learned multi-head self-attention across vertices (option)."""

    def __init__(self, channels: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        n, c = f.shape
        q, k, v = self.qkv(f).reshape(n, 3, self.heads, c // self.heads).permute(1, 2, 0, 3)
        return self.out(F.scaled_dot_product_attention(q, k, v).permute(1, 0, 2).reshape(n, c))


def grid_offsets(spacing: float) -> torch.Tensor:
    """(27, 3) offsets of a 3x3x3 grid with the given spacing (normalised units)."""
    r = torch.tensor([-1.0, 0.0, 1.0]) * spacing
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(27, 3)


class VertexSampling(nn.Module):
    """Samples the FEM maps of one deformation stage at the current vertices.

    forward(maps: list of (C_l, D_l, H_l, W_l), vertices (V, 3), topo) -> features (V, C) with
    C = sum of C_l. `sizes` are the spatial sizes of the maps (for the grid spacing)."""

    def __init__(self, channels: int, sizes: list[int], neighbourhood: str = "learned", offset_init: str = "grid",
                 grid_spacing_voxels: float = 1.0, gcn_layers: int = 2, attention: str = "cosine",
                 attention_heads: int = 8) -> None:
        super().__init__()
        self.neighbourhood = neighbourhood
        self.n_points = 1 if neighbourhood == "none" else 27
        # One voxel of the finest map this stage samples, in normalised units.
        spacing = grid_spacing_voxels * 2.0 / (max(sizes) - 1)
        base = grid_offsets(spacing) if offset_init == "grid" or neighbourhood == "fixed_grid" else torch.zeros(27, 3)
        self.register_buffer("base_offsets", base, persistent=False)
        if neighbourhood == "learned":
            self.offset_conv = GraphConv(channels + 3, channels)
            self.offset_head = nn.Linear(channels, 27 * 3)
            nn.init.zeros_(self.offset_head.weight)
            nn.init.zeros_(self.offset_head.bias)
            self.offset_scale = spacing
        if self.n_points == 27:
            self.aggregate = nn.Conv3d(channels, channels, kernel_size=3)
        else:
            self.aggregate = nn.Linear(channels, channels)
        self.gcn = nn.ModuleList([GraphConvBlock(channels, channels) for _ in range(gcn_layers)])
        self.attention = attention
        if attention == "multihead":
            self.mha = MultiheadVertexAttention(channels, attention_heads)

    def sample(self, maps: list[torch.Tensor], points: torch.Tensor) -> torch.Tensor:
        return torch.cat([sample_volume(m, points) for m in maps], dim=-1)

    def forward(self, maps: list[torch.Tensor], vertices: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
        n = vertices.shape[0]
        if self.n_points == 1:
            x = torch.relu(self.aggregate(self.sample(maps, vertices)))
        else:
            offsets = self.base_offsets.unsqueeze(0).expand(n, 27, 3)
            if self.neighbourhood == "learned":
                centre = self.sample(maps, vertices)
                h = torch.relu(self.offset_conv(torch.cat([centre, vertices], dim=1), topo))
                offsets = offsets + self.offset_scale * self.offset_head(h).reshape(n, 27, 3)
            samples = self.sample(maps, vertices.unsqueeze(1) + offsets)                  # (V, 27, C)
            cube = samples.permute(0, 2, 1).reshape(n, -1, 3, 3, 3)
            x = torch.relu(self.aggregate(cube).reshape(n, -1))
        for layer in self.gcn:
            x = layer(x, topo)
        if self.attention == "cosine":
            x = x + cosine_attention(x)
        elif self.attention == "multihead":
            x = x + self.mha(x)
        return x
