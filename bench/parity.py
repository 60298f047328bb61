"""What GPU providers run against what the CPU runs, both on the CPU provider: per real pair, the
share of pixels whose disparities differ by more than 0.5 px (tests/test_pipeline.py holds it at
0.5 %). ``python -m bench.parity [--model DIR ...]``: the rectified rig's pairs and Aloe."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dbstereo.realval import real_pairs
from dbstereo.runtime.executor import OnnxStereo, plan

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", action="append", help="model folder (default: every shipped one)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    folders = [Path(m) for m in args.model] if args.model else sorted(
        p for p in (ROOT / "model_store").iterdir() if (p / "model.json").exists())
    pairs = real_pairs()
    for folder in folders:
        cpu = OnnxStereo(folder, intra_threads=args.threads)
        gpu = OnnxStereo(folder, intra_threads=args.threads,
                         implementations=plan(cpu.pipeline, ["CUDAExecutionProvider"]))
        shares = {}
        for name, left, right in pairs:
            shares[name] = float((np.abs(cpu.predict(left, right) - gpu.predict(left, right)) > 0.5).mean() * 100)
        worst = max(shares, key=shares.__getitem__)
        print(f"{folder.name} {cpu.manifest.version}: CPU {cpu.implementations} against GPU {gpu.implementations}")
        print("  " + ", ".join(f"{n}: {v:.3f} %" for n, v in shares.items()))
        print(f"  worst {worst}: {shares[worst]:.3f} % of pixels differ by more than 0.5 px")


if __name__ == "__main__":
    main()
