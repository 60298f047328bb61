"""The guided stage's last step in torch: ``passes`` 5x5 medians of the disparity, borders
replicated (runtime/median_filter.py says why; the two select the same value at every pixel).

The median is the 13th largest of the 25 shifted copies (TopK): ONNX has no Median op and
the exporter does not translate ``torch.median``, while TopK is plain on every provider.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..runtime.median_filter import MEDIAN_WINDOW


class MedianFilter(nn.Module):
    def __init__(self, passes: int) -> None:
        super().__init__()
        if passes < 0:
            raise ValueError("median passes >= 0")
        self.passes = passes

    def forward(self, disp: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) -> the same after the passes."""
        k, r = MEDIAN_WINDOW, MEDIAN_WINDOW // 2
        for _ in range(self.passes):
            h, w = disp.shape[-2:]
            padded = F.pad(disp, (r, r, r, r), mode="replicate")
            window = torch.cat([padded[:, :, i:i + h, j:j + w] for i in range(k) for j in range(k)], dim=1)
            disp = torch.topk(window, k * k // 2 + 1, dim=1).values[:, -1:]
        return disp
