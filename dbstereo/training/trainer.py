"""Training: AdamW + OneCycle, gradient clipping, AMP on CUDA, checkpoints with exact resume,
JSONL log, and DistributedDataParallel under torchrun (gloo on CPU, NCCL on GPU).

Determinism: the sample at global index i depends only on (seed, i), and step s consumes the
indices s*B*world .. (s+1)*B*world-1, so a resumed run sees exactly the batches it would have.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, Sampler

from ..config import get_variant
from ..data.augment import realistic
from ..data.camera import camera, shifted
from ..data.datasets import SyntheticSplit, parse_spec, random_crop
from ..data.synthetic import SceneSpec
from ..net.guided_matching import smooth
from ..net.loss import anchor, distribution_consistency, paired_reference, shift_consistency, valid_mask
from ..net.model import DBStereo
from .checkpoints import save_atomic
from .config import TrainConfig, crop_at, parse_crop_schedule


class TrainStream(Dataset):
    """Global index -> training sample (tensors), reproducible from (seed, index)."""

    def __init__(self, spec: str, schedule, global_batch: int, max_disparity: int, seed: int,
                 realistic: bool = False, floors: float = 0.0, hard: float = 0.0, camera: bool = False,
                 pairs: bool = False, max_shift: int = 2) -> None:
        self.sources = parse_spec(spec, split="train", max_disparity=max_disparity)
        self.realistic, self.floors, self.hard = realistic, floors, hard
        self.camera, self.pairs, self.max_shift = camera, pairs, max_shift
        self.schedule, self.global_batch = schedule, global_batch
        self.max_disparity, self.seed = max_disparity, seed

    def __len__(self) -> int:
        return 2**62

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        h, w = crop_at(self.schedule, index // self.global_batch)
        # With pairs, indices 2k and 2k + 1 render one scene; the second is moved by whole pixels
        # (up to max_shift along each axis) and gets its own corruptions (its own rng), so the two
        # differ as consecutive frames do.
        scene = index - index % 2 if self.pairs else index
        rng = np.random.default_rng([self.seed, scene])
        src = self.sources[int(rng.integers(len(self.sources)))]
        if isinstance(src, SyntheticSplit):
            s = src.sample(scene, SceneSpec(h, w, self.max_disparity, textures=src.spec.textures,
                                             floors=self.floors, hard=self.hard))
        else:
            s = random_crop(src[int(rng.integers(len(src)))], rng, h, w)
        dy = dx = 0
        if self.pairs:
            rng = np.random.default_rng([self.seed, index, 1])
            if index % 2:
                dy, dx = (int(v) for v in rng.integers(-self.max_shift, self.max_shift + 1, size=2))
                s = shifted(s, dy, dx)
        if self.realistic or self.camera:
            s = {**s}
        if self.realistic:
            s["left"], s["right"] = realistic(rng, s["left"], s["right"])
        if self.camera:
            s["left"], s["right"] = camera(rng, s["left"], s["right"])
        to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
        return {
            "left": to_t(s["left"]).permute(2, 0, 1).float() / 255.0,
            "right": to_t(s["right"]).permute(2, 0, 1).float() / 255.0,
            "disparity": to_t(np.nan_to_num(s["disparity"], nan=0.0, posinf=0.0, neginf=0.0)),
            "valid": to_t(s["valid"]),
            "shift": torch.tensor([dy, dx], dtype=torch.int64),
        }


class StepSampler(Sampler[int]):
    """Indices for steps [start, steps) of this rank, in order."""

    def __init__(self, start: int, steps: int, batch: int, rank: int, world: int) -> None:
        self.start, self.steps, self.batch, self.rank, self.world = start, steps, batch, rank, world

    def __len__(self) -> int:
        return (self.steps - self.start) * self.batch

    def __iter__(self):
        gb = self.batch * self.world
        for s in range(self.start, self.steps):
            base = s * gb + self.rank * self.batch
            yield from range(base, base + self.batch)


# Stages a checkpoint may lack when it initialises a run: they start from their own init (the
# refinement's zero head leaves the network's output unchanged).
REFINEMENT = "refinement."
NEW_STAGES = (REFINEMENT,)
BACKBONE = "features.backbone."


def param_groups(model: DBStereo, lr: float, refine_lr_scale: float, backbone_lr_scale: float = 1.0) -> list[dict]:
    """One optimizer group for the network, one (``refine_lr_scale`` x ``lr``) for the refinement
    and, where ``backbone_lr_scale`` != 1, one for the trunk (a pretrained trunk is fine-tuned
    gently so that its ImageNet features survive)."""
    scale = {"": 1.0, REFINEMENT: refine_lr_scale, BACKBONE: backbone_lr_scale}
    buckets: dict[str, list] = {"": [], REFINEMENT: [], BACKBONE: []}
    for n, p in model.named_parameters():
        if n.startswith(REFINEMENT):
            buckets[REFINEMENT].append(p)
        elif n.startswith(BACKBONE) and backbone_lr_scale != 1.0:
            buckets[BACKBONE].append(p)
        else:
            buckets[""].append(p)
    return [{"params": ps, "lr": lr * scale[k]} for k, ps in buckets.items() if ps or not k]


def load_init_weights(model: DBStereo, state: dict) -> list[str]:
    """Load ``state`` for ``--init``; only keys of a stage in NEW_STAGES may be missing.
    Returns the keys that kept their fresh initialisation."""
    own = model.state_dict()
    # A new stage whose shapes changed since the checkpoint was written starts fresh as a whole.
    for stage in NEW_STAGES:
        if any(k.startswith(stage) and k in own and own[k].shape != v.shape for k, v in state.items()):
            state = {k: v for k, v in state.items() if not k.startswith(stage)}
    result = model.load_state_dict(state, strict=False)
    unknown = [k for k in result.missing_keys if not k.startswith(NEW_STAGES)]
    if unknown or result.unexpected_keys:
        raise ValueError(f"--init checkpoint does not fit: missing {unknown}, unexpected {result.unexpected_keys}")
    if result.missing_keys:
        print(f"--init: {len(result.missing_keys)} tensors of new stages start fresh", flush=True)
    return list(result.missing_keys)


def init_state(init: str) -> dict:
    """The state dict ``--init`` names: a checkpoint file, or a model folder's shipped weights
    (``model_store/NAME``, store_weights.WEIGHTS_FILE)."""
    from .store_weights import WEIGHTS_FILE

    path = Path(init)
    if path.is_dir():
        path = path / WEIGHTS_FILE
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def parse_strides(text: str) -> tuple[int, ...]:
    """``--backbone-antialias`` ("8,16"; "" for none) -> the variant config's tuple."""
    return tuple(int(v) for v in text.split(",") if v.strip())


def recorded_antialias(source: str) -> tuple[int, ...]:
    """The trunk's ``backbone_antialias`` a checkpoint or model folder was made with, so that an
    anchor computes the function it was trained or shipped as (the blur has no weights to say so)."""
    from ..manifest import Manifest

    path = Path(source)
    config = (Manifest.read(path / "model.json").config if path.is_dir()
              else torch.load(path, map_location="cpu", weights_only=False).get("config") or {})
    return tuple(config.get("backbone_antialias") or ())


def cpu_has_bf16() -> bool:
    """Whether bf16 autocast is native on this CPU; elsewhere (AVX2-only) it is emulated and slower."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, stop_at: int = 0,
          time_limit_s: float = 0.0) -> dict:
    """Run (or resume) ``cfg``; ``stop_at`` ends this process early at that step, and
    ``time_limit_s`` after that many seconds of this process's training, each with a checkpoint,
    so a time-boxed session can continue later with ``resume``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available()
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    device = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    # Denormal floats (tiny gradients of the pretrained trunk) make fp32 CPU convolutions ~5x slower.
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)

    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    state = None
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        saved = state["train_config"]
        for key in ("variant", "batch", "steps", "seed", "crop", "data", "lr", "refine_lr_scale", "backbone_lr_scale",
                    "realistic_augment", "floors", "hard", "camera_augment", "consistency_weight",
                    "anchor", "anchor_weight", "as_shipped", "distribution_consistency_weight", "view_sigma",
                    "consistency_shift", "anchor_pairs", "backbone_antialias"):
            was = saved.get(key, getattr(TrainConfig, key))
            if was != getattr(cfg, key):
                raise ValueError(f"--resume with a different {key}: checkpoint has {was!r}")
    schedule = parse_crop_schedule(cfg.crop)
    blur = {"backbone_antialias": parse_strides(cfg.backbone_antialias)} if cfg.backbone_antialias else {}
    model = DBStereo(get_variant(cfg.variant, max_disparity=cfg.max_disparity, **blur))
    if state is None and cfg.init:
        load_init_weights(model, init_state(cfg.init))
    if state is None and not cfg.init and (cfg.imagenet or model.cfg.backbone == "lite0"):
        # lite0 always starts from ImageNet (the PyPI wheel's file unless --imagenet names one).
        loaded = model.features.backbone.load_imagenet(cfg.imagenet or None)
        print(f"backbone: {loaded} ImageNet tensors loaded", flush=True)
    model.to(device)
    reference = None
    if cfg.anchor_weight > 0:
        if not cfg.anchor:
            raise ValueError("--anchor-weight needs --anchor (a checkpoint or model folder)")
        reference = DBStereo(get_variant(cfg.variant, max_disparity=cfg.max_disparity,
                                         backbone_antialias=recorded_antialias(cfg.anchor)))
        load_init_weights(reference, init_state(cfg.anchor))
        reference.to(device).eval().requires_grad_(False)
    ddp = model
    if world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if use_cuda else None)

    groups = param_groups(model, cfg.lr, cfg.refine_lr_scale, cfg.backbone_lr_scale)
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=[g["lr"] for g in groups], total_steps=cfg.steps, pct_start=cfg.pct_start, anneal_strategy="cos",
        div_factor=10.0, final_div_factor=100.0,
    )
    # bf16 autocast on CUDA and on CPU (AMX-BF16/AVX-512 here: ~30 % faster steps); bf16 needs
    # no loss scaling, so the scaler only ever runs for CUDA.
    amp = cfg.amp and (use_cuda or cpu_has_bf16())
    if cfg.amp and not amp:
        print("amp: this CPU has no bf16 instructions (AVX512-BF16/AMX), training in fp32", flush=True)
    scaler = torch.amp.GradScaler("cuda", enabled=amp and use_cuda)
    start = 0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        scaler.load_state_dict(state["scaler"])
        start = state["step"]

    pairs = cfg.consistency_weight > 0 or cfg.distribution_consistency_weight > 0
    if cfg.anchor_pairs and not (pairs and reference is not None):
        raise ValueError("--anchor-pairs needs --anchor-weight and a consistency weight (samples in pairs)")
    if pairs and cfg.batch % 2:
        raise ValueError("the consistency weights need an even --batch (samples come in pairs)")
    stream = TrainStream(cfg.data, schedule, cfg.batch * world, cfg.max_disparity, cfg.seed, cfg.realistic_augment,
                         cfg.floors, cfg.hard, camera=cfg.camera_augment, pairs=pairs,
                         max_shift=cfg.consistency_shift)
    loader = DataLoader(
        stream, batch_size=cfg.batch, sampler=StepSampler(start, cfg.steps, cfg.batch, rank, world),
        num_workers=cfg.workers, pin_memory=use_cuda, persistent_workers=False,
        prefetch_factor=4 if cfg.workers else None,
    )
    is_main = rank == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2))
    log = open(out / "log.jsonl", "a") if is_main else None
    bar = None
    if is_main and progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start, dynamic_ncols=True, mininterval=2.0)

    def checkpoint(step: int, elapsed: float) -> None:
        if is_main:
            save_atomic({
                "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "scaler": scaler.state_dict(), "step": step, "config": model.cfg.to_dict(),
                "train_config": asdict(cfg), "elapsed_s": elapsed,
            }, ckpt_path)

    model.train()
    if cfg.as_shipped:
        model.train_as_shipped()
    step, last = start, {}
    t_prev, wait = time.perf_counter(), 0.0
    elapsed0 = state.get("elapsed_s", 0.0) if state else 0.0
    t_start = time.perf_counter()
    for batch in loader:
        t_data = time.perf_counter()
        wait += t_data - t_prev
        left, right = batch["left"].to(device, non_blocking=True), batch["right"].to(device, non_blocking=True)
        if cfg.view_sigma > 0:  # what the runtime's network sees (the anchor's reference too)
            left, right = smooth(left, cfg.view_sigma), smooth(right, cfg.view_sigma)
        gt, valid = batch["disparity"].to(device), batch["valid"].to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            outputs = ddp(left, right)
        outputs = {k: v.float() for k, v in outputs.items()}
        losses = model.loss(outputs, gt, valid, distribution_weight=cfg.distribution_weight)
        if cfg.consistency_weight > 0:
            l_cons = shift_consistency(outputs["disp_up"], batch["shift"])  # what ships (no refinement)
            losses["loss"] = losses["loss"] + cfg.consistency_weight * l_cons
            losses["consistency"] = l_cons.detach()
        if cfg.distribution_consistency_weight > 0:
            l_dc = distribution_consistency(outputs["logits"], batch["shift"].to(device), left.shape[-1])
            losses["loss"] = losses["loss"] + cfg.distribution_consistency_weight * l_dc
            losses["distribution_consistency"] = l_dc.detach()
        if reference is not None:
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                if cfg.anchor_pairs:  # one target per pair: the reference on its first rendering
                    ref_up = paired_reference(reference(left[0::2], right[0::2])["disp_up"].float(), batch["shift"])
                else:
                    ref_up = reference(left, right)["disp_up"].float()
            l_anchor = anchor(outputs["disp_up"], ref_up)
            losses["loss"] = losses["loss"] + cfg.anchor_weight * l_anchor
            losses["anchor"] = l_anchor.detach()
        opt.zero_grad(set_to_none=True)
        scaler.scale(losses["loss"]).backward()
        scaler.unscale_(opt)
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
        scaler.step(opt)
        scaler.update()
        sched.step()
        step += 1
        t_prev = time.perf_counter()
        if step % cfg.log_every == 0 or step == cfg.steps:
            with torch.no_grad():
                m = valid_mask(gt, cfg.max_disparity) & valid
                epe = (outputs["disp_final"] - gt).abs()[m].mean().item() if m.any() else math.nan
            last = {
                "step": step, "loss": round(losses["loss"].item(), 5), "epe": round(epe, 4),
                **{k: round(losses[k].item(), 5) for k in ("consistency", "distribution_consistency", "anchor")
                   if k in losses},
                "lr": sched.get_last_lr()[0], "grad_norm": round(float(gnorm), 4),
                "crop": list(crop_at(schedule, step - 1)),
                "elapsed_s": round(elapsed0 + t_prev - t_start, 1), "data_wait_s": round(wait, 2),
            }
            if log:
                log.write(json.dumps(last) + "\n")
                log.flush()
            if bar:
                bar.set_postfix(loss=last["loss"], epe=last["epe"])
        if bar:
            bar.update(1)
        out_of_time = time_limit_s > 0 and time.perf_counter() - t_start >= time_limit_s
        if step % cfg.ckpt_every == 0 or step == cfg.steps or step == stop_at or out_of_time:
            checkpoint(step, elapsed0 + time.perf_counter() - t_start)
        if step == stop_at or out_of_time:
            break
    if bar:
        bar.close()
    if log:
        log.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return last
