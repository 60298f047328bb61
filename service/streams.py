"""One stream session over a WebSocket (``/v1/stream``): its opening, its frames, its answers and
its end. The one place that settles a stream frame's fate (answered, dropped, refused), as
inference.py does for a request; the frames go through the same admission, batcher and deadline
as the POST routes.

Protocol (docs/api.md has it with an example):

- **Opening.** The first message is text, a JSON object of ``StreamOpen``'s fields. The answer is
  ``{"type": "ready", ...}`` with the model, version, quality and settings in force, or an error
  and close 1008.
- **Frames.** Binary messages: a 4-byte big-endian length, a JSON header ``{"id", "left": n,
  "right": n}`` (plus ``"shape": [h, w]`` or ``[h, w, 3]`` for raw uint8 arrays), then the left
  and right bytes (PNG, JPEG or any image the POST routes take; or the raw arrays).
- **Answers.** Binary: a 4-byte length, a JSON header (``type: "result"``, the frame's ``id``,
  ``model``, ``version``, ``quality``, ``timings`` in ms, ``format``, byte counts, ``dropped``:
  ids dropped since the last answer, ``prior``), then the disparity and (where asked) the
  confidence. A frame that cannot be served gets ``{"type": "error", "id", "problem"}``; the
  session goes on.
- **Latest frame wins.** At most ``max_pending`` frames wait beside the one running; a newer
  frame drops the oldest waiting one (``{"type": "dropped", "id"}`` at once, and in the next
  answer's ``dropped``).
- **End.** 1000 on the client's close or after ``DBSTEREO_STREAM_IDLE_S`` without a frame (while
  none waits or runs), 1008 for a bad opening, 1009 for a message over the size cap (uvicorn),
  1011 for an internal error,
  1012 on drain (every frame received has been answered: reconnect elsewhere). A service that
  is draining, not ready or at ``DBSTEREO_MAX_STREAMS`` refuses the upgrade itself with 503
  (routes/stream.py).
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.websockets import WebSocket, WebSocketDisconnect

from dbstereo.runtime.temporal import TemporalPrior
from dbstereo.runtime.wide_range import WideRange

from .codecs import encode_disparity_png, encode_npy
from .engine import Engine
from .inference import InferenceResult, budget_ms, resolve_model, resolve_quality, run_planned
from .outputs import mask_low_confidence
from .pipeline import Prepared, check_calibration_size, plan_arrays, plan_pair, prepare, prepare_decoded
from .problems import PROBLEMS, Problem, problem_type
from .settings import Settings

log = logging.getLogger("dbstereo.service")

# Close codes (RFC 6455 7.4.1; 1012 from the IANA registry).
NORMAL, POLICY, INTERNAL, RESTART = 1000, 1008, 1011, 1012
MAX_HEADER_BYTES = 64 * 1024
# Frames under way at once in a session (decoding, queued or running, being encoded): two keep
# the model busy while the next frame is decoded; more would only queue in the batcher.
PIPELINE = 2
# The wide-range pass runs at least every this many frames even while nothing was near: its
# confidence (two scales that disagree) is what tells the temporal prior that the network is lost.
WIDE_REFRESH = 8


class StreamOpen(BaseModel):
    """A session's settings, the opening message's fields."""

    model_config = ConfigDict(extra="forbid")

    model: str | None = None
    format: Literal["npy", "png16"] = "npy"
    min_confidence: float | None = Field(None, ge=0, le=1, allow_inf_nan=False)
    confidence: bool = False  # also send the confidence map
    rig: str | None = None
    calibration: dict | str | None = None
    quality: Literal["fast", "balanced", "best"] | None = None
    prior: bool = True  # the temporal prior (dbstereo/runtime/temporal.py)
    max_pending: int = Field(1, ge=1, le=8)  # frames waiting beside the one running; the oldest gives way


@dataclass
class Frame:
    id: Any
    header: dict
    payload: bytes
    received: float = field(default_factory=time.monotonic)


def problem_doc(p: Problem) -> dict:
    status, title = PROBLEMS[p.slug]
    return {"type": problem_type(p.slug), "title": title, "status": status, "detail": p.detail}


def pack(header: dict, *parts: bytes) -> bytes:
    """A binary message: 4-byte big-endian header length, the JSON header, the parts."""
    head = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack(">I", len(head)) + head + b"".join(parts)


def unpack(message: bytes) -> tuple[dict, bytes]:
    """(header, the rest) of a binary message; Problem where it is not one."""
    if len(message) < 4:
        raise Problem("invalid-frame", "a frame is a 4-byte header length, a JSON header, then the images")
    (n,) = struct.unpack(">I", message[:4])
    if n > MAX_HEADER_BYTES or 4 + n > len(message):
        raise Problem("invalid-frame", f"the header length {n} is past the message ({len(message)} bytes) or over "
                                     f"{MAX_HEADER_BYTES}")
    try:
        header = json.loads(message[4 : 4 + n])
    except ValueError:
        raise Problem("invalid-frame", "the frame header is not JSON") from None
    if not isinstance(header, dict):
        raise Problem("invalid-frame", "the frame header must be a JSON object")
    return header, message[4 + n :]


class StreamSession:
    """One client's stream: opened, fed frames, answered in order, ended with a code."""

    def __init__(self, ws: WebSocket, engine: Engine, settings: Settings) -> None:
        self.ws, self.engine, self.settings = ws, engine, settings
        self.pending: deque[Frame] = deque()
        self.dropped: list[Any] = []
        self.wakeup = asyncio.Event()
        self.closed = False
        self.drain = asyncio.Event()
        self.prior: TemporalPrior | None = None
        self.near = True  # the last answer had something near (the wide-range pass may matter)
        self.since_wide = 0  # frames queued since the last one that ran the wide-range pass
        self.send_lock = asyncio.Lock()
        self.busy = 0  # frames under way (out of ``pending``, not yet answered)

    # -- the session ------------------------------------------------------------------------
    async def run(self) -> None:
        ws = self.ws
        try:
            opening = await asyncio.wait_for(ws.receive_text(), self.settings.stream_idle_s)
        except TimeoutError:
            await ws.close(NORMAL, "idle: no opening message")
            return
        except (WebSocketDisconnect, KeyError, RuntimeError):
            return
        try:
            self.open(opening)
        except Problem as p:
            await self.send_text({"type": "error", "id": None, "problem": problem_doc(p)})
            await ws.close(POLICY, p.slug)
            return
        await self.send_text(self.ready_doc())
        worker = asyncio.create_task(self.work(), name="stream-worker")
        code: int | None = NORMAL
        reason = "closed"
        try:
            code, reason = await self.receive()
        finally:
            self.closed = True
            self.wakeup.set()
            if code == RESTART:
                await worker  # every frame received is answered before the close
            else:
                worker.cancel()
                await asyncio.gather(worker, return_exceptions=True)
        if code is not None:
            try:
                await ws.close(code, reason)
            except RuntimeError:
                pass

    def open(self, text: str) -> None:
        try:
            doc = json.loads(text)
        except ValueError:
            raise Problem("invalid-frame", "the opening message must be a JSON object") from None
        if not isinstance(doc, dict):
            raise Problem("invalid-frame", "the opening message must be a JSON object")
        try:
            self.opts = StreamOpen.model_validate(doc)
        except ValidationError as e:
            parts = [f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in e.errors()]
            raise Problem("invalid-parameter", "; ".join(parts)) from None
        self.model = resolve_model(self.engine, self.settings, self.opts.model, self.opts.min_confidence is not None
                                   or self.opts.confidence)
        self.quality = resolve_quality(self.model, self.settings, self.opts.quality)
        cal = self.opts.calibration
        found = self.engine.rigs.resolve(self.opts.rig, json.dumps(cal) if isinstance(cal, dict) else cal)
        self.calibration = found[0] if found is not None else None
        self.prior = TemporalPrior() if self.opts.prior else None
        wide = self.model.runtime.wide_range
        self.gate = (WideRange.for_max_disparity(self.model.manifest.max_disparity, gated=True)
                     if wide is not None and self.model.runtime.profile(self.quality).wide_range != "off" else None)

    def ready_doc(self) -> dict:
        m = self.model.manifest
        return {"type": "ready", "model": m.name, "version": m.version, "quality": self.quality,
                "format": self.opts.format, "confidence": self.opts.confidence, "prior": self.opts.prior,
                "max_pending": self.opts.max_pending, "rectified": self.calibration is not None}

    async def receive(self) -> tuple[int | None, str]:
        """Read frames until the client closes, the session idles (no frame for
        ``DBSTEREO_STREAM_IDLE_S`` while none is waiting or under way: a client waiting for its
        answers is not idle), or the service drains: the close code and reason (None: the client
        is gone). One read is pending at a time, never cancelled while the session lives."""
        drained = asyncio.ensure_future(self.drain.wait())
        got: asyncio.Future | None = None
        try:
            while True:
                if self.engine.draining:
                    return RESTART, "service restart: reconnect"
                if got is None:
                    got = asyncio.ensure_future(self.ws.receive())
                done, _ = await asyncio.wait({got, drained}, timeout=self.settings.stream_idle_s,
                                             return_when=asyncio.FIRST_COMPLETED)
                if drained in done and got not in done:
                    return RESTART, "service restart: reconnect"
                if got not in done:
                    if self.pending or self.busy:
                        continue
                    return NORMAL, f"idle: no frame for {self.settings.stream_idle_s:g} s"
                message, got = got.result(), None
                if message["type"] == "websocket.disconnect":
                    return None, "gone"
                if message.get("bytes") is None:
                    await self.send_error(None, Problem("invalid-frame", "frames are binary messages (header, images)"))
                    continue
                self.accept(message["bytes"])
        finally:
            drained.cancel()
            if got is not None:
                got.cancel()

    def accept(self, message: bytes) -> None:
        """Queue a frame (latest wins: past ``max_pending`` the oldest waiting one is dropped)."""
        try:
            header, payload = unpack(message)
        except Problem as p:
            self.engine.metrics.stream_frames.labels("error").inc()
            asyncio.ensure_future(self.send_error(None, p))
            return
        frame = Frame(header.get("id"), header, payload)
        self.pending.append(frame)
        self.engine.metrics.stream_frames.labels("received").inc()
        while len(self.pending) > self.opts.max_pending + max(0, PIPELINE - self.busy):
            old = self.pending.popleft()
            self.dropped.append(old.id)
            self.engine.metrics.stream_frames.labels("dropped").inc()
            asyncio.ensure_future(self.send_text({"type": "dropped", "id": old.id}))
        self.wakeup.set()

    async def work(self) -> None:
        """Answer the queued frames in order. Up to ``PIPELINE`` of them are under way at once:
        frame t+1 is decoded and queued for inference while frame t runs, and t's prior and
        encoding overlap t+1's inference; the prior still sees the frames in order."""
        inflight: deque[tuple[Frame, asyncio.Task]] = deque()
        try:
            while True:
                while self.pending and len(inflight) < PIPELINE:
                    frame = self.pending.popleft()
                    inflight.append((frame, asyncio.create_task(self.infer(frame))))
                self.busy = len(inflight)
                if not inflight:
                    if self.closed:
                        return
                    self.wakeup.clear()
                    await self.wakeup.wait()
                    continue
                frame, task = inflight.popleft()
                try:
                    result, wide = await task
                    loop = asyncio.get_running_loop()
                    body = await loop.run_in_executor(self.engine.codec_pool, self.finish, frame, result, wide)
                    await self.send_bytes(body)
                    self.engine.metrics.stream_frames.labels("answered").inc()
                except Problem as p:
                    self.engine.metrics.stream_frames.labels("error").inc()
                    await self.send_error(frame.id, p)
                except (WebSocketDisconnect, RuntimeError):
                    return
        finally:
            for _, task in inflight:
                task.cancel()  # abandons its job (inference.await_job)
            await asyncio.gather(*(t for _, t in inflight), return_exceptions=True)

    # -- one frame ---------------------------------------------------------------------------
    async def infer(self, frame: Frame) -> tuple[InferenceResult, bool]:
        """Decode, rectify where the session has a rig, queue and run one frame: its result and
        whether the wide-range pass ran (left out while the last answer had nothing near)."""
        started = time.perf_counter()
        s, m = self.settings, self.model.manifest
        deadline = frame.received + budget_ms(s.request_timeout_ms, None) / 1000.0
        left_b, right_b, shape = split_payload(frame.header, frame.payload, s.max_pixels, s.max_side_limit)
        cal = self.calibration
        rectifier = (lambda: self.engine.rigs.cache.get(cal)) if cal is not None else None
        if shape is None:
            plan = plan_pair(left_b, right_b, max_pixels=s.max_pixels, max_side_limit=s.max_side_limit,
                             divisor=m.divisor, max_side=None, scale=None, max_work_pixels=s.max_work_pixels)
            if cal is not None:
                check_calibration_size(plan.size, cal.image_size)

            def make_inputs() -> Prepared:
                return prepare(left_b, right_b, plan, max_pixels=s.max_pixels, max_side_limit=s.max_side_limit,
                               max_jpeg_scans=s.max_jpeg_scans, divisor=m.divisor, value_range=m.value_range,
                               keep_left=True, rectifier=rectifier)
        else:
            left = np.frombuffer(left_b, np.uint8).reshape(shape)
            right = np.frombuffer(right_b, np.uint8).reshape(shape)
            plan = plan_arrays(left, right, divisor=m.divisor, max_side=None, scale=None,
                               max_work_pixels=s.max_work_pixels)
            if cal is not None:
                check_calibration_size(plan.size, cal.image_size)

            def make_inputs() -> Prepared:
                return prepare_decoded(left, right, plan, divisor=m.divisor, value_range=m.value_range,
                                       keep_left=True, rectifier=rectifier)

        wide = self.near or self.gate is None or self.since_wide >= WIDE_REFRESH - 1
        self.since_wide = 0 if wide else self.since_wide + 1
        result = await run_planned(None, self.engine, self.model, plan, deadline, started, make_inputs, self.quality,
                                   wide_range=wide)
        return result, wide

    def finish(self, frame: Frame, result: InferenceResult, wide: bool) -> bytes:
        """On the codec pool: the prior, the mask, the encoding; the answer's bytes."""
        t0 = time.perf_counter()
        disp = result.disparity
        prior_doc = None
        if self.prior is not None and result.left_image is not None:
            # Without the wide-range pass the network's confidence misses the scales' disagreement;
            # the prior keeps its last judgement of whether the network is lost.
            disp, step = self.prior.update(result.left_image, disp, result.confidence if wide else None)
            prior_doc = {"reset": step.reset, "static_share": round(step.static_share, 4),
                         "shift": [round(v, 3) for v in step.shift]}
        prior_s = time.perf_counter() - t0
        if self.gate is not None:
            h_ratio = disp.shape[1] / max(1, result.work[1])
            assert self.gate.gate_px is not None
            self.near = bool((np.nan_to_num(disp) >= self.gate.gate_px * h_ratio).mean() >= self.gate.gate_share)
        masked = mask_low_confidence(disp, result.confidence, self.opts.min_confidence)
        t1 = time.perf_counter()
        parts = [encode_npy(masked) if self.opts.format == "npy" else encode_disparity_png(masked)]
        if self.opts.confidence and result.confidence is not None:
            parts.append(encode_npy(result.confidence))
        encode_s = time.perf_counter() - t1
        timings = {**result.timings, "prior": prior_s, "encode": encode_s,
                   "total": time.perf_counter() - result.started}
        header = {"type": "result", "id": frame.id, "model": result.model.name,
                  "version": result.model.manifest.version, "quality": result.quality,
                  "timings": {k: round(v * 1000, 2) for k, v in timings.items()}, "format": self.opts.format,
                  "shape": list(masked.shape), "disparity": len(parts[0]),
                  **({"confidence": len(parts[1])} if len(parts) > 1 else {}),
                  "dropped": self.dropped, "prior": prior_doc, "wide_range": wide}
        self.dropped = []
        return pack(header, *parts)

    # -- sending -----------------------------------------------------------------------------
    async def send_text(self, doc: dict) -> None:
        async with self.send_lock:
            try:
                await self.ws.send_text(json.dumps(doc))
            except (WebSocketDisconnect, RuntimeError):
                pass

    async def send_bytes(self, data: bytes) -> None:
        async with self.send_lock:
            await self.ws.send_bytes(data)

    async def send_error(self, frame_id: Any, p: Problem) -> None:
        await self.send_text({"type": "error", "id": frame_id, "problem": problem_doc(p)})


def split_payload(header: dict, payload: bytes, max_pixels: int, max_side: int
                  ) -> tuple[bytes, bytes, tuple[int, ...] | None]:
    """(left bytes, right bytes, raw shape or None) as the header declares them; Problem where
    the header and the bytes disagree or a raw shape is over the limits (before any decoding)."""
    n_left, n_right = header.get("left"), header.get("right")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in (n_left, n_right)):
        raise Problem("invalid-frame", "the frame header needs 'left' and 'right': the byte count of each image")
    assert isinstance(n_left, int) and isinstance(n_right, int)
    if n_left + n_right != len(payload):
        raise Problem("invalid-frame", f"the header declares {n_left} + {n_right} bytes; the frame has {len(payload)}")
    shape = header.get("shape")
    if shape is not None:
        if (not isinstance(shape, list) or len(shape) not in (2, 3) or not all(
                isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in shape)
                or (len(shape) == 3 and shape[2] != 3)):
            raise Problem("invalid-parameter", "'shape' is [h, w] or [h, w, 3] of uint8 pixels")
        h, w = shape[0], shape[1]
        if h * w > max_pixels or max(h, w) > max_side:
            raise Problem("image-too-large", f"{w}x{h} is over {max_pixels} pixels or {max_side} per side")
        count = int(np.prod(shape))
        if n_left != count or n_right != count:
            raise Problem("invalid-frame", f"shape {shape} is {count} bytes per view; the header declares "
                                         f"{n_left} and {n_right}")
        return payload[:n_left], payload[n_left:], tuple(shape)
    return payload[:n_left], payload[n_left:], None
