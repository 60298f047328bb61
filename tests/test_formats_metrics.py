"""Metrics on hand-computed arrays; PFM, KITTI and Middlebury round trips."""

from __future__ import annotations

import numpy as np
import pytest

from dbstereo.formats import (
    disparity_to_kitti,
    read_kitti_png,
    read_middlebury_disparity,
    read_pfm,
    write_kitti_png,
    write_middlebury_disparity,
    write_pfm,
)
from dbstereo.metrics import mean_metrics, stereo_metrics


def test_metrics_hand_computed():
    gt = np.array([[10.0, 20.0, 100.0, 0.0], [50.0, np.inf, 5.0, 300.0]], np.float32)
    pred = np.array([[10.5, 22.5, 104.0, 7.0], [53.5, 1.0, 5.0, 0.0]], np.float32)
    # valid: 10, 20, 100, 50, 5 (0, inf and 300 >= 192 excluded); errors 0.5, 2.5, 4, 3.5, 0
    m = stereo_metrics(pred, gt, max_disparity=192)
    assert m["pixels"] == 5
    assert m["epe"] == pytest.approx((0.5 + 2.5 + 4 + 3.5 + 0) / 5)
    assert m["bad1"] == pytest.approx(60.0)
    assert m["bad2"] == pytest.approx(60.0)
    assert m["bad3"] == pytest.approx(40.0)
    # D1: > 3 px and > 5 % of gt: 100 -> 4 > 5 yes? 4 < 5 (5 % of 100) no; 50 -> 3.5 > 2.5 yes
    assert m["d1"] == pytest.approx(20.0)


def test_metrics_mask_and_holes():
    gt = np.full((2, 2), 10.0, np.float32)
    pred = np.array([[10.0, np.nan], [10.0, -1.0]], np.float32)
    m = stereo_metrics(pred, gt)
    assert m["bad2"] == pytest.approx(50.0)  # two holes count as errors of 10 px
    assert m["epe"] == pytest.approx(5.0)
    masked = stereo_metrics(pred, gt, mask=np.array([[True, False], [True, False]]))
    assert masked["epe"] == 0.0 and masked["pixels"] == 2
    avg = mean_metrics([m, masked])
    assert avg["epe"] == pytest.approx(2.5)


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("channels", [1, 3])
def test_pfm_round_trip(tmp_path, little, channels):
    rng = np.random.default_rng(0)
    data = rng.normal(size=(5, 7) if channels == 1 else (5, 7, 3)).astype(np.float32)
    data[0, 0] = np.inf
    write_pfm(tmp_path / "a.pfm", data, little_endian=little)
    raw = (tmp_path / "a.pfm").read_bytes()
    assert raw.startswith(b"Pf\n" if channels == 1 else b"PF\n")
    back = read_pfm(tmp_path / "a.pfm")
    np.testing.assert_array_equal(back, data)


def test_pfm_rows_bottom_to_top(tmp_path):
    data = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    write_pfm(tmp_path / "b.pfm", data)
    payload = np.frombuffer((tmp_path / "b.pfm").read_bytes().split(b"\n", 3)[3], "<f4")
    np.testing.assert_array_equal(payload, [3.0, 4.0, 1.0, 2.0])


def test_kitti_round_trip_and_invalid(tmp_path):
    disp = np.array([[0.0, 0.001, 12.34], [np.nan, 191.996, 5.0]], np.float32)
    valid = np.array([[True, True, True], [True, True, False]])
    png = disparity_to_kitti(disp, valid)
    assert png.dtype == np.uint16
    assert png[0, 0] == 1 and png[0, 1] == 1  # valid pixels are never written as 0
    assert png[1, 0] == 0 and png[1, 2] == 0  # NaN and masked are invalid
    write_kitti_png(tmp_path / "d.png", disp, valid)
    back, ok = read_kitti_png(tmp_path / "d.png")
    np.testing.assert_array_equal(ok, [[True, True, True], [False, True, False]])
    np.testing.assert_allclose(back[ok], np.array([0, 0, 12.34, 191.996], np.float32)[[0, 1, 2, 3]], atol=1 / 256)


def test_middlebury_inf_unknown(tmp_path):
    disp = np.array([[1.5, 2.5], [3.5, 4.5]], np.float32)
    valid = np.array([[True, False], [True, True]])
    write_middlebury_disparity(tmp_path / "disp0.pfm", disp, valid)
    back, ok = read_middlebury_disparity(tmp_path / "disp0.pfm")
    assert np.isinf(back[0, 1]) and not ok[0, 1]
    np.testing.assert_array_equal(back[ok], disp[valid])
