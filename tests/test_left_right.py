"""The left-right check (dbstereo/runtime/left_right.py): on a scene whose occlusion is known
exactly, and through the real runtime on the shipped model, where the pixels it fills must be
nearer the ground truth than the network's guess there."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dbstereo.data.datasets import SyntheticSplit
from dbstereo.metrics import gt_valid
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.left_right import checked, fill_from_background, mirrored_back, mirrored_pair, occluded

BACK, FRONT, X0, X1 = 10.0, 30.0, 60, 100  # a wall at 10 px, a bar at 30 px over columns [60, 100)


def scene(width: int = 160) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The left answer a network smears over the bar's occluded strip (a ramp from the wall to
    the bar over [X0 - 20, X0)), the right view's exact answer, and the left view's truth."""
    x = np.arange(width, dtype=np.float32)
    truth = np.where((x >= X0) & (x < X1), FRONT, BACK).astype(np.float32)
    smeared = truth.copy()
    ramp = FRONT - BACK  # the strip's width: as far as the bar's match moves past the wall's
    strip = (x >= X0 - ramp) & (x < X0)
    smeared[strip] = BACK + (x[strip] - (X0 - ramp)) / ramp * (FRONT - BACK)
    right = np.where((x >= X0 - FRONT) & (x < X1 - FRONT), FRONT, BACK).astype(np.float32)
    return smeared[None].repeat(4, 0), right[None].repeat(4, 0), truth[None].repeat(4, 0)


def test_the_pixels_the_right_view_cannot_see_take_the_wall_behind_them():
    left, right, truth = scene()
    holes = occluded(left, right, 3.0)
    x = np.nonzero(holes[0])[0]
    # Flagged: the strip's pixels whose match lands on the bar in the right view and are more
    # than 3 px farther than it; nothing on the wall or the bar itself.
    target = np.rint(np.arange(left.shape[1]) - left[0]).astype(int)
    expected = (target >= X0 - FRONT) & (target < X1 - FRONT) & (FRONT > left[0] + 3)
    assert np.array_equal(holes[0], expected) and len(x) > 5
    assert x.min() >= X0 - 20 and x.max() < X0
    disp, conf, mask = checked(left, right, 3.0, np.full_like(left, 0.9))
    assert np.array_equal(mask, holes)
    assert np.all(disp[holes] == BACK)  # the wall, from the strip's left
    assert np.array_equal(disp[~holes], left[~holes])
    assert np.all(conf[holes] == 0) and np.all(conf[~holes] == np.float32(0.9))
    assert np.abs(disp - truth).sum() < np.abs(left - truth).sum()


def test_a_hole_takes_the_lesser_neighbour_and_a_row_of_holes_is_kept():
    disp = np.array([[5.0, 9.0, 9.0, 7.0, 2.0], [1.0, 2.0, 3.0, 4.0, 5.0]], np.float32)
    holes = np.array([[False, True, True, False, False], [True, True, True, True, True]])
    out = fill_from_background(disp, holes)
    assert out.tolist() == [[5.0, 5.0, 5.0, 7.0, 2.0], [1.0, 2.0, 3.0, 4.0, 5.0]]
    edge = np.array([[True, True, False, False]])
    assert fill_from_background(np.array([[8.0, 8.0, 4.0, 6.0]], np.float32), edge).tolist() == [[4.0, 4.0, 4.0, 6.0]]


def test_mirroring_twice_is_the_identity_and_swaps_the_views():
    rng = np.random.default_rng(0)
    left, right = rng.random((2, 1, 3, 8, 12), dtype=np.float32)
    ml, mr = mirrored_pair(left, right)
    assert np.array_equal(ml, right[..., ::-1]) and np.array_equal(mr, left[..., ::-1])
    assert np.array_equal(mirrored_back(mirrored_back(left)), left)


@pytest.fixture(scope="module")
def checked_copy(model_store, tmp_path_factory):
    """The shipped folder with a profile that adds the check to balanced."""
    dst = tmp_path_factory.mktemp("lr") / "dbstereo-tiny"
    shutil.copytree(model_store / "dbstereo-tiny", dst)
    meta = json.loads((dst / "model.json").read_text())
    meta["profiles"]["best"] = {**meta["profiles"]["balanced"], "left_right": True, "metrics": {}, "latency": {},
                                "description": "balanced with the left-right check"}
    (dst / "model.json").write_text(json.dumps(meta))
    return dst


def test_through_the_runtime_the_filled_pixels_are_nearer_the_truth(checked_copy):
    runtime = OnnxStereo(checked_copy, intra_threads=2)
    data = SyntheticSplit("test", count=3, height=384, width=768, max_disparity=192)
    changed = before_bad = after_bad = 0
    for i in range(len(data)):
        s = data[i]
        plain, plain_conf = runtime.predict_all(s["left"], s["right"], "balanced")
        disp, conf = runtime.predict_all(s["left"], s["right"], "best")
        moved = disp != plain
        # The check changes only the pixels it flags, whose confidence it zeroes, and no other.
        assert np.all(conf[moved] == 0)
        assert np.array_equal(conf[conf != 0], plain_conf[conf != 0])
        ok = moved & gt_valid(s["disparity"], 192, s["valid"])
        changed += int(ok.sum())
        before_bad += int((np.abs(plain - s["disparity"])[ok] > 2).sum())
        after_bad += int((np.abs(disp - s["disparity"])[ok] > 2).sum())
    assert changed > 200
    assert after_bad < 0.95 * before_bad, (changed, before_bad, after_bad)
