"""Where the network is unsure and a strict SGBM is sure, SGBM's answer.

Why: the network's confidence is bimodal (on Aloe 14 % of the pixels where SGBM 3-way answers
are below 0.3, the rest mostly above 0.9), and on its unsure pixels, the edges of depth
discontinuities most of all, its answer is both often wrong and unstable: there it was off by
more than 2 px on 28.7 % of those pixels against SGBM's 22.1 %, and three quarters of Aloe's
textured flicker lies near a depth edge of its ground truth, where it flips between the surfaces
as the noise is drawn again (docs/experiments.md, "A strict SGBM where the network is unsure").
SGBM with its uniqueness and left-right checks and its speckle filter answers only where one
match stands out, and a match that stands out does not move with sensor noise. So a pixel whose
confidence is below ``CONFIDENCE_BELOW``, where SGBM answers within ``BOUND_PX`` of the network,
takes SGBM's disparity; everywhere else (the confident pixels, the flat walls SGBM leaves empty,
the matches SGBM makes far from the network's) the network's answer stands. The bound keeps
SGBM's own gross errors out (a wrong period of a repetitive pattern). The confidence output is
left as the network's: the fallback is a second opinion, not a calibrated one.

SGBM is the same matcher as the baseline's (``dbstereo.sgbm``), on the grey views, over the
range the network's answer spans. Torch-free: numpy and OpenCV.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..sgbm import sgbm_disparity

# Below this confidence the network counts as unsure (0.3 to 0.7 pick the same pixels on Aloe).
CONFIDENCE_BELOW = 0.5
# SGBM's answer is taken only within this many px of the network's.
BOUND_PX = 16.0


def grey_uint8(view: np.ndarray, value_range: tuple[float, float]) -> np.ndarray:
    """(3, H, W) float32 view in ``value_range`` -> (H, W) uint8 grey: the image's own 8-bit
    pixels again, made grey as the baseline makes them (OpenCV's RGB2GRAY)."""
    lo, hi = value_range
    rgb = (view.transpose(1, 2, 0) - np.float32(lo)) * np.float32(255.0 / (hi - lo))
    return cv2.cvtColor(np.clip(rgb + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)


def search_range(disp: np.ndarray, most: int) -> int:
    """SGBM's number of disparities (a multiple of 16) for an answer: a margin over the range
    the network's answer spans (the 99.9th percentile of its finite values), so SGBM's cost
    follows the scene; at most ``most`` (and never the view's width or more), 0 where not even
    16 fit."""
    finite = disp[np.isfinite(disp)]
    top = float(np.percentile(finite, 99.9)) if finite.size else 0.0
    want = int(np.ceil((min(max(top, 0.0), float(most)) * 1.1 + 8.0) / 16.0) * 16)
    fit = min(most, disp.shape[-1] - 1) // 16 * 16
    return min(want, fit) if fit >= 16 else 0


def with_fallback(disp: np.ndarray, conf: np.ndarray, left: np.ndarray, right: np.ndarray,
                  most: int, value_range: tuple[float, float] = (0.0, 1.0),
                  confidence_below: float = CONFIDENCE_BELOW, bound_px: float = BOUND_PX
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(B, H, W) disparity and confidence, (B, 3, H, W) views -> (disparity with the fallback,
    (B, H, W) bool: the pixels that took SGBM's answer); ``most``: the widest disparity SGBM
    may search (the pipeline's reach)."""
    out = disp.copy()
    taken = np.zeros(disp.shape, bool)
    for b in range(disp.shape[0]):
        nd = search_range(disp[b], most)
        if nd == 0:
            continue
        sgbm = sgbm_disparity(grey_uint8(left[b], value_range), grey_uint8(right[b], value_range), nd)
        take = np.isfinite(sgbm) & (conf[b] < confidence_below)
        take[take] &= np.abs(sgbm[take] - disp[b][take]) <= bound_px
        out[b][take] = sgbm[take]
        taken[b] = take
    return out, taken
