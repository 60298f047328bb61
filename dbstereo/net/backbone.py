"""MobileNetV2 feature extractor and the upsampling path back to 1/4 resolution.

Module names mirror torchvision's ``mobilenet_v2().features`` so a local ImageNet state dict
loads straight into ``MobileNetV2.features`` (we never download one).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .layers import ConvBNAct, fuse_conv

# (expansion t, channels c, repeats n, stride s) of mobilenetv2_100 up to the 160-channel stage.
_MBV2_SETTINGS = [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2)]
# Index into ``features`` after which the 1/4, 1/8, 1/16 and 1/32 maps are taken.
_TAPS = (3, 6, 13, 16)


def make_divisible(v: float, divisor: int = 8) -> int:
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expand, 3x3 depthwise, 1x1 linear projection, residual if shapes match."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int) -> None:
        super().__init__()
        hidden = int(round(cin * expansion))
        self.use_residual = stride == 1 and cin == cout
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(ConvBNAct(cin, hidden, kernel=1))
        layers += [
            ConvBNAct(hidden, hidden, stride=stride, groups=hidden),
            nn.Conv2d(hidden, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
        ]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv(x)
        return x + out if self.use_residual else out


class MobileNetV2(nn.Module):
    """Returns the 1/4, 1/8, 1/16 and 1/32 feature maps."""

    def __init__(self, width: float = 1.0) -> None:
        super().__init__()
        cin = make_divisible(32 * width)
        layers: list[nn.Module] = [ConvBNAct(3, cin, stride=2)]
        for t, c, n, s in _MBV2_SETTINGS:
            cout = make_divisible(c * width)
            for i in range(n):
                layers.append(InvertedResidual(cin, cout, s if i == 0 else 1, t))
                cin = cout
        self.features = nn.Sequential(*layers)
        self.out_channels = tuple(
            self.features[i].conv[-1].num_features for i in _TAPS  # type: ignore[index]
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _TAPS:
                outs.append(x)
        return outs

    def load_imagenet(self, path: str | Path) -> int:
        """Load a local torchvision/timm-style MobileNetV2 state dict; returns tensors loaded.

        Keys outside ``features.0..16`` (the 320-channel stage, the head) are ignored; a shape
        mismatch (e.g. a width multiplier other than 1.0) is an error, not a silent skip.
        """
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
        if "state_dict" in state:
            state = state["state_dict"]
        own = self.state_dict()
        picked = {}
        for key, value in state.items():
            k = key.removeprefix("module.").removeprefix("backbone.")
            if k.startswith("features.") and k.removeprefix("features.") in {
                n.removeprefix("features.") for n in own
            }:
                if own[k].shape != value.shape:
                    raise ValueError(f"{k}: checkpoint {tuple(value.shape)} vs model {tuple(own[k].shape)}")
                picked[k] = value
        if not picked:
            raise ValueError(f"{path}: no MobileNetV2 'features.*' tensors found")
        self.load_state_dict(picked, strict=False)
        return len(picked)


class UpBlock(nn.Module):
    """Upsample the coarse map x2, concatenate the skip, fuse with two 3x3 convs. ``linear``
    leaves the last conv without activation: signed features correlate far better than
    ReLU6-clipped ones, which are all positive."""

    def __init__(self, cin: int, cskip: int, cout: int, linear: bool = False, head: str = "dense") -> None:
        super().__init__()
        self.fuse = nn.Sequential(fuse_conv(cin + cskip, cout, head), fuse_conv(cout, cout, head, act=not linear))

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(coarse, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([up, skip], dim=1))


class FeatureExtractor(nn.Module):
    """Trunk + upsampling blocks: features F4, F8, F16 at 1/4, 1/8, 1/16.

    ``mobilenetv2`` reaches 1/32 and comes back up from there; ``lite0`` (ImageNet-pretrained,
    efficientnet_lite.py) stops at 1/16, whose map is fused by a 3x3 conv instead."""

    def __init__(self, width: float, channels: tuple[int, int, int], trunk: str = "mobilenetv2",
                 freeze_bn: bool = False, head: str = "dense", antialias: tuple[int, ...] = ()) -> None:
        super().__init__()
        f16, f8, f4 = channels
        self.backbone: nn.Module
        if trunk == "lite0":
            from .efficientnet_lite import EfficientNetLite0

            self.backbone = EfficientNetLite0(tuple(antialias))
            c4, c8, c16 = self.backbone.out_channels
            self.up16 = fuse_conv(c16, f16, head)
        elif trunk == "mobilenetv2":
            if antialias:
                raise ValueError("backbone_antialias is implemented for the lite0 trunk only")
            self.backbone = MobileNetV2(width)
            c4, c8, c16, c32 = self.backbone.out_channels
            self.up16 = UpBlock(c32, c16, f16, head=head)
        else:
            raise ValueError(f"unknown backbone {trunk!r}")
        self.trunk, self.freeze_bn = trunk, freeze_bn
        self.up8 = UpBlock(f16, c8, f8, head=head)
        self.up4 = UpBlock(f8, c4, f4, linear=True, head=head)
        self.out_channels = (f4, f8, f16)

    def train(self, mode: bool = True) -> FeatureExtractor:
        super().train(mode)
        if mode and self.freeze_bn:
            for m in self.backbone.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.head(self.backbone(x))

    def head(self, maps: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The upsampling path on the trunk's maps (1/4, 1/8, 1/16[, 1/32]) -> F4, F8, F16."""
        if self.trunk == "lite0":
            x4, x8, x16 = maps
            y16 = self.up16(x16)
        else:
            x4, x8, x16, x32 = maps
            y16 = self.up16(x32, x16)
        y8 = self.up8(y16, x8)
        y4 = self.up4(y8, x4)
        return y4, y8, y16
