"""One dataset interface over the generator and the datasets users keep on disk.

Every sample is a dict of numpy arrays: ``left``/``right`` (H, W, 3) uint8 RGB, ``disparity``
(H, W) float32 on the left view (non-finite or <= 0 = unknown), ``valid`` (H, W) bool.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from ..formats import read_kitti_png, read_middlebury_disparity, read_pfm
from .photo_scenes import generate_photo_pair
from .synthetic import SceneSpec, generate_pair, pair_rng

Sample = dict[str, np.ndarray]


def read_rgb(path: str | Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: cannot read image")
    return np.ascontiguousarray(img[..., ::-1])


class PairList:
    """A dataset on disk: a list of (left, right, disparity) paths and a disparity reader."""

    def __init__(self, name: str, triples: list[tuple[str, str, str]], read_disp: Callable) -> None:
        if not triples:
            raise FileNotFoundError(f"{name}: no stereo pairs found")
        self.name = name
        self.triples = triples
        self.read_disp = read_disp

    def __len__(self) -> int:
        return len(self.triples)

    def __getitem__(self, i: int) -> Sample:
        lp, rp, dp = self.triples[i]
        disp, valid = self.read_disp(dp)
        return {"left": read_rgb(lp), "right": read_rgb(rp), "disparity": disp, "valid": valid}


def _pfm_disparity(path: str) -> tuple[np.ndarray, np.ndarray]:
    d = read_pfm(path)
    d = d[..., 0] if d.ndim == 3 else d
    return d, np.isfinite(d) & (d > 0)


def sceneflow(root: str, split: str = "train") -> PairList:
    """FlyingThings3D / Monkaa / Driving in the official layout (frames_cleanpass or
    frames_finalpass + disparity, PFM); FlyingThings' TRAIN/TEST folders pick the split."""
    triples = []
    for left in sorted(glob.glob(os.path.join(root, "**", "frames_*pass", "**", "left", "*.png"), recursive=True)):
        parts = Path(left).parts
        if "TRAIN" in parts and split != "train" or "TEST" in parts and split == "train":
            continue
        right = left.replace(f"{os.sep}left{os.sep}", f"{os.sep}right{os.sep}")
        pass_dir = next(p for p in parts if p.startswith("frames_"))
        disp = left.replace(pass_dir, "disparity").replace(".png", ".pfm")
        if os.path.exists(right) and os.path.exists(disp):
            triples.append((left, right, disp))
    return PairList("sceneflow", triples, _pfm_disparity)


def kitti(root: str, split: str = "train") -> PairList:
    """KITTI 2015 (image_2/image_3/disp_occ_0) and KITTI 2012 (colored_0/colored_1/disp_occ)."""
    triples = []
    for ldir, rdir, ddir in (("image_2", "image_3", "disp_occ_0"), ("colored_0", "colored_1", "disp_occ")):
        for left in sorted(glob.glob(os.path.join(root, "**", ldir, "*_10.png"), recursive=True)):
            right = left.replace(ldir, rdir)
            disp = left.replace(ldir, ddir)
            if os.path.exists(right) and os.path.exists(disp):
                triples.append((left, right, disp))
    return PairList("kitti", triples, read_kitti_png)


def _scene_folders(root: str, left: str, right: str, disp: str) -> list[tuple[str, str, str]]:
    """Every folder under root holding the three files (Middlebury / ETH3D layout)."""
    return [
        (os.path.join(d, left), os.path.join(d, right), os.path.join(d, disp))
        for d in sorted(glob.glob(os.path.join(root, "**", ""), recursive=True))
        if all(os.path.exists(os.path.join(d, f)) for f in (left, right, disp))
    ]


def middlebury(root: str, split: str = "train") -> PairList:
    """Middlebury 2014 scene folders: im0.png, im1.png, disp0.pfm (+inf = unknown)."""
    return PairList("middlebury", _scene_folders(root, "im0.png", "im1.png", "disp0.pfm"), read_middlebury_disparity)


def eth3d(root: str, split: str = "train") -> PairList:
    """ETH3D two-view: im0.png, im1.png, disp0GT.pfm (inf = unknown)."""
    return PairList("eth3d", _scene_folders(root, "im0.png", "im1.png", "disp0GT.pfm"), read_middlebury_disparity)


class SyntheticSplit:
    """A fixed split of generated pairs (``val``/``test``: always the same pairs), or the
    open-ended ``train`` stream (any index is a new, reproducible pair)."""

    def __init__(self, split: str = "test", count: int = 200, height: int = 384, width: int = 768,
                 max_disparity: int = 192, seed: int = 0, textures: str = "mixed") -> None:
        self.name = f"synthetic-{split}" if textures == "mixed" else f"{textures}-{split}"
        self.split, self.count, self.seed = split, count, seed
        self.spec = SceneSpec(height, width, max_disparity, textures=textures)

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> Sample:
        if not 0 <= i < self.count:
            raise IndexError(i)
        return self.sample(i, self.spec)

    def sample(self, i: int, spec: SceneSpec) -> Sample:
        make = generate_photo_pair if spec.textures == "photo-scenes" else generate_pair
        p = make(pair_rng(self.split, i, self.seed), spec)
        return {"left": p["left"], "right": p["right"], "disparity": p["disparity"],
                "valid": np.ones_like(p["nonocc"]), "nonocc": p["nonocc"]}


_LOADERS = {"sceneflow": sceneflow, "kitti": kitti, "middlebury": middlebury, "eth3d": eth3d}


GENERATED = ("synthetic", "photos", "photo-scenes")


def is_generated(spec: str) -> bool:
    """Whether a data spec has a generated source (whose pairs --split, --count and the size shape)."""
    return any(p.strip().partition(":")[0] in GENERATED for p in spec.split(","))


def parse_spec(spec: str, split: str = "train", count: int = 200, height: int = 384, width: int = 768,
               max_disparity: int = 192) -> list:
    """``synthetic[:N]``, ``photos[:N]`` (layered scenes textured only with photographs),
    ``photo-scenes[:N]`` (left view = a photograph, cut into objects along its edges), ``sceneflow:PATH``,
    ``kitti:PATH``, ``middlebury:PATH``, ``eth3d:PATH``; comma-separated to mix."""
    sources: list[SyntheticSplit | PairList] = []
    for part in filter(None, (p.strip() for p in spec.split(","))):
        kind, _, arg = part.partition(":")
        if kind in GENERATED:
            n = int(arg) if arg else count
            textures = "mixed" if kind == "synthetic" else kind
            sources.append(SyntheticSplit(split, n, height, width, max_disparity, textures=textures))
        elif kind in _LOADERS:
            if not arg:
                raise ValueError(f"{kind} needs a path: {kind}:PATH")
            sources.append(_LOADERS[kind](arg, split))
        else:
            raise ValueError(f"unknown data source {kind!r}; use synthetic, photos, photo-scenes or one of {sorted(_LOADERS)}")
    if not sources:
        raise ValueError("empty data spec")
    return sources


def random_crop(sample: Sample, rng: np.random.Generator, height: int, width: int) -> Sample:
    h, w = sample["left"].shape[:2]
    if h < height or w < width:  # pad small images (KITTI is 375 high) with invalid pixels
        ph, pw = max(0, height - h), max(0, width - w)
        sample = {k: np.pad(v, ((0, ph), (0, pw)) + ((0, 0),) * (v.ndim - 2)) for k, v in sample.items()}
        h, w = sample["left"].shape[:2]
    y, x = int(rng.integers(0, h - height + 1)), int(rng.integers(0, w - width + 1))
    return {k: np.ascontiguousarray(v[y : y + height, x : x + width]) for k, v in sample.items()}
