"""Where flicker comes from: the stability measurement (dbstereo/stability.py) on one set with
the jitter alone (sigma 0), the noise alone (no shift), both, and both without the
full-resolution stage. ``python -m bench.stability_split [--model DIR] [--data SPEC]``."""

from __future__ import annotations

import argparse

from dbstereo import stability
from dbstereo.runtime.executor import OnnxStereo


def flicker(predict, spec: str, sigma: float, jitter: tuple) -> tuple[float, float, float]:
    saved = stability.JITTER
    stability.JITTER = jitter
    try:
        s = stability.evaluate_stability(predict, spec, sigma=sigma)["summary"]
    finally:
        stability.JITTER = saved
    return s["model"]["flicker_all_percent"], s["model"]["flicker_textured_percent"], s["sgbm"]["flicker_textured_percent"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="model_store/dbstereo-tiny")
    ap.add_argument("--data", default="middlebury:../shared/realval/middlebury")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    shipped = OnnxStereo(args.model, intra_threads=args.threads)
    bare = OnnxStereo(args.model, intra_threads=args.threads)
    bare.blocks = {k: v for k, v in bare.blocks.items() if k == "network"}  # no stage: refine() is the identity
    still = ((0, 0),) * len(stability.JITTER)
    for label, predict, sigma, jitter in (("jitter and noise", shipped, stability.SIGMA, stability.JITTER),
                                          ("jitter alone", shipped, 0.0, stability.JITTER),
                                          ("noise alone", shipped, stability.SIGMA, still),
                                          ("jitter and noise, no stage", bare, stability.SIGMA, stability.JITTER)):
        all_, textured, sgbm = flicker(predict.predict_all, args.data, sigma, jitter)
        print(f"{label:28s} flicker all {all_:6.2f} %  textured {textured:6.2f} %  (SGBM textured {sgbm:.2f} %)")


if __name__ == "__main__":
    main()
