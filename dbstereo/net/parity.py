"""Weights with spread for export parity checks: a fresh init gives a near-constant disparity
map, so an ONNX-vs-PyTorch comparison on it proves nothing (shared/DESIGN.md section 2, outside this repo)."""

from __future__ import annotations

import torch

from .model import DBStereo


def spread_weights(model: DBStereo, seed: int = 0) -> DBStereo:
    """Randomise BatchNorm statistics and affine terms, sharpen the disparity head and give the
    refinement's zero-initialised head weights (else that stage would add exactly nothing and
    go untested), so the output varies across the image. Returns the model in eval mode."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.2)
                m.running_var.copy_(torch.rand(n, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.2)
        model.aggregation.head.weight.mul_(8.0)
        if model.refinement is not None:
            head = model.refinement.head
            head.weight.copy_(torch.randn(head.weight.shape, generator=g) * 0.05)
    return model.eval()
