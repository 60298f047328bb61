"""Disparity regression at 1/4 resolution.

``soft_argmin`` (training): the expected value over all D candidates, so every candidate gets a
gradient. ``mode_soft_argmin`` (inference): the expected value inside a window around the most
likely candidate. Where the distribution is bimodal (an object edge, a thin structure in front
of a background) the full expectation lands between the two surfaces, on neither; the windowed
one picks a surface. Both are plain tensor ops (ArgMax, Abs, Where, Exp, ReduceSum) in the ONNX graph.

``window_mass`` is the confidence: the share of the full distribution's probability inside that
window. A single sharp peak gives ~1; a flat or multi-modal distribution (no texture, occlusion,
repetition) gives little, because most of the mass lies elsewhere.
"""

from __future__ import annotations

import torch

from .layers import channel_softmax


def _candidates(logits: torch.Tensor) -> torch.Tensor:
    return torch.arange(logits.shape[1], dtype=logits.dtype, device=logits.device).view(1, -1, 1, 1)


def soft_argmin(logits: torch.Tensor) -> torch.Tensor:
    """(B, D, h, w) logits -> (B, 1, h, w) disparity in 1/4-resolution pixels."""
    prob = channel_softmax(logits)
    return (prob * _candidates(logits)).sum(dim=1, keepdim=True)


def mode_soft_argmin(logits: torch.Tensor, radius: int) -> torch.Tensor:
    """Like ``soft_argmin``, restricted to candidates within ``radius`` of the argmax."""
    return windowed_regression(logits, radius)[0]


def windowed_regression(logits: torch.Tensor, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(disparity, window_mass), each (B, 1, h, w): the expectation inside the window of
    ``radius`` around the argmax, and the full softmax's probability inside that window.
    One exp serves both: the windowed softmax is exp(x - max) * window / sum_window."""
    candidates = _candidates(logits)
    top = logits.max(dim=1, keepdim=True)
    mode = top.indices.to(logits.dtype)
    window = ((candidates - mode).abs() <= radius).to(logits.dtype)
    e = torch.exp(logits - top.values)
    inside = e * window
    mass_in = inside.sum(dim=1, keepdim=True)
    disparity = (inside * candidates).sum(dim=1, keepdim=True) / mass_in
    return disparity, mass_in / e.sum(dim=1, keepdim=True)
