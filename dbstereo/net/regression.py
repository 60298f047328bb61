"""Disparity regression at 1/4 resolution.

``soft_argmin`` (training): the expected value over all D candidates, so every candidate gets a
gradient. ``mode_soft_argmin`` (inference): the expected value inside a window around the most
likely candidate. Where the distribution is bimodal (an object edge, a thin structure in front
of a background) the full expectation lands between the two surfaces, on neither; the windowed
one picks a surface. Both are plain tensor ops (ArgMax, Abs, Where, Softmax) in the ONNX graph.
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
    candidates = _candidates(logits)
    mode = logits.argmax(dim=1, keepdim=True).to(logits.dtype)
    window = (candidates - mode).abs() <= radius
    masked = torch.where(window, logits, torch.full_like(logits, -1e4))
    prob = channel_softmax(masked)
    return (prob * candidates).sum(dim=1, keepdim=True)
