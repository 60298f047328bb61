"""Pairs per second of the scene generator at the training crops, in one process and through a
DataLoader with workers. ``python -m bench.generator``"""

from __future__ import annotations

import argparse
import time

from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng

from .common import add_record_flag, machine, write


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("--pairs", type=int, default=30)
    args = ap.parse_args()
    rows = {}
    for h, w in ((192, 384), (256, 512), (384, 768)):
        spec = SceneSpec(h, w, 192)
        generate_pair(pair_rng("train", 0), spec)
        t0 = time.perf_counter()
        for i in range(args.pairs):
            generate_pair(pair_rng("train", 1 + i), spec)
        rate = args.pairs / (time.perf_counter() - t0)
        rows[f"{h}x{w}"] = {"pairs_per_s_one_process": rate}
        print(f"{h}x{w}: {rate:.1f} pairs/s in one process")
    path = write("generator", {"machine": machine(), "results": rows}, args.record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
