"""Choose what to ship from a checkpoint, on validation data only: the synthetic val split (40
pairs) and the real validation pair (``--sets`` adds the generated photos and photo-scenes val
splits, 20 pairs each), with the refinement in or out of the graph and the
full-resolution stages none / ZNCC search / ZNCC propagation + search / guided with its filter at full or
2x2-pooled resolution, upsampling its coefficients or its output, its prior penalty capped
at 8 px or not (STAGES; --stages picks some), evaluated in PyTorch
exactly as ``dbstereo evaluate`` does.

    python -m bench.choose_graph CHECKPOINT [--threads 2] [--stages NAME ...] [--sets NAME ...]
        (adds to CHECKPOINT.choose.json)
    python -m bench.choose_graph --average A.pt B.pt [C.pt ...] [--weights 0.3 0.7 ...] --output SOUP.pt
        (weight average: uniform, or with those weights)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dbstereo.config import GUIDED_MATCHING
from dbstereo.data.datasets import parse_spec
from dbstereo.metrics import mean_metrics, stereo_metrics
from dbstereo.net.export import with_stage_settings, without_refinement
from dbstereo.runtime.views import prepare_views
from dbstereo.training.checkpoints import load_model_from_checkpoint

REALVAL = "middlebury:../shared/realval/middlebury"


def average(inputs: list[Path], out: Path, weights: list[float] | None = None) -> None:
    """The mean of every floating-point tensor of the checkpoints' models (BatchNorm statistics
    included), uniform or with ``weights`` (normalised to sum 1: a point on the line between two
    fine-tuning ends, say); the rest, and the config, from the last. No optimizer state."""
    states = [torch.load(p, map_location="cpu", weights_only=False) for p in inputs]
    if weights is not None and len(weights) != len(states):
        raise SystemExit(f"--weights: {len(weights)} weights for {len(states)} checkpoints")
    share = [w / sum(weights) for w in weights] if weights else [1.0 / len(states)] * len(states)
    last = states[-1]
    soup = {k: sum(a * s["model"][k].float() for a, s in zip(share, states, strict=True)).to(v.dtype)
            if v.is_floating_point() else v for k, v in last["model"].items()}
    torch.save({k: v for k, v in last.items() if k not in ("optimizer", "scheduler", "scaler")} | {"model": soup}, out)


# Full-resolution stage settings compared (inference only: the weights are the same).
STAGES = {
    "none": {"search_radius": 0, "propagation_steps": ()},
    "zncc search": {"full_res_matching": "zncc", "search_radius": 3, "propagation_steps": ()},
    "zncc propagation+search": {"full_res_matching": "zncc", "search_radius": 3, "propagation_steps": (4, 8),
                                "propagation_rounds": 1},
    "guided (full-resolution filter)": GUIDED_MATCHING | {"guided_filter_subsample": 1},
    "guided (prior capped at 8 px)": GUIDED_MATCHING | {"guided_prior_weight": 0.002, "guided_prior_cap": 8.0,
                                                        "guided_filter_upsample": "coefficients"},
    "guided (coefficients upsampled)": GUIDED_MATCHING | {"guided_filter_upsample": "coefficients"},
    "guided": GUIDED_MATCHING,
}


# Validation sets (never trained on): the synthetic val split and the real pair choose; the
# generated kinds' val splits say which of them shows what a stage does on the real pair.
SETS = {
    "val40": lambda: parse_spec("synthetic", split="val", count=40, height=384, width=768, max_disparity=192),
    "aloe": lambda: parse_spec(REALVAL, split="val", max_disparity=192),
    "photos-val20": lambda: parse_spec("photos", split="val", count=20, height=384, width=768, max_disparity=192),
    "photo-scenes-val20": lambda: parse_spec("photo-scenes", split="val", count=20, height=384, width=768,
                                             max_disparity=192),
}


def choose(checkpoint: Path, threads: int, refinement_options: tuple[bool, ...] = (True, False),
           stages: tuple[str, ...] = tuple(STAGES), set_names: tuple[str, ...] = ("val40", "aloe")) -> dict:
    torch.set_num_threads(threads)
    loaded = load_model_from_checkpoint(checkpoint).eval()
    sets = {name: SETS[name]() for name in set_names}
    out: dict = {}
    for ref in refinement_options:
        for stage in stages:
            base = with_stage_settings(loaded, **STAGES[stage])
            if not ref:
                base = without_refinement(base)
            key = f"ref={int(ref)} stages={stage}"
            out[key] = {}
            for name, sources in sets.items():
                rows = []
                for src in sources:
                    for i in range(len(src)):
                        s = src[i]
                        lt, rt, (h, w) = prepare_views(s["left"], s["right"], 32)
                        with torch.no_grad():
                            d = base(torch.from_numpy(lt)[None], torch.from_numpy(rt)[None])["disp_final"]
                        rows.append(stereo_metrics(np.asarray(d[0, :h, :w]), s["disparity"], 192, s["valid"]))
                m = mean_metrics(rows)
                out[key][name] = {k: round(float(m[k]), 3) for k in ("epe", "bad1", "bad2")}
            print(key, out[key], flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", nargs="?", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--without-refinement", action="store_true", help="only the graphs without the refinement")
    ap.add_argument("--stages", nargs="+", choices=tuple(STAGES), default=tuple(STAGES),
                    help="compare only these full-resolution stage settings")
    ap.add_argument("--sets", nargs="+", choices=tuple(SETS), default=("val40", "aloe"),
                    help="validation sets to score on")
    ap.add_argument("--average", nargs="+", type=Path, metavar="CHECKPOINT")
    ap.add_argument("--weights", nargs="+", type=float, help="--average's weights, one per checkpoint (default: uniform)")
    ap.add_argument("--output", type=Path)
    args = ap.parse_args()
    if args.average:
        average(args.average, args.output, args.weights)
        return
    result = choose(args.checkpoint, args.threads, (False,) if args.without_refinement else (True, False),
                    tuple(args.stages), tuple(args.sets))
    # Merged into what earlier runs on this checkpoint wrote, so a run over a few stages or sets adds to it.
    out = Path(str(args.checkpoint) + ".choose.json")
    merged = json.loads(out.read_text()) if out.exists() else {}
    for key, scores in result.items():
        merged[key] = merged.get(key, {}) | scores
    out.write_text(json.dumps(merged, indent=1) + "\n")


if __name__ == "__main__":
    main()
