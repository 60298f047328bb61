"""Stereo pairs whose left view is an ordinary photograph, unchanged.

Why: the layered generator pastes a texture on each floating plane, so every object boundary
is also a texture boundary and the image statistics across edges are our own. Real pairs look
like photographs everywhere. Here the left view *is* a photo crop; it is cut into objects
along its own edges (graph-based segments, grouped into a few connected-looking regions), each
object gets a plane in front of a slanted background plane, and the right view is rendered
from those planes with the same exact z-buffer as the layered generator. What the right view
sees behind an object (disocclusion) is filled with another texture, as in Watson et al.,
"Learning Stereo from Single Images" (2020), but without a monocular depth network: depth
follows segment boundaries, which is where real depth edges usually are.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import textures
from .render import render_pair
from .scene import Layer, SceneSpec, background_layer, background_plane, box_of, layer_on, plane

# Mean |horizontal Sobel| of a segment's pixels (grey in [0, 1]) below which it stays on the
# background plane: about the 25th percentile of the objects this generator cuts.
MIN_SEGMENT_TEXTURE = 0.04


def _segments(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """(h, w) int labels of graph-based segments, computed at half size for speed."""
    from skimage.segmentation import felzenszwalb

    h, w = img.shape[:2]
    small = cv2.resize(img, (max(8, w // 2), max(8, h // 2)), interpolation=cv2.INTER_AREA)
    labels = felzenszwalb(small, scale=float(rng.uniform(100, 800)), sigma=0.8,
                          min_size=max(20, small.shape[0] * small.shape[1] // 400))
    return cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)


def _objects(rng: np.random.Generator, labels: np.ndarray, texture: np.ndarray, count: int) -> list[np.ndarray]:
    """Group segments into up to ``count`` objects by the nearest of ``count`` random seeds to
    each segment's centroid, so an object is several segments (a leaf and its shadowed side)
    and its outline follows the photo's edges. Nearly featureless segments (a black sky, a
    blown-out wall) join no object: nothing in either view could say how far such a segment
    is, and a loss on it only teaches guessing; on the background plane it is at least
    continuous with its surroundings. Returns the object masks, largest first."""
    h, w = labels.shape
    n = int(labels.max()) + 1
    flat = labels.ravel()
    ys, xs = np.mgrid[0:h, 0:w]
    area = np.maximum(np.bincount(flat, minlength=n).astype(np.float64), 1)
    cy = np.bincount(flat, ys.ravel(), minlength=n) / area
    cx = np.bincount(flat, xs.ravel(), minlength=n) / area
    textured = np.bincount(flat, texture.ravel(), minlength=n) / area >= MIN_SEGMENT_TEXTURE
    seeds = np.stack([rng.uniform(0, h, count), rng.uniform(0, w, count)], 1)
    owner = np.argmin((cy[:, None] - seeds[None, :, 0]) ** 2 + (cx[:, None] - seeds[None, :, 1]) ** 2, 1)
    owner[~textured] = -1
    object_of_pixel = owner[labels]
    masks = [(object_of_pixel == k) for k in range(count)]
    return sorted((m for m in masks if m.any()), key=lambda m: -int(m.sum()))


def generate_photo_pair(rng: np.random.Generator, spec: SceneSpec = SceneSpec()) -> dict[str, np.ndarray]:
    """Same contract as ``synthetic.generate_pair``: uint8 RGB ``left``/``right``, dense float32
    ``disparity`` on the left view, bool ``nonocc``."""
    h, w = spec.height, spec.width
    d_cap = max(9.0, min(spec.max_disparity - 1.0, 0.5 * w))
    d_max = float(np.exp(rng.uniform(np.log(8.0), np.log(d_cap))))
    pad = int(np.ceil(d_max)) + 2
    wp = w + pad
    photo = textures.photo_crop(rng, h, wp)
    # Background plane: far, gently slanted, often like a floor (disparity growing downwards).
    bd0, bgx, bgy = background_plane(rng, spec, d_max, 0.4, slant=0.2)
    if rng.random() < 0.4:
        bgy = abs(bgy)
    texture = np.abs(cv2.Sobel(cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY), cv2.CV_32F, 1, 0, ksize=3))
    masks = _objects(rng, _segments(rng, photo), texture, int(rng.integers(3, 12)))
    # The largest group stays on the background plane; most others come forward.
    objects = [m for m in masks[1:] if rng.random() < 0.8]
    hidden = np.zeros((h, wp), bool)
    for m in objects:
        hidden |= m
    # What the background holds behind the objects: only the right view ever sees it there.
    fill = textures.random_texture(rng, h, wp)
    background = np.where(hidden[..., None], fill, photo).astype(np.float32)
    layers: list[Layer] = [background_layer((bd0, bgx, bgy), background, spec)]
    for m in objects:
        box = box_of(m)
        assert box is not None  # _objects keeps non-empty masks only
        # In front of the background everywhere on its box, so the left view stays the photo.
        # (numpy corners: the floor and so the plane's slopes stay float64, as in the data the
        # shipped models were trained on.)
        corners = [(x, y) for x in np.array((box.x0, box.x1)) for y in np.array((box.y0, box.y1))]
        floor = max(bd0 + bgx * (x - w / 2) + bgy * (y - h / 2) for x, y in corners) + 1.0
        if floor >= d_max - 1.0:
            continue
        surface = plane(rng, floor, d_max, h, w, slant=float(rng.choice([0.0, 0.05, 0.2])))
        # plane's slopes keep d within [floor, d_max] for any |x - cx| <= w, so on this box too.
        layers.append(layer_on(box, surface, m, photo[box.y0:box.y1, box.x0:box.x1].copy()))
    return render_pair(rng, layers, spec, specular_chance=0.15)
