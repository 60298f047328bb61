"""Shared by the benchmarks: a textured test pair and percentile helpers."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
# Where a run goes unless it is recorded: beside the other run outputs, gitignored, so running a
# bench never changes the files the README is rendered from (and a docs test compares).
SCRATCH = Path(__file__).resolve().parent.parent / "runs" / "bench"


def add_record_flag(ap) -> None:
    ap.add_argument("--record", action="store_true",
                    help=f"write to {RESULTS.relative_to(RESULTS.parent.parent)} (the README's sources) "
                         f"instead of {SCRATCH.relative_to(SCRATCH.parent.parent)}")


def server_timing(headers) -> dict[str, float]:
    """A response's Server-Timing header as {part: milliseconds}."""
    parts = {}
    for item in headers["server-timing"].split(","):
        key, _, dur = item.strip().partition(";dur=")
        parts[key] = float(dur)
    return parts


def textured_pair(height: int = 480, width: int = 640, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """A generated scene (the project's own generator, test split) at the benchmark size."""
    from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng

    p = generate_pair(pair_rng("test", 10_000 + seed), SceneSpec(height, width, 192))
    return p["left"], p["right"]


def free_port() -> int:
    """A free TCP port on loopback (benches bind their servers to 127.0.0.1 only)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def served(env: dict[str, str] | None = None, timeout_s: float = 180.0) -> Iterator[tuple[subprocess.Popen, int]]:
    """The real service (``dbstereo serve``) on a free loopback port, ready: (its process, port).
    ``env`` adds DBSTEREO_* settings; the service is stopped with SIGTERM on the way out."""
    import httpx

    port = free_port()
    full = {**os.environ, **(env or {}), "DBSTEREO_PORT": str(port), "DBSTEREO_HOST": "127.0.0.1"}
    server = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=full, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + timeout_s
        while True:
            if server.poll() is not None:
                raise SystemExit(f"the service exited with {server.returncode} before it was ready")
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > t_end:
                raise SystemExit(f"the service did not become ready in {timeout_s:g} s")
            time.sleep(0.3)
        yield server, port
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)


def png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()


def percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1000.0
    return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
            "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean())}


def machine() -> dict:
    import os

    from service.cpu import available_cpus

    return {"cpu": platform.processor() or platform.machine(), "cores_usable": available_cpus(),
            "cores_host": os.cpu_count(), "python": platform.python_version()}


def write(name: str, data: dict, record: bool = False) -> Path:
    folder = RESULTS if record else SCRATCH
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.json"
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path
