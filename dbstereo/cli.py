"""The ``dbstereo`` command's network-side subcommands (params, export, train, evaluate,
preview). They import torch only when they need it; ``serve`` is added by ``service.cli``,
the console script, so that ``dbstereo`` (this package) never imports ``service``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .config import VARIANTS
from .runtime.profiles import QUALITIES


def _cmd_params(args: argparse.Namespace) -> int:
    from .net.complexity import variant_table

    table = variant_table(args.height, args.width)
    if args.json:
        print(json.dumps(table))
        return 0
    print(f"{'variant':<8}{'params':>14}{'GFLOPs':>10}   at {args.height}x{args.width}, one pair")
    for name, row in table.items():
        print(f"{name:<8}{row['params']:>14,}{row['gflops']:>10.2f}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    import torch

    from .config import GUIDED_MATCHING
    from .net.export import build_manifest, export_pipeline, with_stage_settings, without_refinement
    from .net.model import DBStereo
    from .runtime.profiles import profiles_for
    from .training.checkpoints import load_model_from_checkpoint, training_phases

    if args.from_store:
        return _export_from_store(args)
    if bool(args.checkpoint) == bool(args.random_init):
        print("error: give exactly one of --checkpoint FILE, --from-store DIR or --random-init", file=sys.stderr)
        return 2
    if args.checkpoint:
        model = load_model_from_checkpoint(args.checkpoint)
        if args.variant and args.variant != model.cfg.name:
            print(f"error: checkpoint is variant {model.cfg.name!r}, not {args.variant!r}", file=sys.stderr)
            return 2
        phases = training_phases(Path(args.checkpoint))
        training = {"weights": "trained", "steps": sum(p["steps"] for p in phases),
                    "wall_time_s": round(sum(p["wall_time_s"] for p in phases)), "phases": phases}
        if args.without_refinement and model.refinement is not None:
            model = without_refinement(model)
            training["exported_without"] = "refinement (trained, left out of the graph by --without-refinement)"
        if args.matching == "guided":
            model = with_stage_settings(model, **GUIDED_MATCHING)
        if args.without_search:
            model = with_stage_settings(model, search_radius=0, propagation_steps=())
        elif args.without_propagation:
            model = with_stage_settings(model, propagation_steps=())
    else:
        if not args.variant:
            print("error: --random-init needs --variant", file=sys.stderr)
            return 2
        torch.manual_seed(args.seed)
        model = DBStereo(args.variant)
        training = {"weights": "random-init (not trained: not for serving)"}
    card = json.loads(Path(args.card).read_text()) if args.card else {}
    training.update(card.get("training", {}))
    out = Path(args.output)
    onnx_path = out / "model.onnx"
    t0 = time.perf_counter()
    half_rounds = args.half_rounds if args.wide_range and model.matching is not None else None
    deep_rounds = args.deep_rounds if model.matching is not None and args.deep_rounds else None
    pipeline = export_pipeline(model, out, half_rounds=half_rounds, deep_rounds=deep_rounds)
    seconds = time.perf_counter() - t0
    name = args.name or f"dbstereo-{model.cfg.name}"
    manifest = build_manifest(model, onnx_path, name, args.version, training=training, metrics=card.get("metrics", {}))
    manifest.pipeline = pipeline
    manifest.profiles = profiles_for(pipeline, confidence=manifest.has_confidence)
    # Served on the views it learnt on (load_model_from_checkpoint reads its --view-sigma) unless told.
    manifest.network_view_sigma = model.network_view_sigma if args.network_view_sigma is None \
        else args.network_view_sigma
    manifest.network_phases = args.network_phases
    if args.wide_range:
        from .runtime.wide_range import WideRange

        manifest.wide_range = WideRange.for_max_disparity(manifest.max_disparity).to_manifest()
    manifest.write(out / "model.json")
    if args.checkpoint:  # the shipped folder carries its PyTorch weights (export --from-store, train --init)
        from .training.store_weights import save_store_weights

        save_store_weights(model, out, f"exported from {args.checkpoint}")
    print(json.dumps({"onnx": str(onnx_path), "bytes": onnx_path.stat().st_size, "export_seconds": round(seconds, 1),
                      "sha256": manifest.sha256, "parameters": manifest.parameters}))
    return 0


def _export_from_store(args: argparse.Namespace) -> int:
    """The shipped graph again, from the folder's weights.pt and its manifest's stage settings,
    name, version, training, metrics and runtime settings: the same model under a new sha256."""
    from .manifest import Manifest
    from .net.export import build_manifest, export_pipeline
    from .runtime.profiles import profiles_for
    from .training.store_weights import load_store_weights

    src = Path(args.from_store)
    shipped = Manifest.read(src / "model.json")
    model = load_store_weights(src)
    out = Path(args.output)
    onnx_path = out / "model.onnx"
    t0 = time.perf_counter()
    pipeline = export_pipeline(model, out, half_rounds=_half_rounds(shipped), deep_rounds=_deep_rounds(shipped))
    seconds = time.perf_counter() - t0
    manifest = build_manifest(model, onnx_path, args.name or shipped.name, shipped.version,
                              training=shipped.training, metrics=shipped.metrics)
    manifest.pipeline = pipeline
    manifest.profiles = profiles_for(pipeline, shipped.profiles, manifest.has_confidence)
    manifest.wide_range, manifest.network_view_sigma = shipped.wide_range, shipped.network_view_sigma
    manifest.network_phases = shipped.network_phases
    manifest.write(out / "model.json")
    print(json.dumps({"onnx": str(onnx_path), "from": str(src), "export_seconds": round(seconds, 1),
                      "sha256": manifest.sha256}))
    return 0


def _cmd_set_wide_range(args: argparse.Namespace) -> int:
    """Turn a model folder's wide-range pass on (settings for its max_disparity) or off; the
    graphs are untouched."""
    from .manifest import Manifest
    from .runtime.wide_range import WideRange

    path = Path(args.model) / "model.json"
    manifest = Manifest.read(path)
    manifest.wide_range = None if args.off else WideRange.for_max_disparity(manifest.max_disparity,
                                                                            gated=args.gated).to_manifest()
    manifest.write(path)
    print(json.dumps({"model": manifest.name, "wide_range": manifest.wide_range}))
    return 0


# The guided stage's propagation rounds on the wide-range pass (runtime/pipeline.py, half_stage).
HALF_ROUNDS = 1
# ... and in the best profile's deep_stage (runtime/profiles.py): three rounds gained on every
# validation set over the default two (docs/experiments.md).
DEEP_ROUNDS = 3


def _half_rounds(manifest) -> int | None:
    """A folder's half_stage rounds, None where its pipeline has none (its half pass uses the stage)."""
    half = manifest.pipeline.half_stage if manifest.pipeline is not None else None
    return int(half.native[0].params["rounds"]) if half is not None and half.native else None


def _deep_rounds(manifest) -> int | None:
    """A folder's deep_stage rounds, None where its pipeline has none."""
    deep = manifest.pipeline.deep_stage if manifest.pipeline is not None else None
    return int(deep.native[0].params["rounds"]) if deep is not None and deep.native else None


def _cmd_export_pipeline(args: argparse.Namespace) -> int:
    """A shipped folder's graphs again from its weights.pt, with its pipeline (every block's
    implementations); name, version, card and wide-range settings are kept."""
    from .manifest import Manifest
    from .net.export import export_pipeline
    from .runtime.profiles import profiles_for
    from .training.store_weights import load_store_weights

    folder = Path(args.model)
    model = load_store_weights(folder)
    manifest = Manifest.read(folder / "model.json")
    half_rounds = args.half_rounds if args.half_rounds is not None else _half_rounds(manifest)
    deep_rounds = args.deep_rounds if args.deep_rounds is not None else _deep_rounds(manifest)
    if deep_rounds is None and model.matching is not None:
        deep_rounds = DEEP_ROUNDS
    pipeline = export_pipeline(model, folder, manifest.file, half_rounds, deep_rounds=deep_rounds or None)
    from .manifest import sha256_of

    manifest.pipeline, manifest.stage_graph = pipeline, None
    manifest.profiles = profiles_for(pipeline, manifest.profiles, manifest.has_confidence)
    manifest.sha256 = sha256_of(folder / manifest.file)
    manifest.write(folder / "model.json")
    print(json.dumps({"model": manifest.name, "graphs": pipeline.graph_files()}))
    return 0


def _cmd_recover_weights(args: argparse.Namespace) -> int:
    """weights.pt for a shipped folder whose original checkpoint is gone, from its graph."""
    import torch

    from .data.datasets import SyntheticSplit
    from .training.store_weights import recalibrate_batchnorm, save_store_weights, weights_from_onnx

    torch.manual_seed(0)
    model = weights_from_onnx(args.model)
    stream = SyntheticSplit("train", args.pairs, 256, 512)

    def views(i: int) -> tuple[torch.Tensor, torch.Tensor]:
        s = stream[i]
        return (torch.from_numpy(s["left"]).permute(2, 0, 1).float() / 255,
                torch.from_numpy(s["right"]).permute(2, 0, 1).float() / 255)

    batches = []
    for i in range(0, args.pairs, 2):
        pairs = [views(j) for j in range(i, min(i + 2, args.pairs))]
        batches.append((torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])))
    n = recalibrate_batchnorm(model, batches)
    path = save_store_weights(model, args.model, f"recovered from {Path(args.model).name}'s model.onnx (BatchNorm "
                              f"folded; {n} trainable BatchNorms recalibrated on {args.pairs} synthetic train pairs)")
    print(json.dumps({"weights": str(path), "bytes": path.stat().st_size, "batchnorms_recalibrated": n}))
    return 0


def _cmd_distill_head(args: argparse.Namespace) -> int:
    """Fit the cheaper head, resuming ``--out``'s checkpoint if there is one."""
    from dataclasses import fields

    from .training.config import DistillConfig
    from .training.distill_head import distill

    cfg = DistillConfig(**{f.name: getattr(args, f.name) for f in fields(DistillConfig)})
    print(json.dumps(distill(cfg, resume=True, time_limit_s=args.time_limit_s)))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from .training.config import TrainConfig
    from .training.trainer import train

    fields = TrainConfig.__dataclass_fields__
    cfg = TrainConfig(**{k: getattr(args, k) for k in fields if getattr(args, k, None) is not None})
    last = train(cfg, resume=args.resume, progress=not args.no_progress, stop_at=args.stop_at)
    print(json.dumps(last))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .data.datasets import is_generated
    from .evaluate import evaluate, format_table, record_in_card, write_json

    if args.card and not args.wide_range:
        print("error: --card records the model as shipped; leave out --no-wide-range", file=sys.stderr)
        return 2
    result = evaluate(args.model, args.data, args.baseline, args.count, args.height, args.width,
                      args.max_disparity, args.threads, args.split, wide_range=args.wide_range,
                      as_shipped=args.as_shipped, quality=args.quality)
    print(format_table(result["summary"]))
    if args.json:
        write_json(result, args.json)
    if args.card:
        # Split, count and size only shape generated data: a card's command for real files leaves them out.
        shape = (f" --split {args.split} --count {args.count} --height {args.height} --width {args.width}"
                 if is_generated(args.data.removeprefix("stability:")) else "")
        command = (f"dbstereo evaluate --model {args.model} --data {args.data}{shape} --max-disparity {args.max_disparity}"
                   + (f" --baseline {args.baseline}" if args.baseline else "")
                   + (f" --quality {args.quality}" if args.quality else "") + f" --threads {args.threads} --card")
        record_in_card(args.model, result["summary"], command, args.quality)
    return 0


def _cmd_preview(args: argparse.Namespace) -> int:
    from .preview import preview

    print(preview(args.model, args.data, args.output, args.pairs, args.height, args.width, args.max_disparity,
                  args.split))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .training.config import TrainConfig

    p = argparse.ArgumentParser(prog="dbstereo", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("params", help="parameters and GFLOPs of every variant")
    q.add_argument("--json", action="store_true")
    q.add_argument("--height", type=int, default=544)
    q.add_argument("--width", type=int, default=960)
    q.set_defaults(func=_cmd_params)

    q = sub.add_parser("export", help="ONNX file + manifest")
    q.add_argument("--variant", choices=sorted(VARIANTS))
    q.add_argument("--checkpoint")
    q.add_argument("--random-init", action="store_true", help="export untrained weights (tests only)")
    q.add_argument("--output", "--out", dest="output", required=True)
    q.add_argument("--name")
    q.add_argument("--version", default="0.1.0")
    q.add_argument("--card", help="JSON with 'training' and 'metrics' for the model card")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--without-refinement", action="store_true",
                   help="leave the refinement stage out of the graph (the context-upsampled disparity is the output)")
    q.add_argument("--without-search", action="store_true",
                   help="leave the full-resolution stages (propagation and search) out of the graph")
    q.add_argument("--without-propagation", action="store_true",
                   help="leave the full-resolution propagation out of the graph")
    q.add_argument("--from-store", dest="from_store",
                   help="rebuild a shipped model folder's graph from its weights.pt and manifest")
    q.add_argument("--matching", choices=("checkpoint", "guided"), default="checkpoint",
                   help="full-resolution stages: as the checkpoint's config has them, or config.GUIDED_MATCHING "
                        "(guided_matching.py: edge-aware aggregation)")
    q.add_argument("--no-wide-range", dest="wide_range", action="store_false",
                   help="no wide-range pass in the manifest (runtime/wide_range.py: a second pass at half "
                        "resolution for near surfaces)")
    q.add_argument("--network-view-sigma", dest="network_view_sigma", type=float,
                   help="the runtime smooths the views by this Gaussian (px) before the network's working-"
                        "resolution pass (default: the checkpoint's last training phase's --view-sigma, else 0)")
    q.add_argument("--network-phases", dest="network_phases", type=int, choices=(1, 2), default=1,
                   help="the phases of its grid the runtime runs the network at (runtime/grid_phases.py; 2 needs a "
                        "confidence output; the fast profile runs 1)")
    q.add_argument("--half-rounds", type=int, default=HALF_ROUNDS,
                   help="propagation rounds of the guided stage on the wide-range pass's half-resolution answer "
                        f"(a half_stage block; default {HALF_ROUNDS}, what the shipped models run)")
    q.add_argument("--deep-rounds", type=int, default=DEEP_ROUNDS,
                   help="propagation rounds of the guided stage in the best profile (a deep_stage block, "
                        f"runtime/profiles.py; default {DEEP_ROUNDS}; 0: no best profile)")
    q.set_defaults(func=_cmd_export)

    d = TrainConfig()
    q = sub.add_parser("train", help="train a variant (torchrun for several GPUs)")
    q.add_argument("--variant", default=d.variant, choices=sorted(VARIANTS))
    q.add_argument("--data", default=d.data, help="synthetic | photos | photo-scenes | sceneflow:PATH | kitti:PATH | "
                   "middlebury:PATH | eth3d:PATH, comma-separated to mix")
    q.add_argument("--steps", type=int, default=d.steps)
    q.add_argument("--batch", type=int, default=d.batch, help="per process")
    q.add_argument("--crop", default=d.crop, help="HxW, or a schedule such as 192x384,256x512@3000")
    q.add_argument("--out", default=d.out)
    q.add_argument("--resume", action="store_true")
    q.add_argument("--lr", type=float, default=d.lr)
    q.add_argument("--refine-lr-scale", dest="refine_lr_scale", type=float, default=d.refine_lr_scale,
                   help="learning-rate multiplier of the refinement stage")
    q.add_argument("--backbone-lr-scale", dest="backbone_lr_scale", type=float, default=d.backbone_lr_scale,
                   help="learning-rate multiplier of the feature trunk (e.g. 0.2 for a pretrained one)")
    q.add_argument("--realistic-augment", dest="realistic_augment", action="store_true",
                   help="real-rig corruptions in training: vertical misalignment, rotation, JPEG, eraser")
    q.add_argument("--camera-augment", dest="camera_augment", action="store_true",
                   help="the sensor model in training (data/camera.py): grey sensors, shot + read noise, per-view "
                        "exposure / gamma / white balance, vignetting, blur, JPEG")
    q.add_argument("--consistency-weight", dest="consistency_weight", type=float, default=d.consistency_weight,
                   help="weight of the consistency between two renderings of each scene (moved by whole pixels, "
                        "own noise); needs an even --batch")
    q.add_argument("--consistency-shift", dest="consistency_shift", type=int, default=d.consistency_shift,
                   help="the largest move (px, each axis) of a pair's second rendering (2 reaches the 1/4 grid's "
                        "phase, 8 the 1/8 and 1/16 grids')")
    q.add_argument("--anchor", default=d.anchor,
                   help="frozen reference model (checkpoint or model folder) that --anchor-weight holds the run to")
    q.add_argument("--anchor-weight", dest="anchor_weight", type=float, default=d.anchor_weight,
                   help="weight of the smooth L1 to the reference's answer on the same batch (0: none)")
    q.add_argument("--backbone-antialias", dest="backbone_antialias", default=d.backbone_antialias,
                   help="the lite0 trunk's strided stages, by output stride (e.g. 8,16), that blur their input first")
    q.add_argument("--anchor-pairs", dest="anchor_pairs", action="store_true",
                   help="with consistency pairs, anchor both renderings to the reference's answer on the first "
                        "(moved for the second) instead of its answer on each")
    q.add_argument("--as-shipped", dest="as_shipped", action="store_true",
                   help="train the function that ships: BatchNorm on running statistics, the windowed regression")
    q.add_argument("--view-sigma", dest="view_sigma", type=float, default=d.view_sigma,
                   help="smooth both views by this Gaussian (px) before the network, as the runtime does for a "
                        "folder's network_view_sigma (0: none)")
    q.add_argument("--distribution-consistency-weight", dest="distribution_consistency_weight", type=float,
                   default=d.distribution_consistency_weight,
                   help="weight of the consistency of the two renderings' 1/4 candidate distributions")
    q.add_argument("--floors", type=float, default=d.floors,
                   help="chance that a generated scene's background is a steep ground plane (training only)")
    q.add_argument("--hard", type=float, default=d.hard,
                   help="chance of a hard generated scene: near repetitive target, weakly textured wall")
    q.add_argument("--weight-decay", dest="weight_decay", type=float, default=d.weight_decay)
    q.add_argument("--distribution-weight", dest="distribution_weight", type=float, default=d.distribution_weight)
    q.add_argument("--max-disparity", dest="max_disparity", type=int, default=d.max_disparity)
    q.add_argument("--workers", type=int, default=d.workers)
    q.add_argument("--threads", type=int, default=d.threads)
    q.add_argument("--seed", type=int, default=d.seed)
    q.add_argument("--log-every", dest="log_every", type=int, default=d.log_every)
    q.add_argument("--ckpt-every", dest="ckpt_every", type=int, default=d.ckpt_every)
    q.add_argument("--no-amp", dest="amp", action="store_false")
    q.add_argument("--init", default=d.init, help="start from this checkpoint's weights")
    q.add_argument("--imagenet", default=d.imagenet, help="local ImageNet state dict for the trunk (lite0: PyPI's by default)")
    q.add_argument("--no-progress", action="store_true")
    q.add_argument("--stop-at", dest="stop_at", type=int, default=0, help="end this run at that step (checkpointed)")
    q.set_defaults(func=_cmd_train)

    for name, func, helptext in (("evaluate", _cmd_evaluate, "dense metrics (+ SGBM)"),
                                 ("preview", _cmd_preview, "side-by-side picture")):
        q = sub.add_parser(name, help=helptext)
        q.add_argument("--model", required=name == "preview", help="checkpoint .pt, model.onnx or model dir")
        q.add_argument("--data", default="synthetic")
        q.add_argument("--split", default="test", choices=["train", "val", "test"])
        q.add_argument("--count", type=int, default=200, help="synthetic pairs")
        q.add_argument("--height", type=int, default=384)
        q.add_argument("--width", type=int, default=768)
        q.add_argument("--max-disparity", dest="max_disparity", type=int, default=192)
        if name == "evaluate":
            q.add_argument("--baseline", choices=["sgbm", "sgbm-192"],
                           help="OpenCV SGBM 3-way beside the model: its range set from the ground truth (sgbm), "
                                "or 192 disparities, what a user without ground truth sets (sgbm-192)")
            q.add_argument("--quality", choices=list(QUALITIES),
                           help="ONNX models: run this profile of the folder (runtime/profiles.py; default balanced); "
                                "--card records it under the profile")
            q.add_argument("--threads", type=int, default=0)
            q.add_argument("--json", help="write summary + per-image results here")
            q.add_argument("--card", action="store_true", help="record the results in the model's manifest")
            q.add_argument("--no-wide-range", dest="wide_range", action="store_false",
                           help="ONNX models: one pass at full resolution, without the manifest's wide-range pass")
            q.add_argument("--as-shipped", dest="as_shipped", action="store_true",
                           help="a .pt checkpoint as export --matching guided --without-refinement ships it "
                                "(one pass, PyTorch)")
        else:
            q.add_argument("--output", required=True)
            q.add_argument("--pairs", type=int, default=3)
        q.set_defaults(func=func)

    from .training.config import DistillConfig

    dd = DistillConfig()
    q = sub.add_parser("distill-head", help="fit a cheaper (separable) feature head to a trained model's, trunk "
                                            "frozen, every other weight kept; the checkpoint exports or trains on")
    q.add_argument("--teacher", default=dd.teacher, help="model folder with weights.pt")
    q.add_argument("--head", default=dd.head, choices=("separable",))
    for flag, kind in (("data", str), ("hard", float), ("steps", int), ("batch", int), ("crop", str), ("lr", float),
                       ("cosine-weight", float), ("logits-weight", float), ("init", str),
                       ("out", str), ("seed", int), ("threads", int), ("workers", int),
                       ("ckpt-every", int), ("log-every", int)):
        key = flag.replace("-", "_")
        q.add_argument(f"--{flag}", dest=key, type=kind, default=getattr(dd, key))
    q.add_argument("--time-limit", dest="time_limit_s", type=float, default=0.0, help="stop (checkpointed) after "
                                                                                        "this many seconds")
    q.set_defaults(func=_cmd_distill_head)

    q = sub.add_parser("recover-weights", help="weights.pt for a shipped model folder, from its graph (BatchNorm "
                                               "unfolded and recalibrated), when the checkpoint is gone")
    q.add_argument("--model", required=True, help="model folder (model.onnx + model.json)")
    q.add_argument("--pairs", type=int, default=8, help="synthetic train pairs for the BatchNorm statistics")
    q.set_defaults(func=_cmd_recover_weights)

    q = sub.add_parser("export-pipeline", help="re-export a model folder's graphs from its weights.pt and write its "
                                               "pipeline (native and graph implementations of each block)")
    q.add_argument("--model", required=True, help="model folder (model.json + weights.pt)")
    q.add_argument("--half-rounds", type=int, default=None,
                   help="propagation rounds of the stage on the wide-range pass's half-resolution answer "
                        "(a half_stage block; default: the folder's own, else the stage's)")
    q.add_argument("--deep-rounds", type=int, default=None,
                   help="propagation rounds of the stage in the best profile (a deep_stage block; default: the "
                        f"folder's own, else {DEEP_ROUNDS}; 0: none)")
    q.set_defaults(func=_cmd_export_pipeline)

    q = sub.add_parser("set-wide-range", help="turn a model folder's wide-range pass (a second pass at half "
                                              "resolution for near surfaces) on or off in its manifest")
    q.add_argument("--model", required=True, help="model folder (model.json)")
    q.add_argument("--off", action="store_true", help="remove it: one pass at full resolution")
    q.add_argument("--gated", action="store_true",
                   help="run it only where the full pass shows near evidence (runtime/wide_range.py's gate; the "
                        "confidence of a skipped pair is the full pass's alone); default: on every pair")
    q.set_defaults(func=_cmd_set_wide_range)


    from .remote_infer import add_parser as add_infer
    from .rosbag.convert import add_parser as add_bag

    add_infer(sub)
    add_bag(sub)
    return p


def main(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> int:
    """Run one subcommand. ``parser`` lets the ``dbstereo`` console script (service.cli) add
    ``serve`` without this package importing the service: the dependency runs one way only."""
    args = (parser or build_parser()).parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
