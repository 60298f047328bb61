"""Soft-argmin regression: softmax over the D candidates, expected value at 1/4 resolution."""

from __future__ import annotations

import torch


def soft_argmin(logits: torch.Tensor) -> torch.Tensor:
    """(B, D, h, w) logits -> (B, 1, h, w) disparity in 1/4-resolution pixels."""
    prob = torch.softmax(logits, dim=1)
    candidates = torch.arange(logits.shape[1], dtype=logits.dtype, device=logits.device)
    return (prob * candidates.view(1, -1, 1, 1)).sum(dim=1, keepdim=True)
