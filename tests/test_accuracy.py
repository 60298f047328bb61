"""End to end with the shipped default model: a generated pair with a known disparity field
through the real app must come back accurate (mean error < 1.5 px on valid pixels)."""

from __future__ import annotations

import io

import numpy as np
from conftest import png_bytes

from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng


def test_known_disparity_field_through_the_app(client):
    manifest = client.get("/v1/models").json()["models"][0]
    assert manifest["training"].get("weights") == "trained", "the shipped default model must be trained"
    p = generate_pair(pair_rng("val", 0), SceneSpec(256, 512, 192, min_objects=3, max_objects=8, augment=False))
    files = {"left": ("l.png", png_bytes(p["left"]), "image/png"), "right": ("r.png", png_bytes(p["right"]), "image/png")}
    r = client.post("/v1/disparity", files=files, data={"format": "npy"})
    assert r.status_code == 200
    disp = np.load(io.BytesIO(r.content))
    gt = p["disparity"]
    valid = (gt > 0) & (gt < 192)
    err = np.abs(disp - gt)[valid]
    assert err.mean() < 1.5, f"mean error {err.mean():.2f} px, gt range {gt.min():.1f}..{gt.max():.1f}"
