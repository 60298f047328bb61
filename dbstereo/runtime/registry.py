"""The native implementations a pipeline's steps may name, behind one call.

Each entry builds, from a step's ``params``, an object with fixed ``inputs`` and ``outputs``
names whose ``__call__(feeds)`` takes batched arrays by name and returns them by name: the
executor runs a native step and a graph step the same way. The kernels themselves live in their
own modules (one per implementation of a stage); this module only names them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np


class NativeStep(Protocol):
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class _CostVolume:
    inputs: tuple[str, ...] = ("left", "right")
    outputs: tuple[str, ...] = ("volume",)

    def __init__(self, groups: int, candidates: int) -> None:
        from .cost_volume import CostVolume

        self.run = CostVolume(int(groups), int(candidates))

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"volume": self.run(feeds["left"], feeds["right"])}


class _WindowedRegression:
    inputs: tuple[str, ...] = ("logits",)
    outputs: tuple[str, ...] = ("disparity", "confidence")

    def __init__(self, radius: int) -> None:
        from .regression import WindowedRegression

        self.run = WindowedRegression(int(radius))

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        disp, conf = self.run(feeds["logits"])
        return {"disparity": disp, "confidence": conf}


class _ContextUpsampler:
    inputs: tuple[str, ...] = ("disparity", "confidence", "features", "image")
    outputs: tuple[str, ...] = ("disparity", "confidence")

    def __init__(self) -> None:
        from .context_upsampler import ContextUpsampler

        self.run = ContextUpsampler()

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        disp, conf = self.run(feeds["disparity"], feeds["confidence"], feeds["features"], feeds["image"])
        return {"disparity": disp, "confidence": conf}


class _GuidedStage:
    inputs: tuple[str, ...] = ("disparity", "left", "right")
    outputs: tuple[str, ...] = ("disparity",)

    def __init__(self, **params: Any) -> None:
        from .guided_settings import StageSettings
        from .guided_stage import GuidedStage

        self.run = GuidedStage(StageSettings.from_params(params))

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        disp, left, right = feeds["disparity"], feeds["left"], feeds["right"]
        return {"disparity": np.stack([self.run(disp[i], left[i], right[i]) for i in range(left.shape[0])])}


NATIVE: dict[str, Callable[..., NativeStep]] = {
    "cost_volume": _CostVolume,
    "windowed_regression": _WindowedRegression,
    "context_upsampler": _ContextUpsampler,
    "guided_stage": _GuidedStage,
}


def build(name: str, params: dict[str, Any]) -> NativeStep:
    """The native implementation ``name`` with a step's ``params``; a clear error for an unknown
    name or a step whose wiring names other inputs (checked by the executor)."""
    if name not in NATIVE:
        raise ValueError(f"no native implementation {name!r} (have {sorted(NATIVE)})")
    return NATIVE[name](**params)


def supported() -> bool:
    """Whether native steps can run here (numba installed)."""
    from .native import available

    return available()
