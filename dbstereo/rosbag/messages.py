"""ROS messages to and from numpy: the images and camera_info a stereo bag holds, and the
disparity, depth and point cloud ``dbstereo bag`` writes. Works on rosbags' message objects of
ROS 1 (``K``, ``D``, ``seq``) and ROS 2 (``k``, ``d``) alike. Torch-free."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DISPARITY = "stereo_msgs/msg/DisparityImage"
POINTS = "sensor_msgs/msg/PointCloud2"
IMAGE_TYPES = (IMAGE, COMPRESSED)
ENCODINGS = ("mono8", "mono16", "rgb8", "bgr8")


class BagError(ValueError):
    """What is wrong with a bag or its messages, in words for the user (no traceback)."""


def field(msg: Any, name: str) -> Any:
    """A message field under its ROS 2 name, or its ROS 1 one (camera_info's ``K``, ``D``...)."""
    if hasattr(msg, name):
        return getattr(msg, name)
    return getattr(msg, name.upper())


def stamp_ns(msg: Any) -> int:
    """The header stamp in nanoseconds (ROS 2 ``sec``/``nanosec``, ROS 1 ``sec``/``nsec``)."""
    s = msg.header.stamp
    nanos = getattr(s, "nanosec", None)
    return int(s.sec) * 1_000_000_000 + int(nanos if nanos is not None else s.nsec)


@dataclass(frozen=True)
class CameraInfo:
    size: tuple[int, int]  # (width, height)
    k: np.ndarray  # 3x3
    d: np.ndarray
    r: np.ndarray  # 3x3
    p: np.ndarray  # 3x4
    distortion_model: str
    frame_id: str

    @property
    def rectified(self) -> bool:
        """Whether frames of this camera are already rectified (no distortion, R = I)."""
        return not np.any(self.d) and np.allclose(self.r, np.eye(3), atol=1e-9)


def camera_info(msg: Any) -> CameraInfo:
    k = np.asarray(field(msg, "k"), np.float64).reshape(3, 3)
    r = np.asarray(field(msg, "r"), np.float64).reshape(3, 3)
    p = np.asarray(field(msg, "p"), np.float64).reshape(3, 4)
    d = np.asarray(field(msg, "d"), np.float64).ravel()
    if not (np.isfinite(k).all() and np.isfinite(r).all() and np.isfinite(p).all() and np.isfinite(d).all()):
        raise BagError("a camera_info holds non-finite numbers")
    if p[0, 0] <= 0:
        raise BagError("a camera_info has no rectified projection P (P[0, 0] <= 0): the camera is not calibrated")
    return CameraInfo((int(msg.width), int(msg.height)), k, d, r, p, str(msg.distortion_model or "plumb_bob"),
                      str(msg.header.frame_id))


def decode_image(msg: Any, msgtype: str, mono16_shift: int | None = None) -> np.ndarray:
    """uint8 grey (H, W) or RGB (H, W, 3). mono16 is shifted right by ``mono16_shift`` bits
    (8 unless given: ``mono16_bits`` chooses it once per bag, so every frame gets one scale)."""
    if msgtype == COMPRESSED:
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise BagError(f"a CompressedImage ({msg.format!r}) does not decode")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        return _to_8bit(img, mono16_shift)
    return _to_8bit(raw_array(msg), mono16_shift)


def raw_array(msg: Any) -> np.ndarray:
    """A sensor_msgs/Image's pixels as they are: uint8 grey, uint8 RGB (bgr8 reordered) or uint16."""
    enc = str(msg.encoding).lower()
    if enc not in ENCODINGS:
        raise BagError(f"image encoding {msg.encoding!r} is not one of {', '.join(ENCODINGS)}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels, itemsize = (1, 2) if enc == "mono16" else ((1, 1) if enc == "mono8" else (3, 1))
    row = w * channels * itemsize
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if step < row or data.size < step * h:
        raise BagError(f"an Image of {w}x{h} {enc} holds {data.size} bytes (step {step}), fewer than it needs")
    rows = np.ascontiguousarray(data[: step * h].reshape(h, step)[:, :row])
    if enc == "mono16":
        return rows.view(">u2" if msg.is_bigendian else "<u2").astype(np.uint16).reshape(h, w)
    img = rows.reshape(h, w, channels) if channels == 3 else rows.reshape(h, w)
    return np.ascontiguousarray(img[..., ::-1]) if enc == "bgr8" else img


def mono16_bits(img16: np.ndarray) -> int:
    """Bits a 16-bit sensor uses (10, 12, 16...), from a frame's largest value."""
    return max(8, int(np.ceil(np.log2(float(img16.max()) + 1.0))))


def _to_8bit(img: np.ndarray, shift: int | None) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    if img.dtype != np.uint16:
        raise BagError(f"images of {img.dtype} are not supported")
    return np.clip(img >> (8 if shift is None else shift), 0, 255).astype(np.uint8)


def ros2_header(typestore, msg: Any):
    """A ROS 2 std_msgs/Header with ``msg``'s stamp and frame_id (``msg`` of ROS 1 or ROS 2)."""
    t = stamp_ns(msg)
    stamp = typestore.types["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
    return typestore.types["std_msgs/msg/Header"](stamp=stamp, frame_id=str(msg.header.frame_id))


def image_message(typestore, hdr, array: np.ndarray, encoding: str):
    """A sensor_msgs/Image of a C-contiguous array (32FC1, mono8, rgb8)."""
    a = np.ascontiguousarray(array)
    h, w = a.shape[:2]
    return typestore.types[IMAGE](header=hdr, height=h, width=w, encoding=encoding, is_bigendian=0,
                                  step=a.strides[0], data=a.view(np.uint8).ravel())


def valid_window(typestore, valid: np.ndarray):
    """The bounding box of the valid disparities (all zero when none is valid)."""
    roi = typestore.types["sensor_msgs/msg/RegionOfInterest"]
    ys, xs = np.nonzero(valid)
    if not ys.size:
        return roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return roi(x_offset=int(xs.min()), y_offset=int(ys.min()), height=int(ys.max() - ys.min() + 1),
               width=int(xs.max() - xs.min() + 1), do_rectify=False)


# Invalid disparities are written below min_disparity, as stereo_image_proc writes them.
INVALID_DISPARITY = -1.0
# The smallest step a disparity takes: the 16-bit PNG format's (1/256 px); the floats are finer.
DELTA_D = 1.0 / 256.0


def disparity_message(typestore, hdr, disparity: np.ndarray, f: float, t: float, max_disparity: float):
    valid = np.isfinite(disparity) & (disparity > 0)
    image = np.where(valid, disparity, INVALID_DISPARITY).astype(np.float32)
    return typestore.types[DISPARITY](header=hdr, image=image_message(typestore, hdr, image, "32FC1"), f=float(f),
                                      t=float(t), valid_window=valid_window(typestore, valid), min_disparity=0.0,
                                      max_disparity=float(max_disparity), delta_d=DELTA_D)


def depth_m(disparity: np.ndarray, f: float, t: float, doffs: float) -> np.ndarray:
    """Z = f T / (d + doffs) in metres (T in metres), NaN where the disparity is invalid."""
    d = disparity.astype(np.float64) + doffs
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.isfinite(d) & (d > 0), f * t / d, np.nan)
    return z.astype(np.float32)


def points_message(typestore, hdr, depth: np.ndarray, colour: np.ndarray, f: float, cx: float, cy: float):
    """An organised PointCloud2 (H x W) of x, y, z (metres, the rectified left camera's frame)
    and rgb packed into a float as PCL packs it; NaN where the depth is invalid."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    rgb = colour if colour.ndim == 3 else np.repeat(colour[..., None], 3, axis=2)
    packed = ((rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2].astype(np.uint32))
    cloud = np.empty((h, w), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    cloud["x"], cloud["y"], cloud["z"] = (u - cx) * depth / f, (v - cy) * depth / f, depth
    cloud["rgb"] = packed
    pf = typestore.types["sensor_msgs/msg/PointField"]
    fields = [pf(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(("x", "y", "z", "rgb"))]  # FLOAT32
    return typestore.types[POINTS](header=hdr, height=h, width=w, fields=fields, is_bigendian=False, point_step=16,
                                   row_step=16 * w, data=cloud.view(np.uint8).ravel(),
                                   is_dense=bool(np.isfinite(depth).all()))
