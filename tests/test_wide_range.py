"""The wide-range pass (dbstereo/runtime/wide_range.py): the merge rule on known maps, and the
shipped model through the real runtime with and without it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import ROOT, stereo_pair

from dbstereo.manifest import Manifest
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.wide_range import WideRange, downsample_views, merge, upsample

TINY = ROOT / "model_store" / "dbstereo-tiny"


def test_merge_replaces_only_near_disagreeing_pixels():
    settings = WideRange(trust_full_below_px=96.0, tolerance_px=3.0)
    full = np.full((1, 4, 8), 40.0, np.float32)
    full[0, :, 4:] = 150.0
    half = np.full((1, 2, 4), 20.0, np.float32)  # 40 px at full resolution: agrees
    half[0, :, 2:] = 60.0                        # 120 px: near, and 30 px from the full pass
    conf_full, conf_half = np.full((1, 4, 8), 0.8, np.float32), np.full((1, 2, 4), 0.5, np.float32)
    disp, conf = merge([full, conf_full], [half, conf_half], settings)
    assert disp.shape == conf.shape == (1, 4, 8)
    np.testing.assert_array_equal(disp[0, :, :3], 40.0)      # agreement: the full pass stands
    np.testing.assert_allclose(disp[0, :, 6:], 120.0)        # near disagreement: the half pass
    np.testing.assert_allclose(conf[0, :, :3], 0.4)          # both passes must be sure
    # Where the half pass's answer replaces the full one, its own confidence is the pixel's: the
    # full pass's is about the answer that was thrown away.
    np.testing.assert_allclose(conf[0, :, 6:], 0.5)

    # A far surface on which the passes disagree keeps the full-resolution answer (it is sharper
    # there), with a confidence cut to disagreement_weight of the product.
    far = merge([np.full((1, 4, 8), 10.0, np.float32), conf_full], [np.full((1, 2, 4), 20.0, np.float32), conf_half],
                settings)
    assert np.all(far[0] == 10.0)
    np.testing.assert_allclose(far[1], 0.4 * settings.disagreement_weight)
    assert len(merge([full], [half], settings)) == 1  # a model without a confidence output


def test_downsample_is_the_mean_of_each_block():
    x = np.arange(2 * 3 * 4 * 6, dtype=np.float32).reshape(2, 3, 4, 6)
    y = downsample_views(x)
    assert y.shape == (2, 3, 2, 3)
    assert y[1, 2, 1, 2] == pytest.approx(x[1, 2, 2:4, 4:6].mean())


def test_the_shipped_default_has_a_wide_range_pass():
    manifest = Manifest.read(TINY / "model.json")
    assert manifest.wide_range is not None
    assert WideRange.from_manifest(manifest.wide_range).trust_full_below_px == manifest.max_disparity / 2


def test_it_reaches_past_the_networks_range_and_leaves_far_scenes_alone():
    wide, one = OnnxStereo(TINY, intra_threads=2), OnnxStereo(TINY, intra_threads=2, wide_range=False)
    assert wide.wide_range is not None and one.wide_range is None
    max_disparity = wide.manifest.max_disparity
    # A surface 1.2x the cost volume's reach: one pass cannot say it, the wide-range pass does.
    # (Made at half size and enlarged: texture blobs of 8 px, which the half pass still resolves.)
    small = stereo_pair(96, 320, shift=int(0.6 * max_disparity), seed=5)
    left, right = (cv2.resize(v, (640, 192), interpolation=cv2.INTER_CUBIC) for v in small)
    inner = (slice(16, -16), slice(260, -16))  # visible in both views, away from the borders
    d_one, d_wide = one.predict(left, right)[inner], wide.predict(left, right)[inner]
    assert np.median(d_one) <= max_disparity
    assert np.median(np.abs(d_wide - 1.2 * max_disparity)) < 2.0
    # A far textured pair: the half pass agrees, nothing is replaced.
    left, right = stereo_pair(192, 320, shift=11, seed=6)
    a, b = one.predict_all(left, right), wide.predict_all(left, right)
    assert np.mean(a[0] == b[0]) > 0.999
    assert np.all(b[1] <= a[1] + 1e-6)  # the product of two confidences in [0, 1]


def test_the_gate_skips_the_half_pass_where_the_full_pass_sees_nothing_near():
    import dataclasses

    gated, one = OnnxStereo(TINY, intra_threads=2), OnnxStereo(TINY, intra_threads=2, wide_range=False)
    max_disparity = gated.manifest.max_disparity
    gated.wide_range = dataclasses.replace(gated.wide_range, gate_px=max_disparity / 2 - 16, gate_share=0.005)
    far_left, far_right = stereo_pair(192, 320, shift=11, seed=6)
    assert np.array_equal(gated.predict(far_left, far_right), one.predict(far_left, far_right))
    assert not gated.last_half_pass
    # Beyond the cost volume's reach the full pass cannot say the disparity, but it shows near evidence.
    small = stereo_pair(96, 320, shift=int(0.6 * max_disparity), seed=5)
    left, right = (cv2.resize(v, (640, 192), interpolation=cv2.INTER_CUBIC) for v in small)
    inner = (slice(16, -16), slice(260, -16))
    assert np.median(np.abs(gated.predict(left, right)[inner] - 1.2 * max_disparity)) < 2.0
    assert gated.last_half_pass
    always = dataclasses.replace(gated.wide_range, gate_px=None)
    assert always.wanted(np.zeros((1, 4, 4), np.float32))
    assert not gated.wide_range.wanted(np.full((2, 10, 20), 79.0, np.float32))
    near_one = np.full((2, 10, 20), 10.0, np.float32)
    near_one[1, :, :2] = 150.0  # 10 % of the second pair: the batch runs it
    assert gated.wide_range.wanted(near_one)


def test_where_the_half_pass_takes_over_the_answer_is_refined_at_full_resolution():
    """A near surface (140 px, fine texture): the half pass finds it but only to its own
    precision; the native stage, run on the merged map, brings it to the full resolution's."""
    from dbstereo.runtime.views import pad_to, padded_size, prepare_views

    wide = OnnxStereo(TINY, intra_threads=2)
    assert wide.implementation == "native"
    left, right = stereo_pair(192, 480, shift=140, seed=2)
    inner = (slice(16, -16), slice(200, -16))
    merged = np.abs(wide.predict(left, right)[inner] - 140)
    lt, rt, _ = prepare_views(left, right, wide.manifest.divisor)
    h, w = lt.shape[1] // 2, lt.shape[2] // 2
    sl, sr = (np.stack([pad_to(v, *padded_size(h, w, wide.manifest.divisor)) for v in downsample_views(x[None])])
              for x in (lt, rt))
    half = wide.refine(wide.network(sl, sr)[0], sl, sr, block="half_stage")[0, :h, :w] * 2  # the half pass alone
    half_only = np.abs(upsample(half[None], *left.shape[:2])[0][inner] - 140)  # as merge enlarges it
    assert np.median(merged) < 0.8
    assert np.median(merged) < 0.6 * np.median(half_only)


def test_without_the_half_pass_refinement_the_full_resolution_stage_still_refines_the_merge():
    """``refine_half: false`` in a card's wide_range (measured, not shipped: docs/experiments.md): the
    half pass's network answer goes into the merge unrefined; the stage's one run at full
    resolution still finds the near surface, but less of it than the shipped setting does."""
    from dataclasses import replace

    shipped, unrefined = OnnxStereo(TINY, intra_threads=2), OnnxStereo(TINY, intra_threads=2)
    assert shipped.wide_range is not None and shipped.wide_range.refine_half
    unrefined.wide_range = replace(shipped.wide_range, refine_half=False)
    left, right = stereo_pair(192, 480, shift=140, seed=2)
    inner = (slice(16, -16), slice(200, -16))
    err = [np.abs(r.predict(left, right)[inner] - 140) for r in (shipped, unrefined)]
    assert np.median(err[1]) < 2.0
    assert (err[0] < 1).mean() > (err[1] < 1).mean()
