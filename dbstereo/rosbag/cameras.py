"""The rectified stereo camera of a camera_info pair, as stereo_image_proc has it: each raw
view is remapped with its own K, D, R and P (``initUndistortRectifyMap``); views already
rectified (D = 0, R = I) pass through. f and T come from the rectified P matrices. Torch-free."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .messages import BagError, CameraInfo

# OpenCV's distortion models for camera_info's ``distortion_model`` (fisheye needs its own maps).
PINHOLE_MODELS = ("plumb_bob", "rational_polynomial", "")


@dataclass
class StereoCameras:
    left: CameraInfo
    right: CameraInfo
    maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None  # None: already rectified

    @property
    def f(self) -> float:
        """The rectified focal length in pixels."""
        return float(self.left.p[0, 0])

    @property
    def t(self) -> float:
        """The baseline in P's units (metres in ROS), positive: -P_right[0, 3] / P_right[0, 0]."""
        return float(-self.right.p[0, 3] / self.right.p[0, 0])

    @property
    def cx(self) -> float:
        return float(self.left.p[0, 2])

    @property
    def cy(self) -> float:
        return float(self.left.p[1, 2])

    @property
    def doffs(self) -> float:
        """The rectified principal points' horizontal offset (right minus left; 0 for
        ``stereoRectify`` with zero disparity at infinity): depth is f T / (d + doffs)."""
        return float(self.right.p[0, 2] - self.left.p[0, 2])

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        for side, img, info in (("left", left, self.left), ("right", right, self.right)):
            if (img.shape[1], img.shape[0]) != info.size:
                raise BagError(f"a {side} frame is {img.shape[1]}x{img.shape[0]}, its camera_info says "
                               f"{info.size[0]}x{info.size[1]}")
        if self.maps is None:
            return left, right
        lx, ly, rx, ry = self.maps
        return (cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))


def stereo_cameras(left: CameraInfo, right: CameraInfo) -> StereoCameras:
    if left.size != right.size:
        raise BagError(f"the left camera_info is {left.size[0]}x{left.size[1]}, the right "
                       f"{right.size[0]}x{right.size[1]}: sizes must match")
    if not right.p[0, 3] < 0:
        raise BagError("the right camera_info's P[0, 3] (-f T) must be negative: is it the left camera's, or are "
                       "the topics swapped?")
    if left.rectified and right.rectified:
        return StereoCameras(left, right, None)
    maps: list[np.ndarray] = []
    for info in (left, right):
        if info.distortion_model not in PINHOLE_MODELS:
            raise BagError(f"distortion model {info.distortion_model!r} is not supported (plumb_bob, "
                           "rational_polynomial)")
        maps += cv2.initUndistortRectifyMap(info.k, info.d, info.r, info.p[:, :3], info.size, cv2.CV_16SC2)
    return StereoCameras(left, right, (maps[0], maps[1], maps[2], maps[3]))
