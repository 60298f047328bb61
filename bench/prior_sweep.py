"""The temporal prior's settings against one another (dbstereo/runtime/temporal.py), on the
runtime directly: per setting, lag (the worst frame's bad-2 through the prior minus the same frame
alone, over the generator's moving sequences with sigma-2 noise) and flicker (textured pixels
moving by more than 1 px on jittered, noisy static sequences of real pairs, beside half of
SGBM's share). The network runs once per frame; every setting reuses its answers.

``python -m bench.prior_sweep [--sequences 16] [--pairs "rig 05,rig 12,aloe"] --set jump_px=8 --set
change_grey=5,slew_px=0.9 ...`` (each ``--set`` one setting; the defaults are always measured).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dbstereo.data.sequence import moving_sequence
from dbstereo.metrics import stereo_metrics
from dbstereo.realval import real_pairs
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.temporal import PriorSettings, TemporalPrior
from dbstereo.stability import JITTER, SIGMA, frame, noisy_moving, sequence_flicker

from .common import add_record_flag, machine, write

ROOT = Path(__file__).resolve().parent.parent


def parse_setting(text: str) -> dict[str, float]:
    out = {}
    for part in text.split(","):
        key, _, value = part.partition("=")
        out[key.strip()] = float(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_record_flag(ap)
    ap.add_argument("--model", default=str(ROOT / "model_store" / "dbstereo-tiny"))
    ap.add_argument("--sequences", type=int, default=16)
    ap.add_argument("--pairs", default="all", help="comma-separated real pair names, or all")
    ap.add_argument("--set", action="append", default=[], help="key=value[,key=value]: one setting")
    args = ap.parse_args()
    runtime = OnnxStereo(args.model, intra_threads=2)
    moving = []
    for seed in range(args.sequences):
        frames = []
        seq = moving_sequence(seed, frames=8)
        for (a, b), f in zip(noisy_moving(seq, seed), seq, strict=True):
            frames.append((a, *runtime.predict_all(a, b), f["disparity"]))
        moving.append(frames)
    wanted = {p.strip() for p in args.pairs.split(",")}
    static = []
    for n, (name, left, right) in enumerate(real_pairs()):
        if name in wanted or "all" in wanted:
            views = [frame(left, right, t, SIGMA, n) for t in range(len(JITTER))]
            static.append((name, left, right, n, [(a, *runtime.predict_all(a, b)) for a, b in views]))
    rows = []
    configs: list[dict[str, float]] = [{}] + [parse_setting(s) for s in args.set]
    for kw in configs:
        settings = PriorSettings(**kw)  # type: ignore[arg-type]
        lag = []
        for frames in moving:
            prior = TemporalPrior(settings)
            worst = 0.0
            for a, d, c, gt in frames:
                held, _ = prior.update(a, d, c)
                worst = max(worst, stereo_metrics(held, gt, 192)["bad2"] - stereo_metrics(d, gt, 192)["bad2"])
            lag.append(worst)
        flicker = {}
        for name, left, right, n, answers in static:
            prior = TemporalPrior(settings)
            it = iter(answers)

            def predict(a, b, prior=prior, it=it):
                view, d, c = next(it)
                return prior.update(view, d, c)[0], None

            counts = sequence_flicker(predict, left, right, 192, SIGMA, n)
            flicker[name] = {"prior": counts["model_textured"][0] / max(1, counts["model_textured"][1]) * 100,
                             "half_sgbm": counts["sgbm_textured"][0] / max(1, counts["sgbm_textured"][1]) * 50}
        rows.append({"settings": kw, "lag_worst_points": lag, "flicker_textured_percent": flicker})
        print(f"{kw or 'defaults'}: lag worst {max(lag):.2f} points (per sequence "
              + ", ".join(f"{v:.2f}" for v in lag) + "); flicker "
              + ", ".join(f"{k} {v['prior']:.2f} % (limit {v['half_sgbm']:.2f})" for k, v in flicker.items()))
    result = {"machine": machine(), "command": "python -m bench.prior_sweep", "rows": rows}
    print(f"wrote {write('prior_sweep', result, args.record)}")


if __name__ == "__main__":
    main()
