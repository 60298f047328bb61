"""Hostile inputs and clients against a real ``dbstereo serve`` on loopback: status, time and
server RSS for each hostile case. ``python -m bench.hostile [--python PY]``
(``--python`` runs another checkout's server, e.g. an old commit through PYTHONPATH, for a
before/after table). Bounded: every case stops by itself. Writes bench/results/hostile.json."""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

from .common import add_record_flag, free_port, png, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def scan_bomb(img: np.ndarray, repeats: int) -> bytes:
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    last = data.rfind(b"\xff\xda")
    return data[:-2] + data[last:-2] * repeats + b"\xff\xd9"


def read_until_closed(port: int, payload: bytes, wait_s: float) -> tuple[bytes, float]:
    """Send ``payload`` on a fresh loopback connection and read until the server closes it:
    (what came back, seconds until closed; inf if it was still open after ``wait_s``)."""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.settimeout(wait_s)
        t0 = time.monotonic()
        s.sendall(payload)
        got = b""
        try:
            while chunk := s.recv(65536):
                got += chunk
        except TimeoutError:
            return got, float("inf")
        except ConnectionResetError:
            pass
        return got, time.monotonic() - t0


def raw_socket(port: int, payload: bytes, wait_s: float) -> tuple[str, float]:
    """(first line of the reply, or 'closed' / 'still open'; seconds until the server closed)."""
    got, took = read_until_closed(port, payload, wait_s)
    if took == float("inf"):
        return "still open", took
    return (got.split(b"\r\n", 1)[0].decode() if got else "closed"), took


class Server:
    def __init__(self, python: str, env: dict[str, str]) -> None:
        self.port = free_port()
        env = {**os.environ, "DBSTEREO_PORT": str(self.port), "DBSTEREO_HOST": "127.0.0.1", **env}
        self.proc = subprocess.Popen([python, "-m", "service.cli", "serve"], env=env, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.STDOUT)
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            try:
                if httpx.get(self.url("/readyz"), timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.3)
        raise RuntimeError("server did not become ready")

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def stop(self) -> tuple[int | None, float]:
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = None
        return code, time.monotonic() - t0


class HealthProbe:
    """GET /healthz every 50 ms on its own thread while a case runs: the slowest answer says
    whether the event loop was ever blocked (the bound: within 0.5 s throughout)."""

    def __init__(self, url: str) -> None:
        import threading

        self.url, self.worst, self._stop = url, 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(timeout=30) as c:
            while not self._stop.is_set():
                t0 = time.monotonic()
                try:
                    c.get(self.url)
                except httpx.HTTPError:
                    pass
                self.worst = max(self.worst, time.monotonic() - t0)
                self._stop.wait(0.05)

    def __enter__(self) -> HealthProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def tiff_size_trick() -> bytes:
    """A deflate TIFF listing 20000x20000 first (what libtiff decodes) and 64x64 last."""
    import struct
    import zlib

    pixels = zlib.compress(bytes(20000 * 64), 9)
    entries = [(256, 4, 20000), (257, 4, 20000), (258, 3, 8), (259, 3, 8), (262, 3, 1), (273, 4, 0),
               (277, 3, 1), (278, 4, 20000), (279, 4, len(pixels)), (256, 3, 64), (257, 3, 64)]
    head = 8 + 2 + 12 * len(entries) + 4
    ifd = struct.pack("<H", len(entries))
    for tag, typ, value in entries:
        value = head if tag == 273 else value
        ifd += struct.pack("<HHI", tag, typ, 1) + (struct.pack("<HH", value, 0) if typ == 3 else struct.pack("<I", value))
    return b"II*\x00" + struct.pack("<I", 8) + ifd + b"\x00\x00\x00\x00" + pixels


def oip_json(shape: list[int], value: int = 7, **extra) -> bytes:
    import json

    n = int(np.prod(shape))
    return json.dumps({"inputs": [{"name": k, "shape": shape, "datatype": "UINT8", "data": [value] * n}
                                  for k in ("left", "right")], **extra}).encode()


def round_two(srv: Server, rows: dict[str, dict], ok_files: dict) -> None:
    """The second round of hostile cases, each with the /healthz probe running."""
    pid, url = srv.proc.pid, srv.url("/v1/disparity")
    health = srv.url("/healthz")
    trick = tiff_size_trick()
    rss0 = rss_mb(pid)
    with HealthProbe(health) as probe:
        code, took, _ = timed_post(url, {"left": ("t.tif", trick, "image/tiff"), "right": ("t.tif", trick, "image/tiff")})
    rows["11 TIFF listing 20000x20000 first, 64x64 last"] = {
        "status": code, "seconds": round(took, 2), "bytes": len(trick), "rss_growth_mb": round(rss_mb(pid) - rss0),
        "healthz_worst_s": round(probe.worst, 2)}
    ok, buf = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))
    jpg = buf.tobytes()
    for label, blob in (("30 MB of fill bytes before a marker", jpg[:2] + b"\xff" * 30_000_000 + jpg[2:]),
                        ("20 MB of 0xFF00 in the scan", jpg[:-2] + b"\xff\x00" * 10_000_000 + jpg[-2:])):
        with HealthProbe(health) as probe:
            code, took, _ = timed_post(url, {"left": ("f.jpg", blob, "image/jpeg"), "right": ("f.jpg", blob, "image/jpeg")})
        rows[f"12 JPEG with {label}"] = {"status": code, "seconds": round(took, 2), "healthz_worst_s": round(probe.worst, 2)}
    oip = srv.url("/v2/models/dbstereo-tiny/infer")
    for label, body in (("57 MB JSON request (2048x1536x3 data)", oip_json([1536, 2048, 3])),
                        ("JSON answer of 2048x1536 x 2 outputs", oip_json([1536, 2048]))):
        with HealthProbe(health) as probe:
            t0 = time.monotonic()
            r = httpx.post(oip, content=body, headers={"Content-Type": "application/json"}, timeout=120)
        rows[f"13 OIP {label}"] = {"status": r.status_code, "seconds": round(time.monotonic() - t0, 2),
                                   "bytes": len(body), "answer_bytes": len(r.content),
                                   "healthz_worst_s": round(probe.worst, 2)}
    # Binary inputs, the answer in JSON: 1280x960 x 2 outputs = 2.46M values (under
    # DBSTEREO_MAX_JSON_OUTPUT_VALUES), written on the codec pool in chunks.
    import json

    h, w = 960, 1280
    gray = cv2.cvtColor(textured_pair(h, w)[0], cv2.COLOR_RGB2GRAY)
    head = json.dumps({"inputs": [{"name": k, "shape": [h, w], "datatype": "UINT8",
                                   "parameters": {"binary_data_size": h * w}} for k in ("left", "right")]}).encode()
    with HealthProbe(health) as probe:
        t0 = time.monotonic()
        r = httpx.post(oip, content=head + gray.tobytes() + gray.tobytes(), timeout=120,
                       headers={"Inference-Header-Content-Length": str(len(head)),
                                "Content-Type": "application/octet-stream"})
    rows["13 OIP binary 1280x960 inputs, JSON answer"] = {"status": r.status_code,
                                                         "seconds": round(time.monotonic() - t0, 2),
                                                         "answer_bytes": len(r.content),
                                                         "healthz_worst_s": round(probe.worst, 2)}
    for label, body in (("5000-digit integer", b'{"inputs": [], "id": ' + b"9" * 5000 + b"}"),
                        ("3000-deep nesting", b"[" * 3000 + b"]" * 3000),
                        ("parameters: [1]", oip_json([2, 2], parameters=[1])),
                        ("outputs[].parameters: 5", oip_json([2, 2], outputs=[{"name": "disparity", "parameters": 5}])),
                        ("pixel 0.9", oip_json([2, 2]).replace(b"7", b"0.9")),
                        ("binary_data_output: \"false\"", oip_json([2, 2], parameters={"binary_data_output": "false"})),
                        ("numeric id", oip_json([2, 2], id=7))):
        r = httpx.post(oip, content=body, headers={"Content-Type": "application/json"}, timeout=30)
        rows[f"14 OIP {label}"] = {"status": r.status_code}
    for label, data, route in (("scale=1e-9", {"scale": "1e-9"}, "/v1/disparity"),
                               ("fx=1e200, baseline=1e100", {"fx": "1e200", "baseline": "1e100"}, "/v1/depth"),
                               ("Q with W row 1e-45", {"Q": "1 0 0 -320 0 1 0 -240 0 0 0 500 0 0 1e-45 0"},
                                "/v1/pointcloud"),
                               ("fx=1e-320", {"fx": "1e-320", "cx": "320", "cy": "240", "baseline": "0.1"},
                                "/v1/pointcloud")):
        code, _, _ = timed_post(srv.url(route), ok_files, data=data)
        rows[f"15 {route} {label}"] = {"status": code}
    code, _, _ = timed_post(srv.url("/v1/pointcloud"), ok_files, headers={"Accept": "application/json"},
                            data={"fx": "500", "cx": "320", "cy": "240", "baseline": "0.1"})
    rows["16 /v1/pointcloud with Accept: application/json"] = {"status": code}
    # 300 connections that each send one request and then sit idle, then a new client.
    idle = []
    try:
        for _ in range(300):
            sock = socket.create_connection(("127.0.0.1", srv.port))
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            idle.append(sock)
        time.sleep(1.0)
        t0 = time.monotonic()
        try:
            status: int | str = httpx.get(health, timeout=10).status_code
        except httpx.HTTPError as e:
            status = type(e).__name__
        rows["17 a new client after 300 idle keep-alive connections"] = {"status": status,
                                                                          "seconds": round(time.monotonic() - t0, 2)}
    finally:
        for sock in idle:
            sock.close()


def _calibration(w: int, h: int, **change) -> dict:
    """A plausible side-by-side rig's calibration at w x h, with ``change`` applied."""
    k = [[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]]
    cal = {"image_size": [w, h], "left": {"K": k, "D": [0, 0, 0, 0, 0]}, "right": {"K": k, "D": [0, 0, 0, 0, 0]},
           "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "T": [-0.1, 0, 0]}
    cal.update(change)
    return cal


def round_three(srv: Server, rows: dict[str, dict], ok_files: dict, python: str, env: dict[str, str]) -> None:
    """The third probe's cases, each with the /healthz probe running where it takes time."""
    import json

    pid, health = srv.proc.pid, srv.url("/healthz")
    url = srv.url("/v1/disparity")
    deep = "[" * 1000 + "]" * 1000
    k = [[512, 0, 320], [0, 512, 240], [0, 0, 1]]
    for label, cal in (("nested 1000 deep", deep), ("empty", ""),
                       ("vertical rig", json.dumps(_calibration(640, 480, T=[-0.01, 0.1, 0]))),
                       ("cx = 1e9", json.dumps(_calibration(640, 480, left={"K": [[512, 0, 1e9], [0, 512, 240],
                                                                                  [0, 0, 1]], "D": [0] * 5}))),
                       ("distortion 1e10", json.dumps(_calibration(640, 480, left={"K": k, "D": [1e10, 0, 0, 0, 0]}))),
                       ("R at 90 degrees", json.dumps(_calibration(640, 480, R=[[0, 0, 1], [0, 1, 0], [-1, 0, 0]]))),
                       ("z-dominant T", json.dumps(_calibration(640, 480, T=[-0.01, 0, 0.2]))),
                       ("swapped cameras", json.dumps(_calibration(640, 480, T=[0.1, 0, 0]))),
                       ("skew in K", json.dumps(_calibration(640, 480, left={"K": [[512, 3, 320], [0, 512, 240],
                                                                                  [0, 0, 1]], "D": [0] * 5})))):
        for route, extra in (("/v1/disparity", {}), ("/v1/depth", {}), ("/v1/pointcloud", {}), ("/v1/rectify", {})):
            code, _, _ = timed_post(srv.url(route), ok_files, data={"calibration": cal, **extra})
            rows[f"18 calibration {label} on {route}"] = {"status": code}
    tiny = png(np.zeros((1, 1, 3), np.uint8))
    code, _, _ = timed_post(url, {"left": ("t.png", tiny, "image/png"), "right": ("t.png", tiny, "image/png")})
    rows["19 a 1x1 pair"] = {"status": code}
    r = httpx.post(srv.url("/v2/models/dbstereo-tiny/infer"), content=oip_json([32, 32], outputs=[]),
                   headers={"Content-Type": "application/json"}, timeout=30)
    rows["19 OIP outputs: []"] = {"status": r.status_code}
    smuggle = (b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=x\r\n"
               b"Content-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\nGET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    got, _ = read_until_closed(srv.port, smuggle, 10)
    rows["20 Content-Length and Transfer-Encoding, a request behind"] = {
        "first": got.split(b"\r\n", 1)[0].decode() if got else "closed", "answers": got.count(b"HTTP/1.1 ")}
    # 21. clients that never read their (50 MB NPY) answers: what the server holds meanwhile.
    big = png(np.zeros((3072, 4096, 3), np.uint8))
    body = httpx.Request("POST", url, data={"format": "npy"},
                         files={"left": ("z.png", big, "image/png"), "right": ("z.png", big, "image/png")})
    payload = b"".join(body.stream)
    head = (f"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: {body.headers['content-type']}\r\n"
            f"Content-Length: {len(payload)}\r\n\r\n").encode()
    rss0, socks = rss_mb(pid), []
    with HealthProbe(health) as probe:
        try:
            for _ in range(12):
                sock = socket.socket()
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                sock.connect(("127.0.0.1", srv.port))
                sock.sendall(head + payload)
                socks.append(sock)
            time.sleep(25)
            held = rss_mb(pid) - rss0
        finally:
            for sock in socks:
                sock.close()
    rows["21 twelve clients that never read 50 MB answers"] = {"rss_growth_mb_while_connected": round(held),
                                                              "healthz_worst_s": round(probe.worst, 2)}
    # 22. 24 concurrent 4096x3072 rectifications and a 640x480 disparity sent meanwhile.
    cal4k = json.dumps(_calibration(4096, 3072))
    rect = {"left": ("z.png", big, "image/png"), "right": ("z.png", big, "image/png")}

    async def flood() -> list:
        loop = asyncio.get_running_loop()
        jobs = [loop.run_in_executor(None, lambda: timed_post(srv.url("/v1/rectify"), rect,
                                                              data={"calibration": cal4k, "format": "npz"}))
                for _ in range(24)]
        await asyncio.sleep(0.5)
        jobs.append(loop.run_in_executor(None, lambda: timed_post(url, ok_files, headers={"X-Request-Timeout-Ms": "10000"})))
        return await asyncio.gather(*jobs)

    with HealthProbe(health) as probe:
        res = asyncio.run(flood())
    rows["22 24 concurrent 4096x3072 rectifications"] = {
        "status_counts": {k: sum(1 for r in res[:-1] if str(r[0]) == k) for k in sorted({str(r[0]) for r in res[:-1]})},
        "healthz_worst_s": round(probe.worst, 2)}
    rows["22 640x480 disparity sent meanwhile, 10 s deadline"] = {"status": res[-1][0], "seconds": round(res[-1][1], 2)}
    cal640 = json.dumps(_calibration(640, 480))
    dup = [("left", ok_files["left"]), ("left", ok_files["left"]), ("right", ok_files["right"])]
    rows["26 rectify with 'left' twice"] = {"status": httpx.post(srv.url("/v1/rectify"), files=dup,
                                                                  data={"calibration": cal640}).status_code}
    for accept in ("application/x-npz;q=0", "image/jpeg"):
        code, _, hdrs = timed_post(srv.url("/v1/rectify"), ok_files, data={"calibration": cal640},
                                   headers={"Accept": accept})
        rows[f"26 rectify with Accept: {accept}"] = {"status": code,
                                                     "type": dict(hdrs).get("content-type", "")}
    code, _, _ = timed_post(url, ok_files, data={"rig": ""})
    rows["26 an empty rig= field"] = {"status": code}
    keyed_cases(python, env, rows, ok_files)


def keyed_cases(python: str, env: dict[str, str], rows: dict[str, dict], ok_files: dict) -> None:
    """23. A second server with API keys: no key, a wrong key, one key's flood and another key's
    requests at the same moment, /metrics without the right."""
    import hashlib
    import json
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        keys = Path(tmp) / "keys.json"
        rec = [{"name": n, "sha256": hashlib.sha256(k.encode()).hexdigest(), "rate_per_s": r, "burst": b,
                "max_in_flight": f} for n, k, r, b, f in (("flood", "dbs_flood", 5, 5, 8),
                                                          ("steady", "dbs_steady", 50, 50, 32))]
        keys.write_text(json.dumps({"keys": rec}))
        # Hostile rig files beside a good one, and a numba cache directory that others can write.
        rigs = Path(tmp) / "rigs"
        rigs.mkdir()
        (rigs / "good.json").write_text(json.dumps(_calibration(640, 480)))
        (rigs / "huge.json").write_text(json.dumps(_calibration(12000, 8000)))
        (rigs / "deep.yml").write_text("%YAML:1.0\nM1: " + "[" * 50_000 + "]" * 50_000 + "\n")
        (rigs / "laughs.yaml").write_text("a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
            f"{c}: &{c} [{', '.join(['*' + p] * 10)}]\n" for p, c in zip("abcdefg", "bcdefgh", strict=True)))
        (rigs / "caméra.json").write_text(json.dumps(_calibration(640, 480)))
        shared_tmp = Path(tmp) / "shared-tmp"
        (shared_tmp / "dbstereo-numba").mkdir(parents=True)
        (shared_tmp / "dbstereo-numba").chmod(0o777)
        srv = Server(python, {**env, "DBSTEREO_API_KEYS_FILE": str(keys), "DBSTEREO_RIGS_DIR": str(rigs),
                              "TMPDIR": str(shared_tmp)})
        try:
            listed = httpx.get(srv.url("/v1/rigs"), headers={"X-API-Key": "dbs_steady"}).json()
            rows["24 rig files: started with"] = {"rigs": [r["name"] for r in listed["rigs"]],
                                                  "unavailable": sorted(listed["unavailable"])}
            code, _, _ = timed_post(srv.url("/v1/rectify"), ok_files, data={"rig": "huge"},
                                    headers={"X-API-Key": "dbs_steady"})
            rows["24 rectify with a 12000x8000 rig (maps over the cache bound)"] = {"status": code}
            used = sorted(p.name for p in shared_tmp.iterdir())
            rows["25 numba cache dir writable by others"] = {"ready": True, "tmp_holds": used}
            url = srv.url("/v1/disparity")
            rows["23 keys: no key"] = {"status": timed_post(url, ok_files)[0]}
            rows["23 keys: a wrong key"] = {"status": timed_post(url, ok_files, headers={"X-API-Key": "dbs_x"})[0]}
            rows["23 keys: /metrics without the metrics right"] = {
                "status": httpx.get(srv.url("/metrics"), headers={"X-API-Key": "dbs_steady"}).status_code}

            async def both() -> tuple[list, list]:
                async with httpx.AsyncClient(timeout=60) as c:
                    flood = [c.get(srv.url("/v1/models"), headers={"X-API-Key": "dbs_flood"}) for _ in range(40)]
                    steady = [c.get(srv.url("/v1/models"), headers={"X-API-Key": "dbs_steady"}) for _ in range(20)]
                    got = await asyncio.gather(*flood, *steady)
                return [r.status_code for r in got[:40]], [r.status_code for r in got[40:]]

            flood, steady = asyncio.run(both())
            rows["23 keys: 40 requests at once on a 5/s key"] = {"status_counts": {str(k): flood.count(k)
                                                                                  for k in sorted(set(flood))}}
            rows["23 keys: 20 requests at the same moment on another key"] = {
                "status_counts": {str(k): steady.count(k) for k in sorted(set(steady))}}
        finally:
            srv.stop()


def timed_post(url: str, files: dict, data: dict | None = None, headers: dict | None = None,
               timeout: float = 120) -> tuple[int | str, float, list[tuple[str, str]]]:
    t0 = time.monotonic()
    try:
        r = httpx.post(url, files=files, data=data or {}, headers=headers or {}, timeout=timeout)
        return r.status_code, time.monotonic() - t0, list(r.headers.multi_items())
    except httpx.HTTPError as e:
        return type(e).__name__, time.monotonic() - t0, []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--label", default="this checkout")
    ap.add_argument("--out", default="hostile")
    args = ap.parse_args()
    # A rectification cache that holds one 4096x3072 rig (151 MB of maps; the default 64 MB refuses it).
    env = {"DBSTEREO_MODEL_STORE": str(ROOT / "model_store"), "DBSTEREO_DRAIN_DELAY_S": "1",
           "DBSTEREO_GRACEFUL_TIMEOUT_S": "10", "DBSTEREO_RECTIFY_CACHE_BYTES": str(256 * 1024 * 1024)}
    rows: dict[str, dict] = {}
    left, right = textured_pair(480, 640)
    ok_files = {"left": ("l.png", png(left), "image/png"), "right": ("r.png", png(right), "image/png")}
    zeros = png(np.zeros((3000, 4000, 3), np.uint8))

    srv = Server(args.python, env)
    pid = srv.proc.pid
    url = srv.url("/v1/disparity")
    try:
        # 1. one small request that decodes to a 4000x3000 pair
        rss0 = rss_mb(pid)
        code, took, _ = timed_post(url, {"left": ("z.png", zeros, "image/png"), "right": ("z.png", zeros, "image/png")})
        rows["1 zero 4000x3000 pair (70 KB)"] = {"status": code, "seconds": round(took, 2), "rss_before_mb": round(rss0),
                                                 "rss_after_mb": round(rss_mb(pid)), "rss_peak_mb": round(rss_mb(pid, "VmHWM"))}
        # 2. progressive-JPEG scan bomb with a 3 s deadline, and a valid pair sent meanwhile with 5 s
        bomb = scan_bomb(np.full((3000, 4000, 3), 128, np.uint8), 1500)

        async def bombs() -> list:
            loop = asyncio.get_running_loop()
            jobs = [loop.run_in_executor(None, lambda: timed_post(url, {"left": ("b.jpg", bomb, "image/jpeg"),
                                                                        "right": ("b.jpg", bomb, "image/jpeg")},
                                                                  headers={"X-Request-Timeout-Ms": "3000"}))
                    for _ in range(2)]
            await asyncio.sleep(0.3)
            jobs.append(loop.run_in_executor(None, lambda: timed_post(url, ok_files,
                                                                      headers={"X-Request-Timeout-Ms": "5000"})))
            return await asyncio.gather(*jobs)

        res = asyncio.run(bombs())
        rows["2 two scan-bomb pairs, 3 s deadline"] = {"status": [r[0] for r in res[:2]],
                                                       "seconds": [round(r[1], 2) for r in res[:2]],
                                                       "bytes": len(bomb)}
        rows["2 valid pair sent meanwhile, 5 s deadline"] = {"status": res[2][0], "seconds": round(res[2][1], 2)}

        # 3. 64 concurrent valid requests: when does the first 503 come?
        async def burst() -> list:
            async with httpx.AsyncClient(timeout=60, limits=httpx.Limits(max_connections=64)) as c:
                async def one():
                    t0 = time.monotonic()
                    try:
                        r = await c.post(url, files=ok_files)
                    except httpx.HTTPError as e:
                        return type(e).__name__, time.monotonic() - t0
                    return r.status_code, time.monotonic() - t0
                return await asyncio.gather(*(one() for _ in range(64)))

        res = asyncio.run(burst())
        refused = [t for code, t in res if code == 503]
        rows["3 64 concurrent valid requests"] = {
            "status_counts": {k: sum(1 for c, _ in res if str(c) == k) for k in sorted({str(c) for c, _ in res})},
            "first_503_s": round(min(refused), 2) if refused else None,
            "median_503_s": round(float(np.median(refused)), 2) if refused else None}

        # 4. a connection that sends nothing; one that dribbles its headers
        first, took = raw_socket(srv.port, b"", 100)
        rows["4 idle connection"] = {"reply": first, "closed_after_s": round(took, 1)}
        first, took = raw_socket(srv.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n", 100)
        rows["4 headers never finished"] = {"reply": first, "closed_after_s": round(took, 1)}

        # 5. 8 concurrent 63 MB uploads
        rss0 = rss_mb(pid)
        blob = np.random.default_rng(0).integers(0, 255, 63 * 1024 * 1024, dtype=np.uint8).tobytes()

        big = {"left": ("a.png", b"\x89PNG\r\n\x1a\n" + blob, "image/png"), "right": ("b.png", png(right), "image/png")}

        async def uploads() -> list:
            loop = asyncio.get_running_loop()
            return await asyncio.gather(*(loop.run_in_executor(None, lambda: timed_post(url, big)) for _ in range(8)))

        res = asyncio.run(uploads())
        rows["5 eight 63 MB uploads"] = {"status": sorted(str(r[0]) for r in res), "rss_before_mb": round(rss0),
                                         "rss_after_mb": round(rss_mb(pid))}
        # 6. non-finite camera parameters
        for fields in ({"fx": "inf", "baseline": "0.5"}, {"fx": "1e308", "baseline": "1e308"},
                       {"fx": "700", "baseline": "0.5", "doffs": "nan"}):
            code, _, _ = timed_post(srv.url("/v1/depth"), ok_files, data={**fields, "format": "npy"})
            rows[f"6 depth {fields}"] = {"status": code}
        # 7. X-Request-ID on an error
        _, _, headers = timed_post(url, ok_files, data={"model": "nope"})
        rows["7 X-Request-ID on an error"] = {"copies": sum(1 for k, _ in headers if k == "x-request-id")}
        # 10. small things
        first, _ = raw_socket(srv.port, b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n", 10)
        rows["10 Content-Length: abc"] = {"reply": first}
        rows["10 HEAD /healthz"] = {"status": httpx.head(srv.url("/healthz")).status_code}
        r = httpx.post(url, content=b"--x--\r\n", headers={"Content-Type": "multipart/form-dataX; boundary=x"})
        rows["10 multipart/form-dataX"] = {"status": r.status_code}
        dup = [("left", ("l.png", png(left), "image/png")), ("left", ("l.png", png(left), "image/png")),
               ("right", ("r.png", png(right), "image/png"))]
        rows["10 'left' sent twice"] = {"status": httpx.post(url, files=dup, timeout=60).status_code}
        round_two(srv, rows, ok_files)
        with HealthProbe(srv.url("/healthz")) as whole:
            round_three(srv, rows, ok_files, args.python, env)
        rows["27 /healthz, worst answer throughout rows 18-26"] = {"seconds": round(whole.worst, 2)}
        # 8. a request that expires while queued, counted how many times?
        timed_post(url, ok_files, headers={"X-Request-Timeout-Ms": "0.001"})
        text = httpx.get(srv.url("/metrics")).text
        rows["8 rejections counted"] = {"lines": [ln for ln in text.splitlines()
                                                  if ln.startswith("dbstereo_rejections_total{")]}
        # 9. drain with a slow uploader
        s = socket.create_connection(("127.0.0.1", srv.port))
        s.sendall(b"POST /v1/disparity HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=x\r\n"
                  b"Content-Length: 100000\r\n\r\n--x\r\n")
        time.sleep(0.5)
        code, took = srv.stop()
        s.settimeout(5)
        try:
            reply = s.recv(200).split(b"\r\n", 1)[0].decode() or "closed"
        except (TimeoutError, ConnectionResetError, OSError):
            reply = "no reply"
        s.close()
        rows["9 SIGTERM with a 1 byte/s uploader (drain 1 s + graceful 10 s)"] = {
            "exit_code": code, "exit_after_s": round(took, 1), "uploader_got": reply}
    finally:
        if srv.proc.poll() is None:
            srv.proc.kill()
    for case, row in rows.items():
        print(f"{case:<58} {row}")
    print(f"wrote {write(args.out, {'label': args.label, 'cases': rows}, args.record)}")


if __name__ == "__main__":
    main()
