"""The context upsampler's parameter-free part (net/upsampling.py) as native CPU code (numba).

Why: the network's last step at full resolution is arithmetic on nine planes (the feature
logits' pixel shuffle, their sum with the image logits, a softmax, the convex combination of
the 1/4 disparity's 3x3 neighbours, once for the disparity and once for the confidence), and
onnxruntime's CPU provider writes and reads every intermediate plane: about 11 % of tiny's
network time at 640x480 on one thread (DepthToSpace alone 13 ms; onnxruntime's profiler, as
``python -m bench.profile`` runs it, on the graph with the upsampler inside). Here one pass per
row keeps the nine planes in cache.

The stage-free network ends before this step (its second graph, ``model.aggregation.onnx``,
net/export.py's ``FromVolume``): it returns the 1/4 disparity and confidence and the two
learned logit parts. The same numbers as the graph to float rounding (a polynomial exp, the
weights' normalisation after the sums): tests/test_native_stage.py compares them.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from .native import RUN_LOCK, numba_module

# The stage-free network's outputs, in order (the manifest's stage_graph["aggregation"]["outputs"]).
GRAPH_OUTPUTS = ("disparity_quarter", "confidence_quarter", "upsampler_features", "upsampler_image")
# Parallel tasks per pair: whole 1/4 rows each, a few per core.
BANDS = 24


def kernels() -> ModuleType:
    numba_module()  # the cache directory first: see native.numba_module
    from . import upsampler_kernels

    return upsampler_kernels


class ContextUpsampler:
    """``__call__(disp4, conf4, from_features, from_image)``: the stage-free graph's outputs
    ((B, h, w) in 1/4 pixels, (B, h, w), (B, 144, h, w), (B, 9, 4h, 4w)) -> [disparity in
    full-resolution pixels, confidence], each (B, 4h, 4w) float32."""

    def __init__(self) -> None:
        self.k = kernels()

    def __call__(self, disp4: np.ndarray, conf4: np.ndarray, from_features: np.ndarray,
                 from_image: np.ndarray) -> list[np.ndarray]:
        b, h, w = disp4.shape
        disp = np.empty((b, 4 * h, 4 * w), np.float32)
        conf = np.empty((b, 4 * h, 4 * w), np.float32)
        with RUN_LOCK:
            for i in range(b):
                self.k.convex_upsample(np.ascontiguousarray(disp4[i] * np.float32(4.0), dtype=np.float32),
                                       np.ascontiguousarray(conf4[i], dtype=np.float32),
                                       np.ascontiguousarray(from_features[i], dtype=np.float32),
                                       np.ascontiguousarray(from_image[i], dtype=np.float32),
                                       min(BANDS, h), disp[i], conf[i])
        return [disp, conf]
