"""``dbstereo serve``: one uvicorn worker, with a drain on SIGTERM.

First SIGTERM/SIGINT: readiness turns 503 at once (requests are still served), after
``drain_delay_s`` uvicorn stops accepting and finishes in-flight requests within
``graceful_timeout_s``, then the lifespan stops the engine. A second signal exits at once.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from typing import Any, NoReturn

import uvicorn

from .app import create_app
from .connections import protocol_class
from .heap import limit_heap_growth
from .settings import Settings

log = logging.getLogger("dbstereo.service")


class DrainingServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, on_drain, drain_delay_s: float) -> None:
        super().__init__(config)
        self._on_drain, self._delay = on_drain, drain_delay_s
        self._draining = False

    def handle_exit(self, sig, frame) -> None:
        if self._draining:
            super().handle_exit(sig, frame)  # a second signal: uvicorn's own (forced) path
            return
        self._draining = True
        self._on_drain()
        log.info("signal %s: draining, readiness is now 503; closing in %.1fs", sig, self._delay)
        timer = threading.Timer(self._delay, lambda: setattr(self, "should_exit", True))
        timer.daemon = True
        timer.start()


def serve(host: str | None = None, port: int | None = None, model_store: str | None = None) -> NoReturn:
    overrides: dict[str, Any] = {k: v for k, v in {"host": host, "port": port, "model_store": model_store}.items()
                                 if v is not None}
    settings = Settings(**overrides)
    limit_heap_growth()  # before the threads that allocate exist: see heap.py
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = create_app(settings)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, workers=1, lifespan="on",
        timeout_keep_alive=settings.keep_alive_s, timeout_graceful_shutdown=settings.graceful_timeout_s,
        # A stream frame is capped as a request body is (uvicorn closes a larger message with 1009).
        ws_max_size=settings.max_body_bytes,
        # No permessage-deflate: frames are pixels and answers float maps, which hardly compress,
        # and zlib on them cost more than the network it would save on a LAN.
        ws_per_message_deflate=False,
        log_level="info", http=protocol_class(settings.header_timeout_s, settings.max_connections,
                                                    settings.write_timeout_s, settings.max_unsent_bytes),
    )
    server = DrainingServer(config, app.state.engine.start_draining, settings.drain_delay_s)
    # SIGHUP re-reads the API keys file (access.py); without keys it does nothing.
    signal.signal(signal.SIGHUP, lambda *_: app.state.keyring.reload())
    server.run()
    exit_now(0 if server.started else 3)  # 3: uvicorn's own code for a failed start (port taken, ...)


def exit_now(code: int) -> NoReturn:
    """End the process once uvicorn has returned, skipping the interpreter's teardown.

    By then the lifespan has stopped the engine (batches stopped, pools joined) and every
    connection is closed; what is left is freeing the models' sessions, arrays and kernel
    threads, about a second on two cores, which only delays the end of a drain that the
    orchestrator is timing (terminationGracePeriodSeconds). Logs and streams are flushed first."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
