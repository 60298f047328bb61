"""Camera rigs: rigs loaded from DBSTEREO_RIGS_DIR in
each format, inline calibrations, /v1/rectify, depth and points from the rig's rectified camera,
and the refusals. Real images (a rendered chessboard rig) through the real app."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient
from test_rig_corners import BASELINE, H, K, W, make_rig
from test_service import assert_problem

from dbstereo.calibration import StereoCalibration, read_ros_pair, rectification
from service.app import create_app

ROTATED = StereoCalibration((W, H), K, np.array([0.02, -0.01, 0, 0, 0]), K, np.array([-0.01, 0.005, 0, 0, 0]),
                            cv2.Rodrigues(np.array([0.002, -0.004, 0.001]))[0], np.array([-BASELINE, 0.001, 0.0005]))


def write_ros_pair(folder, cal: StereoCalibration) -> None:
    """camera_calibration's left.yaml / right.yaml for ``cal``: K, D, R, P from stereoRectify."""
    rect = rectification(cal)
    folder.mkdir()
    for side, k, d, r, p in (("left", cal.k_left, cal.d_left, rect.r_left, rect.p_left),
                             ("right", cal.k_right, cal.d_right, rect.r_right, rect.p_right)):
        doc = {"image_width": W, "image_height": H, "camera_name": side,
               "camera_matrix": {"rows": 3, "cols": 3, "data": k.ravel().tolist()},
               "distortion_model": "plumb_bob", "distortion_coefficients": {"rows": 1, "cols": 5, "data": d.tolist()},
               "rectification_matrix": {"rows": 3, "cols": 3, "data": r.ravel().tolist()},
               "projection_matrix": {"rows": 3, "cols": 4, "data": p.ravel().tolist()}}
        (folder / f"{side}.yaml").write_text(yaml.safe_dump(doc))


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rigs")
    (root / "front.json").write_text(json.dumps(ROTATED.to_json()))
    fs = cv2.FileStorage(str(root / "opencv.yml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", ROTATED.k_left), ("D1", ROTATED.d_left[None]), ("M2", ROTATED.k_right),
                       ("D2", ROTATED.d_right[None]), ("R", ROTATED.rotation), ("T", ROTATED.translation[:, None]),
                       ("image_size", np.array([[W, H]], np.float64))):
        fs.write(key, value)
    fs.release()
    write_ros_pair(root / "ros", ROTATED)
    (root / "broken.json").write_text("{not json")
    (root / "caméra-Ω.json").write_text(json.dumps(ROTATED.to_json()))  # a name no header can carry
    (root / "notes about rigs.txt").write_text("not a rig, whatever its name")
    return root


@pytest.fixture(scope="module")
def rig_client(settings_factory, rig_dir):
    with TestClient(create_app(settings_factory(rigs_dir=rig_dir))) as c:
        yield c


@pytest.fixture(scope="module")
def board_pair(tmp_path_factory):
    folder = tmp_path_factory.mktemp("board") / "rig"
    make_rig(folder, with_calibration=False)
    return (folder / "left00.png").read_bytes(), (folder / "right00.png").read_bytes()


def files(pair):
    return {"left": ("l.png", pair[0], "image/png"), "right": ("r.png", pair[1], "image/png")}


def _opencv_file(path, cal: StereoCalibration) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", cal.k_left), ("D1", cal.d_left[None]), ("M2", cal.k_right), ("D2", cal.d_right[None]),
                       ("R", cal.rotation), ("T", cal.translation[:, None]), ("image_size", np.array([[W, H]], np.float64))):
        fs.write(key, value)
    fs.release()


def test_hostile_rig_files_are_reported_and_never_stop_the_server(tmp_path, settings_factory):
    """Every rig file is checked before a parser sees it (size, nesting, YAML aliases, XML
    entities): OpenCV's parser recursed in C++ on a file nested 50,000 deep and crashed the server,
    and 636 bytes of YAML aliases expanded to 10^8 elements. Good files beside them still load."""
    _opencv_file(tmp_path / "good-xml.xml", ROTATED)
    _opencv_file(tmp_path / "good-yml.yml", ROTATED)
    (tmp_path / "deep.yml").write_text("%YAML:1.0\nM1: " + "[" * 50_000 + "]" * 50_000 + "\n")
    (tmp_path / "deep.xml").write_text("<?xml version='1.0'?><opencv_storage>" + "<a>" * 50_000 + "</a>" * 50_000
                                       + "</opencv_storage>")
    laughs = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 10)}]\n" for p, c in zip("abcdefg", "bcdefgh", strict=True))
    (tmp_path / "laughs.yaml").write_text(laughs)
    (tmp_path / "entities.xml").write_text('<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaa">]><opencv_storage>'
                                           "&a;</opencv_storage>")
    (tmp_path / "huge.json").write_text(json.dumps({**ROTATED.to_json(), "pad": "x" * (2 << 20)}))
    ros = tmp_path / "ros-deep"
    ros.mkdir()
    (ros / "left.yaml").write_text("camera_matrix: " + "[" * 50_000 + "]" * 50_000)
    (ros / "right.yaml").write_text("camera_matrix: {}")
    with TestClient(create_app(settings_factory(rigs_dir=tmp_path))) as c:
        body = c.get("/v1/rigs").json()
        assert c.get("/healthz").status_code == 200
    assert {r["name"] for r in body["rigs"]} == {"good-xml", "good-yml"}
    bad = body["unavailable"]
    assert set(bad) == {"deep", "laughs", "entities", "huge", "ros-deep"}, bad  # deep.yml and deep.xml share a name
    assert "nested deeper" in bad["deep"] and "aliases" in bad["laughs"] and "entities" in bad["entities"]
    assert "bytes" in bad["huge"] and "nested deeper" in bad["ros-deep"]


def test_the_cache_bound_holds_for_one_rig_too(settings_factory, rig_dir, board_pair):
    """The maps' size is known before they are built (12 bytes a pixel, both views): a rig whose
    maps alone exceed the bound is refused (a 12000x8000 rig held 1.15 GB against 64 MB)."""
    from service.rigs import MAP_BYTES_PER_PIXEL, RectificationCache

    assert rectification(ROTATED).nbytes == W * H * MAP_BYTES_PER_PIXEL
    cache = RectificationCache(W * H * MAP_BYTES_PER_PIXEL)
    cache.get(ROTATED)
    assert cache.nbytes == W * H * MAP_BYTES_PER_PIXEL
    with TestClient(create_app(settings_factory(rigs_dir=rig_dir, rectify_cache_bytes=W * H * MAP_BYTES_PER_PIXEL - 1))) as c:
        r = c.post("/v1/rectify", files=files(board_pair), data={"rig": "front"})
        assert "MiB" in assert_problem(r, 422, "invalid-calibration")["detail"]
        assert c.get("/metrics").status_code == 200


def test_rectify_is_admitted_and_cut_at_its_deadline_like_inference(settings_factory, rig_dir, board_pair):
    """/v1/rectify is charged by pixels before decoding (503 past the budget), cut at the
    deadline (504), and runs on its own thread: a flood of rectifications leaves a disparity
    request served."""
    import asyncio

    import httpx
    from conftest import png_bytes, stereo_pair

    app = create_app(settings_factory(rigs_dir=rig_dir, max_queued_pixels=W * H))
    left, right = stereo_pair(64, 96)
    pair = {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}

    async def run():
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
                late = await c.post("/v1/rectify", files=files(board_pair), data={"rig": "front"},
                                    headers={"X-Request-Timeout-Ms": "1"})
                flood = [c.post("/v1/rectify", files=files(board_pair), data={"rig": "opencv"}) for _ in range(6)]
                answers = await asyncio.gather(*flood, c.post("/v1/disparity", files=pair))
        return late, answers

    late, answers = asyncio.run(run())
    assert_problem(late, 504, "deadline-exceeded")
    codes = [a.status_code for a in answers[:-1]]
    assert 200 in codes and 503 in codes and set(codes) <= {200, 503}, codes
    r = answers[-1]
    assert r.status_code == 200, r.text


def test_ros_camera_info_pair_gives_back_the_rig():
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        write_ros_pair(Path(tmp) / "r", ROTATED)
        cal = read_ros_pair(Path(tmp) / "r/left.yaml", Path(tmp) / "r/right.yaml")
    np.testing.assert_allclose(cal.rotation, ROTATED.rotation, atol=1e-9)
    np.testing.assert_allclose(cal.translation * (np.linalg.norm(ROTATED.translation) / np.linalg.norm(cal.translation)),
                               ROTATED.translation, atol=1e-9)
    assert abs(np.linalg.norm(cal.translation) - np.linalg.norm(ROTATED.translation)) < 1e-9


def test_rigs_are_listed_in_every_format_and_a_broken_one_is_reported(rig_client):
    body = rig_client.get("/v1/rigs").json()
    names = {r["name"]: r for r in body["rigs"]}
    assert set(names) == {"front", "opencv", "ros"} and "broken" in body["unavailable"]
    assert set(body["unavailable"]) == {"broken", "cam\\xe9ra-\\u03a9"}  # named in ASCII, left out
    assert names["front"]["digest"] == names["opencv"]["digest"]  # the same calibration, two formats
    one = rig_client.get("/v1/rigs/front").json()
    assert one["rectified"]["size"] == [W, H] and len(one["rectified"]["Q"]) == 4
    assert abs(one["rectified"]["baseline"] - np.linalg.norm(ROTATED.translation)) < 1e-6
    assert_problem(rig_client.get("/v1/rigs/nope"), 404, "unknown-rig")


def test_rectify_returns_the_rectified_pair_as_npz_and_png(rig_client, board_pair):
    r = rig_client.post("/v1/rectify", files=files(board_pair), data={"rig": "front"},
                        headers={"Accept": "application/x-npz"})
    assert r.status_code == 200, r.text
    assert r.headers["x-rig"] == "front" and "rectify;dur=" in r.headers["server-timing"]
    npz = np.load(io.BytesIO(r.content))
    assert npz["left"].shape == npz["right"].shape == (H, W) and npz["left"].dtype == np.uint8
    want = rectification(ROTATED)
    np.testing.assert_allclose(npz["Q"], want.q)
    np.testing.assert_allclose(npz["P2"], want.p_right)
    expected = want.rectify(cv2.imdecode(np.frombuffer(board_pair[0], np.uint8), cv2.IMREAD_UNCHANGED),
                            cv2.imdecode(np.frombuffer(board_pair[1], np.uint8), cv2.IMREAD_UNCHANGED))
    np.testing.assert_array_equal(npz["left"], expected[0])
    png = rig_client.post("/v1/rectify", files=files(board_pair), data={"calibration": json.dumps(ROTATED.to_json())})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (H, 2 * W, 3)
    assert png.headers["x-calibration"] == ROTATED.digest


def test_depth_and_points_from_the_rigs_rectified_camera(rig_client, board_pair):
    rect = rectification(ROTATED)
    d = rig_client.post("/v1/disparity", files=files(board_pair), data={"rig": "ros", "format": "npy"})
    assert d.status_code == 200, d.text
    assert d.headers["x-rig"] == "ros" and "rectify;dur=" in d.headers["server-timing"]
    disp = np.load(io.BytesIO(d.content))
    z = rig_client.post("/v1/depth", files=files(board_pair), data={"rig": "ros", "format": "npy"})
    assert z.status_code == 200, z.text
    depth = np.load(io.BytesIO(z.content))
    ok = np.isfinite(depth) & (depth > 0) & (disp > 1)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(depth[ok] * disp[ok], rect.focal_px * rect.baseline_m, rtol=1e-4)
    pc = rig_client.post("/v1/pointcloud", files=files(board_pair), data={"rig": "front", "stride": "8"})
    assert pc.status_code == 200, pc.text
    assert int(pc.headers["x-point-count"]) > 100


@pytest.mark.parametrize("fields,status,slug", [
    ({"rig": "nope"}, 404, "unknown-rig"),
    ({"calibration": "{not json"}, 422, "invalid-calibration"),
    ({"calibration": json.dumps({**ROTATED.to_json(), "R": np.diag([1.0, 1.0, -1.0]).tolist()})}, 422,
     "invalid-calibration"),
    ({"calibration": json.dumps({**ROTATED.to_json(), "image_size": [320, 240]})}, 422, "calibration-mismatch"),
    ({"rig": "front", "calibration": json.dumps(ROTATED.to_json())}, 422, "invalid-parameter"),
    ({"calibration": "[" * 1000 + "]" * 1000}, 422, "invalid-calibration"),  # deeper than the parser recurses
    ({"calibration": json.dumps({**ROTATED.to_json(), "x": [[[[[[[[[1]]]]]]]]]})}, 422, "invalid-calibration"),
    ({"calibration": ""}, 422, "invalid-parameter"),  # empty is not "no calibration"
    ({"rig": " "}, 422, "invalid-parameter"),
])
def test_bad_calibrations_are_refused_before_inference(rig_client, board_pair, fields, status, slug):
    body = assert_problem(rig_client.post("/v1/disparity", files=files(board_pair), data=fields), status, slug)
    assert body["detail"]


def test_rectify_follows_the_request_contract(rig_client, board_pair):
    """Repeated fields are refused, and Accept is negotiated with its quality values."""
    twice = [("left", ("l.png", board_pair[0], "image/png")), ("right", ("r.png", board_pair[1], "image/png"))]
    r = rig_client.post("/v1/rectify", files=twice, data={"rig": ["front", "opencv"]})
    assert "more than once: rig" in assert_problem(r, 422, "invalid-parameter")["detail"]
    r = rig_client.post("/v1/rectify", files=[*twice, ("left", ("l2.png", board_pair[0], "image/png"))],
                        data={"rig": "front"})
    assert "more than once: left" in assert_problem(r, 422, "invalid-parameter")["detail"]
    r = rig_client.post("/v1/rectify", files=files(board_pair), data={"rig": "front"},
                        headers={"Accept": "application/x-npz;q=0, image/png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    r = rig_client.post("/v1/rectify", files=files(board_pair), data={"rig": "front"}, headers={"Accept": "image/jpeg"})
    assert_problem(r, 406, "not-acceptable")


def test_depth_with_a_rig_takes_no_camera_numbers(rig_client, board_pair):
    r = rig_client.post("/v1/depth", files=files(board_pair), data={"rig": "front", "fx": "500", "baseline": "0.1"})
    assert_problem(r, 422, "invalid-parameter")
    assert_problem(rig_client.post("/v1/depth", files=files(board_pair)), 422, "missing-field")


def test_open_inference_protocol_takes_a_calibration(rig_client, board_pair):
    """What the page sends: binary tensors of a raw pair and parameters.calibration."""
    left = cv2.cvtColor(cv2.imdecode(np.frombuffer(board_pair[0], np.uint8), cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2RGB)
    right = cv2.cvtColor(cv2.imdecode(np.frombuffer(board_pair[1], np.uint8), cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2RGB)
    header = json.dumps({"inputs": [{"name": n, "shape": [H, W, 3], "datatype": "UINT8",
                                     "parameters": {"binary_data_size": a.nbytes}} for n, a in (("left", left),
                                                                                                 ("right", right))],
                         "outputs": [{"name": "disparity"}],
                         "parameters": {"calibration": ROTATED.to_json()}}).encode()
    r = rig_client.post("/v2/models/dbstereo-tiny/infer", content=header + left.tobytes() + right.tobytes(),
                        headers={"Inference-Header-Content-Length": str(len(header)),
                                 "Content-Type": "application/octet-stream"})
    assert r.status_code == 200, r.text
    assert r.headers["x-calibration"] == ROTATED.digest and "rectify;dur=" in r.headers["server-timing"]
    bad = header.replace(b'"parameters": {"calibration"', b'"parameters": {"calibration": 5, "x"')
    r = rig_client.post("/v2/models/dbstereo-tiny/infer", content=bad + left.tobytes() + right.tobytes(),
                        headers={"Inference-Header-Content-Length": str(len(bad))})
    assert r.status_code == 400 and "calibration" in r.json()["error"]
    deep: list = []
    inner = deep
    for _ in range(40):  # inside the 64 levels the header may nest, deeper than a calibration
        inner.append([])
        inner = inner[0]
    doc = json.loads(header)
    doc["parameters"]["calibration"] = {**ROTATED.to_json(), "x": deep}
    nested = json.dumps(doc).encode()
    r = rig_client.post("/v2/models/dbstereo-tiny/infer", content=nested + left.tobytes() + right.tobytes(),
                        headers={"Inference-Header-Content-Length": str(len(nested))})
    assert r.status_code == 400 and "calibration is nested" in r.json()["error"], r.text
