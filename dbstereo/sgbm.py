"""OpenCV StereoSGBM (3-way) baseline, with KITTI-style hole filling for the dense metrics."""

from __future__ import annotations

import cv2
import numpy as np


def sgbm_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int, block: int = 5) -> np.ndarray:
    """(H, W) float32 disparity; holes (no confident match) are NaN."""
    nd = max(16, int(np.ceil(num_disparities / 16)) * 16)
    matcher = cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=nd,
        blockSize=block,
        P1=8 * 3 * block * block,
        P2=32 * 3 * block * block,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY) if left.ndim == 3 else left
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY) if right.ndim == 3 else right
    raw = matcher.compute(gl, gr).astype(np.float32) / 16.0
    return np.where(raw > 0, raw, np.nan).astype(np.float32)


def fill_holes(disp: np.ndarray) -> np.ndarray:
    """Fill each hole with the smaller (farther) of its nearest valid left and right neighbours
    on the same row, as the KITTI devkit's background interpolation does; rows with no valid
    pixel get 0."""
    h, w = disp.shape
    valid = np.isfinite(disp)
    idx = np.where(valid, np.arange(w)[None, :], -1)
    left_idx = np.maximum.accumulate(idx, axis=1)
    ridx = np.where(valid, np.arange(w)[None, :], w)
    right_idx = np.minimum.accumulate(ridx[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    padded = np.concatenate([np.where(valid, disp, np.inf), np.full((h, 1), np.inf, np.float32)], axis=1)
    from_left = np.where(left_idx >= 0, padded[rows, np.clip(left_idx, 0, w)], np.inf)
    from_right = padded[rows, right_idx]
    filled = np.minimum(from_left, from_right)
    out = np.where(valid, disp, filled)
    return np.where(np.isfinite(out), out, 0.0).astype(np.float32)
