"""A moving stereo sequence with exact ground truth, from the generator's layers: the camera
translates (every surface moves by its own parallax, disparity x the step in baselines) and each
object moves on its own, sideways and towards the camera.

Why: a stream's temporal prior (runtime/temporal.py) must not lag real motion, and only a
sequence whose every frame has ground truth shows that: per frame, the stream's bad-2 against
the same frame sent alone (``python -m bench.stream``, tests/test_stream.py).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from . import textures
from .render import render
from .scene import Layer, SceneSpec, background_plane, box_of, layer_on, plane
from .shapes import shape_mask

# Room around the view that the background covers, so the camera's motion never uncovers its edge.
MARGIN = 48


def sequence_layers(rng: np.random.Generator, spec: SceneSpec, objects: int) -> tuple[list[Layer], float]:
    """A background wall with margin and ``objects`` objects before it, and the scene's top disparity."""
    h, w = spec.height, spec.width
    d_max = float(rng.uniform(24.0, min(spec.max_disparity * 0.6, 0.4 * w)))
    wp = w + int(np.ceil(d_max)) + 2
    back = background_plane(rng, spec, d_max, 0.3, slant=0.1)
    tex = textures.shaded_texture(rng, h + 2 * MARGIN, wp + 2 * MARGIN)
    layers = [Layer(back[0], back[1], back[2], w / 2, h / 2, -MARGIN, -MARGIN,
                    np.ones(tex.shape[:2], np.float32), tex)]
    while len(layers) < objects + 1:
        mask = shape_mask(rng, h, wp, scale=min(h, w))
        box = box_of(mask)
        if box is None:
            continue
        surface = plane(rng, 0.4 * d_max, d_max, h, w, slant=0.0)
        layers.append(layer_on(box, surface, mask, textures.shaded_texture(rng, *box.shape)))
    return layers, d_max


def moving_sequence(seed: int, frames: int = 10, spec: SceneSpec | None = None, objects: int = 4,
                    camera_step: tuple[float, float] = (0.03, 0.01), object_speed_px: float = 4.0,
                    approach: float = 0.03) -> list[dict[str, np.ndarray]]:
    """``frames`` frames of one scene: ``left``, ``right`` (uint8 RGB), ``disparity`` (the left
    view's, exact) and ``nonocc``. Per frame the camera moves by ``camera_step`` baselines (x, y),
    each object by up to ``object_speed_px`` px in x and y, and objects come closer by a factor of
    up to 1 + ``approach`` in disparity."""
    spec = spec or SceneSpec(384, 768, 192, augment=False)
    rng = np.random.default_rng([20261221, seed])
    layers, _ = sequence_layers(rng, spec, objects)
    velocity = [(0.0, 0.0, 1.0)] + [(float(rng.uniform(-1, 1) * object_speed_px),
                                     float(rng.uniform(-1, 1) * object_speed_px),
                                     float(1.0 + rng.uniform(0, approach))) for _ in layers[1:]]
    out = []
    for t in range(frames):
        moved = []
        for layer, (vx, vy, grow) in zip(layers, velocity, strict=True):
            d0 = layer.d0 * grow ** t
            # Parallax: a surface at disparity d moves by d px for each baseline the camera moves.
            dx = vx * t - d0 * camera_step[0] * t
            dy = vy * t - d0 * camera_step[1] * t
            ix, iy = int(round(dx)), int(round(dy))
            moved.append(replace(layer, d0=d0, x0=layer.x0 + ix, y0=layer.y0 + iy, cx=layer.cx + ix, cy=layer.cy + iy))
        left, right, disp, nonocc = render(moved, spec.height, spec.width)
        out.append({"left": (np.clip(left, 0, 1) * 255 + 0.5).astype(np.uint8),
                    "right": (np.clip(right, 0, 1) * 255 + 0.5).astype(np.uint8),
                    "disparity": disp.astype(np.float32), "nonocc": nonocc})
    return out
