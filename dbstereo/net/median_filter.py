"""The guided stage's last steps in torch: ``passes`` 5x5 medians of the disparity, borders
replicated, and the flat pixels' half-resolution median (runtime/median_filter.py says why; the
two select the same value at every pixel, and resample the same way).

The median of each window is found by forgetful selection over its 25 shifted copies: keep 14,
drop the smallest and the largest, take in the next, until three are left, whose median it is.
Only Min and Max: ONNX has no Median op, the exporter does not translate ``torch.median``, and
TopK over the copies took onnxruntime's CPU provider 436 ms a pass at 640x480 against 43 ms
for this (one run, 2 threads).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..runtime.median_filter import MEDIAN_WINDOW


def _without_extremes(values: list[torch.Tensor]) -> list[torch.Tensor]:
    """The values less their elementwise smallest and largest (one bubble pass each way)."""
    xs = list(values)
    for i in range(len(xs) - 1):  # the largest to the end
        xs[i], xs[i + 1] = torch.minimum(xs[i], xs[i + 1]), torch.maximum(xs[i], xs[i + 1])
    for i in range(len(xs) - 2, 0, -1):  # the smallest to the front
        xs[i - 1], xs[i] = torch.minimum(xs[i - 1], xs[i]), torch.maximum(xs[i - 1], xs[i])
    return xs[1:-1]


def window_median(disp: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) -> the median of each pixel's 5x5 window, borders replicated."""
    k, r = MEDIAN_WINDOW, MEDIAN_WINDOW // 2
    h, w = disp.shape[-2:]
    padded = F.pad(disp, (r, r, r, r), mode="replicate")
    copies = [padded[:, :, i:i + h, j:j + w] for i in range(k) for j in range(k)]
    keep = len(copies) // 2 + 2
    pool, rest = copies[:keep], copies[keep:]
    for value in rest:
        pool = _without_extremes(pool) + [value]
    a, b, c = pool
    return torch.maximum(torch.minimum(a, b), torch.minimum(torch.maximum(a, b), c))


class MedianFilter(nn.Module):
    def __init__(self, passes: int) -> None:
        super().__init__()
        if passes < 0:
            raise ValueError("median passes >= 0")
        self.passes = passes

    def forward(self, disp: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) -> the same after the passes."""
        for _ in range(self.passes):
            disp = window_median(disp)
        return disp


def half_resolution_median(disp: torch.Tensor, passes: int) -> torch.Tensor:
    """(B, 1, H, W), H and W even -> ``passes`` 5x5 medians of its 2x2 means, bilinearly
    upsampled back (half-pixel centres, borders replicated: OpenCV's INTER_LINEAR)."""
    small = F.avg_pool2d(disp, 2)
    for _ in range(passes):
        small = window_median(small)
    return F.interpolate(small, size=disp.shape[-2:], mode="bilinear", align_corners=False)


class FlatMedian(nn.Module):
    def __init__(self, passes: int) -> None:
        super().__init__()
        if passes < 0:
            raise ValueError("flat median passes >= 0")
        self.passes = passes

    def forward(self, disp: torch.Tensor, textured: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) disparity and texture mask -> the flat pixels from the half-resolution
        median, the textured ones as they are."""
        if not self.passes:
            return disp
        return torch.where(textured, disp, half_resolution_median(disp, self.passes))
