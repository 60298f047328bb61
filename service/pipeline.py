"""Per-request work around inference: the plan from the image headers (sizes, working
resolution, cost), then on the codec pool decode and rectify (a rig's calibration); resizing,
padding, cropping and rescaling are runtime/views.py's, called from here. Kept apart from
routing so the policy is easy to find."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dbstereo.calibration import Rectification
from dbstereo.runtime.views import padded_size, prepare_views, to_work_size
from dbstereo.runtime.views import restore as restore_views

from .codecs import decode_image, read_header
from .problems import Problem


@dataclass(frozen=True)
class Plan:
    """What a pair will cost, from the image headers alone: decided before any pixel is decoded."""

    size: tuple[int, int]  # the request's (h, w)
    work: tuple[int, int]  # (h, w) the network will see, before padding
    padded: tuple[int, int]

    @property
    def pixels(self) -> int:
        return self.padded[0] * self.padded[1]


@dataclass
class Prepared:
    left: np.ndarray  # (3, H', W') float32, padded
    right: np.ndarray
    size: tuple[int, int]  # the request's (h, w)
    work: tuple[int, int]  # (h, w) the network saw, before padding
    decode_s: float
    left_image: np.ndarray | None = None  # the decoded left view at the request's size, where asked for
    rectify_s: float | None = None  # seconds spent rectifying, where the request gave a calibration
    rectification: Rectification | None = None

    @property
    def resized(self) -> bool:
        return self.size != self.work


def plan_pair(left_bytes: bytes, right_bytes: bytes, *, max_pixels: int, max_side_limit: int, divisor: int,
              max_side: int | None, scale: float | None, max_work_pixels: int) -> Plan:
    """Sizes from the headers, then :func:`plan_size`."""
    _, lw, lh = read_header(left_bytes, "left", max_pixels, max_side_limit)
    _, rw, rh = read_header(right_bytes, "right", max_pixels, max_side_limit)
    if (lh, lw) != (rh, rw):
        raise Problem("shape-mismatch", f"left is {lw}x{lh}, right is {rw}x{rh} (width x height)")
    return plan_size(lh, lw, divisor=divisor, max_side=max_side, scale=scale, max_work_pixels=max_work_pixels)


def plan_arrays(left: np.ndarray, right: np.ndarray, *, divisor: int, max_side: int | None, scale: float | None,
                max_work_pixels: int) -> Plan:
    """The same plan for images that arrive decoded (Open Inference Protocol tensors). Their pixel
    caps were checked from the declared shapes before the arrays were built (oip.parse_request),
    as read_header checks encoded ones before decoding."""
    if left.shape != right.shape:
        raise Problem("shape-mismatch", f"left is {list(left.shape)}, right is {list(right.shape)}")
    h, w = left.shape[:2]
    return plan_size(h, w, divisor=divisor, max_side=max_side, scale=scale, max_work_pixels=max_work_pixels)


# The smallest side a pair may have, on every route (the model pads smaller work sizes up).
MIN_SIDE = 16


def plan_size(h: int, w: int, *, divisor: int, max_side: int | None, scale: float | None, max_work_pixels: int) -> Plan:
    """The working resolution: ``max_side`` / ``scale`` if asked, and never above
    ``max_work_pixels`` (bigger pairs are downscaled: bounded time and memory, and their
    disparities would exceed the model's range anyway)."""
    if min(h, w) < MIN_SIDE:
        # A few pixels hold no stereo: a 1x1 pair got one meaningless disparity with a 200.
        raise Problem("image-too-small", f"the images are {w}x{h}; at least {MIN_SIDE} pixels per side")
    factor = 1.0
    if max_side is not None and max(h, w) > max_side:
        factor = max_side / max(h, w)
    if scale is not None:
        factor = min(factor, scale)
    asked = factor
    factor = min(factor, math.sqrt(max_work_pixels / (h * w)))
    work = (h, w) if factor >= 1.0 else (max(1, round(h * factor)), max(1, round(w * factor)))
    if asked < 1.0 and min(work) < min(h, w, 2 * divisor):
        # The network would see (nearly) nothing: a 1x1 "image" gives one disparity everywhere.
        raise Problem("invalid-parameter", f"scale/max_side leave {work[1]}x{work[0]} pixels of the {w}x{h} images; "
                                           f"the model needs at least {2 * divisor} per side")
    return Plan((h, w), work, padded_size(work[0], work[1], divisor))


def decode_pair(left_bytes: bytes, right_bytes: bytes, *, max_pixels: int, max_side_limit: int,
                max_jpeg_scans: int) -> tuple[np.ndarray, np.ndarray]:
    return (decode_image(left_bytes, "left", max_pixels, max_side_limit, max_jpeg_scans),
            decode_image(right_bytes, "right", max_pixels, max_side_limit, max_jpeg_scans))


def check_calibration_size(hw: tuple[int, int], image_size: tuple[int, int]) -> None:
    """Images (h, w) must be the calibration's size (width, height); else 422 calibration-mismatch."""
    h, w = hw
    if (w, h) != tuple(image_size):
        raise Problem("calibration-mismatch", f"the images are {w}x{h}; the calibration is for "
                                              f"{image_size[0]}x{image_size[1]} (width x height)")


def rectify_pair(left: np.ndarray, right: np.ndarray, rectifier: Callable[[], Rectification]
                 ) -> tuple[np.ndarray, np.ndarray, Rectification]:
    """Both views in the rig's rectified frame (same size); the images must be the calibration's size."""
    rect = rectifier()
    check_calibration_size(left.shape[:2], rect.size)
    rl, rr = rect.rectify(left, right)
    return rl, rr, rect


def prepare(left_bytes: bytes, right_bytes: bytes, plan: Plan, *, max_pixels: int, max_side_limit: int,
            max_jpeg_scans: int, divisor: int, value_range: tuple[float, float], keep_left: bool = False,
            rectifier: Callable[[], Rectification] | None = None) -> Prepared:
    """Decode, rectify where the request gave a calibration, then :func:`prepare_arrays`;
    ``keep_left`` keeps the (rectified) left view (the point cloud's colours) so nothing decodes
    it twice."""
    t0 = time.perf_counter()
    left, right = decode_pair(left_bytes, right_bytes, max_pixels=max_pixels, max_side_limit=max_side_limit,
                              max_jpeg_scans=max_jpeg_scans)
    return prepare_decoded(left, right, plan, divisor=divisor, value_range=value_range, keep_left=keep_left,
                           rectifier=rectifier, started=t0)


def prepare_decoded(left: np.ndarray, right: np.ndarray, plan: Plan, *, divisor: int,
                    value_range: tuple[float, float], keep_left: bool = False,
                    rectifier: Callable[[], Rectification] | None = None, started: float | None = None) -> Prepared:
    """Decoded views (the arrays of an OIP request or a stream frame, or ``prepare``'s): rectified
    where a calibration is given, then :func:`prepare_arrays`; ``decode_s`` leaves the
    rectification out."""
    t0 = time.perf_counter() if started is None else started
    rect, rectify_s = None, None
    if rectifier is not None:
        t1 = time.perf_counter()
        left, right, rect = rectify_pair(left, right, rectifier)
        rectify_s = time.perf_counter() - t1
    prep = prepare_arrays(left, right, plan, divisor=divisor, value_range=value_range, started=t0)
    if rectify_s is not None:
        prep.decode_s -= rectify_s
        prep.rectify_s, prep.rectification = rectify_s, rect
    if keep_left:
        prep.left_image = left
    return prep


def prepare_arrays(left: np.ndarray, right: np.ndarray, plan: Plan, *, divisor: int, value_range: tuple[float, float],
                   started: float | None = None) -> Prepared:
    """Resize to the plan's working size, scale to the model's value range, pad."""
    t0 = time.perf_counter() if started is None else started
    left, right = to_work_size(left, right, plan.work)
    lt, rt, _ = prepare_views(left, right, divisor, value_range)
    return Prepared(lt, rt, plan.size, plan.work, time.perf_counter() - t0)


def restore(outputs_padded: np.ndarray, prep: Prepared) -> tuple[np.ndarray, np.ndarray | None]:
    """(K, H', W') model outputs -> (disparity, confidence or None) at the request's size
    (runtime/views.py's ``restore``: crop, resize back, disparity rescaled)."""
    return restore_views(outputs_padded, prep.work, prep.size)
