"""Confidence, NPZ, the colour PNG and the point cloud, through the real app and the shipped model."""

import io

import cv2
import numpy as np
import pytest
from conftest import ROOT, png_bytes, stereo_pair, strip_confidence
from fastapi.testclient import TestClient

from dbstereo.client import parse_ply
from service.app import create_app
from service.outputs import points_from_disparity, q_matrix


@pytest.fixture(scope="module")
def pair():
    left, right = stereo_pair(96, 160, shift=6)
    return {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}


def _npz(r):
    assert r.status_code == 200, r.text
    with np.load(io.BytesIO(r.content)) as z:
        return {k: z[k] for k in z.files}


def test_npz_carries_disparity_and_confidence(client, pair):
    z = _npz(client.post("/v1/disparity", files=pair, data={"format": "npz"}))
    assert set(z) == {"disparity", "confidence"}
    assert z["disparity"].shape == z["confidence"].shape == (96, 160)
    assert z["disparity"].dtype == np.float32
    c = z["confidence"]
    assert 0.0 <= c.min() and c.max() <= 1.0 and c.std() > 0  # a real map, not a constant
    npy = np.load(io.BytesIO(client.post("/v1/disparity", files=pair, data={"format": "npy"}).content))
    np.testing.assert_array_equal(npy, z["disparity"])


def test_min_confidence_marks_pixels_invalid_in_every_format(client, pair):
    z = _npz(client.post("/v1/disparity", files=pair, data={"format": "npz"}))
    t = float(np.quantile(z["confidence"], 0.3))  # about 30 % of the pixels fall below
    low = z["confidence"] < t
    assert 0.1 < low.mean() < 0.6
    masked = _npz(client.post("/v1/disparity", files=pair, data={"format": "npz", "min_confidence": str(t)}))
    assert np.isnan(masked["disparity"][low]).all()
    np.testing.assert_array_equal(masked["disparity"][~low], z["disparity"][~low])
    r = client.post("/v1/disparity", files=pair, data={"format": "png16", "min_confidence": str(t)})
    assert r.headers["x-min-confidence"] == str(t)
    png = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert (png[low] == 0).all() and (png[~low] > 0).mean() > 0.95
    d = client.post("/v1/depth", files=pair, data={"format": "npz", "fx": "100", "baseline": "0.1",
                                                    "min_confidence": str(t)})
    dz = _npz(d)
    assert set(dz) == {"disparity", "confidence", "depth"}
    assert (dz["depth"][low] == 0).all()


def test_min_confidence_on_a_model_without_confidence_is_refused(tmp_path, settings_factory, pair):
    store = tmp_path / "store"
    strip_confidence(ROOT / "model_store" / "dbstereo-tiny", store / "dbstereo-tiny")  # as exported before it
    app = create_app(settings_factory(model_store=store))
    with TestClient(app) as c:
        z = _npz(c.post("/v1/disparity", files=pair, data={"format": "npz"}))
        assert set(z) == {"disparity"}
        r = c.post("/v1/disparity", files=pair, data={"min_confidence": "0.5"})
        assert r.status_code == 422 and r.json()["type"] == "/problems/confidence-unavailable"


def test_color_png_is_turbo_over_the_given_range(client, pair):
    r = client.post("/v1/disparity", files=pair, data={"format": "color", "color_min": "0", "color_max": "12"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (96, 160, 3) and img.dtype == np.uint8
    z = _npz(client.post("/v1/disparity", files=pair, data={"format": "npz"}))
    # The colour of each pixel is the turbo entry of its disparity on [0, 12].
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0]
    idx = np.rint(np.clip(z["disparity"] / 12.0, 0, 1) * 255).astype(int)
    assert (np.abs(img.astype(int) - lut[idx].astype(int)).max(axis=2) <= 1).mean() > 0.99
    assert client.post("/v1/depth", files=pair, data={"format": "color", "fx": "1", "baseline": "1"}).status_code == 422


def test_pointcloud_is_the_depth_reprojected(client, pair):
    fx, fy, cx, cy, b = 100.0, 110.0, 80.0, 48.0, 0.1
    r = client.post("/v1/pointcloud", files=pair, data={"fx": fx, "fy": fy, "cx": cx, "cy": cy, "baseline": b,
                                                         "stride": 2})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-ply"
    assert r.content.startswith(b"ply\nformat binary_little_endian 1.0\n")
    pts, rgb = parse_ply(r.content)
    assert len(pts) == int(r.headers["x-point-count"]) > 0.8 * (48 * 80)
    disp = _npz(client.post("/v1/disparity", files=pair, data={"format": "npz"}))["disparity"]
    exp, where = points_from_disparity(disp, q=q_matrix(fx, fy, cx, cy, b), min_disparity=0.5, stride=2)
    np.testing.assert_allclose(pts, exp, rtol=1e-5, atol=1e-6)
    v, u = where[:, 0], where[:, 1]
    z = fx * b / disp[v, u]
    np.testing.assert_allclose(pts[:, 2], z, rtol=1e-5)
    np.testing.assert_allclose(pts[:, 1], (v - cy) * z / fy, rtol=1e-4, atol=1e-6)
    left = cv2.imdecode(np.frombuffer(pair["left"][1], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(rgb, left[v, u])
    # The same cloud from OpenCV's Q (equal focal lengths here).
    q = q_matrix(fx, fx, cx, cy, b)
    rq = client.post("/v1/pointcloud", files=pair, data={"Q": ",".join(map(str, q.reshape(-1))), "stride": 2})
    pq, _ = parse_ply(rq.content)
    exp_q, _ = points_from_disparity(disp, q=q, min_disparity=0.5, stride=2)
    np.testing.assert_allclose(pq, exp_q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("data,slug", [({"fx": "100"}, "missing-field"), ({"Q": "1,2,3"}, "invalid-parameter"),
                                       ({"Q": "a b"}, "invalid-parameter"),
                                       ({"fx": "1", "cx": "0", "cy": "0", "baseline": "1", "stride": "0"},
                                        "invalid-parameter")])
def test_pointcloud_parameters_are_checked(client, pair, data, slug):
    r = client.post("/v1/pointcloud", files=pair, data=data)
    assert r.status_code == 422 and r.json()["type"] == f"/problems/{slug}"


def test_pointcloud_point_count_is_limited_before_decoding(settings_factory, pair):
    """The limit is checked from the image headers: a corrupt body behind a valid header shows
    that nothing was decoded before the refusal."""
    app = create_app(settings_factory(max_work_pixels=1000))
    with TestClient(app) as c:
        data = {"fx": "100", "cx": "80", "cy": "48", "baseline": "0.1"}
        r = c.post("/v1/pointcloud", files=pair, data=data)
        assert r.status_code == 422 and "use stride >= 4" in r.json()["detail"]
        header_only = pair["left"][1][:64]  # the PNG header and IHDR, no pixel data
        files = {"left": ("l.png", header_only, "image/png"), "right": ("r.png", header_only, "image/png")}
        r = c.post("/v1/pointcloud", files=files, data=data)
        assert r.status_code == 422 and "points; the limit is 1000" in r.json()["detail"]
        ok = c.post("/v1/pointcloud", files=pair, data={**data, "stride": "4"})
        assert ok.status_code == 200, ok.text
