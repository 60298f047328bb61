"""A left-right check after the pipeline: the pixels of the left view that the right view does
not see get the background's disparity instead of the network's guess.

Why: where a foreground object hides the background from the right camera (the strip left of
every depth edge in the left view), nothing matches, and the network and the stage extend the
nearer surface over it: the "spill" beside the rig's board, the fat leaves of Aloe. Running the
same pipeline on the pair seen from the right camera (both views mirrored and swapped, the
answer mirrored back) gives the right view's disparity ``dr``. A left pixel x with disparity d
lands on x - d in the right view; where the right view sees something nearer there
(``dr(x - d) > d + threshold``), the left pixel is occluded, and it takes the lesser of the
nearest unoccluded disparities on its row, left and right of it: the background, which is what
an occluded pixel shows. Only that sign is filled: where the right view sees something farther,
either view may be the wrong one (a thin leaf the right pass missed), and filling those cost
Aloe accuracy (docs/experiments.md). The filled pixels' confidence is 0: they are guessed, not
matched. The right view runs through the same blocks as the left: a cheaper right pass (fast's,
at half resolution) flagged 2.4 times as many pixels on the synthetic test and made it worse.

Torch-free and vectorised in numpy (the fill is two running maxima of column indices).
"""

from __future__ import annotations

import numpy as np

# How much nearer (px) the right view's answer at a pixel's match must be for the pixel to count
# as occluded (2 and 6 px measured worse on Aloe and the synthetic test: docs/experiments.md).
LEFT_RIGHT_THRESHOLD = 3.0


def mirrored_pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, C, H, W) views -> the pair as the right camera's: the right view mirrored as the
    reference, the left mirrored as the other view (a positive disparity again)."""
    return np.ascontiguousarray(right[..., ::-1]), np.ascontiguousarray(left[..., ::-1])


def mirrored_back(disp: np.ndarray) -> np.ndarray:
    """The mirrored pair's answer (…, H, W) -> the right view's disparity, in its own columns."""
    return np.ascontiguousarray(disp[..., ::-1])


def occluded(disp_left: np.ndarray, disp_right: np.ndarray, threshold: float) -> np.ndarray:
    """(…, H, W) bool: the left pixels whose match in the right view is inside it and nearer than
    they are by more than ``threshold`` px."""
    w = disp_left.shape[-1]
    target = np.rint(np.arange(w, dtype=np.float32) - disp_left).astype(np.int64)
    inside = (target >= 0) & (target < w)
    seen = np.take_along_axis(disp_right, np.clip(target, 0, w - 1), axis=-1)
    return inside & (seen > disp_left + np.float32(threshold))


def fill_from_background(disp: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """(…, H, W) disparity with each hole set to the lesser of the nearest non-hole values left
    and right of it on its row (the one side's where the other has none; a row of holes only is
    kept as it is)."""
    w = disp.shape[-1]
    cols = np.arange(w, dtype=np.int64)
    last_left = np.maximum.accumulate(np.where(holes, -1, cols), axis=-1)
    # The same from the right: on the mirrored row, the last non-hole's mirrored column.
    next_right = w - 1 - np.maximum.accumulate(np.where(holes[..., ::-1], -1, cols), axis=-1)[..., ::-1]
    big = np.float32(np.inf)
    from_left = np.where(last_left >= 0, np.take_along_axis(disp, np.clip(last_left, 0, w - 1), axis=-1), big)
    from_right = np.where(next_right <= w - 1, np.take_along_axis(disp, np.clip(next_right, 0, w - 1), axis=-1), big)
    fill = np.minimum(from_left, from_right)
    return np.where(holes & np.isfinite(fill), fill, disp).astype(np.float32)


def checked(disp_left: np.ndarray, disp_right: np.ndarray, threshold: float,
            confidence: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The left answer with its occluded pixels filled from the background, its confidence 0
    there, and the occlusion mask."""
    holes = occluded(disp_left, disp_right, threshold)
    disp = fill_from_background(disp_left, holes)
    if confidence is not None:
        confidence = np.where(holes, np.float32(0.0), confidence).astype(np.float32)
    return disp, confidence, holes
