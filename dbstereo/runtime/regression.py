"""The 1/4-resolution windowed regression (net/regression.py's ``windowed_regression``) as
native CPU code (numba).

Why: in the graph the regression is about a dozen elementwise ops and reductions over the
(D, h, w) logits (Sub, Abs, LessOrEqual, Cast, Exp, Mul, three ReduceSums, Div, ArgMax,
ReduceMax), each writing a volume-sized intermediate: about 7 ms per 640x480 pair on 2 AVX2
cores (onnxruntime, that part of the graph alone), where one pass over the logits takes well
under one. The second stage-free graph (net/export.py's ``FromVolume``) ends with the logits;
this turns them into the 1/4 disparity and its confidence for the context upsampler. The same
numbers as the graph to float rounding (a polynomial exp, sums in another order):
tests/test_native_stage.py compares them.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from .native import RUN_LOCK, numba_module

# The second stage-free graph's outputs, in order, where it ends with the logits (the
# manifest's stage_graph["aggregation"]["outputs"]); context_upsampler.GRAPH_OUTPUTS is the
# older graph's, which regressed inside.
AGGREGATION_OUTPUTS = ("logits", "upsampler_features", "upsampler_image")


def kernels() -> ModuleType:
    numba_module()  # the cache directory first: see native.numba_module
    from . import regression_kernels

    return regression_kernels


class WindowedRegression:
    """``__call__(logits)``: (B, D, h, w) -> [disparity (B, h, w) in 1/4 pixels, confidence
    (B, h, w)]: the expectation within ``radius`` candidates of the most likely one, and the
    softmax's mass in that window."""

    def __init__(self, radius: int) -> None:
        if radius < 1:
            raise ValueError(f"a regression window of radius {radius}: at least 1")
        self.radius = int(radius)
        self.k = kernels()

    def __call__(self, logits: np.ndarray) -> list[np.ndarray]:
        b, _, h, w = logits.shape
        disp = np.empty((b, h, w), np.float32)
        conf = np.empty((b, h, w), np.float32)
        with RUN_LOCK:
            for i in range(b):
                self.k.windowed_regression(np.ascontiguousarray(logits[i], dtype=np.float32), self.radius,
                                           disp[i], conf[i])
        return [disp, conf]
