"""The network at two phases of its grid (the manifest's ``network_phases``): the views as they
are and moved by half a cell of its 1/4-resolution grid, the two answers moved back and merged.

Why: the network matches on a 1/4-resolution grid, so its answer depends on where the scene lies
on that grid, not only on the scene. A whole-pixel shift of both views moves a third of the
rig's textured pixels by more than 1 px with no noise at all, where SGBM moves 0.3 %
(docs/experiments.md, "Where the flicker comes from"). Two phases half a cell apart are two
draws of that dependence; where they agree their mean is what the scene says with less of the
draw's spread, and where they split (a depth edge that one phase put a cell further, a
repetitive texture) one of them is wrong and a mean would be wrong for both, so the more
confident answer takes the weight (the confidence is the probability mass around the
regression's peak). The merge is continuous: a hard switch turned the 1e-4 px by which the
network's two implementations differ into differences over 0.5 px on 0.64 % of a rig pair's
pixels with s (``python -m bench.parity``). Measured on tiny 3.11.0 with the card commands
(docs/experiments.md): textured flicker on Aloe 5.77 -> 4.46 %, on the rig 16.12 -> 14.50 %,
the rig's corners over 3 px 2.51 -> 2.21 %, for a second network pass.

Torch-free, provider-independent: the two phases run as one batch of the network block, and
the move and the merge are numpy.
"""

from __future__ import annotations

import numpy as np

# The second phase's move of both views, (dy, dx) in the pixels the network sees: half of its
# 1/4-resolution cell along both axes, the phase furthest from the first.
PHASE_SHIFT = (2, 2)
# The merge, continuous so that the near-equal inputs two implementations of the network give
# (about 1e-4 px apart) give near-equal answers: the phases' weights go from half each where the
# disparities are at most AGREE_PX apart to the more confident phase's alone where they are
# SPLIT_PX apart or more, linearly between; and the more confident phase takes all of the
# weight where the confidences differ by CONFIDENCE_BAND / 2 or more, linearly between.
AGREE_PX, SPLIT_PX = 0.5, 1.5
CONFIDENCE_BAND = 0.02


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


def first_weight(first: list[np.ndarray], second: list[np.ndarray]) -> np.ndarray:
    """Each pixel's weight of the first phase in the merge, in [0, 1] (see the constants)."""
    (d1, c1), (d2, c2) = first[:2], second[:2]
    split = np.clip((np.abs(d1 - d2) - AGREE_PX) / np.float32(SPLIT_PX - AGREE_PX), 0.0, 1.0)
    more_confident = np.clip((c1 - c2) / np.float32(CONFIDENCE_BAND) + np.float32(0.5), 0.0, 1.0)
    return ((1 - split) * np.float32(0.5) + split * more_confident).astype(np.float32)


def merge_phases(first: list[np.ndarray], second: list[np.ndarray]) -> list[np.ndarray]:
    """Two phases' [disparity, confidence] (each (B, H, W), the second moved back already) ->
    one [disparity, confidence], each the two phases' weighted by ``first_weight``: their mean
    where the disparities agree, the more confident phase's where they split."""
    w = first_weight(first, second)
    return [(w * a + (1 - w) * b).astype(np.float32) for a, b in zip(first[:2], second[:2], strict=True)] + list(first[2:])
