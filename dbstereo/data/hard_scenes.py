"""The scenes real rigs meet and the layered generator rarely makes: a near, repetitive target
(a calibration board, tiles, bricks, a grille, shelving, text) at 60-190 px of disparity in front
of a large weakly textured wall or floor, seen with vignetting and a different exposure in each
view. Training stream only (``SceneSpec.hard``), so the fixed val/test splits stay the pairs
every card was measured on.

Why: on a real rig's calibration pairs the networks matched the board one or more periods off
(a near object reported as a far one) and confidently so; a repetitive pattern's period can only
be decided from its borders and surroundings, which the network must be shown."""

from __future__ import annotations

import cv2
import numpy as np

from . import textures
from .render import render_pair
from .scene import SceneSpec, background_layer, background_plane, box_of, layer_on, plane
from .shapes import board_mask, shape_mask


def calibration_board(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A printed chessboard (or circle grid) on a white sheet: square size 6-48 px."""
    s = float(rng.uniform(6, 48))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    x0, y0 = rng.uniform(0, s, 2)
    cols = np.floor((xx - x0) / s)
    rows = np.floor((yy - y0) / s)
    if rng.random() < 0.8:
        board = ((cols + rows) % 2).astype(np.float32)
    else:  # circles on a grid
        fx, fy = (xx - x0) / s - cols - 0.5, (yy - y0) / s - rows - 0.5
        board = (np.hypot(fx, fy) > 0.3).astype(np.float32)
    # The white margin around the pattern: the cue that tells its period.
    nx, ny = int(rng.integers(4, 12)), int(rng.integers(3, 9))
    cx, cy = w / 2 + rng.uniform(-0.2, 0.2) * w, h / 2 + rng.uniform(-0.2, 0.2) * h
    inside = (np.abs(xx - cx) < nx * s / 2) & (np.abs(yy - cy) < ny * s / 2)
    board = np.where(inside, board, 1.0)
    ink, paper = rng.uniform(0.0, 0.25), rng.uniform(0.7, 1.0)
    gray = ink + (paper - ink) * board
    return np.repeat(gray[..., None], 3, axis=2).astype(np.float32)


def grid_pattern(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Tiles, bricks, a grille or shelving: a cell of 8-64 px with thin joints."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cw, ch = float(rng.uniform(8, 64)), float(rng.uniform(8, 64))
    kind = rng.choice(["tiles", "bricks", "grille", "shelves"])
    if kind == "bricks":
        ch = cw * rng.uniform(0.3, 0.6)
        row = np.floor(yy / ch)
        xx = xx + (row % 2) * cw / 2
    if kind == "shelves":
        cw = float(rng.uniform(4, 16))
        ch = float(rng.uniform(30, 90))
    joint = rng.uniform(1, 4)
    fx, fy = np.mod(xx, cw), np.mod(yy, ch)
    lines = ((fx < joint) | (fy < joint)).astype(np.float32)
    if kind == "grille":
        lines = ((fx < cw * 0.4) | (fy < joint)).astype(np.float32)
    a, b = rng.random(3).astype(np.float32), rng.random(3).astype(np.float32)
    tex = a * (1 - lines[..., None]) + b * lines[..., None]
    # Each cell a slightly different shade, as real tiles and books are.
    cell = (np.floor(xx / cw) * 7919 + np.floor(yy / ch) * 104729) % 97 / 97.0
    return np.clip(tex * (0.85 + 0.3 * cell[..., None]), 0, 1).astype(np.float32)


def text_pattern(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Lines of printed text: repeated letter shapes at one pitch."""
    img = np.full((h, w), 255, np.uint8)
    scale = float(rng.uniform(0.4, 1.6))
    pitch = int(30 * scale) + 4
    chars = "ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 "
    for y in range(pitch, h, pitch):
        line = "".join(chars[int(i)] for i in rng.integers(0, len(chars), w // max(4, int(12 * scale)) + 2))
        cv2.putText(img, line, (2, y), cv2.FONT_HERSHEY_SIMPLEX, scale, 0, max(1, int(2 * scale)), cv2.LINE_AA)
    gray = img.astype(np.float32) / 255.0
    return textures.colorize(gray[..., None], rng).astype(np.float32)


def repetitive_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """One of the repetitive kinds, rotated by up to 30 degrees."""
    kind = rng.choice(4, p=[0.4, 0.3, 0.15, 0.15])
    big = int(np.ceil(np.hypot(h, w))) + 2
    if kind == 0:
        tex = calibration_board(rng, big, big)
    elif kind == 1:
        tex = grid_pattern(rng, big, big)
    elif kind == 2:
        tex = text_pattern(rng, big, big)
    else:
        tex = textures.stripes(rng, big, big)
    angle = float(rng.uniform(-30, 30)) if rng.random() < 0.7 else 0.0
    m = cv2.getRotationMatrix2D((big / 2, big / 2), angle, 1.0)
    m[:, 2] = m[:, 2] - np.array([(big - w) / 2, (big - h) / 2])
    return cv2.warpAffine(tex, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def weak_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A wall, floor or table: one colour, a faint low-frequency shading and fine grain."""
    c = rng.uniform(0.15, 0.9, 3).astype(np.float32)
    shade = 0.85 + 0.3 * textures.fractal_noise(rng, h, w, 1)
    grain = rng.normal(0, rng.uniform(0.003, 0.02), (h, w, 1)).astype(np.float32)
    return np.clip(c * shade + grain, 0, 1).astype(np.float32)


def vignette(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Lens falloff towards the corners (up to 40 % darker), each view its own."""
    h, w = img.shape[:2]
    yy, xx = np.ogrid[0:h, 0:w]
    cx, cy = w / 2 + rng.uniform(-0.1, 0.1) * w, h / 2 + rng.uniform(-0.1, 0.1) * h
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.25 * (h * h + w * w))
    fall = 1 - rng.uniform(0.0, 0.4) * r2
    return img * np.clip(fall, 0.4, 1)[..., None].astype(np.float32)


def generate_hard_pair(rng: np.random.Generator, spec: SceneSpec) -> dict[str, np.ndarray]:
    """One hard pair (same contract as synthetic.generate_pair): a weakly textured or ordinary
    background, one or two near repetitive boards at 60-190 px, a few ordinary objects."""
    h, w = spec.height, spec.width
    d_cap = max(20.0, min(spec.max_disparity - 2.0, 0.6 * w))
    d_max = float(rng.uniform(min(90.0, d_cap), d_cap))
    wp = w + int(np.ceil(d_max)) + 2
    back = background_plane(rng, spec, d_max, 0.35, slant=0.15)
    background = weak_texture(rng, h, wp) if rng.random() < 0.6 else textures.shaded_texture(rng, h, wp)
    layers = [background_layer(back, background, spec)]
    for _ in range(int(rng.integers(1, 3))):
        mask = board_mask(rng, h, wp, w)
        box = box_of(mask)
        if box is None:
            continue
        surface = plane(rng, 0.6 * d_max, d_max, h, w, slant=0.1)
        tex = repetitive_texture(rng, *box.shape)
        if rng.random() < 0.5:
            tex = tex * (0.6 + 0.4 * textures.fractal_noise(rng, *box.shape, 1))
        layers.append(layer_on(box, surface, mask, tex.astype(np.float32)))
    for _ in range(int(rng.integers(0, 6))):
        mask = shape_mask(rng, h, wp, scale=min(h, w) * 0.6)
        box = box_of(mask)
        if box is None:
            continue
        surface = plane(rng, 0.5, d_max, h, w, slant=0.05)
        layers.append(layer_on(box, surface, mask, textures.shaded_texture(rng, *box.shape)))
    pair = render_pair(rng, layers, spec, specular_chance=0.15)
    for key in ("left", "right"):
        img = vignette(rng, pair[key].astype(np.float32) / 255.0)
        pair[key] = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return pair
