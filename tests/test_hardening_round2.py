"""Hardening, second round: headers that agree with the decoder, no O(body) work on
the event loop, connections that cannot be hoarded, no 500 from any input, no silently wrong
answer. Each case is the hostile input itself, through the real code."""

from __future__ import annotations

import json
import select
import socket
import struct
import subprocess
import sys
import time
import zlib

import cv2
import httpx
import numpy as np
import pytest
from conftest import stereo_pair
from test_service import assert_problem

from service.codecs import decode_image, jpeg_scan_count
from service.image_header import HeaderError, image_size, jpeg_markers
from service.oip import ProtocolError, parse_request
from service.problems import Problem

OUTPUTS = ["disparity", "confidence"]


# -- 1. header reading agrees with the decoder -------------------------------------------------

def tiff(entries: list[tuple[int, int, int]], pixels: bytes = b"") -> bytes:
    """A little-endian TIFF whose first IFD has (tag, type, value) entries, in that order."""
    ifd = struct.pack("<H", len(entries))
    for tag, typ, value in entries:
        ifd += struct.pack("<HHI", tag, typ, 1) + (struct.pack("<HH", value, 0) if typ == 3 else struct.pack("<I", value))
    return b"II*\x00" + struct.pack("<I", 8) + ifd + b"\x00\x00\x00\x00" + pixels


def test_a_tiff_that_lists_two_sizes_is_refused():
    # 20000x20000 first (what libtiff decodes), 64x64 last (what a last-entry reader checked).
    data = tiff([(256, 4, 20000), (257, 4, 20000), (256, 3, 64), (257, 3, 64)], zlib.compress(bytes(1 << 16)))
    with pytest.raises(HeaderError, match="repeats"):
        image_size(data, "TIFF")
    with pytest.raises(Problem) as e:
        decode_image(data, "left", max_pixels=4096 * 3072, max_side=8192)
    assert e.value.status == 400 and e.value.slug == "invalid-image"


def test_a_tiff_size_is_its_first_entry_as_libtiff_reads_it():
    ok, buf = cv2.imencode(".tiff", np.zeros((37, 53, 3), np.uint8))
    assert ok and image_size(buf.tobytes(), "TIFF") == (53, 37)
    big = tiff([(256, 4, 40000), (257, 4, 40000)])
    assert image_size(big, "TIFF") == (40000, 40000)
    with pytest.raises(Problem) as e:  # over the cap: 413 from the header, nothing decoded
        decode_image(big, "left", max_pixels=4096 * 3072, max_side=8192)
    assert e.value.status == 413


def test_a_decoder_error_is_a_400_not_a_500():
    """OpenCV raises cv2.error past its own limit (OPENCV_IO_MAX_IMAGE_PIXELS, read once per
    process: a fresh interpreter with the limit under a 64x64 image's size)."""
    code = ("import cv2, numpy as np\n"
            "from service.codecs import decode_image\n"
            "from service.problems import Problem\n"
            "ok, buf = cv2.imencode('.png', np.zeros((64, 64, 3), np.uint8))\n"
            "try:\n"
            "    decode_image(buf.tobytes(), 'left', max_pixels=10**6, max_side=8192)\n"
            "except Problem as p:\n"
            "    print(p.status, p.slug)\n")
    env = {"OPENCV_IO_MAX_IMAGE_PIXELS": "100", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert out.stdout.strip() == "400 invalid-image", out.stderr


# -- 2. no O(body) Python loops in the header walk --------------------------------------------

def _jpeg(h: int = 48, w: int = 64) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


def _python_lines(fn):
    """fn()'s result and how many Python lines ran inside it (sys.settrace): a loop turn per
    byte shows as hundreds of thousands of lines here, one C-speed step as a handful. A count,
    not a clock: the same on any machine."""
    count = 0

    def tracer(frame, event, arg):
        nonlocal count
        if event == "line":
            count += 1
        return tracer

    sys.settrace(tracer)
    try:
        result = fn()
    finally:
        sys.settrace(None)
    return result, count


def test_fill_bytes_before_a_marker_are_skipped_in_one_step():
    data = _jpeg()
    padded = data[:2] + b"\xff" * 300_000 + data[2:]  # 300 kB of fill before the first marker
    size, lines = _python_lines(lambda: image_size(padded, "JPEG"))
    assert size == (64, 48)
    assert lines < 2_000, f"{lines} Python lines for 300 kB of fill"


def test_stuffed_bytes_in_the_scan_are_skipped_in_one_step():
    data = _jpeg()
    eoi = data.rindex(b"\xff\xd9")
    padded = data[:eoi] + b"\xff\x00" * 100_000 + data[eoi:]  # 200 kB of stuffed 0xFF00 in the scan
    scans, lines = _python_lines(lambda: jpeg_scan_count(padded, 64))
    assert scans == 1
    assert lines < 2_000, f"{lines} Python lines for 200 kB of stuffed bytes"
    assert [m for m, _ in jpeg_markers(padded)].count(0xDA) == 1


# -- 4. no 500 from any OIP input -------------------------------------------------------------

def _doc(**over) -> dict:
    doc = {"inputs": [{"name": n, "shape": [2, 2], "datatype": "UINT8", "data": [0, 1, 2, 3]} for n in ("left", "right")]}
    doc.update(over)
    return doc


def _parse(doc: dict | bytes):
    body = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    return parse_request(body, None, OUTPUTS, max_pixels=1 << 20, max_side=4096)


@pytest.mark.parametrize("body,fragment", [
    (b'{"inputs": [], "id": ' + b"9" * 5000 + b"}", "a number of 5000 characters"),
    (b"[" * 3000 + b"]" * 3000, "nests deeper"),
    (b'{"x": ' + b"[" * 200 + b"]" * 200 + b"}", "nests deeper"),
    (json.dumps(_doc(parameters=[1])).encode(), "parameters must be an object"),
    (json.dumps(_doc(parameters="x")).encode(), "parameters must be an object"),
    (json.dumps(_doc(parameters=5)).encode(), "parameters must be an object"),
    (json.dumps(_doc(outputs=[{"name": "disparity", "parameters": 5}])).encode(), "parameters must be an object"),
    (json.dumps(_doc(parameters={"binary_data_output": "false"})).encode(), "must be true or false"),
    (json.dumps(_doc(outputs=[{"name": "disparity", "parameters": {"binary_data": 1}}])).encode(),
     "must be true or false"),
    (json.dumps(_doc(id=7)).encode(), "'id' must be a string"),
    (json.dumps(_doc(outputs=[])).encode(), "'outputs' is empty"),  # would run the model for nothing
])
def test_malformed_oip_requests_are_protocol_errors(body, fragment):
    with pytest.raises(ProtocolError, match=fragment.replace("(", r"\(")):
        _parse(body)


@pytest.mark.parametrize("data,fragment", [
    ([0, 0.9, 2, 3], "float"),
    ([0, 1, 2, 255.99], "float"),
    ([0, 1, 2, -0.99], "float"),
    ([0, 1, True, 3], "bool"),
    ([0, 1, "7", 3], "str"),
    ([0, 1, 2, 2**70], "0..255"),
    ([[0, 1], [2]], "ragged|holds list"),
])
def test_oip_pixels_must_be_integers_0_to_255_exactly(data, fragment):
    doc = _doc()
    doc["inputs"][0]["data"] = data
    with pytest.raises(ProtocolError, match=fragment):
        _parse(doc)


def test_good_oip_requests_still_parse():
    req = _parse(_doc(id="run-7", parameters={"binary_data_output": False},
                      outputs=[{"name": "confidence", "parameters": {"binary_data": True}}]))
    assert req.id == "run-7" and req.outputs == ["confidence"] and req.binary == {"confidence": True}
    nested = _doc()
    nested["inputs"][1]["data"] = [[0, 1], [2, 3]]  # row-major nesting is allowed
    req = _parse(nested)
    np.testing.assert_array_equal(req.left, req.right)


@pytest.mark.parametrize("body", [
    b'{"inputs": [], "id": ' + b"9" * 5000 + b"}",
    b"[" * 3000 + b"]" * 3000,
    json.dumps(_doc(parameters=[1])).encode(),
    json.dumps(_doc(outputs=[{"name": "disparity", "parameters": 5}])).encode(),
])
def test_through_the_app_they_are_400s(client, body):
    r = client.post("/v2/models/dbstereo-tiny/infer", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and "error" in r.json()


def test_a_numeric_id_is_refused_and_a_string_id_is_echoed(client):
    rgb = np.random.default_rng(1).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    doc = {"id": "pair-1", "inputs": [{"name": n, "shape": [64, 96, 3], "datatype": "UINT8", "data": rgb.reshape(-1).tolist()}
                                      for n in ("left", "right")]}
    r = client.post("/v2/models/dbstereo-tiny/infer", json=doc)
    assert r.status_code == 200 and r.json()["id"] == "pair-1"
    r = client.post("/v2/models/dbstereo-tiny/infer", json={**doc, "id": 7})
    assert r.status_code == 400 and "'id' must be a string" in r.json()["error"]


# -- 3. connections that cannot be hoarded ----------------------------------------------------

def _unread_answer(port: int, h: int = 960, w: int = 1280) -> tuple[int, int]:
    """Ask for a big NPY answer on a socket with a tiny receive buffer, read nothing for 3 s after
    it starts to arrive, then read what is left: (bytes received, the answer's full size from its
    Content-Length)."""
    left, right = stereo_pair(h, w, shift=6)
    files = {n: (f"{n}.png", cv2.imencode(".png", v)[1].tobytes(), "image/png") for n, v in (("left", left),
                                                                                            ("right", right))}
    req = httpx.Request("POST", f"http://127.0.0.1:{port}/v1/disparity", data={"format": "npy"}, files=files)
    payload = b"".join(req.stream)
    head = (f"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: {req.headers['content-type']}\r\n"
            f"Content-Length: {len(payload)}\r\n\r\n").encode()
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(head + payload)
    select.select([s], [], [], 60)  # the answer has begun to arrive: it is written, the clock runs
    time.sleep(3.0)  # past the 1 s write timeout, without reading
    got = b""
    s.settimeout(10)
    try:
        while chunk := s.recv(1 << 16):
            got += chunk
    except (ConnectionResetError, TimeoutError):
        pass
    s.close()
    head_end = got.find(b"\r\n\r\n")
    length = int(next(line.split(b":")[1] for line in got[:head_end].split(b"\r\n")
                      if line.lower().startswith(b"content-length"))) if head_end > 0 else -1
    return len(got) - head_end - 4, length


@pytest.mark.slow
@pytest.mark.parametrize("env", [{"DBSTEREO_WRITE_TIMEOUT_S": "1"}, {"DBSTEREO_MAX_UNSENT_BYTES": "1000000"}],
                         ids=["write-timeout", "unsent-bound"])
def test_an_answer_nobody_reads_is_not_held(server, env):
    """A client that never reads its answer held it for as long as it stayed connected (30 of
    them: 2.08 GB). Past the write timeout, or past the bound on bytes waiting in all
    connections, the connection is closed and the answer dropped; the server serves on. (With
    neither, the same client gets all 4,915,328 bytes after its wait.)"""
    port, proc = server(DBSTEREO_MAX_WORK_PIXELS=str(1280 * 960), **env)
    received, length = _unread_answer(port)
    assert length == 960 * 1280 * 4 + 128 and 0 <= received < length, (received, length)
    assert httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=5).status_code == 200
    assert proc.poll() is None


@pytest.mark.slow
def test_idle_keep_alive_connections_make_room_for_a_new_client(server):
    """At the connection cap, connections idle between requests are closed first: a new client
    is served at once instead of getting 503 for the whole keep-alive period."""
    port, _ = server()  # DBSTEREO_MAX_CONNECTIONS=8
    idle = []
    for _ in range(8):
        s = socket.create_connection(("127.0.0.1", port))
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        s.settimeout(5)
        got = b""
        while not got.endswith(b"}"):  # the whole answer: headers and the JSON body
            got += s.recv(4096)
        assert got.startswith(b"HTTP/1.1 200")
        idle.append(s)
    try:
        t0 = time.monotonic()
        for _ in range(3):  # again and again: each new client evicts one idle connection
            r = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=5)
            assert r.status_code == 200
        assert time.monotonic() - t0 < 3.0
        closed = 0
        for s in idle:
            s.settimeout(0.5)
            try:
                closed += s.recv(1) == b""
            except TimeoutError:
                pass
        assert closed >= 1
    finally:
        for s in idle:
            s.close()


@pytest.mark.slow
def test_a_client_hanging_up_mid_upload_is_client_gone_not_500(server):
    port, _ = server()
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=x\r\n"
              b"Content-Length: 100000\r\n\r\n--x\r\n")
    time.sleep(0.3)
    s.close()
    time.sleep(0.5)
    metrics = httpx.get(f"http://127.0.0.1:{port}/metrics").text
    assert 'dbstereo_rejections_total{reason="client-gone"} 1.0' in metrics
    assert 'status="500"' not in metrics and 'status="499"' in metrics


# -- 5. no silently wrong answer ---------------------------------------------------------------

def _png_files(h: int = 96, w: int = 160) -> dict:
    left, right = stereo_pair(h, w, shift=6)
    enc = [cv2.imencode(".png", v)[1].tobytes() for v in (left, right)]
    return {"left": ("l.png", enc[0], "image/png"), "right": ("r.png", enc[1], "image/png")}


@pytest.mark.parametrize("data", [{"scale": "1e-9"}, {"scale": "0.2"}, {"max_side": "40"}])
def test_a_scale_that_leaves_the_model_nothing_is_422(client, data):
    r = client.post("/v1/disparity", files=_png_files(), data=data)
    assert_problem(r, 422, "invalid-parameter")
    assert "at least 64 per side" in r.json()["detail"]


@pytest.mark.parametrize("h,w", [(1, 1), (15, 160), (96, 8)])
@pytest.mark.parametrize("path", ["/v1/disparity", "/v1/depth", "/v1/pointcloud"])
def test_a_pair_too_small_to_match_is_422(client, path, h, w):
    """A 1x1 pair got one meaningless disparity with a 200; below 16 px a side is refused."""
    data = {"fx": "500", "baseline": "0.1"} if path == "/v1/depth" else (
        {"fx": "500", "baseline": "0.1", "cx": "0", "cy": "0"} if path == "/v1/pointcloud" else {})
    r = client.post(path, files=_png_files(h, w), data=data)
    body = assert_problem(r, 422, "image-too-small")
    assert f"{w}x{h}" in body["detail"]


def test_an_oip_pair_too_small_to_match_is_refused(client):
    r = client.post("/v2/models/dbstereo-tiny/infer", json=_doc())  # 2x2 tensors
    assert r.status_code == 422 and "at least 16" in r.text, r.text


def test_a_scale_that_leaves_enough_still_works(client):
    r = client.post("/v1/disparity", files=_png_files(192, 320), data={"scale": "0.5", "format": "npy"})
    assert r.status_code == 200


@pytest.mark.parametrize("data", [
    {"fx": "1e200", "baseline": "1e100"},   # finite in float64, inf in float32
    {"fx": "1e-320", "baseline": "0.1"},    # subnormal: every depth 0
    {"fx": "1e30", "baseline": "1e10"},     # fx * B over float32's range
])
def test_depth_outside_float32_is_422(client, data):
    assert_problem(client.post("/v1/depth", files=_png_files(), data=data), 422, "invalid-parameter")


@pytest.mark.parametrize("data", [
    {"Q": "1 0 0 -80 0 1 0 -48 0 0 0 500 0 0 1e-45 0"},  # W row of 1e-45: points at infinity
    {"Q": "1 0 0 -80 0 1 0 -48 0 0 0 500 0 0 1e39 0"},   # an entry over float32's range
    {"fx": "500", "cx": "1e308", "cy": "48", "baseline": "0.1"},
    {"fx": "1e-320", "cx": "80", "cy": "48", "baseline": "0.1"},  # z = 0 everywhere
])
def test_reprojection_outside_float32_is_422(client, data):
    assert_problem(client.post("/v1/pointcloud", files=_png_files(), data=data), 422, "invalid-parameter")


def test_a_sane_depth_and_pointcloud_still_work(client):
    assert client.post("/v1/depth", files=_png_files(), data={"fx": "500", "baseline": "0.1"}).status_code == 200
    r = client.post("/v1/pointcloud", files=_png_files(), data={"fx": "500", "cx": "80", "cy": "48", "baseline": "0.1"})
    assert r.status_code == 200 and int(r.headers["x-point-count"]) > 0


def test_a_huge_json_answer_is_refused_before_any_work():
    doc = {"inputs": [{"name": n, "shape": [2048, 2048], "datatype": "UINT8", "parameters": {"binary_data_size": 2048 * 2048}}
                      for n in ("left", "right")]}
    head = json.dumps(doc).encode()
    body = head + bytes(2 * 2048 * 2048)
    with pytest.raises(ProtocolError, match="binary_data_output"):
        parse_request(body, str(len(head)), OUTPUTS, max_pixels=1 << 24, max_side=4096, max_json_values=1 << 22)
    binary = json.dumps({**doc, "parameters": {"binary_data_output": True}}).encode()
    req = parse_request(binary + bytes(2 * 2048 * 2048), str(len(binary)), OUTPUTS, max_pixels=1 << 24, max_side=4096,
                        max_json_values=1 << 22)
    assert req.binary == {"disparity": True, "confidence": True}


@pytest.mark.parametrize("accept,status", [("application/json", 406), ("application/x-ply;q=0", 406),
                                           ("*/*;q=inf", 406), ("application/x-ply", 200), ("*/*", 200)])
def test_pointcloud_honours_accept(client, accept, status):
    r = client.post("/v1/pointcloud", files=_png_files(), headers={"Accept": accept},
                    data={"fx": "500", "cx": "80", "cy": "48", "baseline": "0.1"})
    assert r.status_code == status, r.text
    if status == 406:
        assert_problem(r, 406, "not-acceptable")


def test_a_406_does_not_echo_a_huge_accept_header(client):
    r = client.post("/v1/disparity", files=_png_files(), headers={"Accept": "text/html;" + "x" * 4000})
    assert_problem(r, 406, "not-acceptable")
    assert len(r.json()["detail"]) < 300


def test_a_large_json_part_is_refused_before_it_is_parsed():
    from service.oip import TooLarge

    body = json.dumps(_doc()).encode()
    with pytest.raises(TooLarge, match="DBSTEREO_MAX_OIP_JSON_BYTES"):
        parse_request(body, None, OUTPUTS, max_pixels=1 << 20, max_side=4096, max_json_bytes=len(body) - 1)
    assert parse_request(body, None, OUTPUTS, max_pixels=1 << 20, max_side=4096, max_json_bytes=len(body)).id is None


def test_a_json_answer_written_in_chunks_reads_back_exactly(monkeypatch):
    from service import oip

    monkeypatch.setattr(oip, "JSON_CHUNK", 7)  # many chunks, and a ragged last one
    req = _parse(_doc(id="x"))
    disp = np.arange(50, dtype=np.float32).reshape(5, 10) / 3
    disp[1, 2] = np.nan
    body, headers, media = oip.write_response(req, "m", "1", {"disparity": disp, "confidence": np.ones((5, 10), np.float32)})
    doc = json.loads(body)
    assert media == "application/json" and headers == {} and doc["id"] == "x"
    data = doc["outputs"][0]["data"]
    assert data[12] is None and len(data) == 50
    np.testing.assert_array_equal(np.array([np.nan if v is None else v for v in data], np.float32).reshape(5, 10), disp)
    assert doc["outputs"][1]["data"] == [1.0] * 50
