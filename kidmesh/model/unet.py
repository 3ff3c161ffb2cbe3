"""Feature extraction module (FEM): 3D residual U-Net with deep supervision.

Four encoder blocks, a bottleneck and four decoder blocks; each block is two 3x3x3 convs with
BatchNorm and ReLU plus a residual shortcut (1x1x1 conv where the channel count changes).
Max-pooling goes down, transposed convolution goes up, skips concatenate.
"""
from __future__ import annotations

import torch
from torch import nn


class ResidualBlock(nn.Module):
    """x -> ReLU(BN(conv(ReLU(BN(conv x)))) + shortcut(x))."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv3d(in_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
            nn.Conv3d(out_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm3d(out_channels))
        self.shortcut = (nn.Identity() if in_channels == out_channels else nn.Sequential(
            nn.Conv3d(in_channels, out_channels, 1, bias=False), nn.BatchNorm3d(out_channels)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.body(x) + self.shortcut(x))


class UNet(nn.Module):
    """Residual U-Net. channels: five widths, finest first (paper: 16, 32, 64, 128, 256).

    forward(image (B, 1, S, S, S)) -> (features, seg_logits):
      features: five maps coarse to fine, [bottleneck (B, c4, S/16^3), decoder (c3, S/8), (c2, S/4),
                (c1, S/2), (c0, S)], the order in which the deformation stages use them;
      seg_logits: logits (B, out_channels, ...) of the last three decoder levels (S/4, S/2, S), for deep
                  supervision.
    Every side of the input must be divisible by 16 (it need not be a cube).
    """

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 128, 256), in_channels: int = 1,
                 out_channels: int = 1) -> None:
        super().__init__()
        if len(channels) != 5:
            raise ValueError(f"FEM needs five channel widths (four levels and a bottleneck), got {channels}")
        c = list(channels)
        self.encoders = nn.ModuleList([ResidualBlock(in_channels if i == 0 else c[i - 1], c[i]) for i in range(4)])
        self.bottleneck = ResidualBlock(c[3], c[4])
        self.pool = nn.MaxPool3d(2)
        self.ups = nn.ModuleList([nn.ConvTranspose3d(c[i + 1], c[i], 2, stride=2) for i in reversed(range(4))])
        self.decoders = nn.ModuleList([ResidualBlock(2 * c[i], c[i]) for i in reversed(range(4))])
        # Deep supervision heads on decoder levels 2, 1, 0 (the last three).
        self.seg_heads = nn.ModuleList([nn.Conv3d(c[i], out_channels, 1) for i in (2, 1, 0)])
        self.channels = tuple(channels)

    def forward(self, image: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        if image.shape[-1] % 16 or image.shape[-2] % 16 or image.shape[-3] % 16:
            raise ValueError(f"FEM input size must be divisible by 16, got {tuple(image.shape[-3:])}")
        skips = []
        x = image
        for enc in self.encoders:
            x = enc(x)
            skips.append(x)
            x = self.pool(x)
        x = self.bottleneck(x)
        features = [x]
        for up, dec, skip in zip(self.ups, self.decoders, reversed(skips)):
            x = dec(torch.cat([up(x), skip], dim=1))
            features.append(x)
        seg = [head(f) for head, f in zip(self.seg_heads, features[2:])]
        return features, seg
