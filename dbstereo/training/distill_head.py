"""A cheaper feature head for a trained model, fitted to that model's own head (distillation).

Why: on the CPU the upsampling path's 3x3 fusion convs are 39 % of tiny's first graph's
multiply-adds (1.9 of 4.9 G at 640x480, both views), more than the pretrained trunk's 1/2 and
1/4 stages. Depthwise-separable ones cost 5-7x less; retraining the whole network for them
would take the CPU days. The trunk is unchanged and frozen, so the new head only has to learn
a local regression: given the trunk's maps, reproduce the old head's F4, F8 and F16 (and, at
1/4, the directions the cost volume correlates). Every other weight is the teacher's; a short
end-to-end phase (``dbstereo train --init`` on the result) can follow.

With ``logits_weight`` the fit also asks for the teacher's 1/4 disparity distribution (a KL
divergence per 1/4 pixel) through the student's cost volume and the teacher's own aggregation,
frozen (BatchNorm statistics too): the head learns the features that aggregation reads best.
(Training the aggregation as well, its BatchNorm on batches of generated crops, cost Aloe's
bad-2 a point; so did a ground-truth phase on the generated scenes.)

Initialisation: each separable conv starts as the dense one's response to a flat input (the
pointwise weight is the sum of the dense kernel's taps, the depthwise one the identity), its
BatchNorm the dense one's: the student starts at the teacher's answer on smooth features.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from ..net.layers import ConvBNAct, SeparableConvBNAct
from ..net.model import DBStereo
from .checkpoints import save_atomic
from .config import DistillConfig, parse_crop_schedule
from .trainer import StepSampler, TrainStream

HEAD = "features.up"  # the upsampling path's parameters: up16, up8, up4


def student_from(teacher: DBStereo, head: str) -> DBStereo:
    """The teacher's network with a ``head`` feature head: every other weight copied, the head
    initialised from the teacher's (module docstring)."""
    student = DBStereo(teacher.cfg.with_overrides(feature_head=head))
    own = student.state_dict()
    student.load_state_dict({k: v for k, v in teacher.state_dict().items() if not k.startswith(HEAD) and k in own},
                            strict=False)
    dense = [m for m in teacher.features.modules() if isinstance(m, ConvBNAct)
             and not any(m is b for b in teacher.features.backbone.modules())]
    light = [m for m in student.features.modules() if isinstance(m, SeparableConvBNAct)]
    if len(dense) == len(light):
        with torch.no_grad():
            for d, s in zip(dense, light, strict=True):
                dw, dbn, pw, pbn = s[0], s[1], s[2], s[3]
                dw.weight.zero_()
                dw.weight[:, 0, 1, 1] = 1.0
                pw.weight.copy_(d[0].weight.sum(dim=(2, 3), keepdim=True))
                pbn.load_state_dict(d[1].state_dict())
                dbn.reset_parameters()
                dbn.reset_running_stats()
    return student


def feature_loss(student: tuple[torch.Tensor, ...], teacher: tuple[torch.Tensor, ...], groups: int,
                 cosine_weight: float) -> dict[str, torch.Tensor]:
    """Sum over scales of the squared error over the teacher's mean per-channel variance, plus
    ``cosine_weight`` x (1 - the mean cosine of F4's groups)."""
    terms = {}
    for name, s, t in zip(("f4", "f8", "f16"), student, teacher, strict=True):
        terms[name] = F.mse_loss(s, t) / t.var(dim=(0, 2, 3)).mean().clamp_min(1e-6)
    b, c, h, w = student[0].shape
    cos = F.cosine_similarity(student[0].view(b, groups, c // groups, h, w),
                              teacher[0].view(b, groups, c // groups, h, w), dim=2, eps=1e-6)
    terms["cosine"] = 1.0 - cos.mean()
    terms["loss"] = terms["f4"] + terms["f8"] + terms["f16"] + cosine_weight * terms["cosine"]
    return terms


def distill(cfg: DistillConfig, resume: bool = True, time_limit_s: float = 0.0) -> dict:
    """Run (or resume from ``out/checkpoint.pt``) the head's fit; the checkpoint is the
    trainer's format (``dbstereo export --checkpoint``, ``train --init``)."""
    from .store_weights import load_store_weights

    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)
    teacher = load_store_weights(cfg.teacher).eval()
    student = student_from(teacher, cfg.head)
    if cfg.init:
        student.load_state_dict(torch.load(cfg.init, map_location="cpu", weights_only=False)["model"])
    params = [p for n, p in student.named_parameters() if n.startswith(HEAD)]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.05,
                                                anneal_strategy="cos", div_factor=10.0, final_div_factor=100.0)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    start, elapsed0 = 0, 0.0
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        student.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start, elapsed0 = int(state["step"]), float(state["elapsed_s"])
    stream = TrainStream(cfg.data, parse_crop_schedule(cfg.crop), cfg.batch, teacher.cfg.max_disparity, cfg.seed,
                         realistic=True, hard=cfg.hard)
    loader = DataLoader(stream, batch_size=cfg.batch, sampler=StepSampler(start, cfg.steps, cfg.batch, 0, 1),
                        num_workers=cfg.workers, prefetch_factor=4 if cfg.workers else None)

    def save(step: int, elapsed: float) -> None:
        save_atomic({"model": student.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                     "step": step, "config": student.cfg.to_dict(), "elapsed_s": elapsed,
                     "train_config": {"distill_head": asdict(cfg), "init": cfg.init}}, ckpt_path)

    student.eval()
    for m in [m for n, m in student.features.named_children() if n.startswith("up")]:
        m.train()
    log = open(out / "log.jsonl", "a")
    t0, step, last = time.perf_counter(), start, {}
    for batch in loader:
        images = torch.cat([batch["left"], batch["right"]]).sub(student.mean).div(student.std)
        b = batch["left"].shape[0]
        with torch.no_grad():
            maps = teacher.features.backbone(images)
            target = teacher.features.head(maps)
            if cfg.logits_weight > 0:
                target_logits = teacher.quarter_logits(target, b)
        features = student.features.head(maps)
        terms = feature_loss(features, target, student.cfg.groups, cfg.cosine_weight)
        if cfg.logits_weight > 0:
            logits = student.quarter_logits(features, b)
            terms["kl"] = F.kl_div(F.log_softmax(logits, dim=1), F.log_softmax(target_logits, dim=1), log_target=True,
                                   reduction="none").sum(dim=1).mean()
            terms["loss"] = terms["loss"] + cfg.logits_weight * terms["kl"]
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        step += 1
        elapsed = elapsed0 + time.perf_counter() - t0
        if step % cfg.log_every == 0 or step == cfg.steps:
            last = {"step": step, **{k: round(v.item(), 5) for k, v in terms.items()}, "lr": sched.get_last_lr()[0],
                    "elapsed_s": round(elapsed, 1)}
            log.write(json.dumps(last) + "\n")
            log.flush()
        stop = bool(time_limit_s) and time.perf_counter() - t0 > time_limit_s
        if step % cfg.ckpt_every == 0 or step == cfg.steps or stop:
            save(step, elapsed)
        if stop:
            break
    log.close()
    return last


def head_multiply_adds(model: DBStereo, height: int, width: int) -> int:
    """Multiply-adds of the model's feature head for one view at height x width (its convs'
    output elements x kernel taps x input channels per group)."""
    total = 0
    hooks = []

    def count(mod: nn.Conv2d, _inputs, output: torch.Tensor) -> None:
        nonlocal total
        total += int(np.prod(output.shape[1:])) * mod.weight.shape[1] * mod.weight.shape[2] * mod.weight.shape[3]

    for name, m in model.features.named_modules():
        if name.startswith("up") and isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(count))
    with torch.no_grad():
        model.features(torch.zeros(1, 3, height, width))
    for h in hooks:
        h.remove()
    return total
