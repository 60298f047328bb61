"""Which design the ``fast`` profile ships (dbstereo/runtime/profiles.py): candidate profiles of
the default model timed at 640x480 beside SGBM 3-way with 192 disparities in one interleaved run,
and their accuracy on Aloe (bad-2, SGBM-192's beside it, holes filled) and the rig's corners.
``python -m bench.fast_design [--model model_store/dbstereo-tiny] [--record]``.

Candidates: the network on the pair downsampled 2x, then the stage (two rounds, or the one-round
``half_stage``) at the network's resolution or at full resolution on the upsampled answer, or no
stage; and ``balanced`` for scale.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from dbstereo.data.datasets import parse_spec
from dbstereo.metrics import stereo_metrics
from dbstereo.realval import REALVAL, rig_folder
from dbstereo.rig_corners import MAX_TRUTH, corner_truth, rectified_pairs, sample
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.profiles import Profile
from dbstereo.sgbm import fill_holes, sgbm_disparity

from .common import add_record_flag, machine, textured_pair, write
from .latency import interleaved

ROOT = Path(__file__).resolve().parent.parent

CANDIDATES = {
    "half, stage at half": Profile(description="", network_resolution="half", wide_range="off",
                                   stage="stage", stage_resolution="network"),
    "half, one-round stage at half": Profile(description="", network_resolution="half", wide_range="off",
                                             stage="half_stage", stage_resolution="network"),
    "half, stage at full": Profile(description="", network_resolution="half", wide_range="off",
                                   stage="stage", stage_resolution="full"),
    "half, one-round stage at full": Profile(description="", network_resolution="half", wide_range="off",
                                             stage="half_stage", stage_resolution="full"),
    "half, no stage": Profile(description="", network_resolution="half", wide_range="off", stage=None),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_record_flag(ap)
    ap.add_argument("--model", default=str(ROOT / "model_store" / "dbstereo-tiny"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    runtime = OnnxStereo(args.model, intra_threads=args.threads)
    runtime.profiles.update(CANDIDATES)
    names = ["balanced", *CANDIDATES]
    left, right = textured_pair(480, 640)
    fns = [lambda: sgbm_disparity(left, right, 192)] + [
        (lambda q=q: runtime.predict(left, right, quality=q)) for q in names]
    times = interleaved(fns, args.repeats)
    sgbm_ms = float(np.median(times[0]) * 1000)
    rows = {q: {"ms": float(np.median(t) * 1000)} for q, t in zip(names, times[1:], strict=True)}

    aloe = parse_spec(f"middlebury:{REALVAL / 'middlebury'}", split="test", count=1, height=0, width=0,
                      max_disparity=192)[0][0] if (REALVAL / "middlebury").exists() else None
    rig = []
    folder = rig_folder()
    if folder is not None:
        named, rectified, *_ = rectified_pairs(folder)
        for (_, _, _), (rl, rr) in zip(named, rectified, strict=True):
            truth = corner_truth(rl, rr, (9, 6))
            if truth is not None:
                pts, disp = truth
                keep = (disp > 0) & (disp <= MAX_TRUTH)
                rig.append((cv2.cvtColor(rl, cv2.COLOR_GRAY2RGB), cv2.cvtColor(rr, cv2.COLOR_GRAY2RGB), pts[keep],
                            disp[keep]))
    result: dict = {"model": runtime.manifest.name, "version": runtime.manifest.version, "threads": args.threads,
                    "machine": machine(), "command": "python -m bench.fast_design", "sgbm_192_ms": sgbm_ms}
    if aloe is not None:
        result["aloe_sgbm_192_bad2"] = stereo_metrics(fill_holes(sgbm_disparity(aloe["left"], aloe["right"], 192)),
                                                      aloe["disparity"], 192, aloe["valid"])["bad2"]
    print(f"640x480, {args.threads} threads: SGBM-192 {sgbm_ms:.1f} ms"
          + (f"; Aloe SGBM-192 bad-2 {result['aloe_sgbm_192_bad2']:.2f} %" if aloe is not None else ""))
    for q in names:
        row = rows[q]
        row["over_sgbm_192"] = row["ms"] / sgbm_ms
        if aloe is not None:
            pred = runtime.predict(aloe["left"], aloe["right"], quality=q)
            row["aloe_bad2"] = stereo_metrics(pred, aloe["disparity"], 192, aloe["valid"])["bad2"]
        if rig:
            err = np.concatenate([np.abs(sample(runtime.predict(a, b, quality=q), p) - d) for a, b, p, d in rig])
            row["rig_median_px"], row["rig_over3_percent"] = float(np.median(err)), float((err > 3).mean() * 100)
        print(f"{q:<32}{row['ms']:8.1f} ms {row['over_sgbm_192']:5.2f}x  Aloe bad-2 {row.get('aloe_bad2', float('nan')):6.2f} %"
              f"  rig {row.get('rig_median_px', float('nan')):.3f} px / {row.get('rig_over3_percent', float('nan')):.1f} %")
    result["candidates"] = rows
    print(f"wrote {write('fast_design', result, args.record)}")


if __name__ == "__main__":
    main()
