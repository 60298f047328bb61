"""``/v1/stream``: a WebSocket session of stereo frames (streams.py owns the protocol), admitted
here: ready, not draining, under ``DBSTEREO_MAX_STREAMS``."""

from __future__ import annotations

import logging

from fastapi import APIRouter, WebSocket

from ..streams import INTERNAL, RESTART, TRY_LATER, StreamSession

log = logging.getLogger("dbstereo.service")
router = APIRouter()


@router.websocket("/v1/stream")
async def stream(ws: WebSocket) -> None:
    engine, settings = ws.app.state.engine, ws.app.state.settings
    await ws.accept()
    if engine.draining:
        await ws.close(RESTART, "service restart: reconnect")
        return
    if not engine.serving:
        await ws.close(TRY_LATER, "not ready: " + engine.not_ready_reason())
        return
    if len(engine.streams) >= settings.max_streams:
        await ws.close(TRY_LATER, f"{settings.max_streams} streams already open (DBSTEREO_MAX_STREAMS)")
        return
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
