"""Per-pair latency of each shipped model at 640x480 on 2 threads, raw (``session.run`` through
the runtime contract) and through the service (the real app in-process: PNG upload, decode,
queue, inference, 16-bit PNG encode; Server-Timing's ``infer`` beside it), next to OpenCV SGBM
3-way with 192 disparities on the same pair, in the same run. ``python -m bench.latency
[--stages DIR ...]``: with --stages, also the default model's weights exported with a
full-resolution stage left out, so each stage's cost is a difference within one run; with
--compare, other graphs of a shipped model (an earlier release's, say) timed beside it. All raw
timings run interleaved, in turns of a few runs each, so the load on this shared machine hits
all of them alike."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.views import prepare_views
from dbstereo.sgbm import sgbm_disparity
from service.heap import limit_heap_growth

from .common import add_record_flag, machine, png, server_timing, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent


def interleaved(fns: list, repeats: int, block: int = 3, settle_s: float = 0.25) -> list[list[float]]:
    """Each function timed ``repeats`` times, in turns of ``block`` runs (after one warm-up
    each). Before each turn the machine idles ``settle_s``: onnxruntime's pool threads spin for a
    while after a run, and would slow whatever runs next (SGBM included)."""
    for fn in fns:
        fn()
    out: list[list[float]] = [[] for _ in fns]
    while len(out[0]) < repeats:
        for fn, times in zip(fns, out, strict=True):
            time.sleep(settle_s)
            for _ in range(min(block, repeats - len(times))):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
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
                    for key, ms in server_timing(r.headers).items():
                        parts.setdefault(key, []).append(ms)
        return {"median_ms": float(np.median(walls) * 1000),
                **{f"{k}_ms": float(np.median(v)) for k, v in parts.items()}}

    return asyncio.run(run())


def service_policies(store: Path, name: str, left: np.ndarray, right: np.ndarray, threads: int, repeats: int,
                     ) -> dict[str, float]:
    """Median ms per request (and Server-Timing ``infer``) through two live apps with the service's default settings (warm-up
    480x640), alternating request by request: the arena policy as shipped (a size that comes
    back is adopted: arena_policy.py) against ``DBSTEREO_ARENA_ADOPT_AFTER=0`` (every run
    larger than the warm-up gives its memory back and the next one allocates it again). The
    first three requests of each are left out (the policy adopts the size at the third)."""
    import asyncio
    from contextlib import AsyncExitStack

    import httpx

    from service.app import create_app
    from service.settings import Settings

    files = {"left": ("l.png", png(left), "image/png"), "right": ("r.png", png(right), "image/png")}
    configs = {"adopting": 3, "always_giving_back": 0}

    async def run() -> dict[str, float]:
        async with AsyncExitStack() as stack:
            clients = {}
            for label, after in configs.items():
                app = create_app(Settings(model_store=store, default_model=name, intra_op_threads=threads,
                                          arena_adopt_after=after))
                await stack.enter_async_context(app.router.lifespan_context(app))
                clients[label] = await stack.enter_async_context(httpx.AsyncClient(
                    transport=httpx.ASGITransport(app=app), base_url="http://bench", timeout=300))
            walls: dict[str, list[float]] = {k: [] for k in configs}
            infer: dict[str, list[float]] = {k: [] for k in configs}
            for i in range(repeats + 3):
                for label, client in clients.items():
                    t0 = time.perf_counter()
                    r = await client.post("/v1/disparity", files=files)
                    r.raise_for_status()
                    if i >= 3:
                        walls[label].append(time.perf_counter() - t0)
                        infer[label].append(server_timing(r.headers)["infer"])
        return {**{f"{k}_ms": float(np.median(v) * 1000) for k, v in walls.items()},
                **{f"{k}_infer_ms": float(np.median(v)) for k, v in infer.items()}}

    return asyncio.run(run())


def sizes_main(args) -> None:
    """``--sizes``: every shipped model (raw, the whole pipeline) and SGBM 3-way at each camera
    size, interleaved within each size; ms per megapixel beside SGBM's; and the default model
    through the service at each size under both arena policies (``service_policies``)."""
    store = Path(args.store)
    shipped = {p.name: OnnxStereo(p, intra_threads=args.threads)
               for p in sorted(p for p in store.iterdir() if (p / "model.json").exists())}
    sizes = []
    for text in args.sizes.split(","):
        w, h = (int(v) for v in text.lower().split("x"))
        sizes.append((h, w))
    rows = []
    print(f"onnxruntime CPU, {args.threads} threads, median of {args.repeats}; ms per pair and ms per megapixel")
    for h, w in sizes:
        left, right = textured_pair(h, w)
        fns = [lambda a=left, b=right: sgbm_disparity(a, b, 192)]
        fns += [(lambda r=r, a=left, b=right: r.predict(a, b)) for r in shipped.values()]
        times = interleaved(fns, args.repeats)
        mp = h * w / 1e6
        row = {"size": [h, w], "megapixels": mp, "opencv-sgbm-3way": {"median_ms": float(np.median(times[0]) * 1000)}}
        for name, t in zip(shipped, times[1:], strict=True):
            ms = float(np.median(t) * 1000)
            row[name] = {"median_ms": ms, "ratio_to_sgbm": ms / row["opencv-sgbm-3way"]["median_ms"]}
        row["service"] = {"model": args.service_model,
                          **service_policies(store, args.service_model, left, right, args.threads, args.repeats)}
        rows.append(row)
        sv = row["service"]
        cells = "  ".join(f"{name} {r['median_ms']:.1f} ms ({r['median_ms'] / mp:.0f}/MP, {r['ratio_to_sgbm']:.2f}x)"
                          for name, r in row.items() if name.startswith("dbstereo"))
        print(f"{w}x{h}: SGBM {row['opencv-sgbm-3way']['median_ms']:.1f} ms "
              f"({row['opencv-sgbm-3way']['median_ms'] / mp:.0f}/MP)  {cells}  service {args.service_model}: "
              f"adopting {sv['adopting_ms']:.1f} ms, always giving back {sv['always_giving_back_ms']:.1f} ms")
    command = f"python -m bench.latency --sizes {args.sizes} --repeats {args.repeats}"
    path = write("latency_sizes", {"threads": args.threads, "repeats": args.repeats, "sgbm_num_disparities": 192,
                                   "machine": machine(), "command": command, "results": rows}, args.record)
    print(f"wrote {path}")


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
    ap.add_argument("--compare", nargs="*", default=[], metavar="MODEL_DIR",
                    help="other graphs of a shipped model (its manifest name), timed raw beside the shipped one, "
                         "e.g. an earlier release's model.onnx + model.json taken out of git")
    ap.add_argument("--sizes", help="WxH,WxH,...: camera sizes instead of the one-size table (ms per megapixel "
                                    "beside SGBM, and the service's arena policies; bench/results/latency_sizes.json)")
    ap.add_argument("--service-model", default="dbstereo-tiny", help="the model timed through the service (--sizes)")
    args = ap.parse_args()
    limit_heap_growth()  # the service's heap settings (dbstereo serve sets them first): service/heap.py
    if args.sizes:
        sizes_main(args)
        return
    left, right = textured_pair(args.height, args.width)
    # Every raw timing in one interleaved loop (SGBM, the shipped models, the stage ablations and
    # the compared graphs, in turns of a few runs each): this shared machine's speed drifts by
    # tens of percent within minutes, and timing one after the other would put that drift into
    # the ratios.
    store = Path(args.store)
    shipped = {p.name: OnnxStereo(p, intra_threads=args.threads)
               for p in sorted(p for p in store.iterdir() if (p / "model.json").exists())}
    staged = {Path(d).name: OnnxStereo(d, intra_threads=args.threads) for d in args.stages}
    others = [(Path(d), OnnxStereo(d, intra_threads=args.threads)) for d in args.compare]
    for _, other in others:
        if other.manifest.name not in shipped:
            raise SystemExit(f"--compare: no shipped model named {other.manifest.name!r} in {store}")
    # Where a shipped model runs its blocks natively: one pass with every block as its graph (as on
    # a host without numba), the network block alone natively and as its graph (what GPU providers
    # run), one pass natively (no wide-range pass) and the native stage alone, in the same loop, so
    # each block's cost each way and the wide-range pass's cost come from one run.
    native = {name: (OnnxStereo(store / name, intra_threads=args.threads, native=False, wide_range=False),
                     OnnxStereo(store / name, intra_threads=args.threads, wide_range=False))
              for name, r in shipped.items() if r.implementation == "native"}
    predict = lambda r: (lambda: r.predict(left, right))  # noqa: E731

    def views(one):
        lt, rt, _ = prepare_views(left, right, one.manifest.divisor, one.manifest.value_range)
        return lt[None], rt[None]

    def network_inputs(one):
        # The network block's views and phases as a balanced run gives them: smoothed, at the
        # folder's phases.
        lt, rt = one.network_views(*views(one))
        return lt, rt, one.phases_for(one.profile(None))

    def network(one):
        lt, rt, phases = network_inputs(one)
        return lambda: one.network(lt, rt, phases=phases)

    def stage_alone(one):
        # The stage by itself, on the network's answer for this pair: its cost measured directly,
        # beside the difference of two medians (one pass - network alone), which carries both
        # timings' noise.
        lt, rt = views(one)
        nl, nr, phases = network_inputs(one)
        disp = one.network(nl, nr, phases=phases)[0]
        return lambda: one.refine(disp, lt, rt)

    fns = [lambda: sgbm_disparity(left, right, 192)] + [predict(r) for r in shipped.values()] + \
        [predict(r) for r in staged.values()] + [predict(r) for _, r in others] + \
        [f for full, one in native.values()
         for f in (predict(full), network(one), network(full), predict(one), stage_alone(one), stage_alone(full))]
    times = iter(interleaved(fns, args.repeats))
    stat = lambda t: {"median_ms": float(np.median(t) * 1000), "min_ms": float(np.min(t) * 1000)}  # noqa: E731
    rows = {"opencv-sgbm-3way": {"median_ms": float(np.median(next(times)) * 1000)}}
    rows.update({name: stat(next(times)) for name in shipped})
    stages = {name: {**stat(next(times)), "config": {k: r.manifest.config.get(k) for k in STAGE_KEYS}}
              for name, r in staged.items()}
    compare = {}
    for model_dir, other in others:
        mine = rows[other.manifest.name]["median_ms"]
        theirs = float(np.median(next(times)) * 1000)
        compare[f"{other.manifest.name} {other.manifest.version}"] = {
            "dir": str(model_dir), "shipped_version": shipped[other.manifest.name].manifest.version,
            "median_ms": theirs, "shipped_median_ms": mine, "shipped_over_other": mine / theirs}
    runtime = {}
    for name in native:
        graph_ms, bare_ms, graph_net_ms, one_ms, alone_ms, graph_alone_ms = (float(np.median(next(times)) * 1000)
                                                                            for _ in range(6))
        shipped_ms = rows[name]["median_ms"]
        runtime[name] = {"native_ms": one_ms, "graph_ms": graph_ms, "bare_network_ms": bare_ms,
                         "graph_network_ms": graph_net_ms, "graph_stage_alone_ms": graph_alone_ms,
                         "native_stage_ms": one_ms - bare_ms, "graph_stage_ms": graph_ms - graph_net_ms,
                         "native_stage_over_bare": (one_ms - bare_ms) / bare_ms,
                         "stage_alone_ms": alone_ms, "stage_alone_over_bare": alone_ms / bare_ms,
                         "shipped_ms": shipped_ms, "wide_range_ms": shipped_ms - one_ms}
    del shipped, staged, others, native
    for name in rows:
        if name != "opencv-sgbm-3way":
            rows[name]["service"] = through_service(store, name, left, right, args.threads, args.repeats)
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
    for name, r in runtime.items():
        print(f"{name}: network natively {r['bare_network_ms']:.1f} ms (as one graph {r['graph_network_ms']:.1f}); "
              f"stage native {r['native_stage_ms']:.1f} ms "
              f"({r['native_stage_over_bare']:.2f}x the network; timed alone {r['stage_alone_ms']:.1f} ms, "
              f"{r['stage_alone_over_bare']:.2f}x), as a graph {r['graph_stage_alone_ms']:.1f} ms alone; "
              f"one pass {r['native_ms']:.1f} ms, the wide-range pass {r['wide_range_ms']:.1f} ms more")
    for name, r in compare.items():
        print(f"{name}: {r['median_ms']:.1f} ms against the shipped {r['shipped_version']}'s "
              f"{r['shipped_median_ms']:.1f} (ratio {r['shipped_over_other']:.3f})")
    path = write("latency", {"size": [args.height, args.width], "threads": args.threads, "repeats": args.repeats,
                             "sgbm_num_disparities": 192, "machine": machine(), "results": rows,
                             "stages": stages, "compare": compare, "runtime": runtime}, args.record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
