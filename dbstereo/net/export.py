"""ONNX export: a plain-tensor wrapper (left, right) -> disparity (B, H, W) and, where the variant
regresses in a window, confidence (B, H, W); one file, opset 18, dynamic batch/height/width, plus
the manifest the service reads."""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torch import nn

from ..manifest import CONFIDENCE_OUTPUT, Manifest, sha256_of
from ..runtime.pipeline import Pipeline, Step
from .model import DIVISOR, IMAGENET_MEAN, IMAGENET_STD, DBStereo, count_parameters

OPSET = 18
# The stage graph's output (an output may not share its input's name).
STAGE_OUTPUT = "refined"


def has_confidence(model: DBStereo) -> bool:
    return model.cfg.inference_radius > 0


class PlainOutputs(nn.Module):
    """What the graph computes: the final disparity, and the confidence where the variant has one
    (no dicts, no logits)."""

    def __init__(self, model: DBStereo) -> None:
        super().__init__()
        self.model = model

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        out = self.model(left, right)
        if "confidence" in out:
            return out["disp_final"], out["confidence"]
        return out["disp_final"]


class VolumeInputs(nn.Module):
    """The first stage-free graph for the native CPU runtime: the features the cost volume
    correlates and the aggregation's guides (``DBStereo.volume_inputs``); runtime/cost_volume.py
    builds the volume from them."""

    def __init__(self, model: DBStereo) -> None:
        super().__init__()
        self.model = model

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        return self.model.volume_inputs(left, right)


class FromVolume(nn.Module):
    """The second: from the cost volume to the context upsampler's parameter-free part
    (``DBStereo.upsampler_inputs``): the 1/4 logits, which runtime/regression.py regresses, and
    the parts runtime/context_upsampler.py turns into the full-resolution disparity and confidence."""

    def __init__(self, model: DBStereo) -> None:
        super().__init__()
        self.model = model

    def forward(self, volume: torch.Tensor, f4: torch.Tensor, f8: torch.Tensor, f16: torch.Tensor,
                left: torch.Tensor):
        return self.model.upsampler_inputs(volume, f4, f8, f16, left)


class StageOnly(nn.Module):
    """The full-resolution stage alone (the pipeline's ``stage`` block as a graph): disparity
    (B, H, W) and both views -> the refined disparity (B, H, W). No parameters."""

    def __init__(self, model: DBStereo) -> None:
        super().__init__()
        self.model = model

    def forward(self, disparity: torch.Tensor, left: torch.Tensor, right: torch.Tensor):
        m, d = self.model, disparity.unsqueeze(1)
        for stage in (m.propagation, m.search, m.matching):
            if stage is not None:
                d = stage(d, left, right)
        return d.squeeze(1)


def fold_without_rewrites(model) -> None:
    """torch.onnx's optimizer less its pattern rewrites, in place on an ``onnx_ir`` model:
    functions inlined, constants folded, unused nodes dropped, constants lifted, common
    subexpressions merged.

    Why, for the stage graphs: they are thousands of elementwise ops (the medians' sorting
    networks, the planes' warps) on which the rewrite rules match almost nothing (3,117 nodes
    without them, 3,107 with, the same outputs on a real pair), yet matching them took most of
    an export: tiny's stage graph in 76 s instead of 187 s on one thread (runs/probe, session
    2026-12-25), and ``export --from-store`` writes three. The network graphs keep the whole
    optimizer."""
    import onnx_ir as ir
    import onnx_ir.passes.common as common
    from onnxscript.optimizer import _constant_folding

    fold = ir.passes.PassManager([_constant_folding.FoldConstantsPass(
        shape_inference=True, input_size_limit=_constant_folding.DEFAULT_CONSTANT_FOLD_INPUT_SIZE_LIMIT,
        output_size_limit=_constant_folding.DEFAULT_CONSTANT_FOLD_OUTPUT_SIZE_LIMIT),
        common.RemoveUnusedNodesPass(), common.RemoveUnusedFunctionsPass(), common.RemoveUnusedOpsetsPass()],
        steps=2, early_stop=True)
    ir.passes.Sequential(
        common.InlinePass(), fold, common.RemoveUnusedNodesPass(),
        common.LiftConstantsToInitializersPass(lift_all_constants=True, size_limit=0),
        common.LiftSubgraphInitializersToMainGraphPass(), common.DeduplicateInitializersPass(),
        common.CommonSubexpressionEliminationPass(), common.OutputFixPass(), common.NameFixPass())(model)


def export_onnx(model: DBStereo, path: Path, sample_hw: tuple[int, int] = (256, 512), part: str = "full") -> float:
    """Write ``path``; returns the export wall time in seconds. ``part``: "full" (left, right ->
    disparity[, confidence], with whatever stages the model has), the native runtime's two
    stage-free graphs, "volume-inputs" (``VolumeInputs``) and "from-volume" (``FromVolume``), or
    "stage" (``StageOnly``: disparity, left, right -> refined)."""
    from torch.export import Dim

    from ..runtime.cost_volume import AGGREGATION_INPUTS, VOLUME_INPUTS
    from ..runtime.regression import AGGREGATION_OUTPUTS
    from .cost_volume import groupwise_correlation

    model = model.eval()
    h, w = sample_hw
    x = torch.rand(2, 3, h, w)
    batch = Dim("batch", min=1, max=64)
    hq = Dim("hq", min=2, max=256)
    wq = Dim("wq", min=2, max=256)
    spec = {0: batch, 2: DIVISOR * hq, 3: DIVISOR * wq}
    args: tuple = (x, x.clone())
    inputs, shapes = ["left", "right"], {"left": spec, "right": spec}
    if part == "full":
        wrapper: nn.Module = PlainOutputs(model)
        names = ["disparity", "confidence"] if has_confidence(model) else ["disparity"]
    elif part == "volume-inputs":
        wrapper, names = VolumeInputs(model), list(VOLUME_INPUTS)
    elif part == "from-volume":
        wrapper, names = FromVolume(model), list(AGGREGATION_OUTPUTS)
        with torch.no_grad():
            g_left, g_right, f4, f8, f16 = model.volume_inputs(x, x.clone())
            volume = groupwise_correlation(g_left, g_right, model.cfg.groups, model.cfg.num_candidates)
        args, inputs = (volume, f4, f8, f16, x), list(AGGREGATION_INPUTS)
        shapes = {"volume": {0: batch, 3: 8 * hq, 4: 8 * wq}, "f4": {0: batch, 2: 8 * hq, 3: 8 * wq},
                  "f8": {0: batch, 2: 4 * hq, 3: 4 * wq}, "f16": {0: batch, 2: 2 * hq, 3: 2 * wq}, "left": spec}
    elif part == "stage":
        wrapper, names = StageOnly(model), [STAGE_OUTPUT]
        disp = torch.rand(2, h, w) * 40.0
        args, inputs = (disp, x, x.clone()), ["disparity", "left", "right"]
        shapes = {"disparity": {0: batch, 1: DIVISOR * hq, 2: DIVISOR * wq}, "left": spec, "right": spec}
    else:
        raise ValueError(f"part is full, volume-inputs, from-volume or stage, not {part!r}")
    wrapper = wrapper.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with torch.no_grad():
        program = torch.onnx.export(
            wrapper,
            args,
            input_names=inputs,
            output_names=names,
            dynamic_shapes=shapes,
            opset_version=OPSET,
            dynamo=True,
            verbose=False,
            optimize=part != "stage",
        )
    assert program is not None  # dynamo=True always returns the program
    if part == "stage":
        fold_without_rewrites(program.model)
    program.save(str(path), external_data=False)
    import onnx

    from ..graph_rewrite import gather_indices_int32

    graph = onnx.load(str(path))
    if gather_indices_int32(graph):
        onnx.checker.check_model(graph)
        onnx.save(graph, str(path))
    return time.perf_counter() - t0


def build_manifest(
    model: DBStereo,
    onnx_path: Path,
    name: str,
    version: str,
    training: dict | None = None,
    metrics: dict | None = None,
) -> Manifest:
    cfg = model.cfg
    return Manifest(
        name=name,
        version=version,
        variant=cfg.name,
        file=onnx_path.name,
        sha256=sha256_of(onnx_path),
        opset=OPSET,
        parameters=count_parameters(model),
        divisor=DIVISOR,
        max_disparity=cfg.max_disparity,
        inputs=[
            {
                "name": n,
                "layout": "NCHW",
                "dtype": "float32",
                "color": "RGB",
                "value_range": [0.0, 1.0],
                "normalization": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD), "applied": "in_graph"},
            }
            for n in ("left", "right")
        ],
        output={"name": "disparity", "layout": "NHW", "dtype": "float32", "unit": "pixel"},
        confidence_output=dict(CONFIDENCE_OUTPUT) if has_confidence(model) else None,
        config=cfg.to_dict(),
        training=training or {"weights": "random-init"},
        metrics=metrics or {},
    )


def without_refinement(model: DBStereo) -> DBStereo:
    """The same weights with the refinement stage removed: ``disp_final`` becomes the context
    upsampler's output, which training supervises on its own (the ``up`` loss term)."""
    model.refinement = None
    model.cfg = model.cfg.with_overrides(refine_channels=0)
    return model


def with_stage_settings(model: DBStereo, **settings) -> DBStereo:
    """The same weights under other inference-only stage settings (config.GUIDED_MATCHING, a
    stage left out): the stages have no parameters, so the model is rebuilt and the state dict
    carried over."""
    rebuilt = DBStereo(model.cfg.with_overrides(**settings))
    rebuilt.load_state_dict(model.state_dict())
    rebuilt.network_view_sigma = model.network_view_sigma
    return rebuilt.train(model.training)


STAGE_GRAPH_FILE = "model.bare.onnx"
# The native runtime's second stage-free graph: from the cost volume on (_stage_free_jobs).
AGGREGATION_GRAPH_FILE = "model.aggregation.onnx"


def has_native_stage(model: DBStereo) -> bool:
    """Whether the model's full-resolution stage has a native runtime implementation
    (dbstereo/runtime/guided_stage.py), so its folder should carry the stage-free graph too."""
    from ..runtime.guided_settings import supports

    return supports(model.cfg.to_dict())


# One graph to write: (model, path, part) as export_onnx takes them.
GraphJob = tuple[DBStereo, Path, str]


def _stage_free_jobs(model: DBStereo, folder: Path) -> list[GraphJob]:
    """The network without its full-resolution stage, for the native runtime. Where the variant
    has a confidence, that network is two graphs, up to the cost volume's inputs and from the
    volume to the context upsampler's parameter-free part, with the 1/4 regression between them,
    all of which the native runtime does (runtime/cost_volume.py, runtime/regression.py,
    runtime/context_upsampler.py)."""
    bare = with_stage_settings(model, search_radius=0, propagation_steps=())
    if not has_confidence(model):
        return [(bare, folder / STAGE_GRAPH_FILE, "full")]
    return [(bare, folder / STAGE_GRAPH_FILE, "volume-inputs"), (bare, folder / AGGREGATION_GRAPH_FILE, "from-volume")]


def _stage_free_entry(model: DBStereo, folder: Path) -> dict:
    """The written stage-free graphs as a ``stage_graph`` entry (runtime/pipeline.py's
    from_stage_graph turns it into the native network block)."""
    from ..runtime.cost_volume import AGGREGATION_INPUTS, VOLUME_INPUTS
    from ..runtime.regression import AGGREGATION_OUTPUTS

    path = folder / STAGE_GRAPH_FILE
    entry = {"file": path.name, "sha256": sha256_of(path), "stage": model.cfg.full_res_matching,
             "implementation": "dbstereo.runtime.guided_stage"}
    if not has_confidence(model):
        return entry
    second = folder / AGGREGATION_GRAPH_FILE
    return {**entry, "outputs": list(VOLUME_INPUTS),
            "cost_volume": {"implementation": "dbstereo.runtime.cost_volume", "groups": model.cfg.groups,
                            "candidates": model.cfg.num_candidates},
            "aggregation": {"file": second.name, "sha256": sha256_of(second), "inputs": list(AGGREGATION_INPUTS),
                            "outputs": list(AGGREGATION_OUTPUTS)},
            "regression": {"implementation": "dbstereo.runtime.regression", "radius": model.cfg.inference_radius},
            "upsampler": "dbstereo.runtime.context_upsampler"}


def die_with_parent(parent: int) -> None:
    """A worker's initializer: on Linux, the kernel kills this process when the one that started
    it dies (PR_SET_PDEATHSIG), and it exits now if that already happened. Why: a killed export
    (a test's timeout, Ctrl-C twice, the OOM killer) left its spawned workers tracing on for
    minutes as orphans, holding a core each."""
    import os
    import signal
    import sys

    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:
        os._exit(1)


def _export_job(job: GraphJob) -> float:
    torch.set_num_threads(1)  # tracing is single-threaded; the sibling exports have the other cores
    model, path, part = job
    return export_onnx(model, path, part=part)


def export_graphs(jobs: list[GraphJob], workers: int | None = None) -> None:
    """Write every graph, several at a time in worker processes where there are cores: an export
    is single-threaded tracing (about a minute for the tiny network on 2 cores), so a pipeline's
    five graphs on two cores take about as long as three. ``workers`` defaults to the cores this
    process may use; 1 writes them here, one after the other."""
    import os

    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        for model, path, part in jobs:
            export_onnx(model, path, part=part)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # Slowest first (the networks), so that the short stage graphs fill the gaps at the end.
    ordered = sorted(jobs, key=lambda j: j[2] == "stage")
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
        list(pool.map(_export_job, ordered))


STAGE_FILE = "model.stage.onnx"
# The half_stage block's graph (runtime/pipeline.py): the stage with the wide-range pass's rounds.
HALF_STAGE_FILE = "model.stage-half.onnx"
# The deep_stage block's graph: the stage with the ``best`` profile's rounds (runtime/profiles.py).
DEEP_STAGE_FILE = "model.stage-deep.onnx"


def network_only(model: DBStereo) -> DBStereo:
    """The same weights without any full-resolution stage: what the pipeline's network block computes."""
    return with_stage_settings(model, search_radius=0, propagation_steps=())


def _stage_step(path: Path) -> list[Step]:
    return [Step(name="stage", graph=path.name, sha256=sha256_of(path),
                 inputs={"disparity": "disparity", "left": "left", "right": "right"}, outputs={STAGE_OUTPUT: "disparity"})]


def export_pipeline(model: DBStereo, folder: Path, network_file: str = "model.onnx",
                    half_rounds: int | None = None, workers: int | None = None,
                    deep_rounds: int | None = None) -> Pipeline:
    """Every graph of the model's pipeline into ``folder`` (``export_graphs``, ``workers`` at a
    time), and the pipeline (runtime/pipeline.py):

    - the network block's graph implementation, ``network_file`` (the network without its stage);
    - where the stage has a native implementation, the network's native implementation (the
      stage-free graphs of ``_stage_free_jobs`` with the native kernels between them) and the
      native stage;
    - where the model has a stage, its graph implementation (``StageOnly``, ``STAGE_FILE``);
    - with ``half_rounds``, a ``half_stage`` block: the same stage with that many propagation
      rounds, for the wide-range pass (natively and as ``HALF_STAGE_FILE``);
    - with ``deep_rounds``, a ``deep_stage`` block the same way (``DEEP_STAGE_FILE``), for the
      ``best`` profile.
    """
    from ..runtime.pipeline import Block, from_stage_graph, guided_stage_step

    if model.network_view_sigma > 0:  # the runtime smooths the views itself (the card's network_view_sigma)
        model = with_stage_settings(model)
        model.network_view_sigma = 0.0
    has_stage = any(s is not None for s in (model.propagation, model.search, model.matching))
    if (half_rounds is not None or deep_rounds is not None) and model.matching is None:
        raise ValueError("half_rounds, deep_rounds: only the guided stage has propagation rounds")
    path = folder / network_file
    native_stage = has_native_stage(model)
    jobs: list[GraphJob] = [(network_only(model), path, "full")]
    if has_stage:
        jobs.append((model, folder / STAGE_FILE, "stage"))
    # The half and deep stages' settings, once: their graphs and native steps both come from these.
    half = with_stage_settings(model, propagation_rounds=half_rounds) if half_rounds is not None else None
    deep = with_stage_settings(model, propagation_rounds=deep_rounds) if deep_rounds is not None else None
    if half is not None:
        jobs.append((half, folder / HALF_STAGE_FILE, "stage"))
    if deep is not None:
        jobs.append((deep, folder / DEEP_STAGE_FILE, "stage"))
    if native_stage:
        jobs += _stage_free_jobs(model, folder)
    export_graphs(jobs, workers)

    outputs = ["disparity", "confidence"] if has_confidence(model) else ["disparity"]
    network_graph = [Step(name="network", graph=path.name, sha256=sha256_of(path), inputs={"left": "left", "right": "right"},
                          outputs={n: n for n in outputs})]
    stage_graph = _stage_step(folder / STAGE_FILE) if has_stage else None
    half_graph = _stage_step(folder / HALF_STAGE_FILE) if half is not None else None
    deep_graph = _stage_step(folder / DEEP_STAGE_FILE) if deep is not None else None
    if native_stage:
        config = model.cfg.to_dict()
        native = from_stage_graph(_stage_free_entry(model, folder), config, path.name, sha256_of(path), outputs)
        stage = Block(native=native.stage.native if native.stage else None, graph=stage_graph)
        half_block, deep_block = (Block(native=[guided_stage_step(m.cfg.to_dict())], graph=graph) if m is not None else None
                                  for m, graph in ((half, half_graph), (deep, deep_graph)))
        return Pipeline(network=Block(native=native.network.native, graph=network_graph), stage=stage,
                        half_stage=half_block, deep_stage=deep_block)
    return Pipeline(network=Block(graph=network_graph), stage=Block(graph=stage_graph) if stage_graph else None,
                    half_stage=Block(graph=half_graph) if half_graph else None,
                    deep_stage=Block(graph=deep_graph) if deep_graph else None)
