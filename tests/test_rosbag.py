"""``dbstereo bag``: bags written here (rosbag2 in MCAP and sqlite3, ROS 1; Image and
CompressedImage), through a real server or the local runtime, read back with rosbags and
compared with ``POST /v1/disparity`` on the same frames."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from conftest import png_bytes, stereo_pair
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from dbstereo.calibration import calibrate_chessboard_pairs, rectification
from dbstereo.cli import main
from dbstereo.rig_corners import rig_pairs
from dbstereo.rosbag.pairing import pair_by_time

TS2, TS1 = get_typestore(Stores.ROS2_HUMBLE), get_typestore(Stores.ROS1_NOETIC)
MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000


def _time(ts, t_ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _header(ts, t_ns: int, frame: str):
    kw = {"seq": 0} if ts is TS1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=_time(ts, t_ns), frame_id=frame, **kw)


def _image(ts, t_ns: int, frame: str, img: np.ndarray, kind: str):
    hdr = _header(ts, t_ns, frame)
    if kind == "compressed":
        return ts.types["sensor_msgs/msg/CompressedImage"](header=hdr, format="png",
                                                           data=np.frombuffer(png_bytes(img), np.uint8))
    enc = {2: "mono8", 3: "rgb8"}[img.ndim] if kind == "image" else kind
    data = img[..., ::-1] if enc == "bgr8" else img
    data = np.ascontiguousarray(data)
    return ts.types["sensor_msgs/msg/Image"](header=hdr, height=img.shape[0], width=img.shape[1], encoding=enc,
                                             is_bigendian=0, step=data.strides[0], data=data.view(np.uint8).ravel())


def _info(ts, t_ns: int, frame: str, size, k, d, r, p):
    names = ("D", "K", "R", "P") if ts is TS1 else ("d", "k", "r", "p")
    mats = dict(zip(names, (np.asarray(d, np.float64).ravel(), np.asarray(k, np.float64).ravel(),
                            np.asarray(r, np.float64).ravel(), np.asarray(p, np.float64).ravel()), strict=True))
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return ts.types["sensor_msgs/msg/CameraInfo"](header=_header(ts, t_ns, frame), height=size[1], width=size[0],
                                                  distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                                                  **mats)


def rectified_infos(size, f=200.0, baseline=0.1):
    w, h = size
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    p_left = np.hstack([k, np.zeros((3, 1))])
    p_right = p_left.copy()
    p_right[0, 3] = -f * baseline
    return (k, np.zeros(5), np.eye(3), p_left), (k, np.zeros(5), np.eye(3), p_right)


def write_bag(path: Path, pairs, infos, *, fmt: str = "mcap", kind: str = "image", right_delay_ns: int = 2 * MS,
              period_ns: int = 100 * MS, skip_right: tuple[int, ...] = (), with_infos: bool = True,
              info_size: tuple[int, int] | None = None) -> list[int]:
    """A stereo bag of ``pairs`` (uint8 arrays) under /stereo/{left,right}/image_raw and their
    camera_info; returns the left stamps. ``fmt``: mcap, sqlite3 or ros1."""
    ts = TS1 if fmt == "ros1" else TS2
    image_type = "sensor_msgs/msg/CompressedImage" if kind == "compressed" else "sensor_msgs/msg/Image"
    if fmt == "ros1":
        writer = Writer1(path)
    else:
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
    writer.open()
    try:
        conn = {side: writer.add_connection(f"/stereo/{side}/image_raw", image_type, typestore=ts)
                for side in ("left", "right")}
        if with_infos:
            conn.update({f"{side}_info": writer.add_connection(f"/stereo/{side}/camera_info",
                                                                "sensor_msgs/msg/CameraInfo", typestore=ts)
                         for side in ("left", "right")})
        serialize = ts.serialize_ros1 if fmt == "ros1" else ts.serialize_cdr
        stamps = []
        for i, (left, right) in enumerate(pairs):
            t = T0 + i * period_ns
            stamps.append(t)
            msgs = [("left", t, _image(ts, t, "stereo_left", left, kind))]
            if i not in skip_right:
                msgs.append(("right", t + right_delay_ns, _image(ts, t + right_delay_ns, "stereo_right", right, kind)))
            if with_infos:
                size = info_size or (left.shape[1], left.shape[0])
                msgs += [(f"{side}_info", t, _info(ts, t, f"stereo_{side}", size, *info))
                         for side, info in zip(("left", "right"), infos, strict=True)]
            for name, stamp, msg in msgs:
                writer.write(conn[name], stamp, serialize(msg, msg.__msgtype__))
    finally:
        writer.close()
    return stamps


def read_out(path: Path) -> dict[str, list]:
    got: dict[str, list] = {}
    with AnyReader([path], default_typestore=TS2) as reader:
        for conn, t, raw in reader.messages():
            got.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return got


def disparity_of(msg) -> np.ndarray:
    img = msg.image
    return np.frombuffer(bytes(img.data), np.float32).reshape(img.height, img.width)


def server_disparity(url: str, left: np.ndarray, right: np.ndarray, **fields) -> np.ndarray:
    import io

    r = httpx.post(f"{url}/v1/disparity", data={"format": "npy", **fields}, timeout=60,
                   files={"left": ("l.png", png_bytes(left), "image/png"),
                          "right": ("r.png", png_bytes(right), "image/png")})
    assert r.status_code == 200, r.text
    return np.load(io.BytesIO(r.content))


def same_disparity(ours: np.ndarray, server: np.ndarray) -> float:
    """Share of pixels where the bag's disparity is the server's within 0.01 px (both invalid counts)."""
    server_valid = np.isfinite(server) & (server > 0)
    ours_valid = ours > 0
    assert server_valid.mean() > 0.5, "a comparison of mostly invalid maps would say little"
    agree = np.where(server_valid & ours_valid, np.abs(ours - np.nan_to_num(server)) <= 0.01, server_valid == ours_valid)
    return float(agree.mean())


def test_pairing_is_mutual_nearest_within_the_slop():
    left = [0, 100, 200, 300, 400]
    right = [2, 103, 305, 330, 999]  # 200 has no partner; 300's nearest is 305, 330 is nobody's
    p = pair_by_time(left, right, slop_ns=10)
    assert p.pairs == [(0, 0), (1, 1), (3, 2)]
    assert (p.unmatched_left, p.unmatched_right) == (2, 2)
    assert pair_by_time(left, right, slop_ns=1).pairs == []
    with pytest.raises(ValueError):
        pair_by_time([5, 1], [1, 5], 10)


@pytest.mark.slow
def test_a_rectified_mono8_recording_through_the_server_is_the_servers_answer(tmp_path, live_server):
    """The issue's recording: rosbag2 MCAP, rectified mono8 with camera_info, the right view
    stamped 2 ms after the left, through --url."""
    pairs = []
    for seed in range(3):
        left, right = stereo_pair(96, 160, shift=6 + 2 * seed, seed=seed)
        pairs.append((cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)))
    size = (160, 96)
    infos = rectified_infos(size, f=200.0, baseline=0.12)
    stamps = write_bag(tmp_path / "in", pairs, infos, fmt="mcap")
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "in"), "--out", str(out), "--url", live_server]) == 0
    assert list(out.glob("*.mcap")), "the output is an MCAP bag"
    got = read_out(out)
    for topic in ("/dbstereo/disparity", "/dbstereo/depth", "/dbstereo/points"):
        assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in got[topic]] == stamps, topic
        assert [t for t, _ in got[topic]] == stamps
        assert {m.header.frame_id for _, m in got[topic]} == {"stereo_left"}
    assert len(got["/stereo/left/image_raw"]) == 3 and len(got["/stereo/right/camera_info"]) == 3  # copied
    for (_, msg), (left, right) in zip(got["/dbstereo/disparity"], pairs, strict=True):
        assert msg.f == pytest.approx(200.0) and msg.t == pytest.approx(0.12)
        ours, theirs = disparity_of(msg), server_disparity(live_server, left, right)
        assert ours.shape == theirs.shape == (96, 160)
        assert same_disparity(ours, theirs) >= 0.99
        assert msg.valid_window.width > 0 and msg.max_disparity >= max(192.0, np.nanmax(theirs))
    _, depth = got["/dbstereo/depth"][0]
    z = np.frombuffer(bytes(depth.data), np.float32).reshape(96, 160)
    d = disparity_of(got["/dbstereo/disparity"][0][1])
    ok = d > 0
    np.testing.assert_allclose(z[ok], 200.0 * 0.12 / d[ok], rtol=1e-5)
    _, cloud = got["/dbstereo/points"][0]
    pts = np.frombuffer(bytes(cloud.data), np.float32).reshape(96, 160, 4)
    assert (cloud.height, cloud.width, cloud.point_step) == (96, 160, 16)
    np.testing.assert_allclose(pts[..., 2][ok], z[ok], rtol=1e-6)


@pytest.fixture(scope="module")
def rig():
    """OpenCV's stereo sample (the real rig of test_real_rig.py), calibrated here, and two raw pairs."""
    from test_real_rig import FOLDER, PATTERN

    if FOLDER is None:
        pytest.skip("OpenCV's stereo sample is not installed (opencv-doc)")
    found = [(lp, rp) for _, lp, rp in rig_pairs(FOLDER)]
    grey = [(cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)) for lp, rp in found]
    cal, _ = calibrate_chessboard_pairs(grey, PATTERN, 0.025)
    colour = [(cv2.imread(str(lp))[..., ::-1], cv2.imread(str(rp))[..., ::-1]) for lp, rp in found[:2]]
    return cal, colour


@pytest.mark.slow
def test_raw_rig_frames_are_rectified_from_camera_info_as_the_service_rectifies_them(tmp_path, live_server, rig):
    """camera_info from the rig's rectification (K, D, R, P), raw bgr8 frames in sqlite3: the
    bag's disparity is /v1/disparity's with the rig's calibration."""
    cal, pairs = rig
    rect = rectification(cal)
    infos = ((cal.k_left, cal.d_left, rect.r_left, rect.p_left), (cal.k_right, cal.d_right, rect.r_right, rect.p_right))
    write_bag(tmp_path / "in", pairs, infos, fmt="sqlite3", kind="bgr8")
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "in"), "--out", str(out), "--url", live_server, "--no-copy"]) == 0
    got = read_out(out)
    assert "/stereo/left/image_raw" not in got
    calibration = json.dumps(cal.to_json())
    for (_, msg), (left, right) in zip(got["/dbstereo/disparity"], pairs, strict=True):
        assert msg.f == pytest.approx(rect.focal_px) and msg.t == pytest.approx(rect.baseline)
        theirs = server_disparity(live_server, left, right, calibration=calibration)
        assert same_disparity(disparity_of(msg), theirs) >= 0.99


@pytest.mark.slow
def test_a_ros1_bag_of_compressed_images_runs_on_the_local_runtime(tmp_path, model_store, capsys):
    from dbstereo.runtime.executor import OnnxStereo

    pairs = [stereo_pair(96, 160, shift=5, seed=s) for s in range(2)]
    write_bag(tmp_path / "in.bag", pairs, rectified_infos((160, 96)), fmt="ros1", kind="compressed",
              skip_right=(1,))
    folder = model_store / "dbstereo-tiny"
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "in.bag"), "--out", str(out), "--model", str(folder), "--confidence"]) == 0
    assert "1 pairs, 1 left and 0 right frames unmatched" in capsys.readouterr().out
    got = read_out(out)
    assert len(got["/dbstereo/disparity"]) == len(got["/dbstereo/confidence"]) == 1
    assert len(got["/stereo/left/image_raw"]) == 2  # copied, as ROS 2 messages
    want, _ = OnnxStereo(folder).predict_all(*pairs[0])
    assert same_disparity(disparity_of(got["/dbstereo/disparity"][0][1]), want) >= 0.99
    # --quality runs that profile of the pipeline (runtime/profiles.py).
    fast = tmp_path / "fast"
    assert main(["bag", str(tmp_path / "in.bag"), "--out", str(fast), "--model", str(folder), "--quality", "fast"]) == 0
    want_fast, _ = OnnxStereo(folder).predict_all(*pairs[0], quality="fast")
    assert same_disparity(disparity_of(read_out(fast)["/dbstereo/disparity"][0][1]), want_fast) >= 0.99
    assert same_disparity(want_fast, want) < 0.99


def test_bad_bags_get_a_message_and_status_2_never_a_traceback(tmp_path, capsys):
    pairs = [stereo_pair(64, 96, seed=s) for s in range(2)]
    infos = rectified_infos((96, 64))
    write_bag(tmp_path / "noinfo", pairs, infos, with_infos=False)
    assert main(["bag", str(tmp_path / "noinfo"), "--out", str(tmp_path / "o1")]) == 2
    assert "no camera_info for /stereo/left/image_raw" in capsys.readouterr().err

    write_bag(tmp_path / "good", pairs, infos)
    mcap = next((tmp_path / "good").glob("*.mcap"))
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "metadata.yaml").write_text((tmp_path / "good" / "metadata.yaml").read_text())
    (cut / mcap.name).write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    assert main(["bag", str(cut), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err

    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 100)
    assert main(["bag", str(tmp_path / "junk.bag"), "--out", str(tmp_path / "o3")]) == 2
    assert "error:" in capsys.readouterr().err

    write_bag(tmp_path / "sizes", pairs, rectified_infos((100, 64)), info_size=(100, 64))
    assert main(["bag", str(tmp_path / "sizes"), "--out", str(tmp_path / "o4")]) == 2
    assert "camera_info says 100x64" in capsys.readouterr().err
    written = read_out(tmp_path / "o4")  # what was written before the error is a closed, readable bag
    assert len(written["/stereo/left/image_raw"]) == 1 and "/dbstereo/disparity" not in written


def test_every_image_encoding_decodes_to_what_the_network_takes():
    from dbstereo.rosbag.messages import BagError, decode_image, mono16_bits, raw_array

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    grey = rgb[..., 0].copy()
    assert np.array_equal(decode_image(_image(TS2, 0, "c", rgb, "rgb8"), "sensor_msgs/msg/Image"), rgb)
    assert np.array_equal(decode_image(_image(TS2, 0, "c", rgb, "bgr8"), "sensor_msgs/msg/Image"), rgb)
    assert np.array_equal(decode_image(_image(TS2, 0, "c", grey, "mono8"), "sensor_msgs/msg/Image"), grey)
    assert np.array_equal(decode_image(_image(TS2, 0, "c", rgb, "compressed"), "sensor_msgs/msg/CompressedImage"), rgb)
    # mono16 from a 12-bit sensor, with row padding (step > width * 2), big-endian too
    twelve = rng.integers(0, 4096, (5, 7), dtype=np.uint16)
    for big in (False, True):
        rows = np.zeros((5, 16), np.uint8)
        rows[:, :14] = twelve.astype(">u2" if big else "<u2").view(np.uint8).reshape(5, 14)
        msg = TS2.types["sensor_msgs/msg/Image"](header=_header(TS2, 0, "c"), height=5, width=7, encoding="mono16",
                                                 is_bigendian=int(big), step=16, data=rows.ravel())
        assert np.array_equal(raw_array(msg), twelve)
        shift = mono16_bits(raw_array(msg)) - 8
        assert shift == 4 and np.array_equal(decode_image(msg, "sensor_msgs/msg/Image", shift), (twelve >> 4).astype(np.uint8))
    short = TS2.types["sensor_msgs/msg/Image"](header=_header(TS2, 0, "c"), height=5, width=7, encoding="mono8",
                                               is_bigendian=0, step=7, data=np.zeros(20, np.uint8))
    with pytest.raises(BagError, match="fewer than it needs"):
        decode_image(short, "sensor_msgs/msg/Image")
    with pytest.raises(BagError, match="not one of"):
        decode_image(TS2.types["sensor_msgs/msg/Image"](header=_header(TS2, 0, "c"), height=1, width=1,
                                                        encoding="yuv422", is_bigendian=0, step=2,
                                                        data=np.zeros(2, np.uint8)), "sensor_msgs/msg/Image")
