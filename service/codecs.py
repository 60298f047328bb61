"""Image decoding with limits checked on the header first, and response encoding.

``image_header`` reads only the header (format and size) so the pixel cap is enforced before
any pixel is decoded; OpenCV then does the (GIL-releasing, fast) full decode.
"""

from __future__ import annotations

import io

import cv2
import numpy as np

from dbstereo.formats import FAST_16BIT_PNG, encode_kitti_png

from .image_header import HeaderError, image_size, jpeg_markers, sniff_format
from .problems import Problem


def read_header(data: bytes, field: str, max_pixels: int, max_side: int) -> tuple[str, int, int]:
    """(format, width, height) from the header alone; raises Problem for bad input."""
    if not data:
        raise Problem("invalid-image", f"'{field}' is empty")
    fmt = sniff_format(data)
    if fmt is None:
        raise Problem("unsupported-media-type", f"'{field}' is not PNG, JPEG, BMP, TIFF or WebP")
    try:
        width, height = image_size(data, fmt)
    except HeaderError as e:
        raise Problem("invalid-image", f"'{field}' has a corrupt {fmt} header: {e}") from None
    if width <= 0 or height <= 0:
        raise Problem("invalid-image", f"'{field}' reports {width}x{height} pixels")
    if width * height > max_pixels or max(width, height) > max_side:
        raise Problem(
            "image-too-large",
            f"'{field}' is {width}x{height} = {width * height} pixels; the limit is {max_pixels} pixels "
            f"and {max_side} per side",
        )
    return fmt, width, height


def jpeg_scan_count(data: bytes, stop_after: int) -> int:
    """Start-of-scan segments in a JPEG, counted by walking its markers (no decoding); stops
    counting past ``stop_after``. A progressive file has a handful of scans; a "scan bomb"
    repeats one thousands of times, and each repeat costs a full pass of the decoder."""
    scans = 0
    for marker, _ in jpeg_markers(data):
        if marker == 0xDA:
            scans += 1
            if scans > stop_after:
                break
    return scans


def decode_image(data: bytes, field: str, max_pixels: int, max_side: int, max_jpeg_scans: int = 64) -> np.ndarray:
    """Bytes -> (H, W) or (H, W, 3) RGB array, uint8 or uint16 as stored (alpha dropped)."""
    fmt, width, height = read_header(data, field, max_pixels, max_side)
    if fmt == "JPEG" and (scans := jpeg_scan_count(data, max_jpeg_scans)) > max_jpeg_scans:
        raise Problem("invalid-image", f"'{field}' is a JPEG with more than {max_jpeg_scans} scans ({scans} counted "
                                       "so far): refused before decoding")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:  # the decoder's own limits (OPENCV_IO_MAX_IMAGE_PIXELS), corrupt data
        raise Problem("invalid-image", f"'{field}': the {fmt} data could not be decoded "
                                       f"({str(e).strip().splitlines()[-1][:200]})") from None
    if img is None:
        raise Problem("invalid-image", f"'{field}': the {fmt} data could not be decoded")
    if img.shape[0] != height or img.shape[1] != width:
        raise Problem("invalid-image", f"'{field}': header says {width}x{height}, data is {img.shape[1]}x{img.shape[0]}")
    if img.dtype not in (np.uint8, np.uint16):
        raise Problem("invalid-image", f"'{field}': {img.dtype} samples are not supported (8 or 16 bit only)")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif img.shape[2] in (1, 2):  # gray, gray + alpha
            img = img[..., 0]
        else:
            raise Problem("invalid-image", f"'{field}': {img.shape[2]} channels are not supported")
    return img


def encode_npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


def encode_disparity_png(disp: np.ndarray) -> bytes:
    """KITTI encoding: uint16 = round(d * 256), 0 = invalid."""
    return encode_kitti_png(disp, np.isfinite(disp) & (disp >= 0))


def depth_from_disparity(disp: np.ndarray, fx: float, baseline: float, doffs: float, min_disparity: float) -> np.ndarray:
    """Z = fx * B / (d + doffs) in metres; 0 where d < min_disparity or d + doffs <= 0."""
    denom = disp + np.float32(doffs)
    ok = (disp >= min_disparity) & (denom > 0) & np.isfinite(disp)
    depth = np.zeros_like(disp, dtype=np.float32)
    np.divide(np.float32(fx * baseline), denom, out=depth, where=ok)
    return depth


def encode_depth_png(depth_m: np.ndarray) -> bytes:
    """uint16 millimetres (ROS REP 118); 0 = invalid, and so is anything beyond 65.535 m."""
    mm = np.rint(depth_m * 1000.0)
    mm = np.where((mm >= 1) & (mm <= 65535), mm, 0).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm, FAST_16BIT_PNG)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
