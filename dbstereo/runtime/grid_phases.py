"""The network at two phases of its grid (the manifest's ``network_phases``): the views as they
are and moved by half a cell of its 1/4-resolution grid, the two answers moved back and merged.

Why: the network matches on a 1/4-resolution grid, so its answer depends on where the scene lies
on that grid, not only on the scene. A whole-pixel shift of both views moves a third of the
rig's textured pixels by more than 1 px with no noise at all, where SGBM moves 0.3 %
(docs/experiments.md, "Where the flicker comes from"). Two phases half a cell apart are two
draws of that dependence; where they agree their mean is what the scene says with half the
draw's spread, and where they disagree (a depth edge that one phase put a cell further, a
repetitive texture) one of them is wrong and a mean would be wrong for both, so the more
confident answer is kept (the confidence is the probability mass around the regression's
peak). Measured on tiny 3.11.0 with the card commands (docs/experiments.md): textured flicker
on Aloe 5.77 -> 5.00 %, on the rig 16.12 -> 14.99 %, bad-2 lower on Aloe and the synthetic
test, for a second network pass.

Torch-free, provider-independent: the two phases run as one batch of the network block, and
the move and the merge are numpy.
"""

from __future__ import annotations

import numpy as np

# The second phase's move of both views, (dy, dx) in the pixels the network sees: half of its
# 1/4-resolution cell along both axes, the phase furthest from the first.
PHASE_SHIFT = (2, 2)
# Where the phases' disparities are at most this far apart they are averaged; elsewhere the
# more confident one is kept.
AGREE_PX = 1.0


def moved(x: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """(..., H, W) -> the same with its content moved down by ``dy`` and right by ``dx`` pixels,
    the first rows and columns replicated (the shape is kept)."""
    h, w = x.shape[-2:]
    pad = [(0, 0)] * (x.ndim - 2) + [(dy, 0), (dx, 0)]
    return np.pad(x, pad, mode="edge")[..., :h, :w]


def moved_back(x: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``moved``'s inverse where it is defined: content moved up by ``dy`` and left by ``dx``,
    the last rows and columns replicated."""
    h, w = x.shape[-2:]
    pad = [(0, 0)] * (x.ndim - 2) + [(0, dy), (0, dx)]
    return np.pad(x, pad, mode="edge")[..., dy:dy + h, dx:dx + w]


def merge_phases(first: list[np.ndarray], second: list[np.ndarray]) -> list[np.ndarray]:
    """Two phases' [disparity, confidence] (each (B, H, W), the second moved back already) ->
    one [disparity, confidence]: the mean of both where the disparities agree within
    ``AGREE_PX``, else the answer (and confidence) of the more confident phase, the first on a
    tie."""
    (d1, c1), (d2, c2) = first[:2], second[:2]
    agree = np.abs(d1 - d2) <= AGREE_PX
    keep_first = c1 >= c2
    half = np.float32(0.5)
    disp = np.where(agree, (d1 + d2) * half, np.where(keep_first, d1, d2)).astype(np.float32)
    conf = np.where(agree, (c1 + c2) * half, np.where(keep_first, c1, c2)).astype(np.float32)
    return [disp, conf, *first[2:]]
