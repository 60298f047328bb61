"""Dense evaluation of a checkpoint or an ONNX model, optionally next to SGBM on the same pairs."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .data.datasets import is_generated, parse_spec
from .metrics import METRIC_NAMES, gt_valid, mean_metrics, mean_sparsification, sparsification, stereo_metrics
from .runtime.executor import OnnxStereo
from .runtime.profiles import DEFAULT_QUALITY
from .runtime.views import prepare_views
from .sgbm import fill_holes, sgbm_disparity

# ``--data rig-corners:DIR``: disparity at a real rig's chessboard corners (rig_corners.py).
RIG_CORNERS = "rig-corners:"
# ``--data stability:SPEC``: flicker over noisy, jittered static sequences and noise cost (stability.py).
STABILITY = "stability:"

# (left, right) -> (disparity, confidence or None)
Predictor = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None]]


def load_predictor(path: str | Path, threads: int = 0, wide_range: bool = True,
                   as_shipped: bool = False, quality: str | None = None) -> tuple[Predictor, str]:
    """An ONNX file/model directory runs through onnxruntime (as served: with the manifest's
    wide-range pass unless ``wide_range`` is False); a .pt checkpoint runs through PyTorch with
    the same padding (the network alone; with ``as_shipped``, as ``dbstereo export --matching
    guided --without-refinement`` would ship it: refinement out, the guided stage's settings,
    one pass). ``quality``: an ONNX folder's profile (runtime/profiles.py)."""
    path = Path(path)
    if path.suffix == ".onnx" or (path.is_dir() and (path / "model.json").exists()):
        runner = OnnxStereo(path, intra_threads=threads, wide_range=wide_range)
        runner.profile(quality)  # an unknown quality fails here, before any pair
        one_pass = runner.manifest.wide_range is not None and runner.wide_range is None
        label = f"{runner.manifest.name} (onnx{', one pass' if one_pass else ''}{f', {quality}' if quality else ''})"
        return (lambda left, right: runner.predict_all(left, right, quality)), label
    if quality is not None:
        raise ValueError("--quality runs a profile of an exported folder; a checkpoint has none")
    import torch

    from .net.model import DIVISOR
    from .training.checkpoints import load_model_from_checkpoint

    model = load_model_from_checkpoint(path).eval()
    if as_shipped:
        from .config import GUIDED_MATCHING
        from .net.export import with_stage_settings, without_refinement

        if model.refinement is not None:
            model = without_refinement(model)
        model = with_stage_settings(model, **GUIDED_MATCHING).eval()
    if threads:
        torch.set_num_threads(threads)

    def predict(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        lt, rt, (h, w) = prepare_views(left, right, DIVISOR)  # the network's own range: RGB in [0, 1]
        with torch.no_grad():
            out = model(torch.from_numpy(lt)[None], torch.from_numpy(rt)[None])
        conf = out["confidence"][0, :h, :w].numpy() if "confidence" in out else None
        return out["disp_final"][0, :h, :w].numpy(), conf

    return predict, f"{path.name} (checkpoint{', as shipped' if as_shipped else ''})"


def _predictor(model: str | Path | Predictor | None, threads: int, wide_range: bool = True, as_shipped: bool = False,
               quality: str | None = None) -> tuple[Predictor | None, str | None]:
    """A model path through ``load_predictor``, or a predictor as it is (the GPU session's)."""
    if model is None or model == "":
        return None, None
    if callable(model):
        return model, "model"
    return load_predictor(model, threads, wide_range, as_shipped, quality)


def sgbm_range(baseline: str | None, fitted: int) -> int:
    """SGBM's disparity count: ``fitted`` (from the ground truth) for ``sgbm``, 192 for ``sgbm-192``."""
    return 192 if baseline == "sgbm-192" else fitted


def evaluate(
    model: str | Path | Predictor | None,
    data: str,
    baseline: str | None = None,
    count: int = 200,
    height: int = 384,
    width: int = 768,
    max_disparity: int = 192,
    threads: int = 0,
    split: str = "test",
    wide_range: bool = True,
    as_shipped: bool = False,
    quality: str | None = None,
) -> dict:
    if data.startswith(STABILITY):
        from .stability import evaluate_stability

        predict, label = _predictor(model, threads, wide_range, as_shipped, quality)
        result = evaluate_stability(predict, data.removeprefix(STABILITY), count, height, width, max_disparity, split)
        if label:
            result["summary"]["model_name"] = label
        return result
    if data.startswith(RIG_CORNERS):
        from .rig_corners import evaluate_rig_corners

        predict, label = _predictor(model, threads, wide_range, as_shipped, quality)
        result = evaluate_rig_corners(predict, data.removeprefix(RIG_CORNERS), baseline)
        if label:
            result["summary"]["model_corners"]["name"] = label
        return result
    sources = parse_spec(data, split=split, count=count, height=height, width=width, max_disparity=max_disparity)
    predict, label = _predictor(model, threads, wide_range, as_shipped, quality)
    rows: list[dict] = []
    t_model = t_sgbm = 0.0
    for src in sources:
        for i in range(len(src)):
            s = src[i]
            gt, valid = s["disparity"], s["valid"]
            row: dict = {"source": src.name, "index": i}
            if predict:
                t0 = time.perf_counter()
                pred, conf = predict(s["left"], s["right"])
                t_model += time.perf_counter() - t0
                row["model"] = stereo_metrics(pred, gt, max_disparity, valid)
                if conf is not None:
                    row["sparsification"] = sparsification(pred, conf, gt, max_disparity, valid)
            if baseline in ("sgbm", "sgbm-192"):
                ok = gt_valid(gt, max_disparity, valid)
                nd = sgbm_range(baseline, int(np.ceil(gt[ok].max() / 16) * 16) if ok.any() else 64)
                t0 = time.perf_counter()
                raw = sgbm_disparity(s["left"], s["right"], nd)
                t_sgbm += time.perf_counter() - t0
                row["sgbm_holes"] = stereo_metrics(raw, gt, max_disparity, valid)
                row["sgbm_filled"] = stereo_metrics(fill_holes(raw), gt, max_disparity, valid)
                row["sgbm_density"] = float(np.isfinite(raw)[ok].mean() * 100)
            rows.append(row)
    n = len(rows)
    summary: dict = {"pairs": n, "data": data, "split": split, "size": [height, width], "max_disparity": max_disparity}
    if predict:
        summary["model"] = {"name": label, **mean_metrics(r["model"] for r in rows), "seconds_per_pair": t_model / n}
        curves = [r["sparsification"] for r in rows if "sparsification" in r]
        if curves:
            # bad-2 (%) of the most confident kept_percent of the pixels; oracle: of the most accurate.
            summary["model"]["sparsification_bad2"] = mean_sparsification(curves)
    if baseline in ("sgbm", "sgbm-192"):
        summary["sgbm_range"] = "192 disparities" if baseline == "sgbm-192" else "range from the ground truth"
        summary["sgbm_holes"] = mean_metrics(r["sgbm_holes"] for r in rows)
        summary["sgbm_filled"] = mean_metrics(r["sgbm_filled"] for r in rows)
        summary["sgbm_density_percent"] = float(np.mean([r["sgbm_density"] for r in rows]))
        summary["sgbm_seconds_per_pair"] = t_sgbm / n
    return {"summary": summary, "per_image": rows}


def format_table(summary: dict) -> str:
    if "frames" in summary:
        from .stability import format_stability

        return format_stability(summary)
    if "calibration" in summary:
        from .rig_corners import format_corner_table

        return format_corner_table(summary, summary.get("model_corners", {}).get("name", "model"))
    head = f"{'method':<34}" + "".join(f"{k:>9}" for k in METRIC_NAMES)
    lines = [head, "-" * len(head)]
    for key, title in (("model", None), ("sgbm_holes", "SGBM 3-way (holes = errors)"),
                       ("sgbm_filled", "SGBM 3-way (holes filled)")):
        if key in summary:
            m = summary[key]
            name = title or m.get("name", "model")
            lines.append(f"{name:<34}" + "".join(f"{m[k]:>9.3f}" for k in METRIC_NAMES))
    sp = summary.get("model", {}).get("sparsification_bad2")
    if sp:
        lines.append("bad-2 of the most confident pixels: " + ", ".join(
            f"{k:g} %: {b:.2f} (oracle {o:.2f})" for k, b, o in zip(sp["kept_percent"], sp["bad"], sp["oracle"],
                                                                    strict=True)))
    shape = (f" ({summary['split']})  size: {summary['size'][0]}x{summary['size'][1]}" if is_generated(summary["data"])
             else " (whole files, each at its own size)")
    lines.append(f"pairs: {summary['pairs']}  data: {summary['data']}{shape}  EPE in px, others in %")
    return "\n".join(lines)


def write_json(result: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(result, indent=1) + "\n")


def record_in_card(model_dir: str, summary: dict, command: str, quality: str | None = None) -> None:
    """Write evaluation results into the model's manifest (its model card): a profile other than
    balanced under that profile's ``metrics``. The ONNX file is untouched, so its sha256 stays
    valid."""
    import platform

    from .manifest import Manifest

    path = Path(model_dir)
    path = path.parent if path.suffix == ".onnx" else path
    manifest = Manifest.read(path / "model.json")
    # Real files are evaluated whole at their own size, whatever --split and the size say.
    data = summary["data"].removeprefix(STABILITY)
    key = (f"{summary['data']}-{summary['split']}-{summary['size'][0]}x{summary['size'][1]}"
           if is_generated(data) else summary["data"])
    if is_generated(data) and summary["data"].startswith(STABILITY):
        key += f"-{summary['pairs']}"
    if quality not in (None, DEFAULT_QUALITY):
        if manifest.profiles is None:
            manifest.profiles = manifest.resolved_profiles()
        target = manifest.profiles[quality].metrics
    else:
        target = manifest.metrics
    if summary.get("sgbm_range") == "192 disparities":
        key += " (sgbm-192)"
    target[key] = {
        "command": command, "pairs": summary["pairs"], "machine": f"{platform.machine()}, {os_cpus()} CPUs",
        **{k: summary[k] for k in ("model", "sgbm_holes", "sgbm_filled", "sgbm_density_percent", "model_corners",
                                   "sgbm_corners", "model_vs_sgbm", "calibration", "focal_px", "baseline", "sgbm",
                                   "sgbm_range", "frames", "sigma", "noise_draws")
           if k in summary},
    }
    manifest.write(path / "model.json")


def os_cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
