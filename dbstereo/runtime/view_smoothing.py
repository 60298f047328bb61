"""The Gaussian the guided stage smooths its views with before it scores any hypothesis
(``guided_view_sigma``): one kernel for every implementation (this module's numpy and OpenCV,
net/guided_matching.py's depthwise convolutions), reflected at the borders as OpenCV's
BORDER_REFLECT_101 and torch's "reflect" padding both do. Torch-free.

Why: the stage picks, per pixel, the cheapest of a few disparity hypotheses, and sigma-2 sensor
noise was enough to flip near ties; on Aloe the stage took the network's 4.5 % of textured pixels
moving by more than 1 px between noisy frames to 12.4 %. Smoothed views (sigma 0.7) cut that to
9.1 % and lowered bad-2 (``python -m bench.flicker_sources``; docs/experiments.md). The
network's pass at the working resolution may smooth its views too (the manifest's
``network_view_sigma``, executor.py): sensor noise then moves its answer less."""

from __future__ import annotations

import math

import cv2
import numpy as np


def gaussian_kernel(sigma: float) -> np.ndarray:
    """1-D float32 weights over +-ceil(3 sigma) px, summing to 1."""
    radius = max(1, math.ceil(3.0 * sigma))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-(x * x) / (2.0 * sigma * sigma))
    return (k / k.sum()).astype(np.float32)


def smooth_views(chw: np.ndarray, sigma: float) -> np.ndarray:
    """(C, H, W) float32 -> the same, each plane smoothed (separable; borders reflected without
    repeating the edge pixel)."""
    k = gaussian_kernel(sigma)
    return np.stack([cv2.sepFilter2D(np.ascontiguousarray(plane), cv2.CV_32F, k, k, borderType=cv2.BORDER_REFLECT_101)
                     for plane in chw])


def smooth_batch(views: np.ndarray, sigma: float) -> np.ndarray:
    """(B, C, H, W) float32 -> the same, each view smoothed as ``smooth_views``; unchanged at 0."""
    if sigma <= 0:
        return views
    return np.stack([smooth_views(v, sigma) for v in views])
