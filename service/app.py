"""The FastAPI application factory: settings, engine and lifespan, the guard middleware, error
handlers, and the routers (routes/). Policies live in their own modules: limits in
``guard``/``codecs``/``admission``, a pair's way through the service in ``inference``,
batching in ``batcher``, per-request image work in ``pipeline``."""

from __future__ import annotations

import logging
import os
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from dbstereo import __version__

from .access import KeyRing
from .engine import Engine
from .guard import RequestGuard, UploadBudget
from .metrics import Metrics
from .problems import PROBLEMS, Problem, problem_handler, problem_type
from .routes import docs, health, inference, meta, models, open_inference, page, rigs, stream
from .settings import Settings

log = logging.getLogger("dbstereo.service")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    # OpenCV's own decode limit, below its 2^30 default: a second line behind the header check
    # (codecs.read_header). OpenCV reads it once, at the process's first decode.
    os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(settings.max_pixels))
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
    keyring = KeyRing(settings.api_keys_file)  # a bad keys file stops the start: never open by mistake
    app.state.keyring = keyring
    app.add_middleware(RequestGuard, metrics=metrics, max_body_bytes=settings.max_body_bytes,
                       body_timeout_s=settings.body_timeout_s, upload_budget=UploadBudget(settings.max_upload_bytes),
                       retry_after_s=settings.retry_after_s, keyring=keyring)
    _install_error_handlers(app)
    for router in (inference.router, stream.router, rigs.router, models.catalog, health.router, models.oip,
                   open_inference.router, meta.router, docs.router, page.router):
        app.include_router(router)
    _add_problem_schema(app)
    return app


def _install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(Problem, problem_handler)  # type: ignore[arg-type]  # Starlette types it for Exception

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

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to extend the schema
