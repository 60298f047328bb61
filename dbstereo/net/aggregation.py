"""Bidirectional Geometry Aggregation (BGA): an encoder-decoder of 2D convolutions over the
Channel2Disp volume, alternating spatial (3x3, within each plane) and disparity (1x1, across
all fused group/disparity channels at one pixel) aggregation.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .attention import SpatialAttention
from .layers import ConvBNAct


class SpatialAggregation(nn.Module):
    """Depthwise 3x3: context inside each channel plane, which enforces local smoothness."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = ConvBNAct(channels, channels, kernel=3, groups=channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class DisparityAggregation(nn.Module):
    """1x1 MLP across every fused channel at one pixel: a global view over the disparities."""

    def __init__(self, channels: int, expansion: int) -> None:
        super().__init__()
        hidden = channels * expansion
        self.mlp = nn.Sequential(
            ConvBNAct(channels, hidden, kernel=1),
            nn.Conv2d(hidden, channels, 1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)


class BGABlock(nn.Module):
    """x + DisparityAggregation(SpatialAggregation(x))."""

    def __init__(self, channels: int, expansion: int) -> None:
        super().__init__()
        self.spatial = SpatialAggregation(channels)
        self.disparity = DisparityAggregation(channels, expansion)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.disparity(self.spatial(x))


def _stage(channels: int, blocks: int, expansion: int) -> nn.Sequential:
    return nn.Sequential(*[BGABlock(channels, expansion) for _ in range(blocks)])


class BGAAggregation(nn.Module):
    """Encoder at 1/4, 1/8, 1/16 (each scale modulated by spatial attention from the left
    features), decoder back to 1/4, head to D disparity logits."""

    def __init__(
        self,
        in_channels: int,
        candidates: int,
        channels: tuple[int, int, int],
        blocks: tuple[int, int, int],
        expansion: int,
        feature_channels: tuple[int, int, int],
    ) -> None:
        super().__init__()
        c0, c1, c2 = channels
        n0, n1, n2 = blocks
        f4, f8, f16 = feature_channels
        self.stem = ConvBNAct(in_channels, c0, kernel=1)
        self.enc0 = _stage(c0, n0, expansion)
        self.att0 = SpatialAttention(f4, c0)
        self.down1 = ConvBNAct(c0, c1, kernel=3, stride=2)
        self.enc1 = _stage(c1, n1, expansion)
        self.att1 = SpatialAttention(f8, c1)
        self.down2 = ConvBNAct(c1, c2, kernel=3, stride=2)
        self.enc2 = _stage(c2, n2, expansion)
        self.att2 = SpatialAttention(f16, c2)
        self.lat1 = ConvBNAct(c2, c1, kernel=1)
        self.dec1 = _stage(c1, max(1, n1 // 2), expansion)
        self.lat0 = ConvBNAct(c1, c0, kernel=1)
        self.dec0 = _stage(c0, max(1, n0 // 2), expansion)
        self.head = nn.Conv2d(c0, candidates, 3, padding=1)

    def forward(self, volume: torch.Tensor, f4: torch.Tensor, f8: torch.Tensor, f16: torch.Tensor) -> torch.Tensor:
        x0 = self.att0(self.enc0(self.stem(volume)), f4)
        x1 = self.att1(self.enc1(self.down1(x0)), f8)
        x2 = self.att2(self.enc2(self.down2(x1)), f16)
        y1 = self.dec1(x1 + F.interpolate(self.lat1(x2), size=x1.shape[-2:], mode="bilinear", align_corners=False))
        y0 = self.dec0(x0 + F.interpolate(self.lat0(y1), size=x0.shape[-2:], mode="bilinear", align_corners=False))
        return self.head(y0)
