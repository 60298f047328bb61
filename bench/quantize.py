"""int8 for CPU inference, measured, not assumed: a static QDQ quantization of a model's Convs
(per-channel weights, calibrated on generator pairs of the train split, never the test split)
and its latency and drift against the float model on the same pairs.
``python -m bench.quantize [--model model_store/dbstereo-tiny]``; writes the quantized copy to
runs/quantized/NAME (ship it only if it is faster and within the drift budget) and the numbers
to runs/bench/quantize.json (``--record``: bench/results)."""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from dbstereo.manifest import sha256_of
from dbstereo.onnx_runner import OnnxStereo, prepare_views

from .common import add_record_flag, machine, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent


def generator_pairs(split: str, n: int, h: int, w: int):
    from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng

    return [generate_pair(pair_rng(split, 900_000 + i), SceneSpec(h, w, 192)) for i in range(n)]


def quantize(model_dir: Path, out_dir: Path, pairs: list[dict]) -> Path:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    runner = OnnxStereo(model_dir)
    man = runner.manifest

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.feeds = iter([dict(zip(man.input_names, (lt[None], rt[None]), strict=True))
                               for lt, rt, _ in (prepare_views(p["left"], p["right"], man.divisor, man.value_range)
                                                 for p in pairs)])

        def get_next(self):
            return next(self.feeds, None)

    out_dir.mkdir(parents=True, exist_ok=True)
    pre = out_dir / "pre.onnx"
    quant_pre_process(str(model_dir / man.file), str(pre), skip_symbolic_shape=True)
    out = out_dir / "model.onnx"
    quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, op_types_to_quantize=["Conv"])
    pre.unlink()
    man.sha256 = sha256_of(out)
    man.version += "-int8"
    man.write(out_dir / "model.json")
    return out_dir


def median_ms(runner: OnnxStereo, left, right, repeats: int) -> float:
    runner.predict(left, right)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        runner.predict(left, right)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1000)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("--model", default=str(ROOT / "model_store/dbstereo-tiny"))
    ap.add_argument("--calibration", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    model_dir = Path(args.model)
    out_dir = ROOT / "runs/quantized" / model_dir.name
    shutil.rmtree(out_dir, ignore_errors=True)
    quantize(model_dir, out_dir, generator_pairs("train", args.calibration, 256, 512))
    fp32, int8 = OnnxStereo(model_dir, intra_threads=args.threads), OnnxStereo(out_dir, intra_threads=args.threads)
    left, right = textured_pair(480, 640)
    lat = {"fp32_ms": median_ms(fp32, left, right, args.repeats), "int8_ms": median_ms(int8, left, right, args.repeats)}
    drift = [float(np.abs(fp32.predict(p["left"], p["right"]) - int8.predict(p["left"], p["right"])).mean())
             for p in generator_pairs("val", 4, 384, 768)]
    result = {"model": model_dir.name, "machine": machine(), "latency_640x480": lat,
              "speedup": lat["fp32_ms"] / lat["int8_ms"], "mean_abs_drift_px": float(np.mean(drift)),
              "quantized": str(out_dir.relative_to(ROOT))}
    print(result)
    print(f"wrote {write('quantize', result, args.record)}")


if __name__ == "__main__":
    main()
