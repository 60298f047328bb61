"""Where flicker comes from, in PyTorch on a checkpoint (default: tiny's shipped weights): the
stability measurement (dbstereo/stability.py) on Aloe with sensor noise alone (no shift) and
with jitter and noise, for the network's own outputs (no stage: ``disp_init``, ``disp_up``;
the windowed regression and the full soft-argmin) and for the shipped stage under other
settings, or with the network's input smoothed too. ``python -m bench.flicker_sources
[--checkpoint PT] [--data SPEC] [--stage-settings] [--input-sigma S]``."""

from __future__ import annotations

import argparse

import cv2
import torch

from dbstereo import stability
from dbstereo.config import GUIDED_MATCHING
from dbstereo.net.export import with_stage_settings, without_refinement
from dbstereo.net.model import DIVISOR
from dbstereo.runtime.views import prepare_views
from dbstereo.training.checkpoints import load_model_from_checkpoint

NO_STAGE = {"search_radius": 0, "propagation_steps": ()}


def predictor(model, output: str, input_sigma: float = 0.0):
    def predict(left, right):
        if input_sigma > 0:
            left, right = (cv2.GaussianBlur(v, (0, 0), input_sigma) for v in (left, right))
        lt, rt, (h, w) = prepare_views(left, right, DIVISOR)
        with torch.no_grad():
            out = model(torch.from_numpy(lt)[None], torch.from_numpy(rt)[None])
        return out[output][0, :h, :w].numpy(), None
    return predict


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoint", default="model_store/dbstereo-tiny/weights.pt")
    ap.add_argument("--data", default="middlebury:../shared/realval/middlebury")
    ap.add_argument("--stage-settings", action="store_true", help="also the stage under other settings")
    ap.add_argument("--input-sigma", type=float, default=0.0,
                    help="also the shipped pipeline with both views smoothed by this Gaussian before the network")
    args = ap.parse_args()
    torch.set_num_threads(1)
    base = without_refinement(load_model_from_checkpoint(args.checkpoint).eval())

    def variant(attrs: dict | None = None, **settings):
        m = with_stage_settings(base, **settings).eval()
        for k, v in (attrs or {}).items():
            setattr(m.matching, k, v)
        return m

    rows = [("shipped: window regression + guided stage", variant(**GUIDED_MATCHING), "disp_final", 0.0),
            ("no stage, window regression, upsampled", variant(**NO_STAGE), "disp_up", 0.0),
            ("no stage, window regression, bilinear", variant(**NO_STAGE), "disp_init", 0.0),
            ("no stage, full soft-argmin, upsampled", variant(**NO_STAGE, inference_radius=0), "disp_up", 0.0)]
    if args.input_sigma > 0:
        rows.append((f"shipped, input smoothed (sigma {args.input_sigma:g})", variant(**GUIDED_MATCHING), "disp_final",
                     args.input_sigma))
    if args.stage_settings:
        for attrs, settings in (({"normalize_eps": 0.05}, {}), ({"normalize_eps": 0.1}, {}),
                                ({}, {"guided_prior_weight": 0.005}), ({}, {"guided_prior_weight": 0.02}),
                                ({"min_texture": 0.05}, {}), ({}, {"propagation_rounds": 1}),
                                ({}, {"propagation_rounds": 3}), ({}, {"search_radius": 5})):
            rows.append((f"stage with {attrs or settings}", variant(attrs, **{**GUIDED_MATCHING, **settings}),
                         "disp_final", 0.0))
    still = ((0, 0),) * len(stability.JITTER)
    jitter = stability.JITTER
    print(f"{'variant':58s}{'noise alone':>12}{'jitter+noise':>14}   bad-2 at sigma 0 / 2 / 4 (%)")
    for label, model, output, input_sigma in rows:
        shares = []
        for frames in (still, jitter):
            stability.JITTER = frames
            s = stability.evaluate_stability(predictor(model, output, input_sigma), args.data)["summary"]
            shares.append(s["model"]["flicker_textured_percent"])
        stability.JITTER = jitter
        bad2 = " / ".join(f"{v:.2f}" for v in s["model"].get("noise_bad2", {}).values())
        print(f"{label:58s}{shares[0]:>11.2f}%{shares[1]:>13.2f}%   {bad2}", flush=True)


if __name__ == "__main__":
    main()
