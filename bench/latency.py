"""Per-pair onnxruntime latency of each shipped model at 640x480 on 2 threads, next to OpenCV
SGBM 3-way on the same pair in the same run. ``python -m bench.latency``"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from dbstereo.onnx_runner import OnnxStereo
from dbstereo.sgbm import sgbm_disparity

from .common import machine, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent


def time_it(fn, repeats: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--store", default=str(ROOT / "model_store"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    args = ap.parse_args()
    left, right = textured_pair(args.height, args.width)
    rows = {}
    sgbm = time_it(lambda: sgbm_disparity(left, right, 192), args.repeats)
    rows["opencv-sgbm-3way"] = {"median_ms": float(np.median(sgbm) * 1000)}
    for model_dir in sorted(p for p in Path(args.store).iterdir() if (p / "model.json").exists()):
        runner = OnnxStereo(model_dir, intra_threads=args.threads)
        t = time_it(lambda r=runner: r.predict(left, right), args.repeats)
        rows[model_dir.name] = {"median_ms": float(np.median(t) * 1000), "min_ms": float(np.min(t) * 1000)}
    base = rows["opencv-sgbm-3way"]["median_ms"]
    print(f"{args.width}x{args.height}, onnxruntime CPU, {args.threads} threads, median of {args.repeats}")
    print(f"{'method':<22}{'ms/pair':>10}{'x SGBM':>9}")
    for name, r in rows.items():
        r["ratio_to_sgbm"] = r["median_ms"] / base
        print(f"{name:<22}{r['median_ms']:>10.1f}{r['ratio_to_sgbm']:>9.2f}")
    path = write("latency", {"size": [args.height, args.width], "threads": args.threads, "repeats": args.repeats,
                             "sgbm_num_disparities": 192, "machine": machine(), "results": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
