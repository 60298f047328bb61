"""Side-by-side pictures: left | ground truth | prediction | SGBM | error map, one row a pair."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .data.datasets import parse_spec
from .evaluate import load_predictor
from .metrics import gt_valid
from .sgbm import sgbm_disparity


def colorize(disp: np.ndarray, vmax: float) -> np.ndarray:
    """Disparity to RGB with a fixed scale; holes/invalid are black."""
    ok = np.isfinite(disp) & (disp > 0)
    norm = np.clip(np.where(ok, disp, 0) / max(vmax, 1e-6) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(norm, cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where(ok[..., None], rgb, 0).astype(np.uint8)


def error_map(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """|error| on a 0..8 px scale, green (good) to red (bad); no ground truth is black."""
    err = np.clip(np.abs(pred - np.nan_to_num(gt)) / 8.0, 0, 1)
    rgb = np.stack([err, 1 - err, np.zeros_like(err)], -1) * 255
    return np.where(valid[..., None], rgb, 0).astype(np.uint8)


def preview(model: str, data: str, output: str | Path, pairs: int = 3, height: int = 384, width: int = 768,
            max_disparity: int = 192, split: str = "test") -> Path:
    src = parse_spec(data, split=split, count=pairs, height=height, width=width, max_disparity=max_disparity)[0]
    predict, _ = load_predictor(model)
    rows = []
    for i in range(min(pairs, len(src))):
        s = src[i]
        gt, valid = s["disparity"], gt_valid(s["disparity"], max_disparity, s["valid"])
        pred, _ = predict(s["left"], s["right"])
        vmax = float(np.nanmax(np.where(valid, gt, np.nan))) if valid.any() else float(pred.max())
        nd = int(np.ceil(vmax / 16) * 16)
        sg = sgbm_disparity(s["left"], s["right"], max(16, nd))
        tiles = [s["left"][..., :3], colorize(np.where(valid, gt, np.nan), vmax), colorize(pred, vmax),
                 colorize(sg, vmax), error_map(pred, gt, valid)]
        rows.append(np.concatenate(tiles, axis=1))
    img = np.concatenate(rows, axis=0)
    scale = min(1.0, 2400 / img.shape[1])
    if scale < 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img[..., ::-1])
    return out
