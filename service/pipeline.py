"""Per-request work around inference, run on the codec pool: decode, check, resize, pad;
then crop, rescale and encode. Kept apart from routing so the policy is easy to find."""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from dbstereo.onnx_runner import pad_to, padded_size, to_float_rgb

from .codecs import decode_image
from .problems import Problem


@dataclass
class Prepared:
    left: np.ndarray  # (3, H', W') float32, padded
    right: np.ndarray
    size: tuple[int, int]  # the request's (h, w)
    work: tuple[int, int]  # (h, w) the network saw, before padding
    decode_s: float

    @property
    def resized(self) -> bool:
        return self.size != self.work


def prepare(left_bytes: bytes, right_bytes: bytes, *, max_pixels: int, max_side_limit: int, divisor: int,
            value_range: tuple[float, float], max_side: int | None, scale: float | None) -> Prepared:
    t0 = time.perf_counter()
    left = decode_image(left_bytes, "left", max_pixels, max_side_limit)
    right = decode_image(right_bytes, "right", max_pixels, max_side_limit)
    if left.shape[:2] != right.shape[:2]:
        raise Problem("shape-mismatch", f"left is {left.shape[1]}x{left.shape[0]}, right is "
                                        f"{right.shape[1]}x{right.shape[0]} (width x height)")
    h, w = left.shape[:2]
    factor = 1.0
    if max_side is not None and max(h, w) > max_side:
        factor = max_side / max(h, w)
    if scale is not None:
        factor = min(factor, scale)
    work = (h, w)
    if factor < 1.0:
        work = (max(1, round(h * factor)), max(1, round(w * factor)))
        left = cv2.resize(left, (work[1], work[0]), interpolation=cv2.INTER_AREA)
        right = cv2.resize(right, (work[1], work[0]), interpolation=cv2.INTER_AREA)
    lt, rt = to_float_rgb(left), to_float_rgb(right)
    lo, hi = value_range
    if (lo, hi) != (0.0, 1.0):
        lt, rt = lt * np.float32(hi - lo) + np.float32(lo), rt * np.float32(hi - lo) + np.float32(lo)
    ph, pw = padded_size(work[0], work[1], divisor)
    return Prepared(pad_to(lt, ph, pw), pad_to(rt, ph, pw), (h, w), work, time.perf_counter() - t0)


def restore(disp_padded: np.ndarray, prep: Prepared) -> np.ndarray:
    """Crop the padding; if the pair was downsampled, upsample and rescale the disparity so it
    is in pixels of the request's resolution."""
    h, w = prep.work
    disp = disp_padded[:h, :w]
    if prep.resized:
        H, W = prep.size
        disp = cv2.resize(disp, (W, H), interpolation=cv2.INTER_LINEAR) * np.float32(W / w)
    return np.ascontiguousarray(disp, dtype=np.float32)
