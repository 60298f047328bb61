"""``python -m bench.soak``: the real service under steady mixed load for a long time (30 min by
default) at concurrency 4: pairs of several sizes, every response format, disparity, depth and
point clouds. Passes when nothing but 503 comes back and the server's RSS after warm-up grows by
at most 10 %. Writes runs/bench/soak.json (``--record``: bench/results/soak.json)."""

from __future__ import annotations

import argparse
import asyncio
import time
from pathlib import Path

import httpx

from .common import add_record_flag, machine, percentiles, png, served, textured_pair, write

SIZES = ((240, 320), (480, 640), (360, 480), (544, 960))
REQUESTS = (("/v1/disparity", {"format": "png16"}), ("/v1/disparity", {"format": "npy"}),
            ("/v1/disparity", {"format": "npz", "min_confidence": "0.3"}), ("/v1/disparity", {"format": "color"}),
            ("/v1/depth", {"fx": "500", "baseline": "0.12", "format": "png16"}),
            ("/v1/pointcloud", {"fx": "500", "cx": "160", "cy": "120", "baseline": "0.12", "stride": "4"}))


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


async def soak(port: int, pid: int, seconds: float, concurrency: int, warmup_s: float) -> dict:
    pairs = {hw: textured_pair(*hw, seed=i) for i, hw in enumerate(SIZES)}
    bodies = {hw: {"left": ("l.png", png(a), "image/png"), "right": ("r.png", png(b), "image/png")}
              for hw, (a, b) in pairs.items()}
    codes: dict[str, int] = {}
    latencies: list[float] = []
    samples: list[tuple[float, float]] = []
    t0 = time.monotonic()
    counter = iter(range(10**9))

    async def worker(client: httpx.AsyncClient) -> None:
        for i in counter:
            if time.monotonic() - t0 > seconds:
                return
            hw = SIZES[i % len(SIZES)]
            path, fields = REQUESTS[(i // len(SIZES)) % len(REQUESTS)]
            t = time.perf_counter()
            try:
                r = await client.post(path, files=bodies[hw], data=fields)
                key = str(r.status_code)
            except httpx.HTTPError as e:
                key = type(e).__name__
            codes[key] = codes.get(key, 0) + 1
            if key == "200":
                latencies.append(time.perf_counter() - t)

    async def sampler() -> None:
        while time.monotonic() - t0 <= seconds:
            samples.append((time.monotonic() - t0, rss_mb(pid)))
            await asyncio.sleep(5)

    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=120,
                                 limits=httpx.Limits(max_connections=concurrency)) as client:
        await asyncio.gather(sampler(), *(worker(client) for _ in range(concurrency)))
    after = [m for t, m in samples if t >= warmup_s]
    base = after[0] if after else float("nan")
    return {"seconds": seconds, "concurrency": concurrency, "codes": codes, "latency": percentiles(latencies or [0.0]),
            "rss_mb_after_warmup": base, "rss_mb_last": after[-1] if after else float("nan"),
            "rss_mb_max": max(after) if after else float("nan"),
            "rss_growth": (after[-1] / base - 1) if after else float("nan"), "rss_samples": samples}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_record_flag(ap)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--warmup-minutes", type=float, default=3.0)
    args = ap.parse_args()
    with served(timeout_s=180) as (server, port):
        r = asyncio.run(soak(port, server.pid, args.minutes * 60, args.concurrency, args.warmup_minutes * 60))
    bad = {k: v for k, v in r["codes"].items() if k not in ("200", "503")}
    r["targets"] = {"no_errors_except_503": not bad, "rss_growth_le_10_percent": r["rss_growth"] <= 0.10}
    print(f"{args.minutes:g} min at c={args.concurrency}: {r['codes']}; p50 {r['latency']['p50_ms']:.0f} ms, "
          f"p99 {r['latency']['p99_ms']:.0f} ms; RSS after warm-up {r['rss_mb_after_warmup']:.0f} MB, last "
          f"{r['rss_mb_last']:.0f} MB ({r['rss_growth']:+.1%}), max {r['rss_mb_max']:.0f} MB")
    for k, v in r["targets"].items():
        print(f"  {'PASS' if v else 'MISS'}  {k}")
    r["machine"] = machine()
    r["sizes"] = [list(s) for s in SIZES]
    r["requests"] = [[p, f] for p, f in REQUESTS]
    print(f"wrote {write('soak', r, args.record)}")


if __name__ == "__main__":
    main()
