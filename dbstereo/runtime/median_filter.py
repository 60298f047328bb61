"""The guided stage's last step: a 5x5 median of its answer, ``guided_median_passes`` times.

Why: the network's 1/4-resolution answer wobbles by a pixel or two with the image's phase on
that grid and with sensor noise, most inside weakly textured patches, and the stage keeps that
wobble wherever its costs cannot tell the hypotheses apart. A median removes isolated wobble
and speckle while it keeps a step edge where it is (a median of a step is the step), and it
never moves an answer by more than its neighbours' spread: two inputs that differ by at most
e anywhere give answers that differ by at most e, so the graph and native stages' near-tie
flips are not amplified either. Measured on tiny's shipped weights (docs/experiments.md):
Aloe's textured flicker 13.30 -> 8.36 % with one pass and bad-2 12.27 -> 11.46 %.

Torch-free (cv2.medianBlur, borders replicated); net/median_filter.py is the torch
implementation (the same selection, the same borders) that the stage graph exports.
"""

from __future__ import annotations

import cv2
import numpy as np

MEDIAN_WINDOW = 5


def median_passes(disp: np.ndarray, passes: int) -> np.ndarray:
    """(H, W) float32 disparity -> the same after ``passes`` 5x5 medians (0: unchanged)."""
    for _ in range(passes):
        disp = cv2.medianBlur(np.ascontiguousarray(disp, dtype=np.float32), MEDIAN_WINDOW)
    return disp
