"""Each quality profile's time at camera sizes, beside OpenCV SGBM 3-way with 192 disparities
(what a user without ground truth sets) in the same run: raw (the runtime, interleaved in turns
of a few runs with SGBM) and through the service (the real app in-process, default settings,
Server-Timing's ``infer``, the profiles alternating request by request).

``python -m bench.profiles [--sizes 640x480,1280x720] [--record] [--card]``: ``--card`` writes
each profile's ``latency`` into the shipped models' manifests (runtime/profiles.py), where the
model card lists it beside the profile's accuracy (``dbstereo evaluate --quality Q --card``).
"""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

import numpy as np

from dbstereo.manifest import Manifest
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.sgbm import sgbm_disparity
from service.heap import limit_heap_growth

from .common import add_record_flag, machine, png, server_timing, textured_pair, write
from .latency import interleaved

ROOT = Path(__file__).resolve().parent.parent


def through_service(store: Path, name: str, qualities: list[str], left: np.ndarray, right: np.ndarray,
                    threads: int, repeats: int) -> dict[str, float]:
    """Median Server-Timing ``infer`` ms per quality: one live app, default settings (warm-up
    480x640, arena policy as shipped), the qualities in turn, two warm-up rounds left out."""
    import httpx

    from service.app import create_app
    from service.settings import Settings

    files = {"left": ("l.png", png(left), "image/png"), "right": ("r.png", png(right), "image/png")}

    async def run() -> dict[str, float]:
        app = create_app(Settings(model_store=store, default_model=name, intra_op_threads=threads))
        infer: dict[str, list[float]] = {q: [] for q in qualities}
        async with app.router.lifespan_context(app), httpx.AsyncClient(
                transport=httpx.ASGITransport(app=app), base_url="http://bench", timeout=300) as client:
            for i in range(repeats + 2):
                for q in qualities:
                    r = await client.post("/v1/disparity", files=files, data={"quality": q, "model": name})
                    r.raise_for_status()
                    if i >= 2:
                        infer[q].append(server_timing(r.headers)["infer"])
        return {q: float(np.median(v)) for q, v in infer.items()}

    return asyncio.run(run())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_record_flag(ap)
    ap.add_argument("--store", default=str(ROOT / "model_store"))
    ap.add_argument("--sizes", default="640x480,1280x720", help="WxH,WxH,...")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--card", action="store_true", help="write each profile's latency into the models' manifests")
    args = ap.parse_args()
    limit_heap_growth()
    store = Path(args.store)
    folders = sorted(p for p in store.iterdir() if (p / "model.json").exists())
    runtimes = {p.name: OnnxStereo(p, intra_threads=args.threads) for p in folders}
    rows = []
    print(f"onnxruntime CPU, {args.threads} threads, median of {args.repeats}; x SGBM-192 in the same run")
    for text in args.sizes.split(","):
        w, h = (int(v) for v in text.lower().split("x"))
        left, right = textured_pair(h, w)
        runs = [(name, q) for name, r in runtimes.items() for q in r.profiles]
        fns = [lambda a=left, b=right: sgbm_disparity(a, b, 192)]
        fns += [(lambda r=runtimes[name], q=q, a=left, b=right: r.predict(a, b, quality=q)) for name, q in runs]
        times = interleaved(fns, args.repeats)
        sgbm_ms = float(np.median(times[0]) * 1000)
        row: dict = {"size": [h, w], "sgbm_192_ms": sgbm_ms, "models": {}}
        for (name, q), t in zip(runs, times[1:], strict=True):
            ms = float(np.median(t) * 1000)
            row["models"].setdefault(name, {})[q] = {"raw_ms": ms, "raw_over_sgbm_192": ms / sgbm_ms}
        for name, r in runtimes.items():
            service = through_service(store, name, list(r.profiles), left, right, args.threads, args.repeats)
            for q, ms in service.items():
                row["models"][name][q].update({"service_infer_ms": ms, "service_infer_over_sgbm_192": ms / sgbm_ms})
        rows.append(row)
        print(f"{w}x{h}: SGBM-192 {sgbm_ms:.1f} ms")
        for name, by_q in row["models"].items():
            cells = "  ".join(f"{q} {v['raw_ms']:.0f} ms ({v['raw_over_sgbm_192']:.2f}x), service infer "
                              f"{v['service_infer_ms']:.0f} ms ({v['service_infer_over_sgbm_192']:.2f}x)"
                              for q, v in by_q.items())
            print(f"  {name}: {cells}")
    command = f"python -m bench.profiles --sizes {args.sizes}"
    result = {"threads": args.threads, "repeats": args.repeats, "machine": machine(), "command": command,
              "results": rows}
    path = write("profiles", result, args.record)
    print(f"wrote {path}")
    if args.card:
        for folder in folders:
            manifest = Manifest.read(folder / "model.json")
            if manifest.profiles is None:
                manifest.profiles = manifest.resolved_profiles()
            for q, profile in manifest.profiles.items():
                profile.latency = {"command": command, "threads": args.threads, "machine": machine()["cpu"],
                                   "sizes": {f"{row['size'][1]}x{row['size'][0]}": {
                                       "sgbm_192_ms": row["sgbm_192_ms"], **row["models"][folder.name][q]}
                                       for row in rows}}
            manifest.write(folder / "model.json")
            print(f"card: {folder / 'model.json'}")


if __name__ == "__main__":
    main()
