"""The native stage's numba kernels (guided_stage.py runs them): module-level functions, so
that numba's cache finds them again in the next process.

Why a module of its own: numba caches a compiled function under its module and qualified name
plus the types it was called with; functions defined inside another function (closures, as
these were) are looked up by objects that differ in every process, so each process compiled
every kernel again (about 45 s on 2 cores before a replica turned ready, every test server
too). Imported only once ``guided_stage._numba()`` has pointed numba's cache directory at a
writable place: numba is optional, and this module needs it.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .guided_stage import GRADIENT_WEIGHT, MAX_GRADIENT, MAX_INTENSITY

njit = nb.njit(cache=True, nogil=True)
pjit = nb.njit(cache=True, nogil=True, parallel=True)
fjit = nb.njit(cache=True, nogil=True, fastmath=True)
prange = nb.prange


@fjit
def add_rows(acc, row, sign):
    for c in range(acc.shape[0]):
        acc[c] += sign * row[c]


@fjit
def scale_rows(out, acc, inv):
    for c in range(out.shape[0]):
        out[c] = np.float32(acc[c] * inv)


@njit
def box_mean(x, n):
    """Mean over the in-image part of an n x n box, separably ((1 x n) then (n x 1)) with
    running sums: two adds per pixel and pass, whatever n."""
    h, w = x.shape
    r = n // 2
    tmp = np.empty((h, w), np.float32)
    for y in range(h):
        s = 0.0  # float64 running sums: no drift along a row
        for k in range(min(r, w)):
            s += x[y, k]
        for c in range(w):
            if c + r < w:
                s += x[y, c + r]
            if c - r - 1 >= 0:
                s -= x[y, c - r - 1]
            tmp[y, c] = np.float32(s / (min(w, c + r + 1) - max(0, c - r)))
    out = np.empty((h, w), np.float32)
    acc = np.zeros(w, np.float64)
    for k in range(min(r, h)):
        for c in range(w):
            acc[c] += tmp[k, c]
    for y in range(h):
        cnt = min(h, y + r + 1) - max(0, y - r)
        add, sub = y + r, y - r - 1
        for c in range(w):
            v = acc[c]
            if add < h:
                v += tmp[add, c]
            if sub >= 0:
                v -= tmp[sub, c]
            acc[c] = v
            out[y, c] = np.float32(v / cnt)
    return out


@njit
def contrast_normalize(g, n, eps, scale):
    mean = box_mean(g, n)
    sq = box_mean(g * g, n)
    h, w = g.shape
    out = np.empty((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            var = max(sq[y, x] - mean[y, x] * mean[y, x], np.float32(0.0))
            out[y, x] = scale * ((g[y, x] - mean[y, x]) / (np.sqrt(var) + eps))
    return out


@njit
def box_mean2(x1, x2, n):
    """box_mean of two planes in one sweep (the filter's pairs: p and I p, then a and b),
    float64 running sums; the vertical pass runs along whole rows (vectorised)."""
    h, w = x1.shape
    r = n // 2
    t1 = np.empty((h, w), np.float32)
    t2 = np.empty((h, w), np.float32)
    for y in range(h):
        s1 = 0.0
        s2 = 0.0
        for k in range(min(r, w)):
            s1 += x1[y, k]
            s2 += x2[y, k]
        for c in range(w):
            if c + r < w:
                s1 += x1[y, c + r]
                s2 += x2[y, c + r]
            if c - r - 1 >= 0:
                s1 -= x1[y, c - r - 1]
                s2 -= x2[y, c - r - 1]
            inv = 1.0 / (min(w, c + r + 1) - max(0, c - r))
            t1[y, c] = np.float32(s1 * inv)
            t2[y, c] = np.float32(s2 * inv)
    o1 = np.empty((h, w), np.float32)
    o2 = np.empty((h, w), np.float32)
    a1 = np.zeros(w, np.float64)
    a2 = np.zeros(w, np.float64)
    for k in range(min(r, h)):
        add_rows(a1, t1[k], 1.0)
        add_rows(a2, t2[k], 1.0)
    for y in range(h):
        if y + r < h:
            add_rows(a1, t1[y + r], 1.0)
            add_rows(a2, t2[y + r], 1.0)
        if y - r - 1 >= 0:
            add_rows(a1, t1[y - r - 1], -1.0)
            add_rows(a2, t2[y - r - 1], -1.0)
        inv = 1.0 / (min(h, y + r + 1) - max(0, y - r))
        scale_rows(o1[y], a1, inv)
        scale_rows(o2[y], a2, inv)
    return o1, o2


@njit
def guided_small(pixel_small, small, mean_i, inv_var, n):
    """The guided filter's output on the pooled grid for one plane's pooled cost."""
    mean_p, ip = box_mean2(pixel_small, small * pixel_small, n)
    hh, ww = small.shape
    a = np.empty((hh, ww), np.float32)
    b = np.empty((hh, ww), np.float32)
    for y in range(hh):
        for x in range(ww):
            av = (ip[y, x] - mean_i[y, x] * mean_p[y, x]) * inv_var[y, x]
            a[y, x] = av
            b[y, x] = mean_p[y, x] - av * mean_i[y, x]
    ma, mb = box_mean2(a, b, n)
    return ma * small + mb


@fjit
def shifted_row(drow, dx, out):
    """out[x] = drow[x + dx], edge-replicated."""
    w = drow.shape[0]
    for x in range(w):
        out[x] = drow[min(max(x + dx, 0), w - 1)]


@fjit
def pool_residual_row(res, w, pixrow, pooled_row):
    """One row's per-pixel cost from its residual ``res`` (length w + 1, res[w] = 0): the
    capped intensity term plus the capped forward difference (no gradient term in the last
    column), added pairwise into its row of the 2x2-pooled grid."""
    scale = np.float32(1.0 - GRADIENT_WEIGHT)
    cap_i, cap_g = scale * np.float32(MAX_INTENSITY), scale * np.float32(MAX_GRADIENT)
    gw = np.float32(GRADIENT_WEIGHT / (1.0 - GRADIENT_WEIGHT))
    for x in range(w - 1):
        pixrow[x] = min(abs(res[x]), cap_i) + min(abs(res[x + 1] - res[x]), cap_g) * gw
    pixrow[w - 1] = min(abs(res[w - 1]), cap_i)
    for i in range(w // 2):
        pooled_row[i] += pixrow[2 * i] + pixrow[2 * i + 1]


@fjit
def filter_pooled(pooled, small, mean_i, inv_var, n):
    """The pooled sums made means (2x2), then the guided filter's output on that grid."""
    hh, ww = pooled.shape
    for y in range(hh):
        for x in range(ww):
            pooled[y, x] = pooled[y, x] * np.float32(0.25)
    return guided_small(pooled, small, mean_i, inv_var, n)


@fjit
def plane_cost_prop(nl, nrp, disp, dx, dy, small, mean_i, inv_var, n):
    """The aggregated cost, on the pooled grid, of the plane whose hypothesis at (y, x) is
    the disparity at (y + dy, x + dx) (edge-replicated): right row sampled at x - d,
    linearly, zero outside (the graph's two-tap gather into a zero-bordered row)."""
    h, w = nl.shape
    pooled = np.zeros((h // 2, w // 2), np.float32)
    res = np.zeros(w + 1, np.float32)
    pixrow = np.empty(w, np.float32)
    hyp = np.empty(w, np.float32)
    for y in range(h):
        row, lrow = nrp[y], nl[y]  # row: the right row with two zero columns on each side
        shifted_row(disp[min(max(y + dy, 0), h - 1)], dx, hyp)
        for x in range(w):
            pos = np.float32(x + 2) - hyp[x]
            fb = np.floor(pos)
            frac = pos - fb
            i = min(max(np.int64(fb), 0), w + 2)
            v0 = row[i]
            res[x] = lrow[x] - (v0 + frac * (row[i + 1] - v0))
        pool_residual_row(res, w, pixrow, pooled[y // 2])
    return filter_pooled(pooled, small, mean_i, inv_var, n)


@fjit
def plane_cost_offset(nl, nrp, disp, o, small, mean_i, inv_var, n):
    """The same for the search's plane d + o: every offset shares the fraction of x - d."""
    h, w = nl.shape
    pooled = np.zeros((h // 2, w // 2), np.float32)
    res = np.zeros(w + 1, np.float32)
    pixrow = np.empty(w, np.float32)
    one = np.float32(1.0)
    for y in range(h):
        row, lrow, drow = nrp[y], nl[y], disp[y]
        for x in range(w):
            pos = np.float32(x) - drow[x]
            fb = np.floor(pos)
            frac = pos - fb
            c0 = min(max(np.int64(fb) - o + 2, 0), w + 2)  # a clamped index lands on a zero column
            res[x] = lrow[x] - (row[c0] * (one - frac) + row[c0 + 1] * frac)
        pool_residual_row(res, w, pixrow, pooled[y // 2])
    return filter_pooled(pooled, small, mean_i, inv_var, n)


@njit
def upsample_table(n_out, n_in):
    """Bilinear 2x upsampling (half-pixel centres, as Resize / F.interpolate): per output
    index its two source indices and the second one's weight."""
    i0 = np.empty(n_out, np.int64)
    i1 = np.empty(n_out, np.int64)
    lam = np.empty(n_out, np.float32)
    for o in range(n_out):
        src = max((o + 0.5) / 2.0 - 0.5, 0.0)
        a = int(src)
        i0[o], i1[o], lam[o] = a, min(a + 1, n_in - 1), np.float32(src - a)
    return i0, i1, lam


@fjit
def upsample_row(q, y0, y1, ly, vrow, out):
    """One full-resolution row of a pooled plane, bilinearly: the two source rows blended
    (vertical), then each source column spread to two output columns with the 2x weights
    (0.25, 0.75) and (0.75, 0.25) (half-pixel centres, edge-clamped)."""
    one = np.float32(1.0)
    r0, r1 = q[y0], q[y1]
    ww = vrow.shape[0]
    for i in range(ww):
        vrow[i] = r0[i] * (one - ly) + r1[i] * ly
    a, b = np.float32(0.25), np.float32(0.75)
    out[0] = vrow[0]
    for i in range(1, ww):
        out[2 * i] = vrow[i - 1] * a + vrow[i] * b
    for i in range(ww - 1):
        out[2 * i + 1] = vrow[i] * b + vrow[i + 1] * a
    out[2 * ww - 1] = vrow[ww - 1]


@fjit
def capped(jump, cap, prior_cap):
    return min(jump, cap) if prior_cap >= 0 else jump


@pjit
def propagate(disp, prior, nl, nrp, small, mean_i, inv_var, n, dx, dy, prior_weight, prior_cap):
    """One round: every pixel takes the best of its own and its neighbours' disparities."""
    h, w = disp.shape
    k = dx.shape[0]
    hh, ww = h // 2, w // 2
    costs = np.empty((k, hh, ww), np.float32)
    for p in prange(k):
        costs[p] = plane_cost_prop(nl, nrp, disp, dx[p], dy[p], small, mean_i, inv_var, n)
    out = np.empty((h, w), np.float32)
    ty0, ty1, tly = upsample_table(h, hh)
    pw = np.float32(prior_weight)
    cap = np.float32(prior_cap)
    for y in prange(h):
        best_c = np.empty(w, np.float32)
        best_d = np.empty(w, np.float32)
        c = np.empty(w, np.float32)
        vrow = np.empty(ww, np.float32)
        hyp = np.empty(w, np.float32)
        prow = prior[y]
        for p in range(k):
            upsample_row(costs[p], ty0[y], ty1[y], tly[y], vrow, c)
            shifted_row(disp[min(max(y + dy[p], 0), h - 1)], dx[p], hyp)
            if p == 0:
                for x in range(w):
                    best_c[x] = c[x] + pw * capped(abs(hyp[x] - prow[x]), cap, prior_cap)
                    best_d[x] = hyp[x]
                continue
            for x in range(w):  # the first minimum wins, as ArgMin
                cc = c[x] + pw * capped(abs(hyp[x] - prow[x]), cap, prior_cap)
                take = cc < best_c[x]
                best_c[x] = cc if take else best_c[x]
                best_d[x] = hyp[x] if take else best_d[x]
        out[y] = best_d
    return out


@pjit
def search(disp, nl, nrp, small, mean_i, inv_var, n, radius, usable):
    """+-radius whole-pixel search with a parabola fit (subpixel_step, margin 0)."""
    h, w = disp.shape
    k = 2 * radius + 1
    hh, ww = h // 2, w // 2
    costs = np.empty((k, hh, ww), np.float32)
    for i in prange(k):
        costs[i] = plane_cost_offset(nl, nrp, disp, i - radius, small, mean_i, inv_var, n)
    out = np.empty((h, w), np.float32)
    ty0, ty1, tly = upsample_table(h, hh)
    for y in prange(h):
        c = np.empty((k, w), np.float32)
        vrow = np.empty(ww, np.float32)
        for i in range(k):
            upsample_row(costs[i], ty0[y], ty1[y], tly[y], vrow, c[i])
        for x in range(w):
            best = 0
            for i in range(1, k):
                if c[i, x] < c[best, x]:
                    best = i
            c0 = c[best, x]
            cm = c[best - 1, x] if best > 0 else np.float32(1e4)
            cp = c[best + 1, x] if best < k - 1 else np.float32(1e4)
            curv = cm - np.float32(2.0) * c0 + cp
            interior = (0 < best < k - 1) and curv > 1e-6 and usable[y, x] and c0 < c[radius, x]
            if interior:
                delta = min(max(np.float32(0.5) * (cm - cp) / curv, np.float32(-0.5)), np.float32(0.5))
                out[y, x] = max(disp[y, x] + (np.float32(best - radius) + delta), np.float32(0.0))
            else:
                out[y, x] = disp[y, x]
    return out
