"""The client side of ``/v1/stream`` (service/streams.py has the protocol): frames out as raw
uint8 arrays (nothing to encode), answers back in order, a window of frames in flight, and a
reconnect that loses nothing. Torch-free; ``StereoClient.stream`` is its front.

Why a window: one frame at a time leaves the server idle while an answer travels back and the
next frame travels out; with ``in_flight`` frames sent ahead and ``max_pending = in_flight - 1``
asked for, the server always has the next frame at hand and never has to drop one.
"""

from __future__ import annotations

import io
import json
import struct
import time
from collections import deque
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .client_errors import from_problem

# Closes after which the session is opened again and the unanswered frames are sent again:
# 1001 going away, 1006 no close frame (the connection broke), 1011 server error, 1012 service
# restart (a drain), 1013 try again later. An upgrade refused with 503 is retried too.
RECONNECT = (1001, 1006, 1011, 1012, 1013)


class StreamClosed(Exception):
    """The session ended in a way that retrying does not cure (a bad opening, 1008)."""

    def __init__(self, code: int | None, reason: str) -> None:
        super().__init__(f"stream closed: {code} {reason}")
        self.code, self.reason = code, reason


def ws_url(url: str) -> str:
    base = url.rstrip("/")
    if base.startswith("https://"):
        return "wss://" + base[len("https://"):] + "/v1/stream"
    return "ws://" + base.removeprefix("http://") + "/v1/stream"


def _array(image: Any) -> np.ndarray:
    """A frame's view as a C-contiguous uint8 (H, W) or (H, W, 3) RGB array."""
    if isinstance(image, (str, Path)):
        import cv2

        img = cv2.imread(str(image), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot read image {image}")
        return np.ascontiguousarray(img[..., ::-1])
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"a frame's view is uint8 (H, W) or (H, W, 3), not {a.dtype} {a.shape}")
    return np.ascontiguousarray(a)


def frame_message(frame_id: int, left: np.ndarray, right: np.ndarray) -> bytes:
    header = json.dumps({"id": frame_id, "left": left.nbytes, "right": right.nbytes, "shape": list(left.shape)},
                        separators=(",", ":")).encode()
    return struct.pack(">I", len(header)) + header + left.tobytes() + right.tobytes()


def read_answer(message: bytes) -> tuple[dict, np.ndarray, np.ndarray | None]:
    """(header, disparity, confidence or None) of a result message (format npy)."""
    (n,) = struct.unpack(">I", message[:4])
    header = json.loads(message[4 : 4 + n])
    at = 4 + n
    disp = np.load(io.BytesIO(message[at : at + header["disparity"]]))
    at += header["disparity"]
    conf = np.load(io.BytesIO(message[at : at + header["confidence"]])) if "confidence" in header else None
    return header, disp, conf


def _refused(error: Any) -> Exception:
    """The StereoError of a refused upgrade (its problem+json), as a POST would raise it."""
    response = error.response
    try:
        doc = json.loads(bytes(response.body or b""))
    except ValueError:
        doc = {}
    return from_problem(response.status_code, doc if isinstance(doc, dict) else {})


def _close_code(error: Exception) -> tuple[int | None, str]:
    rcvd = getattr(error, "rcvd", None)
    if rcvd is not None:
        return rcvd.code, rcvd.reason
    return 1006, str(error)


def stream_frames(url: str, frames: Iterable[tuple[Any, Any]], opening: dict, *, in_flight: int = 2,
                  retries: int = 3, headers: dict[str, str] | None = None, timeout: float = 30.0
                  ) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
    """``(disparity, confidence)`` for each frame, in order (a frame the server dropped, which a
    window of ``in_flight`` never causes, gives ``(None, None)``); StereoError for a frame the
    server refused."""
    from websockets.exceptions import ConnectionClosed, InvalidStatus
    from websockets.sync.client import connect

    in_flight = max(1, int(in_flight))
    doc = {k: v for k, v in {**opening, "format": "npy", "confidence": True, "max_pending": max(1, in_flight - 1)}.items()
           if v is not None}
    source = iter(frames)
    unanswered: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
    next_id, exhausted, failures = 0, False, 0
    while True:
        try:
            # No permessage-deflate: pixels and disparities hardly compress, and zlib on 2 MB per
            # frame cost about 100 ms each way at 640x480.
            with connect(ws_url(url), additional_headers=headers or {}, max_size=None, open_timeout=timeout,
                         close_timeout=5, compression=None) as ws:
                ws.send(json.dumps(doc))
                ready = json.loads(ws.recv(timeout=timeout))
                if ready.get("type") != "ready":
                    raise from_problem(0, ready.get("problem", {"detail": str(ready)}))
                for frame_id, left, right in unanswered:  # after a reconnect: what was not answered, again
                    ws.send(frame_message(frame_id, left, right))
                while True:
                    while not exhausted and len(unanswered) < in_flight:
                        try:
                            left_img, right_img = next(source)
                        except StopIteration:
                            exhausted = True
                            break
                        left, right = _array(left_img), _array(right_img)
                        unanswered.append((next_id, left, right))
                        ws.send(frame_message(next_id, left, right))
                        next_id += 1
                    if not unanswered:
                        return
                    message = ws.recv(timeout=timeout)
                    if isinstance(message, str):
                        note = json.loads(message)
                        if note.get("type") == "dropped" and unanswered and note.get("id") == unanswered[0][0]:
                            unanswered.popleft()
                            yield None, None  # type: ignore[misc]  # documented: a dropped frame
                        elif note.get("type") == "error":
                            raise from_problem(0, note.get("problem", {}))
                        continue
                    header, disp, conf = read_answer(message)
                    while unanswered and unanswered[0][0] != header["id"]:
                        unanswered.popleft()  # answered out of order never happens; dropped ones do
                        yield None, None  # type: ignore[misc]
                    if unanswered:
                        unanswered.popleft()
                    failures = 0
                    yield disp, conf
        except ConnectionClosed as e:
            code, reason = _close_code(e)
            if code not in RECONNECT or failures >= retries:
                raise StreamClosed(code, reason) from None
        except InvalidStatus as e:  # the upgrade refused: 503 (draining, not ready, busy) is retried
            status = e.response.status_code
            if status != 503 or failures >= retries:
                raise _refused(e) from None
        except OSError as e:  # refused or reset while connecting: the service is restarting
            if failures >= retries:
                raise StreamClosed(None, str(e)) from None
        failures += 1
        time.sleep(min(0.2 * 2 ** failures, 5.0))
