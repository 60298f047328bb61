"""Peak memory of the real service: what a container's memory limit must hold.

Starts ``dbstereo serve`` on loopback, waits until it is ready, then posts one pair at the largest
size inference runs at (``max_work_pixels``: larger pairs are downscaled to it) to every shipped
model at once, and reads the process's peak resident set (VmHWM) before and after. The arena of
a one-off run above the resident sizes is given back afterwards (service/arena_policy.py), so the
resident set drops again: the peak is what the limit has to allow.

    python -m bench.memory [--width 1280 --height 960] [--record]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import time
from pathlib import Path

import cv2
import httpx

from bench.common import served, textured_pair

ROOT = Path(__file__).resolve().parents[1]


def _status(pid: int) -> dict:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmHWM", "VmRSS"):
            out[key] = round(int(value.split()[0]) / 1024, 1)  # MiB
    return out


RIGS = 8


def _calibration(width: int, height: int, i: int) -> dict:
    """The i-th of several distinct, plausible rigs at this image size."""
    f = 0.8 * width + 10 * i
    k = [[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]
    return {"image_size": [width, height], "left": {"K": k, "D": [0.01 * i, 0, 0, 0, 0]},
            "right": {"K": k, "D": [0, 0, 0, 0, 0]}, "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            "T": [-0.1, 0, 0], "units": "m"}


def _gauge(text: str, name: str) -> float:
    rows = [line for line in text.splitlines() if line.startswith(name + " ")]
    return float(rows[0].split()[1]) if rows else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--record", action="store_true", help="write bench/results/memory.json")
    args = ap.parse_args()
    left, right = textured_pair(args.height, args.width)
    lb, rb = (cv2.imencode(".png", x)[1].tobytes() for x in (left, right))
    models = sorted(p.name for p in (ROOT / "model_store").iterdir() if (p / "model.json").exists())
    with served() as (proc, port):
        ready = _status(proc.pid)

        def post(model: str) -> int:
            return httpx.post(f"http://127.0.0.1:{port}/v1/disparity", data={"model": model},
                              files={"left": lb, "right": rb}, timeout=300).status_code

        with cf.ThreadPoolExecutor(len(models)) as pool:
            codes = dict(zip(models, pool.map(post, models), strict=True))
        # Then fill the rectification cache: distinct calibrations at this size, each one's maps
        # cached until the LRU's byte bound (DBSTEREO_RECTIFY_CACHE_BYTES) pushes the oldest out.
        rect_codes = [httpx.post(f"http://127.0.0.1:{port}/v1/rectify", files={"left": lb, "right": rb},
                                 data={"calibration": json.dumps(_calibration(args.width, args.height, i))},
                                 headers={"Accept": "application/x-npz"}, timeout=120).status_code
                      for i in range(RIGS)]
        cache = _gauge(httpx.get(f"http://127.0.0.1:{port}/metrics").text, "dbstereo_rectify_cache_bytes")
        time.sleep(1)
        after = _status(proc.pid)
    result = {"size": [args.height, args.width], "models": models, "status": codes,
              "ready_rss_mib": ready["VmRSS"], "peak_rss_mib": after["VmHWM"], "rss_after_mib": after["VmRSS"],
              "rectify": {"calibrations": RIGS, "status": sorted(set(rect_codes)),
                          "cache_mib": round(cache / 2**20, 1)}}
    print(json.dumps(result, indent=1))
    if any(c != 200 for c in codes.values()):
        raise SystemExit(f"a request failed: {codes}")
    if args.record:
        (ROOT / "bench/results/memory.json").write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
