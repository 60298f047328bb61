"""ASGI middleware in front of everything: request IDs, API keys (access.py: who may call, and
how much), request and rejection metrics, and the upload limits (body cap, body timeout, global
upload budget) of every request that may carry a body (``BODY_METHODS``, any path), enforced
from Content-Length before reading and while a chunked body streams in, before any multipart or
JSON parsing."""

from __future__ import annotations

import asyncio
import logging
import re
import time
import uuid

from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket

from .access import KeyRing
from .metrics import Metrics
from .problems import problem_response

log = logging.getLogger("dbstereo.service")
_RID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
# Every request that may carry a body goes through the limits, whatever its path: a route added
# later is guarded without a list to update, and an unknown path cannot be used to stream gigabytes.
BODY_METHODS = ("POST", "PUT", "PATCH")
UPLOAD_PATHS = ("/v1/disparity", "/v1/depth", "/v1/pointcloud", "/v1/rectify")


def takes_body(method: str) -> bool:
    return method in BODY_METHODS


def needs_multipart(path: str) -> bool:
    """The /v1 routes take multipart forms; the Open Inference Protocol takes JSON or binary."""
    return path.startswith("/v1/")


_FIXED_ROUTES = {*UPLOAD_PATHS, "/v1/stream", "/v1/models", "/v1/rigs", "/healthz", "/readyz", "/metrics", "/v2/health/live",
                 "/v2/health/ready", "/openapi.json", "/docs"}


def route_label(path: str) -> str:
    """A bounded label for metrics: unknown paths must not create new time series."""
    if path in _FIXED_ROUTES:
        return path
    if path.startswith("/v2/models/"):
        for tail in ("/ready", "/infer"):
            if path.endswith(tail):
                return "/v2/models/{name}" + tail
        return "/v2/models/{name}"
    if path.startswith("/v1/rigs/"):
        return "/v1/rigs/{name}"
    if path.startswith("/problems/"):
        return "/problems/{type}"
    if path.startswith("/docs/assets/"):
        return "/docs/assets/{name}"
    return "other"


def framing_error(raw_headers: list[tuple[bytes, bytes]]) -> str | None:
    """Why a request's body framing is ambiguous (both Content-Length and Transfer-Encoding, or
    Content-Lengths that differ), else None."""
    names = [k.lower() for k, _ in raw_headers]
    lengths = {v.strip() for k, v in raw_headers if k.lower() == b"content-length"}
    if b"transfer-encoding" in names and b"content-length" in names:
        return "the request has both Content-Length and Transfer-Encoding"
    if len(lengths) > 1:
        return "the request has Content-Length headers that differ"
    return None


class _Refused(Exception):
    """The body cannot be taken: (problem slug, detail, response headers)."""

    def __init__(self, slug: str, detail: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.slug, self.detail, self.headers = slug, detail, headers or {}


class _ClientGone(Exception):
    """The client hung up before its request was read: nobody to answer."""


# How a request the client abandoned is counted: its own outcome, neither a 4xx nor a 500
# (nginx's 499, "client closed request").
CLIENT_GONE, CLIENT_GONE_STATUS = "client-gone", 499


class UploadBudget:
    """Bytes of request bodies held in memory right now, across every request: a global cap, so
    that many concurrent large uploads cannot exhaust memory before any of them is parsed.
    Used only from the event loop, so no lock."""

    def __init__(self, limit: int) -> None:
        self.limit, self.used = limit, 0

    def take(self, n: int) -> bool:
        if self.used + n > self.limit:
            return False
        self.used += n
        return True

    def give(self, n: int) -> None:
        self.used -= n


def is_multipart(content_type: str) -> bool:
    """Exactly multipart/form-data (parameters allowed), not a type that merely starts with it."""
    return content_type.split(";", 1)[0].strip().lower() == "multipart/form-data"


class RequestGuard:
    """Request ids, request and rejection metrics (each rejection counted once, here, by its
    problem type), and the upload limits: body cap, body timeout, global upload budget."""

    async def _websocket(self, scope: Scope, receive: Receive, send: Send) -> None:
        """A WebSocket (/v1/stream) is admitted by its key as a request is, and holds its key's
        slot for the whole session; refused, its upgrade gets the problem+json answer (401, 403,
        429) instead of the handshake."""
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        decision = self.keyring.admit(scope["path"], headers)
        if decision.slug is not None:
            self.metrics.rejections.labels(decision.slug).inc()
            log.info("websocket %s refused: %s", scope["path"], decision.slug)
            ws = WebSocket(scope, receive, send)
            try:
                await ws.send_denial_response(problem_response(decision.slug, decision.detail, instance=scope["path"],
                                                               headers=decision.headers))
            except RuntimeError:  # a server without the denial extension: a close, seen as 403
                await send({"type": "websocket.close", "code": 1008, "reason": decision.slug})
            return
        try:
            await self.app(scope, receive, send)
        finally:
            if decision.key is not None:
                self.keyring.release(decision.key)

    def __init__(self, app: ASGIApp, metrics: Metrics, max_body_bytes: int, body_timeout_s: float,
                 upload_budget: UploadBudget, retry_after_s: int, keyring: KeyRing | None = None) -> None:
        self.app, self.metrics, self.max_body = app, metrics, max_body_bytes
        self.body_timeout, self.budget, self.retry_after = body_timeout_s, upload_budget, retry_after_s
        self.keyring = keyring or KeyRing(None)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
            return
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        rid = headers.get("x-request-id", "")
        rid = rid if _RID.match(rid) else uuid.uuid4().hex
        state = scope.setdefault("state", {})
        state["request_id"] = rid
        state["arrived"] = time.monotonic()
        path = scope["path"]
        route = route_label(path)
        status_box = {"status": 500, "started": False}
        held = [0]
        t0 = time.perf_counter()

        async def send_wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_box["status"], status_box["started"] = message["status"], True
                message["headers"] = [*message.get("headers", []), (b"x-request-id", rid.encode())]
            await send(message)

        key = None
        try:
            framing = framing_error(scope["headers"])
            if framing:
                # RFC 9112 6.3: a request framed two ways is an error, and the connection must close
                # after the answer: what follows it might be read as another request (smuggling).
                state["problem"] = "bad-request"
                await problem_response("bad-request", framing, instance=path, headers={"Connection": "close"})(
                    scope, receive, send_wrapped)
                return
            decision = self.keyring.admit(path, headers)
            key = decision.key if decision.slug is None else None  # only a let-in request holds a slot
            if decision.key is not None:
                state["api_key"] = decision.key.name
            if decision.slug is not None:
                state["problem"] = decision.slug
                log.info("%s %s refused: %s (key %s)", scope["method"], route, decision.slug,
                         decision.key.name if decision.key else "none")
                # An unread body cannot stay on the connection: close it after the answer.
                extra = {"Connection": "close"} if takes_body(scope["method"]) else {}
                await problem_response(decision.slug, decision.detail, instance=path,
                                       headers={**decision.headers, **extra})(scope, receive, send_wrapped)
                return
            if takes_body(scope["method"]):
                try:
                    self._precheck(headers, path)
                    receive = await self._buffer(receive, held)
                except _ClientGone:
                    state["problem"], status_box["status"] = CLIENT_GONE, CLIENT_GONE_STATUS
                    log.info("%s %s: the client hung up during the upload (%s)", scope["method"], path, CLIENT_GONE)
                    return
                except _Refused as e:
                    # The rest of the body is never read, so the connection cannot carry another
                    # request: say so rather than leave the client to find out.
                    state["problem"] = e.slug
                    await problem_response(e.slug, e.detail, instance=path, headers={**e.headers, "Connection": "close"})(
                        scope, receive, send_wrapped)
                    return
            await self.app(scope, receive, send_wrapped)
        except ClientDisconnect:
            # The app read a body the client stopped sending (a route that reads past the guard's
            # buffer): the same outcome as above, not a 500 and a traceback.
            state["problem"] = CLIENT_GONE
            if not status_box["started"]:
                status_box["status"] = CLIENT_GONE_STATUS
        except asyncio.CancelledError:
            # uvicorn cancels what is still running when the graceful period ends (a slow upload,
            # a long inference): answer 503 instead of its bare 500 and traceback. The task ends
            # here either way, so the cancellation is complete.
            if not status_box["started"]:
                state["problem"] = "not-ready"
                await problem_response("not-ready", "the service is shutting down", instance=path,
                                       headers={"Connection": "close", "Retry-After": "1"})(scope, receive, send_wrapped)
        finally:
            if key is not None:
                self.keyring.release(key)
            if "api_key" in state:
                self.metrics.key_requests.labels(state["api_key"], str(status_box["status"])).inc()
            self.budget.give(held[0])
            if state.get("problem"):
                self.metrics.rejections.labels(state["problem"]).inc()
            self.metrics.requests.labels(route, str(status_box["status"])).inc()
            if takes_body(scope["method"]):
                self.metrics.request_seconds.labels(route, state.get("model", "")).observe(time.perf_counter() - t0)

    def _precheck(self, headers: dict[str, str], path: str) -> None:
        """Refuse what the headers alone already rule out."""
        ctype = headers.get("content-type", "")
        if needs_multipart(path) and not is_multipart(ctype):
            raise _Refused("unsupported-media-type",
                           f"send multipart/form-data with 'left' and 'right', not {ctype or 'nothing'}")
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                raise _Refused("invalid-parameter", "malformed Content-Length")
            if int(length) > self.max_body:
                raise _Refused("payload-too-large", f"Content-Length {length} exceeds the {self.max_body}-byte limit")
            if self.budget.used + int(length) > self.budget.limit:
                raise self._busy()

    def _busy(self) -> _Refused:
        return _Refused("queue-full", f"uploads in progress already hold {self.budget.used} of the "
                                      f"{self.budget.limit} buffered bytes allowed", {"Retry-After": str(self.retry_after)})

    async def _buffer(self, receive: Receive, held: list[int]) -> Receive:
        """Read the whole body within the body timeout, counting its bytes against the body cap
        and the global budget as they arrive; replay it to the app chunk by chunk (no join)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.body_timeout
        pending: list[Message] = []
        total = 0
        while True:
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
            except TimeoutError:
                raise _Refused("request-timeout", f"the request body did not arrive within {self.body_timeout:g} s",
                               {"Connection": "close"}) from None
            if message["type"] == "http.disconnect":
                raise _ClientGone
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_body:
                raise _Refused("payload-too-large", f"request body exceeds the {self.max_body}-byte limit")
            if not self.budget.take(len(body)):
                raise self._busy()
            held[0] += len(body)
            more = message.get("more_body", False)
            pending.append({"type": "http.request", "body": body, "more_body": more})
            if not more:
                break

        async def replay() -> Message:
            if pending:
                return pending.pop(0)
            return await receive()

        return replay
