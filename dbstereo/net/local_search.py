"""Full-resolution matching evidence: a small disparity search around the network's answer.

Why: the network decides at 1/4 resolution; on real photographs its disparity is right to a
pixel or two but imprecise (half the pixels off by more than 1 px, edges blobby). Around that
answer, the images themselves say where the match is: for each offset o in [-R, R] the right
view is sampled at x - (d + o) and compared with the left view (intensity and horizontal
gradient, the classic pair that survives exposure differences), the cost is box-aggregated,
and the best offset plus a parabola fit through its neighbours gives a sub-pixel correction.
Where the cost has no interior minimum (textureless or occluded pixels) the network's value
is kept, so the search can only sharpen, never invent.

Not learned and not trained: it runs at inference only (``DBStereo.forward`` in eval mode),
inside the exported graph, as plain tensor ops (GridSample, AveragePool, ArgMin, Equal):
TensorRT-friendly, no ScatterND or TopK.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .refinement import warp_right_to_left


def _grad_x(gray: torch.Tensor) -> torch.Tensor:
    """Central horizontal difference of (N, 1, H, W), replicate border."""
    p = F.pad(gray, (1, 1, 0, 0), mode="replicate")
    return 0.5 * (p[..., 2:] - p[..., :-2])


class LocalSearch(nn.Module):
    def __init__(self, radius: int = 3, window: int = 7, min_texture: float = 0.02, margin: float = 0.0) -> None:
        super().__init__()
        if radius < 1 or window % 2 == 0:
            raise ValueError("radius >= 1 and an odd window")
        self.radius, self.window = radius, window
        self.min_texture, self.margin = min_texture, margin
        self.register_buffer("offsets", torch.arange(-radius, radius + 1, dtype=torch.float32), persistent=False)

    def _box(self, x: torch.Tensor) -> torch.Tensor:
        """Mean over the window, separably (1 x n then n x 1: the same numbers as an n x n mean
        over the in-image pixels, in 2n instead of n^2 operations per pixel)."""
        n, p = self.window, self.window // 2
        x = F.avg_pool2d(x, (1, n), stride=1, padding=(0, p), count_include_pad=False)
        return F.avg_pool2d(x, (n, 1), stride=1, padding=(p, 0), count_include_pad=False)

    def cost(self, disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, H, W) matching cost at d + offsets[k], 1 - zero-mean normalised cross-correlation
        of gray windows (blind to the gain and offset differences between real cameras), and
        the left window's standard deviation (B, 1, H, W). Images RGB in [0, 1]."""
        b, _, h, w = disp.shape
        k = self.offsets.numel()
        gl, gr = left.mean(dim=1, keepdim=True), right.mean(dim=1, keepdim=True)
        ml = self._box(gl)
        var_l = (self._box(gl * gl) - ml * ml).clamp(min=0)
        # All offsets in one GridSample: offsets go to the batch axis (offset-major).
        shifted = (disp.unsqueeze(0) + self.offsets.view(k, 1, 1, 1, 1)).reshape(k * b, 1, h, w)
        wr = warp_right_to_left(gr.repeat(k, 1, 1, 1), shifted).reshape(k, b, h, w).transpose(0, 1)
        mr = self._box(wr)
        cov = self._box(gl * wr) - ml * mr
        var_r = (self._box(wr * wr) - mr * mr).clamp(min=0)
        zncc = cov / torch.sqrt(var_l * var_r + 1e-6)
        return 1.0 - zncc, torch.sqrt(var_l + 1e-12)

    def forward(self, disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """disp (B, 1, H, W) in pixels -> corrected disparity (B, 1, H, W)."""
        cost, texture = self.cost(disp, left, right)
        k = cost.shape[1]
        best = cost.argmin(dim=1, keepdim=True)
        onehot = (torch.arange(k, device=disp.device).view(1, k, 1, 1) == best).to(cost.dtype)
        big = torch.full_like(cost[:, :1], 1e4)
        c0 = (cost * onehot).sum(dim=1, keepdim=True)
        c_minus = (torch.cat([big, cost[:, :-1]], dim=1) * onehot).sum(dim=1, keepdim=True)
        c_plus = (torch.cat([cost[:, 1:], big], dim=1) * onehot).sum(dim=1, keepdim=True)
        curvature = c_minus - 2.0 * c0 + c_plus
        c_prior = cost[:, self.radius : self.radius + 1]
        interior = (best > 0) & (best < k - 1) & (curvature > 1e-6) & (texture > self.min_texture)
        interior = interior & (c0 < c_prior - self.margin)
        delta = (0.5 * (c_minus - c_plus) / torch.where(interior, curvature, torch.ones_like(curvature))).clamp(-0.5, 0.5)
        offset = best.to(disp.dtype) - float(self.radius) + delta
        return torch.where(interior, torch.relu(disp + offset), disp)
