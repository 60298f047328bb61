"""ASGI middleware in front of everything: request IDs, request metrics, and the body cap
(enforced while the body streams in, before any multipart parsing)."""

from __future__ import annotations

import re
import time
import uuid

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .metrics import Metrics
from .problems import problem_response

_RID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
UPLOAD_PATHS = ("/v1/disparity", "/v1/depth")


_FIXED_ROUTES = {*UPLOAD_PATHS, "/v1/models", "/healthz", "/readyz", "/metrics", "/v2/health/live", "/v2/health/ready",
                 "/openapi.json", "/docs"}


def route_label(path: str) -> str:
    """A bounded label for metrics: unknown paths must not create new time series."""
    if path in _FIXED_ROUTES:
        return path
    if path.startswith("/v2/models/"):
        return "/v2/models/{name}/ready" if path.endswith("/ready") else "/v2/models/{name}"
    if path.startswith("/problems/"):
        return "/problems/{type}"
    if path.startswith("/docs/assets/"):
        return "/docs/assets/{name}"
    return "other"


class _TooLarge(Exception):
    pass


class RequestGuard:
    def __init__(self, app: ASGIApp, metrics: Metrics, max_body_bytes: int) -> None:
        self.app, self.metrics, self.max_body = app, metrics, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        rid = headers.get("x-request-id", "")
        rid = rid if _RID.match(rid) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        path = scope["path"]
        route = route_label(path)
        status_box = {"status": 500}
        t0 = time.perf_counter()

        async def send_wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_box["status"] = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        try:
            if scope["method"] == "POST" and path in UPLOAD_PATHS:
                problem = self._precheck(headers)
                if problem is None:
                    try:
                        receive = await self._buffer(receive)
                    except _TooLarge:
                        problem = ("payload-too-large", f"request body exceeds the {self.max_body}-byte limit")
                if problem is not None:
                    self.metrics.rejections.labels(problem[0]).inc()
                    await problem_response(*problem, instance=path)(scope, receive, send_wrapped)
                    return
            await self.app(scope, receive, send_wrapped)
        finally:
            self.metrics.requests.labels(route, str(status_box["status"])).inc()
            if path in UPLOAD_PATHS:
                self.metrics.request_seconds.labels(route, scope["state"].get("model", "")).observe(
                    time.perf_counter() - t0)

    def _precheck(self, headers: dict[str, str]) -> tuple[str, str] | None:
        """(problem slug, detail) for what the headers alone already rule out."""
        ctype = headers.get("content-type", "")
        if not ctype.lower().startswith("multipart/form-data"):
            return "unsupported-media-type", f"send multipart/form-data with 'left' and 'right', not {ctype or 'nothing'}"
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                return "invalid-parameter", "malformed Content-Length"
            if int(length) > self.max_body:
                return "payload-too-large", f"Content-Length {length} exceeds the {self.max_body}-byte limit"
        return None

    async def _buffer(self, receive: Receive) -> Receive:
        """Read the whole body, counting bytes as they arrive; replay it to the app."""
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                chunks_msg = [message]
                break
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_body:
                raise _TooLarge
            chunks.append(body)
            if not message.get("more_body", False):
                chunks_msg = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]
                break
        pending = list(chunks_msg)

        async def replay() -> Message:
            if pending:
                return pending.pop(0)
            return await receive()

        return replay

