"""DBStereo: features -> group-wise cost volume -> Channel2Disp -> BGA -> soft-argmin ->
bilinear (initial) and context upsampling -> residual refinement (final). Returns a dict and
owns its loss."""

from __future__ import annotations

import torch
from torch import nn

from ..config import VariantConfig, get_variant
from .aggregation import BGAAggregation
from .backbone import FeatureExtractor
from .cost_volume import channel2disp, groupwise_correlation, normalize_groups
from .guided_matching import GuidedMatching, smooth
from .local_search import LocalSearch
from .loss import distribution_loss, masked_smooth_l1, valid_mask
from .propagation import Propagation
from .refinement import ResidualRefinement
from .regression import soft_argmin, windowed_regression
from .upsampling import ContextUpsampler, bilinear_upsample

# Inputs are RGB in [0, 1]; ImageNet normalisation happens inside the network (and the graph).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DIVISOR = 32


class DBStereo(nn.Module):
    def __init__(self, cfg: VariantConfig | str = "tiny") -> None:
        super().__init__()
        self.cfg = get_variant(cfg) if isinstance(cfg, str) else cfg
        c = self.cfg
        if c.max_disparity % 4:
            raise ValueError("max_disparity must be a multiple of 4")
        self.features = FeatureExtractor(c.backbone_width, c.feature_channels, c.backbone, c.freeze_backbone_bn,
                                         c.feature_head, c.backbone_antialias)
        f4, f8, f16 = self.features.out_channels
        if f4 % c.groups:
            raise ValueError(f"feature_channels[2]={f4} is not divisible by groups={c.groups}")
        self.aggregation = BGAAggregation(
            in_channels=c.groups * c.num_candidates,
            candidates=c.num_candidates,
            channels=c.agg_channels,
            blocks=c.agg_blocks,
            expansion=c.agg_expansion,
            feature_channels=(f4, f8, f16),
        )
        self.upsampler = ContextUpsampler(f4, c.upsample_channels)
        self.refinement = (
            ResidualRefinement(c.refine_channels, c.refine_dilations) if c.refine_channels > 0 else None
        )
        self.search = self.propagation = self.matching = None
        if c.full_res_matching == "guided":
            if c.search_radius:
                self.matching = GuidedMatching(c.propagation_steps, c.propagation_rounds, c.search_radius,
                                               filter_subsample=c.guided_filter_subsample,
                                               filter_upsample=c.guided_filter_upsample,
                                               prior_weight=c.guided_prior_weight, prior_cap=c.guided_prior_cap,
                                               flat_prior_weight=c.guided_flat_prior_weight,
                                               switch_margin=c.guided_switch_margin,
                                               view_sigma=c.guided_view_sigma,
                                               median_passes=c.guided_median_passes,
                                               flat_median_passes=c.guided_flat_median_passes,
                                               centre_refine=c.guided_centre_refine,
                                               weighted_median_passes=c.guided_weighted_median_passes,
                                               weighted_median_sigma=c.guided_weighted_median_sigma,
                                               census_weight=c.guided_census_weight)
        elif c.full_res_matching == "zncc":
            self.search = LocalSearch(c.search_radius, window=7, min_texture=0.02, margin=0.05) if c.search_radius else None
            self.propagation = Propagation(c.propagation_steps, window=7, margin=0.05, min_texture=0.04,
                                           max_cost=0.5) if c.propagation_steps else None
        else:
            raise ValueError(f"full_res_matching is 'zncc' or 'guided', not {c.full_res_matching!r}")
        # The Gaussian (sigma, px) the network's views are smoothed with, the stage's left as they
        # are: a model folder's ``network_view_sigma`` (training/store_weights.py sets it). The
        # runtime smooths before the network's graphs (runtime/executor.py), so exports leave it
        # out (net/export.py), and training smooths its batches itself (``--view-sigma``).
        self.network_view_sigma = 0.0
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> dict[str, torch.Tensor]:
        """left, right: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32.

        Returns disparities in full-resolution pixels (B, H, W): ``disp_init`` (bilinear),
        ``disp_up`` (context upsampling) and ``disp_final`` (refined, then, in eval mode, the
        full-resolution stages where the config has them: ZNCC propagation and
        local search, or guided matching), ``logits``
        (B, D, H/4, W/4) for the distribution loss, and in eval mode with a regression window
        ``confidence`` (B, H, W) in [0, 1]: the window's probability mass, upsampled by the
        context weights.
        """
        b = left.shape[0]
        seen = (smooth(left, self.network_view_sigma), smooth(right, self.network_view_sigma)) \
            if self.network_view_sigma > 0 else (left, right)
        logits, disp4, conf4, f4, images = self._quarter(*seen)
        size = (left.shape[-2], left.shape[-1])
        init = bilinear_upsample(disp4, size)
        up, confidence = self.upsampler(disp4, f4, images[:b], conf4)
        final = self.refinement(up, images[:b], images[b:]) if self.refinement is not None else up
        if self.propagation is not None and not self.training:
            final = self.propagation(final, left, right)
        if self.search is not None and not self.training:
            final = self.search(final, left, right)
        if self.matching is not None and not self.training:
            final = self.matching(final, left, right)
        out = {
            "disp_init": init.squeeze(1),
            "disp_up": up.squeeze(1),
            "disp_final": final.squeeze(1),
            "logits": logits,
        }
        if confidence is not None:
            out["confidence"] = confidence.squeeze(1)
        return out

    def _quarter(self, left: torch.Tensor, right: torch.Tensor):
        """Everything at 1/4 resolution: (logits (B, D, h, w), disparity (B, 1, h, w) in 1/4
        pixels, its window mass (B, 1, h, w) or None, the left features f4, and both normalised
        views (2B, 3, H, W), left first)."""
        if not torch.compiler.is_exporting():
            check_input_shapes(left, right)
        b = left.shape[0]
        images = self._normalised(left, right)
        features = self.features(images)
        logits = self.quarter_logits(features, b)
        disp4, conf4 = self._regress(logits)
        return logits, disp4, conf4, features[0][:b], images

    def _normalised(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return (torch.cat([left, right], dim=0) - self.mean) / self.std

    def _split(self, features: tuple[torch.Tensor, ...], b: int) -> tuple[torch.Tensor, ...]:
        """Both views' (F4, F8, F16), left batch first -> what the cost volume correlates (each
        view's group-normalised F4) and the aggregation's guides (the left view's three maps)."""
        f4, f8, f16 = features
        g = normalize_groups(f4, self.cfg.groups) if self.cfg.normalize_features else f4
        return g[:b], g[b:], f4[:b], f8[:b], f16[:b]

    def quarter_logits(self, features: tuple[torch.Tensor, ...], b: int) -> torch.Tensor:
        """Both views' feature maps (``FeatureExtractor``'s, left batch first) -> the 1/4
        logits (b, D, h, w): the cost volume and its aggregation."""
        g_left, g_right, f4, f8, f16 = self._split(features, b)
        volume = groupwise_correlation(g_left, g_right, self.cfg.groups, self.cfg.num_candidates)
        return self.volume_logits(volume, f4, f8, f16)

    def volume_logits(self, volume: torch.Tensor, f4: torch.Tensor, f8: torch.Tensor, f16: torch.Tensor
                      ) -> torch.Tensor:
        """The cost volume (B, G, D, h, w) and the left view's guides -> the 1/4 logits."""
        return self.aggregation(channel2disp(volume), f4, f8, f16)

    def _regress(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The 1/4 disparity and, in eval mode with a window, its window mass (or None)."""
        radius = self.cfg.inference_radius
        if (self.training and not self.regresses_as_shipped) or radius <= 0:
            return soft_argmin(logits), None
        return windowed_regression(logits, radius)

    regresses_as_shipped = False

    def train_as_shipped(self) -> DBStereo:
        """Training mode that computes what eval mode ships: BatchNorm on its running statistics
        and the windowed regression (the full-resolution stages stay off, as in all training)."""
        self.regresses_as_shipped = True
        for m in self.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()
        return self

    def volume_inputs(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The first stage-free graph for the native runtime: what the cost volume correlates
        (both views' group-normalised features (B, C, h, w)) and the aggregation's guides (the
        left features at 1/4, 1/8, 1/16). runtime/cost_volume.py builds the volume natively."""
        return self._split(self.features(self._normalised(left, right)), left.shape[0])

    def upsampler_inputs(self, volume: torch.Tensor, f4: torch.Tensor, f8: torch.Tensor, f16: torch.Tensor,
                         left: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The second stage-free graph (eval mode, a confidence window): from the cost volume
        (B, G, D, h, w) and ``volume_inputs``' guides to the 1/4 logits (B, D, h, w), which
        runtime/regression.py regresses in their window, and the context upsampler's two logit
        parts (``ContextUpsampler.logit_parts``), which runtime/context_upsampler.py combines."""
        if self.training or self.cfg.inference_radius <= 0:
            raise ValueError("upsampler_inputs needs eval mode and a regression window (inference_radius > 0)")
        logits = self.volume_logits(volume, f4, f8, f16)
        from_features, from_image = self.upsampler.logit_parts(f4, (left - self.mean) / self.std)
        return logits, from_features, from_image

    def loss(
        self,
        outputs: dict[str, torch.Tensor],
        gt: torch.Tensor,
        mask: torch.Tensor | None = None,
        distribution_weight: float = 0.0,
    ) -> dict[str, torch.Tensor]:
        """0.3 * SmoothL1(init) + 1.0 * SmoothL1(final) on 0 < gt < max_disparity, plus
        0.5 * SmoothL1(up) when a refinement stage follows the upsampler, plus an optional
        cross-entropy on the 1/4 distribution (``distribution_weight``)."""
        valid = valid_mask(gt, self.cfg.max_disparity)
        if mask is not None:
            valid = valid & mask
        gt_safe = torch.nan_to_num(gt, nan=0.0, posinf=0.0, neginf=0.0)
        l_init = masked_smooth_l1(outputs["disp_init"], gt_safe, valid)
        l_final = masked_smooth_l1(outputs["disp_final"], gt_safe, valid)
        total = 0.3 * l_init + 1.0 * l_final
        terms = {"init": l_init.detach(), "final": l_final.detach()}
        if self.refinement is not None and "disp_up" in outputs:
            l_up = masked_smooth_l1(outputs["disp_up"], gt_safe, valid)
            total = total + 0.5 * l_up
            terms["up"] = l_up.detach()
        if distribution_weight > 0:
            l_dist = distribution_loss(outputs["logits"], gt_safe, valid)
            total = total + distribution_weight * l_dist
            terms["distribution"] = l_dist.detach()
        return {"loss": total, **terms}


def check_input_shapes(left: torch.Tensor, right: torch.Tensor) -> None:
    if left.dim() != 4 or left.shape[1] != 3:
        raise ValueError(f"expected (B, 3, H, W) images, got {tuple(left.shape)}")
    if left.shape != right.shape:
        raise ValueError(f"left {tuple(left.shape)} and right {tuple(right.shape)} differ")
    h, w = left.shape[-2:]
    if h % DIVISOR or w % DIVISOR:
        raise ValueError(f"height and width must be multiples of {DIVISOR}, got {h}x{w}; pad first")


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
