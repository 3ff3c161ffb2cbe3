"""Mesh deformation module (MDM): one displacement-estimation (DE) stage.

Three GraphConv + BN + ReLU layers on [vertex features, vertex coordinates] and a linear head.
The head starts at zero, so an untrained stage leaves the mesh where it is.

Two displacements (`ModelConfig.displacement`):
    free    the head gives (dx, dy, dz) from [features, coordinates] (paper)
    normal  the head gives one scalar h per vertex from the features alone; the vertex moves by
            bound tanh(h) along the unit normal of the mesh it was given (ours): a stage can then
            express a sub-voxel correction across the surface and nothing larger, slides no vertex
            along it, and sees neither where the vertex is in the crop nor which way it faces,
            so what it learns is a rule that holds anywhere.
Extra per-vertex inputs (the normal profile of `kidmesh.model.kidmesh_net`) follow the features.
normalization "none" (ours) drops the BatchNorm (`ModelConfig.de_normalization`).
"""
from __future__ import annotations

import torch
from torch import nn

from kidmesh.model.graph import GraphConv, GraphConvBlock, MeshTopology


class PlainGraphConvBlock(nn.Module):
    """GraphConv -> ReLU, with no normalisation: each vertex's output depends on its one-ring only."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = GraphConv(in_channels, out_channels)

    def forward(self, x: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
        return torch.relu(self.conv(x, topo))


class DeformationStage(nn.Module):
    """forward(features (V, C), vertices (V, 3), topo, normals (V, 3) | None, extra (V, X) | None,
    limits ((V,), (V,)) | None) -> displacement (V, 3), normalised units. bound: the largest step
    (normalised units) of the "normal" displacement; limits: the lowest and highest signed step
    along the normal of each vertex (`kidmesh.model.step_limits`)."""

    def __init__(self, channels: int, layers: int = 3, displacement: str = "free", bound: float = 1.0,
                 extra_channels: int = 0, normalization: str = "batch") -> None:
        super().__init__()
        self.displacement = displacement
        self.bound = float(bound)
        inputs = channels + extra_channels + (0 if displacement == "normal" else 3)
        block = GraphConvBlock if normalization == "batch" else PlainGraphConvBlock
        self.blocks = nn.ModuleList([block(inputs if i == 0 else channels, channels) for i in range(layers)])
        self.head = nn.Linear(channels, 1 if displacement == "normal" else 3)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def moves_nothing(self) -> bool:
        """Whether the head is zero, so that every displacement is exactly zero."""
        return not (self.head.weight.any() or self.head.bias.any())

    def forward(self, features: torch.Tensor, vertices: torch.Tensor, topo: MeshTopology,
                normals: torch.Tensor | None = None, extra: torch.Tensor | None = None,
                limits: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        parts = [features] + ([extra] if extra is not None else [])
        if self.displacement == "normal":
            if normals is None:
                raise ValueError("a stage with displacement 'normal' needs the vertex normals")
        else:
            parts.append(vertices)
        x = torch.cat(parts, dim=1)
        for block in self.blocks:
            x = block(x, topo)
        if self.displacement == "normal":
            step = self.bound * torch.tanh(self.head(x))
            if limits is not None:      # (lowest, highest) signed step (V,) along the normal
                step = torch.clamp(step, limits[0].unsqueeze(1), limits[1].unsqueeze(1))
            return step * normals
        return self.head(x)
