"""The cheaper feature head (config feature_head="separable") and its fit to a trained model's
head (dbstereo/training/distill_head.py), on the shipped tiny's weights."""

from __future__ import annotations

import pytest
import torch
from conftest import ROOT, one_phase_runner

from dbstereo.training.checkpoints import load_model_from_checkpoint
from dbstereo.training.config import DistillConfig
from dbstereo.training.distill_head import HEAD, distill, head_multiply_adds, student_from
from dbstereo.training.store_weights import load_store_weights

TINY = ROOT / "model_store" / "dbstereo-tiny"


def test_the_separable_head_keeps_every_other_weight_and_costs_a_fraction():
    teacher = load_store_weights(TINY)
    student = student_from(teacher, "separable").eval()
    assert student.cfg.feature_head == "separable" and teacher.cfg.feature_head == "dense"
    theirs = teacher.state_dict()
    for key, value in student.state_dict().items():
        if not key.startswith(HEAD):
            assert torch.equal(value, theirs[key]), key
    assert head_multiply_adds(student, 256, 320) * 5 < head_multiply_adds(teacher, 256, 320)
    # Initialised as the dense conv's response to a flat input: equal on a constant map.
    dense, light = teacher.features.up16, student.features.up16
    flat = torch.full((1, dense[0].in_channels, 8, 8), 0.3)
    with torch.no_grad():
        torch.testing.assert_close(light(flat)[..., 1:-1, 1:-1], dense(flat)[..., 1:-1, 1:-1], atol=1e-5, rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("logits_weight", [0.0, 1.0])
def test_the_fit_trains_the_head_only_and_its_checkpoint_loads(tmp_path, logits_weight):
    """Features only, or with the teacher's 1/4 distribution through its frozen aggregation:
    either way only the head's tensors move."""
    cfg = DistillConfig(teacher=str(TINY), data="synthetic", hard=0.0, steps=2, batch=1, crop="64x128",
                        out=str(tmp_path / "run"), threads=2, workers=0, ckpt_every=2, log_every=1,
                        logits_weight=logits_weight)
    last = distill(cfg, resume=False)
    assert last["step"] == 2 and last["loss"] > 0
    assert ("kl" in last) == (logits_weight > 0)
    model = load_model_from_checkpoint(tmp_path / "run" / "checkpoint.pt")
    start = student_from(load_store_weights(TINY), "separable").state_dict()
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, start[k])}
    assert changed and all(k.startswith(HEAD) for k in changed)


@pytest.mark.slow
def test_a_checkpoint_evaluates_as_its_export_would_run():
    """``dbstereo evaluate --model CKPT.pt --as-shipped`` (how the distilled heads were measured):
    the PyTorch network with the guided stage and no refinement, as the exported folder runs at one
    phase of its grid, in one pass."""
    from dbstereo.evaluate import evaluate

    kw = {"data": "synthetic", "count": 2, "height": 128, "width": 256, "max_disparity": 192, "threads": 2,
          "split": "val"}
    onnx = evaluate(one_phase_runner(TINY).predict_all, **kw)["summary"]["model"]["epe"]
    shipped = evaluate(TINY / "weights.pt", as_shipped=True, **kw)["summary"]["model"]
    assert abs(shipped["epe"] - onnx) < 0.02, (shipped["epe"], onnx)
    assert "as shipped" in shipped["name"]
