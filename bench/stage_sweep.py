"""Stage settings measured on the stage's own inputs: the network runs once per frame, the
native guided stage once per setting. Each frame of the stability sequences (Aloe with the
noise alone and with jitter and noise, the rig's pairs and 10 synthetic test pairs with jitter
and noise: dbstereo/stability.py's frames) and Aloe clean go through the folder's runtime once,
keeping what its ``stage`` block receives; every setting then refines those same inputs. Prints
textured flicker per set, Aloe's bad-2 (clean), and the synthetic pairs' EPE and bad-2 on
their first frame, one row per setting, the folder's own first. A screen before ``bench.mix``
(which runs each setting through the whole pipeline, and is the measurement that ships), at a
fraction of its time.

    python -m bench.stage_sweep --model model_store/dbstereo-tiny \\
        --try guided_census_weight=0.3 --try guided_census_weight=0.5,guided_median_passes=2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from dbstereo import stability
from dbstereo.metrics import stereo_metrics
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.guided_settings import CASTS, CONFIG_KEYS, StageSettings
from dbstereo.runtime.guided_stage import GuidedStage
from dbstereo.sgbm import sgbm_disparity

# (label, spec, noise sigma, jittered): the sets the rows report.
SETS = (("Aloe noise", "middlebury:../shared/realval/middlebury", stability.SIGMA, False),
        ("Aloe jitter+noise", "middlebury:../shared/realval/middlebury", stability.SIGMA, True),
        ("rig", "rig:../shared/realval/rig", stability.SIGMA, True),
        ("synthetic", "synthetic", stability.SIGMA, True))


def capture(runtime: OnnxStereo, spec: str, sigma: float, jittered: bool) -> list[dict]:
    """Per frame: the stage block's inputs (disparity, views), the pair, the shift, SGBM's answer,
    the size, and the pair's ground truth (or None)."""
    got: list[tuple] = []
    refine = runtime.refine

    def keep(disp, left, right, run_options=None, split=True, block="stage"):
        if block == "stage":
            got.append((disp[0].copy(), left[0].copy(), right[0].copy()))
        return refine(disp, left, right, run_options, split, block)

    runtime.refine = keep
    jitter = stability.JITTER if jittered else ((0, 0),) * len(stability.JITTER)
    saved, stability.JITTER = stability.JITTER, jitter
    frames = []
    try:
        for n, (_, left, right, gt, valid) in enumerate(stability._pairs(spec, 10, 384, 768, 192, "test")):
            nd = stability._sgbm_range(gt, 192)
            for t in range(len(jitter)):
                fl, fr = stability.frame(left, right, t, sigma, n)
                got.clear()
                h, w = runtime.predict_all(fl, fr)[0].shape
                sg = sgbm_disparity(cv2.cvtColor(fl, cv2.COLOR_RGB2GRAY), cv2.cvtColor(fr, cv2.COLOR_RGB2GRAY), nd)
                frames.append({"pair": n, "shift": jitter[t], "stage": got[0], "sgbm": sg, "size": (h, w),
                               "gt": gt if t == 0 else None, "valid": valid if t == 0 else None})
    finally:
        stability.JITTER = saved
        runtime.refine = refine
    return frames


def measure(frames: list[dict], stage: GuidedStage) -> tuple[float, list[dict]]:
    """(textured flicker %, metrics.stereo_metrics of each pair's first frame where it has ground
    truth) of ``stage`` on the captured frames."""
    moved = total = 0
    prev = None
    metrics = []
    for f in frames:
        h, w = f["size"]
        d = stage(*f["stage"])[:h, :w]
        if f["gt"] is not None:
            metrics.append(stereo_metrics(d, f["gt"], 192, f["valid"]))
        md, inside = stability.unshift(d, f["shift"])
        sg, _ = stability.unshift(f["sgbm"], f["shift"])
        if prev is not None and prev[0] == f["pair"]:
            _, pmd, psg, pin = prev
            m = inside & pin & np.isfinite(sg) & np.isfinite(psg)
            a, b = stability.moved_share(pmd, md, m)
            moved, total = moved + a, total + b
        prev = (f["pair"], md, sg, inside)
    return moved / max(total, 1) * 100, metrics


def settings_of(model: Path, changes: dict[str, str]) -> StageSettings:
    """The folder's stage block settings with config keys changed (bench.stage_copy's keys)."""
    card = json.loads((model / "model.json").read_text())
    params = dict(card["pipeline"]["stage"]["native"][0]["params"])
    for key, value in changes.items():
        if key not in CONFIG_KEYS:
            raise SystemExit(f"--try {key}: one of {', '.join(CONFIG_KEYS)}")
        params[CONFIG_KEYS[key]] = CASTS[CONFIG_KEYS[key]](value)
    return StageSettings.from_params(params)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=Path("model_store/dbstereo-tiny"))
    ap.add_argument("--try", dest="tries", action="append", default=[], metavar="KEY=VALUE[,KEY=VALUE]",
                    help="one setting to measure (several keys comma-separated); repeat for more")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    runtime = OnnxStereo(args.model, intra_threads=args.threads)
    tries = [{}] + [dict(item.split("=", 1) for item in t.split(",")) for t in args.tries]
    stages = [(", ".join(f"{k}={v}" for k, v in t.items()) or "the folder's", GuidedStage(settings_of(args.model, t)))
              for t in tries]
    captured = {label: capture(runtime, spec, sigma, jit) for label, spec, sigma, jit in SETS}
    clean = capture(runtime, SETS[0][1], 0.0, False)[:1]
    print(f"{'setting':<48}" + "".join(f"{label + ' %':>20}" for label, *_ in SETS)
          + f"{'Aloe bad-2 %':>14}{'syn EPE px':>12}{'syn bad-2 %':>13}")
    for label, stage in stages:
        row = [measure(captured[name], stage) for name, *_ in SETS]
        aloe = measure(clean, stage)[1][0]["bad2"]
        syn = row[-1][1]
        print(f"{label:<48}" + "".join(f"{flicker:>20.2f}" for flicker, _ in row) + f"{aloe:>14.3f}"
              f"{np.mean([m['epe'] for m in syn]):>12.3f}{np.mean([m['bad2'] for m in syn]):>13.3f}", flush=True)


if __name__ == "__main__":
    main()
