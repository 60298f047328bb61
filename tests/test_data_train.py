"""Generator invariants, loaders on fixture files, training (steps, exact resume, gloo DDP),
evaluation and preview."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dbstereo.data.datasets import eth3d, kitti, middlebury, parse_spec, random_crop, sceneflow
from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng
from dbstereo.formats import write_kitti_png, write_middlebury_disparity, write_pfm
from dbstereo.training.trainer import TrainConfig, train

SPEC = SceneSpec(96, 192, max_disparity=64, augment=False)


def warp_right_to_left(right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    h, w = disp.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(right.astype(np.float32), xx - disp, yy, cv2.INTER_LINEAR)


def test_right_view_is_left_warped_by_ground_truth():
    errs_visible, errs_occluded = [], []
    for i in range(6):
        p = generate_pair(pair_rng("val", i), SPEC)
        d, nonocc = p["disparity"], p["nonocc"]
        assert d.dtype == np.float32 and np.isfinite(d).all() and (d > 0).all() and d.max() < 64
        err = np.abs(warp_right_to_left(p["right"], d) - p["left"]).mean(-1)
        errs_visible.append(np.median(err[nonocc]))
        if (~nonocc).sum() > 50:
            errs_occluded.append(np.median(err[~nonocc]))
    assert np.median(errs_visible) < 3.0, errs_visible  # 0-255 scale: interpolation only
    assert errs_occluded and np.median(errs_occluded) > 3 * np.median(errs_visible)


def test_occlusion_mask_marks_left_border_and_hidden_pixels():
    p = generate_pair(pair_rng("val", 1), SPEC)
    d, nonocc = p["disparity"], p["nonocc"]
    xx = np.arange(d.shape[1])[None, :].repeat(d.shape[0], 0)
    assert not nonocc[(xx - d) < -1].any(), "pixels that leave the right image must be masked"
    assert 0.3 < nonocc.mean() < 1.0


def test_seeded_and_splits_disjoint():
    a = generate_pair(pair_rng("test", 5), SPEC)
    b = generate_pair(pair_rng("test", 5), SPEC)
    c = generate_pair(pair_rng("val", 5), SPEC)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["left"], c["left"])


def test_augmentation_changes_views_differently():
    spec = SceneSpec(96, 192, max_disparity=64, augment=True)
    p = generate_pair(pair_rng("train", 3), spec)
    q = generate_pair(pair_rng("train", 3), SPEC)
    np.testing.assert_array_equal(p["disparity"], q["disparity"])  # photometrics never touch geometry
    assert np.abs(p["left"].astype(int) - q["left"]).mean() > 1


def _img(path: Path, rng, h=40, w=64):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))


def test_loaders_read_each_layout(tmp_path):
    rng = np.random.default_rng(0)
    disp = rng.uniform(1, 30, (40, 64)).astype(np.float32)
    # SceneFlow (FlyingThings3D layout)
    for side in ("left", "right"):
        _img(tmp_path / "sf/frames_cleanpass/TRAIN/A/0000" / side / "0006.png", rng)
    (tmp_path / "sf/disparity/TRAIN/A/0000/left").mkdir(parents=True)
    write_pfm(tmp_path / "sf/disparity/TRAIN/A/0000/left/0006.pfm", disp)
    s = sceneflow(str(tmp_path / "sf"))[0]
    np.testing.assert_allclose(s["disparity"], disp)
    assert s["valid"].all() and s["left"].shape == (40, 64, 3)
    with pytest.raises(FileNotFoundError):
        sceneflow(str(tmp_path / "sf"), split="test")
    # KITTI 2015
    sparse = disp.copy()
    sparse[::2] = 0
    _img(tmp_path / "kitti/training/image_2/000000_10.png", rng)
    _img(tmp_path / "kitti/training/image_3/000000_10.png", rng)
    (tmp_path / "kitti/training/disp_occ_0").mkdir(parents=True)
    write_kitti_png(tmp_path / "kitti/training/disp_occ_0/000000_10.png", sparse, sparse > 0)
    k = kitti(str(tmp_path / "kitti"))[0]
    assert not k["valid"][::2].any() and k["valid"][1::2].all()
    np.testing.assert_allclose(k["disparity"][k["valid"]], sparse[sparse > 0], atol=1 / 256)
    # Middlebury 2014 and ETH3D
    valid = rng.random((40, 64)) > 0.2
    for name, dfile, loader in (("mb/Adirondack", "disp0.pfm", middlebury), ("eth/delivery", "disp0GT.pfm", eth3d)):
        _img(tmp_path / name / "im0.png", rng)
        _img(tmp_path / name / "im1.png", rng)
        write_middlebury_disparity(tmp_path / name / dfile, disp, valid)
        m = loader(str(tmp_path / name.split("/")[0]))[0]
        np.testing.assert_array_equal(m["valid"], valid)
    # One interface: a comma-separated mix
    mixed = parse_spec(f"sceneflow:{tmp_path / 'sf'},kitti:{tmp_path / 'kitti'},synthetic:3")
    assert [len(x) for x in mixed] == [1, 1, 3]
    crop = random_crop(k, np.random.default_rng(0), 32, 32)
    assert crop["left"].shape == (32, 32, 3) and crop["valid"].shape == (32, 32)
    with pytest.raises(ValueError, match="unknown data source"):
        parse_spec("flickr:/x")


@pytest.mark.slow
def test_a_few_steps_reduce_the_loss_on_a_fixed_batch():
    from dbstereo.net.model import DBStereo

    torch.manual_seed(0)
    ps = [generate_pair(pair_rng("train", 100 + i), SceneSpec(64, 128, max_disparity=48)) for i in range(2)]
    left = torch.stack([torch.from_numpy(p["left"]).permute(2, 0, 1).float() / 255 for p in ps])
    right = torch.stack([torch.from_numpy(p["right"]).permute(2, 0, 1).float() / 255 for p in ps])
    gt = torch.stack([torch.from_numpy(p["disparity"]) for p in ps])
    model = DBStereo("tiny")
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(25):
        loss = model.loss(model(left, right), gt)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def _cfg(out: Path, **kw) -> TrainConfig:
    base = dict(variant="tiny", steps=4, batch=2, crop="64x128", out=str(out), workers=0, log_every=1, ckpt_every=100,
                max_disparity=64, threads=1)
    return TrainConfig(**{**base, **kw})


def _losses(out: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in map(json.loads, (out / "log.jsonl").read_text().splitlines())}


@pytest.mark.slow
def test_resume_continues_bit_for_bit(tmp_path):
    train(_cfg(tmp_path / "a"), progress=False)
    train(_cfg(tmp_path / "b"), progress=False, stop_at=2)
    assert torch.load(tmp_path / "b/checkpoint.pt", weights_only=False)["step"] == 2
    train(_cfg(tmp_path / "b"), resume=True, progress=False)
    a, b = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert set(a) == set(b) == {1, 2, 3, 4}
    assert a == b
    with pytest.raises(ValueError, match="different batch"):
        train(_cfg(tmp_path / "b", batch=3), resume=True, progress=False)


@pytest.mark.slow
def test_two_process_gloo_training(tmp_path):
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = str(sock.getsockname()[1])
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", port,
           "-m", "dbstereo.cli", "train", "--variant", "tiny", "--steps", "2", "--batch", "1", "--crop", "64x128",
           "--max-disparity", "64", "--workers", "0", "--threads", "1", "--log-every", "1", "--out", str(out),
           "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(_losses(out)) == [1, 2]
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 2 and not any(k.startswith("module.") for k in ckpt["model"])


def test_evaluate_and_preview(tmp_path, model_store):
    from dbstereo.evaluate import evaluate, format_table
    from dbstereo.preview import preview

    result = evaluate(str(model_store / "dbstereo-tiny"), "synthetic", baseline="sgbm", count=2, height=128, width=256,
                      max_disparity=192, threads=2)
    s = result["summary"]
    assert s["pairs"] == 2 and len(result["per_image"]) == 2
    for key in ("model", "sgbm_holes", "sgbm_filled"):
        assert set(s[key]) >= {"epe", "bad1", "bad2", "bad3", "d1"}
    assert s["sgbm_holes"]["bad2"] >= s["sgbm_filled"]["bad2"]  # holes only ever add errors
    assert "SGBM 3-way (holes filled)" in format_table(s)
    out = preview(str(model_store / "dbstereo-tiny"), "synthetic", tmp_path / "p.png", pairs=2, height=96, width=160)
    img = cv2.imread(str(out))
    assert img.shape == (2 * 96, 5 * 160, 3)


def test_sgbm_fill_holes():
    from dbstereo.sgbm import fill_holes

    d = np.array([[np.nan, 5.0, np.nan, np.nan, 9.0, np.nan]], np.float32)
    np.testing.assert_array_equal(fill_holes(d), [[5.0, 5.0, 5.0, 5.0, 9.0, 9.0]])
    assert (fill_holes(np.full((2, 3), np.nan, np.float32)) == 0).all()


@pytest.mark.slow
def test_fine_tune_phase_is_recorded(tmp_path):
    from dbstereo.training.checkpoints import training_phases

    train(_cfg(tmp_path / "p1", steps=2), progress=False)
    train(_cfg(tmp_path / "p2", steps=3, init=str(tmp_path / "p1/checkpoint.pt"), seed=1), progress=False)
    phases = training_phases(tmp_path / "p2/checkpoint.pt")
    assert [p["steps"] for p in phases] == [2, 3]
    assert phases[1]["recipe"]["init"].endswith("p1/checkpoint.pt")


@pytest.mark.slow
def test_export_without_refinement_serves_the_upsampler_output(tiny_export):
    """``dbstereo export --checkpoint C --without-refinement`` (the conftest export): the graph is
    the checkpoint's network up to its context upsampler, and the card says what was left out."""
    import onnx
    import onnxruntime as ort

    from dbstereo.training.checkpoints import load_model_from_checkpoint

    ckpt, _, out = tiny_export
    ops = {n.op_type for n in onnx.load(str(out / "model.onnx")).graph.node}
    assert "GridSample" not in ops  # the refinement's warp is gone
    card = json.loads((out / "model.json").read_text())
    assert card["config"]["refine_channels"] == 0 and "refinement" in card["training"]["exported_without"]
    assert card["training"]["steps"] == 2
    assert card["network_view_sigma"] == 0.0  # a checkpoint without --view-sigma is served unsmoothed
    model = load_model_from_checkpoint(ckpt).eval()
    assert model.refinement is not None
    g = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, 64, 128, generator=g)
    right = torch.roll(left, shifts=-5, dims=3)
    with torch.no_grad():
        out_ref = model(left, right)
    ref = out_ref["disp_up"].numpy()
    assert np.abs(out_ref["disp_final"].numpy() - ref).max() > 1e-3, "the refinement changes the answer"
    got = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {"left": left.numpy(), "right": right.numpy()})[0]
    assert np.abs(got - ref).max() < 1e-3


def test_realistic_corruptions_change_the_views_reproducibly():
    from dbstereo.data.augment import realistic
    from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng

    pair = generate_pair(pair_rng("train", 3), SceneSpec(96, 160, 48))
    outs = [realistic(np.random.default_rng(seed), pair["left"], pair["right"]) for seed in range(8)]
    again = realistic(np.random.default_rng(5), pair["left"], pair["right"])
    assert all(np.array_equal(a, b) for a, b in zip(outs[5], again, strict=True))
    changed = [not np.array_equal(r, pair["right"]) for _, r in outs]
    assert any(changed) and not all(np.array_equal(r, outs[0][1]) for _, r in outs)
    assert all(r.shape == pair["right"].shape and r.dtype == np.uint8 for _, r in outs)


def test_photo_scenes_keep_the_photo_as_left_view_and_warp_exactly():
    from dbstereo.data import textures
    from dbstereo.data.photo_scenes import generate_photo_pair

    if not textures.photo_library():
        pytest.skip("scikit-image's photographs are not installed")
    spec = SceneSpec(96, 192, max_disparity=64, augment=False, textures="photo-scenes")
    errs, depth_edges = [], 0
    for i in range(5):
        p = generate_photo_pair(pair_rng("val", i), spec)
        d, nonocc = p["disparity"], p["nonocc"]
        assert d.dtype == np.float32 and np.isfinite(d).all() and (d > 0).all() and d.max() < 64
        errs.append(np.median(np.abs(warp_right_to_left(p["right"], d) - p["left"]).mean(-1)[nonocc]))
        depth_edges += int((np.abs(np.diff(d, axis=1)) > 1).sum())
        # The left view is the photo crop itself: replay the generator's first draws.
        rng = pair_rng("val", i)
        d_max = float(np.exp(rng.uniform(np.log(8.0), np.log(max(9.0, min(63.0, 96.0))))))
        photo = textures.photo_crop(rng, 96, 192 + int(np.ceil(d_max)) + 2)[:, :192]
        np.testing.assert_allclose(p["left"], (np.clip(photo, 0, 1) * 255 + 0.5).astype(np.uint8), atol=1)
    assert np.median(errs) < 3.0, errs
    assert depth_edges > 0, "objects must come forward of the background somewhere"


def test_training_stream_draws_from_each_named_generator():
    from dbstereo.data.photo_scenes import generate_photo_pair
    from dbstereo.training.trainer import TrainStream

    schedule = [(0, 64, 128)]
    a = TrainStream("photo-scenes", schedule, global_batch=1, max_disparity=32, seed=0)[3]
    want = generate_photo_pair(pair_rng("train", 3), SceneSpec(64, 128, 32, textures="photo-scenes"))
    np.testing.assert_array_equal(a["disparity"].numpy(), want["disparity"])
    b = TrainStream("synthetic", schedule, global_batch=1, max_disparity=32, seed=0)[3]
    want = generate_pair(pair_rng("train", 3), SceneSpec(64, 128, 32))
    np.testing.assert_array_equal(b["disparity"].numpy(), want["disparity"])


def test_floor_backgrounds_are_training_only_and_steep():
    plain = generate_pair(pair_rng("test", 2), SPEC)
    again = generate_pair(pair_rng("test", 2), SceneSpec(96, 192, max_disparity=64, augment=False, floors=0.0))
    np.testing.assert_array_equal(plain["disparity"], again["disparity"])  # the default draws nothing extra
    spec = SceneSpec(96, 192, max_disparity=64, augment=False, floors=1.0, min_objects=0, max_objects=0)
    for i in range(4):
        p = generate_pair(pair_rng("train", i), spec)
        d = p["disparity"]
        rows = d.mean(axis=1)
        assert (np.diff(rows) > 0).all(), "a floor's disparity grows towards the bottom rows"
        assert rows[-1] - rows[0] >= 0.3 * rows[-1]
        err = np.abs(warp_right_to_left(p["right"], d) - p["left"]).mean(-1)[p["nonocc"]]
        assert np.median(err) < 3.0


def test_card_of_real_files_names_the_command_that_measured_it(tmp_path, model_store):
    """Real files are evaluated whole at their own size: the card's key and command carry no
    generator settings (split, count, size), so the recorded command is what reproduces it."""
    import shlex
    import shutil

    from dbstereo.cli import main
    from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng
    from dbstereo.formats import write_pfm
    from dbstereo.manifest import Manifest

    sample = generate_pair(pair_rng("test", 7), SceneSpec(96, 160, 64))
    scene = tmp_path / "mb" / "scene"
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "im0.png"), cv2.cvtColor(sample["left"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(scene / "im1.png"), cv2.cvtColor(sample["right"], cv2.COLOR_RGB2BGR))
    write_pfm(scene / "disp0.pfm", sample["disparity"].astype(np.float32))
    model = tmp_path / "model"
    shutil.copytree(model_store / "dbstereo-tiny", model)
    data = f"middlebury:{tmp_path / 'mb'}"
    assert main(["evaluate", "--model", str(model), "--data", data, "--threads", "2", "--card"]) == 0
    first = Manifest.read(model / "model.json").metrics[data]
    assert first["pairs"] == 1 and "--count" not in first["command"] and "--height" not in first["command"]
    argv = shlex.split(first["command"])
    assert argv[:2] == ["dbstereo", "evaluate"]
    assert main(argv[1:]) == 0
    again = Manifest.read(model / "model.json").metrics[data]
    assert {k: again["model"][k] for k in ("epe", "bad1", "bad2")} == {k: first["model"][k] for k in ("epe", "bad1", "bad2")}


def test_hard_scenes_are_training_only_near_and_repetitive():
    from dbstereo.data.synthetic import SceneSpec as Spec

    plain = generate_pair(pair_rng("test", 5), SPEC)
    again = generate_pair(pair_rng("test", 5), Spec(96, 192, max_disparity=64, augment=False, hard=0.0))
    np.testing.assert_array_equal(plain["disparity"], again["disparity"])  # the default draws nothing extra
    spec = Spec(256, 512, max_disparity=192, augment=False, hard=1.0)
    near = []
    for i in range(6):
        p = generate_pair(pair_rng("train", i), spec)
        d = p["disparity"]
        assert d.max() < 192 and d.min() > 0
        near.append(d.max())
        err = np.abs(warp_right_to_left(p["right"], d) - p["left"]).mean(-1)[p["nonocc"]]
        assert np.median(err) < 6.0, "the right view is the left warped by the ground truth"
    assert np.median(near) >= 54, "a hard scene holds a near target (0.6 * at least 90 px)"


@pytest.mark.slow
def test_init_from_a_model_folder_records_its_history(tmp_path, model_store):
    """``--init model_store/NAME`` starts from the folder's weights.pt; the shipped phases come first."""
    from dbstereo.manifest import Manifest
    from dbstereo.training.checkpoints import training_phases

    folder = model_store / "dbstereo-tiny"
    if not (folder / "weights.pt").exists():
        pytest.fail("model_store/dbstereo-tiny ships no weights.pt")
    cfg = TrainConfig(variant="tiny-lite0", data="synthetic", steps=1, batch=1, crop="64x128", max_disparity=192,
                      workers=0, threads=2, log_every=1, ckpt_every=1, out=str(tmp_path / "ft"), amp=False,
                      init=str(folder), hard=0.5, anchor=str(folder), anchor_weight=1.0)
    train(cfg, progress=False)
    logged = json.loads((tmp_path / "ft/log.jsonl").read_text().splitlines()[-1])
    assert math.isfinite(logged["anchor"])  # the frozen reference's answer was held against
    phases = training_phases(tmp_path / "ft/checkpoint.pt")
    shipped = Manifest.read(folder / "model.json").training["phases"]
    assert len(phases) == len(shipped) + 1 and phases[-1]["steps"] == 1
    assert phases[-1]["recipe"]["hard"] == 0.5


@pytest.mark.slow
def test_view_sigma_trains_on_smoothed_views_and_a_resume_keeps_it(tmp_path):
    """``--view-sigma`` smooths both views before the network (what the runtime's
    ``network_view_sigma`` serves): the same seed and data give another loss, and a resume
    cannot drop it."""
    train(_cfg(tmp_path / "plain", steps=1), progress=False)
    train(_cfg(tmp_path / "smooth", steps=1, view_sigma=0.5), progress=False)
    assert _losses(tmp_path / "plain")[1] != _losses(tmp_path / "smooth")[1]
    from dbstereo.training.checkpoints import load_model_from_checkpoint

    assert load_model_from_checkpoint(tmp_path / "smooth/checkpoint.pt").network_view_sigma == 0.5  # seen as trained
    assert load_model_from_checkpoint(tmp_path / "plain/checkpoint.pt").network_view_sigma == 0.0
    with pytest.raises(ValueError, match="view_sigma"):
        train(_cfg(tmp_path / "smooth", steps=1), resume=True, progress=False)


def test_an_export_serves_the_views_its_checkpoint_learnt_on(tmp_path):
    """What ``dbstereo export --checkpoint`` writes as the card's ``network_view_sigma``: the
    checkpoint's own --view-sigma (the last phase of its history, whatever it was --init from),
    0 for a recipe from before the option or no recipe."""
    from dbstereo.net.model import DBStereo
    from dbstereo.training.checkpoints import load_model_from_checkpoint

    model = DBStereo("tiny")
    for name, recipe, want in (("later", {"view_sigma": 0.5, "init": "earlier.pt"}, 0.5),
                               ("earlier", {"view_sigma": 0.0}, 0.0), ("old", {}, 0.0), ("bare", None, 0.0)):
        ckpt = {"model": model.state_dict(), "config": model.cfg.to_dict(), "step": 1, "elapsed_s": 1.0}
        if recipe is not None:
            ckpt["train_config"] = recipe
        torch.save(ckpt, tmp_path / f"{name}.pt")
        assert load_model_from_checkpoint(tmp_path / f"{name}.pt").network_view_sigma == want, name


@pytest.mark.slow
def test_anchor_pairs_hold_both_renderings_to_the_first_ones_reference(tmp_path):
    """``--anchor-pairs``: a consistency pair's second rendering is anchored to the reference's
    answer on the first, moved (net/loss.py's paired_reference), not to the reference's own
    answer on it: the same seed and data give another anchor term. Without pairs it is refused."""
    train(_cfg(tmp_path / "ref", steps=1), progress=False)
    ref = str(tmp_path / "ref/checkpoint.pt")
    kw = dict(steps=1, consistency_weight=1.0, consistency_shift=8, anchor=ref, anchor_weight=1.0)
    train(_cfg(tmp_path / "each", **kw), progress=False)
    train(_cfg(tmp_path / "paired", anchor_pairs=True, **kw), progress=False)
    anchors = [json.loads((tmp_path / n / "log.jsonl").read_text().splitlines()[0])["anchor"] for n in ("each", "paired")]
    assert all(a > 0 for a in anchors) and anchors[0] != anchors[1]
    with pytest.raises(ValueError, match="anchor-pairs"):
        train(_cfg(tmp_path / "alone", steps=1, anchor=ref, anchor_weight=1.0, anchor_pairs=True), progress=False)


@pytest.mark.slow
def test_a_run_with_an_antialiased_trunk_records_it_and_anchors_to_the_reference_as_it_was(tmp_path):
    """``--backbone-antialias 8,16`` on a run --init from a checkpoint without it: the run's
    checkpoint records the blur (a load rebuilds it), and its anchor, that checkpoint, runs
    without it (``recorded_antialias``), as it was trained."""
    from dbstereo.net.efficientnet_lite import Blur
    from dbstereo.training.checkpoints import load_model_from_checkpoint
    from dbstereo.training.trainer import recorded_antialias

    train(_cfg(tmp_path / "plain", variant="tiny-lite0", steps=1), progress=False)
    plain = str(tmp_path / "plain/checkpoint.pt")
    train(_cfg(tmp_path / "aa", variant="tiny-lite0", steps=1, init=plain, backbone_antialias="8,16",
               anchor=plain, anchor_weight=1.0), progress=False)
    assert recorded_antialias(plain) == () and recorded_antialias(str(tmp_path / "aa/checkpoint.pt")) == (8, 16)
    blurs = [m for m in load_model_from_checkpoint(tmp_path / "aa/checkpoint.pt").modules() if isinstance(m, Blur)]
    assert len(blurs) == 2
    assert not any(isinstance(m, Blur) for m in load_model_from_checkpoint(plain).modules())
    with pytest.raises(ValueError, match="resume with a different backbone_antialias"):
        train(_cfg(tmp_path / "aa", variant="tiny-lite0", steps=1, init=plain, anchor=plain, anchor_weight=1.0),
              resume=True, progress=False)
