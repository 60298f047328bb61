"""Training configuration and the crop schedule: torch-free, so the CLI (and the service
image, which has no torch) can build its parser without importing the trainer."""

from __future__ import annotations

from dataclasses import dataclass

from ..shapes import parse_hw


@dataclass
class TrainConfig:
    variant: str = "tiny"
    data: str = "synthetic"
    steps: int = 1000
    batch: int = 4
    crop: str = "256x512"  # "HxW" or a schedule "192x384,256x512@3000"
    out: str = "runs/tiny"
    lr: float = 2e-3
    # Learning-rate multiplier of the refinement stage: it joins fine-tuning runs fresh, next to
    # an already trained network, and would barely move at the network's fine-tuning rate.
    refine_lr_scale: float = 1.0
    # Learning-rate multiplier of the feature trunk (below 1 for an ImageNet-pretrained one).
    backbone_lr_scale: float = 1.0
    # Real-rig corruptions in the training stream (data/augment.py): misalignment, JPEG, eraser.
    realistic_augment: bool = False
    # The sensor model (data/camera.py): grey sensors, shot + read noise, per-view exposure, gamma
    # and white balance, vignetting, blur, JPEG.
    camera_augment: bool = False
    # Weight of the consistency between two renderings of each scene (net/loss.py's
    # shift_consistency): samples come in pairs, the second moved by up to ``consistency_shift``
    # whole pixels along each axis and with its own sensor noise. 0: every sample its own scene.
    consistency_weight: float = 0.0
    # The largest move (px, each axis) of a pair's second rendering. 2 exercises the 1/4 grid's
    # phase; the network's answer depends more on its 1/8 and 1/16 grids' (a move by 4 or 8 px
    # changes 5.5-7.5 % of Aloe's pixels by more than 1 px, one by 16 or 32 px under 0.5 %:
    # docs/experiments.md, "Where on its grids the network's answer moves"), which 8 reaches.
    consistency_shift: int = 2
    # A frozen reference model (checkpoint or model folder) whose answer on the same batch the
    # shipped upsampler's output is held to, with this weight (net/loss.py's anchor). 0: none.
    anchor: str = ""
    anchor_weight: float = 0.0
    # With consistency pairs: both renderings' anchor is the reference's answer on the first
    # (moved for the second: net/loss.py's paired_reference), not the reference's answer on each,
    # which carries the reference's own dependence on the grids into the run.
    anchor_pairs: bool = False
    # Train the function that ships: BatchNorm on its running statistics and the windowed
    # regression (eval mode's), not their batch-statistics and full soft-argmin twins, so that a
    # fine-tuning run's consistency and anchor act on what a user runs. The full-resolution
    # stages stay off, as in every training run.
    as_shipped: bool = False
    # Weight of the consistency of the 1/4 candidate distributions between the two renderings
    # (net/loss.py's distribution_consistency): a mode that flips with noise pays here.
    distribution_consistency_weight: float = 0.0
    # The Gaussian (sigma, px) both views are smoothed with before the network, as the runtime
    # does for a folder with this ``network_view_sigma`` (runtime/executor.py): the network learns
    # on the views it will see. 0: none.
    view_sigma: float = 0.0
    # The trunk's strided stages, by output stride ("8,16"), that blur their input first (the
    # variant config's backbone_antialias; "" keeps the variant's own): a run --init from weights
    # trained without it learns around the blur.
    backbone_antialias: str = ""
    # Chance that a generated training scene's background is a steep ground plane (SceneSpec.floors).
    floors: float = 0.0
    # Chance that a generated training scene is a hard one (data/hard_scenes.py): a near
    # repetitive target (board, tiles, text) at 60-190 px before a weakly textured wall.
    hard: float = 0.0
    weight_decay: float = 1e-5
    pct_start: float = 0.05
    clip: float = 1.0
    distribution_weight: float = 0.5
    max_disparity: int = 192
    workers: int = 1
    threads: int = 0
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 200
    amp: bool = True
    init: str = ""  # optional checkpoint whose weights start the run (fine-tuning)
    imagenet: str = ""  # optional local ImageNet state dict for the trunk (lite0 defaults to PyPI's)


@dataclass
class DistillConfig:
    """``dbstereo distill-head``: a cheaper feature head fitted to a trained model's (distill_head.py)."""

    teacher: str = "model_store/dbstereo-tiny"
    head: str = "separable"
    data: str = "synthetic,photo-scenes"
    hard: float = 0.5
    steps: int = 1500
    batch: int = 4
    crop: str = "256x512"
    lr: float = 2e-3
    # Weight of 1 - cosine between the student's and teacher's group-normalised F4 (what the
    # cost volume correlates) beside the variance-normalised squared errors of F4, F8, F16.
    cosine_weight: float = 1.0
    # Weight of the KL divergence from the teacher's 1/4 disparity distribution to the
    # student's, through the teacher's frozen aggregation (0: the features only).
    logits_weight: float = 0.0
    # Start from this checkpoint's weights (a feature-only fit's), not from the teacher's head.
    init: str = ""
    out: str = "runs/distill"
    seed: int = 31
    threads: int = 2
    workers: int = 1
    ckpt_every: int = 100
    log_every: int = 10


def parse_crop_schedule(text: str) -> list[tuple[int, int, int]]:
    """'192x384,256x512@3000' -> [(0, 192, 384), (3000, 256, 512)]."""
    out = []
    for i, part in enumerate(p.strip() for p in text.split(",")):
        size, _, start = part.partition("@")
        h, w = parse_hw(size)
        step = int(start) if start else 0
        if i == 0 and step:
            raise ValueError("the first crop starts at step 0")
        if h % 32 or w % 32:
            raise ValueError(f"crop {h}x{w}: height and width must be multiples of 32")
        out.append((step, h, w))
    return sorted(out)


def crop_at(schedule: list[tuple[int, int, int]], step: int) -> tuple[int, int]:
    h, w = schedule[0][1:]
    for start, hh, ww in schedule:
        if step >= start:
            h, w = hh, ww
    return h, w
