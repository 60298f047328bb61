"""``/v1/stream``: a WebSocket session of stereo frames (streams.py owns the protocol), admitted
here before the handshake completes: a service that is draining, not ready, or at
``DBSTEREO_MAX_STREAMS`` answers the upgrade with a 503 problem+json and Retry-After (a load
balancer tries another replica; StereoClient.stream retries), so a refused client never holds a
socket."""

from __future__ import annotations

import logging

from fastapi import APIRouter, WebSocket

from ..problems import problem_response
from ..streams import INTERNAL, StreamSession

log = logging.getLogger("dbstereo.service")
router = APIRouter()


async def deny(ws: WebSocket, slug: str, detail: str, headers: dict[str, str] | None = None) -> None:
    """Refuse the upgrade with a problem+json answer (a close before the handshake where the
    server cannot send one: the client then sees 403)."""
    ws.scope.setdefault("state", {})["problem"] = slug
    try:
        await ws.send_denial_response(problem_response(slug, detail, instance="/v1/stream", headers=headers))
    except RuntimeError:
        await ws.close(1008, slug)


@router.websocket("/v1/stream")
async def stream(ws: WebSocket) -> None:
    engine, settings = ws.app.state.engine, ws.app.state.settings
    retry = {"Retry-After": str(settings.retry_after_s)}
    if engine.draining or not engine.serving:
        await deny(ws, "not-ready", engine.not_ready_reason(), retry)
        return
    if len(engine.streams) >= settings.max_streams:
        engine.metrics.rejections.labels("queue-full").inc()
        await deny(ws, "queue-full", f"{settings.max_streams} streams already open (DBSTEREO_MAX_STREAMS)", retry)
        return
    await ws.accept()
    session = StreamSession(ws, engine, settings)
    engine.streams.add(session)
    engine.metrics.stream_sessions.set(len(engine.streams))
    try:
        await session.run()
    except Exception:  # noqa: BLE001 - the session ends with 1011, the worker lives on
        log.exception("stream session failed")
        try:
            await ws.close(INTERNAL, "internal error")
        except RuntimeError:
            pass
    finally:
        engine.streams.discard(session)
        engine.metrics.stream_sessions.set(len(engine.streams))
