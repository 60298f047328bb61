"""What GPU providers run against what the CPU runs, both on the CPU provider: per real pair, the
share of pixels whose disparities differ by more than 0.5 px (tests/test_pipeline.py holds it at
0.5 %). ``python -m bench.parity [--model DIR ...]``: the rectified rig's pairs and Aloe."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from dbstereo.rig_corners import rectified_pairs
from dbstereo.runtime.executor import OnnxStereo, plan

ROOT = Path(__file__).resolve().parent.parent
REALVAL = ROOT.parent / "shared" / "realval"


def real_pairs() -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left, right) RGB: the rig's 13 rectified pairs, then Aloe."""
    names, rectified, *_ = rectified_pairs(REALVAL / "rig")
    out = [(f"rig {name}", cv2.cvtColor(rl, cv2.COLOR_GRAY2RGB), cv2.cvtColor(rr, cv2.COLOR_GRAY2RGB))
           for (name, _, _), (rl, rr) in zip(names, rectified, strict=True)]
    aloe = REALVAL / "middlebury" / "aloe-half"
    views = [cv2.cvtColor(cv2.imread(str(aloe / f)), cv2.COLOR_BGR2RGB) for f in ("im0.png", "im1.png")]
    return out + [("aloe-half", *views)]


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
