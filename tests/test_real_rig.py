"""A real rig end to end: OpenCV's stereo calibration sample (9x6 corners,
640x480), calibrated here with OpenCV, served as a rig in each format; its raw pairs come back
rectified (corner rows agree), with depth from the rig's own rectified camera."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_rigs import write_ros_pair
from test_service import assert_problem

from dbstereo.calibration import calibrate_chessboard_pairs, find_corners
from dbstereo.realval import rig_folder
from dbstereo.rig_corners import corner_truth, rig_pairs
from dbstereo.rig_corners import sample as sample_at
from service.app import create_app

# The sample: the project's validation copy, or Debian's opencv-doc (.ci/run installs it).
FOLDER = rig_folder()
pytestmark = pytest.mark.skipif(FOLDER is None, reason="OpenCV's stereo sample is not installed (opencv-doc)")
PATTERN = (9, 6)


@pytest.fixture(scope="module")
def sample():
    pairs = [(pid, lp, rp) for pid, lp, rp in rig_pairs(FOLDER) if (FOLDER / f"left{pid}.jpg").exists()]
    gray = [(cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE))
            for _, lp, rp in pairs]
    cal, rms = calibrate_chessboard_pairs(gray, PATTERN, 0.025)
    assert rms < 1.0
    return cal, [(lp.read_bytes(), rp.read_bytes()) for _, lp, rp in pairs[:3]]


@pytest.fixture(scope="module")
def client(settings_factory, sample, tmp_path_factory):
    cal = sample[0]
    root = tmp_path_factory.mktemp("real-rigs")
    (root / "sample.json").write_text(json.dumps(cal.to_json()))
    fs = cv2.FileStorage(str(root / "sample-opencv.yml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", cal.k_left), ("D1", cal.d_left[None]), ("M2", cal.k_right), ("D2", cal.d_right[None]),
                       ("R", cal.rotation), ("T", cal.translation[:, None]),
                       ("image_size", np.array([list(cal.image_size)], np.float64))):
        fs.write(key, value)
    fs.release()
    write_ros_pair(root / "sample-ros", cal)
    with TestClient(create_app(settings_factory(rigs_dir=root, warmup_shapes=["480x640"]))) as c:
        yield c


def _files(pair):
    return {"left": ("l.jpg", pair[0], "image/jpeg"), "right": ("r.jpg", pair[1], "image/jpeg")}


def test_rectified_corners_lie_on_the_same_rows(client, sample):
    dys = []
    for pair in sample[1]:
        r = client.post("/v1/rectify", files=_files(pair), data={"rig": "sample"}, headers={"Accept": "application/x-npz"})
        assert r.status_code == 200, r.text
        npz = np.load(io.BytesIO(r.content))
        cl, cr = find_corners(npz["left"], PATTERN), find_corners(npz["right"], PATTERN)
        assert cl is not None and cr is not None
        if np.abs(cl[:, 1] - cr[::-1, 1]).mean() < np.abs(cl[:, 1] - cr[:, 1]).mean():
            cr = cr[::-1]
        dys.append(np.abs(cl[:, 1] - cr[:, 1]))
        # Q's baseline is |T| (in the calibration's units, metres here).
        assert abs(1.0 / abs(npz["Q"][3, 2]) - np.linalg.norm(sample[0].translation)) < 1e-6
    assert np.median(np.concatenate(dys)) <= 0.5


def test_depth_is_q_applied_to_the_disparity(client, sample):
    pair = sample[1][0]
    d = client.post("/v1/disparity", files=_files(pair), data={"rig": "sample", "format": "npy"})
    z = client.post("/v1/depth", files=_files(pair), data={"rig": "sample", "format": "npy"})
    assert d.status_code == z.status_code == 200, (d.text, z.text)
    assert "rectify;dur=" in z.headers["server-timing"] and z.headers["x-rig"] == "sample"
    disp, depth = np.load(io.BytesIO(d.content)), np.load(io.BytesIO(z.content))
    q = np.array(client.get("/v1/rigs/sample").json()["rectified"]["Q"])
    ok = (disp > 1) & (depth > 0)
    assert ok.mean() > 0.5
    # Q (x, y, d, 1) -> (X, Y, Z, W): Z / W = Q[2, 3] / (Q[3, 2] d + Q[3, 3]).
    z_q = q[2, 3] / (q[3, 2] * disp[ok] + q[3, 3])
    np.testing.assert_allclose(depth[ok], z_q, rtol=1e-4)
    pc = client.post("/v1/pointcloud", files=_files(pair), data={"rig": "sample-ros", "stride": "8"})
    assert pc.status_code == 200 and int(pc.headers["x-point-count"]) > 100


def test_every_form_gives_the_same_rectification(client):
    got = {name: client.get(f"/v1/rigs/{name}").json()["rectified"] for name in ("sample", "sample-opencv", "sample-ros")}
    for name in ("sample-opencv", "sample-ros"):
        for key in ("P1", "P2", "Q"):
            np.testing.assert_allclose(got[name][key], got["sample"][key], rtol=1e-4, atol=1e-4, err_msg=f"{name} {key}")


@pytest.mark.parametrize("change,slug", [
    (lambda c: {k: v for k, v in c.items() if k != "T"}, "invalid-calibration"),                 # a missing key
    (lambda c: {**c, "T": [float("nan"), 0.0, 0.0]}, "invalid-calibration"),                     # non-finite
    (lambda c: {**c, "left": {**c["left"], "K": [[-500, 0, 320], [0, 500, 240], [0, 0, 1]]}}, "invalid-calibration"),
    (lambda c: {**c, "R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "invalid-calibration"),         # not a rotation
    (lambda c: {**c, "image_size": [320, 240]}, "calibration-mismatch"),
    # Degenerate rigs, each of which was rectified into a black or one-colour pair with a 200:
    (lambda c: {**c, "T": [0.1 * c["T"][0], -10 * c["T"][0], 0.0]}, "invalid-calibration"),     # vertical
    (lambda c: {**c, "T": [c["T"][0], 0.0, -5 * c["T"][0]]}, "invalid-calibration"),            # depth-wise
    (lambda c: {**c, "T": [-c["T"][0], 0.0, 0.0]}, "invalid-calibration"),                      # swapped cameras
    (lambda c: {**c, "R": [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]}, "invalid-calibration"),          # 90 degrees apart
    (lambda c: {**c, "left": {**c["left"], "K": [[500, 0, 1e9], [0, 500, 240], [0, 0, 1]]}}, "invalid-calibration"),
    (lambda c: {**c, "left": {**c["left"], "K": [[500, 3, 320], [0, 500, 240], [0, 0, 1]]}}, "invalid-calibration"),
    (lambda c: {**c, "left": {**c["left"], "D": [1e10, 0, 0, 0, 0]}}, "invalid-calibration"),
    (lambda c: {**c, "left": {**c["left"], "D": [-900.0, 0, 0, 0, 0]}}, "invalid-calibration"),  # 3 % inside
    (lambda c: {**c, "right": {**c["right"], "D": [-50.0, 900.0, 0, 0, 0]}}, "invalid-calibration"),  # f x270
])
def test_bad_calibrations_are_422(client, sample, change, slug):
    body = json.dumps(change(sample[0].to_json()))
    assert_problem(client.post("/v1/disparity", files=_files(sample[1][0]), data={"calibration": body}), 422, slug)


@pytest.mark.parametrize("index", [1, 2], ids=["pair02", "pair03"])
def test_a_near_chessboard_is_matched_at_its_corners(client, sample, index):
    """Pairs 02 and 03 hold the board 122-178 px away, in the top of the network's 192 px range,
    where one pass at full resolution matched the pattern a period off (tiny 3.0.0: 14.8 and
    67.1 px median corner error). Served as shipped (the wide-range pass), the corners are right."""
    pair = sample[1][index]
    r = client.post("/v1/rectify", files=_files(pair), data={"rig": "sample"}, headers={"Accept": "application/x-npz"})
    assert r.status_code == 200, r.text
    npz = np.load(io.BytesIO(r.content))
    truth = corner_truth(npz["left"], npz["right"], PATTERN)
    assert truth is not None
    points, disparity = truth
    assert disparity.max() > 120
    d = client.post("/v1/disparity", files=_files(pair), data={"rig": "sample", "format": "npy"})
    assert d.status_code == 200, d.text
    error = np.abs(sample_at(np.load(io.BytesIO(d.content)), points) - disparity)
    assert np.median(error) <= 1.0, np.median(error)


def test_a_stream_of_raw_rig_frames_is_rectified_as_the_post_route_does(client, sample):
    """/v1/stream with ``rig``: JPEG frames and raw arrays of the rig's raw views, rectified by
    the session's rig; the first answer equals POST /v1/disparity with the same rig, and the
    png16 answer is its KITTI encoding."""
    import struct

    from service.streams import pack

    raw = sample[1][0]
    r = client.post("/v1/disparity", files=_files(raw), data={"rig": "sample", "format": "npy"})
    assert r.status_code == 200, r.text
    want = np.load(io.BytesIO(r.content))
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(json.dumps({"rig": "sample", "format": "png16", "prior": False}))
        ready = ws.receive_json()
        assert ready["rectified"] is True
        ws.send_bytes(pack({"id": 0, "left": len(raw[0]), "right": len(raw[1])}, raw[0], raw[1]))
        message = ws.receive_bytes()
        (n,) = struct.unpack(">I", message[:4])
        header = json.loads(message[4 : 4 + n])
        png = cv2.imdecode(np.frombuffer(message[4 + n : 4 + n + header["disparity"]], np.uint8), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == want.shape
        ok = np.isfinite(want) & (want < 255)
        assert (np.abs(png[ok] / 256.0 - want[ok]) <= 1 / 256 + 0.01).mean() >= 0.995
        left, right = (cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].copy() for b in raw)
        ws.send_bytes(pack({"id": 1, "left": left.nbytes, "right": right.nbytes, "shape": list(left.shape)},
                           left.tobytes(), right.tobytes()))
        message = ws.receive_bytes()
        (n,) = struct.unpack(">I", message[:4])
        assert json.loads(message[4 : 4 + n])["id"] == 1
