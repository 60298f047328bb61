"""Per-pair latency of each shipped model at 640x480 on 2 threads, raw (``session.run`` through
the runtime contract) and through the service (the real app in-process: PNG upload, decode,
queue, inference, 16-bit PNG encode; Server-Timing's ``infer`` beside it), next to OpenCV SGBM
3-way with 192 disparities on the same pair, in the same run. ``python -m bench.latency
[--stages DIR ...]``: with --stages, also the default model's weights exported with a
full-resolution stage left out, so each stage's cost is a difference within one run."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from dbstereo.onnx_runner import OnnxStereo
from dbstereo.sgbm import sgbm_disparity

from .common import add_record_flag, machine, png, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent


def time_it(fn, repeats: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def through_service(store: Path, name: str, left: np.ndarray, right: np.ndarray, threads: int, repeats: int) -> dict:
    """Sequential requests through the real app (ASGI in-process, lifespan and batcher included)."""
    import asyncio

    import httpx

    from service.app import create_app
    from service.settings import Settings

    h, w = left.shape[:2]
    settings = Settings(model_store=store, default_model=name, intra_op_threads=threads, warmup_shapes=[f"{h}x{w}"])
    files = {"left": ("l.png", png(left), "image/png"), "right": ("r.png", png(right), "image/png")}

    async def run() -> dict:
        app = create_app(settings)
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://bench",
                                         timeout=120) as client:
                walls, parts = [], {}
                for i in range(repeats + 1):
                    t0 = time.perf_counter()
                    r = await client.post("/v1/disparity", files=files)
                    wall = time.perf_counter() - t0
                    r.raise_for_status()
                    if i == 0:
                        continue  # warm-up
                    walls.append(wall)
                    for item in r.headers["server-timing"].split(","):
                        key, _, dur = item.strip().partition(";dur=")
                        parts.setdefault(key, []).append(float(dur))
        return {"median_ms": float(np.median(walls) * 1000),
                **{f"{k}_ms": float(np.median(v)) for k, v in parts.items()}}

    return asyncio.run(run())


# The manifest config fields that say which full-resolution stages a graph has.
STAGE_KEYS = ("full_res_matching", "propagation_steps", "propagation_rounds", "search_radius")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("--store", default=str(ROOT / "model_store"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--stages", nargs="*", default=[], metavar="MODEL_DIR",
                    help="model folders of the default model's weights with a stage left out "
                         "(dbstereo export --without-propagation / --without-search), timed raw beside it")
    args = ap.parse_args()
    left, right = textured_pair(args.height, args.width)
    rows = {}
    sgbm = time_it(lambda: sgbm_disparity(left, right, 192), args.repeats)
    rows["opencv-sgbm-3way"] = {"median_ms": float(np.median(sgbm) * 1000)}
    for model_dir in sorted(p for p in Path(args.store).iterdir() if (p / "model.json").exists()):
        runner = OnnxStereo(model_dir, intra_threads=args.threads)
        t = time_it(lambda r=runner: r.predict(left, right), args.repeats)
        rows[model_dir.name] = {"median_ms": float(np.median(t) * 1000), "min_ms": float(np.min(t) * 1000)}
        del runner
        rows[model_dir.name]["service"] = through_service(Path(args.store), model_dir.name, left, right, args.threads,
                                                          args.repeats)
    stages = {}
    for model_dir in map(Path, args.stages):
        runner = OnnxStereo(model_dir, intra_threads=args.threads)
        t = time_it(lambda r=runner: r.predict(left, right), args.repeats)
        stages[model_dir.name] = {"median_ms": float(np.median(t) * 1000), "min_ms": float(np.min(t) * 1000),
                                  "config": {k: runner.manifest.config.get(k) for k in STAGE_KEYS}}
        del runner
    base = rows["opencv-sgbm-3way"]["median_ms"]
    print(f"{args.width}x{args.height}, onnxruntime CPU, {args.threads} threads, median of {args.repeats}")
    print(f"{'method':<22}{'raw ms':>9}{'x SGBM':>9}{'service ms':>12}{'infer ms':>10}{'decode':>8}{'encode':>8}")
    for name, r in rows.items():
        r["ratio_to_sgbm"] = r["median_ms"] / base
        sv = r.get("service", {})
        extra = (f"{sv['median_ms']:>12.1f}{sv['infer_ms']:>10.1f}{sv['decode_ms']:>8.1f}{sv['encode_ms']:>8.1f}"
                 if sv else "")
        print(f"{name:<22}{r['median_ms']:>9.1f}{r['ratio_to_sgbm']:>9.2f}{extra}")
    for name, r in stages.items():
        print(f"{name:<22}{r['median_ms']:>9.1f}{r['median_ms'] / base:>9.2f}  (stage ablation {r['config']})")
    path = write("latency", {"size": [args.height, args.width], "threads": args.threads, "repeats": args.repeats,
                             "sgbm_num_disparities": 192, "machine": machine(), "results": rows,
                             "stages": stages}, args.record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
