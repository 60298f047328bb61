"""Clients nobody here wrote, and ours, against a real uvicorn: tritonclient (Open Inference
Protocol, JSON and binary tensors), dbstereo.client (sync and async), `dbstereo infer`, and the page
in headless Chromium."""

import asyncio
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from conftest import ROOT, png_bytes, stereo_pair

from dbstereo.client import AsyncStereoClient, StereoClient, StereoError

# Real servers and client libraries, end to end: make test runs them, the fast loop does not.
pytestmark = pytest.mark.slow

SAMPLE = ROOT / "service" / "static"


def _rgb(path: Path) -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1])


@pytest.fixture(scope="module")
def sample():
    return _rgb(SAMPLE / "sample-left.png"), _rgb(SAMPLE / "sample-right.png")


def test_tritonclient_binary_and_json_round_trip(live_server, sample):
    th = pytest.importorskip("tritonclient.http")
    left, right = sample
    c = th.InferenceServerClient(live_server.removeprefix("http://"))
    assert c.is_server_live() and c.is_model_ready("dbstereo-tiny")
    meta = c.get_model_metadata("dbstereo-tiny")
    assert [o["name"] for o in meta["outputs"]] == ["disparity", "confidence"]

    def inputs(binary: bool):
        ins = [th.InferInput("left", list(left.shape), "UINT8"), th.InferInput("right", list(right.shape), "UINT8")]
        ins[0].set_data_from_numpy(left, binary_data=binary)
        ins[1].set_data_from_numpy(right, binary_data=binary)
        return ins

    res = c.infer("dbstereo-tiny", inputs(True), outputs=[th.InferRequestedOutput("disparity", binary_data=True),
                                                          th.InferRequestedOutput("confidence", binary_data=False)])
    disp, conf = res.as_numpy("disparity"), res.as_numpy("confidence")
    assert disp.shape == conf.shape == left.shape[:2] and disp.dtype == np.float32
    assert 0 <= conf.min() and conf.max() <= 1
    # The same pair through /v1 gives the same disparity (one pipeline behind both protocols).
    with StereoClient(live_server) as ours:
        v1 = ours.disparity(left, right)
    np.testing.assert_allclose(disp, v1, atol=1e-4)
    only = c.infer("dbstereo-tiny", inputs(False), outputs=[th.InferRequestedOutput("confidence")])
    assert only.as_numpy("disparity") is None
    np.testing.assert_allclose(only.as_numpy("confidence"), conf, atol=1e-6)
    with pytest.raises(th.InferenceServerException) as e:
        c.infer("nope", inputs(True))
    assert "no model 'nope'" in e.value.message() and e.value.status() == "404"


@pytest.mark.parametrize("body,header,fragment", [
    (b"{", None, "not JSON"),
    (json.dumps({"inputs": [{"name": "left"}]}).encode(), None, "exactly 'left' and 'right'"),
    (json.dumps({"inputs": [{"name": n, "shape": [2, 2], "datatype": "FP32", "data": [0] * 4}
                            for n in ("left", "right")]}).encode(), None, "UINT8"),
    (json.dumps({"inputs": [{"name": n, "shape": [2, 2], "datatype": "UINT8", "data": [0, 1, 2, 300]}
                            for n in ("left", "right")]}).encode(), None, "0..255"),
    (json.dumps({"inputs": [{"name": n, "shape": [9000, 9000, 3], "datatype": "UINT8",
                             "parameters": {"binary_data_size": 1}} for n in ("left", "right")]}).encode(), None,
     "the limit is"),
    (json.dumps({"inputs": [{"name": n, "shape": [4, 4], "datatype": "UINT8", "parameters": {"binary_data_size": 16}}
                            for n in ("left", "right")]}).encode() + bytes(32), "99999", "outside the body"),
    (json.dumps({"inputs": [{"name": n, "shape": [4, 4], "datatype": "UINT8", "parameters": {"binary_data_size": 16}}
                            for n in ("left", "right")]}).encode() + bytes(20), None, "not JSON"),
])
def test_oip_errors_keep_the_protocols_shape(live_server, body, header, fragment):
    headers = {"Inference-Header-Content-Length": header} if header else {}
    r = httpx.post(f"{live_server}/v2/models/dbstereo-tiny/infer", content=body, headers=headers)
    assert r.status_code in (400, 413) and fragment in r.json()["error"]


def test_sync_client_formats_retries_and_problems(live_server, sample, tmp_path):
    left, right = sample
    (tmp_path / "l.png").write_bytes((SAMPLE / "sample-left.png").read_bytes())
    with StereoClient(live_server) as c:
        disp = c.disparity(tmp_path / "l.png", SAMPLE / "sample-right.png")  # paths work as well as arrays
        np.testing.assert_allclose(disp, c.disparity(left, right), atol=1e-4)
        d2, conf = c.disparity_and_confidence(left, right, min_confidence=0.9)
        assert np.isnan(d2[conf < 0.9]).all() and np.isfinite(d2[conf >= 0.9]).all()
        depth = c.depth(left, right, fx=500.0, baseline=0.1)
        ok = disp >= 0.5
        np.testing.assert_allclose(depth[ok], 500.0 * 0.1 / disp[ok], rtol=1e-4)
        pts, rgb = c.pointcloud(left, right, fx=500.0, cx=160.0, cy=138.0, baseline=0.1, stride=4)
        assert pts.shape[1] == 3 and rgb is not None and len(rgb) == len(pts) > 1000
        with pytest.raises(StereoError) as e:
            c.disparity(left, right[:100])
        assert e.value.status == 422 and e.value.slug == "shape-mismatch"
    # Nothing listens: refused connections are retried a bounded number of times, then raised.
    with StereoClient("http://127.0.0.1:9", retries=2, max_retry_wait=0.05) as dead, pytest.raises(httpx.ConnectError):
        dead.disparity(left, right)


def test_client_honours_retry_after_on_503(sample):
    """A 503 queue-full with Retry-After is retried after that wait; a 503 that persists is raised."""
    left, right = sample
    answers = iter([503, 503, 200])
    seen: list[float] = []

    def handler(request: httpx.Request) -> httpx.Response:
        import time

        seen.append(time.monotonic())
        status = next(answers)
        if status == 503:
            return httpx.Response(503, headers={"Retry-After": "0.2"},
                                  json={"type": "/problems/queue-full", "title": "t", "detail": "busy"})
        buf = __import__("io").BytesIO()
        np.save(buf, np.zeros((2, 2), np.float32))
        return httpx.Response(200, content=buf.getvalue())

    c = StereoClient("http://stub", retries=3)
    c._http = httpx.Client(base_url="http://stub", transport=httpx.MockTransport(handler))  # the server is stubbed
    assert c.disparity(left, right).shape == (2, 2)
    assert len(seen) == 3 and all(b - a >= 0.19 for a, b in zip(seen, seen[1:], strict=False))
    calls = []

    def always_busy(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        return httpx.Response(503, headers={"Retry-After": "0"},
                              json={"type": "/problems/queue-full", "title": "t", "detail": "busy"})

    c2 = StereoClient("http://stub", retries=1)
    c2._http = httpx.Client(base_url="http://stub", transport=httpx.MockTransport(always_busy))
    with pytest.raises(StereoError) as e:
        c2.disparity(left, right)
    assert e.value.slug == "queue-full" and e.value.status == 503 and len(calls) == 2


def test_client_sends_the_deadline_header(live_server, sample):
    left, right = sample
    got = {}

    def record(request: httpx.Request) -> None:
        got.update(request.headers)

    with StereoClient(live_server, timeout=7.5) as c:
        c._http.event_hooks["request"] = [record]
        c.disparity(left, right)
    assert got["x-request-timeout-ms"] == "7500"


def test_async_client(live_server, sample):
    left, right = sample

    async def go():
        async with AsyncStereoClient(live_server) as c:
            return await asyncio.gather(c.disparity(left, right), c.disparity_and_confidence(left, right))

    d, (d2, conf) = asyncio.run(go())
    np.testing.assert_allclose(d, d2, atol=1e-4)
    assert conf is not None and conf.shape == d.shape


def test_infer_cli_single_pair_and_folder(live_server, tmp_path):
    exe = [sys.executable, "-m", "service.cli", "infer", "--url", live_server]
    out = tmp_path / "one.npy"
    r = subprocess.run([*exe, str(SAMPLE / "sample-left.png"), str(SAMPLE / "sample-right.png"), "-o", str(out),
                        "--format", "npy"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert np.load(out).shape == (277, 320)
    pairs = tmp_path / "pairs"
    for sub in ("left", "right"):
        (pairs / sub).mkdir(parents=True)
    a, b = stereo_pair(64, 96, shift=4)
    for name in ("p1", "p2", "p3"):
        (pairs / "left" / f"{name}.png").write_bytes(png_bytes(a))
        (pairs / "right" / f"{name}.png").write_bytes(png_bytes(b))
    (pairs / "right" / "p3.png").write_bytes(b"not an image")
    r = subprocess.run([*exe, "--pairs", str(pairs), "-o", str(tmp_path / "outs"), "--jobs", "2"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1  # one pair failed, and the exit status says so
    assert sorted(p.name for p in (tmp_path / "outs").iterdir()) == ["p1.png", "p2.png"]
    assert "2 of 3 pairs written" in r.stdout and "failed p3: 415 /problems/unsupported-media-type" in r.stdout
    assert "3/3" in r.stderr  # the progress bar reached the end


def test_infer_cli_streams_a_folder_in_name_order(live_server, tmp_path):
    """``dbstereo infer --stream DIR``: one session, every pair written as the POST route writes
    it; the first frame is the single request's answer."""
    pairs = tmp_path / "frames"
    a, b = stereo_pair(64, 96, shift=4)
    for i in range(3):
        (pairs / f"f{i}").mkdir(parents=True)
        (pairs / f"f{i}" / "im0.png").write_bytes(png_bytes(a))
        (pairs / f"f{i}" / "im1.png").write_bytes(png_bytes(b))
    exe = [sys.executable, "-m", "service.cli", "infer", "--url", live_server]
    r = subprocess.run([*exe, "--stream", str(pairs), "-o", str(tmp_path / "outs"), "--format", "npy",
                        "--quality", "balanced"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "3 of 3 frames written" in r.stdout and "frames/s" in r.stdout
    single = tmp_path / "one.npy"
    r = subprocess.run([*exe, str(pairs / "f0" / "im0.png"), str(pairs / "f0" / "im1.png"), "-o", str(single),
                        "--format", "npy"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    first = np.load(tmp_path / "outs" / "f0.npy")
    assert (np.abs(first - np.load(single)) <= 0.01).mean() >= 0.995
    assert sorted(p.name for p in (tmp_path / "outs").iterdir()) == ["f0.npy", "f1.npy", "f2.npy"]
    r = subprocess.run([*exe, "--stream", str(pairs), "-o", str(tmp_path / "pngs")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    png = cv2.imread(str(tmp_path / "pngs" / "f0.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and np.abs(png / 256.0 - first).max() <= 1 / 256 + 1e-6


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)")
def test_page_in_headless_chromium(live_server, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run"]
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=flags, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 760})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(live_server + "/")
            page.wait_for_selector("#model option", state="attached")
            page.click("#sample")
            page.wait_for_function("document.getElementById('status').textContent.startsWith('sample')")
            page.click("#run")
            page.wait_for_function("document.body.dataset.state === 'done'", timeout=60_000)
            stages = page.eval_on_selector_all("#timing td:first-child", "els => els.map(e => e.textContent)")
            assert {"decode", "queue", "infer", "total"} <= set(stages)
            # The canvases hold the answer: the disparity is colourful, the confidence is not blank.
            spread = page.evaluate("""() => ['view-disparity', 'view-confidence'].map(id => {
                const c = document.getElementById(id); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                const s = new Set(); for (let i = 0; i < d.length; i += 4) s.add(d[i] * 65536 + d[i+1] * 256 + d[i+2]);
                return [c.width, c.height, s.size]; })""")
            assert spread[0][:2] == [320, 277] and spread[0][2] > 50 and spread[1][2] > 20
            assert page.text_content("#model-info").startswith("dbstereo-tiny")
            assert not errors
            shot = tmp_path / "page.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 10_000
            target = os.environ.get("DBSTEREO_SCREENSHOT")  # make screenshots: docs/page.png + its sidecar
            if target:
                (ROOT / target).write_bytes(shot.read_bytes())
                name, version = page.text_content("#model-info").replace(",", " ").split()[:2]
                (ROOT / target).with_suffix(".json").write_text(json.dumps({"model": name, "version": version}) + "\n")
        finally:
            browser.close()


def test_clients_send_raw_frames_with_a_calibration(live_server, tmp_path):
    """StereoClient(calibration=...) and dbstereo infer --calibration FILE: the service rectifies
    the raw pair with it; depth needs no fx or baseline."""
    from test_rig_corners import make_rig
    from test_rigs import ROTATED

    make_rig(tmp_path / "rig", with_calibration=False)
    left, right = tmp_path / "rig/left00.png", tmp_path / "rig/right00.png"
    with StereoClient(live_server, calibration=ROTATED.to_json()) as c:
        npz = c.rectify(left, right)
        assert npz["left"].shape == (480, 640) and npz["Q"].shape == (4, 4)
        depth = c.depth(left, right)
        assert depth.shape == (480, 640) and (depth > 0).mean() > 0.5
    (tmp_path / "front.json").write_text(json.dumps(ROTATED.to_json()))
    out = tmp_path / "d.npy"
    r = subprocess.run([sys.executable, "-m", "service.cli", "infer", str(left), str(right), "-o", str(out),
                        "--url", live_server, "--format", "npy", "--calibration", str(tmp_path / "front.json")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert np.load(out).shape == (480, 640)
