"""Checkpoints: atomic writes, loading a model back, and the training history a checkpoint
carries (a run started with ``--init`` is a later phase of the run it started from)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..config import get_variant
from ..net.model import DBStereo


def save_atomic(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_model_from_checkpoint(path: str | Path, map_location: str = "cpu") -> DBStereo:
    """The checkpoint's network, smoothing its views as it was trained to see them."""
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    saved = {k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["config"].items() if k != "name"}
    cfg = get_variant(ckpt["config"]["name"], **saved)
    model = DBStereo(cfg)
    model.load_state_dict(ckpt["model"])
    # The views it learnt on (train --view-sigma): its function, as an export serves it.
    model.network_view_sigma = float((ckpt.get("train_config") or {}).get("view_sigma", 0.0))
    return model


def training_phases(checkpoint: Path) -> list[dict]:
    """The checkpoint's training history, oldest first: a run started with ``--init`` from
    another checkpoint is a later phase of that run."""
    phases: list[dict] = []
    seen: set[Path] = set()
    path: Path | None = checkpoint
    while path is not None and path.exists() and path.resolve() not in seen:
        seen.add(path.resolve())
        if path.is_dir():  # --init model_store/NAME: the shipped model's recorded history
            from ..manifest import Manifest

            phases[:0] = Manifest.read(path / "model.json").training.get("phases", [])
            break
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        recipe = ckpt.get("train_config", {})
        phases.insert(0, {"steps": int(ckpt.get("step", 0)), "wall_time_s": round(float(ckpt.get("elapsed_s", 0.0))),
                          "recipe": recipe})
        path = Path(recipe["init"]) if recipe.get("init") else None
    return phases
