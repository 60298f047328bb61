"""Camera rigs: calibrations loaded once at startup from ``DBSTEREO_RIGS_DIR`` (NAME.json,
NAME.yaml/.yml/.xml with OpenCV's M1 ... T, or NAME/left.yaml + NAME/right.yaml from ROS), a
request's inline ``calibration``, and the rectification maps of each, cached by content hash
in a bounded LRU. Requests never write anything: replicas given the same files agree."""

from __future__ import annotations

import logging
import re
import threading
from collections import OrderedDict
from pathlib import Path

import cv2

from dbstereo.calibration import (
    Rectification,
    StereoCalibration,
    parse_calibration,
    read_calibration,
    read_ros_pair,
    rectification,
)

from .problems import Problem

log = logging.getLogger("dbstereo.service")


# What a rig may be called: its name goes back in a header, which carries Latin-1 at most.
RIG_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")


def load_rigs(folder: Path | None) -> tuple[dict[str, StereoCalibration], dict[str, str]]:
    """(rigs by name, load failures by name). A bad file never stops the others."""
    rigs: dict[str, StereoCalibration] = {}
    failures: dict[str, str] = {}
    if folder is None:
        return rigs, failures
    if not folder.is_dir():
        return rigs, {"<rigs>": f"rigs folder {folder} does not exist"}
    for path in sorted(folder.iterdir()):
        name = path.stem if path.is_file() else path.name
        is_rig = ((path / "left.yaml").exists() and (path / "right.yaml").exists() if path.is_dir()
                  else path.suffix.lower() in (".json", ".yaml", ".yml", ".xml"))
        if is_rig and not RIG_NAME.fullmatch(name):
            failures[name.encode("ascii", "backslashreplace").decode()] = (
                "a rig's name is 1-64 of A-Z a-z 0-9 . _ - (it is sent back in the X-Rig header)")
            continue
        try:
            if path.is_dir():
                if not ((path / "left.yaml").exists() and (path / "right.yaml").exists()):
                    continue
                rigs[name] = read_ros_pair(path / "left.yaml", path / "right.yaml")
            elif path.suffix.lower() == ".json":
                rigs[name] = read_calibration(path)
            elif path.suffix.lower() in (".yaml", ".yml", ".xml"):
                rigs[name] = read_calibration(path)
            else:
                continue
            log.info("rig %s loaded from %s", name, path.name)
        except Exception as e:  # noqa: BLE001 - reported and left out, by design
            failures[name] = f"{type(e).__name__}: {e}"
            log.error("rig %s failed to load: %s", name, failures[name])
    return rigs, failures


# Both views' remap tables (cv2.CV_16SC2: two int16 coordinates and a uint16 interpolation index
# per pixel, 6 bytes, per view).
MAP_BYTES_PER_PIXEL = 12


class RectificationCache:
    """Rectification maps by calibration hash, least recently used out first, at most
    ``max_bytes`` of maps (a 640x480 rig holds 3.7 MB: ``MAP_BYTES_PER_PIXEL``). A calibration
    whose maps alone exceed the bound is refused before they are built. Used from the codec
    threads: locked."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._maps: OrderedDict[str, Rectification] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    @property
    def nbytes(self) -> int:
        with self._lock:
            return sum(r.nbytes for r in self._maps.values())

    def get(self, cal: StereoCalibration) -> Rectification:
        key = cal.digest
        with self._lock:
            rect = self._maps.get(key)
            if rect is not None:
                self._maps.move_to_end(key)
                self.hits += 1
                return rect
        need = cal.image_size[0] * cal.image_size[1] * MAP_BYTES_PER_PIXEL
        if need > self.max_bytes:
            raise Problem("invalid-calibration", f"the rectification maps of a {cal.image_size[0]}x{cal.image_size[1]} "
                                                 f"rig take {need / 2**20:.1f} MiB; the cache holds at most "
                                                 f"{self.max_bytes / 2**20:.1f} MiB (DBSTEREO_RECTIFY_CACHE_BYTES)")
        try:
            rect = rectification(cal)  # outside the lock: a few ms, other rigs need not wait
        except (ValueError, cv2.error) as e:
            raise Problem("invalid-calibration", f"the calibration cannot be rectified: {e}") from None
        with self._lock:
            self.misses += 1
            self._maps[key] = rect
            self._maps.move_to_end(key)
            while len(self._maps) > 1 and sum(r.nbytes for r in self._maps.values()) > self.max_bytes:
                self._maps.popitem(last=False)
        return rect


class Rigs:
    """The service's rigs and its rectification cache."""

    def __init__(self, folder: Path | None, cache_bytes: int) -> None:
        self.by_name, self.failures = load_rigs(folder)
        self.cache = RectificationCache(cache_bytes)

    def resolve(self, rig: str | None, calibration: str | None) -> tuple[StereoCalibration, dict[str, str]] | None:
        """A request's calibration and the header that names it, or None when it gives none."""
        for field, value in (("rig", rig), ("calibration", calibration)):
            if value is not None and not value.strip():
                # An empty field is a client's mistake, not "no calibration": the raw pair would be
                # answered as if rectified.
                raise Problem("invalid-parameter", f"{field} is empty: give a {field} or leave the field out")
        if rig is not None and calibration is not None:
            raise Problem("invalid-parameter", "give rig or calibration, not both")
        if rig is not None:
            cal = self.by_name.get(rig)
            if cal is None:
                raise Problem("unknown-rig", f"no rig {rig!r}; loaded: {sorted(self.by_name)}")
            return cal, {"X-Rig": rig, "X-Calibration": cal.digest}
        if calibration is not None:
            try:
                cal = parse_calibration(calibration)
            except ValueError as e:
                raise Problem("invalid-calibration", str(e)) from None
            return cal, {"X-Calibration": cal.digest}
        return None

    def describe(self, name: str) -> dict:
        cal = self.by_name.get(name)
        if cal is None:
            raise Problem("unknown-rig", f"no rig {name!r}; loaded: {sorted(self.by_name)}")
        rect = self.cache.get(cal)
        return {"name": name, "digest": cal.digest, "calibration": cal.to_json(),
                "rectified": {"size": list(rect.size), "P1": rect.p_left.tolist(), "P2": rect.p_right.tolist(),
                              "Q": rect.q.tolist(), "focal_px": rect.focal_px, "baseline": rect.baseline,
                              "units": cal.units}}
