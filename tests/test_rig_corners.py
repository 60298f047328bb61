"""``dbstereo evaluate --data rig-corners:DIR`` on a rig rendered here: a chessboard at known
poses seen by two pinhole cameras with a known baseline, so the corner truth is known exactly."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import ROOT

from dbstereo.calibration import StereoCalibration, read_calibration, rectification
from dbstereo.rig_corners import (
    MAX_TRUTH,
    corner_summary,
    corner_truth,
    evaluate_rig_corners,
    off_board,
    rectified_pairs,
    rig_pairs,
)

F, W, H, BASELINE = 500.0, 640, 480, 0.08
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
SQUARE_PX, MARGIN_PX, SQUARE_M = 40, 60, 0.025


def _board_texture() -> np.ndarray:
    tex = np.full((7 * SQUARE_PX + 2 * MARGIN_PX, 10 * SQUARE_PX + 2 * MARGIN_PX), 255, np.uint8)
    for r in range(7):
        for c in range(10):
            if (r + c) % 2 == 0:
                y, x = MARGIN_PX + r * SQUARE_PX, MARGIN_PX + c * SQUARE_PX
                tex[y : y + SQUARE_PX, x : x + SQUARE_PX] = 30
    return tex


def _render(rvec, tvec, offset: float) -> np.ndarray:
    """The board seen by a camera at x = offset (metres), looking down +z."""
    rot, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    t = np.asarray(tvec, np.float64) - [offset, 0, 0]
    scale = np.array([[SQUARE_M / SQUARE_PX, 0, -MARGIN_PX * SQUARE_M / SQUARE_PX],
                      [0, SQUARE_M / SQUARE_PX, -MARGIN_PX * SQUARE_M / SQUARE_PX], [0, 0, 1]])
    homography = K @ np.column_stack([rot[:, 0], rot[:, 1], t]) @ scale
    img = cv2.warpPerspective(_board_texture(), homography, (W, H), flags=cv2.INTER_AREA, borderValue=150)
    return cv2.GaussianBlur(img, (3, 3), 0.6)


def make_rig(folder, with_calibration: bool) -> list[float]:
    """Four board poses; returns each pose's board-centre depth (m)."""
    folder.mkdir()
    poses = [((0.1, -0.2, 0.05), (-0.12, -0.08, 0.55)), ((-0.2, 0.15, -0.05), (-0.15, -0.1, 0.65)),
             ((0.25, 0.1, 0.1), (-0.1, -0.07, 0.6)), ((-0.1, -0.3, 0.0), (-0.14, -0.09, 0.7))]
    for i, (rvec, tvec) in enumerate(poses):
        cv2.imwrite(str(folder / f"left{i:02d}.png"), _render(rvec, tvec, 0.0))
        cv2.imwrite(str(folder / f"right{i:02d}.png"), _render(rvec, tvec, BASELINE))
    if with_calibration:
        cal = StereoCalibration((W, H), K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-BASELINE, 0, 0]))
        (folder / "calibration.json").write_text(json.dumps(cal.to_json()))
    return [p[1][2] for p in poses]


def test_corner_truth_is_the_geometry_and_sgbm_finds_it(tmp_path):
    make_rig(tmp_path / "rig", with_calibration=True)
    result = evaluate_rig_corners(None, tmp_path / "rig", baseline="sgbm")
    s = result["summary"]
    assert s["calibration"] == "calibration.json"
    assert abs(s["focal_px"] - F) < 1e-6 and abs(s["baseline"] - BASELINE) < 1e-9
    assert s["sgbm_corners"]["corners"] == 4 * 54
    # Truth from the corners of both views: f * B / Z of a board 0.4-0.8 m away (about 45-80 px).
    for row in result["per_image"]:
        lo, hi = row["truth_px"]
        assert 40 < lo < hi < 90
    assert s["sgbm_corners"]["median_px"] < 0.5


def test_the_model_is_measured_against_strict_sgbm_where_sgbm_answers(tmp_path):
    """The rig's measure for a camera with no ground truth: off the board, where the strict SGBM
    answers, the share of the pixels where the model's answer is more than 3 px from SGBM's."""
    from dbstereo.sgbm import fill_holes, sgbm_disparity

    make_rig(tmp_path / "rig", with_calibration=True)
    nd = int(np.ceil(MAX_TRUTH / 16 + 1) * 16)  # evaluate_rig_corners' SGBM range: this rig's truth is under MAX_TRUTH

    def as_sgbm(left, right):
        return fill_holes(sgbm_disparity(left, right, nd)), None

    def off_by_5(left, right):
        return as_sgbm(left, right)[0] + 5.0, None

    def every_other_row_off(left, right):
        return as_sgbm(left, right)[0] + 5.0 * (np.arange(left.shape[0])[:, None] % 2), None

    got = {fn.__name__: evaluate_rig_corners(fn, tmp_path / "rig", baseline="sgbm")["summary"]["model_vs_sgbm"]
           for fn in (as_sgbm, off_by_5, every_other_row_off)}
    assert 10 < got["as_sgbm"]["sgbm_answered_percent"] < 100
    assert got["as_sgbm"]["off3_percent"] == 0.0 and got["off_by_5"]["off3_percent"] == 100.0
    assert 40 < got["every_other_row_off"]["off3_percent"] < 60
    assert "model_vs_sgbm" not in evaluate_rig_corners(None, tmp_path / "rig", baseline="sgbm")["summary"]


def test_off_the_board_leaves_out_its_outer_squares_and_keeps_the_room(tmp_path):
    make_rig(tmp_path / "rig", with_calibration=True)
    _, rectified, *_ = rectified_pairs(tmp_path / "rig")
    left, right = rectified[0]
    pts, _ = corner_truth(left, right, (9, 6))
    room = off_board(pts, left.shape)
    step = pts[1] - pts[0]  # one square along the first row
    inside = np.vstack([pts, pts[0] - step, pts[8] + step]).round().astype(int)  # the outer squares too
    assert not room[inside[:, 1], inside[:, 0]].any()
    assert room[0, 0] and room[-1, -1] and 0.3 < room.mean() < 0.95


def test_without_a_calibration_file_the_pairs_calibrate_the_rig(tmp_path):
    make_rig(tmp_path / "rig", with_calibration=False)
    result = evaluate_rig_corners(None, tmp_path / "rig", baseline=None)
    s = result["summary"]
    assert s["calibration"].startswith("calibrated from the 4 pairs")
    assert abs(s["baseline"] - BASELINE) / BASELINE < 0.05


def test_corner_summary_counts_confident_errors():
    errors = np.array([0.1, 0.2, 5.0, 0.3, 9.0, np.nan])
    conf = np.array([0.9, 0.8, 0.1, 0.7, 0.2, 0.0])
    s = corner_summary(errors, conf)
    assert s["corners"] == 6 and abs(s["over3_percent"] - 50) < 1e-9  # NaN (a hole) is an error
    by = dict(zip(s["over3_by_confidence"]["kept_percent"], s["over3_by_confidence"]["over3_percent"], strict=True))
    assert by[50.0] == 0.0 and by[100.0] == s["over3_percent"]


def test_opencv_filestorage_calibration_reads_like_json(tmp_path):
    path = tmp_path / "extrinsics.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", K), ("D1", np.zeros((1, 5))), ("M2", K), ("D2", np.zeros((1, 5))), ("R", np.eye(3)),
                       ("T", np.array([[-BASELINE], [0], [0]]))):
        fs.write(key, value)
    fs.release()
    cal = read_calibration(path, (W, H))
    rect = rectification(cal)
    assert abs(rect.baseline - BASELINE) < 1e-9 and rect.size == (W, H)


@pytest.mark.slow
def test_evaluate_cli_reports_corners_next_to_sgbm(tmp_path, model_store):
    make_rig(tmp_path / "rig", with_calibration=True)
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "dbstereo.cli", "evaluate", "--model", str(model_store / "dbstereo-tiny"),
                        "--data", f"rig-corners:{tmp_path / 'rig'}", "--baseline", "sgbm", "--threads", "2",
                        "--json", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "SGBM 3-way" in r.stdout and "most confident corners" in r.stdout
    s = json.loads(out.read_text())["summary"]
    assert s["model_corners"]["corners"] == s["sgbm_corners"]["corners"] == 4 * 54
    assert len(s["model_corners"]["over3_by_confidence"]["over3_percent"]) == 5
    assert "more than 3 px from it" in r.stdout and 0 <= s["model_vs_sgbm"]["off3_percent"] <= 100


def test_only_numbered_pairs_are_pairs(tmp_path):
    """OpenCV's sample folder holds left.jpg/right.jpg (612x459, another scene) beside
    left01.jpg ... : they are not one of the rig's pairs."""
    img = np.zeros((8, 8), np.uint8)
    for name in ("left.jpg", "right.jpg", "left01.jpg", "right01.jpg", "left02.jpg", "leftxx.jpg", "rightxx.jpg"):
        cv2.imwrite(str(tmp_path / name), img)
    assert [pid for pid, _, _ in rig_pairs(tmp_path)] == ["01"]
