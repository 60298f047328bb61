"""Neighbour-hypothesis propagation at full resolution, before the local search.

Why: the network decides at 1/4 resolution and the context upsampler blends 1/4 cells, so at a
depth edge the full-resolution answer ramps over several pixels from one surface's disparity
to the other's. Those ramp pixels are wrong by far more than the local search's +-R pixels
can fix. But a few pixels away, on either side, sit the two right answers. So every pixel
also tries the disparities found ``s`` pixels to its left, right, above and below (PatchMatch's
propagation, one round, fixed neighbours), scores each with the local search's matching cost
(zero-mean normalised cross-correlation over a window) and takes the best where it beats its
own by a margin on a textured window. The local search then refines the winner to sub-pixel.

Not learned and not trained: inference only (``DBStereo.forward`` in eval mode), inside the
exported graph as plain tensor ops (Pad, Slice, GatherElements, AveragePool, ArgMin).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .local_search import zncc_cost


class Propagation(nn.Module):
    def __init__(self, steps: tuple[int, ...] = (4, 8), window: int = 7, margin: float = 0.05,
                 min_texture: float = 0.04, max_cost: float = 2.0) -> None:
        super().__init__()
        if not steps or min(steps) < 1:
            raise ValueError("propagation steps are positive pixel distances")
        if window % 2 == 0:
            raise ValueError("an odd window")
        self.steps, self.window = tuple(steps), window
        self.margin, self.min_texture, self.max_cost = margin, min_texture, max_cost

    def candidates(self, disp: torch.Tensor) -> torch.Tensor:
        """(B, 1 + 4 * len(steps), H, W): the pixel's own disparity, then its neighbours' at
        each step to the right, left, below and above (edge-replicated at the borders)."""
        h, w = disp.shape[-2:]
        p = max(self.steps)
        padded = F.pad(disp, (p, p, p, p), mode="replicate")
        planes = [disp]
        for s in self.steps:
            for dx, dy in ((s, 0), (-s, 0), (0, s), (0, -s)):
                planes.append(padded[..., p + dy : p + dy + h, p + dx : p + dx + w])
        return torch.cat(planes, dim=1)

    @staticmethod
    def warp(gray_right: torch.Tensor, hyp: torch.Tensor) -> torch.Tensor:
        """(B, K, H, W): the right gray image sampled at x - hyp[k], linearly along x, zero
        outside the image: two GatherElements into a zero-bordered row, no GridSample.

        The row is gathered twice at one index: its values and its forward differences (both
        built once per image), so the lerp is one Mul and one Add per plane, not four ops, and
        the index is one Cast per plane (export makes it int32: ``graph_rewrite``)."""
        k, w = hyp.shape[1], hyp.shape[-1]
        # Positions in the padded row: column c of the image is its column c + 2, and an index
        # clamped to either end lands on a zero column whose difference to the next one is zero.
        pos = (torch.arange(w, dtype=hyp.dtype, device=hyp.device) + 2.0).view(1, 1, 1, w) - hyp
        base = torch.floor(pos)
        frac = pos - base
        padded = F.pad(gray_right, (2, 2))
        value, step = padded[..., :-1], padded[..., 1:] - padded[..., :-1]
        index = base.clamp(0, w + 2).to(torch.int64)
        # GatherElements takes no broadcast data: K copies, which onnxruntime's Concat writes
        # faster than its Expand (bench: 26 against 29 ms for 21 planes at 640x480).
        value, step = (torch.cat([x] * k, dim=1) if k > 1 else x for x in (value, step))
        return torch.gather(value, 3, index) + frac * torch.gather(step, 3, index)

    def forward(self, disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """disp (B, 1, H, W) -> per pixel, the best-scoring of its own and its neighbours'
        disparities. Images RGB in [0, 1]."""
        hyp = self.candidates(disp)
        gl, gr = left.mean(dim=1, keepdim=True), right.mean(dim=1, keepdim=True)
        cost, texture = zncc_cost(gl, self.warp(gr, hyp), self.window)
        best = cost.argmin(dim=1, keepdim=True)
        best_cost = torch.gather(cost, 1, best)
        take = (best_cost < cost[:, :1] - self.margin) & (best_cost < self.max_cost) & (texture > self.min_texture)
        return torch.where(take, torch.gather(hyp, 1, best), disp)
