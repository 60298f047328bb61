"""One place for what surrounds a model run, for every caller (the service, evaluate, the
benches): images to the model's inputs (float RGB in the manifest's value range, resized to a
working size, replicate-padded to the divisor, stacked) and the outputs back (cropped,
resized to the request's size, the disparity rescaled to its pixels)."""

from __future__ import annotations

import cv2
import numpy as np


def to_float_rgb(img: np.ndarray) -> np.ndarray:
    """(H, W), (H, W, 1|3|4) uint8/uint16/float -> (3, H, W) float32 in [0, 1] (RGB order kept)."""
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise ValueError(f"unsupported image shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16) and not np.issubdtype(img.dtype, np.floating):
        raise ValueError(f"unsupported image dtype {img.dtype}")
    img = img[..., :3] if img.shape[2] == 4 else img
    chw = np.transpose(img, (2, 0, 1)).astype(np.float32)
    if img.dtype == np.uint16:
        # 65535 = 257 * 255: divided by 257 first (exact for an 8-bit value scaled by 257), a
        # 16-bit image gives the very floats of the 8-bit image it was made from, and so the
        # same answer (one ulp of difference can flip a near tie in the full-resolution stage).
        chw /= np.float32(257.0)
    if not np.issubdtype(img.dtype, np.floating):
        chw *= np.float32(1.0 / 255.0)
    if chw.shape[0] == 1:
        chw = np.repeat(chw, 3, axis=0)
    return np.ascontiguousarray(chw)


def padded_size(height: int, width: int, divisor: int) -> tuple[int, int]:
    """Next multiples of the divisor, and at least two of them (the export's smallest shape)."""
    return max(2 * divisor, -(-height // divisor) * divisor), max(2 * divisor, -(-width // divisor) * divisor)


def pad_to(chw: np.ndarray, height: int, width: int) -> np.ndarray:
    """Replicate-pad (C, h, w) at the bottom and right to (C, height, width)."""
    _, h, w = chw.shape
    if (h, w) == (height, width):
        return chw
    return np.pad(chw, ((0, 0), (0, height - h), (0, width - w)), mode="edge")


def prepare_views(left: np.ndarray, right: np.ndarray, divisor: int, value_range: tuple[float, float] = (0.0, 1.0)
                  ) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(left, right) images -> (3, H', W') float32 inputs padded to the divisor, and the (h, w)
    to crop the answer back to."""
    lt, rt = to_float_rgb(left), to_float_rgb(right)
    if lt.shape != rt.shape:
        raise ValueError(f"left {lt.shape[1:]} and right {rt.shape[1:]} differ")
    lo, hi = value_range
    if (lo, hi) != (0.0, 1.0):
        lt, rt = lt * np.float32(hi - lo) + np.float32(lo), rt * np.float32(hi - lo) + np.float32(lo)
    h, w = lt.shape[1:]
    ph, pw = padded_size(h, w, divisor)
    return pad_to(lt, ph, pw), pad_to(rt, ph, pw), (h, w)


def to_work_size(left: np.ndarray, right: np.ndarray, work: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Both images resized (area) to the working size (h, w), where that differs from theirs."""
    if left.shape[:2] == tuple(work):
        return left, right
    size = (work[1], work[0])
    return (cv2.resize(left, size, interpolation=cv2.INTER_AREA), cv2.resize(right, size, interpolation=cv2.INTER_AREA))


def restore(outputs_padded: np.ndarray | list[np.ndarray], work: tuple[int, int], size: tuple[int, int]
            ) -> tuple[np.ndarray, np.ndarray | None]:
    """(K, H', W') outputs of one pair -> (disparity, confidence or None) at ``size``: the padding
    cropped back to the working size ``work``; where the pair was resized, both maps resized
    back and the disparity rescaled to pixels of ``size`` (confidence is a probability: clipped
    to [0, 1], not rescaled)."""
    h, w = work
    maps = [outputs_padded[k][:h, :w] for k in range(len(outputs_padded))]
    if tuple(size) != tuple(work):
        H, W = size
        maps = [cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR) for m in maps]
        maps[0] = maps[0] * np.float32(W / w)
    disp = np.ascontiguousarray(maps[0], dtype=np.float32)
    conf = np.ascontiguousarray(np.clip(maps[1], 0.0, 1.0), dtype=np.float32) if len(maps) > 1 else None
    return disp, conf
