"""Hostile inputs and hostile clients: cost-aware admission, one deadline over every stage,
bounded decoding, connection hygiene, strict numbers, one count per rejection, drain edges.
Through the real app, and through a real uvicorn where the protocol layer is what is tested."""

from __future__ import annotations

import asyncio
import signal
import socket
import time

import cv2
import httpx
import numpy as np
import pytest
from conftest import png_bytes, stereo_pair
from test_service import assert_problem, post, read_npy

from bench.hostile import read_until_closed
from service.app import create_app
from service.batcher import Job, MicroBatcher
from service.codecs import jpeg_scan_count


@pytest.fixture
def anyio_backend():
    return "asyncio"


def jpeg(img: np.ndarray, progressive: bool = True) -> bytes:
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90,
                                                   cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
    assert ok
    return buf.tobytes()


def scan_bomb(img: np.ndarray, repeats: int) -> bytes:
    """A progressive JPEG whose last scan is repeated: a valid file that each repeat makes the
    decoder refine again."""
    data = jpeg(img)
    last = data.rfind(b"\xff\xda")
    scan = data[last:-2]  # SOS segment + its entropy-coded data, without EOI
    return data[:-2] + scan * repeats + b"\xff\xd9"


def jpeg_files(left: bytes, right: bytes) -> dict:
    return {"left": ("l.jpg", left, "image/jpeg"), "right": ("r.jpg", right, "image/jpeg")}


def metric(text: str, line_start: str) -> float:
    rows = [line for line in text.splitlines() if line.startswith(line_start)]
    return float(rows[0].rsplit(" ", 1)[1]) if rows else 0.0


# -- 1, 3: admission by cost, before decoding; the working resolution --------------------------

def test_a_full_pixel_budget_refuses_before_decoding(settings_factory):
    from fastapi.testclient import TestClient

    left, right = stereo_pair(96, 128)
    garbage = bytearray(png_bytes(left))
    garbage[60:] = bytes(len(garbage) - 60)  # a valid header, undecodable pixels
    files = {"left": ("l.png", bytes(garbage), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}
    with TestClient(create_app(settings_factory())) as client:
        budget = client.app.state.engine.admission["dbstereo-tiny"]
        held = budget.reserve(budget.limit)  # as if the model's whole budget were queued
        r = post(client, files=files)
        body = assert_problem(r, 503, "queue-full")
        assert r.headers["retry-after"] == "1" and "budget" in body["detail"]
        held.release()
        assert_problem(post(client, files=files), 400, "invalid-image")  # now it is decoded, and fails there
        assert budget.used == 0, "every reservation is released, failed requests included"


def test_a_pair_above_the_working_size_is_answered_at_its_own_size(settings_factory):
    from fastapi.testclient import TestClient

    left, right = stereo_pair(192, 256, shift=8)
    with TestClient(create_app(settings_factory(max_work_pixels=96 * 128))) as capped:
        big = read_npy(post(capped, left=left, right=right, data={"format": "npy"}).content)
    with TestClient(create_app(settings_factory())) as plain:
        halved = read_npy(post(plain, left=left, right=right, data={"format": "npy", "scale": "0.5"}).content)
    assert big.shape == (192, 256)
    np.testing.assert_allclose(big, halved, atol=1e-3)


@pytest.mark.anyio
async def test_a_running_batch_that_nobody_waits_for_is_stopped():
    from concurrent.futures import ThreadPoolExecutor

    started = asyncio.Event()
    loop = asyncio.get_running_loop()

    def run(left, right, control, variant=None):
        loop.call_soon_threadsafe(started.set)
        t_end = time.monotonic() + 10
        while not control.terminate:
            if time.monotonic() > t_end:
                return np.zeros((len(left), 4, 4), np.float32)
            time.sleep(0.005)
        raise RuntimeError("terminated")

    with ThreadPoolExecutor(1) as ex:
        b = MicroBatcher("m", run, ex, max_batch=2, max_batch_pixels=10**6, max_wait_ms=0, queue_size=4)
        b.start()
        x = np.zeros((3, 4, 4), np.float32)
        job = Job(x, x, time.monotonic() + 60, loop.create_future())
        b.submit(job)
        await asyncio.wait_for(started.wait(), 5)
        t0 = time.monotonic()
        b.abandon(job)
        await b.stop()
        assert time.monotonic() - t0 < 2 and b.batches_terminated == 1 and job.future.cancelled()


# -- 2: bounded decoding, one deadline --------------------------------------------------------

def test_jpeg_scans_are_counted_without_decoding():
    img = stereo_pair(64, 96)[0]
    normal = jpeg(img)
    assert 2 <= jpeg_scan_count(normal, 64) <= 20
    assert jpeg_scan_count(jpeg(img, progressive=False), 64) == 1
    assert jpeg_scan_count(scan_bomb(img, 500), 64) == 65  # stops counting past the limit
    decoded = cv2.imdecode(np.frombuffer(scan_bomb(img, 3), np.uint8), cv2.IMREAD_COLOR)
    assert decoded is not None and decoded.shape[:2] == (64, 96)


def test_a_jpeg_scan_bomb_is_refused_before_decoding(client):
    left, right = stereo_pair(240, 320)
    t0 = time.monotonic()
    r = client.post("/v1/disparity", files=jpeg_files(scan_bomb(left, 3000), jpeg(right)))
    body = assert_problem(r, 400, "invalid-image")
    assert "scans" in body["detail"] and time.monotonic() - t0 < 2.0
    assert post(client, files=jpeg_files(jpeg(left), jpeg(right))).status_code == 200


@pytest.mark.slow
def test_the_deadline_covers_decoding(settings_factory):
    """A deadline far shorter than the bomb's decoding (over 0.8 s here) ends the request while
    it decodes. How soon the 504 comes is timed by bench.hostile (scan-bomb rows), not here."""
    from fastapi.testclient import TestClient

    left, right = stereo_pair(480, 640)
    bomb = scan_bomb(left, 1500)
    with TestClient(create_app(settings_factory(max_jpeg_scans=100_000, codec_threads=1))) as client:
        r = client.post("/v1/disparity", files=jpeg_files(bomb, jpeg(right)), headers={"X-Request-Timeout-Ms": "100"})
    body = assert_problem(r, 504, "deadline-exceeded")
    assert "decoding" in body["detail"]


# -- 5, 6, 7, 8, 10: upload budget, strict numbers, one id, one count, small things -----------

def test_the_global_upload_budget_refuses_with_retry_after(settings_factory):
    from fastapi.testclient import TestClient

    with TestClient(create_app(settings_factory(max_upload_bytes=2000))) as client:
        r = post(client)
        assert_problem(r, 503, "queue-full")
        assert r.headers["retry-after"] == "1"
        assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize("fields", [{"fx": "inf", "baseline": "0.5"}, {"fx": "700", "baseline": "1e309"},
                                    {"fx": "1e308", "baseline": "1e308"}, {"fx": "700", "baseline": "0.5", "doffs": "nan"},
                                    {"fx": "700", "baseline": "0.5", "doffs": "-inf"}, {"fx": "nan", "baseline": "0.5"}])
def test_non_finite_camera_parameters_are_422(client, fields):
    assert_problem(post(client, "/v1/depth", data=fields), 422, "invalid-parameter")


def test_non_finite_scale_and_timeout_are_422(client):
    assert_problem(post(client, data={"scale": "nan"}), 422, "invalid-parameter")
    assert_problem(post(client, headers={"X-Request-Timeout-Ms": "nan"}), 422, "invalid-parameter")
    assert_problem(post(client, headers={"X-Request-Timeout-Ms": "inf"}), 422, "invalid-parameter")


def test_one_request_id_on_errors_and_successes(client):
    for r in (post(client, data={"model": "nope"}), post(client), client.get("/nowhere")):
        assert len(r.headers.get_list("x-request-id")) == 1, r.headers
    r = post(client, headers={"X-Request-ID": "abc-1"}, data={"model": "nope"})
    assert r.headers.get_list("x-request-id") == ["abc-1"]


def test_each_rejection_is_counted_once_by_its_problem_type(settings_factory):
    from fastapi.testclient import TestClient

    left, right = stereo_pair(64, 96)
    with TestClient(create_app(settings_factory())) as client:
        assert post(client, headers={"X-Request-Timeout-Ms": "0.001"}).status_code == 504
        assert post(client, left=left, right=stereo_pair(64, 128)[1]).status_code == 422
        assert client.post("/v1/disparity", files={"left": ("l.png", b"\x89PNG\r\n\x1a\nxx", "image/png"),
                                                    "right": ("r.png", png_bytes(right), "image/png")}).status_code == 400
        assert post(client, files={"left": ("l", png_bytes(np.zeros((5000, 4000), np.uint8)), "image/png"),
                                   "right": ("r", png_bytes(right), "image/png")}).status_code == 413
        text = client.get("/metrics").text
    key = 'dbstereo_rejections_total{reason="%s"}'
    assert metric(text, key % "deadline-exceeded") == 1
    assert metric(text, key % "shape-mismatch") == 1
    assert metric(text, key % "invalid-image") == 1
    assert metric(text, key % "image-too-large") == 1


def test_exact_media_type_and_repeated_fields(client):
    left, right = stereo_pair()
    body = b"--x\r\nContent-Disposition: form-data; name=\"a\"\r\n\r\n1\r\n--x--\r\n"
    r = client.post("/v1/disparity", content=body, headers={"Content-Type": "multipart/form-dataX; boundary=x"})
    assert_problem(r, 415, "unsupported-media-type")
    files = [("left", ("l.png", png_bytes(left), "image/png")), ("left", ("l2.png", png_bytes(right), "image/png")),
             ("right", ("r.png", png_bytes(right), "image/png"))]
    body = assert_problem(client.post("/v1/disparity", files=files), 422, "invalid-parameter")
    assert "left" in body["detail"]


def test_head_on_the_health_routes(client):
    for path in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"):
        r = client.head(path)
        assert r.status_code == 200 and r.content == b"", path


# -- 4, 9, 10: the protocol layer and the drain, through a real uvicorn ------------------------

def raw(port: int, payload: bytes, wait_s: float = 5.0) -> tuple[bytes, float]:
    return read_until_closed(port, payload, wait_s)


@pytest.mark.slow
def test_connections_that_send_nothing_or_dribble_headers_are_closed(server):
    port, _ = server()
    got, closed_after = raw(port, b"")
    assert got == b"" and closed_after < 3, closed_after
    got, closed_after = raw(port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # headers never finish
    assert got.startswith(b"HTTP/1.1 408") and b"/problems/request-timeout" in got and closed_after < 3
    got, _ = raw(port, b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n")
    assert got.startswith(b"HTTP/1.1 400") and b"application/problem+json" in got
    assert b'"status":400' in got.replace(b" ", b"") and b"/problems/bad-request" in got  # body and status agree
    # Both framings at once (RFC 9112 6.3: close after answering): the request smuggled behind it
    # must never be answered.
    smuggle = (b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=x\r\n"
               b"Content-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\nGET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    got, _ = raw(port, smuggle)
    assert got.startswith(b"HTTP/1.1 400") and got.count(b"HTTP/1.1 ") == 1, got[:600]
    assert httpx.get(f"http://127.0.0.1:{port}/healthz").status_code == 200


@pytest.mark.slow
def test_a_slow_body_gets_408_and_the_connection_cap_holds(server):
    port, _ = server()
    head = (b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=x\r\n"
            b"Content-Length: 100000\r\n\r\n--x\r\n")
    got, closed_after = raw(port, head, wait_s=8)
    assert got.startswith(b"HTTP/1.1 408") and b"/problems/request-timeout" in got and closed_after < 5
    idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(8)]
    try:
        time.sleep(0.2)
        got, _ = raw(port, b"")
        assert got.startswith(b"HTTP/1.1 503") and b"application/problem+json" in got
    finally:
        for s in idle:
            s.close()
    time.sleep(0.3)
    assert httpx.get(f"http://127.0.0.1:{port}/healthz").status_code == 200


@pytest.mark.slow
def test_drain_with_a_slow_uploader_exits_in_time_without_a_500(server):
    # The body timeout is longer than the graceful period: the upload is still running when uvicorn
    # cancels it, and must get a 503, not uvicorn's 500.
    port, proc = server(DBSTEREO_DRAIN_DELAY_S="0.5", DBSTEREO_GRACEFUL_TIMEOUT_S="3", DBSTEREO_BODY_TIMEOUT_S="20")
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=x\r\n"
              b"Content-Length: 100000\r\n\r\n--x\r\n")
    time.sleep(0.3)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    s.settimeout(10)
    got = b""
    try:
        while chunk := s.recv(65536):
            got += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    s.close()
    assert proc.wait(timeout=15) == 0
    took = time.monotonic() - t0
    log = proc.stdout.read()
    assert took < 0.5 + 3 + 1.5, took
    assert got.startswith(b"HTTP/1.1 503") and b"/problems/not-ready" in got, got[:300]
    assert "Traceback" not in log and "CancelledError" not in log, log[-2000:]
