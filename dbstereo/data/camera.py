"""What a real camera does to a clean rendering: a training-only sensor model.

Why: the generator renders noise-free views with light photometric differences, while robot
cameras are grey, noisy (shot noise that grows with the signal, read noise that dominates in low
light), exposed and gamma-corrected differently per view, vignetted, blurred and compressed. A
network that never saw this follows the noise from frame to frame. Each effect has its own
chance; ``camera`` applies them to a uint8 RGB pair and returns uint8 RGB views (a grey sensor's
three channels identical, as the service replicates grey input).
"""

from __future__ import annotations

import cv2
import numpy as np

# Chances per pair; tuned to cover, not to imitate one camera.
P_GREY = 0.35
P_VIGNETTE = 0.3
P_DEFOCUS = 0.2
P_MOTION = 0.1
P_NOISE = 0.85
P_JPEG = 0.3


def _grey(img: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.repeat(g[..., None], 3, axis=2)


def _vignette(h: int, w: int, strength: float, rng: np.random.Generator) -> np.ndarray:
    """A radial falloff (cos^4-like), centred near the image centre, 1 at the centre."""
    cy, cx = h * rng.uniform(0.4, 0.6), w * rng.uniform(0.4, 0.6)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((yy - cy) ** 2 + (xx - cx) ** 2) / float(cy**2 + cx**2)
    return (1.0 - strength * r2).astype(np.float32)[..., None]


def _motion_kernel(rng: np.random.Generator) -> np.ndarray:
    length = int(rng.integers(3, 8))
    line = np.zeros((length, length), np.float32)
    line[length // 2, :] = 1.0
    m = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
    k = np.asarray(cv2.warpAffine(line, m, (length, length)), np.float32)
    return (k / max(float(k.sum()), 1e-6)).astype(np.float32)


def _shot_read_noise(linear: np.ndarray, full_well: float, read_sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Linear intensity in [0, 1] -> with Poisson-like shot noise (variance x / full_well, as
    electrons over a full well) and Gaussian read noise (``read_sigma`` in linear units)."""
    sigma = np.sqrt(np.clip(linear, 0.0, 1.0) / full_well + read_sigma**2)
    return linear + sigma * rng.standard_normal(linear.shape, dtype=np.float32)


def camera(rng: np.random.Generator, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB views -> the same scene as a real camera pair might record it."""
    grey = rng.random() < P_GREY
    h, w = left.shape[:2]
    vignette = rng.random() < P_VIGNETTE
    v_strength = float(rng.uniform(0.1, 0.45))
    noise = rng.random() < P_NOISE
    # Gain: low light means few electrons per full scale (strong shot noise) and read noise that
    # the gain amplifies. Both views share the sensor model, with their own exposure.
    full_well = float(np.exp(rng.uniform(np.log(40.0), np.log(3000.0))))
    read_sigma = float(rng.uniform(0.3, 3.5)) / 255.0 * (1.0 + 2.0 * (full_well < 150))
    base_gamma = float(rng.uniform(1.8, 2.4))
    defocus = rng.random() < P_DEFOCUS
    motion = rng.random() < P_MOTION
    jpeg = rng.random() < P_JPEG
    quality = int(rng.integers(40, 96))
    out = []
    for img in (left, right):
        x = _grey(img) if grey else img
        lin: np.ndarray = (x.astype(np.float32) / 255.0) ** 2.2  # back to (roughly) linear light
        gain = float(rng.uniform(0.8, 1.2))
        lin = lin * gain
        if not grey:
            lin = lin * rng.uniform(0.9, 1.1, size=3).astype(np.float32)
        if vignette:
            lin = lin * _vignette(h, w, v_strength * float(rng.uniform(0.8, 1.2)), rng)
        if defocus:
            lin = cv2.GaussianBlur(lin, (0, 0), float(rng.uniform(0.4, 1.4)))
        if motion:
            lin = cv2.filter2D(lin, -1, _motion_kernel(rng))
        if noise:
            # A grey sensor's noise is one plane, replicated; a colour sensor's is per channel.
            plane = lin[..., :1] if grey else lin
            plane = _shot_read_noise(plane, full_well, read_sigma, rng)
            lin = np.repeat(plane, 3, axis=2) if grey else plane
        gamma = base_gamma * float(rng.uniform(0.93, 1.07))
        y = np.clip(lin, 0.0, 1.0) ** (1.0 / gamma)
        y8: np.ndarray = np.clip(y * 255.0 + 0.5, 0, 255).astype(np.uint8)
        if jpeg:
            ok, buf = cv2.imencode(".jpg", y8, [cv2.IMWRITE_JPEG_QUALITY, quality])
            dec = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
            if dec is not None:
                y8 = _grey(dec) if grey else dec
        out.append(np.ascontiguousarray(y8))
    return out[0], out[1]


def shifted(sample: dict[str, np.ndarray], dy: int, dx: int) -> dict[str, np.ndarray]:
    """The same pair seen by a camera moved by whole pixels: every array shifted by (dy, dx)
    (content at (y, x) moves to (y + dy, x + dx)); the border it uncovers is replicated in the
    views and invalid in the ground truth."""
    out = {}
    for key, a in sample.items():
        pad = [(max(dy, 0), max(-dy, 0)), (max(dx, 0), max(-dx, 0))] + [(0, 0)] * (a.ndim - 2)
        p = np.pad(a, pad, mode="edge") if key in ("left", "right") else np.pad(a, pad)
        h, w = a.shape[:2]
        y0, x0 = max(-dy, 0), max(-dx, 0)
        out[key] = np.ascontiguousarray(p[y0 : y0 + h, x0 : x0 + w])
    return out
