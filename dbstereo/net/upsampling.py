"""Full-resolution disparity from the 1/4 map.

``bilinear_upsample`` gives the initial prediction; ``ContextUpsampler`` predicts, for each
full-resolution pixel, 9 convex weights over the 3x3 neighbourhood of its 1/4 "superpixel"
(from the left features and the image), so edges stay sharp instead of being smeared.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import ConvBNAct, channel_softmax


def bilinear_upsample(disp4: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, 1, h, w) in 1/4 pixels -> (B, 1, H, W) in full-resolution pixels."""
    return F.interpolate(disp4 * 4.0, size=size, mode="bilinear", align_corners=False)


def _neighbourhood3x3(x: torch.Tensor) -> torch.Tensor:
    """(B, 1, h, w) -> (B, 9, h, w), the 3x3 neighbours by pad + static slices (no unfold)."""
    h, w = x.shape[-2:]
    p = F.pad(x, (1, 1, 1, 1), mode="replicate")
    return torch.cat(
        [p[..., dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)],
        dim=1,
    )


class ContextUpsampler(nn.Module):
    def __init__(self, feature_channels: int, hidden: int) -> None:
        super().__init__()
        self.from_features = nn.Sequential(
            ConvBNAct(feature_channels, hidden, kernel=3),
            nn.Conv2d(hidden, 9 * 16, 1),
        )
        self.from_image = nn.Sequential(
            nn.Conv2d(3, 8, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(8, 9, 3, padding=1),
        )

    def logit_parts(self, f4: torch.Tensor, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two learned parts of the weights' logits: (B, 9 * 16, h, w) from the features (before
        the pixel shuffle) and (B, 9, H, W) from the image. The rest (shuffle, sum, softmax,
        convex combination) has no parameters: runtime/context_upsampler.py does it natively on
        CPU, after the stage-free graph that ends here."""
        return self.from_features(f4), self.from_image(image)

    def forward(self, disp4: torch.Tensor, f4: torch.Tensor, image: torch.Tensor,
                extra4: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(disparity (B, 1, H, W) in full-resolution pixels, ``extra4`` carried to full
        resolution by the same convex weights (the confidence), or None)."""
        size = image.shape[-2:]
        from_features, from_image = self.logit_parts(f4, image)
        weights = channel_softmax(F.pixel_shuffle(from_features, 4) + from_image)

        def carry(x4: torch.Tensor) -> torch.Tensor:
            neighbours = F.interpolate(_neighbourhood3x3(x4), size=size, mode="nearest")
            return (weights * neighbours).sum(dim=1, keepdim=True)

        return carry(disp4 * 4.0), (carry(extra4) if extra4 is not None else None)
