"""What a generated scene is made of: its size and recipe (``SceneSpec``), planar layers, and the
planes, floors and backgrounds every generator draws them from. One place builds layers, so the
layered, hard and photo generators differ only in what they put on them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


Plane = tuple[float, float, float]  # (d0, gx, gy): d(x, y) = d0 + gx (x - cx) + gy (y - cy)


@dataclass
class Layer:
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


@dataclass(frozen=True)
class Box:
    """A silhouette's bounding box (rows y0:y1, columns x0:x1) and centroid (cx, cy)."""

    y0: int
    y1: int
    x0: int
    x1: int
    cx: float
    cy: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.y1 - self.y0, self.x1 - self.x0


def box_of(mask: np.ndarray) -> Box | None:
    """The box of a full-canvas mask's nonzero pixels; None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return Box(int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1, float(xs.mean()), float(ys.mean()))


def layer_on(box: Box, plane: Plane, mask: np.ndarray, texture: np.ndarray) -> Layer:
    """The layer of a full-canvas ``mask`` cut to its ``box``, centred on the box's centroid;
    ``texture`` already covers the box."""
    d0, gx, gy = plane
    cut = mask[box.y0:box.y1, box.x0:box.x1].astype(np.float32)
    return Layer(d0, gx, gy, box.cx, box.cy, box.x0, box.y0, cut, texture)


def background_layer(plane: Plane, texture: np.ndarray, spec: SceneSpec) -> Layer:
    """The layer covering the whole (extended) canvas ``texture``, centred on the view."""
    d0, gx, gy = plane
    h, wp = texture.shape[:2]
    return Layer(d0, gx, gy, spec.width / 2, spec.height / 2, 0, 0, np.ones((h, wp), np.float32), texture)


def plane(rng: np.random.Generator, d_lo: float, d_hi: float, h: int, w: int, slant: float) -> Plane:
    """A plane through a disparity drawn in [d_lo, d_hi] whose slopes keep it inside that range
    for any |x - cx| <= w and |y - cy| <= h."""
    d0 = rng.uniform(d_lo, d_hi)
    room = max(0.0, min(d0 - d_lo, d_hi - d0))
    gx = rng.uniform(-1, 1) * min(slant, room / w * 0.9)
    gy = rng.uniform(-1, 1) * min(slant, room / h * 0.9)
    return d0, gx, gy


def floor(rng: np.random.Generator, d_max: float, h: int, w: int) -> Plane:
    """A ground plane centred on the image: from d_top at the top row to d_bottom at the bottom
    (up to d_max, so up to about 0.7 px per row at 256 rows), a slight roll in x."""
    d_bottom = rng.uniform(0.5, 1.0) * d_max
    d_top = rng.uniform(0.05, 0.4) * d_bottom
    gy = (d_bottom - d_top) / h
    gx = rng.uniform(-1, 1) * min(0.05, d_top / w)
    return 0.5 * (d_top + d_bottom), gx, gy


def background_plane(rng: np.random.Generator, spec: SceneSpec, d_max: float, hi_share: float,
                     slant: float) -> Plane:
    """The background's plane: a floor with chance ``spec.floors``, else a far, gently slanted
    plane (a wall) with disparities up to ``hi_share * d_max``."""
    h, w = spec.height, spec.width
    if spec.floors > 0 and rng.random() < spec.floors:
        return floor(rng, d_max, h, w)
    return plane(rng, 0.5, max(1.0, hi_share * d_max), h, w, slant=slant)
