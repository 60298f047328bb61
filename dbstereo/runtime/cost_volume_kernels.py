"""The native cost volume's numba kernel (cost_volume.py runs it): module-level, so that numba's
cache finds it again in the next process (see guided_kernels.py). Imported only once
``native.numba_module()`` has pointed numba's cache directory at a writable place."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True, parallel=True, fastmath=True)
def groupwise_correlation(left, right, groups, candidates, out):
    """out[g, d, y, x] = mean over the channels k of group g of left[k, y, x] * right[k, y, x - d],
    0 where x - d < 0 (net/cost_volume.py's zero padding). (C, h, w) -> (G, D, h, w); one task per
    group and row, each output row accumulated over its group's channels while it is in cache."""
    c, h, w = left.shape
    per = c // groups
    inv = np.float32(1.0 / per)
    for t in nb.prange(groups * h):
        g, y = t // h, t % h
        for d in range(candidates):
            row = out[g, d, y]
            for x in range(w):
                row[x] = np.float32(0.0)
            for k in range(g * per, (g + 1) * per):
                lrow, rrow = left[k, y], right[k, y]
                for x in range(w - d):
                    row[x + d] += lrow[x + d] * rrow[x]
            for x in range(w):
                row[x] *= inv
