"""Stereo metrics over valid ground truth (finite, 0 < gt < max disparity), shared/DESIGN.md section 3, outside this repo."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

METRIC_NAMES = ("epe", "bad1", "bad2", "bad3", "d1")


def gt_valid(gt: np.ndarray, max_disparity: float, mask: np.ndarray | None = None) -> np.ndarray:
    v = np.isfinite(gt) & (gt > 0) & (gt < max_disparity)
    return v & mask if mask is not None else v


def stereo_metrics(
    pred: np.ndarray, gt: np.ndarray, max_disparity: float = 192.0, mask: np.ndarray | None = None
) -> dict[str, float]:
    """EPE (px), bad-1/2/3 (% with error > N px), D1 (% with error > 3 px and > 5 % of gt).

    Dense: a hole (non-finite or negative prediction) on a valid pixel counts as a prediction
    of 0, so it is an error of gt pixels in every metric."""
    valid = gt_valid(gt, max_disparity, mask)
    n = int(valid.sum())
    if n == 0:
        return {k: float("nan") for k in METRIC_NAMES} | {"pixels": 0}
    filled = np.where(np.isfinite(pred) & (pred >= 0), pred, 0.0)
    err = np.abs(filled[valid] - gt[valid])
    g = gt[valid]
    return {
        "epe": float(err.mean()),
        "bad1": float((err > 1).mean() * 100),
        "bad2": float((err > 2).mean() * 100),
        "bad3": float((err > 3).mean() * 100),
        "d1": float(((err > 3) & (err > 0.05 * g)).mean() * 100),
        "pixels": n,
    }


def mean_metrics(per_image: Iterable[dict[str, float]]) -> dict[str, float]:
    """Average of per-image metrics (each image weighs the same, as benchmarks do)."""
    rows = [r for r in per_image if r.get("pixels", 0) > 0]
    if not rows:
        return {k: float("nan") for k in METRIC_NAMES}
    return {k: float(np.mean([r[k] for r in rows])) for k in METRIC_NAMES}


KEPT_FRACTIONS = (0.5, 0.7, 0.9, 1.0)


def sparsification(pred: np.ndarray, confidence: np.ndarray, gt: np.ndarray, max_disparity: float,
                   mask: np.ndarray | None = None, threshold: float = 2.0,
                   kept: tuple[float, ...] = KEPT_FRACTIONS) -> dict[str, list[float]]:
    """bad-``threshold`` (%) of the most confident fraction of the valid pixels, for each fraction
    in ``kept``, and the oracle's: the same fraction keeping the pixels with the smallest error
    (the best any confidence could do). A useful confidence tracks the oracle."""
    ok = gt_valid(gt, max_disparity, mask)
    err = np.abs(np.nan_to_num(pred, nan=1e6, posinf=1e6, neginf=1e6) - gt)[ok]
    conf = np.nan_to_num(confidence[ok], nan=0.0)
    by_conf = err[np.argsort(-conf, kind="stable")]
    by_err = np.sort(err)
    out: dict[str, list[float]] = {"kept_percent": [round(100 * f, 1) for f in kept], "bad": [], "oracle": []}
    for f in kept:
        n = max(1, int(round(f * len(err))))
        out["bad"].append(float((by_conf[:n] > threshold).mean() * 100))
        out["oracle"].append(float((by_err[:n] > threshold).mean() * 100))
    return out


def mean_sparsification(rows: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    """Per-image curves averaged, as the other metrics are."""
    return {"kept_percent": rows[0]["kept_percent"],
            "bad": [float(np.mean([r["bad"][i] for r in rows])) for i in range(len(rows[0]["bad"]))],
            "oracle": [float(np.mean([r["oracle"][i] for r in rows])) for i in range(len(rows[0]["oracle"]))]}
