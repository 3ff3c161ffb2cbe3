"""Mesh deformation module (MDM): one displacement-estimation (DE) stage.

Three GraphConv + BN + ReLU layers on [vertex features, vertex coordinates] and a linear head to
(dx, dy, dz). The head starts at zero, so an untrained stage leaves the mesh where it is.
"""
from __future__ import annotations

import torch
from torch import nn

from kidmesh.model.graph import GraphConvBlock, MeshTopology


class DeformationStage(nn.Module):
    """forward(features (V, C), vertices (V, 3), topo) -> displacement (V, 3), normalised units."""

    def __init__(self, channels: int, layers: int = 3) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([GraphConvBlock(channels + 3 if i == 0 else channels, channels)
                                     for i in range(layers)])
        self.head = nn.Linear(channels, 3)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, features: torch.Tensor, vertices: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
        x = torch.cat([features, vertices], dim=1)
        for block in self.blocks:
            x = block(x, topo)
        return self.head(x)
