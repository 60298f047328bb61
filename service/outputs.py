"""What a response can carry besides the 16-bit PNG and NPY of codecs.py: the confidence mask,
one NPZ with every map, a colourised PNG for people, and a binary PLY point cloud.

All of it is numpy/OpenCV on arrays the pipeline has already restored to the request's size.
"""

from __future__ import annotations

import io

import cv2
import numpy as np

from .problems import Problem


def mask_low_confidence(disp: np.ndarray, confidence: np.ndarray | None, min_confidence: float | None) -> np.ndarray:
    """NaN (invalid in every format) where the confidence is below ``min_confidence``."""
    if min_confidence is None or confidence is None:
        return disp
    return np.where(confidence >= np.float32(min_confidence), disp, np.float32(np.nan)).astype(np.float32)


def encode_npz(arrays: dict[str, np.ndarray], keep_dtype: bool = False) -> bytes:
    """Uncompressed NPZ (numpy.load reads it; compression would cost more than the bytes saved on
    float maps), float32 arrays (``keep_dtype``: as they are, the rectified images' uint8), no pickles."""
    buf = io.BytesIO()
    np.savez(buf, **{k: np.ascontiguousarray(v, dtype=None if keep_dtype else np.float32)  # type: ignore[arg-type]
                     for k, v in arrays.items()})
    return buf.getvalue()


def encode_color_png(disp: np.ndarray, vmin: float, vmax: float) -> bytes:
    """8-bit RGB PNG: disparity through OpenCV's turbo colour map over [vmin, vmax], clipped;
    invalid pixels (NaN, negative) black."""
    valid = np.isfinite(disp) & (disp >= 0)
    span = max(vmax - vmin, 1e-6)
    scaled = np.clip((np.nan_to_num(disp, nan=vmin) - vmin) / span, 0.0, 1.0)
    bgr = cv2.applyColorMap(np.rint(scaled * 255.0).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def points_from_disparity(disp: np.ndarray, *, q: np.ndarray, min_disparity: float, stride: int,
                          keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points in metres and the (N, 2) int (row, col) they came from, through
    OpenCV's 4x4 reprojection matrix ``q``: [X Y Z W] = Q [u v d 1], point = (X, Y, Z) / W.
    Pixels with d < ``min_disparity``, non-finite d, W <= 0, or ``keep`` False are left out."""
    rows = np.arange(0, disp.shape[0], stride)
    cols = np.arange(0, disp.shape[1], stride)
    d = disp[np.ix_(rows, cols)]
    v, u = np.meshgrid(rows.astype(np.float32), cols.astype(np.float32), indexing="ij")
    ok = np.isfinite(d) & (d >= min_disparity)
    if keep is not None:
        ok &= keep[np.ix_(rows, cols)]
    uvd1 = np.stack([u[ok], v[ok], d[ok].astype(np.float32), np.ones(int(ok.sum()), np.float32)], axis=0)
    xyzw = q.astype(np.float32) @ uvd1  # float32: at the pixel cap, float64 would need 0.4 GB here
    w = xyzw[3]
    front = w > 0
    pts = (xyzw[:3, front] / w[front]).T.astype(np.float32)
    rr, cc = np.nonzero(ok)
    where = np.stack([rows[rr], cols[cc]], axis=1)[front]
    return pts, where


# The float32 range the maths runs in: parameters whose depth or points leave it are refused
# before any work, rather than answered with inf or all-zero maps.
F32_TINY, F32_MAX = float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max)


def check_depth_parameters(fx: float, baseline: float, doffs: float, min_disparity: float) -> None:
    """Z = fx * baseline / (d + doffs) must stay finite and non-zero in float32 for d >= min_disparity."""
    fb = fx * baseline
    if not (F32_TINY <= fb <= F32_MAX * min_disparity) or abs(doffs) > F32_MAX:
        raise Problem("invalid-parameter", f"fx * baseline = {fx!r} * {baseline!r} (doffs {doffs!r}) puts depth outside "
                                           "the float32 range (Z would be 0 or infinite)")


def check_reprojection(q: np.ndarray, size: tuple[int, int], min_disparity: float) -> None:
    """Q applied in float32 at the image's corners, for the nearest and farthest disparity the
    image can hold, must give finite points, and not z = 0 everywhere."""
    with np.errstate(over="ignore"):
        q32 = q.astype(np.float32)
    if not np.all(np.isfinite(q32)) or np.any((q32 != 0) & (np.abs(q32) < F32_TINY)):
        # Subnormal entries too: flushed to zero on CPUs set to (onnxruntime, numba may set it).
        raise Problem("invalid-parameter", "Q has entries outside float32's normal range")
    h, w = size
    u, v, d = np.meshgrid([0.0, w - 1.0], [0.0, h - 1.0], [min_disparity, float(max(h, w))], indexing="ij")
    uvd1 = np.stack([u.ravel(), v.ravel(), d.ravel(), np.ones(u.size)]).astype(np.float32)
    with np.errstate(all="ignore"):
        xyzw = q32 @ uvd1
        front = xyzw[3] > 0
        pts = xyzw[:3, front] / xyzw[3, front]
    if not pts.size or not np.all(np.isfinite(pts)) or not np.any(pts[2] != 0):
        raise Problem("invalid-parameter", "Q gives no point in front of the camera, points outside the float32 "
                                           "range, or z = 0 everywhere, for this image's pixels and disparities")


def q_matrix(fx: float, fy: float, cx: float, cy: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """The reprojection matrix for a rectified pair with (possibly) unequal focal lengths:
    Z = fx * B / (d + doffs), X = (u - cx) Z / fx, Y = (v - cy) Z / fy."""
    return np.array([
        [1.0, 0.0, 0.0, -cx],
        [0.0, fx / fy, 0.0, -cy * fx / fy],
        [0.0, 0.0, 0.0, fx],
        [0.0, 0.0, 1.0 / baseline, doffs / baseline],
    ])


def encode_ply(points: np.ndarray, colors: np.ndarray | None) -> bytes:
    """Binary little-endian PLY: float x, y, z (metres) and, with ``colors`` (N, 3) uint8 RGB,
    uchar red, green, blue."""
    n = len(points)
    props = ["property float x", "property float y", "property float z"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        props += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    header = "\n".join(["ply", "format binary_little_endian 1.0", "comment dbstereo-service point cloud",
                        f"element vertex {n}", *props, "end_header"]) + "\n"
    rec = np.empty(n, dtype=fields)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    return header.encode("ascii") + rec.tobytes()


def rgb8(img: np.ndarray) -> np.ndarray:
    """A decoded image (gray or RGB, 8 or 16 bit) as (H, W, 3) uint8 RGB, for point colours."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return img
