"""The runtime contract, torch-free, used by the service, evaluate and the benches alike:
``prepare_views`` turns images into the model's inputs (float RGB in the manifest's value
range, replicate-padded to the divisor), ``open_verified`` opens a graph (sha256 and graph
checked against its manifest), ``StereoRuntime`` runs batches (the full graph, or on CPU the
stage-free graph and the native stage: ``native_stage_for``), ``OnnxStereo`` one pair."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .manifest import Manifest
from .runtime.wide_range import WideRange, downsample_views, merge


def to_float_rgb(img: np.ndarray) -> np.ndarray:
    """(H, W), (H, W, 1|3|4) uint8/uint16/float -> (3, H, W) float32 in [0, 1] (RGB order kept)."""
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise ValueError(f"unsupported image shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16) and not np.issubdtype(img.dtype, np.floating):
        raise ValueError(f"unsupported image dtype {img.dtype}")
    img = img[..., :3] if img.shape[2] == 4 else img
    chw = np.transpose(img, (2, 0, 1)).astype(np.float32)
    if img.dtype == np.uint16:
        # 65535 = 257 * 255: divided by 257 first (exact for an 8-bit value scaled by 257), a
        # 16-bit image gives the very floats of the 8-bit image it was made from, and so the
        # same answer (one ulp of difference can flip a near tie in the full-resolution stage).
        chw /= np.float32(257.0)
    if not np.issubdtype(img.dtype, np.floating):
        chw *= np.float32(1.0 / 255.0)
    if chw.shape[0] == 1:
        chw = np.repeat(chw, 3, axis=0)
    return np.ascontiguousarray(chw)


def padded_size(height: int, width: int, divisor: int) -> tuple[int, int]:
    """Next multiples of the divisor, and at least two of them (the export's smallest shape)."""
    return max(2 * divisor, -(-height // divisor) * divisor), max(2 * divisor, -(-width // divisor) * divisor)


def pad_to(chw: np.ndarray, height: int, width: int) -> np.ndarray:
    """Replicate-pad (C, h, w) at the bottom and right to (C, height, width)."""
    _, h, w = chw.shape
    if (h, w) == (height, width):
        return chw
    return np.pad(chw, ((0, 0), (0, height - h), (0, width - w)), mode="edge")


def prepare_views(left: np.ndarray, right: np.ndarray, divisor: int, value_range: tuple[float, float] = (0.0, 1.0)
                  ) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(left, right) images -> (3, H', W') float32 inputs padded to the divisor, and the (h, w)
    to crop the answer back to."""
    lt, rt = to_float_rgb(left), to_float_rgb(right)
    if lt.shape != rt.shape:
        raise ValueError(f"left {lt.shape[1:]} and right {rt.shape[1:]} differ")
    lo, hi = value_range
    if (lo, hi) != (0.0, 1.0):
        lt, rt = lt * np.float32(hi - lo) + np.float32(lo), rt * np.float32(hi - lo) + np.float32(lo)
    h, w = lt.shape[1:]
    ph, pw = padded_size(h, w, divisor)
    return pad_to(lt, ph, pw), pad_to(rt, ph, pw), (h, w)


def open_verified(model_dir: str | Path, providers: list | None = None, intra_threads: int = 0,
                  bare: bool = False):
    """(manifest, onnxruntime session) of a model folder, after checking that the file is the one
    the manifest describes (sha256) and that the graph has the manifest's inputs and output.
    ``bare``: the network without its full-resolution stage (``manifest.stage_graph``)."""
    from .manifest import sha256_of

    model_dir = Path(model_dir)
    manifest = Manifest.read(model_dir / "model.json")
    if bare and manifest.stage_graph is None:
        raise ValueError(f"{model_dir.name}: the manifest names no stage-free graph")
    file, want = ((manifest.stage_graph["file"], manifest.stage_graph["sha256"]) if bare and manifest.stage_graph
                  else (manifest.file, manifest.sha256))
    # Every graph the manifest names is checked, the one that runs and the other: a folder with a
    # damaged file is refused whichever runtime would have been chosen.
    files = {manifest.file: manifest.sha256}
    if manifest.stage_graph is not None:
        files[manifest.stage_graph["file"]] = manifest.stage_graph["sha256"]
        second = manifest.stage_graph.get("aggregation")
        if second is not None:
            files[second["file"]] = second["sha256"]
    for name, expected in files.items():
        digest = sha256_of(model_dir / name)
        if digest != expected:
            raise ValueError(f"{name}: sha256 {digest[:12]}... does not match the manifest's {expected[:12]}...")
    onnx_path = model_dir / file
    assert files[file] == want
    session = make_session(onnx_path, providers, intra_threads)
    names = [i.name for i in session.get_inputs()]
    if names != manifest.input_names:
        raise ValueError(f"graph inputs {names} differ from the manifest's {manifest.input_names}")
    outs = [o.name for o in session.get_outputs()]
    for name in graph_outputs(manifest, bare):
        if name not in outs:
            raise ValueError(f"graph has no output {name!r} (has {outs})")
    return manifest, session


def batch_splits(providers_active: list[str]) -> bool:
    """Whether a batch runs one pair per ``session.run``: on the CPU provider, always.

    onnxruntime's CPU kernels block their loops by the whole tensor's shape, so a pair batched with
    others is computed with other float rounding (about 1e-7 px) than alone, and the full-resolution
    stage's discrete choices (argmin over hypotheses, its margins) turn that into whole-pixel jumps
    at near-tie pixels: 0.4-1.4 % of pixels off by over 1e-3 px on an AVX2 machine. One pair per
    run makes a pair's answer bit-identical whatever shares its batch, and costs nothing on CPU,
    where a batch of B takes B times one pair (DESIGN §7). GPU providers run the batch whole."""
    return not providers_active or providers_active[0] == "CPUExecutionProvider"


def graph_outputs(manifest: Manifest, bare: bool) -> list[str]:
    """The outputs a folder's graph is run for: the manifest's (disparity first), or, for a
    stage-free graph that ends early (before the cost volume, or before the context upsampler's
    parameter-free part), the ones its ``stage_graph`` entry lists."""
    if bare and manifest.stage_graph is not None and "outputs" in manifest.stage_graph:
        return list(manifest.stage_graph["outputs"])
    return manifest.output_names


def run_batch(session, manifest: Manifest, left: np.ndarray, right: np.ndarray, run_options=None,
              split: bool = True, outputs: list[str] | None = None) -> list[np.ndarray]:
    """(B, 3, H, W) float32 pairs -> the graph's ``outputs`` (by default the manifest's, each
    (B, H, W) float32).

    ``split``: one pair per ``session.run`` (see ``batch_splits``). ``run_options`` is shared by
    every run, so setting its ``terminate`` from another thread stops the rest of the batch too."""
    names = manifest.input_names
    return run_feeds(session, {names[0]: left, names[1]: right}, outputs or manifest.output_names, run_options, split)


def run_feeds(session, feeds: dict[str, np.ndarray], outputs: list[str], run_options=None,
              split: bool = True) -> list[np.ndarray]:
    """Any graph's ``outputs`` for batched ``feeds`` (batch first): the whole batch in one
    ``session.run``, or with ``split`` one pair per run, concatenated (``batch_splits``)."""
    batch = next(iter(feeds.values())).shape[0]
    if not split or batch == 1:
        return list(session.run(outputs, feeds, run_options))
    per_pair = [session.run(outputs, {n: f[i : i + 1] for n, f in feeds.items()}, run_options) for i in range(batch)]
    return [np.concatenate([p[k] for p in per_pair]) for k in range(len(outputs))]


def make_session(path: str | Path, providers: list | None = None, intra_threads: int = 0):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # onnxruntime's pool threads spin for a while after each parallel section; beside the
    # service's codec threads (decode, encode) and the native stage's threads on the same cores,
    # that spinning takes the CPU those need. They sleep instead.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=opts, providers=providers or ["CPUExecutionProvider"])


def native_stage_for(manifest: Manifest, providers: list | None):
    """The native full-resolution stage this model runs after its stage-free graph, or None (the
    full graph then runs, stage inside): native on the CPU provider, where the graph's stage is
    bound by memory traffic; GPU providers (CUDA, TensorRT) run the full graph, on which the
    stage's elementwise ops are cheap. None too where the folder has no stage-free graph, the
    stage's settings are not implemented natively, or numba is not installed."""
    first = providers[0] if providers else "CPUExecutionProvider"
    first = first[0] if isinstance(first, tuple) else first
    if manifest.stage_graph is None or first != "CPUExecutionProvider":
        return None
    from .runtime.guided_stage import GuidedStage, StageSettings, supports
    from .runtime.native import available

    if manifest.stage_graph.get("stage") != "guided" or not supports(manifest.config) or not available():
        return None
    return GuidedStage(StageSettings.from_config(manifest.config))


class StereoRuntime:
    """One model folder ready to run batches: the graph onnxruntime runs and, on the CPU
    provider, the native full-resolution stage after it (``native_stage_for``). The one way the
    service, ``dbstereo evaluate`` and the benches run a model."""

    def __init__(self, model_dir: str | Path, providers: list | None = None, intra_threads: int = 0,
                 native: bool | None = None, wide_range: bool = True) -> None:
        model_dir = Path(model_dir)
        if model_dir.suffix == ".onnx":
            model_dir = model_dir.parent
        manifest = Manifest.read(model_dir / "model.json")
        self.stage = native_stage_for(manifest, providers) if native is not False else None
        if native and self.stage is None:
            raise ValueError(f"{model_dir.name}: no native stage for these providers and this model")
        self.manifest, self.session = open_verified(model_dir, providers, intra_threads, bare=self.stage is not None)
        # The manifest's wide-range pass (runtime/wide_range.py), unless the caller turns it off.
        self.wide_range = (WideRange.from_manifest(manifest.wide_range)
                           if wide_range and manifest.wide_range is not None else None)
        # With the native stage the stage-free network may end early: in two graphs with the
        # cost volume natively between them (runtime/cost_volume.py), and before the context
        # upsampler's parameter-free part, which then runs natively too (runtime/context_upsampler.py).
        self.outputs = graph_outputs(self.manifest, bare=self.stage is not None)
        self.upsampler = self.volume = self.aggregation = self.regression = None
        self.aggregation_io: tuple[list[str], list[str]] = ([], [])
        if self.stage is not None:
            from .runtime.native import set_threads

            set_threads(intra_threads)
            second = self.manifest.stage_graph.get("aggregation") if self.manifest.stage_graph else None
            if second is not None:  # the folder's files were verified above
                from .runtime.cost_volume import CostVolume

                cv = self.manifest.stage_graph["cost_volume"]
                self.volume = CostVolume(int(cv["groups"]), int(cv["candidates"]))
                self.aggregation = make_session(model_dir / second["file"], providers, intra_threads)
                self.aggregation_io = (list(second["inputs"]), list(second["outputs"]))
                have = ([i.name for i in self.aggregation.get_inputs()], [o.name for o in self.aggregation.get_outputs()])
                if have != self.aggregation_io:
                    raise ValueError(f"{second['file']}: inputs/outputs {have} differ from the manifest's")
                if "regression" in self.manifest.stage_graph:  # the graph ends with the 1/4 logits
                    from .runtime.regression import WindowedRegression

                    self.regression = WindowedRegression(int(self.manifest.stage_graph["regression"]["radius"]))
            network_outputs = self.aggregation_io[1] if second is not None else self.outputs
            if network_outputs != self.manifest.output_names:
                from .runtime.context_upsampler import ContextUpsampler

                self.upsampler = ContextUpsampler()

    @property
    def implementation(self) -> str:
        """Where the full-resolution stage runs: "native" (numba, after the stage-free graph) or "graph"."""
        return "native" if self.stage is not None else "graph"

    def run(self, left: np.ndarray, right: np.ndarray, run_options=None, split: bool | None = None) -> list[np.ndarray]:
        """(B, 3, H, W) float32 padded views -> the manifest's outputs, each (B, H, W) float32:
        the network and its stage, then, where the manifest has one, the wide-range pass merged in.

        With the native stage, the full pass's network answer is merged with the refined half
        pass and the stage runs once, on the merged map; with the stage inside the graph (GPU
        providers), each pass comes refined and the merge is last (why: runtime/wide_range.py)."""
        split = batch_splits(self.session.get_providers()) if split is None else split
        if self.wide_range is None:
            return self._pass(left, right, run_options, split)
        outs = self.network(left, right, run_options, split)
        h, w = left.shape[2] // 2, left.shape[3] // 2
        ph, pw = padded_size(h, w, self.manifest.divisor)
        small = [np.stack([pad_to(v, ph, pw) for v in downsample_views(views)]) for views in (left, right)]
        half_pass = self._pass if self.wide_range.refine_half else self.network
        half = [o[:, :h, :w] for o in half_pass(small[0], small[1], run_options, split)]
        merged = merge(outs, half, self.wide_range)
        if self.stage is not None:
            merged[0] = self._refine(merged[0], left, right)
        return merged

    def network(self, left: np.ndarray, right: np.ndarray, run_options=None, split: bool = True) -> list[np.ndarray]:
        """The network's [disparity, confidence?] before the full-resolution stage (with the
        native stage) or after it (the full graph), each (B, H, W) float32."""
        outs = self.graphs(left, right, run_options, split)
        return self.upsampler(*outs) if self.upsampler is not None else outs

    def graphs(self, left: np.ndarray, right: np.ndarray, run_options=None, split: bool = True) -> list[np.ndarray]:
        """What the graphs give before the native context upsampler (where the folder has one):
        the stage-free graph's outputs, or, where the network is two graphs, the cost volume
        built natively from the first's outputs, the second run on it and, where that ends
        with the 1/4 logits, their native regression (context_upsampler.GRAPH_OUTPUTS either way)."""
        outs = run_batch(self.session, self.manifest, left, right, run_options, split=split, outputs=self.outputs)
        if self.aggregation is None:
            return outs
        assert self.volume is not None
        g_left, g_right, *guides = outs
        names, wanted = self.aggregation_io
        feeds = dict(zip(names, [self.volume(g_left, g_right), *guides, left], strict=True))
        outs = run_feeds(self.aggregation, feeds, wanted, run_options, split)
        return [*self.regression(outs[0]), *outs[1:]] if self.regression is not None else outs

    def _pass(self, left: np.ndarray, right: np.ndarray, run_options, split: bool) -> list[np.ndarray]:
        outs = self.network(left, right, run_options, split)
        if self.stage is not None:
            outs[0] = self._refine(outs[0], left, right)
        return outs

    def _refine(self, disp: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        assert self.stage is not None
        return np.stack([self.stage(disp[i], left[i], right[i]) for i in range(left.shape[0])])


class OnnxStereo(StereoRuntime):
    """A model directory (model.onnx + model.json) ready to predict one pair at a time."""

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """left, right: (H, W[, C]) images -> (H, W) float32 disparity in pixels."""
        return self.predict_all(left, right)[0]

    def predict_all(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(disparity, confidence or None), each (H, W) float32."""
        lt, rt, (h, w) = prepare_views(left, right, self.manifest.divisor, self.manifest.value_range)
        outs = self.run(lt[None], rt[None])
        disp = outs[0][0, :h, :w]
        return disp, (outs[1][0, :h, :w] if len(outs) > 1 else None)
