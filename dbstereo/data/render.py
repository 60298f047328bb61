"""Both views and exact ground truth from a stack of planar layers, then each view's own
photometric change: the last step every generator shares, so they all return one contract.

Left pixels sample each layer directly, right pixels invert x_r = x_l - d(x_l, y) analytically
(planes), and a disparity z-buffer makes the nearer surface win in each view.
"""

from __future__ import annotations

import cv2
import numpy as np

from .scene import Layer, SceneSpec


def render(layers: list[Layer], h: int, w: int) -> tuple[np.ndarray, ...]:
    """(left, right, left disparity, non-occluded mask) of ``layers`` in an h x w view."""
    left = np.zeros((h, w, 3), np.float32)
    right = np.zeros((h, w, 3), np.float32)
    disp_l = np.full((h, w), -np.inf, np.float32)
    disp_r = np.full((h, w), -np.inf, np.float32)
    id_l = np.full((h, w), -1, np.int32)
    id_r = np.full((h, w), -1, np.int32)
    for i, layer in enumerate(layers):
        bh, bw = layer.mask.shape
        ya, yb = max(0, layer.y0), min(h, layer.y0 + bh)
        if ya >= yb:
            continue
        # Left view: sample the layer where it is, keep it where it is nearest so far.
        xa, xb = max(0, layer.x0), min(w, layer.x0 + bw)
        if xa < xb:
            yy, xx = np.mgrid[ya:yb, xa:xb].astype(np.float32)
            d = layer.disparity_left(xx, yy).astype(np.float32)
            sub = (slice(ya - layer.y0, yb - layer.y0), slice(xa - layer.x0, xb - layer.x0))
            win = (layer.mask[sub] > 0.5) & (d > disp_l[ya:yb, xa:xb])
            left[ya:yb, xa:xb][win] = layer.texture[sub][win]
            disp_l[ya:yb, xa:xb][win] = d[win]
            id_l[ya:yb, xa:xb][win] = i
        # Right view: which point of this plane lands on each right pixel (x_r = x_l - d).
        dlo, dhi = layer.disparity_range()
        xa, xb = max(0, int(np.floor(layer.x0 - dhi)) - 1), min(w, int(np.ceil(layer.x0 + bw - dlo)) + 1)
        if xa >= xb:
            continue
        yy, xx = np.mgrid[ya:yb, xa:xb].astype(np.float32)
        xl = layer.left_x_of_right(xx, yy).astype(np.float32)
        mx, my = xl - layer.x0, yy - layer.y0
        m = cv2.remap(layer.mask, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        dr = xl - xx
        win = (m > 0.5) & (dr > disp_r[ya:yb, xa:xb])
        if win.any():
            tex = cv2.remap(layer.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            right[ya:yb, xa:xb][win] = tex[win]
            disp_r[ya:yb, xa:xb][win] = dr[win]
            id_r[ya:yb, xa:xb][win] = i
    # Non-occluded: the left pixel's surface is also the one seen at x - d in the right view.
    yy, xx = np.mgrid[0:h, 0:w]
    xr = np.rint(xx - disp_l).astype(np.int32)
    inside = (xr >= 0) & (xr < w)
    seen = np.zeros((h, w), bool)
    seen[inside] = id_r[yy[inside], xr[inside]] == id_l[inside]
    return left, right, disp_l, seen


def augment_view(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Per-view photometric change: brightness, contrast, gamma, colour, noise, blur."""
    img = img * rng.uniform(0.6, 1.4) + rng.uniform(-0.1, 0.1)
    mean = img.mean()
    img = (img - mean) * rng.uniform(0.7, 1.3) + mean
    img = img * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    img = np.clip(img, 0, 1) ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.3:
        k = int(rng.choice([3, 5]))
        img = cv2.GaussianBlur(img, (k, k), rng.uniform(0.3, 1.2))
    if rng.random() < 0.7:
        img = img + rng.normal(0, rng.uniform(0.002, 0.03), img.shape).astype(np.float32)
    return np.clip(img, 0, 1)


def specular(rng: np.random.Generator, left: np.ndarray, right: np.ndarray) -> None:
    """Glossy-looking highlights that move between views: the views disagree there, as on
    real shiny surfaces, and the network must learn to look past them."""
    h, w = left.shape[:2]
    for _ in range(int(rng.integers(1, 4))):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(5, 40)
        shift = rng.uniform(-15, 15)
        gain = rng.uniform(0.3, 0.9)
        yy, xx = np.ogrid[0:h, 0:w]
        for img, x0 in ((left, cx), (right, cx + shift)):
            img += gain * np.exp(-((xx - x0) ** 2 + (yy - cy) ** 2) / (2 * r**2))[..., None].astype(np.float32)


def render_pair(rng: np.random.Generator, layers: list[Layer], spec: SceneSpec,
                specular_chance: float) -> dict[str, np.ndarray]:
    """Both views and the ground truth of a layer stack, then (with ``spec.augment``) moving
    highlights at that chance and each view's own photometric change: the generators' common
    last step, so every generator returns the same contract."""
    left, right, disp, nonocc = render(layers, spec.height, spec.width)
    if spec.augment:
        if rng.random() < specular_chance:
            specular(rng, left, right)
        left, right = augment_view(rng, left), augment_view(rng, right)
    return {
        "left": (np.clip(left, 0, 1) * 255 + 0.5).astype(np.uint8),
        "right": (np.clip(right, 0, 1) * 255 + 0.5).astype(np.uint8),
        "disparity": disp.astype(np.float32),
        "nonocc": nonocc,
    }
