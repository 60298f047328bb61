"""The native windowed regression's numba kernel (regression.py runs it): module-level, so that
numba's cache finds it again in the next process (see guided_kernels.py). Imported only once
``native.numba_module()`` has pointed numba's cache directory at a writable place.

One pass per 1/4-resolution row over the D candidates' logit rows (contiguous in (D, h, w)):
their maximum and its first index, then one exponential per logit (upsampler_kernels'
polynomial ``exp_below``) summed three ways (all of them, inside the window, inside the window
times the candidate), without the graph's ten (D, h, w) intermediates.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .upsampler_kernels import exp_below

fjit = nb.njit(cache=True, nogil=True, fastmath=True)
pjit = nb.njit(cache=True, nogil=True, parallel=True)


@fjit
def regression_row(logits, y, radius, top, mode, e, bits, total, mass, moment, disp, conf):
    """Row y of (disparity, window mass): ``net/regression.py``'s windowed_regression."""
    d = logits.shape[0]
    first = logits[0, y]
    width = top.shape[0]
    for x in range(width):
        top[x] = first[x]
        mode[x] = np.float32(0.0)
    for k in range(1, d):  # the first maximum wins (ArgMax): a strict > , as a 0/1 factor
        row, kf = logits[k, y], np.float32(k)
        for x in range(width):
            up = np.float32(row[x] > top[x])
            mode[x] += (kf - mode[x]) * up
            top[x] = max(top[x], row[x])
    for x in range(width):
        total[x] = np.float32(0.0)
        mass[x] = np.float32(0.0)
        moment[x] = np.float32(0.0)
    r = np.float32(radius)
    for k in range(d):
        exp_below(logits[k, y], top, e, bits)
        kf = np.float32(k)
        for x in range(width):
            inside = e[x] * np.float32(abs(kf - mode[x]) <= r)
            total[x] += e[x]
            mass[x] += inside
            moment[x] += inside * kf
    for x in range(width):
        disp[x] = moment[x] / mass[x]
        conf[x] = mass[x] / total[x]


@pjit
def windowed_regression(logits, radius, out_disp, out_conf):
    """(D, h, w) logits -> out_disp (h, w) in 1/4 pixels, out_conf (h, w); rows in parallel."""
    _, h, w = logits.shape
    for y in nb.prange(h):
        top = np.empty(w, np.float32)
        mode = np.empty(w, np.float32)
        e = np.empty(w, np.float32)
        bits = np.empty(w, np.int32)
        total = np.empty(w, np.float32)
        mass = np.empty(w, np.float32)
        moment = np.empty(w, np.float32)
        regression_row(logits, y, radius, top, mode, e, bits, total, mass, moment, out_disp[y], out_conf[y])
