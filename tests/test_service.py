"""The HTTP service through the real app, real images and the real ONNX model."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from conftest import png_bytes, stereo_pair

PROBLEM = "application/problem+json"


def post(client, path="/v1/disparity", left=None, right=None, data=None, headers=None, files=None):
    if files is None:
        if left is None:
            left, right = stereo_pair()
        files = {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}
    return client.post(path, files=files, data=data or {}, headers=headers or {})


def read_png16(content: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16
    return img


def read_npy(content: bytes) -> np.ndarray:
    return np.load(io.BytesIO(content), allow_pickle=False)


def assert_problem(r, status: int, slug: str):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["type"] == f"/problems/{slug}" and body["status"] == status and body["detail"]
    return body


def test_disparity_png_and_npy_agree(client):
    left, right = stereo_pair(96, 160)
    r_png = post(client, left=left, right=right)
    assert r_png.status_code == 200 and r_png.headers["content-type"] == "image/png"
    assert r_png.headers["x-disparity-scale"] == "256"
    r_npy = post(client, left=left, right=right, data={"format": "npy"})
    assert r_npy.headers["content-type"] == "application/x-npy"
    disp = read_npy(r_npy.content)
    png = read_png16(r_png.content)
    assert disp.shape == png.shape == (96, 160) and disp.dtype == np.float32
    assert np.abs(png / 256.0 - disp).max() <= 1 / 256 + 1e-6


def test_accept_header_selects_format(client):
    r = post(client, headers={"Accept": "application/x-npy"})
    assert r.headers["content-type"] == "application/x-npy"
    r = post(client, headers={"Accept": "text/html;q=0.9, image/png;q=0.5"})
    assert r.headers["content-type"] == "image/png"
    assert_problem(post(client, headers={"Accept": "text/html"}), 406, "not-acceptable")


def test_timing_and_identity_headers(client):
    r = post(client, headers={"X-Request-ID": "robot-7.cam-2:42"})
    assert r.headers["x-request-id"] == "robot-7.cam-2:42"
    timing = dict(part.strip().split(";dur=") for part in r.headers["server-timing"].split(","))
    assert set(timing) == {"decode", "queue", "infer", "encode", "total"}
    assert all(float(v) >= 0 for v in timing.values())
    assert float(timing["total"]) >= float(timing["infer"])
    assert r.headers["x-model-name"] == "dbstereo-tiny" and r.headers["x-model-version"]
    generated = post(client).headers["x-request-id"]
    assert len(generated) == 32 and generated != "robot-7.cam-2:42"


@pytest.mark.parametrize("kind", ["gray", "rgba", "16bit", "jpeg", "bmp", "tiff", "webp"])
def test_input_kinds(client, kind):
    left, right = stereo_pair(64, 96)
    if kind == "gray":
        left, right = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    elif kind == "rgba":
        alpha = np.full(left.shape[:2] + (1,), 255, np.uint8)
        left, right = np.concatenate([left, alpha], 2), np.concatenate([right, alpha], 2)
    elif kind == "16bit":
        left, right = left.astype(np.uint16) * 257, right.astype(np.uint16) * 257
    if kind in ("jpeg", "bmp", "tiff", "webp"):
        ext = {"jpeg": ".jpg", "bmp": ".bmp", "tiff": ".tiff", "webp": ".webp"}[kind]
        enc = [cv2.imencode(ext, x[..., ::-1])[1].tobytes() for x in (left, right)]
    else:
        enc = [png_bytes(left), png_bytes(right)]
    files = {"left": ("l", enc[0], "application/octet-stream"), "right": ("r", enc[1], "application/octet-stream")}
    r = post(client, files=files, data={"format": "npy"})
    assert r.status_code == 200, r.text
    assert read_npy(r.content).shape == (64, 96)


def test_16bit_and_8bit_give_the_same_answer(client):
    left, right = stereo_pair(64, 96, seed=3)
    a = read_npy(post(client, left=left, right=right, data={"format": "npy"}).content)
    b = read_npy(post(client, left=left.astype(np.uint16) * 257, right=right.astype(np.uint16) * 257,
                      data={"format": "npy"}).content)
    assert np.abs(a - b).max() < 1e-3


@pytest.mark.parametrize("hw", [(50, 70), (97, 161), (33, 300)])
def test_odd_sizes_come_back_at_their_size(client, hw):
    left, right = stereo_pair(*hw)
    r = post(client, left=left, right=right)
    assert r.status_code == 200
    assert read_png16(r.content).shape == hw


def test_max_side_rescales_disparity(client):
    left, right = stereo_pair(128, 256, shift=8, seed=5)
    full = read_npy(post(client, left=left, right=right, data={"format": "npy"}).content)
    half = read_npy(post(client, left=left, right=right, data={"format": "npy", "max_side": "128"}).content)
    assert half.shape == full.shape == (128, 256)
    # The half-resolution run sees half the disparity; the service must scale it back up.
    small = cv2.resize(left, (128, 64), interpolation=cv2.INTER_AREA), cv2.resize(right, (128, 64),
                                                                                   interpolation=cv2.INTER_AREA)
    direct = read_npy(post(client, left=small[0], right=small[1], data={"format": "npy"}).content)
    expected = cv2.resize(direct, (256, 128), interpolation=cv2.INTER_LINEAR) * 2.0
    assert np.abs(half - expected).max() < 1e-3
    scaled = read_npy(post(client, left=left, right=right, data={"format": "npy", "scale": "0.5"}).content)
    assert np.abs(scaled - half).max() < 1e-3


def test_depth_matches_formula(client):
    left, right = stereo_pair(64, 96)
    disp = read_npy(post(client, left=left, right=right, data={"format": "npy"}).content)
    fx, baseline, doffs = 700.0, 0.12, 1.5
    data = {"fx": str(fx), "baseline": str(baseline), "doffs": str(doffs)}
    r = post(client, "/v1/depth", left, right, data={**data, "format": "npy"})
    assert r.status_code == 200 and r.headers["x-depth-unit"] == "metre"
    depth = read_npy(r.content)
    ok = disp >= 0.5
    np.testing.assert_allclose(depth[ok], fx * baseline / (disp[ok] + doffs), rtol=1e-5)
    assert (depth[~ok] == 0).all()
    r = post(client, "/v1/depth", left, right, data=data)
    assert r.headers["content-type"] == "image/png" and r.headers["x-depth-scale"] == "0.001"
    mm = read_png16(r.content).astype(np.float64)
    valid = mm > 0
    # Half a millimetre of rounding, plus float32's relative precision of the depth in metres.
    assert (np.abs(mm[valid] / 1000.0 - depth[valid]) <= 0.0005 + 2.5e-7 * depth[valid]).all()


def test_depth_requires_calibration(client):
    left, right = stereo_pair(64, 96)
    assert_problem(post(client, "/v1/depth", left, right, data={"fx": "500"}), 422, "missing-field")
    assert_problem(post(client, "/v1/depth", left, right, data={"fx": "-5", "baseline": "0.1"}), 422,
                   "invalid-parameter")


def test_models_and_health(client):
    assert client.get("/healthz").json() == {"status": "alive"}
    assert client.get("/readyz").status_code == 200
    assert client.get("/v2/health/live").json() == {"live": True}
    assert client.get("/v2/health/ready").json() == {"ready": True}
    models = client.get("/v1/models").json()
    assert models["default"] == "dbstereo-tiny"
    m = next(x for x in models["models"] if x["name"] == "dbstereo-tiny")
    assert m["providers"] == ["CPUExecutionProvider"] and m["provider_fallback"] is False
    assert m["max_disparity"] == 192 and m["version"]
    oip = client.get("/v2/models/dbstereo-tiny").json()
    assert [i["name"] for i in oip["inputs"]] == ["left", "right"] and oip["platform"] == "onnxruntime_onnx"
    assert client.get("/v2/models/dbstereo-tiny/ready").json()["ready"] is True
    assert_problem(client.get("/v2/models/nope"), 404, "unknown-model")
    assert_problem(client.get("/v2/models/nope/ready"), 404, "unknown-model")


def test_unknown_model(client):
    assert_problem(post(client, data={"model": "dbstereo-xxl"}), 404, "unknown-model")


def test_invalid_image(client):
    left, _ = stereo_pair()
    bad = png_bytes(left)[:60] + b"\x00" * 40
    files = {"left": ("l.png", bad, "image/png"), "right": ("r.png", png_bytes(left), "image/png")}
    assert_problem(post(client, files=files), 400, "invalid-image")
    files = {"left": ("l.png", b"", "image/png"), "right": ("r.png", png_bytes(left), "image/png")}
    assert_problem(post(client, files=files), 400, "invalid-image")


def test_unsupported_media(client):
    left, _ = stereo_pair()
    files = {"left": ("l.gif", b"GIF89a" + b"\x00" * 50, "image/gif"), "right": ("r.png", png_bytes(left), "image/png")}
    assert_problem(post(client, files=files), 415, "unsupported-media-type")
    r = client.post("/v1/disparity", json={"left": "x"})
    assert_problem(r, 415, "unsupported-media-type")


def test_shape_mismatch(client):
    a, _ = stereo_pair(64, 96)
    b, _ = stereo_pair(64, 128)
    assert_problem(post(client, left=a, right=b), 422, "shape-mismatch")


def test_missing_field(client):
    left, _ = stereo_pair()
    files = {"left": ("l.png", png_bytes(left), "image/png")}
    body = assert_problem(post(client, files=files), 422, "missing-field")
    assert "right" in body["detail"]


def test_bad_parameters(client):
    for data in ({"max_side": "3"}, {"scale": "2"}, {"format": "jpeg"}, {"max_side": "abc"}):
        assert_problem(post(client, data=data), 422, "invalid-parameter")
    assert_problem(post(client, headers={"X-Request-Timeout-Ms": "soon"}), 422, "invalid-parameter")


def test_body_over_cap(settings_factory):
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(settings_factory(max_body_bytes=20_000))) as c:
        left, right = stereo_pair(128, 192)
        assert_problem(post(c, left=left, right=right), 413, "payload-too-large")

        def chunks():  # no Content-Length: the cap must hold while the body streams in
            boundary = b"--xyz\r\nContent-Disposition: form-data; name=\"left\"; filename=\"l\"\r\n\r\n"
            yield boundary
            for _ in range(50):
                yield b"\x00" * 1000

        r = c.post("/v1/disparity", content=chunks(), headers={"Content-Type": "multipart/form-data; boundary=xyz"})
        assert_problem(r, 413, "payload-too-large")
        assert c.get("/healthz").status_code == 200


def _png_header_only(width: int, height: int) -> bytes:
    """A tiny PNG whose IHDR claims width x height; the pixel data is a stub."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


def test_image_too_large_from_header(client):
    huge = _png_header_only(100_000, 100_000)
    assert len(huge) < 200
    files = {"left": ("l.png", huge, "image/png"), "right": ("r.png", huge, "image/png")}
    body = assert_problem(post(client, files=files), 413, "image-too-large")
    assert "100000x100000" in body["detail"]


def test_unknown_route_and_method_are_problems(client):
    assert_problem(client.get("/nope"), 404, "not-found")
    assert_problem(client.get("/v1/disparity"), 405, "method-not-allowed")
    assert client.get("/problems/queue-full").json()["status"] == 503


def test_metrics_endpoint_moves(client):
    before = client.get("/metrics").text
    post(client)
    after = client.get("/metrics").text
    def count(text):
        return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
                   if line.startswith('dbstereo_requests_total{route="/v1/disparity",status="200"}'))
    assert count(after) == count(before) + 1
    client.get("/random-scan-path-123")
    assert "random-scan-path-123" not in client.get("/metrics").text  # labels stay bounded
    for name in ("dbstereo_inference_seconds_bucket", "dbstereo_queue_wait_seconds_bucket", "dbstereo_batch_size_bucket",
                 "dbstereo_queue_depth", "dbstereo_provider_info", "dbstereo_request_seconds_bucket"):
        assert name in after


def test_not_ready_without_default_model(settings_factory, tmp_path):
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(settings_factory(model_store=tmp_path))) as c:
        assert c.get("/healthz").status_code == 200
        body = assert_problem(c.get("/readyz"), 503, "not-ready")
        assert "dbstereo-tiny" in body["detail"]
        assert_problem(post(c), 503, "not-ready")


def test_corrupt_model_is_left_out(settings_factory, model_store, tmp_path):
    import shutil

    from fastapi.testclient import TestClient

    from service.app import create_app

    shutil.copytree(model_store / "dbstereo-tiny", tmp_path / "dbstereo-tiny")
    bad = tmp_path / "dbstereo-bad"
    shutil.copytree(model_store / "dbstereo-tiny", bad)
    (bad / "model.json").write_text((bad / "model.json").read_text().replace('"dbstereo-tiny"', '"dbstereo-bad"'))
    with open(bad / "model.onnx", "r+b") as f:
        f.seek(1000)
        f.write(b"corrupted!")
    with TestClient(create_app(settings_factory(model_store=tmp_path))) as c:
        assert c.get("/readyz").status_code == 200
        models = c.get("/v1/models").json()
        assert [m["name"] for m in models["models"]] == ["dbstereo-tiny"]
        assert "sha256" in models["unavailable"]["dbstereo-bad"]


def test_docs_page_and_every_asset_it_references_come_from_the_app(client):
    import re

    page = client.get("/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    refs = re.findall(r"""(?:src|href)=["']([^"']+)["']""", page.text) + re.findall(r"url: *'([^']+)'", page.text)
    assert refs and not [u for u in refs if "//" in u], refs  # nothing from another host
    for url in refs:
        r = client.get(url)
        assert r.status_code == 200 and len(r.content) > 100, url
    assert "/docs/assets/swagger-ui-bundle.js" in refs and "/openapi.json" in refs
    assert_problem(client.get("/docs/assets/index.html"), 404, "not-found")
    assert_problem(client.get("/docs/assets/..%2Fswagger-ui.js"), 404, "not-found")


@pytest.mark.slow
def test_the_service_app_never_imports_torch():
    import subprocess
    import sys

    code = "import sys, service.app, service.server; sys.exit(1 if 'torch' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0, "the torch-free service imported torch"
