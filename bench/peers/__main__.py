"""``python -m bench.peers``: our service against BentoML serving the same ONNX, on loopback.

Both servers run at once (each with the machine's usable cores for onnxruntime); the load
visits them in turns, c = 1, 8 and 16 in each of ``--rounds`` rounds, so the machine's drift
falls on both alike. The same 640x480 pair, multipart PNGs in and a 16-bit PNG out for both.
BentoML lives in its own venv (``.venv-peers``: the ``[peers]`` extra, made on first use), so
it can never change what the service runs with. Writes runs/bench/peers.json (``--record``:
bench/results/peers.json, the README's source)."""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from service.cpu import available_cpus

from ..common import add_record_flag, free_port, machine, png, served, textured_pair, write
from ..service import load

ROOT = Path(__file__).resolve().parent.parent.parent
VENV = ROOT / ".venv-peers"
PEER_PACKAGES = ["bentoml>=1.4,<1.5", "onnxruntime", "opencv-python-headless", "numpy"]  # pyproject's [peers]
LEVELS = (1, 8, 16)


def peer_venv() -> Path:
    bentoml = VENV / "bin" / "bentoml"
    if not bentoml.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
        subprocess.run([str(VENV / "bin" / "pip"), "install", "-q", *PEER_PACKAGES], check=True)
    return bentoml


def start_peer(model_dir: Path, threads: int) -> tuple[subprocess.Popen, int]:
    port = free_port()
    env = {**os.environ, "PEER_MODEL_DIR": str(model_dir), "PEER_THREADS": str(threads),
           "BENTOML_DO_NOT_TRACK": "True", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([str(peer_venv()), "serve", "bench.peers.bentoml_service:Stereo", "--host", "127.0.0.1",
                             "--port", str(port)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    t_end = time.monotonic() + 180
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise SystemExit(f"bentoml exited with {proc.returncode} before it was ready")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc, port
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    raise SystemExit("bentoml did not become ready in 180 s")


def stop(proc: subprocess.Popen) -> None:
    import signal

    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        os.killpg(proc.pid, signal.SIGKILL)


def same_answer(port_a: int, path_a: str, port_b: int, path_b: str, files: dict) -> float:
    """Largest |difference| in px between the two servers' PNG answers to the same pair."""
    import cv2

    out = []
    for port, path in ((port_a, path_a), (port_b, path_b)):
        r = httpx.post(f"http://127.0.0.1:{port}{path}", files=files, timeout=120)
        r.raise_for_status()
        out.append(cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float64) / 256)
    return float(np.abs(out[0] - out[1]).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_record_flag(ap)
    ap.add_argument("--model", default="dbstereo-tiny")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    model_dir = ROOT / "model_store" / args.model
    threads = available_cpus()
    left, right = textured_pair()
    files = {"left": ("l.png", png(left), "image/png"), "right": ("r.png", png(right), "image/png")}
    peer, peer_port = start_peer(model_dir, threads)
    try:
        with served({"DBSTEREO_DEFAULT_MODEL": args.model}, timeout_s=180) as (_, port):
            targets = {"ours": (port, "/v1/disparity"), "bentoml": (peer_port, "/disparity")}
            diff = same_answer(port, "/v1/disparity", peer_port, "/disparity", files)
            for p, path in targets.values():
                asyncio.run(load(p, files, 1, 2, path))  # warm both
            runs: dict[str, dict[int, list[dict]]] = {k: {c: [] for c in LEVELS} for k in targets}
            for _ in range(args.rounds):
                for c in LEVELS:
                    for name, (p, path) in targets.items():
                        runs[name][c].append(asyncio.run(load(p, files, c, max(8, 2 * c), path)))
    finally:
        stop(peer)
        for tmp in Path("/dev/shm").glob("peer-*"):
            shutil.rmtree(tmp, ignore_errors=True)
    levels = []
    print(f"model {args.model}, 640x480, {threads} threads each, {args.rounds} interleaved rounds; "
          f"max |ours - bentoml| {diff:.4f} px")
    print(f"{'conc':>5}{'ours pairs/s':>14}{'bentoml':>10}{'ratio':>8}{'ours p99 ms':>13}{'bentoml p99':>13}{'errors':>8}")
    for c in LEVELS:
        row = {"concurrency": c}
        for name in targets:
            rs = runs[name][c]
            lat = [r["p99_ms"] for r in rs]
            row[name] = {"throughput_rps": float(np.median([r["throughput_rps"] for r in rs])),
                         "p50_ms": float(np.median([r["p50_ms"] for r in rs])), "p99_ms": float(max(lat)),
                         "errors": sum(sum(r["errors"].values()) for r in rs), "rounds": rs}
        row["throughput_ratio"] = row["ours"]["throughput_rps"] / row["bentoml"]["throughput_rps"]
        row["p99_ratio"] = row["ours"]["p99_ms"] / row["bentoml"]["p99_ms"]
        levels.append(row)
        print(f"{c:>5}{row['ours']['throughput_rps']:>14.2f}{row['bentoml']['throughput_rps']:>10.2f}"
              f"{row['throughput_ratio']:>8.2f}{row['ours']['p99_ms']:>13.1f}{row['bentoml']['p99_ms']:>13.1f}"
              f"{row['ours']['errors'] + row['bentoml']['errors']:>8}")
    c8 = next(r for r in levels if r["concurrency"] == 8)
    goals = {"c8_throughput_ge_1.1x_bentoml": c8["throughput_ratio"] >= 1.1, "c8_p99_le_bentoml": c8["p99_ratio"] <= 1.0}
    for k, v in goals.items():
        print(f"  {'PASS' if v else 'MISS'}  {k}")
    path = write("peers", {"model": args.model, "size": [480, 640], "threads": threads, "machine": machine(),
                           "rounds": args.rounds, "max_abs_diff_px": diff, "peer": "bentoml " + peer_version(),
                           "levels": levels, "targets": goals}, args.record)
    print(f"wrote {path}")


def peer_version() -> str:
    r = subprocess.run([str(VENV / "bin" / "python"), "-c", "import bentoml; print(bentoml.__version__)"],
                       capture_output=True, text=True)
    return r.stdout.strip()


if __name__ == "__main__":
    main()
