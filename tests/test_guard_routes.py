"""One guard for every route that takes a body, and the strict request contract.
Through a real uvicorn: a 413 must come from the headers, before the
body is read, and a chunked body must be cut while it streams."""

from __future__ import annotations

import socket
import time

import httpx
import pytest
from conftest import png_bytes, stereo_pair
from test_process import free_port, wait_ready
from test_service import assert_problem

from bench.hostile import read_until_closed


@pytest.fixture(scope="module")
def capped_port(model_store):
    """One real ``dbstereo serve`` for the module, its body cap at CAP (a start costs seconds)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    port = free_port()
    env = {**os.environ, "DBSTEREO_PORT": str(port), "DBSTEREO_HOST": "127.0.0.1",
           "DBSTEREO_MODEL_STORE": str(model_store), "DBSTEREO_WARMUP_SHAPES": '["64x96"]',
           "DBSTEREO_MAX_BODY_BYTES": str(CAP)}
    proc = subprocess.Popen([str(Path(sys.executable).parent / "dbstereo"), "serve"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, text=True)
    try:
        wait_ready(port, proc)
        yield port
    finally:
        proc.kill()
        proc.wait()


BODY_ROUTES = ["/v1/disparity", "/v1/depth", "/v1/pointcloud", "/v1/rectify-not-yet", "/v2/models/dbstereo-tiny/infer"]
CAP = 1_000_000


def _head(path: str, length: str | None, ctype: str) -> bytes:
    lines = [f"POST {path} HTTP/1.1", "Host: x", f"Content-Type: {ctype}"]
    lines.append(f"Content-Length: {length}" if length else "Transfer-Encoding: chunked")
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _status(reply: bytes) -> int:
    return int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/1.1 ") else 0


@pytest.mark.parametrize("path", BODY_ROUTES)
def test_an_oversized_content_length_is_413_before_any_byte_is_read(capped_port, path):
    port = capped_port
    ctype = "application/json" if path.startswith("/v2/") else "multipart/form-data; boundary=x"
    t0 = time.monotonic()
    reply, _ = read_until_closed(port, _head(path, str(50 * 1024**3), ctype), 5.0)  # claims 50 GB, sends none
    assert _status(reply) == 413 and b"/problems/payload-too-large" in reply, reply[:300]
    assert b"connection: close" in reply.lower()
    assert time.monotonic() - t0 < 3


@pytest.mark.parametrize("path", BODY_ROUTES)
def test_a_chunked_body_is_counted_as_it_streams(capped_port, path):
    port = capped_port
    ctype = "application/json" if path.startswith("/v2/") else "multipart/form-data; boundary=x"
    chunk = b"x" * 65536
    sent = 0
    reply = b""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(_head(path, None, ctype))
        try:
            while sent < 20 * CAP:
                s.sendall(b"%x\r\n" % len(chunk) + chunk + b"\r\n")
                sent += len(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        while True:
            try:
                got = s.recv(65536)
            except (ConnectionResetError, TimeoutError):
                break
            if not got:
                break
            reply += got
    assert sent < 20 * CAP, "the server kept reading past its cap"
    assert _status(reply) == 413 and b"/problems/payload-too-large" in reply, reply[:300]


def test_metrics_count_every_body_route(capped_port):
    port = capped_port
    url = f"http://127.0.0.1:{port}"
    httpx.post(f"{url}/v2/models/dbstereo-tiny/infer", content=b"{}", headers={"Content-Type": "application/json"})
    left, right = stereo_pair(64, 96)
    files = {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}
    httpx.post(f"{url}/v1/pointcloud", files=files, data={"fx": "100", "cx": "48", "cy": "32", "baseline": "0.1"})
    text = httpx.get(f"{url}/metrics").text
    for route in ("/v2/models/{name}/infer", "/v1/pointcloud"):
        rows = [line for line in text.splitlines()
                if line.startswith("dbstereo_request_seconds_count") and f'route="{route}"' in line]
        assert rows and float(rows[0].rsplit(" ", 1)[1]) >= 1, route


@pytest.mark.parametrize("path,fields", [
    ("/v1/disparity", {"fromat": "npy"}),
    ("/v1/depth", {"fx": "500", "baseline": "0.1", "calib": "{}"}),
    ("/v1/pointcloud", {"fx": "100", "cx": "48", "cy": "32", "baseline": "0.1", "rig_name": "front"}),
])
def test_unknown_form_fields_are_422_naming_them(client, path, fields):
    left, right = stereo_pair(64, 96)
    files = {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}
    r = client.post(path, files=files, data=fields)
    body = assert_problem(r, 422, "unknown-field")
    unknown = sorted(set(fields) - {"fx", "baseline", "cx", "cy"})
    assert body["unknown"] == unknown and all(repr(n) in body["detail"] for n in unknown)


def test_unknown_query_parameters_are_422(client):
    left, right = stereo_pair(64, 96)
    files = {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}
    body = assert_problem(client.post("/v1/disparity?format=npy", files=files), 422, "unknown-field")
    assert body["unknown"] == ["format"] and "query parameter" in body["detail"]
    assert client.post("/v1/disparity", files=files, data={"format": "npy"}).status_code == 200
