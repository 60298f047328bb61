"""The group-wise correlation volume (net/cost_volume.py) as native CPU code (numba).

Why: in the graph the volume is one Slice, Mul and ReduceMean per candidate disparity (48) and a
Concat, each streaming a copy of the features through memory: about a fifth of tiny's network
time at 640x480 (`python -m bench.profile --bare` before this split). Here each output row is
summed over its group's channels while it stays in cache. The stage-free network is two graphs
on CPU: the first ends with the features this correlates, the second starts from the volume
(net/export.py's ``VolumeInputs`` and ``FromVolume``). The same numbers as the graph to float
rounding (sums in another order); tests/test_native_stage.py compares them.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from .native import RUN_LOCK, numba_module

# The first stage-free graph's outputs, in order (the manifest's stage_graph["outputs"]), and
# the second's inputs after the volume.
VOLUME_INPUTS = ("left_groups", "right_groups", "features_4", "features_8", "features_16")
AGGREGATION_INPUTS = ("volume", "features_4", "features_8", "features_16", "left")


def kernels() -> ModuleType:
    numba_module()  # the cache directory first: see native.numba_module
    from . import cost_volume_kernels

    return cost_volume_kernels


class CostVolume:
    """``__call__(left, right)``: (B, C, h, w) group-normalised features -> (B, G, D, h, w) float32."""

    def __init__(self, groups: int, candidates: int) -> None:
        self.groups, self.candidates = groups, candidates
        self.k = kernels()

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        b, c, h, w = left.shape
        if c % self.groups:
            raise ValueError(f"{c} feature channels do not split into {self.groups} groups")
        out = np.empty((b, self.groups, self.candidates, h, w), np.float32)
        with RUN_LOCK:
            for i in range(b):
                self.k.groupwise_correlation(np.ascontiguousarray(left[i], dtype=np.float32),
                                             np.ascontiguousarray(right[i], dtype=np.float32),
                                             self.groups, self.candidates, out[i])
        return out
