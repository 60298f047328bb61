"""Raw onnxruntime vs the whole service over HTTP (real uvicorn on loopback, async httpx
clients) at concurrency 1, 4, 8 and 16, for the default model at 640x480.
``python -m bench.service``; prints the table and the ratios, writes bench/results/service.json."""

from __future__ import annotations

import argparse
import asyncio
import time
from pathlib import Path

import httpx
import numpy as np

from dbstereo.runtime.executor import StereoRuntime
from dbstereo.runtime.views import prepare_views
from service.codecs import decode_image, encode_disparity_png
from service.cpu import available_cpus
from service.heap import limit_heap_growth

from .common import add_record_flag, machine, percentiles, png, served, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent


class RawBaseline:
    """The model run bare, through the same runtime the service uses (StereoRuntime: on CPU the
    stage-free graph and the native stage), no HTTP, no codec, one pair after the other; timed
    in rounds, before the service starts and between its load levels (it idles then), so that
    this machine's drift over the minutes of a run reaches the baseline as it reaches the
    service. The codec (two PNG decodes and the disparity's encode) timed once."""

    def __init__(self, model_dir: Path, left: np.ndarray, right: np.ndarray, threads: int, n: int) -> None:
        self.runtime = StereoRuntime(model_dir, intra_threads=threads)
        man = self.runtime.manifest
        self.views = prepare_views(left, right, man.divisor, man.value_range)
        lt, rt, (h, w) = self.views
        out = self.runtime.run(lt[None], rt[None])[0][0, :h, :w]
        self.infer: list[float] = []
        self.rounds: list[float] = []
        lb, rb = png(left), png(right)
        self.codec = []
        for _ in range(n):
            t0 = time.perf_counter()
            decode_image(lb, "left", 1 << 30, 1 << 16)
            decode_image(rb, "right", 1 << 30, 1 << 16)
            encode_disparity_png(out)
            self.codec.append(time.perf_counter() - t0)

    def time(self, n: int) -> None:
        lt, rt, _ = self.views
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            self.runtime.run(lt[None], rt[None])
            times.append(time.perf_counter() - t0)
        self.infer += times
        self.rounds.append(float(np.median(times) * 1000))

    def result(self) -> dict:
        return {"infer": percentiles(self.infer), "codec": percentiles(self.codec),
                "round_p50_ms": self.rounds, "throughput_rps": 1.0 / float(np.median(self.infer))}


async def load(port: int, files: dict, concurrency: int, requests: int, path: str = "/v1/disparity") -> dict:
    latencies: list[float] = []
    errors: dict[str, int] = {}
    counter = iter(range(requests))

    async def worker(client: httpx.AsyncClient) -> None:
        for _ in counter:
            t0 = time.perf_counter()
            try:
                r = await client.post(path, files=files)
                key = str(r.status_code)
            except httpx.HTTPError as e:
                key = type(e).__name__
            if key == "200":
                latencies.append(time.perf_counter() - t0)
            else:
                errors[key] = errors.get(key, 0) + 1

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=120, limits=limits) as client:
        t0 = time.perf_counter()
        await asyncio.gather(*(worker(client) for _ in range(concurrency)))
        wall = time.perf_counter() - t0
    return {"concurrency": concurrency, "requests": requests, "ok": len(latencies), "errors": errors,
            "wall_s": wall, "throughput_rps": len(latencies) / wall, **percentiles(latencies or [0.0])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("--store", default=str(ROOT / "model_store"))
    ap.add_argument("--model", default="dbstereo-tiny")
    ap.add_argument("--requests", type=int, default=24, help="per concurrency level (bounded)")
    ap.add_argument("--raw-repeats", type=int, default=15)
    args = ap.parse_args()
    # The raw baseline in a process with the service's own heap settings (dbstereo serve sets
    # them first thing): glibc's defaults fault the runtime's arrays in again pair after pair
    # (service/heap.py), and a baseline slowed by that would flatter the service.
    limit_heap_growth()
    threads = available_cpus()
    left, right = textured_pair()
    baseline = RawBaseline(Path(args.store) / args.model, left, right, threads, args.raw_repeats)
    per_round = max(3, args.raw_repeats // 5)
    baseline.time(per_round)
    with served({"DBSTEREO_MODEL_STORE": args.store, "DBSTEREO_DEFAULT_MODEL": args.model}, timeout_s=120) as (_, port):
        files = {"left": ("l.png", png(left), "image/png"), "right": ("r.png", png(right), "image/png")}
        asyncio.run(load(port, files, 1, 3))  # warm connections and caches
        levels = []
        for c in (1, 4, 8, 16):
            baseline.time(per_round)
            levels.append(asyncio.run(load(port, files, c, max(args.requests, 2 * c))))
        baseline.time(per_round)
    raw = baseline.result()

    raw_ms = raw["infer"]["p50_ms"]
    codec_ms = raw["codec"]["p50_ms"]
    print(f"model {args.model}, 640x480, {threads} intra-op threads; raw run p50 {raw_ms:.1f} ms, "
          f"codec (2 PNG decodes + 16-bit PNG encode) p50 {codec_ms:.1f} ms, raw throughput "
          f"{raw['throughput_rps']:.2f} pairs/s (medians of its rounds: "
          f"{', '.join(f'{m:.1f}' for m in raw['round_p50_ms'])} ms)")
    print(f"{'conc':>5}{'ok':>5}{'err':>5}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}{'pairs/s':>9}"
          f"{'p50/(raw+codec)':>17}{'thr/raw':>9}{'p99/p50':>9}")
    for lv in levels:
        lv["p50_over_raw_plus_codec"] = lv["p50_ms"] / (raw_ms + codec_ms)
        lv["throughput_over_raw"] = lv["throughput_rps"] / raw["throughput_rps"]
        lv["p99_over_p50"] = lv["p99_ms"] / lv["p50_ms"] if lv["p50_ms"] else float("nan")
        print(f"{lv['concurrency']:>5}{lv['ok']:>5}{sum(lv['errors'].values()):>5}{lv['p50_ms']:>9.1f}"
              f"{lv['p95_ms']:>9.1f}{lv['p99_ms']:>9.1f}{lv['throughput_rps']:>9.2f}"
              f"{lv['p50_over_raw_plus_codec']:>17.2f}{lv['throughput_over_raw']:>9.2f}{lv['p99_over_p50']:>9.2f}")
    c1, c4, c8, c16 = levels
    targets = {
        "c1_p50_le_1.1x_raw_plus_codec": c1["p50_over_raw_plus_codec"] <= 1.1,
        "c4_throughput_ge_0.85x_raw": c4["throughput_over_raw"] >= 0.85,
        "c8_throughput_ge_0.9x_raw": c8["throughput_over_raw"] >= 0.9,
        "c16_throughput_ge_0.9x_raw": c16["throughput_over_raw"] >= 0.9,
        "no_errors_except_503": all(set(lv["errors"]) <= {"503"} for lv in levels),
        "c16_p99_le_3x_p50": c16["p99_over_p50"] <= 3.0,
    }
    for k, v in targets.items():
        print(f"  {'PASS' if v else 'MISS'}  {k}")
    path = write("service", {"model": args.model, "size": [480, 640], "threads": threads, "machine": machine(),
                             "raw": raw, "levels": levels, "targets": targets}, args.record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
