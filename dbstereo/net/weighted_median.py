"""The guided stage's image-guided weighted medians in torch, as the stage graphs export them
(runtime/weighted_median.py says why, defines the function and runs it natively).

No sort: each sample's weight of the samples at most as large is a masked sum over the samples
(LessOrEqual, Mul, ReduceSum), and the answer the least sample whose sum reaches half the
total (Where, Min): S such sums over S planes, plain elementwise ops for any provider; the
pixels whose samples span less than the minimum range keep their value (one Where).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..runtime.guided_settings import (
    WEIGHTED_MEDIAN_MIN_RANGE,
    WEIGHTED_MEDIAN_OFFSETS,
    WEIGHTED_MEDIAN_RADIUS,
    weight_scale,
)


def samples(x: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) -> (B, S, H, W): x at each sample's offset, borders replicated."""
    r, h, w = WEIGHTED_MEDIAN_RADIUS, x.shape[-2], x.shape[-1]
    padded = F.pad(x, (r, r, r, r), mode="replicate")
    return torch.cat([padded[:, :, r + dy:r + dy + h, r + dx:r + dx + w] for dy, dx in WEIGHTED_MEDIAN_OFFSETS], dim=1)


def sample_weights(guide: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, 1, H, W) grey guide -> (B, S, H, W) each sample's weight, (1 - c d^2)^16 clamped at 0
    (``weight_scale``): once per pair, for every pass."""
    weights = (1.0 - (samples(guide) - guide) ** 2 * weight_scale(sigma)).clamp(min=0.0)
    for _ in range(4):
        weights = weights * weights
    return weights


def weighted_median(disp: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) disparity and its samples' weights -> one pass of the weighted median."""
    values = samples(disp)
    half = weights.sum(dim=1, keepdim=True) * 0.5
    top = values.amax(dim=1, keepdim=True)
    best = top  # the largest sample always reaches half
    for q in range(values.shape[1]):
        v = values[:, q:q + 1]
        below = (weights * (values <= v).to(weights.dtype)).sum(dim=1, keepdim=True)
        best = torch.where(below >= half, torch.minimum(best, v), best)
    return torch.where(top - values.amin(dim=1, keepdim=True) >= WEIGHTED_MEDIAN_MIN_RANGE, best, disp)


class WeightedMedian(nn.Module):
    def __init__(self, passes: int, sigma: float) -> None:
        super().__init__()
        if passes < 0 or sigma <= 0:
            raise ValueError("weighted median passes >= 0 and a sigma > 0")
        self.passes, self.sigma = passes, sigma

    def forward(self, disp: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) disparity, (B, 1, H, W) grey guide -> the disparity after the passes."""
        if not self.passes:
            return disp
        weights = sample_weights(guide, self.sigma)
        for _ in range(self.passes):
            disp = weighted_median(disp, weights)
        return disp
