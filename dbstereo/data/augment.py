"""Training-only corruptions that real stereo rigs produce and the generator does not.

Why: the generator's views are perfectly rectified, losslessly stored and fully visible in
both images; real pairs are not. Applied in the training stream only, so the fixed val/test
splits (and every card computed on them) stay the same pairs.
"""

from __future__ import annotations

import cv2
import numpy as np


def _misalign(rng: np.random.Generator, right: np.ndarray) -> np.ndarray:
    """Imperfect rectification: the right view shifted vertically by up to 1 px and rotated by
    up to 0.2 degrees about a random point (disparity ground truth left as it is: the error
    this makes is a fraction of a pixel, like the rig's)."""
    h, w = right.shape[:2]
    centre = (float(rng.uniform(0, w)), float(rng.uniform(0, h)))
    m = cv2.getRotationMatrix2D(centre, float(rng.uniform(-0.2, 0.2)), 1.0)
    m[1, 2] += float(rng.uniform(-1.0, 1.0))
    return cv2.warpAffine(right, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _jpeg(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 96))])
    out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else None
    return img if out is None else out


def _erase(rng: np.random.Generator, right: np.ndarray) -> np.ndarray:
    """Occluding patches in the right view only (CREStereo/RAFT-Stereo's eraser): the network
    must fill in from context where the match is gone."""
    h, w = right.shape[:2]
    out = right.copy()
    fill = right.reshape(-1, 3).mean(0)
    for _ in range(int(rng.integers(1, 3))):
        ph, pw = int(rng.integers(h // 16, h // 4)), int(rng.integers(w // 16, w // 4))
        y, x = int(rng.integers(0, h - ph)), int(rng.integers(0, w - pw))
        out[y : y + ph, x : x + pw] = fill
    return out


def realistic(rng: np.random.Generator, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB views -> the same views with each corruption applied at its own chance."""
    if rng.random() < 0.5:
        right = _misalign(rng, right)
    if rng.random() < 0.3:
        right = _erase(rng, right)
    if rng.random() < 0.4:
        left, right = _jpeg(rng, left), _jpeg(rng, right)
    return left, right
