"""Object silhouettes on the (extended) canvas: the masks that layers are cut from."""

from __future__ import annotations

import cv2
import numpy as np

from . import textures


def shape_mask(rng: np.random.Generator, h: int, wp: int, scale: float) -> np.ndarray:
    """One object silhouette: polygon, ellipse, blob or thin structure."""
    mask = np.zeros((h, wp), np.uint8)
    cx, cy = rng.uniform(0, wp), rng.uniform(0, h)
    size = scale * rng.uniform(0.08, 0.45)
    kind = rng.choice(["polygon", "ellipse", "blob", "thin", "thin"], p=[0.32, 0.22, 0.18, 0.14, 0.14])
    if kind == "polygon":
        n = int(rng.integers(3, 10))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = size * rng.uniform(0.4, 1.0, n)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
        cv2.fillPoly(mask, [pts], 1)
    elif kind == "ellipse":
        axes = (max(2, int(size * rng.uniform(0.3, 1))), max(2, int(size * rng.uniform(0.3, 1))))
        cv2.ellipse(mask, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, 1, -1)
    elif kind == "blob":
        bh, bw = max(8, int(2 * size)), max(8, int(2 * size))
        noise = textures.fractal_noise(rng, bh, bw, 1)[..., 0]
        yy, xx = np.mgrid[0:bh, 0:bw]
        fall = 1 - np.hypot((yy - bh / 2) / (bh / 2), (xx - bw / 2) / (bw / 2))
        blob = ((noise * 0.6 + fall * 0.8) > 0.75).astype(np.uint8)
        y0, x0 = int(cy - bh / 2), int(cx - bw / 2)
        ys, xs = slice(max(0, y0), min(h, y0 + bh)), slice(max(0, x0), min(wp, x0 + bw))
        mask[ys, xs] = blob[ys.start - y0 : ys.stop - y0, xs.start - x0 : xs.stop - x0]
    else:
        style = rng.choice(["bars", "grid", "spokes", "wires"])
        thick = int(rng.integers(1, 5))
        span = size * 2
        if style in ("bars", "grid"):
            theta = rng.uniform(0, np.pi)
            gap = rng.uniform(thick + 3, 24)
            n = int(rng.integers(3, 12))
            dirs = [theta, theta + np.pi / 2] if style == "grid" else [theta]
            for th in dirs:
                nx, ny = np.cos(th + np.pi / 2), np.sin(th + np.pi / 2)
                for k in range(n):
                    off = (k - n / 2) * gap
                    px, py = cx + nx * off, cy + ny * off
                    p0 = (int(px - np.cos(th) * span), int(py - np.sin(th) * span))
                    p1 = (int(px + np.cos(th) * span), int(py + np.sin(th) * span))
                    cv2.line(mask, p0, p1, 1, thick)
        elif style == "spokes":
            n = int(rng.integers(6, 24))
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 1):
                cv2.line(mask, (int(cx), int(cy)), (int(cx + span * np.cos(a)), int(cy + span * np.sin(a))), 1, thick)
            cv2.circle(mask, (int(cx), int(cy)), int(span), 1, thick + 1)
        else:
            for _ in range(int(rng.integers(1, 5))):
                path = np.cumsum(rng.normal(0, span / 3, (6, 2)), 0) + [cx, cy]
                cv2.polylines(mask, [path.astype(np.int32)], False, 1, thick)
    return mask.astype(np.float32)


def board_mask(rng: np.random.Generator, h: int, wp: int, w: int) -> np.ndarray:
    """A large quadrilateral (a board held up, a tiled wall section, a shelf) with a mild
    perspective: 25-80 % of the view's width."""
    mask = np.zeros((h, wp), np.uint8)
    bw, bh = rng.uniform(0.25, 0.8) * w, rng.uniform(0.3, 0.95) * h
    cx, cy = rng.uniform(0.25, 0.95) * w, rng.uniform(0.3, 0.7) * h
    corners = np.array([[-bw, -bh], [bw, -bh], [bw, bh], [-bw, bh]], np.float32) / 2
    corners += rng.uniform(-0.08, 0.08, (4, 2)).astype(np.float32) * [bw, bh]
    cv2.fillPoly(mask, [(corners + [cx, cy]).astype(np.int32)], 1)
    return mask.astype(np.float32)
