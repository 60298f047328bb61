"""The guided full-resolution stage (net/guided_matching.py) as native CPU code (numba).

Why: in the exported graph the stage scores 49 hypothesis planes at full resolution with 25-30
elementwise ops each, and onnxruntime's CPU provider fuses none of them: every op streams the
whole plane through memory. Here each plane's cost is made row by row (warp, intensity and
gradient residual, the guided filter's 2x2 pooling) and filtered on the half-resolution grid
as its rows arrive (the filter's boxes through rings of a few rows), so a plane never leaves
the cache; one last pass upsamples every plane's aggregated cost, adds the prior and keeps the
best hypothesis per pixel. Planes run in parallel over the cores.

Two things decide the kernels' speed more than their arithmetic (measured in guided_kernels.py's
docstrings): an array index numba cannot prove non-negative gets a wrap-around branch that stops
a loop vectorising, and a select per element (``a if c < b else b``) is left scalar; the
kernels count indices from 0 up and blend with bit masks.

Same numbers as the graph up to float rounding (sums in another order): its argmin and margins
may flip at near-tie pixels (tests/test_native_stage.py counts them). Only the shipped settings
are implemented (the filter fitted on 2x2-pooled images, its output upsampled); ``supports``
says whether a manifest's stage can run here. The kernels are in guided_kernels.py (module
level, where numba's cache finds them again in the next process); this module sets them up.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from .guided_settings import (
    FILTER_EPS,
    FILTER_RADIUS,
    GRADIENT_WEIGHT,
    MIN_TEXTURE,
    NORMALIZE_EPS,
    NORMALIZE_WINDOW,
    TEXTURE_WINDOW,
    StageSettings,
)
from .median_filter import flat_median, median_passes
from .native import RUN_LOCK, numba_module
from .view_smoothing import smooth_views


def kernels() -> ModuleType:
    """The kernels' module (numba compiles each kernel on first use and caches it to
    NUMBA_CACHE_DIR), imported once the cache directory is set."""
    numba_module()  # the cache directory first: see native.numba_module
    from . import guided_kernels

    return guided_kernels


class GuidedStage:
    """The stage for one model's settings: ``__call__(disp, left, right)`` on (H, W) float32
    disparity and (3, H, W) float32 RGB views in [0, 1], H and W even (the runner's padding)."""

    def __init__(self, settings: StageSettings) -> None:
        self.s = settings
        self.k = kernels()
        dx, dy = [0], [0]
        for step in settings.steps if settings.rounds else ():
            for ddx, ddy in ((step, 0), (-step, 0), (0, step), (0, -step)):
                dx.append(ddx)
                dy.append(ddy)
        self.dx, self.dy = np.array(dx, np.int64), np.array(dy, np.int64)

    def __call__(self, disp: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        with RUN_LOCK:
            return self._run(disp, left, right)

    def _run(self, disp: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        k, s = self.k, self.s
        left = np.ascontiguousarray(left, dtype=np.float32)  # one compiled signature
        right = np.ascontiguousarray(right, dtype=np.float32)
        if s.view_sigma > 0:
            left, right = smooth_views(left, s.view_sigma), smooth_views(right, s.view_sigma)
        scale = np.float32(1.0 - GRADIENT_WEIGHT)
        gl, nl, nrp, usable = k.prepare(left, right, NORMALIZE_WINDOW, np.float32(NORMALIZE_EPS), scale,
                                        TEXTURE_WINDOW, np.float32(MIN_TEXTURE))
        h, w = gl.shape
        # The guide's 2x2 means summed in PyTorch's order (avg_pool2d: bit for bit the same), not
        # wide_range.downsample_views' OpenCV area resize, which differs in the last bit on a fifth
        # of the pixels and would move near-tie flips against the torch stage the tests compare.
        small = (gl.reshape(h // 2, 2, w // 2, 2)[:, 0, :, 0] + gl.reshape(h // 2, 2, w // 2, 2)[:, 0, :, 1]
                 + gl.reshape(h // 2, 2, w // 2, 2)[:, 1, :, 0] + gl.reshape(h // 2, 2, w // 2, 2)[:, 1, :, 1])
        small = np.ascontiguousarray(small / np.float32(4.0), dtype=np.float32)
        n = 2 * (FILTER_RADIUS // 2) + 1
        mean_i = k.box_mean(small, n)
        var = np.maximum(k.box_mean(small * small, n) - mean_i * mean_i, np.float32(0.0))
        inv_var = (np.float32(1.0) / (var + np.float32(FILTER_EPS))).astype(np.float32)
        disp = np.ascontiguousarray(disp, dtype=np.float32)
        prior = disp
        cap = -1.0 if s.prior_cap is None else s.prior_cap
        flat = s.prior_weight if s.flat_prior_weight is None else s.flat_prior_weight
        weight = np.where(usable, np.float32(s.prior_weight), np.float32(flat)).astype(np.float32)
        cw = np.float32(s.census_weight)
        if cw > 0:  # the codes of both views (net/census.py), the right one's padded as nrp is
            cl, crp = k.census_codes(nl, 0), k.census_codes(np.ascontiguousarray(nrp[:, 2:-2]), 2)
        else:
            cl = crp = np.zeros((1, 1, 1), np.float32)
        for _ in range(s.rounds if len(self.dx) > 1 else 0):
            disp = k.propagate(disp, prior, nl, nrp, small, mean_i, inv_var, n, self.dx, self.dy,
                                  weight, cap, s.switch_margin, cl, crp, cw)
        disp = median_passes(k.search(disp, nl, nrp, small, mean_i, inv_var, n, s.radius, usable,
                                        s.centre_refine, cl, crp, cw), s.median_passes)
        disp = flat_median(disp, usable, s.flat_median_passes)
        if s.weighted_median_passes:
            from .weighted_median import weighted_medians  # numba's cache set up by kernels()

            disp = weighted_medians(disp, gl, s.weighted_median_passes, s.weighted_median_sigma)
        return disp
