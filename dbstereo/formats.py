"""Disparity file formats: PFM, KITTI 16-bit PNG, Middlebury PFM. numpy + OpenCV only (the
service encodes its PNG responses with ``encode_kitti_png``)."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

KITTI_SCALE = 256.0


def read_pfm(path: str | Path) -> np.ndarray:
    """Returns (H, W) or (H, W, 3) float32, top row first."""
    with open(path, "rb") as f:
        header = f.readline().strip()
        if header not in (b"PF", b"Pf"):
            raise ValueError(f"{path}: not a PFM file (header {header[:8]!r})")
        channels = 3 if header == b"PF" else 1
        dims = f.readline()
        while dims.startswith(b"#"):
            dims = f.readline()
        m = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", dims)
        if not m:
            raise ValueError(f"{path}: malformed PFM dimensions {dims!r}")
        w, h = int(m.group(1)), int(m.group(2))
        scale = float(f.readline().strip())
        dtype = "<f4" if scale < 0 else ">f4"
        data = np.frombuffer(f.read(w * h * channels * 4), dtype=dtype)
    if data.size != w * h * channels:
        raise ValueError(f"{path}: truncated PFM ({data.size} of {w * h * channels} values)")
    shape = (h, w, 3) if channels == 3 else (h, w)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: str | Path, data: np.ndarray, little_endian: bool = True) -> None:
    data = np.asarray(data, dtype=np.float32)
    if data.ndim == 3 and data.shape[2] == 3:
        header = b"PF"
    elif data.ndim == 2:
        header = b"Pf"
    else:
        raise ValueError(f"PFM holds (H, W) or (H, W, 3), got {data.shape}")
    h, w = data.shape[:2]
    dtype = "<f4" if little_endian else ">f4"
    with open(path, "wb") as f:
        f.write(header + b"\n")
        f.write(f"{w} {h}\n".encode())
        f.write(f"{-1.0 if little_endian else 1.0}\n".encode())
        f.write(np.flipud(data).astype(dtype).tobytes())


def disparity_to_kitti(disp: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """float disparity -> uint16 round(d * 256); invalid -> 0; a valid pixel is never 0."""
    disp = np.asarray(disp, dtype=np.float32)
    ok = np.isfinite(disp) & (disp >= 0)
    if valid is not None:
        ok &= valid
    values = np.clip(np.round(np.where(ok, disp, 0) * KITTI_SCALE), 1, 65535)
    return np.where(ok, values, 0).astype(np.uint16)


def kitti_to_disparity(png: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint16 KITTI array -> (disparity float32, valid bool)."""
    if png.dtype != np.uint16:
        raise ValueError(f"KITTI disparity PNGs are uint16, got {png.dtype}")
    valid = png > 0
    return png.astype(np.float32) / KITTI_SCALE, valid


# A 16-bit disparity or depth map's low byte is noise to zlib's string matching: Huffman coding
# alone gives the same size (-2 % to +1 % against level 1 on Aloe, two rig pairs and a textured
# 640x480 pair) in 0.6-0.7x the time (15-24 against 24-35 ms per map). The service's responses.
FAST_16BIT_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]


def encode_kitti_png(disp: np.ndarray, valid: np.ndarray | None = None, level: int | None = None) -> bytes:
    """KITTI PNG bytes; level None: FAST_16BIT_PNG, else that zlib level (smaller files, slower)."""
    params = FAST_16BIT_PNG if level is None else [cv2.IMWRITE_PNG_COMPRESSION, level]
    ok, buf = cv2.imencode(".png", disparity_to_kitti(disp, valid), params)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_kitti_png(path: str | Path, disp: np.ndarray, valid: np.ndarray | None = None) -> None:
    Path(path).write_bytes(encode_kitti_png(disp, valid, level=3))


def read_kitti_png(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if png is None:
        raise ValueError(f"{path}: cannot read PNG")
    return kitti_to_disparity(png)


def read_middlebury_disparity(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Middlebury PFM: +inf marks unknown. Returns (disparity with inf kept, valid)."""
    disp = read_pfm(path)
    return disp, np.isfinite(disp) & (disp > 0)


def write_middlebury_disparity(path: str | Path, disp: np.ndarray, valid: np.ndarray) -> None:
    write_pfm(path, np.where(valid, disp, np.inf).astype(np.float32))
