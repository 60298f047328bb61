"""The FastAPI application: factory, lifespan, routes. Policies live in their own modules:
limits in ``guard``/``codecs``, batching in ``batcher``, request work in ``pipeline``."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Annotated, Literal

import numpy as np
from fastapi import FastAPI, File, Form, Header, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from dbstereo import __version__

from . import docs
from .batcher import DeadlineExceeded, Job, MicroBatcher, QueueFull, ShuttingDown
from .codecs import depth_from_disparity, encode_depth_png, encode_disparity_png, encode_npy
from .engine import Engine
from .guard import RequestGuard, UploadBudget
from .metrics import Metrics
from .negotiation import choose_format
from .pipeline import plan_pair, prepare, restore
from .problems import PROBLEM_MEDIA_TYPE, PROBLEMS, Problem, problem_handler, problem_response, problem_type
from .settings import Settings

log = logging.getLogger("dbstereo.service")

MEDIA = {"png16": "image/png", "npy": "application/x-npy"}
_BINARY = {"schema": {"type": "string", "format": "binary"}}
_PROBLEM = {"content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
INFER_RESPONSES = {
    200: {"content": {"image/png": _BINARY, "application/x-npy": _BINARY},
          "description": "PNG: uint16, value = disparity x 256 (KITTI), 0 = invalid. NPY: float32 H x W pixels.",
          "headers": {"Server-Timing": {"schema": {"type": "string"}},
                      "X-Request-ID": {"schema": {"type": "string"}},
                      "X-Model-Name": {"schema": {"type": "string"}},
                      "X-Model-Version": {"schema": {"type": "string"}}}},
    **{status: {**_PROBLEM, "description": title} for status, title in
       ((400, "invalid-image"), (404, "unknown-model"), (406, "not-acceptable"),
        (413, "payload-too-large / image-too-large"), (415, "unsupported-media-type"),
        (422, "missing-field / invalid-parameter / shape-mismatch"), (503, "not-ready / queue-full"),
        (504, "deadline-exceeded"))},
}

ModelField = Annotated[str | None, Form(description="Model name; the default model if omitted")]
FormatField = Annotated[Literal["png16", "npy"] | None, Form(description="Response format; overrides Accept")]
MaxSideField = Annotated[int | None, Form(ge=32, description="Downsample so the longer side is at most this; "
                                                            "the result comes back at the input resolution")]
ScaleField = Annotated[float | None, Form(gt=0, le=1, allow_inf_nan=False,
                                          description="Downsample by this factor (0 < scale <= 1)")]
TimeoutHeader = Annotated[str | None, Header(alias="X-Request-Timeout-Ms",
                                             description="Shortens the request deadline (milliseconds)")]


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    metrics = Metrics()
    engine = Engine(settings, metrics)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await engine.start()
        for name, why in engine.failures.items():
            log.error("model %s unavailable: %s", name, why)
        try:
            yield
        finally:
            await engine.stop()

    app = FastAPI(
        title="dbstereo-service", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
        description="Dense disparity and metric depth from rectified stereo pairs (DBStereo on onnxruntime). "
                    "Errors are RFC 9457 application/problem+json with a stable `type`.",
    )
    app.state.engine, app.state.settings, app.state.metrics = engine, settings, metrics
    app.add_middleware(RequestGuard, metrics=metrics, max_body_bytes=settings.max_body_bytes,
                       body_timeout_s=settings.body_timeout_s, upload_budget=UploadBudget(settings.max_upload_bytes),
                       retry_after_s=settings.retry_after_s)
    _install_error_handlers(app)
    app.include_router(docs.router)

    # -- inference ---------------------------------------------------------------------------
    async def run_inference(request: Request, left: UploadFile, right: UploadFile, model_name: str | None,
                            max_side: int | None, scale: float | None, timeout_ms: str | None):
        """One deadline from the request's arrival to its answer covers every stage: decode,
        queue, inference and the restore; the pair's cost is admitted from its headers first."""
        t_start = time.perf_counter()
        if not engine.serving:
            raise Problem("not-ready", engine.not_ready_reason(), headers={"Retry-After": "1"})
        name = model_name or settings.default_model
        model = engine.models.get(name)
        if model is None or not model.warmed:
            raise Problem("unknown-model", f"no model {name!r}; available: {sorted(engine.models)}")
        request.state.model = name
        await _refuse_repeated_fields(request)
        deadline = request.state.arrived + _budget_ms(settings.request_timeout_ms, timeout_ms) / 1000.0
        left_bytes, right_bytes = await left.read(), await right.read()
        loop = asyncio.get_running_loop()
        m = model.manifest
        plan = plan_pair(left_bytes, right_bytes, max_pixels=settings.max_pixels, max_side_limit=settings.max_side_limit,
                         divisor=m.divisor, max_side=max_side, scale=scale, max_work_pixels=settings.max_work_pixels)
        reservation = engine.admission[name].reserve(plan.pixels)
        try:
            prep = await _until(deadline, "decoding", loop.run_in_executor(engine.codec_pool, lambda: prepare(
                left_bytes, right_bytes, plan, max_pixels=settings.max_pixels, max_side_limit=settings.max_side_limit,
                max_jpeg_scans=settings.max_jpeg_scans, value_range=m.value_range)))
            job = Job(prep.left, prep.right, deadline, loop.create_future())
            batcher = engine.batchers[name]
            try:
                batcher.submit(job)
            except QueueFull as e:
                raise Problem("queue-full", str(e), headers={"Retry-After": str(settings.retry_after_s)}) from None
            disp_padded = await _await_job(request, batcher, job)
            disp = await _until(deadline, "restoring", loop.run_in_executor(engine.codec_pool, restore, disp_padded,
                                                                            prep))
        finally:
            reservation.release()
        timings = {"decode": prep.decode_s, "queue": (job.started or job.enqueued) - job.enqueued,
                   "infer": job.infer_seconds}
        return model, disp, timings, t_start, loop, deadline

    async def serve_pair(request: Request, left: UploadFile, right: UploadFile, model_name: str | None,
                         format_field: str | None, max_side: int | None, scale: float | None, timeout_ms: str | None,
                         encode: Callable[[np.ndarray, str], bytes], headers_for: Callable[[str], dict]) -> Response:
        """Negotiate, infer, encode on the codec pool, and attach the timing/identity headers."""
        fmt = choose_format(format_field, request.headers.get("accept"))
        lm, disp, timings, t_start, loop, deadline = await run_inference(request, left, right, model_name, max_side,
                                                                         scale, timeout_ms)
        t0 = time.perf_counter()
        body = await _until(deadline, "encoding", loop.run_in_executor(engine.codec_pool, encode, disp, fmt))
        timings["encode"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        headers = {"Server-Timing": ", ".join(f"{k};dur={v * 1000:.1f}" for k, v in timings.items()),
                   "X-Model-Name": lm.name, "X-Model-Version": lm.manifest.version, **headers_for(fmt)}
        return Response(body, media_type=MEDIA[fmt], headers=headers)

    @app.post("/v1/disparity", response_class=Response, responses=INFER_RESPONSES, tags=["inference"],
              summary="Dense disparity of a rectified pair (left view, pixels)")
    async def disparity(request: Request, left: Annotated[UploadFile, File(description="Left image")],
                        right: Annotated[UploadFile, File(description="Right image, same size")],
                        model: ModelField = None, format: FormatField = None, max_side: MaxSideField = None,
                        scale: ScaleField = None, timeout_ms: TimeoutHeader = None) -> Response:
        def encode(disp: np.ndarray, fmt: str) -> bytes:
            return encode_disparity_png(disp) if fmt == "png16" else encode_npy(disp)

        def headers_for(fmt: str) -> dict:
            return {"X-Disparity-Scale": "256"} if fmt == "png16" else {"X-Disparity-Unit": "pixel"}

        return await serve_pair(request, left, right, model, format, max_side, scale, timeout_ms, encode, headers_for)

    @app.post("/v1/depth", response_class=Response, responses=INFER_RESPONSES, tags=["inference"],
              summary="Metric depth of a rectified pair: Z = fx * baseline / (d + doffs)")
    async def depth(request: Request, left: Annotated[UploadFile, File(description="Left image")],
                    right: Annotated[UploadFile, File(description="Right image, same size")],
                    fx: Annotated[float, Form(gt=0, allow_inf_nan=False,
                                              description="Focal length in pixels (at the input size)")],
                    baseline: Annotated[float, Form(gt=0, allow_inf_nan=False, description="Baseline in metres")],
                    doffs: Annotated[float, Form(allow_inf_nan=False,
                                                 description="x-difference of principal points (px)")] = 0.0,
                    model: ModelField = None, format: FormatField = None, max_side: MaxSideField = None,
                    scale: ScaleField = None, timeout_ms: TimeoutHeader = None) -> Response:
        if not math.isfinite(fx * baseline):
            raise Problem("invalid-parameter", f"fx * baseline = {fx!r} * {baseline!r} is not a finite number")

        def encode(disp: np.ndarray, fmt: str) -> bytes:
            z = depth_from_disparity(disp, fx, baseline, doffs, settings.min_depth_disparity)
            return encode_depth_png(z) if fmt == "png16" else encode_npy(z)

        def headers_for(fmt: str) -> dict:
            unit = {"X-Depth-Unit": "millimetre", "X-Depth-Scale": "0.001"} if fmt == "png16" else {"X-Depth-Unit": "metre"}
            return {**unit, "X-Min-Disparity": str(settings.min_depth_disparity)}

        return await serve_pair(request, left, right, model, format, max_side, scale, timeout_ms, encode, headers_for)

    # -- models, health, metrics -------------------------------------------------------------
    @app.get("/v1/models", tags=["models"], summary="Loaded models, their providers and model cards")
    async def list_models() -> dict:
        return {"default": settings.default_model,
                "models": [m.describe() for m in engine.models.values()],
                "unavailable": engine.failures}

    @app.get("/healthz", tags=["health"], summary="Liveness: the process and its event loop answer")
    async def healthz() -> dict:
        return {"status": "alive"}

    @app.get("/readyz", tags=["health"], summary="Readiness: default model loaded and warm, not draining",
             responses={503: _PROBLEM})
    async def readyz():
        if engine.ready:
            return {"status": "ready", "models": sorted(n for n, m in engine.models.items() if m.warmed)}
        return problem_response("not-ready", engine.not_ready_reason(), instance="/readyz")

    @app.get("/v2/health/live", tags=["open-inference-protocol"])
    async def oip_live() -> dict:
        return {"live": True}

    @app.get("/v2/health/ready", tags=["open-inference-protocol"], responses={503: _PROBLEM})
    async def oip_ready():
        if engine.ready:
            return {"ready": True}
        return problem_response("not-ready", engine.not_ready_reason(), instance="/v2/health/ready")

    def _model_or_404(name: str):
        m = engine.models.get(name)
        if m is None:
            raise Problem("unknown-model", f"no model {name!r}; available: {sorted(engine.models)}")
        return m

    @app.get("/v2/models/{name}", tags=["open-inference-protocol"], responses={404: _PROBLEM})
    async def oip_model(name: str) -> dict:
        m = _model_or_404(name)
        man = m.manifest
        return {
            "name": man.name, "versions": [man.version], "platform": "onnxruntime_onnx",
            "inputs": [{"name": i["name"], "datatype": "FP32", "shape": [-1, 3, -1, -1]} for i in man.inputs],
            "outputs": [{"name": man.output["name"], "datatype": "FP32", "shape": [-1, -1, -1]}],
            "parameters": {"providers": m.providers_active, "providers_requested": m.providers_requested,
                           "provider_fallback": m.fallback, "divisor": man.divisor,
                           "max_disparity": man.max_disparity, "variant": man.variant},
        }

    @app.get("/v2/models/{name}/ready", tags=["open-inference-protocol"], responses={404: _PROBLEM, 503: _PROBLEM})
    async def oip_model_ready(name: str):
        m = _model_or_404(name)
        if m.warmed and not engine.draining:
            return {"name": name, "ready": True}
        return problem_response("not-ready", engine.not_ready_reason(), instance=f"/v2/models/{name}/ready")

    # Load balancers and Docker health checks probe with HEAD; kept out of the schema (one
    # operation per route there).
    for path, probe in (("/healthz", healthz), ("/readyz", readyz), ("/v2/health/live", oip_live),
                        ("/v2/health/ready", oip_ready)):
        app.add_api_route(path, probe, methods=["HEAD"], include_in_schema=False)

    @app.get("/metrics", tags=["health"], summary="Prometheus metrics", response_class=Response,
             responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}})
    async def prometheus() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/problems/{slug}", tags=["errors"], summary="What a problem type means", responses={404: _PROBLEM})
    async def problem_doc(slug: str) -> dict:
        if slug not in PROBLEMS:
            raise Problem("not-found", f"no problem type {slug!r}")
        status, title = PROBLEMS[slug]
        return {"type": problem_type(slug), "status": status, "title": title}

    _add_problem_schema(app)
    return app


def _budget_ms(default_ms: float, header: str | None) -> float:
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


async def _until(deadline: float, stage: str, work: Awaitable):
    """``work``'s result, or 504 at the deadline. Work on a pool thread cannot be interrupted; its
    result is dropped, and its cost is bounded where it starts (pixel cap, JPEG scan cap)."""
    try:
        return await asyncio.wait_for(work, max(0.0, deadline - time.monotonic()))
    except TimeoutError:
        raise Problem("deadline-exceeded", f"the request's deadline passed while {stage}") from None


async def _refuse_repeated_fields(request: Request) -> None:
    """A field sent twice is ambiguous (which 'left'?): 422 instead of silently taking one."""
    form = await request.form()
    repeated = sorted({k for k in form if len(form.getlist(k)) > 1})
    if repeated:
        raise Problem("invalid-parameter", f"field(s) sent more than once: {', '.join(repeated)}")


async def _await_job(request: Request, batcher: MicroBatcher, job: Job):
    """The job's result, or 504 at its deadline; a client that hangs up abandons its job. The
    batcher settles the future; this side only abandons it."""
    async def client_gone() -> None:
        while (await request.receive())["type"] != "http.disconnect":
            pass

    watcher = asyncio.ensure_future(client_gone())
    try:
        done, _ = await asyncio.wait({job.future, watcher}, timeout=max(0.0, job.deadline - time.monotonic()),
                                     return_when=asyncio.FIRST_COMPLETED)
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


def _install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(Problem, problem_handler)

    @app.exception_handler(RequestValidationError)
    async def validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        missing = [".".join(str(p) for p in e["loc"][1:]) for e in errors if e["type"] == "missing"]
        if missing:
            return await problem_handler(request, Problem("missing-field", f"missing: {', '.join(missing)}"))
        parts = [f"{'.'.join(str(p) for p in e['loc'][1:])}: {e['msg']}" for e in errors]
        return await problem_handler(request, Problem("invalid-parameter", "; ".join(parts)))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        slug = {404: "not-found", 405: "method-not-allowed", 413: "payload-too-large"}.get(exc.status_code,
                                                                                           "invalid-parameter")
        return await problem_handler(request, Problem(slug, str(exc.detail)))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s", request.url.path)
        return await problem_handler(request, Problem("internal-error", f"{type(exc).__name__}"))


def _add_problem_schema(app: FastAPI) -> None:
    original = app.openapi

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = original()
        schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = {
            "type": "object", "description": "RFC 9457 problem details",
            "required": ["type", "title", "status"],
            "properties": {"type": {"type": "string", "enum": [problem_type(s) for s in PROBLEMS]},
                           "title": {"type": "string"}, "status": {"type": "integer"},
                           "detail": {"type": "string"}, "instance": {"type": "string"}},
        }
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
