"""SGBM's answer where the network is unsure (dbstereo/runtime/sgbm_fallback.py): on a generated
pair with ground truth, through the real runtime on the shipped model, and on Aloe, where the
pixels it changes must be nearer the truth than the network's answer there."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from dbstereo.data.datasets import SyntheticSplit, middlebury
from dbstereo.manifest import Manifest
from dbstereo.metrics import gt_valid
from dbstereo.realval import REALVAL
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.sgbm_fallback import BOUND_PX, grey_uint8, search_range, with_fallback
from dbstereo.runtime.views import prepare_views
from dbstereo.sgbm import sgbm_disparity


def _pair(i: int = 0):
    return SyntheticSplit("test", count=i + 1, height=192, width=384, max_disparity=96)[i]


def test_only_unsure_pixels_change_and_only_to_sgbm_within_the_bound():
    s = _pair()
    truth = s["disparity"].astype(np.float32)
    rng = np.random.default_rng(0)
    # A network answer that is right where it is sure and wrong by 3-12 px where it is not.
    unsure = rng.random(truth.shape) < 0.3
    guess = np.where(unsure, truth + rng.choice([-1, 1], truth.shape) * rng.uniform(3, 12, truth.shape), truth)
    conf = np.where(unsure, 0.2, 0.95).astype(np.float32)
    lt, rt, _ = prepare_views(s["left"], s["right"], 1)
    disp, taken = with_fallback(guess[None].astype(np.float32), conf[None], lt[None], rt[None], 192)
    sgbm = sgbm_disparity(s["left"], s["right"], search_range(guess, 192))
    assert np.array_equal(disp[0][~unsure], guess[~unsure])  # sure pixels: the network's
    assert not taken[0][~unsure].any()
    assert taken[0].sum() > 0.1 * unsure.sum()
    assert np.allclose(disp[0][taken[0]], sgbm[taken[0]])
    assert np.all(np.abs(sgbm[taken[0]] - guess[taken[0]]) <= BOUND_PX)
    # Not taken although unsure: where SGBM has no answer, or one beyond the bound.
    left_alone = unsure & ~taken[0]
    assert np.all(~np.isfinite(sgbm[left_alone]) | (np.abs(sgbm[left_alone] - guess[left_alone]) > BOUND_PX))
    ok = gt_valid(truth, 96, s["valid"]) & taken[0]
    assert np.abs(disp[0] - truth)[ok].mean() < 0.5 * np.abs(guess - truth)[ok].mean()


def test_grey_views_come_back_as_the_camera_gave_them():
    img = np.random.default_rng(1).integers(0, 256, (24, 40), dtype=np.uint8)
    rgb = np.repeat(img[..., None], 3, axis=2)
    for value_range in ((0.0, 1.0), (-1.0, 1.0), (0.0, 255.0)):
        view, _, _ = prepare_views(rgb, rgb, 1, value_range)
        assert np.array_equal(grey_uint8(view, value_range), img)
    colour = np.random.default_rng(2).integers(0, 256, (24, 40, 3), dtype=np.uint8)
    view, _, _ = prepare_views(colour, colour, 1)
    assert np.array_equal(grey_uint8(view, (0.0, 1.0)), cv2.cvtColor(colour, cv2.COLOR_RGB2GRAY))


def test_the_range_follows_the_answer_within_the_reach_and_the_width():
    wide = (8, 400)
    assert search_range(np.full(wide, 40.0, np.float32), 192) == 64  # 40 * 1.1 + 8 = 52 -> 64
    assert search_range(np.zeros(wide, np.float32), 192) == 16
    assert search_range(np.full(wide, 100.0, np.float32), 192) == 128
    assert search_range(np.full(wide, 1000.0, np.float32), 192) == 192  # the pipeline's reach
    # What an untrained network gives: no answer to follow, or one far beyond the view.
    junk = np.full(wide, np.nan, np.float32)
    junk[0, :5] = [np.inf, -np.inf, 1e30, -1e30, 7.0]
    assert search_range(junk, 384) == 384 and search_range(np.full(wide, np.nan, np.float32), 384) == 16
    assert search_range(np.full((8, 100), 90.0, np.float32), 384) == 96  # narrower than its range
    assert search_range(np.full((8, 16), 5.0, np.float32), 192) == 0  # not even 16 fit: no SGBM


def test_an_untrained_networks_answer_passes_through_without_sgbm_failing():
    rng = np.random.default_rng(3)
    disp = rng.normal(0, 1e6, (2, 32, 64)).astype(np.float32)
    disp[0, :4] = np.nan
    conf = np.zeros_like(disp)
    views = rng.random((2, 3, 32, 64), dtype=np.float32)
    out, taken = with_fallback(disp, conf, views, views[::-1], 384)
    assert out.shape == disp.shape and np.array_equal(out[~taken], disp[~taken], equal_nan=True)
    narrow, none = with_fallback(disp[:, :, :16], conf[:, :, :16], views[..., :16], views[..., :16], 192)
    assert not none.any() and np.array_equal(narrow, disp[:, :, :16], equal_nan=True)


@pytest.fixture(scope="module")
def fallback_copy(model_store, tmp_path_factory):
    """The shipped folder with balanced's fallback set both ways, in two profiles."""
    dst = tmp_path_factory.mktemp("fb") / "dbstereo-tiny"
    shutil.copytree(model_store / "dbstereo-tiny", dst)
    meta = json.loads((dst / "model.json").read_text())
    base = {**meta["profiles"]["balanced"], "metrics": {}, "latency": {}}
    meta["profiles"]["balanced"] = {**base, "sgbm_fallback": False, "description": "without"}
    meta["profiles"]["best"] = {**base, "sgbm_fallback": True, "description": "with the fallback"}
    (dst / "model.json").write_text(json.dumps(meta))
    return dst


def test_through_the_runtime_only_unsure_pixels_take_sgbms_answer(fallback_copy):
    runtime = OnnxStereo(fallback_copy, intra_threads=2)
    data = SyntheticSplit("test", count=2, height=384, width=768, max_disparity=192)
    changed = 0
    for i in range(len(data)):
        s = data[i]  # 384 x 768: no padding, so SGBM saw exactly these views
        plain, plain_conf = runtime.predict_all(s["left"], s["right"], "balanced")
        disp, conf = runtime.predict_all(s["left"], s["right"], "best")
        moved = disp != plain
        assert np.array_equal(conf, plain_conf)  # the confidence stays the network's
        assert np.all(plain_conf[moved] < 0.5)  # only unsure pixels change
        sgbm = sgbm_disparity(s["left"], s["right"], search_range(plain, runtime.reach))
        assert np.array_equal(disp[moved], sgbm[moved])
        assert np.all(np.abs(disp - plain)[moved] <= BOUND_PX)
        changed += int(moved.sum())
    assert changed > 1000


@pytest.mark.skipif(not (REALVAL / "middlebury" / "aloe-half" / "disp0.pfm").exists(), reason="no Aloe ground truth")
def test_on_aloe_the_changed_pixels_are_nearer_the_truth(fallback_copy):
    """A real scene, the one the fallback was chosen on with the rest of the mix: the pixels it
    changes are wrong by more than 2 px far less often than the network's answer there."""
    s = middlebury(str(REALVAL / "middlebury"))[0]
    runtime = OnnxStereo(fallback_copy, intra_threads=2)
    plain, _ = runtime.predict_all(s["left"], s["right"], "balanced")
    disp, _ = runtime.predict_all(s["left"], s["right"], "best")
    ok = (disp != plain) & gt_valid(s["disparity"], 192, s["valid"])
    before = (np.abs(plain - s["disparity"])[ok] > 2).mean()
    after = (np.abs(disp - s["disparity"])[ok] > 2).mean()
    assert ok.sum() > 5000 and after < 0.8 * before, (int(ok.sum()), before, after)


def test_a_model_without_confidence_cannot_offer_the_fallback(model_store):
    meta = json.loads((model_store / "dbstereo-tiny" / "model.json").read_text())
    meta["profiles"]["balanced"]["sgbm_fallback"] = True
    Manifest.model_validate(meta)  # with its confidence output: accepted
    meta["confidence_output"] = None
    with pytest.raises(ValueError, match="no confidence output"):
        Manifest.model_validate(meta)
