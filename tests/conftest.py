"""Shared fixtures: a random-init tiny export with spread weights, built once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def spread_weights(model, seed: int = 0):
    """Randomise BatchNorm statistics and affine terms so outputs vary across the image:
    a fresh init gives a near-constant disparity map, which would make parity vacuous."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.2)
                m.running_var.copy_(torch.rand(n, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.2)
        head = model.aggregation.head
        head.weight.mul_(8.0)
    return model.eval()


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory):
    """(torch model, model directory) of a random-init tiny export with spread weights."""
    import torch

    from dbstereo.export import build_manifest, export_onnx
    from dbstereo.model import DBStereo

    torch.manual_seed(0)
    model = spread_weights(DBStereo("tiny"))
    out = tmp_path_factory.mktemp("tiny-export")
    export_onnx(model, out / "model.onnx")
    build_manifest(model, out / "model.onnx", "dbstereo-test", "0.0.0").write(out / "model.json")
    return model, out
