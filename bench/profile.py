"""Where a model's CPU time goes: onnxruntime's own profiler on one pair, kernel time summed by
op type, by the resolution a node's output has (full, 1/2, 1/4, ...), and the share of the
largest single nodes. ``python -m bench.profile [MODEL_DIR ...] [--bare]`` (default: every model
in model_store; ``--bare``: the stage-free network the CPU runtime runs around its native parts, both graphs
where it is two, the second on the volume the runtime builds); prints a table per model,
writes runs/bench/profile.json (``--record``: bench/results)."""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import defaultdict
from pathlib import Path

from dbstereo.runtime.views import prepare_views

from .common import add_record_flag, textured_pair, write

ROOT = Path(__file__).resolve().parent.parent


def profile(model_dir: Path, threads: int, runs: int, height: int, width: int, bare: bool = False) -> dict:
    """Every graph step of the network block, each on the feeds the pipeline gives it: the
    native implementation's graphs with ``bare`` (what the CPU runs around its native steps),
    else the graph implementation's."""
    from dbstereo.runtime.executor import StereoRuntime

    runtime = StereoRuntime(model_dir, intra_threads=threads, native=True if bare else False, wide_range=False)
    man = runtime.manifest
    left, right = textured_pair(height, width)
    lt, rt, _ = prepare_views(left, right, man.divisor, man.value_range)
    env = {"left": lt[None], "right": rt[None]}
    graphs = []
    for step, run in runtime.blocks["network"]:
        feeds = {k: env[v] for k, v in step.inputs.items()}
        if step.graph is not None:
            graphs.append((step.graph, feeds))
        for own, value in run(feeds).items():
            env[step.outputs.get(own, own)] = value
    by_op: dict[str, float] = defaultdict(float)
    by_node: dict[str, float] = defaultdict(float)
    by_scale: dict[str, float] = defaultdict(float)
    by_graph: dict[str, float] = {}
    for file, graph_feed in graphs:
        by_graph[file] = _kernel_times(model_dir / file, graph_feed, threads, runs, height, by_op, by_node, by_scale)
    total = sum(by_op.values()) or 1.0
    ops = sorted(by_op.items(), key=lambda kv: -kv[1])
    return {"model": model_dir.name, "version": man.version, "graph": " + ".join(f for f, _ in graphs),
            "size": [height, width], "threads": threads, "kernel_ms_per_run": total / runs / 1000,
            "by_graph_ms": {k: v / runs / 1000 for k, v in by_graph.items()},
            "by_resolution": {k: {"ms": v / runs / 1000, "share": v / total}
                              for k, v in sorted(by_scale.items(), key=lambda kv: -kv[1])},
            "by_op": {k: {"ms": v / runs / 1000, "share": v / total} for k, v in ops},
            "top_nodes": {k: v / total for k, v in sorted(by_node.items(), key=lambda kv: -kv[1])[:8]}}


def _kernel_times(path: Path, feed: dict, threads: int, runs: int, height: int, by_op: dict, by_node: dict,
                  by_scale: dict) -> float:
    """onnxruntime's profiler on one graph: ``runs`` runs after a warm-up, kernel time (us) added
    into the three tables by op, node and output resolution; returns the graph's total."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.enable_profiling = True
    opts.profile_file_prefix = str(Path(tempfile.mkdtemp()) / "ort")
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    for _ in range(runs + 1):  # the first run warms the arena and is not counted
        sess.run(None, feed)
    events = json.loads(Path(sess.end_profiling()).read_text())
    kernel = sorted((e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")),
                    key=lambda e: e["ts"])
    seen: dict[str, int] = defaultdict(int)
    total = 0.0
    for e in kernel:  # each node runs once per run: its first occurrence is the warm-up run
        node = e["name"].removesuffix("_kernel_time")
        seen[node] += 1
        if seen[node] == 1:
            continue
        by_op[e["args"].get("op_name", "?")] += e["dur"]
        by_node[f"{path.stem}:{node}"] += e["dur"]
        by_scale[_scale(e, height)] += e["dur"]
        total += e["dur"]
    return total


def _scale(event: dict, height: int) -> str:
    """The resolution of a node's first output, as a fraction of the input's ("1/4"), from the
    profiler's shape record; "other" for outputs without an image layout."""
    shapes = event["args"].get("output_type_shape") or [{}]
    dims = next(iter(shapes[0].values()), []) if shapes and shapes[0] else []
    rows = dims[2] if len(dims) == 4 else dims[1] if len(dims) == 3 else 0
    if rows <= 0 or height % rows and rows % height:
        return "other"
    return "full" if rows == height else f"1/{height // rows}" if rows < height else "other"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("models", nargs="*")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--bare", action="store_true", help="the stage-free graph (model.bare.onnx) instead of the full one")
    args = ap.parse_args()
    dirs = [Path(m) for m in args.models] or sorted(p.parent for p in (ROOT / "model_store").glob("*/model.json"))
    results = []
    for d in dirs:
        r = profile(d, args.threads, args.runs, args.height, args.width, args.bare)
        results.append(r)
        print(f"{r['model']} {r['version']} ({r['graph']}): {r['kernel_ms_per_run']:.1f} ms of kernels per run "
              f"({args.width}x{args.height}, {args.threads} threads)")
        for op, v in list(r["by_op"].items())[:10]:
            print(f"  {op:<22}{v['ms']:>8.1f} ms {100 * v['share']:>6.1f} %")
        print("  by output resolution: " + ", ".join(f"{k} {v['ms']:.1f} ms" for k, v in r["by_resolution"].items()))
        print("  by graph: " + ", ".join(f"{k} {v:.1f} ms" for k, v in r["by_graph_ms"].items()))
    print(f"wrote {write('profile', {'results': results}, args.record)}")


if __name__ == "__main__":
    main()
