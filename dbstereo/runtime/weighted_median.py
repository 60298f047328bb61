"""The guided stage's last step natively (numba): image-guided weighted medians of its answer
(``guided_weighted_median_passes``); net/weighted_median.py is the torch implementation that the
stage graphs export. Imported only once ``native.numba_module()`` has set numba's cache up.

Why: on Aloe, four in five of the textured pixels whose answer moves by more than 1 px between
two frames of a static sequence lie within 4 px of a depth edge, where a third of the textured
pixels are: where the network's 1/4 grid and the noise put the boundary decides, pixel by pixel,
whether a pixel takes the foreground's disparity or the background's. A median weighed by how
alike the grey view is across its window (a joint weighted median, as in cost-volume filtering's
post-processing) moves the boundary onto the view's own edge, which noise and a whole-pixel
shift move with the scene: the answer's edge then does too. A plain median's window straddles
the edge and keeps the boundary where it was.

The function, the same in both implementations: each pixel's samples are the answer at
``WEIGHTED_MEDIAN_OFFSETS`` (13, every second pixel of a diamond of radius 4; borders
replicated), each weighed by (1 - (g_q - g_p)^2 / (32 sigma^2))^16 (clamped at 0: a Gaussian of
sigma, in ops that vectorise) on the stage's grey guide g; the answer is the smallest sample
whose samples at most as large weigh at least half of the total, where the samples span at
least ``WEIGHTED_MEDIAN_MIN_RANGE`` px; elsewhere the pixel keeps its value (it could move by
less than that), and the kernel does not spend its S^2 comparisons there.
Sums in another order may flip the choice where that weight is within float rounding of half.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .guided_kernels import fjit, pjit
from .guided_settings import WEIGHTED_MEDIAN_MIN_RANGE, WEIGHTED_MEDIAN_OFFSETS, WEIGHTED_MEDIAN_RADIUS, weight_scale

# The samples' offsets as the kernels take them.
DY = np.array([o[0] for o in WEIGHTED_MEDIAN_OFFSETS], np.int64)
DX = np.array([o[1] for o in WEIGHTED_MEDIAN_OFFSETS], np.int64)


@fjit
def rank_select(vals, wts, n, out):
    """The weighted median of the first ``n`` columns of (S, N) samples and weights into
    ``out``: each sample's weight of the samples before it in (value, index) order, plus its
    own, then the least sample whose sum reaches half the total. Each pair is compared once
    (p < q: p comes first where v_p <= v_q, q first otherwise); a sample that does not reach
    half is pushed out of the minimum by adding BIG (numba leaves a select per element scalar).
    Ties take the same value either way, so this is the sorted definition's answer."""
    s = vals.shape[0]
    big = np.float32(3.0e38)
    below = np.empty((s, n), np.float32)
    half = np.zeros(n, np.float32)
    for q in range(s):
        wq, bq = wts[q], below[q]
        for x in range(n):
            bq[x] = wq[x]
            half[x] += wq[x]
    for x in range(n):
        half[x] *= np.float32(0.5)
    for q in range(s):
        vq, wq, bq = vals[q], wts[q], below[q]
        for p in range(q):
            vp, wp, bp = vals[p], wts[p], below[p]
            for x in range(n):
                m = np.float32(vp[x] <= vq[x])
                bq[x] += wp[x] * m
                bp[x] += wq[x] - wq[x] * m
    for x in range(n):
        out[x] = big
    for q in range(s):
        vq, bq = vals[q], below[q]
        for x in range(n):
            out[x] = min(out[x], vq[x] + big * np.float32(bq[x] < half[x]))


@pjit
def weighted_median_pass(padded, weights, dy, dx, radius, min_range):
    """One pass: (H + 2r, W + 2r) float32 disparity, borders replicated, and (S, H, W) float32
    sample weights -> (H, W). Rows in parallel; in each row only the pixels whose samples span
    at least ``min_range`` are gathered (``rank_select``: the work is S^2 per pixel), the others
    keep their value."""
    s, h, w = weights.shape
    out = np.empty((h, w), np.float32)
    for y in nb.prange(h):
        lo = np.full(w, np.float32(3.0e38), np.float32)
        hi = np.full(w, np.float32(-3.0e38), np.float32)
        for k in range(s):
            src = padded[y + radius + dy[k], radius + dx[k] : radius + dx[k] + w]
            for x in range(w):
                lo[x] = min(lo[x], src[x])
                hi[x] = max(hi[x], src[x])
        active = np.empty(w, np.int64)
        n = 0
        for x in range(w):
            if hi[x] - lo[x] >= min_range:
                active[n] = x
                n += 1
        row = out[y]
        centre = padded[y + radius, radius : radius + w]
        for x in range(w):
            row[x] = centre[x]
        if n == 0:
            continue
        vals = np.empty((s, n), np.float32)
        wts = np.empty((s, n), np.float32)
        for k in range(s):
            src, wsrc = padded[y + radius + dy[k], radius + dx[k] : radius + dx[k] + w], weights[k, y]
            dv, dw = vals[k], wts[k]
            for t in range(n):
                dv[t] = src[active[t]]
                dw[t] = wsrc[active[t]]
        picked = np.empty(n, np.float32)
        rank_select(vals, wts, n, picked)
        for t in range(n):
            row[active[t]] = picked[t]
    return out


@pjit
def sample_weights_kernel(padded, guide, dy, dx, radius, scale):
    """(S, H, W): (1 - scale (g_q - g_p)^2)^16, clamped at 0 (``weight_scale``), for each sample q
    of each pixel p: four squarings, which vectorise, where numba calls exp once per element
    (rows in parallel)."""
    h, w = guide.shape
    s = dy.shape[0]
    out = np.empty((s, h, w), np.float32)
    for y in nb.prange(h):
        g = guide[y]
        for k in range(s):
            src, o = padded[y + radius + dy[k], radius + dx[k] : radius + dx[k] + w], out[k, y]
            for x in range(w):
                diff = src[x] - g[x]
                v = max(np.float32(1.0) - scale * diff * diff, np.float32(0.0))
                v = v * v
                v = v * v
                v = v * v
                o[x] = v * v
    return out


def weighted_medians(disp: np.ndarray, guide: np.ndarray, passes: int, sigma: float) -> np.ndarray:
    """(H, W) float32 disparity after ``passes`` weighted medians guided by (H, W) grey ``guide``
    (0 passes: unchanged); the weights once, for every pass."""
    if passes <= 0:
        return disp
    if not sigma > 0:
        raise ValueError(f"the weighted median's sigma is > 0, not {sigma!r}")
    r = WEIGHTED_MEDIAN_RADIUS
    guide = np.asarray(guide, dtype=np.float32)
    weights = sample_weights_kernel(np.pad(guide, r, mode="edge"), guide, DY, DX, r, np.float32(weight_scale(sigma)))
    for _ in range(passes):
        padded = np.pad(np.asarray(disp, dtype=np.float32), r, mode="edge")
        disp = weighted_median_pass(padded, weights, DY, DX, r, np.float32(WEIGHTED_MEDIAN_MIN_RANGE))
    return disp
