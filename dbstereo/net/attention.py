"""Spatial attention: left-image features gate the cost at the matching scale, so edges and
flat regions are aggregated differently (guided cost excitation)."""

from __future__ import annotations

import torch
from torch import nn

from .layers import ConvBNAct


class SpatialAttention(nn.Module):
    def __init__(self, feature_channels: int, cost_channels: int) -> None:
        super().__init__()
        self.gate = nn.Sequential(
            ConvBNAct(feature_channels, max(16, feature_channels // 2), kernel=3),
            nn.Conv2d(max(16, feature_channels // 2), cost_channels, 1),
        )

    def forward(self, cost: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        return cost * torch.sigmoid(self.gate(features))
