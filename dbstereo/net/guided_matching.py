"""Full-resolution matching with edge-aware aggregation: propagation rounds, then a search.

Why: the ZNCC propagation + search (propagation.py, local_search.py) score every hypothesis
over a 7x7 box. At a depth edge that box straddles both surfaces, so the foreground's
disparity wins on the background side (edges grow fat), and a thin leaf in front of a
textured cloth loses to the cloth. Here the per-pixel cost is aggregated with a guided filter
(He et al.; as in Rhemann et al.'s cost-volume filtering): a box filter whose weights follow
the left image's edges, so a window only averages the surface its centre pixel lies on. That
costs a few box filters per hypothesis plane, which is why it runs only on a handful of
hypotheses (the pixel's own disparity and its neighbours'), never on a full cost volume.

The per-pixel cost is truncated absolute difference of intensity and of horizontal gradient,
on images first normalised by their local mean and standard deviation (local contrast
normalisation), which makes it blind to gain and offset differences between the cameras,
as ZNCC is. With a ``census_weight``, that share of the per-pixel cost is a soft census of
the same normalised views instead (census.py): which of a pixel and its neighbours is the
brighter, which sensor noise seldom flips where it swamps the differences themselves. A
small penalty on the distance from the network's own disparity keeps the network's answer
where the images cannot tell hypotheses apart (occlusions, no texture). Left
uncapped (``prior_cap=None``), it grows with the jump, so a hypothesis tens of pixels away must
win by more than a near one: capped at 8 px, far jumps into occluded background cost no more
than near ones, and were what raised the synthetic EPE (bench/choose_graph.py measures both). A
``flat_prior_weight`` weighs the penalty otherwise where the view is too flat for the search (the
texture mask below): the pixels where the network's answer is the better guess.

Each round gives every pixel the best of its own disparity and those found ``s`` pixels to its
left, right, above and below for every step s; after the rounds, an integer search of +-radius
px with a parabola fit refines to sub-pixel (local_search.subpixel_step; with ``centre_refine``
also where the pixel's own disparity wins, which otherwise keeps the fraction the network or a
neighbour's propagation gave it), ``median_passes``
5x5 medians follow, ``flat_median_passes`` half-resolution ones where the view is too flat
for the search (median_filter.py), and last ``weighted_median_passes`` image-guided weighted
medians (weighted_median.py). Not learned, not
trained: inference only, inside the exported graph as plain tensor ops (Pad, Slice,
GatherElements, AveragePool, a fixed depthwise Conv, ArgMin, Min, Max, Resize, Where, and the
weighted median's LessOrEqual, Mul and ReduceSum):
TensorRT-friendly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .census import census_codes, census_cost
from .local_search import box_mean, subpixel_step, warp_at_offsets, window_variance
from .median_filter import FlatMedian, MedianFilter
from .propagation import Propagation
from .weighted_median import WeightedMedian


def contrast_normalize(gray: torch.Tensor, window: int, eps: float) -> torch.Tensor:
    """(x - local mean) / (local std + eps) over a window x window box."""
    mean = box_mean(gray, window)
    return (gray - mean) / (window_variance(gray, window, mean).sqrt() + eps)


def smooth(views: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, C, H, W) smoothed by runtime/view_smoothing.py's Gaussian: two fixed depthwise
    convolutions (1 x k, then k x 1) on reflected borders, plain Conv and Pad in the graph."""
    from ..runtime.view_smoothing import gaussian_kernel

    k = torch.from_numpy(gaussian_kernel(sigma)).to(views.dtype)
    c, r = views.shape[1], (k.numel() - 1) // 2
    row = k.view(1, 1, 1, -1).repeat(c, 1, 1, 1)
    col = k.view(1, 1, -1, 1).repeat(c, 1, 1, 1)
    out = F.conv2d(F.pad(views, (r, r, 0, 0), mode="reflect"), row, groups=c)
    return F.conv2d(F.pad(out, (0, 0, r, r), mode="reflect"), col, groups=c)


def gradient_x(planes: torch.Tensor) -> torch.Tensor:
    """Forward difference along x of each of K planes, ``x[c + 1] - x[c]``, and ``-x[W - 1]`` in
    the last column (the zero column beyond it minus itself): one depthwise 1x2 Conv with its
    right pad folded in. onnxruntime runs it in about a third of the time of a replicate Pad, a
    Slice and a Sub over the same planes (the Pad and the Slice each copy them)."""
    k = planes.shape[1]
    kernel = torch.tensor([-1.0, 1.0], dtype=planes.dtype, device=planes.device).view(1, 1, 1, 2).repeat(k, 1, 1, 1)
    return F.conv2d(F.pad(planes, (0, 1)), kernel, groups=k)


class GuidedFilter(nn.Module):
    """Guided filter of many planes with one gray guide: four box filters per plane.

    ``subsample`` s > 1 fits the linear coefficients on s x s mean-pooled guide and planes
    (window 2 * radius / s + 1), so the boxes cost 1/s^2. ``upsample`` says what is brought
    back to full resolution: "coefficients" is He and Sun's fast guided filter (their bilinear
    upsampling, then ``a * guide + b`` at full resolution: two Resizes, a Mul and an Add per
    plane); "output" forms ``a * guide + b`` on the pooled grid and upsamples that, one Resize
    per plane. As a matching cost "output" measured better on both validation sets
    (bench/choose_graph.py), and cheaper."""

    def __init__(self, radius: int = 4, eps: float = 1e-4, subsample: int = 1,
                 upsample: str = "coefficients") -> None:
        super().__init__()
        if subsample < 1 or radius % subsample:
            raise ValueError("subsample >= 1 and a radius it divides")
        if upsample not in ("coefficients", "output"):
            raise ValueError(f"upsample is 'coefficients' or 'output', not {upsample!r}")
        self.window, self.eps, self.subsample, self.upsample = 2 * (radius // subsample) + 1, eps, subsample, upsample

    def guide_stats(self, guide: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The guide at the fitting resolution, its box mean and 1 / (box variance + eps): once
        per image, shared by every call."""
        small = self._down(guide)
        mean_i = box_mean(small, self.window)
        return small, mean_i, 1.0 / (window_variance(small, self.window, mean_i) + self.eps)

    def forward(self, guide: torch.Tensor, stats: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                planes: torch.Tensor) -> torch.Tensor:
        small, mean_i, inv_var = stats
        box = lambda x: box_mean(x, self.window)  # noqa: E731
        p = self._down(planes)
        mean_p = box(p)
        a = (box(small * p) - mean_i * mean_p) * inv_var
        b = mean_p - a * mean_i
        mean_a, mean_b = box(a), box(b)
        if self.subsample == 1:
            return mean_a * guide + mean_b
        up = lambda x: F.interpolate(x, size=guide.shape[-2:], mode="bilinear", align_corners=False)  # noqa: E731
        if self.upsample == "output":
            return up(mean_a * small + mean_b)
        return up(mean_a) * guide + up(mean_b)

    def _down(self, x: torch.Tensor) -> torch.Tensor:
        s = self.subsample
        return x if s == 1 else F.avg_pool2d(x, s, stride=s, ceil_mode=True, count_include_pad=False)


class GuidedMatching(nn.Module):
    def __init__(self, steps: tuple[int, ...] = (4, 8, 16, 32, 64), rounds: int = 2, radius: int = 3,
                 filter_radius: int = 4, filter_eps: float = 1e-4, gradient_weight: float = 0.9,
                 max_intensity: float = 1.0, max_gradient: float = 0.3, normalize_window: int = 15,
                 normalize_eps: float = 0.02, prior_weight: float = 0.002, prior_cap: float | None = 8.0,
                 min_texture: float = 0.02, filter_subsample: int = 1, filter_upsample: str = "coefficients",
                 switch_margin: float = 0.0, view_sigma: float = 0.0, median_passes: int = 0,
                 flat_median_passes: int = 0, flat_prior_weight: float | None = None,
                 centre_refine: bool = False, weighted_median_passes: int = 0,
                 weighted_median_sigma: float = 0.063, census_weight: float = 0.0) -> None:
        super().__init__()
        if rounds < 0 or radius < 1:
            raise ValueError("propagation rounds >= 0 and a search radius >= 1")
        if not 0.0 <= gradient_weight < 1.0:
            raise ValueError("the gradient weight is in [0, 1)")
        if not 0.0 <= census_weight <= 1.0:
            raise ValueError("the census weight is in [0, 1]")
        self.neighbours = Propagation(steps) if steps and rounds else None
        self.rounds, self.radius = (rounds if self.neighbours is not None else 0), radius
        self.aggregate = GuidedFilter(filter_radius, filter_eps, filter_subsample, filter_upsample)
        self.gradient_weight = gradient_weight
        self.max_intensity, self.max_gradient = max_intensity, max_gradient
        self.normalize_window, self.normalize_eps = normalize_window, normalize_eps
        self.prior_weight, self.prior_cap = prior_weight, prior_cap
        self.flat_prior_weight = prior_weight if flat_prior_weight is None else flat_prior_weight
        self.min_texture = min_texture
        self.switch_margin = switch_margin
        self.view_sigma = view_sigma
        self.centre_refine = centre_refine
        self.median = MedianFilter(median_passes)
        self.flat_median = FlatMedian(flat_median_passes)
        self.weighted_median = WeightedMedian(weighted_median_passes, weighted_median_sigma)
        self.census_weight = census_weight

    def cost(self, warped: torch.Tensor, gray_left: torch.Tensor, guide_stats: tuple,
             norm_left: torch.Tensor, census: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K, H, W) aggregated cost of the K planes of the right view warped by each pixel's K
        disparity hypotheses. Both views come contrast-normalised and scaled by 1 - w (``views``),
        so the intensity term needs no Mul per plane.

        The gradient term compares the two views' forward differences along x; their difference
        is the forward difference of the intensity residual, so one residual serves both terms.
        The last column has no forward difference (0 in both views): its gradient weight is 0.
        ``census`` (B, K, H, W), the planes' census cost (census.py), takes ``census_weight`` of
        the per-pixel cost."""
        w, width = self.gradient_weight, warped.shape[-1]
        residual = norm_left - warped  # (1 - w) * (left - right)
        gradient_weight = torch.full((1, 1, 1, width), w / (1.0 - w), dtype=warped.dtype, device=warped.device)
        gradient_weight[..., -1] = 0.0
        pixel = residual.abs().clamp(max=(1.0 - w) * self.max_intensity) + \
            gradient_x(residual).abs().clamp(max=(1.0 - w) * self.max_gradient) * gradient_weight
        if census is not None:
            pixel = pixel * (1.0 - self.census_weight) + census * self.census_weight
        return self.aggregate(gray_left, guide_stats, pixel)

    def census_planes(self, codes: tuple[torch.Tensor, torch.Tensor] | None, warp) -> torch.Tensor | None:
        """The census cost of the planes ``warp`` samples (None where the stage has no census)."""
        return None if codes is None else census_cost(codes[0], codes[1], warp)

    def views(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, tuple]:
        """Once per pair: the left gray guide with its filter statistics, and both views
        contrast-normalised and scaled by 1 - w (the intensity term's weight); with a
        ``view_sigma``, all of it from the smoothed views (runtime/view_smoothing.py). The
        census codes of both views come from ``codes``."""
        if self.view_sigma > 0:
            left, right = smooth(left, self.view_sigma), smooth(right, self.view_sigma)
        gl, gr = left.mean(dim=1, keepdim=True), right.mean(dim=1, keepdim=True)
        scale = 1.0 - self.gradient_weight
        nl = scale * contrast_normalize(gl, self.normalize_window, self.normalize_eps)
        nr = scale * contrast_normalize(gr, self.normalize_window, self.normalize_eps)
        return nr, gl, (gl, self.aggregate.guide_stats(gl), nl)

    def codes(self, views: tuple, nr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Both views' census codes (census.py) from their scaled normalised greys, once per
        pair (None where the stage has no census)."""
        if self.census_weight <= 0:
            return None
        unit = 1.0 - self.gradient_weight
        return census_codes(views[2], unit), census_codes(nr, unit)

    def prior_weights(self, textured: torch.Tensor) -> torch.Tensor | float | None:
        """The prior's weight: one number, or (B, 1, H, W) where the flat pixels weigh otherwise
        (None: no prior). One Where in the graph, and only where the weights differ."""
        if self.flat_prior_weight == self.prior_weight:
            return self.prior_weight if self.prior_weight > 0 else None
        return torch.where(textured, torch.tensor(self.prior_weight, dtype=torch.float32),
                           torch.tensor(self.flat_prior_weight, dtype=torch.float32))

    def forward(self, disp: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """disp (B, 1, H, W) in pixels -> refined disparity (B, 1, H, W). Images RGB in [0, 1]."""
        nr, gl, views = self.views(left, right)
        codes = self.codes(views, nr)
        textured = (window_variance(gl, 7) + 1e-12).sqrt() > self.min_texture
        prior, weight = disp, self.prior_weights(textured)
        for _ in range(self.rounds):
            hyp = self.neighbours.candidates(disp)
            cost = self.cost(Propagation.warp(nr, hyp), *views,
                             census=self.census_planes(codes, lambda g: Propagation.warp(g, hyp)))  # noqa: B023
            if weight is not None:
                jump = (hyp - prior).abs()
                cost = cost + weight * (jump if self.prior_cap is None else jump.clamp(max=self.prior_cap))
            if self.switch_margin > 0:  # the neighbours' planes must win by the margin
                cost = torch.cat([cost[:, :1], cost[:, 1:] + self.switch_margin], dim=1)
            # Plane 0 is the pixel's own disparity: ArgMin keeps it on ties.
            disp = torch.gather(hyp, 1, cost.argmin(dim=1, keepdim=True))
        # The search's hypotheses are d + whole offsets: one shared fractional weight, one gather.
        cost = self.cost(warp_at_offsets(nr, disp, self.radius), *views,
                         census=self.census_planes(codes, lambda g: warp_at_offsets(g, disp, self.radius)))
        disp = self.flat_median(self.median(subpixel_step(disp, cost, self.radius, textured, margin=0.0,
                                                          refine_centre=self.centre_refine)), textured)
        return self.weighted_median(disp, gl)
