"""A stereo rig's calibration (OpenCV ``stereoCalibrate``'s outputs) and its rectification.

Convention: x_right = R x_left + T (OpenCV's), distortion in OpenCV's order (k1, k2, p1, p2, k3,
...). Read from the project's JSON, from OpenCV FileStorage YAML/XML (M1, D1, M2, D2, R, T, as
OpenCV's stereo calibration sample writes them), or calibrated here from chessboard pairs.
Torch-free: the service and ``dbstereo evaluate`` share it."""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # metres per unit of T


@dataclass(frozen=True)
class StereoCalibration:
    image_size: tuple[int, int]  # (width, height)
    k_left: np.ndarray  # 3x3
    d_left: np.ndarray  # (n,)
    k_right: np.ndarray
    d_right: np.ndarray
    rotation: np.ndarray  # 3x3, x_right = R x_left + T
    translation: np.ndarray  # (3,)
    units: str = "m"

    def to_json(self) -> dict:
        return {"image_size": list(self.image_size),
                "left": {"K": self.k_left.tolist(), "D": self.d_left.tolist()},
                "right": {"K": self.k_right.tolist(), "D": self.d_right.tolist()},
                "R": self.rotation.tolist(), "T": self.translation.tolist(), "units": self.units}

    @property
    def digest(self) -> str:
        """Content hash: the key of cached rectification maps."""
        text = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @classmethod
    def from_json(cls, data: dict) -> StereoCalibration:
        def mat(value, shape: tuple[int, ...], what: str) -> np.ndarray:
            a = np.asarray(value, np.float64)
            if a.shape != shape or not np.isfinite(a).all():
                raise ValueError(f"calibration {what}: expected finite {shape}, got {a.shape}")
            return a

        w, h = (int(v) for v in data["image_size"])
        if w <= 0 or h <= 0:
            raise ValueError("calibration image_size must be positive")
        dist = {}
        for side in ("left", "right"):
            d = np.asarray(data[side]["D"], np.float64).ravel()
            if d.size not in (4, 5, 8, 12, 14) or not np.isfinite(d).all():
                raise ValueError(f"calibration {side}.D: 4, 5, 8, 12 or 14 finite coefficients, got {d.size}")
            dist[side] = d
        t = mat(np.asarray(data["T"]).ravel(), (3,), "T")
        if w > 16384 or h > 16384:
            raise ValueError(f"calibration image_size {w}x{h} is larger than 16384 px a side")
        ks = {side: mat(data[side]["K"], (3, 3), f"{side}.K") for side in ("left", "right")}
        for side, k in ks.items():
            if not (k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[2], [0, 0, 1]) and k[1, 0] == 0):
                raise ValueError(f"calibration {side}.K is not a camera matrix (fx, fy > 0, last row 0 0 1)")
        rot = mat(data["R"], (3, 3), "R")
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
            raise ValueError("calibration R is not a rotation matrix")
        units = str(data.get("units", "m"))
        if units not in UNITS:
            raise ValueError(f"calibration units {units!r}: one of {sorted(UNITS)}")
        if not np.isfinite(t).all() or abs(t[0]) < 1e-12:
            raise ValueError("calibration T must be finite, with a horizontal baseline (T[0] != 0)")
        check_geometry((w, h), [ks["left"], ks["right"]], [dist["left"], dist["right"]], rot, t)
        return cls((w, h), ks["left"], dist["left"], ks["right"], dist["right"], rot, t, units)


# What a side-by-side rig that the service can rectify looks like; outside these a calibration
# gave a black or one-colour rectified pair, depths of 5e10 m or a negative focal length, with a 200.
MAX_ROTATION_DEG = 30.0  # between the two cameras
MAX_DISTORTION = 1e3  # any one coefficient


def check_geometry(size: tuple[int, int], ks: list[np.ndarray], ds: list[np.ndarray], rot: np.ndarray,
                   t: np.ndarray) -> None:
    """ValueError unless the calibration is a horizontal rig whose cameras can be rectified side
    by side: the baseline mostly along x, the right camera to the right, cameras turned by at most
    ``MAX_ROTATION_DEG``, principal points near the image, no skew, distortion within reason."""
    w, h = size
    if abs(t[0]) < 2 * max(abs(t[1]), abs(t[2])):
        raise ValueError(f"calibration T = {t.tolist()} is not a horizontal rig (|T[0]| must be at least twice "
                         "|T[1]| and |T[2]|); vertical and depth-wise rigs are not supported")
    if t[0] > 0:
        raise ValueError("calibration T[0] > 0: the right camera is left of the left one; swap the views "
                         "(and the cameras) and send the pair again")
    angle = float(np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0))))
    if angle > MAX_ROTATION_DEG:
        raise ValueError(f"calibration R turns the cameras {angle:.1f} degrees apart; at most {MAX_ROTATION_DEG:g}")
    for side, k, d in zip(("left", "right"), ks, ds, strict=True):
        if abs(k[0, 1]) > 1e-9 * k[0, 0]:
            raise ValueError(f"calibration {side}.K has a skew term (K[0][1] = {k[0, 1]:g}); it is not supported")
        if not (-w <= k[0, 2] <= 2 * w and -h <= k[1, 2] <= 2 * h):
            raise ValueError(f"calibration {side}.K's principal point ({k[0, 2]:g}, {k[1, 2]:g}) is far outside "
                             f"the {w}x{h} image")
        if np.abs(d).max(initial=0.0) > MAX_DISTORTION:
            raise ValueError(f"calibration {side}.D has a coefficient of {np.abs(d).max():g}; at most {MAX_DISTORTION:g}")


# A calibration's JSON is an object of matrices: a few levels deep. Deeper is not a calibration,
# and the parsers behind it recurse (Python's json raises RecursionError near 1,000 levels).
MAX_DEPTH = 8


def check_depth(data: object, limit: int = MAX_DEPTH) -> None:
    """ValueError where ``data`` (parsed JSON) nests deeper than ``limit``; iterative, so any depth
    is measured without recursing."""
    stack = [(data, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict | list):
            if depth > limit:
                raise ValueError(f"calibration is nested deeper than a calibration ({limit} levels)")
            stack.extend((v, depth + 1) for v in (node.values() if isinstance(node, dict) else node))


def parse_calibration(text: str) -> StereoCalibration:
    """The project's JSON format, as text (the ``calibration`` form field); ValueError says why not."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"calibration is not JSON: {e.msg} at character {e.pos}") from None
    except RecursionError:
        raise ValueError(f"calibration is nested deeper than a calibration ({MAX_DEPTH} levels)") from None
    if not isinstance(data, dict):
        raise ValueError("calibration must be a JSON object")
    check_depth(data)
    missing = [k for k in ("image_size", "left", "right", "R", "T") if k not in data]
    if missing:
        raise ValueError(f"calibration lacks {', '.join(missing)}")
    try:
        return StereoCalibration.from_json(data)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"calibration: {e}") from None


def read_ros_pair(left_yaml: str | Path, right_yaml: str | Path) -> StereoCalibration:
    """A ROS ``camera_info`` pair (``camera_calibration``'s left.yaml and right.yaml: K, D, R, P).
    ROS stores each camera's rectifying rotation R and rectified projection P, not the rig's
    extrinsics; with x_rect = R_i x_i and the right rectified camera B to the right of the left's
    (P2[0, 3] = -f B): x_right = R2^T R1 x_left - R2^T (B, 0, 0)."""
    import yaml

    def camera(path: str | Path) -> dict:
        doc = yaml.safe_load(read_bounded(Path(path)))
        if not isinstance(doc, dict):
            raise ValueError(f"{Path(path).name}: not a camera_info YAML mapping")

        def mat(key: str, shape: tuple[int, ...]) -> np.ndarray:
            node = doc.get(key)
            data = node.get("data") if isinstance(node, dict) else node
            if data is None:
                raise ValueError(f"{Path(path).name}: no {key}")
            return np.asarray(data, np.float64).reshape(shape)

        d = np.asarray((doc.get("distortion_coefficients") or {}).get("data", []), np.float64)
        return {"size": (int(doc["image_width"]), int(doc["image_height"])), "K": mat("camera_matrix", (3, 3)),
                "D": d if d.size else np.zeros(5), "R": mat("rectification_matrix", (3, 3)),
                "P": mat("projection_matrix", (3, 4))}

    left, right = camera(left_yaml), camera(right_yaml)
    if left["size"] != right["size"]:
        raise ValueError(f"left is {left['size']}, right is {right['size']}")
    baseline = -right["P"][0, 3] / right["P"][0, 0]
    rotation = right["R"].T @ left["R"]
    translation = -right["R"].T @ np.array([baseline, 0.0, 0.0])
    return StereoCalibration.from_json({"image_size": list(left["size"]),
                                        "left": {"K": left["K"], "D": left["D"]},
                                        "right": {"K": right["K"], "D": right["D"]},
                                        "R": rotation, "T": translation})


# A calibration file is a few kB; these bound what reading one may cost, whatever it holds.
MAX_FILE_BYTES = 1 << 20


def read_bounded(path: Path) -> str:
    """A calibration file's text, checked before any parser sees it: at most ``MAX_FILE_BYTES``,
    nested at most ``MAX_DEPTH`` deep, no YAML aliases (a 636-byte file with aliases expanded to
    10^8 elements) and no XML entities or doctype. OpenCV's FileStorage parser recurses in C++
    (a file nested 50,000 deep crashed the process), so it only reads what passed here."""
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise ValueError(f"{path.name}: {size} bytes; a calibration file has at most {MAX_FILE_BYTES}")
    text = path.read_text(errors="replace")
    suffix = path.suffix.lower()
    if suffix == ".xml":
        _check_xml(path.name, text)
    elif suffix in (".yaml", ".yml"):
        _check_yaml(path.name, text)
    return text


def _check_xml(name: str, text: str) -> None:
    import xml.etree.ElementTree as ET

    if "<!DOCTYPE" in text or "<!ENTITY" in text:
        raise ValueError(f"{name}: XML with a doctype or entities is not a calibration")
    depth = 0
    try:
        for event, _ in ET.iterparse(io.StringIO(text), events=("start", "end")):  # iterative: no recursion
            depth += 1 if event == "start" else -1
            if depth > MAX_DEPTH:
                raise ValueError(f"{name}: XML nested deeper than {MAX_DEPTH} levels")
    except ET.ParseError as e:
        raise ValueError(f"{name}: not XML ({e})") from None


def _check_yaml(name: str, text: str) -> None:
    """Walk the YAML's events (PyYAML's parser, which keeps its own stack): aliases and nesting
    past ``MAX_DEPTH`` are refused before anything is built. OpenCV's ``%YAML:1.0`` header line is
    not YAML 1.1 and is skipped for the walk."""
    import yaml

    body = text.split("\n", 1)[1] if text.startswith("%YAML:") else text
    depth = 0
    try:
        for event in yaml.parse(body, Loader=yaml.SafeLoader):
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None):
                raise ValueError(f"{name}: YAML anchors and aliases are not allowed in a calibration")
            if isinstance(event, yaml.CollectionStartEvent):
                depth += 1
                if depth > MAX_DEPTH:
                    raise ValueError(f"{name}: YAML nested deeper than {MAX_DEPTH} levels")
            elif isinstance(event, yaml.CollectionEndEvent):
                depth -= 1
    except yaml.YAMLError as e:
        raise ValueError(f"{name}: not YAML ({str(e).splitlines()[0]})") from None


def read_calibration(path: str | Path, image_size: tuple[int, int] | None = None) -> StereoCalibration:
    """JSON (the project's format) or OpenCV FileStorage YAML/XML (M1, D1, M2, D2, R, T; its
    image size from ``image_size``/``imageSize`` or the argument), read through ``read_bounded``."""
    path = Path(path)
    text = read_bounded(path)
    if path.suffix.lower() == ".json":
        return parse_calibration(text)
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY
                         | (cv2.FILE_STORAGE_FORMAT_XML if path.suffix.lower() == ".xml" else cv2.FILE_STORAGE_FORMAT_YAML))
    try:
        nodes = {k: fs.getNode(k) for k in ("M1", "D1", "M2", "D2", "R", "T")}
        if any(n.empty() for n in nodes.values()):
            raise ValueError(f"{path.name}: needs M1, D1, M2, D2, R and T")
        size = image_size
        for key in ("image_size", "imageSize"):
            node = fs.getNode(key)
            if not node.empty():
                m = node.mat()
                size = tuple(int(v) for v in (m.ravel() if m is not None else [node.at(0).real(), node.at(1).real()]))
        if size is None:
            raise ValueError(f"{path.name}: no image_size in the file; pass the frames' size")
        data = {"image_size": list(size), "left": {"K": nodes["M1"].mat(), "D": nodes["D1"].mat().ravel()},
                "right": {"K": nodes["M2"].mat(), "D": nodes["D2"].mat().ravel()},
                "R": nodes["R"].mat(), "T": nodes["T"].mat().ravel()}
        return StereoCalibration.from_json(data)
    finally:
        fs.release()


@dataclass(frozen=True)
class Rectification:
    """``stereoRectify``'s rectified cameras and the remap tables of both views."""

    p_left: np.ndarray  # 3x4
    p_right: np.ndarray
    q: np.ndarray  # 4x4 disparity-to-depth
    r_left: np.ndarray
    r_right: np.ndarray
    maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # left x/y, right x/y (fixed point)
    size: tuple[int, int]
    metres_per_unit: float = 1.0  # of the calibration's T

    @property
    def baseline_m(self) -> float:
        return self.baseline * self.metres_per_unit

    @property
    def q_metres(self) -> np.ndarray:
        """Q whose points come out in metres: its last row carries 1 / Tx."""
        q = self.q.copy()
        q[3, :] /= self.metres_per_unit
        return q

    @property
    def focal_px(self) -> float:
        return float(self.p_left[0, 0])

    @property
    def baseline(self) -> float:
        """In the calibration's units (positive)."""
        return float(abs(self.p_right[0, 3] / self.p_right[0, 0]))

    @property
    def nbytes(self) -> int:
        return int(sum(m.nbytes for m in self.maps))

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lx, ly, rx, ry = self.maps
        return (cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))


# The least share of a rectified view that must come from inside its raw image, and how far the
# rectified focal length may be from the cameras' own.
MIN_INSIDE = 0.5
MAX_ZOOM = 4.0


def rectification(cal: StereoCalibration, alpha: float = 0.0) -> Rectification:
    """OpenCV ``stereoRectify`` (zero disparity at infinity: principal points aligned) and
    ``initUndistortRectifyMap`` for both views, at the calibration's image size."""
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(cal.k_left, cal.d_left, cal.k_right, cal.d_right, cal.image_size,
                                                cal.rotation, cal.translation, flags=cv2.CALIB_ZERO_DISPARITY,
                                                alpha=alpha)
    if not all(np.isfinite(m).all() for m in (r1, r2, p1, p2, q)):
        raise ValueError("stereoRectify gave non-finite cameras for this calibration")
    if not (p1[0, 0] > 0 and p2[0, 0] > 0):
        raise ValueError("stereoRectify gave a rectified focal length <= 0 for this calibration")
    raw_f = float(np.mean([cal.k_left[0, 0], cal.k_right[0, 0]]))
    if not 1 / MAX_ZOOM <= p1[0, 0] / raw_f <= MAX_ZOOM:
        raise ValueError(f"the rectified focal length {p1[0, 0]:.4g} px is {p1[0, 0] / raw_f:.3g}x the cameras' "
                         f"{raw_f:.4g} px (at most {MAX_ZOOM:g}x either way): this calibration does not describe a "
                         "rig that can be rectified")
    lx, ly = cv2.initUndistortRectifyMap(cal.k_left, cal.d_left, r1, p1, cal.image_size, cv2.CV_16SC2)
    rx, ry = cv2.initUndistortRectifyMap(cal.k_right, cal.d_right, r2, p2, cal.image_size, cv2.CV_16SC2)
    for side, m in (("left", lx), ("right", rx)):
        inside = ((m[..., 0] >= 0) & (m[..., 0] < cal.image_size[0]) & (m[..., 1] >= 0)
                  & (m[..., 1] < cal.image_size[1])).mean()
        if inside < MIN_INSIDE:
            raise ValueError(f"the rectified {side} view would take {inside:.0%} of its pixels from inside the image "
                             f"(at least {MIN_INSIDE:.0%}): this calibration does not describe these cameras")
    return Rectification(p1, p2, q, r1, r2, (lx, ly, rx, ry), cal.image_size, UNITS[cal.units])


def find_corners(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """(N, 2) sub-pixel chessboard corners, or None where the board is not found."""
    ok, corners = cv2.findChessboardCorners(gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria).reshape(-1, 2)


def calibrate_chessboard_pairs(pairs: list[tuple[np.ndarray, np.ndarray]], pattern: tuple[int, int],
                               square: float) -> tuple[StereoCalibration, float]:
    """(calibration, stereo RMS px) from gray chessboard pairs: ``calibrateCamera`` for each camera,
    then ``stereoCalibrate`` with those intrinsics fixed."""
    board = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    board[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square
    obj, pts_l, pts_r = [], [], []
    for left, right in pairs:
        cl, cr = find_corners(left, pattern), find_corners(right, pattern)
        if cl is not None and cr is not None:
            obj.append(board)
            pts_l.append(cl.reshape(-1, 1, 2))
            pts_r.append(cr.reshape(-1, 1, 2))
    if len(obj) < 3:
        raise ValueError(f"the board was found in {len(obj)} pairs; calibration needs at least 3")
    h, w = pairs[0][0].shape[:2]
    _, k1, d1, _, _ = cv2.calibrateCamera(obj, pts_l, (w, h), None, None)
    _, k2, d2, _, _ = cv2.calibrateCamera(obj, pts_r, (w, h), None, None)
    rms, k1, d1, k2, d2, r, t, _, _ = cv2.stereoCalibrate(obj, pts_l, pts_r, k1, d1, k2, d2, (w, h),
                                                          flags=cv2.CALIB_FIX_INTRINSIC)
    return StereoCalibration((w, h), k1, d1.ravel(), k2, d2.ravel(), r, t.ravel()), float(rms)
