"""Procedural stereo scenes in the spirit of FlyingThings3D.

A scene is a background plus layered objects; each object is a planar disparity surface
d(x, y) = d0 + gx (x - cx) + gy (y - cy) with its own texture and shading. Both views are
rendered from that description: left pixels sample each layer directly, right pixels invert
x_r = x_l - d(x_l, y) analytically (planes), and a disparity z-buffer makes the nearer surface
win in each view. Ground truth is exact, occlusion is exact, and everything is seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import textures

SPLITS = {"train": 0, "val": 1, "test": 2}


@dataclass(frozen=True)
class SceneSpec:
    height: int = 256
    width: int = 512
    max_disparity: int = 192
    min_objects: int = 4
    max_objects: int = 18
    augment: bool = True
    # "photos": every surface is a crop of an ordinary photograph (for looking at real-image
    # behaviour); "photo-scenes": photo_scenes.py's generator; the default mixes procedural
    # textures and photos.
    textures: str = "mixed"
    # Chance that the background is a floor seen from above: disparity growing steeply towards
    # the bottom rows, as the ground in front of a robot. Training streams only: at 0 (the
    # default) no extra random draw is made, so the fixed val/test splits stay the same pairs.
    floors: float = 0.0
    # Chance of a hard scene (hard_scenes.py: a near repetitive board before a weakly textured
    # wall). Training streams only, like ``floors``: at 0 no extra random draw is made.
    hard: float = 0.0


@dataclass
class _Layer:
    """A planar surface. ``mask`` and ``texture`` cover only its bounding box, whose top-left
    corner is (x0, y0) in (extended) left-view coordinates; that keeps generation cheap."""

    d0: float
    gx: float
    gy: float
    cx: float
    cy: float
    x0: int
    y0: int
    mask: np.ndarray  # (bh, bw) float32 in {0, 1}
    texture: np.ndarray  # (bh, bw, 3) float32

    def disparity_left(self, xx: np.ndarray, yy: np.ndarray) -> np.ndarray:
        return self.d0 + self.gx * (xx - self.cx) + self.gy * (yy - self.cy)

    def left_x_of_right(self, xr: np.ndarray, yy: np.ndarray) -> np.ndarray:
        """Solve x_r = x - d(x, y) for x on this plane."""
        return (xr + self.d0 - self.gx * self.cx + self.gy * (yy - self.cy)) / (1.0 - self.gx)

    def disparity_range(self) -> tuple[float, float]:
        bh, bw = self.mask.shape
        corners = [(self.x0, self.y0), (self.x0 + bw, self.y0), (self.x0, self.y0 + bh), (self.x0 + bw, self.y0 + bh)]
        ds = [self.disparity_left(np.array(x, np.float32), np.array(y, np.float32)) for x, y in corners]
        return float(min(ds)), float(max(ds))


def _plane(rng: np.random.Generator, d_lo: float, d_hi: float, h: int, w: int, slant: float) -> tuple:
    d0 = rng.uniform(d_lo, d_hi)
    room = max(0.0, min(d0 - d_lo, d_hi - d0))
    gx = rng.uniform(-1, 1) * min(slant, room / w * 0.9)
    gy = rng.uniform(-1, 1) * min(slant, room / h * 0.9)
    return d0, gx, gy


def _floor(rng: np.random.Generator, d_max: float, h: int, w: int) -> tuple[float, float, float]:
    """(d0, gx, gy) of a ground plane centred on the image: from d_top at the top row to
    d_bottom at the bottom (up to d_max, so up to about 0.7 px per row at 256 rows), a
    slight roll in x."""
    d_bottom = rng.uniform(0.5, 1.0) * d_max
    d_top = rng.uniform(0.05, 0.4) * d_bottom
    gy = (d_bottom - d_top) / h
    gx = rng.uniform(-1, 1) * min(0.05, d_top / w)
    return 0.5 * (d_top + d_bottom), gx, gy


def background_plane(rng: np.random.Generator, spec: SceneSpec, d_max: float, hi_share: float,
                     slant: float) -> tuple[float, float, float]:
    """The background's (d0, gx, gy): a floor with chance ``spec.floors``, else a far, gently
    slanted plane (a wall) with disparities up to ``hi_share * d_max``."""
    h, w = spec.height, spec.width
    if spec.floors > 0 and rng.random() < spec.floors:
        return _floor(rng, d_max, h, w)
    return _plane(rng, 0.5, max(1.0, hi_share * d_max), h, w, slant=slant)


def _shape_mask(rng: np.random.Generator, h: int, wp: int, scale: float) -> np.ndarray:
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


def _shaded_texture(rng: np.random.Generator, h: int, wp: int, photos: bool = False) -> np.ndarray:
    tex = textures.photo_crop(rng, h, wp) if photos else textures.random_texture(rng, h, wp)
    if rng.random() < 0.7:  # illumination lives on the surface, so it is the same in both views
        shade = 0.55 + 0.45 * textures.fractal_noise(rng, h, wp, 1)
        tex = tex * shade
    return tex


def _render(layers: list[_Layer], h: int, w: int) -> tuple[np.ndarray, ...]:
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


def _augment_view(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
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


def _specular(rng: np.random.Generator, left: np.ndarray, right: np.ndarray) -> None:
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


def generate_pair(rng: np.random.Generator, spec: SceneSpec = SceneSpec()) -> dict[str, np.ndarray]:
    """One stereo pair: ``left``/``right`` (H, W, 3) uint8 RGB, ``disparity`` (H, W) float32 on
    the left view (dense, every pixel valid), ``nonocc`` (H, W) bool."""
    if spec.hard > 0 and rng.random() < spec.hard:
        from .hard_scenes import generate_hard_pair

        return generate_hard_pair(rng, spec)
    h, w = spec.height, spec.width
    # Scene depth range: log-uniform, so most scenes have moderate disparities (as real rigs
    # and FlyingThings do) and a tail reaches the maximum.
    d_cap = max(9.0, min(spec.max_disparity - 1.0, 0.5 * w))
    d_max = float(np.exp(rng.uniform(np.log(8.0), np.log(d_cap))))
    pad = int(np.ceil(d_max)) + 2
    wp = w + pad
    layers: list[_Layer] = []
    # Background: far, gently slanted (a floor or wall), textured, covering the whole canvas.
    bd0, bgx, bgy = background_plane(rng, spec, d_max, 0.3, slant=0.15)
    photos = spec.textures == "photos"
    background = _shaded_texture(rng, h, wp, photos)
    layers.append(_Layer(bd0, bgx, bgy, w / 2, h / 2, 0, 0, np.ones((h, wp), np.float32), background))
    for _ in range(int(rng.integers(spec.min_objects, spec.max_objects + 1))):
        mask = _shape_mask(rng, h, wp, scale=min(h, w))
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            continue
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        cx, cy = float(xs.mean()), float(ys.mean())
        d0, gx, gy = _plane(rng, 0.5, d_max, h, w, slant=rng.choice([0.0, 0.05, 0.3]))
        tex = _shaded_texture(rng, int(y1 - y0), int(x1 - x0), photos)
        layers.append(_Layer(d0, gx, gy, cx, cy, int(x0), int(y0), mask[y0:y1, x0:x1].copy(), tex))
    return render_pair(rng, layers, spec, specular_chance=0.25)


def render_pair(rng: np.random.Generator, layers: list[_Layer], spec: SceneSpec,
                specular_chance: float) -> dict[str, np.ndarray]:
    """Both views and the ground truth of a layer stack, then (with ``spec.augment``) moving
    highlights at that chance and each view's own photometric change: the generators' common
    last step, so every generator returns the same contract."""
    left, right, disp, nonocc = _render(layers, spec.height, spec.width)
    if spec.augment:
        if rng.random() < specular_chance:
            _specular(rng, left, right)
        left, right = _augment_view(rng, left), _augment_view(rng, right)
    return {
        "left": (np.clip(left, 0, 1) * 255 + 0.5).astype(np.uint8),
        "right": (np.clip(right, 0, 1) * 255 + 0.5).astype(np.uint8),
        "disparity": disp.astype(np.float32),
        "nonocc": nonocc,
    }


def pair_rng(split: str, index: int, seed: int = 0) -> np.random.Generator:
    """Pair ``index`` of ``split`` is always the same pair; splits never share a seed."""
    return np.random.default_rng([SPLITS[split], seed, index])
