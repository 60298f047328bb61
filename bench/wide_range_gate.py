"""The wide-range pass's gate (runtime/wide_range.py, ``WideRange.wanted``): on the rig's 13
rectified pairs, Aloe and synthetic test pairs, whether the gate runs the half pass, how many
pixels differ from always running it, the synthetic EPE both ways and the time per pair both
ways (interleaved, pair by pair). ``python -m bench.wide_range_gate [--model DIR] [--synthetic N]``."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng
from dbstereo.realval import real_pairs
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.wide_range import WideRange

from .common import add_record_flag, machine, write

ROOT = Path(__file__).resolve().parents[1]


def timed(runtime: OnnxStereo, left: np.ndarray, right: np.ndarray, repeats: int) -> tuple[np.ndarray, float, bool]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        disp = runtime.predict(left, right)
        times.append(time.perf_counter() - t0)
    return disp, float(np.median(times) * 1000), runtime.last_half_pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("--model", default=str(ROOT / "model_store" / "dbstereo-tiny"))
    ap.add_argument("--synthetic", type=int, default=30, help="synthetic test pairs (384x768)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    always = OnnxStereo(args.model, intra_threads=args.threads)
    if always.wide_range is None:
        raise SystemExit(f"{args.model} has no wide-range pass")
    gated = OnnxStereo(args.model, intra_threads=args.threads)
    max_d = gated.manifest.max_disparity
    always.wide_range = dataclasses.replace(always.wide_range, gate_px=None)
    gate = WideRange.for_max_disparity(max_d, gated=True)  # the folder's merge settings, the default gate
    gated.wide_range = dataclasses.replace(always.wide_range, gate_px=gate.gate_px, gate_share=gate.gate_share)
    pairs = [(name, left, right, None) for name, left, right in real_pairs()]
    for i in range(args.synthetic):
        p = generate_pair(pair_rng("test", i), SceneSpec(384, 768, max_d))
        pairs.append((f"synthetic {i}", p["left"], p["right"], (p["disparity"], np.ones_like(p["nonocc"], bool))))
    rows = []
    for name, left, right, truth in pairs:
        d_always, ms_always, _ = timed(always, left, right, args.repeats)
        d_gated, ms_gated, ran = timed(gated, left, right, args.repeats)
        row = {"pair": name, "half_pass": ran, "differ_percent": float((np.abs(d_gated - d_always) > 0.5).mean() * 100),
               "always_ms": ms_always, "gated_ms": ms_gated}
        if truth is not None:
            gt, valid = truth
            m = valid & np.isfinite(gt) & (gt > 0) & (gt < max_d)
            row["epe_always"] = float(np.abs(d_always - gt)[m].mean())
            row["epe_gated"] = float(np.abs(d_gated - gt)[m].mean())
        rows.append(row)
        print(f"{name:14s} half pass {'yes' if ran else 'no ':3s}  differ {row['differ_percent']:6.3f} %  "
              f"{ms_always:7.1f} -> {ms_gated:7.1f} ms" +
              (f"  EPE {row['epe_always']:.3f} -> {row['epe_gated']:.3f}" if truth is not None else ""), flush=True)
    syn = [r for r in rows if "epe_always" in r]
    skipped = [r for r in rows if not r["half_pass"]]
    summary = {
        "rig_pairs_with_half_pass": sum(r["half_pass"] for r in rows if r["pair"].startswith("rig")),
        "rig_pairs": sum(r["pair"].startswith("rig") for r in rows),
        "worst_differ_percent": max(r["differ_percent"] for r in rows),
        "synthetic_epe_always": float(np.mean([r["epe_always"] for r in syn])) if syn else None,
        "synthetic_epe_gated": float(np.mean([r["epe_gated"] for r in syn])) if syn else None,
        "skipped_pairs": len(skipped), "pairs": len(rows),
        "skipped_always_ms": float(np.mean([r["always_ms"] for r in skipped])) if skipped else None,
        "skipped_gated_ms": float(np.mean([r["gated_ms"] for r in skipped])) if skipped else None,
    }
    print(summary)
    path = write("wide_range_gate", {"model": Path(args.model).name, "threads": args.threads, "machine": machine(),
                                     "command": "python -m bench.wide_range_gate", "summary": summary, "pairs": rows},
                 args.record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
