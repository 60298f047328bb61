"""Where flicker comes from: the stability measurement (dbstereo/stability.py) on one set with
the jitter alone (sigma 0), the noise alone (no shift) and both, with and without the
full-resolution stage (what the stage adds to the network's own flicker, or takes from it).
With ``--grid``, where on its grids the answer moves instead: the jitter alone with the list's
shifts scaled by 1, 2 and 4 (a multiple of 4 px keeps the phase of the network's 1/4 grid), and
the network's answer alone (no stage, at the folder's phases) under one shift of 1 to 32 px,
compared in the first pair's interior. ``python -m bench.stability_split [--model DIR]
[--data SPEC] [--grid]``."""

from __future__ import annotations

import argparse

import numpy as np

from dbstereo import stability
from dbstereo.data.camera import shifted
from dbstereo.runtime.executor import OnnxStereo


def flicker(predict, spec: str, sigma: float, jitter: tuple) -> tuple[float, float, float]:
    saved = stability.JITTER
    stability.JITTER = jitter
    try:
        s = stability.evaluate_stability(predict, spec, sigma=sigma)["summary"]
    finally:
        stability.JITTER = saved
    return s["model"]["flicker_all_percent"], s["model"]["flicker_textured_percent"], s["sgbm"]["flicker_textured_percent"]


# The single shifts (dy, dx) of the network's interior check, and the border left out of it (px):
# wider than the largest shift, so that no pixel compared comes from a replicated border.
GRID_SHIFTS = ((0, 1), (0, 2), (2, 2), (0, 4), (4, 0), (0, 8), (8, 8), (0, 16), (16, 16), (0, 32), (32, 0))
INTERIOR = 128


def moved_answer(predict, left: np.ndarray, right: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """The answer on both views moved by (dy, dx), moved back onto the unmoved views' pixels."""
    views = shifted({"left": left, "right": right}, dy, dx)
    disp = predict(views["left"], views["right"])[0].astype(np.float32)
    return shifted({"d": disp}, -dy, -dx)["d"]


def grid(shipped: OnnxStereo, bare: OnnxStereo, spec: str) -> None:
    for k in (1, 2, 4):
        jitter = tuple((dx * k, dy * k) for dx, dy in stability.JITTER)
        all_, textured, sgbm = flicker(shipped.predict_all, spec, 0.0, jitter)
        print(f"jitter alone, shifts x{k}: flicker all {all_:6.2f} %  textured {textured:6.2f} %  (SGBM textured {sgbm:.2f} %)")
    _, left, right, _, _ = next(iter(stability._pairs(spec, 10, 384, 768, 192, "test")))
    base = moved_answer(bare.predict_all, left, right, 0, 0)
    inner = (slice(INTERIOR, -INTERIOR), slice(INTERIOR, -INTERIOR))
    for dy, dx in GRID_SHIFTS:
        diff = np.abs(moved_answer(bare.predict_all, left, right, dy, dx) - base)[inner]
        print(f"network alone, shift ({dy:2d},{dx:2d}): pixels moved by > 1 px {np.mean(diff > 1) * 100:6.2f} %, "
              f"> 0.1 px {np.mean(diff > 0.1) * 100:6.2f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="model_store/dbstereo-tiny")
    ap.add_argument("--data", default="middlebury:../shared/realval/middlebury")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--grid", action="store_true", help="where on its grids the answer moves (see above)")
    args = ap.parse_args()
    shipped = OnnxStereo(args.model, intra_threads=args.threads)
    bare = OnnxStereo(args.model, intra_threads=args.threads)
    bare.blocks = {k: v for k, v in bare.blocks.items() if k == "network"}  # no stage: refine() is the identity
    if args.grid:
        grid(shipped, bare, args.data)
        return
    still = ((0, 0),) * len(stability.JITTER)
    for label, predict, sigma, jitter in (("jitter and noise", shipped, stability.SIGMA, stability.JITTER),
                                          ("jitter alone", shipped, 0.0, stability.JITTER),
                                          ("noise alone", shipped, stability.SIGMA, still),
                                          ("jitter and noise, no stage", bare, stability.SIGMA, stability.JITTER),
                                          ("jitter alone, no stage", bare, 0.0, stability.JITTER),
                                          ("noise alone, no stage", bare, stability.SIGMA, still)):
        all_, textured, sgbm = flicker(predict.predict_all, args.data, sigma, jitter)
        print(f"{label:28s} flicker all {all_:6.2f} %  textured {textured:6.2f} %  (SGBM textured {sgbm:.2f} %)")


if __name__ == "__main__":
    main()
