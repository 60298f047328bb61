"""``dbstereo bag IN --out OUT``: a recorded stereo camera (rosbag2 in MCAP or sqlite3, or a ROS 1
bag) in, an MCAP bag with disparity, depth and points out, without ROS installed (the
``rosbags`` package reads and writes the bags). Torch-free.

Two passes over the input: the first reads the stamps and pairs left and right frames by
approximate time (pairing.py); the second decodes each pair as its second frame arrives,
rectifies it from the camera_info pair (cameras.py), runs it through the local runtime or a
server with a few requests in flight, and writes the answers in order."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .cameras import StereoCameras, stereo_cameras
from .messages import (
    CAMERA_INFO,
    COMPRESSED,
    DISPARITY,
    IMAGE,
    IMAGE_TYPES,
    POINTS,
    BagError,
    camera_info,
    decode_image,
    depth_m,
    disparity_message,
    field,
    image_message,
    mono16_bits,
    points_message,
    raw_array,
    ros2_header,
    stamp_ns,
)
from .pairing import pair_by_time

OUT_TOPICS = {"disparity": "/dbstereo/disparity", "depth": "/dbstereo/depth", "points": "/dbstereo/points",
              "confidence": "/dbstereo/confidence"}


@dataclass(frozen=True)
class Topics:
    left: str
    right: str
    left_info: str
    right_info: str


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0]


def find_topics(types: dict[str, str], asked: dict[str, str | None]) -> Topics:
    """The stereo pair's four topics: those named in ``asked``, the rest found by name. The
    image topics are the one pair whose names differ only in ``left``/``right``; each
    camera_info is the one in its image topic's namespace (or its parent's)."""
    images = sorted(t for t, m in types.items() if m in IMAGE_TYPES)
    infos = sorted(t for t, m in types.items() if m == CAMERA_INFO)
    left, right = asked.get("left"), asked.get("right")
    if not (left and right):
        candidates = [(a, b) for a in images for b in images
                      if "left" in a and b == a.replace("left", "right") and (not left or a == left)
                      and (not right or b == right)]
        if len(candidates) != 1:
            raise BagError(f"cannot tell the stereo image topics apart (found {', '.join(images) or 'none'}): name them "
                           "with --left-topic and --right-topic")
        left, right = candidates[0]
    for topic in (left, right):
        if types.get(topic) not in IMAGE_TYPES:
            raise BagError(f"{topic} is not an Image or CompressedImage topic of this bag "
                           f"(image topics: {', '.join(images) or 'none'})")

    def info_for(image: str, named: str | None, side: str) -> str:
        if named:
            if types.get(named) != CAMERA_INFO:
                raise BagError(f"{named} is not a CameraInfo topic of this bag (found {', '.join(infos) or 'none'})")
            return named
        for ns in (_namespace(image), _namespace(_namespace(image))):
            near = [t for t in infos if _namespace(t) == ns]
            if len(near) == 1:
                return near[0]
        raise BagError(f"no camera_info for {image} (CameraInfo topics: {', '.join(infos) or 'none'}): rectification "
                       f"needs one per view; name it with --{side}-info")

    return Topics(left, right, info_for(left, asked.get("left_info"), "left"),
                  info_for(right, asked.get("right_info"), "right"))


class LocalBackend:
    """The local runtime (dbstereo/runtime/executor.py), one pair at a time (it uses the cores)."""

    def __init__(self, model: str, quality: str | None = None) -> None:
        from ..runtime.executor import OnnxStereo

        folder = Path(model)
        if not (folder / "model.json").exists():
            folder = Path(os.environ.get("DBSTEREO_MODEL_STORE", "model_store")) / model
        if not (folder / "model.json").exists():
            raise BagError(f"no model folder {model!r} (a folder with model.json, or a name in the model store)")
        self.runtime = OnnxStereo(folder)
        try:
            self.runtime.profile(quality)
        except ValueError as e:
            raise BagError(str(e)) from None
        self.quality = quality
        self.max_disparity = float(self.runtime.manifest.max_disparity)
        self.name = f"{self.runtime.manifest.name} {self.runtime.manifest.version} (local)"
        self._pool = ThreadPoolExecutor(1)

    def submit(self, left: np.ndarray, right: np.ndarray) -> Future:
        return self._pool.submit(self.runtime.predict_all, left, right, self.quality)

    def close(self) -> None:
        self._pool.shutdown()


class RemoteBackend:
    """A running service (client.py's StereoClient), ``jobs`` requests in flight."""

    def __init__(self, url: str, model: str | None, jobs: int, timeout: float, quality: str | None = None) -> None:
        import httpx

        from ..client import StereoClient

        self.client = StereoClient(url, timeout=timeout, quality=quality)
        self.model, self.jobs = model, jobs
        # The model's range from the catalogue, for DisparityImage.max_disparity (0 if unlisted).
        try:
            catalogue = httpx.get(f"{url.rstrip('/')}/v1/models", timeout=timeout).json()
            name = model or catalogue.get("default")
            self.max_disparity = float(next(m["max_disparity"] for m in catalogue["models"] if m["name"] == name))
        except (httpx.HTTPError, ValueError, KeyError, TypeError, StopIteration):
            self.max_disparity = 0.0
        self.name = f"{model or 'the default model'} at {url}"
        self._pool = ThreadPoolExecutor(jobs)

    def submit(self, left: np.ndarray, right: np.ndarray) -> Future:
        fields = {"model": self.model} if self.model else {}
        return self._pool.submit(self.client.disparity_and_confidence, left, right, **fields)

    def close(self) -> None:
        self._pool.shutdown()
        self.client.close()


def _ros2_copy(ts2, msg: Any, msgtype: str):
    """A ROS 1 stereo message (Image, CompressedImage, CameraInfo) as its ROS 2 twin."""
    hdr = ros2_header(ts2, msg)
    if msgtype == IMAGE:
        return ts2.types[IMAGE](header=hdr, height=msg.height, width=msg.width, encoding=msg.encoding,
                                is_bigendian=msg.is_bigendian, step=msg.step, data=msg.data)
    if msgtype == COMPRESSED:
        return ts2.types[COMPRESSED](header=hdr, format=msg.format, data=msg.data)
    roi = msg.roi
    return ts2.types[CAMERA_INFO](
        header=hdr, height=msg.height, width=msg.width, distortion_model=msg.distortion_model,
        d=np.asarray(field(msg, "d"), np.float64), k=np.asarray(field(msg, "k"), np.float64),
        r=np.asarray(field(msg, "r"), np.float64), p=np.asarray(field(msg, "p"), np.float64),
        binning_x=msg.binning_x, binning_y=msg.binning_y,
        roi=ts2.types["sensor_msgs/msg/RegionOfInterest"](x_offset=roi.x_offset, y_offset=roi.y_offset,
                                                          height=roi.height, width=roi.width,
                                                          do_rectify=bool(roi.do_rectify)))


@dataclass
class Summary:
    pairs: int = 0
    unmatched_left: int = 0
    unmatched_right: int = 0
    seconds: float = 0.0

    def line(self) -> str:
        per = 1000.0 * self.seconds / self.pairs if self.pairs else 0.0
        return (f"{self.pairs} pairs, {self.unmatched_left} left and {self.unmatched_right} right frames unmatched, "
                f"{per:.0f} ms per pair")


def convert(args: argparse.Namespace) -> Summary:
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    src, out = Path(args.input), Path(args.out)
    if out.exists():
        raise BagError(f"{out} exists: give a new path for the output bag")
    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    default_store = get_typestore(Stores.ROS1_NOETIC if src.suffix == ".bag" else Stores.ROS2_HUMBLE)
    summary = Summary()
    with AnyReader([src], default_typestore=default_store) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        topics = find_topics(types, {"left": args.left_topic, "right": args.right_topic,
                                     "left_info": args.left_info, "right_info": args.right_info})
        conns = {name: [c for c in reader.connections if c.topic == t] for name, t in vars(topics).items()}

        # Pass 1: the camera_info pair (the first of each) and every frame's stamp.
        infos: dict[str, Any] = {}
        for conn, _, raw in reader.messages(connections=conns["left_info"] + conns["right_info"]):
            side = "left" if conn.topic == topics.left_info else "right"
            infos.setdefault(side, camera_info(reader.deserialize(raw, conn.msgtype)))
            if len(infos) == 2:
                break
        for side in ("left", "right"):
            if side not in infos:
                raise BagError(f"{getattr(topics, side + '_info')} holds no CameraInfo message: rectification needs one")
        cameras = stereo_cameras(infos["left"], infos["right"])
        stamps: dict[str, list[int]] = {"left": [], "right": []}
        shift = None
        for conn, _, raw in reader.messages(connections=conns["left"] + conns["right"]):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            stamps["left" if conn.topic == topics.left else "right"].append(stamp_ns(msg))
            if shift is None and conn.msgtype == IMAGE and str(msg.encoding).lower() == "mono16":
                shift = mono16_bits(raw_array(msg)) - 8
        order = {s: np.argsort(np.asarray(v, np.int64), kind="stable") for s, v in stamps.items()}
        sorted_stamps = {s: [stamps[s][i] for i in order[s]] for s in stamps}
        pairing = pair_by_time(sorted_stamps["left"], sorted_stamps["right"], int(args.slop_ms * 1e6))
        partner = {}
        for k, (i, j) in enumerate(pairing.pairs):
            partner[("left", int(order["left"][i]))] = k
            partner[("right", int(order["right"][j]))] = k
        summary.unmatched_left, summary.unmatched_right = pairing.unmatched_left, pairing.unmatched_right
        total = len(pairing.pairs)
        if not total:
            raise BagError(f"no left frame has a right frame within {args.slop_ms:g} ms ({len(stamps['left'])} left, "
                           f"{len(stamps['right'])} right frames): raise --slop-ms?")

        backend = (RemoteBackend(args.url, args.model, args.jobs, args.timeout, args.quality) if args.url
                   else LocalBackend(args.model or "dbstereo-tiny", args.quality))
        from ..remote_infer import Progress

        progress = Progress(total)
        t0 = time.perf_counter()
        writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            _second_pass(reader, writer, ts2, topics, conns, cameras, partner, backend, shift, args, progress,
                         summary)
        finally:
            writer.close()
            backend.close()
        summary.seconds = time.perf_counter() - t0
    return summary


def _second_pass(reader, writer, ts2, topics: Topics, conns, cameras: StereoCameras, partner: dict, backend,
                 shift: int | None, args, progress, summary: Summary) -> None:
    is_ros1 = not reader.is2
    out_conns = {name: writer.add_connection(topic, {"disparity": DISPARITY, "points": POINTS}.get(name, IMAGE),
                                             typestore=ts2)
                 for name, topic in OUT_TOPICS.items() if name != "confidence" or args.confidence}
    copies = {}
    if not args.no_copy:
        wanted = reader.connections if not is_ros1 else [c for cs in conns.values() for c in cs]
        for c in wanted:
            if c.topic in copies or c.topic in OUT_TOPICS.values():
                continue
            copies[c.topic] = (writer.add_connection(c.topic, c.msgtype, typestore=ts2) if is_ros1 or c.msgtype in ts2.types
                               else writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef, rihs01=c.digest
                                                          if c.digest.startswith("RIHS01_") else None))
    # The next pair decodes while this one runs; a server gets --jobs requests at once.
    max_in_flight = args.jobs if args.url else 1
    seen = {"left": 0, "right": 0}
    halves: dict[int, dict[str, Any]] = {}
    in_flight: deque = deque()

    def finish(item) -> None:
        fut, msg, left = item
        disparity, confidence = fut.result()
        hdr2 = ros2_header(ts2, msg)
        t_ns = stamp_ns(msg)
        max_d = max(backend.max_disparity, float(np.nanmax(disparity)) if np.isfinite(disparity).any() else 0.0)
        messages = {"disparity": disparity_message(ts2, hdr2, disparity, cameras.f, cameras.t, max_d)}
        depth = depth_m(np.where(disparity > 0, disparity, np.nan), cameras.f, cameras.t, cameras.doffs)
        messages["depth"] = image_message(ts2, hdr2, depth, "32FC1")
        messages["points"] = points_message(ts2, hdr2, depth, left, cameras.f, cameras.cx, cameras.cy)
        if args.confidence and confidence is not None:
            messages["confidence"] = image_message(ts2, hdr2, confidence.astype(np.float32), "32FC1")
        for name, m in messages.items():
            writer.write(out_conns[name], t_ns, ts2.serialize_cdr(m, m.__msgtype__))
        summary.pairs += 1
        progress.step(True)

    for conn, t, raw in reader.messages():
        if conn.topic in copies:
            if is_ros1:
                m = reader.deserialize(raw, conn.msgtype)
                writer.write(copies[conn.topic], t, ts2.serialize_cdr(_ros2_copy(ts2, m, conn.msgtype), conn.msgtype))
            else:
                writer.write(copies[conn.topic], t, raw)
        if conn.topic not in (topics.left, topics.right):
            continue
        side = "left" if conn.topic == topics.left else "right"
        index = seen[side]
        seen[side] += 1
        k = partner.get((side, index))
        if k is None:
            continue
        msg = reader.deserialize(raw, conn.msgtype)
        halves.setdefault(k, {})[side] = (msg, decode_image(msg, conn.msgtype, shift))
        if len(halves[k]) < 2:
            continue
        pair = halves.pop(k)
        (lmsg, limg), (_, rimg) = pair["left"], pair["right"]
        if limg.ndim != rimg.ndim:
            raise BagError(f"the left frames are {'grey' if limg.ndim == 2 else 'colour'}, the right ones are not")
        left, right = cameras.rectify(limg, rimg)
        in_flight.append((backend.submit(left, right), lmsg, left))
        while len(in_flight) > max_in_flight:
            finish(in_flight.popleft())
    while in_flight:
        finish(in_flight.popleft())


def run(args: argparse.Namespace) -> int:
    """The command: a summary on stdout, or one line saying what is wrong and exit status 2
    (what was written until then is a closed, readable bag)."""
    try:
        from rosbags.highlevel import AnyReaderError
        from rosbags.rosbag1 import ReaderError as Reader1Error
        from rosbags.rosbag2 import ReaderError as Reader2Error
        from rosbags.rosbag2 import WriterError
        from rosbags.serde import SerdeError
    except ImportError:
        print("error: dbstereo bag needs the rosbags package: pip install 'dbstereo-service[ros]'", file=sys.stderr)
        return 2
    from ..client import StereoError

    bag_errors = (BagError, AnyReaderError, Reader1Error, Reader2Error, WriterError, SerdeError, StereoError,
                  FileNotFoundError)
    try:
        summary = convert(args)
    except bag_errors as e:
        print(f"\nerror: {args.input}: {e}", file=sys.stderr)
        return 2
    except (KeyError, IndexError, EOFError, OSError, ValueError) as e:  # a message cut short or corrupt
        print(f"\nerror: {args.input}: unreadable bag or message ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    print(f"{args.out}: {summary.line()}")
    return 0


def add_parser(sub) -> None:
    q = sub.add_parser("bag", help="a recorded stereo camera (rosbag2 MCAP/sqlite3 or ROS 1 bag) to an MCAP bag of "
                                   "disparity, depth and points")
    q.add_argument("input", help="rosbag2 folder (or its .mcap file), or a ROS 1 .bag")
    q.add_argument("--out", required=True, help="the MCAP bag to write (a new folder)")
    q.add_argument("--left-topic", help="left Image or CompressedImage topic (found by name where the bag has one pair)")
    q.add_argument("--right-topic")
    q.add_argument("--left-info", help="left CameraInfo topic (found in the image topic's namespace)")
    q.add_argument("--right-info")
    q.add_argument("--slop-ms", type=float, default=10.0,
                   help="largest left/right stamp difference of a pair (ApproximateTime's slop), default 10")
    q.add_argument("--url", help="a running service (default: the local runtime)")
    q.add_argument("--model", help="model name (in the model store or at the server) or folder; default: the "
                                   "server's default, locally dbstereo-tiny")
    q.add_argument("--quality", choices=("fast", "balanced", "best"),
                   help="quality profile (runtime/profiles.py); default balanced, or the service's default with --url")
    q.add_argument("--jobs", type=int, default=4, help="requests in flight to --url (default 4)")
    q.add_argument("--timeout", type=float, default=60.0, help="seconds per request to --url")
    q.add_argument("--confidence", action="store_true", help="also write /dbstereo/confidence (32FC1, 0-1)")
    q.add_argument("--no-copy", action="store_true", help="do not copy the input topics into the output")
    q.set_defaults(func=run)
