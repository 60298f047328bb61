"""The native stage's numba kernels (guided_stage.py runs them): module-level functions, so
that numba's cache finds them again in the next process.

Why a module of its own: numba caches a compiled function under its module and qualified name
plus the types it was called with; functions defined inside another function (closures, as
these were) are looked up by objects that differ in every process, so each process compiled
every kernel again (about 45 s on 2 cores before a replica turned ready, every test server
too). Imported only once ``native.numba_module()`` has pointed numba's cache directory at a
writable place: numba is optional, and this module needs it.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .guided_settings import CENSUS_OFFSETS, CENSUS_SCALE, CENSUS_THRESHOLD, GRADIENT_WEIGHT, MAX_GRADIENT, MAX_INTENSITY

CENSUS_DY = np.array([dy for dy, _ in CENSUS_OFFSETS], np.int64)
CENSUS_DX = np.array([dx for _, dx in CENSUS_OFFSETS], np.int64)
CENSUS_K = len(CENSUS_OFFSETS)  # a compile-time trip count: the codes' loop unrolls and vectorises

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


@fjit
def hbox_row_direct(src, n, out, fives):
    """One row's horizontal n-box mean over its in-image part, as direct float32 sums: first
    every run of 5 (a loop of constant trip count: unrolled and vectorised), then n = 5q + e as
    q runs and e single taps, pass by pass over the row. The r columns at each end divide by
    their own count. ``fives`` is scratch of the row's length. (Indices count from 0 up: one
    that numba cannot prove >= 0 gets a wrap-around branch, which stops the vectorising.)"""
    w = src.shape[0]
    r = n // 2
    inner = max(w - n + 1, 0)
    for i in range(max(w - 4, 0)):
        fives[i] = src[i] + src[i + 1] + src[i + 2] + src[i + 3] + src[i + 4]
    mid = out[r : r + inner]
    for i in range(inner):
        mid[i] = np.float32(0.0)
    q, e = n // 5, n % 5
    for j in range(q):
        run = fives[5 * j : 5 * j + inner]
        for i in range(inner):
            mid[i] += run[i]
    for t in range(e):
        tap = src[5 * q + t : 5 * q + t + inner]
        for i in range(inner):
            mid[i] += tap[i]
    inv = np.float32(1.0) / np.float32(n)
    for i in range(inner):
        mid[i] = mid[i] * inv
    for c in range(w):
        if r <= c < w - r:
            continue
        lo, hi = max(0, c - r), min(w - 1, c + r)
        acc = np.float32(0.0)
        for k in range(lo, hi + 1):
            acc += src[k]
        out[c] = acc / np.float32(hi - lo + 1)


@njit
def box_mean(x, n):
    """Mean over the in-image part of an n x n box, separably: (1 x n) as direct sums per row,
    then (n x 1) with float64 running sums down the columns (two adds per pixel, vectorised
    across the row)."""
    h, w = x.shape
    r = n // 2
    tmp = np.empty((h, w), np.float32)
    fives = np.empty(w, np.float32)
    for y in range(h):
        hbox_row_direct(x[y], n, tmp[y], fives)
    out = np.empty((h, w), np.float32)
    acc = np.zeros(w, np.float64)
    for k in range(min(r, h)):
        add_rows(acc, tmp[k], 1.0)
    for y in range(h):
        if y + r < h:
            add_rows(acc, tmp[y + r], 1.0)
        if y - r - 1 >= 0:
            add_rows(acc, tmp[y - r - 1], -1.0)
        scale_rows(out[y], acc, 1.0 / (min(h, y + r + 1) - max(0, y - r)))
    return out


@njit
def local_stats(g, n, mode, eps, scale, out, y0, y1):
    """Rows y0 to y1 of: each pixel's mean and variance over the in-image part of its n x n
    box, streamed (the boxes across as direct sums of g and g * g per row, the boxes down as
    float64 running sums over a ring of 2r + 2 rows: no image-sized temporaries), and what the
    stage needs of them: mode 0, the contrast-normalised image scale * (g - mean) / (std + eps)
    (written to ``out``, float32); mode 1, the texture mask std > eps (``out`` boolean). A band
    starts its running sums r + 1 rows above itself, so bands run independently."""
    h, w = g.shape
    r = n // 2
    ring = 2 * r + 2
    hm = np.empty((ring, w), np.float32)
    hs = np.empty((ring, w), np.float32)
    acc_m = np.zeros(w, np.float64)
    acc_s = np.zeros(w, np.float64)
    sq = np.empty(w, np.float32)
    fives = np.empty(w, np.float32)
    mean = np.empty(w, np.float32)
    msq = np.empty(w, np.float32)
    for t in range(max(0, y0 - r - 1), y1 + r):
        if t < h:  # bring row t into the ring
            grow, slot = g[t], t % ring
            for x in range(w):
                sq[x] = grow[x] * grow[x]
            hbox_row_direct(grow, n, hm[slot], fives)
            hbox_row_direct(sq, n, hs[slot], fives)
        y = t - r
        if y < y0:  # the band's warm-up rows: into the sums, no output yet
            if t < h:
                add_rows(acc_m, hm[slot], 1.0)
                add_rows(acc_s, hs[slot], 1.0)
            continue
        box_down(acc_m, acc_s, hm, hs, y, r, h, mean, msq)
        grow, orow = g[y], out[y]
        for x in range(w):
            var = max(msq[x] - mean[x] * mean[x], np.float32(0.0))
            if mode == 0:
                orow[x] = scale * ((grow[x] - mean[x]) / (np.sqrt(var) + eps))
            else:
                orow[x] = np.sqrt(var + np.float32(1e-12)) > eps


@pjit
def prepare(left, right, norm_window, norm_eps, scale, texture_window, min_texture):
    """Everything the planes share, from the (3, H, W) views: the grey left view, the
    contrast-normalised grey views (the right one between two zero columns on each side,
    which stand for "outside the image"), and the left view's texture mask; the three maps in
    bands of rows, in parallel."""
    _, h, w = left.shape
    gl = np.empty((h, w), np.float32)
    gr = np.empty((h, w), np.float32)
    third = np.float32(3.0)
    for y in prange(h):
        for x in range(w):
            gl[y, x] = (left[0, y, x] + left[1, y, x] + left[2, y, x]) / third
            gr[y, x] = (right[0, y, x] + right[1, y, x] + right[2, y, x]) / third
    nl = np.empty((h, w), np.float32)
    nrp = np.zeros((h, w + 4), np.float32)
    usable = np.empty((h, w), np.bool_)
    bands = 4
    for task in prange(3 * bands):
        which, band = task // bands, task % bands
        y0, y1 = band * h // bands, (band + 1) * h // bands
        if which == 0:
            local_stats(gl, norm_window, 0, norm_eps, scale, nl, y0, y1)
        elif which == 1:
            local_stats(gr, norm_window, 0, norm_eps, scale, nrp[:, 2 : w + 2], y0, y1)
        else:
            local_stats(gl, texture_window, 1, min_texture, scale, usable, y0, y1)
    return gl, nl, nrp, usable


@fjit
def shifted_row(drow, dx, out):
    """out[x] = drow[x + dx], edge-replicated (every index counted from 0 up: see hbox5_rows)."""
    w = drow.shape[0]
    if dx >= 0:
        m = max(w - dx, 0)
        for i in range(m):
            out[i] = drow[i + dx]
        for i in range(m, w):
            out[i] = drow[w - 1]
    else:
        m = min(-dx, w)
        for i in range(m):
            out[i] = drow[0]
        for i in range(w - m):
            out[i + m] = drow[i]


@fjit
def pool_residual_row(res, w, pixrow, pooled_row, cen, census_weight):
    """One row's per-pixel cost from its residual ``res`` (length w + 1, res[w] = 0): the
    capped intensity term plus the capped forward difference (no gradient term in the last
    column), blended with the row's census cost ``cen`` by ``census_weight`` where that is
    above 0, added pairwise into its row of the 2x2-pooled grid."""
    scale = np.float32(1.0 - GRADIENT_WEIGHT)
    cap_i, cap_g = scale * np.float32(MAX_INTENSITY), scale * np.float32(MAX_GRADIENT)
    gw = np.float32(GRADIENT_WEIGHT / (1.0 - GRADIENT_WEIGHT))
    for x in range(w - 1):
        pixrow[x] = min(abs(res[x]), cap_i) + min(abs(res[x + 1] - res[x]), cap_g) * gw
    pixrow[w - 1] = min(abs(res[w - 1]), cap_i)
    if census_weight > 0:
        keep = np.float32(1.0) - census_weight
        for x in range(w):
            pixrow[x] = pixrow[x] * keep + cen[x] * census_weight
    for i in range(w // 2):
        pooled_row[i] += pixrow[2 * i] + pixrow[2 * i + 1]


@pjit
def census_codes(norm, pad):
    """(H, W) contrast-normalised grey (scaled by 1 - GRADIENT_WEIGHT, as ``prepare`` makes it)
    -> (H, W + 2 pad, K) soft census codes (net/census.py), ``pad`` zero columns each side (0:
    "outside the image", as the warp's zero columns), each pixel's K codes contiguous so that
    one warp position reads them in one stretch; edge-replicated neighbours."""
    h, w = norm.shape
    k = CENSUS_K
    inv = np.float32(1.0 / (CENSUS_THRESHOLD * (1.0 - GRADIENT_WEIGHT)))
    one = np.float32(1.0)
    out = np.zeros((h, w + 2 * pad, k), np.float32)
    for y in prange(h):
        for c in range(k):
            yy = min(max(y + CENSUS_DY[c], 0), h - 1)
            ddx = CENSUS_DX[c]
            nrow, crow = norm[yy], norm[y]
            for x in range(w):
                xx = min(max(x + ddx, 0), w - 1)
                out[y, x + pad, c] = min(max((nrow[xx] - crow[x]) * inv, -one), one)
    return out


@fjit
def census_row(lcodes, rcodes, index, frac, cen):
    """cen[x]: CENSUS_SCALE times the mean |left code - right code lerped at index[x] + frac[x]|
    (rcodes' padded columns) of one row's pixels."""
    one = np.float32(1.0)
    s = np.float32(CENSUS_SCALE / CENSUS_K)
    for x in range(lcodes.shape[0]):
        i, f = index[x], frac[x]
        g = one - f
        acc = np.float32(0.0)
        for c in range(CENSUS_K):
            acc += abs(lcodes[x, c] - (rcodes[i, c] * g + rcodes[i + 1, c] * f))
        cen[x] = acc * s


@fjit
def prop_pooled_row(nl, nrp, disp, dx, dy, j, res, pixrow, hyp, prow, cl, crp, cw, index, fracs, cen):
    """Row j of the 2x2-pooled mean per-pixel cost of the plane whose hypothesis at (y, x) is
    the disparity at (y + dy, x + dx); with the census codes ``cl``, ``crp`` (census_codes, 2
    columns of padding, as ``nrp``) at weight ``cw`` > 0."""
    h, w = nl.shape
    for i in range(w // 2):
        prow[i] = np.float32(0.0)
    for y in range(2 * j, 2 * j + 2):
        row, lrow = nrp[y], nl[y]
        shifted_row(disp[min(max(y + dy, 0), h - 1)], dx, hyp)
        for x in range(w):
            pos = np.float32(x + 2) - hyp[x]
            fb = np.floor(pos)
            frac = pos - fb
            i = min(max(np.int64(fb), 0), w + 2)
            v0 = row[i]
            res[x] = lrow[x] - (v0 + frac * (row[i + 1] - v0))
            index[x], fracs[x] = i, frac
        if cw > 0:
            census_row(cl[y], crp[y], index, fracs, cen)
        pool_residual_row(res, w, pixrow, prow, cen, cw)
    for i in range(w // 2):
        prow[i] = prow[i] * np.float32(0.25)


@fjit
def offset_pooled_row(nl, nrp, disp, o, j, res, pixrow, prow, cl, crp, cw, index, fracs, cen):
    """The same row for the search's plane d + o."""
    h, w = nl.shape
    one = np.float32(1.0)
    for i in range(w // 2):
        prow[i] = np.float32(0.0)
    for y in range(2 * j, 2 * j + 2):
        row, lrow, drow = nrp[y], nl[y], disp[y]
        for x in range(w):
            pos = np.float32(x) - drow[x]
            fb = np.floor(pos)
            frac = pos - fb
            c0 = min(max(np.int64(fb) - o + 2, 0), w + 2)
            res[x] = lrow[x] - (row[c0] * (one - frac) + row[c0 + 1] * frac)
            index[x], fracs[x] = c0, frac
        if cw > 0:
            census_row(cl[y], crp[y], index, fracs, cen)
        pool_residual_row(res, w, pixrow, prow, cen, cw)
    for i in range(w // 2):
        prow[i] = prow[i] * np.float32(0.25)


@njit
def box_down(acc1, acc2, ring1, ring2, y, r, h, out1, out2):
    """The boxes down of two planes at output row y: row y + r into the running column sums
    (rings of 2r + 2 rows, indexed by row modulo their length), row y - r - 1 out, then the
    means over the in-image rows."""
    n = ring1.shape[0]
    if y + r < h:
        add_rows(acc1, ring1[(y + r) % n], 1.0)
        add_rows(acc2, ring2[(y + r) % n], 1.0)
    if y - r - 1 >= 0:
        add_rows(acc1, ring1[(y - r - 1) % n], -1.0)
        add_rows(acc2, ring2[(y - r - 1) % n], -1.0)
    inv = 1.0 / (min(h, y + r + 1) - max(0, y - r))
    scale_rows(out1, acc1, inv)
    scale_rows(out2, acc2, inv)


@njit
def filtered_plane(mode, nl, nrp, disp, dx, dy, o, small, mean_i, inv_var, n, out, cl, crp, cw):
    """One plane's guided-filtered cost on the pooled grid, written to ``out``, streamed row by
    row: each pooled row is made, box-filtered across, and summed down through rings of 2r + 2
    rows; the filter's second pair of boxes lags the first by r rows. Only a few rows are live
    at a time (they stay in L1/L2), where the whole-plane version wrote and read back about ten
    plane-sized arrays per plane. The boxes across are direct float32 sums (hbox5_rows), the
    boxes down float64 running sums."""
    assert n == 5  # the filter's window on the pooled grid (FILTER_RADIUS 4, halved): hbox5_rows
    h, w = nl.shape
    hh, ww = h // 2, w // 2
    r = n // 2
    ring = 2 * r + 2
    hp = np.empty((ring, ww), np.float32)
    hip = np.empty((ring, ww), np.float32)
    ha = np.empty((ring, ww), np.float32)
    hb = np.empty((ring, ww), np.float32)
    acc_p = np.zeros(ww, np.float64)
    acc_ip = np.zeros(ww, np.float64)
    acc_a = np.zeros(ww, np.float64)
    acc_b = np.zeros(ww, np.float64)
    prow = np.empty(ww, np.float32)
    iprow = np.empty(ww, np.float32)
    m1 = np.empty(ww, np.float32)
    m2 = np.empty(ww, np.float32)
    res = np.zeros(w + 1, np.float32)
    pixrow = np.empty(w, np.float32)
    hyp = np.empty(w, np.float32)
    index = np.empty(w, np.int64)
    fracs = np.empty(w, np.float32)
    cen = np.zeros(w, np.float32)
    for t in range(hh + 2 * r):
        if t < hh:
            if mode == 0:
                prop_pooled_row(nl, nrp, disp, dx, dy, t, res, pixrow, hyp, prow, cl, crp, cw, index, fracs, cen)
            else:
                offset_pooled_row(nl, nrp, disp, o, t, res, pixrow, prow, cl, crp, cw, index, fracs, cen)
            srow = small[t]
            for i in range(ww):
                iprow[i] = srow[i] * prow[i]
            hbox5_rows(prow, iprow, hp[t % ring], hip[t % ring])
            if t < r:
                add_rows(acc_p, hp[t % ring], 1.0)
                add_rows(acc_ip, hip[t % ring], 1.0)
        y = t - r
        if 0 <= y < hh:
            box_down(acc_p, acc_ip, hp, hip, y, r, hh, m1, m2)
            mi, iv = mean_i[y], inv_var[y]
            for i in range(ww):  # a into prow, b into iprow (both free until the next row)
                av = (m2[i] - mi[i] * m1[i]) * iv[i]
                prow[i] = av
                iprow[i] = m1[i] - av * mi[i]
            hbox5_rows(prow, iprow, ha[y % ring], hb[y % ring])
            if y < r:
                add_rows(acc_a, ha[y % ring], 1.0)
                add_rows(acc_b, hb[y % ring], 1.0)
        y2 = t - 2 * r
        if 0 <= y2 < hh:
            box_down(acc_a, acc_b, ha, hb, y2, r, hh, m1, m2)
            srow, orow = small[y2], out[y2]
            for i in range(ww):
                orow[i] = m1[i] * srow[i] + m2[i]


@fjit
def hbox5_rows(a, b, oa, ob):
    """The horizontal 5-box mean (in-image part) of two rows, as direct float32 sums: the
    interior vectorises (no running sum's chain of dependent adds), the two columns at each
    end divide by their own count."""
    w = a.shape[0]
    fifth = np.float32(0.2)
    for i in range(w - 4):  # indices from 0 up: an index numba cannot prove >= 0 gets a
        # wrap-around branch (negative = from the end), which stops the loop vectorising (10x)
        oa[i + 2] = (a[i] + a[i + 1] + a[i + 2] + a[i + 3] + a[i + 4]) * fifth
        ob[i + 2] = (b[i] + b[i + 1] + b[i + 2] + b[i + 3] + b[i + 4]) * fifth
    for c in (0, 1, w - 2, w - 1):
        lo, hi = max(0, c - 2), min(w - 1, c + 2)
        sa = np.float32(0.0)
        sb = np.float32(0.0)
        for k in range(lo, hi + 1):
            sa += a[k]
            sb += b[k]
        inv = np.float32(1.0) / np.float32(hi - lo + 1)
        oa[c] = sa * inv
        ob[c] = sb * inv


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
    for i in range(ww - 1):  # indices from 0 up (see hbox5_rows)
        out[2 * i + 1] = vrow[i] * b + vrow[i + 1] * a
        out[2 * i + 2] = vrow[i] * a + vrow[i + 1] * b
    out[2 * ww - 1] = vrow[ww - 1]


@fjit
def add_prior(c, hyp, prow, pw, cap):
    """c += pw * |hypothesis - prior| (capped at cap where cap >= 0); pw the row's weights."""
    if cap >= 0:
        for x in range(c.shape[0]):
            c[x] += pw[x] * min(abs(hyp[x] - prow[x]), cap)
    else:
        for x in range(c.shape[0]):
            c[x] += pw[x] * abs(hyp[x] - prow[x])


@fjit
def take_lower(c, hyp, best_c, best_d, mask):
    """best_c, best_d = c, hyp wherever c < best_c (so the first minimum wins, as ArgMin): a
    mask first, then bitwise blends of the floats' bits. Exact, and vectorised, where a select
    per element is not (numba's LLVM leaves ``a if c < b else b`` scalar: 3-4x slower here)."""
    for x in range(c.shape[0]):
        mask[x] = -np.int32(c[x] < best_c[x])
    blend(best_c, c, mask)
    blend(best_d, hyp, mask)


@fjit
def blend(dst, src, mask):
    """dst = src where mask (all bits set), bitwise (see take_lower)."""
    di, si = dst.view(np.int32), src.view(np.int32)
    for x in range(dst.shape[0]):
        m = mask[x]
        di[x] = (si[x] & m) | (di[x] & ~m)


@fjit
def blend_value(dst, value, mask):
    """dst = value where mask, bitwise."""
    di = dst.view(np.int32)
    vi = np.empty(1, np.float32)
    vi[0] = value
    v = vi.view(np.int32)[0]
    for x in range(dst.shape[0]):
        m = mask[x]
        di[x] = (v & m) | (di[x] & ~m)


@pjit
def propagate(disp, prior, nl, nrp, small, mean_i, inv_var, n, dx, dy, prior_weight, prior_cap, switch_margin,
              cl, crp, cw):
    """One round: every pixel takes the best of its own and its neighbours' disparities; a
    neighbour's must cost ``switch_margin`` less than the pixel's own (hysteresis: a near tie
    keeps the pixel's answer instead of letting float rounding or sensor noise decide it).
    ``prior_weight``: (H, W) float32, the prior's weight per pixel. ``cl``, ``crp``: the views'
    census codes (census_codes), weighed ``cw`` (0: unused, and they may be empty)."""
    h, w = disp.shape
    k = dx.shape[0]
    hh, ww = h // 2, w // 2
    costs = np.empty((k, hh, ww), np.float32)
    for p in prange(k):
        filtered_plane(0, nl, nrp, disp, dx[p], dy[p], 0, small, mean_i, inv_var, n, costs[p], cl, crp, cw)
    out = np.empty((h, w), np.float32)
    ty0, ty1, tly = upsample_table(h, hh)
    cap = np.float32(prior_cap)
    margin = np.float32(switch_margin)
    for y in prange(h):
        best_c = np.empty(w, np.float32)
        c = np.empty(w, np.float32)
        vrow = np.empty(ww, np.float32)
        hyp = np.empty(w, np.float32)
        mask = np.empty(w, np.int32)
        prow, orow = prior[y], out[y]
        for p in range(k):
            upsample_row(costs[p], ty0[y], ty1[y], tly[y], vrow, c)
            shifted_row(disp[min(max(y + dy[p], 0), h - 1)], dx[p], hyp)
            add_prior(c, hyp, prow, prior_weight[y], cap)
            if p == 0:
                best_c[:] = c
                orow[:] = hyp
            else:
                if margin > 0:
                    c += margin
                take_lower(c, hyp, best_c, orow, mask)
    return out


@pjit
def search(disp, nl, nrp, small, mean_i, inv_var, n, radius, usable, centre_refine, cl, crp, cw):
    """+-radius whole-pixel search with a parabola fit (subpixel_step, margin 0; ``centre_refine``
    its refine_centre); the census as in ``propagate``."""
    h, w = disp.shape
    k = 2 * radius + 1
    hh, ww = h // 2, w // 2
    costs = np.empty((k, hh, ww), np.float32)
    for i in prange(k):
        filtered_plane(1, nl, nrp, disp, 0, 0, i - radius, small, mean_i, inv_var, n, costs[i], cl, crp, cw)
    out = np.empty((h, w), np.float32)
    ty0, ty1, tly = upsample_table(h, hh)
    for y in prange(h):
        c = np.empty((k + 2, w), np.float32)  # rows 1..k: the planes; 0 and k + 1: the 1e4 walls
        vrow = np.empty(ww, np.float32)
        c[0, :] = np.float32(1e4)
        c[k + 1, :] = np.float32(1e4)
        for i in range(k):
            upsample_row(costs[i], ty0[y], ty1[y], tly[y], vrow, c[i + 1])
        # The running best (its cost and its two neighbours' costs, its offset) as bitwise blends
        # over the planes (take_lower's reason): the first minimum wins, as ArgMin.
        c0, cm, cp = c[1].copy(), c[0].copy(), c[2].copy()
        best = np.zeros(w, np.float32)
        mask = np.empty(w, np.int32)
        for i in range(1, k):
            row = c[i + 1]
            for x in range(w):
                mask[x] = -np.int32(row[x] < c0[x])
            blend(c0, row, mask)
            blend(cm, c[i], mask)
            blend(cp, c[i + 2], mask)
            blend_value(best, np.float32(i), mask)
        drow, urow, orow, centre = disp[y], usable[y], out[y], c[radius + 1]
        for x in range(w):
            b = best[x]
            curv = cm[x] - np.float32(2.0) * c0[x] + cp[x]
            wins = c0[x] < centre[x] or (centre_refine and b == np.float32(radius))
            interior = (0 < b < k - 1) and curv > 1e-6 and urow[x] and wins
            if interior:
                delta = min(max(np.float32(0.5) * (cm[x] - cp[x]) / curv, np.float32(-0.5)), np.float32(0.5))
                orow[x] = max(drow[x] + (b - np.float32(radius) + delta), np.float32(0.0))
            else:
                orow[x] = drow[x]
    return out
