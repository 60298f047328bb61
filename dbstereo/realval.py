"""The real validation pairs the project may use (never train on): the rig's rectified pairs
(OpenCV's stereo calibration sample) and Aloe, from the project's copy (``../shared/realval``)
or Debian's opencv-doc, whichever is there. Torch-free."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
REALVAL = ROOT.parent / "shared" / "realval"
OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")


def rig_folder() -> Path | None:
    """The folder of the rig's raw pairs (left01.jpg, right01.jpg, ...), or None."""
    return next((p for p in (REALVAL / "rig", OPENCV_DATA) if (p / "left01.jpg").exists()
                 and (p / "right01.jpg").exists()), None)


def aloe_views() -> tuple[Path, Path] | None:
    """Aloe's left and right view: the half-size Middlebury copy, else opencv-doc's aloeL/aloeR."""
    for left, right in ((REALVAL / "middlebury" / "aloe-half" / "im0.png", REALVAL / "middlebury" / "aloe-half" / "im1.png"),
                        (OPENCV_DATA / "aloeL.jpg", OPENCV_DATA / "aloeR.jpg")):
        if left.exists() and right.exists():
            return left, right
    return None


def real_pairs() -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left, right) RGB uint8: the rig's rectified pairs, then Aloe, as far as they exist."""
    from .rig_corners import rectified_pairs

    out = []
    folder = rig_folder()
    if folder is not None:
        names, rectified, *_ = rectified_pairs(folder)
        out += [(f"rig {name}", cv2.cvtColor(rl, cv2.COLOR_GRAY2RGB), cv2.cvtColor(rr, cv2.COLOR_GRAY2RGB))
                for (name, _, _), (rl, rr) in zip(names, rectified, strict=True)]
    aloe = aloe_views()
    if aloe is not None:
        left, right = (cv2.imread(str(p)) for p in aloe)
        if left is not None and right is not None:
            out.append(("aloe", cv2.cvtColor(left, cv2.COLOR_BGR2RGB), cv2.cvtColor(right, cv2.COLOR_BGR2RGB)))
    return out
