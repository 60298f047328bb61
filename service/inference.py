"""One pair's way through the service, from the request's arrival to its answer: refuse what
the headers rule out, admit by cost, decode, queue, wait, restore, each stage under the one
deadline. The batcher settles the job; this module only waits for it, or abandons it."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import numpy as np
from fastapi import Request, UploadFile

from dbstereo.calibration import Rectification, StereoCalibration
from dbstereo.runtime.profiles import DEFAULT_QUALITY

from .batcher import DeadlineExceeded, Job, MicroBatcher, QueueFull, ShuttingDown
from .engine import Engine
from .model_store import LoadedModel, Variant
from .pipeline import (
    Plan,
    Prepared,
    check_calibration_size,
    plan_arrays,
    plan_pair,
    prepare,
    prepare_decoded,
    restore,
)
from .problems import Problem
from .settings import Settings


@dataclass
class PairRequest:
    """What an inference route was asked, before any of it is trusted."""

    left: UploadFile
    right: UploadFile
    model: str | None
    max_side: int | None
    scale: float | None
    timeout_ms: str | None
    needs_confidence: bool = False
    # Called with the request's (h, w) once the headers are read, before any decoding: a route's
    # own limit on what it will build from the result (the point cloud's point count).
    check_size: Callable[[tuple[int, int]], None] | None = None
    keep_left: bool = False  # hand the decoded left view back with the result
    # The request's rig or calibration (rigs.Rigs.resolve): the pair is rectified before inference.
    calibration: StereoCalibration | None = None
    quality: str | None = None  # the profile asked for (runtime/profiles.py); None: the settings' default


@dataclass
class InferenceResult:
    model: LoadedModel
    disparity: np.ndarray  # (H, W) float32 pixels at the request's resolution
    confidence: np.ndarray | None  # (H, W) float32 in [0, 1], None if the model has no confidence output
    timings: dict[str, float]  # seconds: decode, queue, infer
    quality: str  # the profile that ran
    started: float  # perf_counter() when the route began
    deadline: float  # time.monotonic() seconds
    left_image: np.ndarray | None = None  # the decoded left view, where the request asked to keep it
    rectification: Rectification | None = None  # the rig's rectified cameras, where the pair was rectified
    work: tuple[int, int] = (0, 0)  # (h, w) the network saw, before padding


def resolve_model(engine: Engine, settings: Settings, name: str | None, needs_confidence: bool) -> LoadedModel:
    """The model a request names (or the default), refused before any work if it cannot serve it."""
    if not engine.serving:
        raise Problem("not-ready", engine.not_ready_reason(), headers={"Retry-After": "1"})
    name = name or settings.default_model
    model = engine.models.get(name)
    if model is None or not model.warmed:
        raise Problem("unknown-model", f"no model {name!r}; available: {sorted(engine.models)}")
    if needs_confidence and not model.manifest.has_confidence:
        raise Problem("confidence-unavailable", f"model {name!r} has no confidence output (exported before it "
                                                "existed); leave out min_confidence or choose another model")
    return model


def resolve_quality(model: LoadedModel, settings: Settings, asked: str | None) -> str:
    """The profile a request runs: the one it asks for, refused before any work where the model
    does not offer it; else the settings' default where the model offers that, else balanced."""
    offered = model.runtime.profiles
    if asked is not None:
        if asked not in offered:
            raise Problem("quality-unavailable", f"model {model.name!r} offers quality {sorted(offered)}, not {asked!r}")
        return asked
    return settings.default_quality if settings.default_quality in offered else DEFAULT_QUALITY


async def infer_pair(request: Request, pair: PairRequest, engine: Engine, settings: Settings) -> InferenceResult:
    """An encoded pair from a multipart form."""
    started = time.perf_counter()
    model = resolve_model(engine, settings, pair.model, pair.needs_confidence)
    quality = resolve_quality(model, settings, pair.quality)
    request.state.model = model.name
    deadline = request.state.arrived + budget_ms(settings.request_timeout_ms, pair.timeout_ms) / 1000.0
    left_bytes, right_bytes = await pair.left.read(), await pair.right.read()
    m = model.manifest
    plan = plan_pair(left_bytes, right_bytes, max_pixels=settings.max_pixels, max_side_limit=settings.max_side_limit,
                     divisor=m.divisor, max_side=pair.max_side, scale=pair.scale,
                     max_work_pixels=settings.max_work_pixels)
    if pair.check_size is not None:
        pair.check_size(plan.size)
    cal = pair.calibration
    if cal is not None:  # from the headers, before decoding
        check_calibration_size(plan.size, cal.image_size)
    rectifier = (lambda: engine.rigs.cache.get(cal)) if cal is not None else None
    return await run_planned(request, engine, model, plan, deadline, started, lambda: prepare(
        left_bytes, right_bytes, plan, max_pixels=settings.max_pixels, max_side_limit=settings.max_side_limit,
        max_jpeg_scans=settings.max_jpeg_scans, divisor=m.divisor, value_range=m.value_range,
        keep_left=pair.keep_left, rectifier=rectifier), quality)


async def infer_arrays(request: Request, left: np.ndarray, right: np.ndarray, model: LoadedModel,
                       engine: Engine, settings: Settings, timeout_ms: str | None = None,
                       calibration: StereoCalibration | None = None, quality: str = DEFAULT_QUALITY
                       ) -> InferenceResult:
    """A decoded pair ((H, W) or (H, W, 3) uint8), as the Open Inference Protocol sends it, for a
    model and quality the caller resolved (``resolve_model``, ``resolve_quality``) before reading
    the body, and sizes it checked before building the arrays (oip.parse_request)."""
    started = time.perf_counter()
    request.state.model = model.name
    deadline = request.state.arrived + budget_ms(settings.request_timeout_ms, timeout_ms) / 1000.0
    m = model.manifest
    plan = plan_arrays(left, right, divisor=m.divisor, max_side=None, scale=None,
                       max_work_pixels=settings.max_work_pixels)
    cal = calibration
    rectifier = (lambda: engine.rigs.cache.get(cal)) if cal is not None else None
    return await run_planned(request, engine, model, plan, deadline, started, lambda: prepare_decoded(
        left, right, plan, divisor=m.divisor, value_range=m.value_range, rectifier=rectifier), quality)


async def run_planned(request: Request | None, engine: Engine, model: LoadedModel, plan: Plan, deadline: float,
                      started: float, make_inputs: Callable[[], Prepared], quality: str, wide_range: bool = True
                      ) -> InferenceResult:
    """Admit by the plan's cost, make the inputs on the codec pool, queue, wait, restore."""
    loop = asyncio.get_running_loop()
    name = model.name
    reservation = engine.admission[name].reserve(plan.pixels)
    try:
        prep = await until(deadline, "decoding", loop.run_in_executor(engine.codec_pool, make_inputs))
        job = Job(prep.left, prep.right, deadline, loop.create_future(), variant=Variant(quality, wide_range))
        batcher = engine.batchers[name]
        try:
            batcher.submit(job)
        except QueueFull as e:
            retry = str(engine.settings.retry_after_s)
            raise Problem("queue-full", str(e), headers={"Retry-After": retry}) from None
        outputs_padded = await await_job(request, batcher, job)
        disp, conf = await until(deadline, "restoring",
                                 loop.run_in_executor(engine.codec_pool, restore, outputs_padded, prep))
    finally:
        reservation.release()
    timings = {"decode": prep.decode_s, **({"rectify": prep.rectify_s} if prep.rectify_s is not None else {}),
               "queue": (job.started or job.enqueued) - job.enqueued, "infer": job.infer_seconds}
    return InferenceResult(model, disp, conf, timings, quality, started, deadline, prep.left_image,
                           prep.rectification, prep.work)


def budget_ms(default_ms: float, header: str | None) -> float:
    """The request's time budget: the server's, shortened (never lengthened) by the header."""
    if header is None:
        return default_ms
    try:
        asked = float(header)
    except ValueError:
        raise Problem("invalid-parameter", f"X-Request-Timeout-Ms {header!r} is not a number") from None
    if not (math.isfinite(asked) and asked > 0):
        raise Problem("invalid-parameter", "X-Request-Timeout-Ms must be a positive, finite number")
    return min(default_ms, asked)


async def until(deadline: float, stage: str, work: Awaitable):
    """``work``'s result, or 504 at the deadline. Work on a pool thread cannot be interrupted; its
    result is dropped, and its cost is bounded where it starts (pixel cap, JPEG scan cap)."""
    try:
        return await asyncio.wait_for(work, max(0.0, deadline - time.monotonic()))
    except TimeoutError:
        raise Problem("deadline-exceeded", f"the request's deadline passed while {stage}") from None


async def await_job(request: Request | None, batcher: MicroBatcher, job: Job):
    """The job's result, or 504 at its deadline; a client that hangs up abandons its job. Without
    a request (a stream's frame, streams.py) the session abandons it by cancelling this wait."""
    async def client_gone() -> None:
        if request is None:
            await asyncio.Event().wait()
            return
        while (await request.receive())["type"] != "http.disconnect":
            pass

    watcher = asyncio.ensure_future(client_gone())
    try:
        done, _ = await asyncio.wait({job.future, watcher}, timeout=max(0.0, job.deadline - time.monotonic()),
                                     return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        batcher.abandon(job)
        raise
    finally:
        watcher.cancel()
    if job.future in done:
        try:
            return job.future.result()
        except DeadlineExceeded as e:
            raise Problem("deadline-exceeded", str(e)) from None
        except ShuttingDown as e:
            raise Problem("not-ready", str(e), headers={"Retry-After": "1"}) from None
    batcher.abandon(job)
    if watcher in done:
        raise Problem("deadline-exceeded", "client disconnected")
    raise Problem("deadline-exceeded", "the request's deadline passed")
