"""onnxruntime sessions for a pipeline's graph steps: how they are opened, checked and run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..manifest import sha256_of


def make_session(path: str | Path, providers: list | None = None, intra_threads: int = 0):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # onnxruntime's pool threads spin for a while after each parallel section; beside the
    # service's codec threads (decode, encode) and the native kernels' threads on the same
    # cores, that spinning takes the CPU those need. They sleep instead.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=opts, providers=providers or ["CPUExecutionProvider"])


def verify_files(model_dir: Path, files: dict[str, str]) -> None:
    """Every graph a manifest names, the ones that will run and the others, is the file it
    describes (sha256): a folder with a damaged file is refused whichever implementation runs."""
    for name, expected in files.items():
        path = model_dir / name
        if not path.exists():
            raise ValueError(f"{name}: the manifest names it and the folder lacks it")
        digest = sha256_of(path)
        if digest != expected:
            raise ValueError(f"{name}: sha256 {digest[:12]}... does not match the manifest's {expected[:12]}...")


def check_io(session, file: str, inputs: list[str], outputs: list[str]) -> None:
    """The graph has exactly the step's inputs and at least its outputs."""
    have_in = [i.name for i in session.get_inputs()]
    have_out = [o.name for o in session.get_outputs()]
    if sorted(have_in) != sorted(inputs):
        raise ValueError(f"{file}: graph inputs {have_in} differ from the manifest's {inputs}")
    missing = [n for n in outputs if n not in have_out]
    if missing:
        raise ValueError(f"{file}: graph has no output {missing[0]!r} (has {have_out})")


def batch_splits(providers_active: list[str]) -> bool:
    """Whether a batch runs one pair per ``session.run``: on the CPU provider, always.

    onnxruntime's CPU kernels block their loops by the whole tensor's shape, so a pair batched with
    others is computed with other float rounding (about 1e-7 px) than alone, and the full-resolution
    stage's discrete choices (argmin over hypotheses, its margins) turn that into whole-pixel jumps
    at near-tie pixels: 0.4-1.4 % of pixels off by over 1e-3 px on an AVX2 machine. One pair per
    run makes a pair's answer bit-identical whatever shares its batch, and costs nothing on CPU,
    where a batch of B takes B times one pair. GPU providers run the batch whole."""
    return not providers_active or providers_active[0] == "CPUExecutionProvider"


def run_feeds(session, feeds: dict[str, np.ndarray], outputs: list[str], run_options=None,
              split: bool = True) -> list[np.ndarray]:
    """A graph's ``outputs`` for batched ``feeds`` (batch first): the whole batch in one
    ``session.run``, or with ``split`` one pair per run, concatenated (``batch_splits``).
    ``run_options`` is shared by every run, so setting its ``terminate`` from another thread
    stops the rest of the batch too."""
    batch = next(iter(feeds.values())).shape[0]
    if not split or batch == 1:
        return list(session.run(outputs, feeds, run_options))
    per_pair = [session.run(outputs, {n: f[i : i + 1] for n, f in feeds.items()}, run_options) for i in range(batch)]
    return [np.concatenate([p[k] for p in per_pair]) for k in range(len(outputs))]
