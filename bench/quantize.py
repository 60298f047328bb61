"""Reduced precision for CPU inference, measured, not assumed.

int8: static QDQ quantizations of a model's Convs (per-channel int8 weights, calibrated on
generator pairs of the train split, never a split we score on), with int8 (S8S8) or uint8
(U8S8, the pairing onnxruntime's x86 kernels favour) activations, over every Conv or only the
Convs after the cost volume. For each: latency at 640x480 (rounds interleaved with the float
model, so load on the machine hits all alike) and EPE / bad-2 against the float model on the
synthetic test split and on the real validation pair, the criteria for
shipping one (faster, and at most +0.1 px EPE and +1 point bad-2 on both).

bf16 / fp16: whether onnxruntime's CPU provider here accepts and speeds up a Conv in that type
(one 64->64 3x3 Conv at 1/4 of 640x480).

``python -m bench.quantize [--model model_store/dbstereo-tiny] [--record] [--card]``: the
quantized copies go to runs/quantized/NAME-VARIANT, the numbers to runs/bench/quantize.json
(``--record``: bench/results) and, with ``--card``, into the model's card (``quantization``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from dbstereo.manifest import Manifest, sha256_of
from dbstereo.metrics import mean_metrics, stereo_metrics
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.views import prepare_views

from .common import add_record_flag, machine, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent
REALVAL = "middlebury:../shared/realval/middlebury"
# name -> (activation type, which Convs)
VARIANTS = {
    "int8-s8s8-all": ("QInt8", "all"),
    "int8-u8s8-all": ("QUInt8", "all"),
    "int8-u8s8-aggregation": ("QUInt8", "after-cost-volume"),
}
# "Faster" means at least 5 % faster than the float model in the interleaved rounds: smaller
# gains are inside this 2-core machine's run-to-run noise and would not survive a rerun.
BUDGET = {"epe_px": 0.1, "bad2_points": 1.0, "min_speedup": 1.05}


def generator_pairs(split: str, n: int, h: int, w: int, offset: int = 0):
    from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng

    return [generate_pair(pair_rng(split, offset + i), SceneSpec(h, w, 192)) for i in range(n)]


def convs_after_cost_volume(model_path: Path) -> set[str]:
    """Names of the Conv nodes downstream of the correlation's group means (ReduceMean): the
    aggregation and what follows it, not the feature trunk."""
    import onnx

    nodes = list(onnx.load(str(model_path)).graph.node)
    consumers = defaultdict(list)
    for n in nodes:
        for i in n.input:
            consumers[i].append(n)
    seen, stack = set(), [n for n in nodes if n.op_type == "ReduceMean"]
    while stack:
        n = stack.pop()
        if n.name in seen:
            continue
        seen.add(n.name)
        stack.extend(c for o in n.output for c in consumers[o])
    return {n.name for n in nodes if n.op_type == "Conv" and n.name in seen}


def quantize(model_dir: Path, out_dir: Path, pairs: list[dict], activation: str, scope: str, tag: str) -> Path:
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    man = OnnxStereo(model_dir).manifest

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
    exclude = []
    if scope == "after-cost-volume":
        keep = convs_after_cost_volume(pre)
        exclude = [n.name for n in onnx.load(str(pre)).graph.node if n.op_type == "Conv" and n.name not in keep]
    out = out_dir / "model.onnx"
    quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=getattr(QuantType, activation), weight_type=QuantType.QInt8,
                    op_types_to_quantize=["Conv"], nodes_to_exclude=exclude)
    pre.unlink()
    man.sha256 = sha256_of(out)
    man.version += f"-{tag}"
    man.write(out_dir / "model.json")
    return out_dir


def interleaved_ms(runners: dict[str, OnnxStereo], left, right, rounds: int) -> dict[str, float]:
    times: dict[str, list[float]] = {k: [] for k in runners}
    for r in runners.values():
        r.predict(left, right)
    for _ in range(rounds):
        for name, r in runners.items():
            t0 = time.perf_counter()
            r.predict(left, right)
            times[name].append(time.perf_counter() - t0)
    return {k: float(np.median(v) * 1000) for k, v in times.items()}


def scores(runners: dict[str, OnnxStereo], pairs: list[dict]) -> dict[str, dict[str, float]]:
    rows: dict[str, list[dict]] = {k: [] for k in runners}
    for p in pairs:
        for name, r in runners.items():
            rows[name].append(stereo_metrics(r.predict(p["left"], p["right"]), p["disparity"], 192, p["valid"]))
    return {k: {m: round(float(v[m]), 3) for m in ("epe", "bad2")} for k, v in
            ((k, mean_metrics(v)) for k, v in rows.items())}


def precision_probe(threads: int, rounds: int = 10) -> dict:
    """bf16 and fp16 for one Conv on this provider: valid at all, and how fast against fp32."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    shape = [1, 64, 120, 160]
    out: dict[str, object] = {"conv": "64->64 3x3 at 120x160 (1/4 of 640x480)", "threads": threads}
    rng = np.random.default_rng(0)
    for name, dt, npdt in (("fp32", TensorProto.FLOAT, np.float32), ("fp16", TensorProto.FLOAT16, np.float16),
                           ("bf16", TensorProto.BFLOAT16, np.uint16)):
        w = helper.make_tensor("w", dt, [64, 64, 3, 3], vals=(rng.standard_normal(64 * 64 * 9) * 0.05)
                               .astype(np.float32 if npdt is np.uint16 else npdt).astype(npdt).tobytes(), raw=True)
        graph = helper.make_graph([helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1])], "probe",
                                  [helper.make_tensor_value_info("x", dt, shape)],
                                  [helper.make_tensor_value_info("y", dt, shape)], [w])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        try:
            onnx.checker.check_model(model, full_check=True)
            sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - the refusal is the measurement
            out[name] = {"runs": False, "error": str(e).splitlines()[0][:200]}
            continue
        x = rng.random(shape).astype(npdt)
        sess.run(None, {"x": x})
        ts = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            sess.run(None, {"x": x})
            ts.append(time.perf_counter() - t0)
        out[name] = {"runs": True, "median_ms": round(float(np.median(ts) * 1000), 2)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_record_flag(ap)
    ap.add_argument("--model", default=str(ROOT / "model_store/dbstereo-tiny"))
    ap.add_argument("--calibration", type=int, default=16)
    ap.add_argument("--test-pairs", type=int, default=50, help="synthetic test pairs scored (384x768)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--card", action="store_true", help="record the result in the model's card")
    args = ap.parse_args()
    model_dir = Path(args.model)
    calibration = generator_pairs("train", args.calibration, 256, 512, offset=900_000)
    runners = {"fp32": OnnxStereo(model_dir, intra_threads=args.threads)}
    for name, (activation, scope) in VARIANTS.items():
        out_dir = ROOT / "runs/quantized" / f"{model_dir.name}-{name}"
        shutil.rmtree(out_dir, ignore_errors=True)
        runners[name] = OnnxStereo(quantize(model_dir, out_dir, calibration, activation, scope, name),
                                   intra_threads=args.threads)
    left, right = textured_pair(480, 640)
    latency = interleaved_ms(runners, left, right, args.rounds)
    from dbstereo.data.datasets import SyntheticSplit, parse_spec

    test = SyntheticSplit("test", args.test_pairs, 384, 768, 192)
    aloe = parse_spec(REALVAL, split="val", max_disparity=192)[0]
    data = {f"synthetic-test-{args.test_pairs}": [test[i] for i in range(len(test))],
            "aloe": [aloe[i] for i in range(len(aloe))]}
    quality = {k: scores(runners, v) for k, v in data.items()}
    variants = {}
    for name in runners:
        row = {"latency_ms": round(latency[name], 1), "speedup": round(latency["fp32"] / latency[name], 3)}
        for dname, q in quality.items():
            row[dname] = q[name] | {"epe_drift": round(q[name]["epe"] - q["fp32"]["epe"], 3),
                                    "bad2_drift": round(q[name]["bad2"] - q["fp32"]["bad2"], 3)}
        if name != "fp32":
            row["within_budget"] = row["speedup"] >= BUDGET["min_speedup"] and all(
                row[d]["epe_drift"] <= BUDGET["epe_px"] and row[d]["bad2_drift"] <= BUDGET["bad2_points"] for d in quality)
        variants[name] = row
    shipped = [k for k, v in variants.items() if v.get("within_budget")]
    default_model = args.model == str(ROOT / "model_store/dbstereo-tiny")
    command = "python -m bench.quantize" + ("" if default_model else f" --model {args.model}")
    result = {"model": model_dir.name, "machine": machine(), "command": command, "threads": args.threads,
              "calibration": f"{args.calibration} generator pairs of the train split (256x512)",
              "budget": BUDGET, "variants": variants, "precision_probe": precision_probe(args.threads),
              "verdict": (f"{shipped} meet the budget" if shipped else
                          "no reduced-precision variant is both faster and within the drift budget: the float model ships")}
    print(json.dumps(result, indent=1))
    print(f"wrote {write('quantize', result, args.record)}")
    if args.card:
        card = Manifest.read(model_dir / "model.json")
        card.quantization = {k: result[k] for k in ("command", "machine", "threads", "calibration", "budget",
                                                    "variants", "precision_probe", "verdict")}
        card.write(model_dir / "model.json")


if __name__ == "__main__":
    main()
