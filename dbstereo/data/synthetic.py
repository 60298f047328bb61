"""Procedural stereo scenes in the spirit of FlyingThings3D.

A scene is a background plus layered objects; each object is a planar disparity surface
d(x, y) = d0 + gx (x - cx) + gy (y - cy) with its own texture and shading (scene.py), rendered
into both views with exact ground truth and occlusion (render.py). Everything is seeded.
"""

from __future__ import annotations

import numpy as np

from . import textures
from .hard_scenes import generate_hard_pair
from .render import render_pair
from .scene import Layer, SceneSpec, background_layer, background_plane, box_of, layer_on, plane
from .shapes import shape_mask

__all__ = ["SPLITS", "SceneSpec", "generate_pair", "pair_rng"]

SPLITS = {"train": 0, "val": 1, "test": 2}


def generate_pair(rng: np.random.Generator, spec: SceneSpec = SceneSpec()) -> dict[str, np.ndarray]:
    """One stereo pair: ``left``/``right`` (H, W, 3) uint8 RGB, ``disparity`` (H, W) float32 on
    the left view (dense, every pixel valid), ``nonocc`` (H, W) bool."""
    if spec.hard > 0 and rng.random() < spec.hard:
        return generate_hard_pair(rng, spec)
    h, w = spec.height, spec.width
    # Scene depth range: log-uniform, so most scenes have moderate disparities (as real rigs
    # and FlyingThings do) and a tail reaches the maximum.
    d_cap = max(9.0, min(spec.max_disparity - 1.0, 0.5 * w))
    d_max = float(np.exp(rng.uniform(np.log(8.0), np.log(d_cap))))
    wp = w + int(np.ceil(d_max)) + 2
    # Background: far, gently slanted (a floor or wall), textured, covering the whole canvas.
    back = background_plane(rng, spec, d_max, 0.3, slant=0.15)
    photos = spec.textures == "photos"
    layers: list[Layer] = [background_layer(back, textures.shaded_texture(rng, h, wp, photos), spec)]
    for _ in range(int(rng.integers(spec.min_objects, spec.max_objects + 1))):
        mask = shape_mask(rng, h, wp, scale=min(h, w))
        box = box_of(mask)
        if box is None:
            continue
        surface = plane(rng, 0.5, d_max, h, w, slant=rng.choice([0.0, 0.05, 0.3]))
        layers.append(layer_on(box, surface, mask, textures.shaded_texture(rng, *box.shape, photos)))
    return render_pair(rng, layers, spec, specular_chance=0.25)


def pair_rng(split: str, index: int, seed: int = 0) -> np.random.Generator:
    """Pair ``index`` of ``split`` is always the same pair; splits never share a seed."""
    return np.random.default_rng([SPLITS[split], seed, index])
