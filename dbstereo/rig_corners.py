"""Disparity at a real rig's chessboard corners (``dbstereo evaluate --data rig-corners:DIR``).

DIR holds ``leftNN.*`` / ``rightNN.*`` pairs of a chessboard and, optionally, the rig's
calibration (``calibration.json``, or FileStorage ``*.yml``/``*.yaml``/``*.xml`` with M1 ... T).
Without one the rig is calibrated from the pairs themselves (OpenCV ``calibrateCamera`` each,
``stereoCalibrate`` with fixed intrinsics), as a user with only the calibration frames would.
Each pair is rectified (``stereoRectify``, alpha 0), the board's sub-pixel corners are found in
both rectified views, and the truth at a left corner is x_left - x_right. A near, repetitive
target: what a robot's camera sees when something comes close."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .calibration import StereoCalibration, calibrate_chessboard_pairs, find_corners, read_calibration, rectification

# A real chessboard's corners are only truth where the model can answer: within its range.
MAX_TRUTH = 180.0
KEPT_PERCENT = (50.0, 70.0, 80.0, 90.0, 100.0)

Predictor = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None]]


def rig_pairs(folder: Path) -> list[tuple[str, Path, Path]]:
    """(id, left, right) for each ``leftNN.<ext>`` (NN: digits) with a ``rightNN.<ext>`` beside it;
    other images in the folder (OpenCV's sample data holds a ``left.jpg`` of another size) are not pairs."""
    out = []
    for left in sorted(folder.iterdir()):
        m = re.fullmatch(r"left(\d+)\.(png|jpe?g|bmp|tiff?)", left.name, re.IGNORECASE)
        if m and (right := folder / f"right{m.group(1)}.{m.group(2)}").exists():
            out.append((m.group(1), left, right))
    if not out:
        raise ValueError(f"{folder}: no leftNN/rightNN image pairs")
    return out


def rig_calibration(folder: Path, pairs: list[tuple[np.ndarray, np.ndarray]], pattern: tuple[int, int],
                    square: float) -> tuple[StereoCalibration, str]:
    """The folder's stereo calibration file if it has one, else one calibrated from its pairs.
    Other FileStorage files beside the images (opencv-doc's data folder holds homographies such as
    H1to3p.xml) are passed over."""
    h, w = pairs[0][0].shape[:2]
    for path in sorted(folder.iterdir()):
        if path.name == "calibration.json" or path.suffix.lower() in (".yml", ".yaml") or (
                path.suffix.lower() == ".xml" and "imagelist" not in path.read_text(errors="ignore")[:500]):
            try:
                return read_calibration(path, (w, h)), path.name
            except ValueError:
                continue
    cal, rms = calibrate_chessboard_pairs(pairs, pattern, square)
    return cal, f"calibrated from the {len(pairs)} pairs (stereo RMS {rms:.3f} px)"


def corner_truth(left: np.ndarray, right: np.ndarray, pattern: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """(left corners (N, 2), disparity (N,)) of a rectified gray pair, or None where a view
    misses the board. The two detections may run in opposite orders: the one whose rows agree
    is kept."""
    cl, cr = find_corners(left, pattern), find_corners(right, pattern)
    if cl is None or cr is None:
        return None
    if np.abs(cl[:, 1] - cr[::-1, 1]).mean() < np.abs(cl[:, 1] - cr[:, 1]).mean():
        cr = cr[::-1]
    return cl, cl[:, 0] - cr[:, 0]


def off_board(points: np.ndarray, shape: tuple[int, int], scale: float = 1.8) -> np.ndarray:
    """(H, W) bool: the pixels away from the chessboard whose inner corners are ``points``. The
    corners' hull, grown about its centre by ``scale``, covers the outer squares and the white
    border too (9x6 inner corners span 8x5 squares of a board about 12x9 squares wide)."""
    hull = cv2.convexHull(points.astype(np.float32)).reshape(-1, 2)
    centre = hull.mean(axis=0)
    grown = np.round(centre + (hull - centre) * scale).astype(np.int32)
    board = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(board, grown, 1)
    return board == 0


def sample(img: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) float ``img`` at (N, 2) x, y points; NaN stays NaN."""
    x, y = points[:, 0].astype(np.float32)[None], points[:, 1].astype(np.float32)[None]
    return cv2.remap(img.astype(np.float32), x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]


def corner_summary(errors: np.ndarray, confidence: np.ndarray | None = None) -> dict:
    """Median error, shares over 1 and 3 px, and with a confidence the share over 3 px among the
    most confident corners (``KEPT_PERCENT``)."""
    err = np.where(np.isfinite(errors), errors, np.inf)
    out = {"corners": int(err.size), "median_px": float(np.median(err)),
           "over1_percent": float((err > 1).mean() * 100), "over3_percent": float((err > 3).mean() * 100)}
    if confidence is not None:
        order = np.argsort(-np.nan_to_num(confidence, nan=0.0), kind="stable")
        ranked = err[order]
        out["over3_by_confidence"] = {
            "kept_percent": list(KEPT_PERCENT),
            "over3_percent": [float((ranked[: max(1, int(round(k / 100 * err.size)))] > 3).mean() * 100)
                              for k in KEPT_PERCENT]}
    return out


def rectified_pairs(folder: Path, pattern: tuple[int, int] = (9, 6), square: float = 0.025):
    """The folder's pairs rectified with its calibration: (named pairs, [(left, right) gray],
    calibration, where it came from, rectification)."""
    named = rig_pairs(folder)
    gray = [(cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE))
            for _, lp, rp in named]
    cal, cal_source = rig_calibration(folder, gray, pattern, square)
    rect = rectification(cal)
    return named, [rect.rectify(left, right) for left, right in gray], cal, cal_source, rect


def evaluate_rig_corners(predict: Predictor | None, folder: str | Path, baseline: str | None = None,
                         pattern: tuple[int, int] = (9, 6), square: float = 0.025) -> dict:
    """{"summary", "per_image"} in evaluate()'s shape, on the folder's chessboard corners."""
    from .sgbm import sgbm_disparity

    folder = Path(folder)
    named, rectified, cal, cal_source, rect = rectified_pairs(folder, pattern, square)
    rows, model_err, model_conf, sgbm_err = [], [], [], []
    answered = off = total = 0  # off the board: strict SGBM's answered pixels, the model's off them by > 3 px
    for (pid, _, _), (rl, rr) in zip(named, rectified, strict=True):
        truth = corner_truth(rl, rr, pattern)
        if truth is None:
            rows.append({"pair": pid, "corners": 0})
            continue
        pts, disp = truth
        keep = (disp > 0) & (disp <= MAX_TRUTH)
        pts, disp = pts[keep], disp[keep]
        row: dict = {"pair": pid, "corners": int(len(disp))}
        if len(disp):
            row["truth_px"] = [float(disp.min()), float(disp.max())]
        if len(disp) and predict is not None:
            rgb_l, rgb_r = cv2.cvtColor(rl, cv2.COLOR_GRAY2RGB), cv2.cvtColor(rr, cv2.COLOR_GRAY2RGB)
            pred, conf = predict(rgb_l, rgb_r)
            err = np.abs(sample(pred, pts) - disp)
            model_err.append(err)
            if conf is not None:
                model_conf.append(sample(conf, pts))
            row["model_median_px"] = float(np.median(err))
        if len(disp) and baseline in ("sgbm", "sgbm-192"):
            nd = 192 if baseline == "sgbm-192" else int(np.ceil(max(MAX_TRUTH, float(disp.max())) / 16 + 1) * 16)
            raw = sgbm_disparity(rl, rr, nd)
            err = np.abs(sample(np.nan_to_num(raw, nan=-1e6), pts) - disp)
            sgbm_err.append(err)
            row["sgbm_median_px"] = float(np.median(err))
            if predict is not None:
                ok = np.isfinite(raw) & off_board(pts, raw.shape)
                answered, total = answered + int(ok.sum()), total + ok.size
                off += int((np.abs(pred[ok] - raw[ok]) > 3.0).sum())
        rows.append(row)
    summary: dict = {"pairs": len(named), "data": f"rig-corners:{folder}", "split": "all", "size": [cal.image_size[1],
                     cal.image_size[0]], "calibration": cal_source, "focal_px": rect.focal_px,
                     "baseline": rect.baseline, "max_truth_px": MAX_TRUTH}
    if model_err:
        conf = np.concatenate(model_conf) if len(model_conf) == len(model_err) else None
        summary["model_corners"] = corner_summary(np.concatenate(model_err), conf)
    if sgbm_err:
        summary["sgbm_corners"] = corner_summary(np.concatenate(sgbm_err))
        if baseline == "sgbm-192":
            summary["sgbm_range"] = "192 disparities"
    if answered:
        # The room around the board: where a strict SGBM answers (its uniqueness and left-right
        # checks, holes left as holes), the share where the model's answer is more than 3 px from
        # SGBM's. Not truth (SGBM errs too); it is how issue 39 measured an unseen robot camera with
        # no ground truth, so the rig, a real grey camera, gives that measure here. The board is
        # left out: there the corners are the truth, and SGBM takes the wrong period of its
        # squares on whole rows of them (its corners' > 3 px share above).
        summary["model_vs_sgbm"] = {"region": "off the board", "sgbm_answered_percent": 100.0 * answered / total,
                                    "off3_percent": 100.0 * off / answered}
    return {"summary": summary, "per_image": rows}


def format_corner_table(summary: dict, label: str) -> str:
    lines = [f"{'method':<34}{'corners':>9}{'median px':>11}{'> 1 px %':>10}{'> 3 px %':>10}"]
    for key, name in (("model_corners", label), ("sgbm_corners", "SGBM 3-way (holes = errors)")):
        if key in summary:
            m = summary[key]
            lines.append(f"{name:<34}{m['corners']:>9}{m['median_px']:>11.3f}{m['over1_percent']:>10.1f}"
                         f"{m['over3_percent']:>10.1f}")
    by = summary.get("model_corners", {}).get("over3_by_confidence")
    if by:
        lines.append("> 3 px among the most confident corners: " + ", ".join(
            f"{k:g} %: {v:.1f}" for k, v in zip(by["kept_percent"], by["over3_percent"], strict=True)))
    agree = summary.get("model_vs_sgbm")
    if agree:
        lines.append(f"off the board, where a strict SGBM 3-way answers ({agree['sgbm_answered_percent']:.1f} % of "
                     f"those pixels), {label} is more than 3 px from it on {agree['off3_percent']:.2f} %")
    lines.append(f"pairs: {summary['pairs']}  data: {summary['data']}  calibration: {summary['calibration']}  "
                 f"rectified f {summary['focal_px']:.1f} px, baseline {summary['baseline']:.4f}")
    return "\n".join(lines)
