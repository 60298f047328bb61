"""Conv + BatchNorm + activation, the building brick every stage shares."""

from __future__ import annotations

import torch
from torch import nn


def channel_softmax(x: torch.Tensor) -> torch.Tensor:
    """Softmax over axis 1 of NCHW. In the exported graph it is written out as exp(x - max) /
    sum: onnxruntime's Softmax over a non-last axis transposes around a slow kernel (about 10x
    slower at (1, 9, 480, 640)); the written-out form computes the same numbers."""
    if torch.compiler.is_exporting():
        e = torch.exp(x - x.amax(dim=1, keepdim=True))
        return e / e.sum(dim=1, keepdim=True)
    return torch.softmax(x, dim=1)


class ConvBNAct(nn.Sequential):
    """Conv2d (no bias) -> BatchNorm -> ReLU6 (or no activation). Indexed like torchvision's."""

    def __init__(
        self,
        cin: int,
        cout: int,
        kernel: int = 3,
        stride: int = 1,
        groups: int = 1,
        act: bool = True,
    ) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if act:
            layers.append(nn.ReLU6(inplace=True))
        super().__init__(*layers)


class SeparableConvBNAct(nn.Sequential):
    """Depthwise 3x3 (BatchNorm, no activation) then pointwise 1x1 -> BatchNorm -> ReLU6 (or
    none): a 3x3 ConvBNAct's receptive field for 1/9 + 1/cout of its multiply-adds (the
    feature head's 3x3 convs were 39 % of tiny's per-view network on CPU)."""

    def __init__(self, cin: int, cout: int, act: bool = True) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cin, 3, 1, 1, groups=cin, bias=False),
            nn.BatchNorm2d(cin),
            nn.Conv2d(cin, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if act:
            layers.append(nn.ReLU6(inplace=True))
        super().__init__(*layers)


def fuse_conv(cin: int, cout: int, head: str, act: bool = True) -> nn.Module:
    """The feature head's 3x3 fusion conv, by the config's ``feature_head``: "dense" (ConvBNAct)
    or "separable" (SeparableConvBNAct)."""
    if head == "dense":
        return ConvBNAct(cin, cout, act=act)
    if head == "separable":
        return SeparableConvBNAct(cin, cout, act=act)
    raise ValueError(f"feature_head is 'dense' or 'separable', not {head!r}")
