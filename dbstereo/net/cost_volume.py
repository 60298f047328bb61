"""Group-wise correlation volume and the Channel2Disp reshape.

Built from a left pad and one static slice per disparity, then a stack: no writes into a
preallocated tensor (that exports to ScatterND), no unfold, no data-dependent shapes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def normalize_groups(x: torch.Tensor, groups: int, eps: float = 1e-6) -> torch.Tensor:
    """Unit L2 norm within each channel group, so correlation measures similarity rather than
    feature magnitude (then the group mean of products is cosine / (C/G))."""
    b, c, h, w = x.shape
    g = x.reshape(b, groups, c // groups, h, w)
    g = g / torch.sqrt((g * g).sum(dim=2, keepdim=True) + eps)
    return g.reshape(b, c, h, w)


def groupwise_correlation(left: torch.Tensor, right: torch.Tensor, groups: int, candidates: int) -> torch.Tensor:
    """C(b, g, d, y, x) = mean over the channels of group g of left(x) * right(x - d).

    Pixels with x - d < 0 see zero-padding and so correlate to 0.
    """
    b, c, h, w = left.shape
    if c % groups:
        raise ValueError(f"{c} feature channels do not split into {groups} groups")
    padded = F.pad(right, (candidates - 1, 0))
    planes = []
    for d in range(candidates):
        start = candidates - 1 - d
        shifted = padded[..., start : (None if d == 0 else -d)]
        prod = (left * shifted).reshape(b, groups, c // groups, h, w)
        planes.append(prod.mean(dim=2))
    return torch.stack(planes, dim=2)


def channel2disp(volume: torch.Tensor) -> torch.Tensor:
    """(B, G, D, H, W) -> (B, G*D, H, W): group and disparity become one channel axis."""
    b, g, d, h, w = volume.shape
    return volume.reshape(b, g * d, h, w)
