"""The guided stage's last steps: a 5x5 median of its answer, ``guided_median_passes`` times,
then, where the view is too flat to match, a wider median (``flat_median``).

Why: the network's 1/4-resolution answer wobbles by a pixel or two with the image's phase on
that grid and with sensor noise, most inside weakly textured patches, and the stage keeps that
wobble wherever its costs cannot tell the hypotheses apart. A median removes isolated wobble
and speckle while it keeps a step edge where it is (a median of a step is the step), and it
never moves an answer by more than its neighbours' spread: two inputs that differ by at most
e anywhere give answers that differ by at most e, so the graph and native stages' near-tie
flips are not amplified either. Measured on tiny's shipped weights (docs/experiments.md):
Aloe's textured flicker 13.30 -> 8.36 % with one pass and bad-2 12.27 -> 11.46 %.

Where the left view has too little texture for the stage to place a sub-pixel answer (its
texture mask: smoothed grey's 7x7 standard deviation at most MIN_TEXTURE), no cost pins the
answer, and the network's wobble there is blobs a few pixels wide, wider than a 5x5 window:
``flat_median`` takes those pixels from the same medians run on the answer at half resolution
(a 10x10 window in the views' pixels), where textured pixels keep theirs. Measured on tiny
with the card commands (docs/experiments.md): textured flicker on the rig 23.39 -> 18.31 %, on
the synthetic test 7.66 -> 5.21 %, on Aloe 7.15 -> 6.70 %, for 0.07 points of Aloe's bad-2.

Torch-free (cv2.medianBlur, borders replicated); net/median_filter.py is the torch
implementation (the same selection, the same borders) that the stage graph exports.
"""

from __future__ import annotations

import cv2
import numpy as np

from .wide_range import downsample_views, upsample

MEDIAN_WINDOW = 5


def median_passes(disp: np.ndarray, passes: int) -> np.ndarray:
    """(H, W) float32 disparity -> the same after ``passes`` 5x5 medians (0: unchanged)."""
    for _ in range(passes):
        disp = cv2.medianBlur(np.ascontiguousarray(disp, dtype=np.float32), MEDIAN_WINDOW)
    return disp


def half_resolution_median(disp: np.ndarray, passes: int) -> np.ndarray:
    """(H, W) float32, H and W even -> ``passes`` 5x5 medians of its 2x2 means, bilinearly
    upsampled back (half-pixel centres, borders replicated): the wide-range pass's own
    resampling (wide_range.downsample_views and upsample)."""
    h, w = disp.shape
    small = downsample_views(disp[None, None])[0, 0]
    return upsample(median_passes(small, passes)[None], h, w)[0]


def flat_median(disp: np.ndarray, textured: np.ndarray, passes: int) -> np.ndarray:
    """(H, W) float32 disparity and the stage's (H, W) texture mask -> the disparity with its
    flat pixels taken from ``half_resolution_median`` (0 passes: unchanged)."""
    if passes <= 0:
        return disp
    return np.where(textured, disp, half_resolution_median(disp, passes))
