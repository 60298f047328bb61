"""Full-resolution matching evidence: a small disparity search around the network's answer.

Why: the network decides at 1/4 resolution; on real photographs its disparity is right to a
pixel or two but imprecise (half the pixels off by more than 1 px, edges blobby). Around that
answer, the images themselves say where the match is: for each offset o in [-R, R] the right
view is sampled at x - (d + o) and compared with the left view by zero-mean normalised
cross-correlation over a window (blind to gain and offset differences between the cameras),
and the best offset plus a parabola fit through its neighbours gives a sub-pixel correction.
The network's value is kept where the left window has no texture, where the cost has no
interior minimum, or where the best cost does not beat the network's own by a margin, so the
search sharpens good answers rather than inventing new ones.

Not learned and not trained: it runs at inference only (``DBStereo.forward`` in eval mode),
inside the exported graph, as plain tensor ops (GatherElements, AveragePool, ArgMin, Equal):
TensorRT-friendly, no ScatterND or TopK.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a window x window box, separably (1 x n then n x 1: the same numbers as an
    n x n mean over the in-image pixels, in 2n instead of n^2 operations per pixel)."""
    n, p = window, window // 2
    x = F.avg_pool2d(x, (1, n), stride=1, padding=(0, p), count_include_pad=False)
    return F.avg_pool2d(x, (n, 1), stride=1, padding=(p, 0), count_include_pad=False)


def window_variance(x: torch.Tensor, window: int, mean: torch.Tensor | None = None) -> torch.Tensor:
    """Variance of x over each window x window box (``mean``: its box mean, when already known)."""
    mean = box_mean(x, window) if mean is None else mean
    return (box_mean(x * x, window) - mean * mean).clamp(min=0)


def zncc_cost(gray_left: torch.Tensor, warped_right: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """1 - zero-mean normalised cross-correlation of (B, 1, H, W) left gray windows with each of
    the (B, K, H, W) warped right planes (blind to the gain and offset differences between real
    cameras), and the left window's standard deviation (B, 1, H, W)."""
    box = lambda x: box_mean(x, window)  # noqa: E731
    ml = box(gray_left)
    var_l = window_variance(gray_left, window, ml)
    mr = box(warped_right)
    cov = box(gray_left * warped_right) - ml * mr
    var_r = (box(warped_right * warped_right) - mr * mr).clamp(min=0)
    zncc = cov / torch.sqrt(var_l * var_r + 1e-6)
    return 1.0 - zncc, torch.sqrt(var_l + 1e-12)


def warp_at_offsets(gray_right: torch.Tensor, disp: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, 2R + 1, H, W): the right gray image sampled at x - (d + o) for every whole offset o
    in -R..R, linearly along x, zero outside the image (what GridSample with zero padding
    gives, row by row).

    The offsets are whole pixels, so every offset shares the fractional weight of x - d and
    needs only the neighbours floor(x - d) - o and that + 1: one GatherElements over 2R + 2
    index planes and 2R + 1 lerps, instead of a 2D GridSample per offset (GridSample took a
    fifth of the whole model's time in onnxruntime) or two gathers per offset."""
    w = disp.shape[-1]
    k = 2 * radius + 1
    pos = torch.arange(w, dtype=disp.dtype, device=disp.device).view(1, 1, 1, w) - disp
    base = torch.floor(pos)
    frac = pos - base
    # Neighbour columns for offsets -R..R: base - o and base - o + 1, i.e. base + j for
    # j = R + 1 down to -R (K + 1 planes, in that order): offset -R + i reads plane i + 1
    # (j = R - i, weight 1 - frac) and plane i (j = R + 1 - i, weight frac).
    steps = torch.arange(radius + 1, -radius - 1, -1, dtype=disp.dtype, device=disp.device).view(1, k + 1, 1, 1)
    # Zero columns on both sides stand for "outside the image": an index clamped into the
    # padded row lands on one of them, so no mask (and no Where) is needed.
    pad = radius + 2
    padded = F.pad(gray_right, (pad, pad))
    index = (base + steps + pad).clamp(0, w + 2 * pad - 1).to(torch.int64)
    taps = torch.gather(torch.cat([padded] * (k + 1), dim=1), 3, index)  # no broadcast data (propagation.warp)
    return taps[:, 1:] * (1.0 - frac) + taps[:, :-1] * frac


class LocalSearch(nn.Module):
    def __init__(self, radius: int = 3, window: int = 7, min_texture: float = 0.02, margin: float = 0.0) -> None:
        super().__init__()
        if radius < 1 or window % 2 == 0:
            raise ValueError("radius >= 1 and an odd window")
        self.radius, self.window = radius, window
        self.min_texture, self.margin = min_texture, margin

    def cost(self, disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, H, W) matching cost at d + offsets[k] (``zncc_cost`` of gray windows) and the
        left window's standard deviation (B, 1, H, W). Images RGB in [0, 1]."""
        gl, gr = left.mean(dim=1, keepdim=True), right.mean(dim=1, keepdim=True)
        return zncc_cost(gl, warp_at_offsets(gr, disp, self.radius), self.window)

    def forward(self, disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """disp (B, 1, H, W) in pixels -> corrected disparity (B, 1, H, W)."""
        cost, texture = self.cost(disp, left, right)
        return subpixel_step(disp, cost, self.radius, texture > self.min_texture, self.margin)


def subpixel_step(disp: torch.Tensor, cost: torch.Tensor, radius: int, usable: torch.Tensor,
                  margin: float, refine_centre: bool = False) -> torch.Tensor:
    """disp + the best of the offsets -radius..radius in ``cost`` (B, 2R + 1, H, W), refined by
    a parabola through its neighbours; ``disp`` is kept where ``usable`` is False, where the
    best offset is not an interior minimum, or where it does not beat offset 0 by ``margin``.
    ``refine_centre``: where offset 0 itself is the best, the parabola refines it too (else
    ``disp`` is kept there, with whatever fraction it came with)."""
    k = cost.shape[1]
    best = cost.argmin(dim=1, keepdim=True)
    onehot = (torch.arange(k, device=disp.device).view(1, k, 1, 1) == best).to(cost.dtype)
    big = torch.full_like(cost[:, :1], 1e4)
    c0 = (cost * onehot).sum(dim=1, keepdim=True)
    c_minus = (torch.cat([big, cost[:, :-1]], dim=1) * onehot).sum(dim=1, keepdim=True)
    c_plus = (torch.cat([cost[:, 1:], big], dim=1) * onehot).sum(dim=1, keepdim=True)
    curvature = c_minus - 2.0 * c0 + c_plus
    c_prior = cost[:, radius : radius + 1]
    wins = c0 < c_prior - margin
    if refine_centre:
        wins = wins | (best == radius)
    interior = (best > 0) & (best < k - 1) & (curvature > 1e-6) & usable & wins
    delta = (0.5 * (c_minus - c_plus) / torch.where(interior, curvature, torch.ones_like(curvature))).clamp(-0.5, 0.5)
    offset = best.to(disp.dtype) - float(radius) + delta
    return torch.where(interior, torch.relu(disp + offset), disp)
