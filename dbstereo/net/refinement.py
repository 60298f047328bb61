"""Residual refinement at 1/2 resolution: the 1/4-resolution decision corrected near edges.

Everything before this stage decides at 1/4 resolution, so thin structures and object edges
come out blobby. This stage sees the disparity, the left image and the photometric error of
the right image warped into the left view by that disparity (large where the disparity is
wrong), and predicts a residual. It runs at 1/2 resolution (full resolution costs 4x as much
for training and serving) and its residual is upsampled bilinearly and added to the
full-resolution context-upsampled disparity, which keeps its own sharp edges. Besides the error
at the current disparity it sees the errors at a few offsets (a local cost), so it can tell
which way an edge must move. The last conv starts at zero, so a network that gains this stage
starts exactly where it was.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def warp_right_to_left(right: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Sample ``right`` (B, C, H, W) at x - disp (B, 1, H, W): the right view seen from the left.
    Bilinear ``grid_sample`` (ONNX GridSample); pixels sampled outside the image are zero."""
    h, w = right.shape[-2:]
    xs = torch.arange(w, dtype=disp.dtype, device=disp.device).view(1, 1, 1, w)
    ys = torch.arange(h, dtype=disp.dtype, device=disp.device).view(1, 1, h, 1)
    gx = (xs - disp) * (2.0 / (w - 1)) - 1.0
    gy = (ys * (2.0 / (h - 1)) - 1.0).expand_as(gx)
    grid = torch.cat([gx, gy], dim=1).permute(0, 2, 3, 1)
    return F.grid_sample(right, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


class ResidualRefinement(nn.Module):
    # Disparities (1/2-resolution pixels) enter the network multiplied by this, so its inputs are O(1).
    DISP_SCALE = 1.0 / 16.0
    # Offsets (1/2-resolution pixels) at which the warped right view is compared with the left.
    OFFSETS = (-4.0, -2.0, -1.0, 1.0, 2.0, 4.0)

    def __init__(self, channels: int, dilations: tuple[int, ...]) -> None:
        super().__init__()
        cin = 1 + 3 + 3 + len(self.OFFSETS)
        layers: list[nn.Module] = [nn.Conv2d(cin, channels, 3, padding=1), nn.LeakyReLU(0.2)]
        for d in dilations:
            layers += [nn.Conv2d(channels, channels, 3, padding=d, dilation=d), nn.LeakyReLU(0.2)]
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(channels, 1, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """disp (B, 1, H, W) in full-resolution pixels; left/right (B, 3, H, W) normalised."""
        half = F.avg_pool2d(disp, 2) * 0.5
        left2, right2 = F.avg_pool2d(left, 2), F.avg_pool2d(right, 2)
        error = (left2 - warp_right_to_left(right2, half)).abs()
        local = [(left2 - warp_right_to_left(right2, half + o)).abs().mean(dim=1, keepdim=True) for o in self.OFFSETS]
        x = torch.cat([half * self.DISP_SCALE, left2, error, *local], dim=1)
        residual = self.head(self.body(x)) * (2.0 / self.DISP_SCALE)
        residual = F.interpolate(residual, size=disp.shape[-2:], mode="bilinear", align_corners=False)
        return torch.relu(disp + residual)
