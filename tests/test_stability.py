"""The sensor model, the two-rendering consistency and the stability measurement."""

from __future__ import annotations

import numpy as np
import torch

from dbstereo.config import get_variant
from dbstereo.data.camera import camera, shifted
from dbstereo.data.synthetic import SceneSpec, generate_pair, pair_rng
from dbstereo.net.loss import anchor, distribution_consistency, paired_reference, shift_consistency
from dbstereo.net.model import DBStereo
from dbstereo.stability import JITTER, _pairs, back, evaluate_stability, format_stability, frame, noisy, shift_cost
from dbstereo.training.config import parse_crop_schedule
from dbstereo.training.trainer import TrainStream


def _pair(i: int = 0):
    p = generate_pair(pair_rng("test", i, 0), SceneSpec(96, 192, max_disparity=64, augment=False))
    return p["left"], p["right"], p["disparity"]


def test_camera_model_is_reproducible_noisy_and_keeps_grey_grey():
    left, right, _ = _pair()
    a = camera(np.random.default_rng(3), left, right)
    b = camera(np.random.default_rng(3), left, right)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert a[0].dtype == np.uint8 and a[0].shape == left.shape
    grey_seen = 0
    for seed in range(40):
        out = camera(np.random.default_rng(seed), left, right)
        for view, clean in zip(out, (left, right), strict=True):
            assert np.abs(view.astype(int) - clean.astype(int)).mean() > 0.5  # never the clean view
        if all((v[..., 0] == v[..., 1]).all() and (v[..., 1] == v[..., 2]).all() for v in out):
            grey_seen += 1
    assert 5 <= grey_seen <= 25  # grey sensors: identical channels, as the service replicates grey


def test_shift_moves_content_and_marks_the_uncovered_border_invalid():
    left, right, disp = _pair()
    s = {"left": left, "right": right, "disparity": disp, "valid": np.ones(disp.shape, bool)}
    m = shifted(s, 2, -1)
    assert np.array_equal(m["left"][2:, :-1], left[:-2, 1:])
    assert np.array_equal(m["disparity"][2:, :-1], disp[:-2, 1:])
    assert not m["valid"][:2].any() and not m["valid"][:, -1:].any() and m["valid"][2:, :-1].all()


def test_shift_consistency_is_zero_for_the_truth_and_positive_for_noise():
    _, _, disp = _pair()
    d = torch.from_numpy(disp)
    moved = torch.from_numpy(shifted({"d": disp}, -1, 2)["d"])
    shift = torch.tensor([[0, 0], [-1, 2]])
    assert shift_consistency(torch.stack([d, moved]), shift).item() == 0.0
    noisy_pred = torch.stack([d, moved + torch.randn_like(moved)])
    assert shift_consistency(noisy_pred, shift).item() > 0.1


def test_anchor_is_zero_on_the_reference_and_skips_its_invalid_pixels():
    ref = torch.tensor([[1.0, 2.0, float("nan")]])
    assert anchor(torch.tensor([[1.0, 2.0, 50.0]]), ref).item() == 0.0
    assert anchor(torch.tensor([[1.0, 4.0, 2.0]]), ref).item() > 0.5


def test_paired_reference_moves_the_first_answer_onto_the_second_rendering():
    _, _, disp = _pair()
    d = torch.from_numpy(disp)
    dy, dx = -1, 3
    moved = torch.from_numpy(shifted({"d": disp, "v": np.ones(disp.shape, bool)}, dy, dx)["d"])
    inside = torch.from_numpy(shifted({"d": disp, "v": np.ones(disp.shape, bool)}, dy, dx)["v"])
    target = paired_reference(torch.stack([d, d + 5]), torch.tensor([[0, 0], [dy, dx], [0, 0], [2, -2]]))
    assert target.shape == (4, *d.shape)
    assert torch.equal(target[0], d) and torch.equal(target[2], d + 5)
    assert torch.equal(target[1][inside], moved[inside])  # the first's answer where the scene moved to
    assert torch.isnan(target[1][~inside]).all() and (~inside).sum() > 0  # undefined where it uncovered
    assert anchor(moved, target[1]).item() == 0.0  # the shifted truth meets its target
    assert torch.equal(target[3][2:, :-2], (d + 5)[:-2, 2:])


def test_distribution_consistency_follows_the_shift_and_sees_moved_mass():
    g = torch.Generator().manual_seed(0)
    first = 3 * torch.randn(1, 8, 10, 20, generator=g)
    moved = torch.zeros_like(first)
    moved[:, :, 1:, 2:] = first[:, :, :-1, :-2]  # one cell down, two right: (4, 8) full-resolution pixels
    shift = torch.tensor([[0, 0], [4, 8]])
    assert distribution_consistency(torch.cat([first, moved]), shift, 80).item() < 1e-6
    other = 3 * torch.randn(1, 8, 10, 20, generator=g)
    assert distribution_consistency(torch.cat([first, other]), shift, 80).item() > 0.5


def test_training_as_shipped_computes_what_eval_mode_ships():
    torch.manual_seed(0)
    model = DBStereo(get_variant("tiny", max_disparity=64))
    left, right = torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128)
    with torch.no_grad():
        model.eval()
        shipped = model(left, right)["disp_up"]
        model.train().train_as_shipped()
        as_shipped = model(left, right)["disp_up"]
        model.train()  # batch statistics (this forward also moves the running ones)
        batch_stats = model(left, right)["disp_up"]
    assert torch.allclose(as_shipped, shipped, atol=1e-5)
    assert not torch.allclose(batch_stats, shipped, atol=1e-2)


def test_training_pairs_share_a_scene_and_differ_by_shift_and_noise():
    stream = TrainStream("synthetic", parse_crop_schedule("96x192"), 4, 64, seed=7, camera=True, pairs=True)
    a, b = stream[0], stream[1]
    dy, dx = (int(v) for v in b["shift"])
    assert a["shift"].tolist() == [0, 0]
    h, w = a["disparity"].shape
    ga = a["disparity"][max(0, -dy): h - max(0, dy), max(0, -dx): w - max(0, dx)]
    gb = b["disparity"][max(0, dy): h - max(0, -dy), max(0, dx): w - max(0, -dx)]
    assert torch.equal(ga, gb)  # one scene, moved
    assert not torch.equal(a["left"], b["left"])  # its own noise
    c = stream[2]
    assert not torch.equal(a["disparity"], c["disparity"])  # the next pair is another scene
    assert all(abs(int(v)) <= 2 for k in range(1, 40, 2) for v in stream[k]["shift"])  # the default reach


def test_training_pairs_reach_the_coarser_grids_with_a_larger_shift():
    stream = TrainStream("synthetic", parse_crop_schedule("96x192"), 4, 64, seed=7, pairs=True, max_shift=8)
    shifts = [[int(v) for v in stream[k]["shift"]] for k in range(1, 80, 2)]
    assert all(abs(v) <= 8 for s in shifts for v in s)
    assert any(abs(v) > 4 for s in shifts for v in s)  # moves past the 1/4 grid's cell


def test_static_sequence_frames_and_back_undo_the_jitter():
    left, right, disp = _pair()
    for t in range(len(JITTER)):
        fl, _ = frame(left, right, t, 0.0, seed=0)
        dx, dy = JITTER[t]
        back_d, inside = back(fl[..., 0].astype(np.float32), t)
        assert np.array_equal(back_d[inside], left[..., 0].astype(np.float32)[inside])
        assert inside.sum() == (disp.shape[0] - abs(dy)) * (disp.shape[1] - abs(dx))
    grey = np.repeat(left[..., :1], 3, axis=2)
    n = noisy(grey, 2.0, np.random.default_rng(0))
    assert (n[..., 0] == n[..., 2]).all() and not np.array_equal(n, grey)


def test_stability_counts_a_noise_follower_and_not_a_perfect_model():
    left, right, disp = _pair()

    def exact(fl, fr):  # ignores the noise: the truth, moved as the frame was
        return np.full(fl.shape[:2], 20.0, np.float32), None

    def follower(fl, fr):  # an answer driven by the noise
        return fl[..., 0].astype(np.float32), None

    steady = evaluate_stability(exact, "synthetic", count=1, height=96, width=192, max_disparity=64)["summary"]
    assert steady["model"]["flicker_all_percent"] == 0.0
    result = evaluate_stability(follower, "synthetic", count=1, height=96, width=192, max_disparity=64, noise_draws=3)
    shaky, row = result["summary"], result["per_image"][0]
    assert shaky["model"]["flicker_all_percent"] > 30.0
    assert set(shaky["model"]["noise_bad2"]) == {"0", "2", "4"} and set(shaky["sgbm"]["noise_bad2"]) == {"0", "2", "4"}
    # the noise cost is a mean over draws: each sigma's mean lies within its draws' span, and
    # and fresh draws of the noise move SGBM's bad-2
    for who in ("model", "sgbm"):
        span, mean = shaky[who]["noise_bad2_span"], shaky[who]["noise_bad2"]
        assert span["0"][0] == span["0"][1] == mean["0"]
        assert all(span[k][0] <= mean[k] <= span[k][1] for k in mean)
    # the shift cost: one bad-2 per shift of the sequence, the first unshifted (the noise cost's sigma 0)
    for who, key in (("model", "model"), ("sgbm", "sgbm_filled")):
        lo, hi = shaky[who]["shift_bad2_span"]
        assert len(row["shift_bad2"][key]) == len(JITTER) and lo <= shaky[who]["shift_bad2"] <= hi
        assert row["shift_bad2"][key][0] == row["noise_bad2"][key]["0"]
    # which is what running the unshifted pair again gives (evaluate_stability reuses it)
    _, left, right, gt, valid = next(_pairs("synthetic", 1, 96, 192, 64, "test"))
    again = shift_cost(follower, left, right, gt, valid, 64)
    assert again["model"]["0"] == row["shift_bad2"]["model"] and again["sgbm_filled"]["0"] == row["shift_bad2"]["sgbm_filled"]
    assert shaky["noise_draws"] == 3 and shaky["sgbm"]["noise_bad2_span"]["2"][0] < shaky["sgbm"]["noise_bad2_span"]["2"][1]
    assert 0.0 <= shaky["sgbm"]["flicker_textured_percent"] <= 100.0
    assert "flicker textured" in format_stability(shaky) and "mean of 3 noise draws" in format_stability(shaky)
    assert f"over the {len(JITTER)} shifts" in format_stability(shaky)
