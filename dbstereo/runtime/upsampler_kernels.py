"""The native context upsampler's numba kernels (context_upsampler.py runs them): module-level,
so that numba's cache finds them again in the next process (see guided_kernels.py). Imported only
once ``native.numba_module()`` has pointed numba's cache directory at a writable place.

One pass per full-resolution row: the nine weights' logits (the pixel-shuffled feature part plus
the image part), their softmax, and the convex combination of the 3x3 neighbourhood of the 1/4
disparity and confidence, without the graph's nine full-resolution planes of each intermediate.
The exponential is a polynomial (``exp_below``) because numba has no vectorised exp here:
libm's is called once per element.
"""

from __future__ import annotations

import numba as nb
import numpy as np

fjit = nb.njit(cache=True, nogil=True, fastmath=True)
pjit = nb.njit(cache=True, nogil=True, parallel=True)

# 4: the upsampler's factor (1/4 resolution -> full), 9: the 3x3 neighbourhood.
FACTOR, TAPS = 4, 9
LOG2E = np.float32(1.4426950408889634)
LN2_HI, LN2_LO = np.float32(0.693145751953125), np.float32(1.428606765330187e-06)


@fjit
def exp_below(x, top, out, bits):
    """out = exp(x - top) for x <= top (below -87, where float32's exp underflows, exp(-87)): 2^n
    times a degree-6 Taylor polynomial on |r| <= ln(2)/2 (relative error under 2e-7). ``bits``:
    an int32 scratch row whose float32 view carries 2^n."""
    scale = bits.view(np.float32)
    for i in range(x.shape[0]):
        v = max(x[i] - top[i], np.float32(-87.0))
        n = np.floor(v * LOG2E + np.float32(0.5))
        r = (v - n * LN2_HI) - n * LN2_LO
        p = np.float32(1.0) + r * (np.float32(1.0) + r * (np.float32(0.5) + r * (
            np.float32(1.0 / 6) + r * (np.float32(1.0 / 24) + r * (np.float32(1.0 / 120)
                                                                   + r * np.float32(1.0 / 720))))))
        bits[i] = (np.int32(n) + np.int32(127)) << 23
        out[i] = p
    for i in range(x.shape[0]):
        out[i] *= scale[i]


@fjit
def neighbour_rows(q4, y4, out):
    """out[k] (TAPS, W): the 3x3 neighbour k (row-major, replicate border) of each full-resolution
    pixel of a row in 1/4 row ``y4``, nearest-upsampled along the row (4 pixels per 1/4 pixel)."""
    h, w = q4.shape
    for k in range(TAPS):
        yy = min(max(y4 + k // 3 - 1, 0), h - 1)
        for x4 in range(w):
            v = q4[yy, min(max(x4 + k % 3 - 1, 0), w - 1)]
            for i in range(FACTOR):
                out[k, FACTOR * x4 + i] = v


@fjit
def logits_row(from_features, from_image, y, out):
    """out[k] = pixel_shuffle(from_features, 4)[k, y] + from_image[k, y] for the 9 weights."""
    w = from_features.shape[2]
    y4, iy = y // FACTOR, y % FACTOR
    for k in range(TAPS):
        base = k * FACTOR * FACTOR + iy * FACTOR
        for x4 in range(w):
            for i in range(FACTOR):
                out[k, FACTOR * x4 + i] = from_features[base + i, y4, x4]
        img = from_image[k, y]
        row = out[k]
        for x in range(row.shape[0]):
            row[x] += img[x]


@fjit
def combine_row(logits, nd, nc, top, e, bits, total, disp, conf):
    """The softmax of the row's 9 logits and the convex combinations of the neighbours nd, nc."""
    width = top.shape[0]
    for x in range(width):
        top[x] = logits[0, x]
    for k in range(1, TAPS):
        row = logits[k]
        for x in range(width):
            top[x] = max(top[x], row[x])
    for x in range(width):
        total[x] = np.float32(0.0)
        disp[x] = np.float32(0.0)
        conf[x] = np.float32(0.0)
    for k in range(TAPS):
        exp_below(logits[k], top, e, bits)
        dk, ck = nd[k], nc[k]
        for x in range(width):
            total[x] += e[x]
            disp[x] += e[x] * dk[x]
            conf[x] += e[x] * ck[x]
    for x in range(width):
        inv = np.float32(1.0) / total[x]
        disp[x] *= inv
        conf[x] *= inv


@pjit
def convex_upsample(disp4, conf4, from_features, from_image, bands, out_disp, out_conf):
    """(h, w) 1/4 disparity (in full-resolution pixels) and confidence, the logit parts (144, h, w)
    and (9, 4h, 4w) -> out_disp, out_conf (4h, 4w); ``bands`` parallel tasks of whole 1/4 rows."""
    h, w = disp4.shape
    width = FACTOR * w
    per = (h + bands - 1) // bands
    for b in nb.prange(bands):
        logits = np.empty((TAPS, width), np.float32)
        nd = np.empty((TAPS, width), np.float32)
        nc = np.empty((TAPS, width), np.float32)
        top = np.empty(width, np.float32)
        e = np.empty(width, np.float32)
        total = np.empty(width, np.float32)
        bits = np.empty(width, np.int32)
        for y4 in range(b * per, min(h, (b + 1) * per)):
            neighbour_rows(disp4, y4, nd)
            neighbour_rows(conf4, y4, nc)
            for y in range(FACTOR * y4, FACTOR * y4 + FACTOR):
                logits_row(from_features, from_image, y, logits)
                combine_row(logits, nd, nc, top, e, bits, total, out_disp[y], out_conf[y])
