"""Textures for the scene generator: procedural ones and crops of ordinary photographs.

Photographs come from images that installed packages ship (scikit-image's data folder). Stereo
pairs with ground truth that ship there (the Middlebury motorcycle) are excluded: they must
never be seen by training, validation or tuning.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

_EXCLUDED = ("motorcycle", "stereo")


@lru_cache(maxsize=1)
def photo_library() -> tuple[np.ndarray, ...]:
    """RGB uint8 photographs >= 256 px, loaded once per process; empty if none are installed."""
    try:
        import skimage.data as skd
        from skimage.io import imread
    except ImportError:
        return ()
    folder = Path(skd.__file__).parent
    photos = []
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in {".png", ".jpg", ".jpeg"} or any(x in path.name for x in _EXCLUDED):
            continue
        img = imread(path)
        if img.dtype != np.uint8 or min(img.shape[:2]) < 256:
            continue
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        photos.append(np.ascontiguousarray(img[..., :3]))
    return tuple(photos)


def _smooth_noise(rng: np.random.Generator, h: int, w: int, cell: float, channels: int = 1) -> np.ndarray:
    """Value noise: random values on a coarse grid, bicubically upsampled. In [0, 1]."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    small = rng.random((gh, gw, channels), dtype=np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(big.reshape(h, w, channels), 0, 1)


def fractal_noise(rng: np.random.Generator, h: int, w: int, channels: int = 1) -> np.ndarray:
    octaves = rng.integers(2, 6)
    base = rng.uniform(2, 64)
    out = np.zeros((h, w, channels), np.float32)
    amp, total = 1.0, 0.0
    for i in range(octaves):
        out += amp * _smooth_noise(rng, h, w, max(1.0, base / 2**i), channels)
        total += amp
        amp *= rng.uniform(0.4, 0.8)
    return out / total


def _random_palette(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.random((n, 3), dtype=np.float32)


def colorize(gray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    a, b = _random_palette(rng, 2)
    g = gray[..., :1]
    return a * (1 - g) + b * g


def stripes(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    theta = rng.uniform(0, np.pi)
    period = rng.uniform(3, 40)
    phase = xx * np.cos(theta) + yy * np.sin(theta)
    wave = 0.5 + 0.5 * np.sin(2 * np.pi * phase / period)
    if rng.random() < 0.5:
        wave = (wave > 0.5).astype(np.float32)
    return colorize(wave[..., None], rng)


def checkers(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    s = int(rng.integers(3, 32))
    board = (((xx // s) + (yy // s)) % 2).astype(np.float32)
    return colorize(board[..., None], rng)


def gradient(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    theta = rng.uniform(0, 2 * np.pi)
    g = xx * np.cos(theta) + yy * np.sin(theta)
    g = (g - g.min()) / max(1e-6, float(np.ptp(g)))
    return colorize(g[..., None], rng)


def repeated(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A small random tile repeated: the classic ambiguity for matching."""
    th, tw = int(rng.integers(4, 24)), int(rng.integers(4, 24))
    tile = fractal_noise(rng, th, tw, 3)
    reps = np.tile(tile, (h // th + 1, w // tw + 1, 1))
    return reps[:h, :w]


def flat(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Near-textureless: one colour with faint noise."""
    c = _random_palette(rng, 1)[0]
    return np.clip(c + rng.normal(0, 0.01, (h, w, 3)).astype(np.float32), 0, 1)


def noise_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    if rng.random() < 0.5:
        return fractal_noise(rng, h, w, 3)
    return colorize(fractal_noise(rng, h, w, 1), rng)


def photo_crop(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    photos = photo_library()
    if not photos:
        return noise_texture(rng, h, w)
    img = photos[int(rng.integers(len(photos)))]
    scale = rng.uniform(0.5, 2.0)
    ph, pw = img.shape[:2]
    ch, cw = min(ph, max(8, int(h / scale))), min(pw, max(8, int(w / scale)))
    y0, x0 = int(rng.integers(0, ph - ch + 1)), int(rng.integers(0, pw - cw + 1))
    crop = img[y0 : y0 + ch, x0 : x0 + cw]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    out = cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
    # Hue/colour shift so the same photo gives many textures.
    return np.clip(out[..., rng.permutation(3)] * rng.uniform(0.6, 1.4, 3).astype(np.float32), 0, 1)


_KINDS = (
    (noise_texture, 0.34),
    (photo_crop, 0.30),
    (stripes, 0.08),
    (checkers, 0.05),
    (gradient, 0.06),
    (repeated, 0.07),
    (flat, 0.10),
)


def random_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) float32 in [0, 1] from a mix of texture kinds."""
    fns, probs = zip(*_KINDS, strict=True)
    p = np.array(probs) / sum(probs)
    tex = fns[int(rng.choice(len(fns), p=p))](rng, h, w)
    if rng.random() < 0.3:  # mix in fine detail so few surfaces are perfectly smooth
        tex = np.clip(tex + (fractal_noise(rng, h, w, 1) - 0.5) * rng.uniform(0.05, 0.3), 0, 1)
    return tex.astype(np.float32)


def shaded_texture(rng: np.random.Generator, h: int, wp: int, photos: bool = False) -> np.ndarray:
    """A surface texture (a photo crop with ``photos``) under its own soft illumination most of
    the time; the shading is on the surface, so both views see it."""
    tex = photo_crop(rng, h, wp) if photos else random_texture(rng, h, wp)
    if rng.random() < 0.7:
        shade = 0.55 + 0.45 * fractal_noise(rng, h, wp, 1)
        tex = tex * shade
    return tex
