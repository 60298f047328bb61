"""Connection hygiene at the HTTP protocol layer, where the ASGI app cannot reach: a header
timeout, a cap on open connections, a write timeout and a bound on unread answers, and RFC 9457
bodies for the errors uvicorn answers itself.

Why: uvicorn closes idle keep-alive connections but has no header timeout, so a connection that
sends nothing, or its headers a byte a second (slowloris), stays open for ever; and its own 400
(an unparsable request, e.g. ``Content-Length: abc``) and 503 are text/plain.
"""

from __future__ import annotations

import asyncio
import json
import logging

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .problems import PROBLEM_MEDIA_TYPE, PROBLEMS, problem_type

log = logging.getLogger("dbstereo.service")


def problem_bytes(slug: str, detail: str) -> bytes:
    status, title = PROBLEMS[slug]
    return json.dumps({"type": problem_type(slug), "title": title, "status": status, "detail": detail}).encode()


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with ``header_timeout_s`` and ``max_connections`` (class
    attributes, set by ``protocol_class``)."""

    header_timeout_s: float = 10.0
    max_connections: int = 256
    write_timeout_s: float = 30.0
    max_unsent_bytes: int = 256 * 1024 * 1024

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._header_timer: asyncio.TimerHandle | None = None
        self._write_timer: asyncio.TimerHandle | None = None
        self._last_active = self.loop.time()
        over = len(self.connections) - self.max_connections
        if over > 0:
            over -= self._close_idle(over)
        if over > 0:
            self._reject("not-ready", f"more than {self.max_connections} open connections; retry shortly",
                         [(b"retry-after", b"1")])
            return
        self._arm_header_timer()

    def _idle_keep_alive(self) -> bool:
        """Served at least one request and now waits, with nothing half-sent, for another."""
        return (self.cycle is not None and self.cycle.response_complete and self.conn.their_state is h11.IDLE
                and not self.conn.trailing_data[0] and not self.transport.is_closing())

    def _close_idle(self, wanted: int) -> int:
        """Close up to ``wanted`` idle keep-alive connections, longest idle first, to make room for
        a new client at the cap: an idle connection costs its client nothing to reopen, while a
        new client refused would wait. Returns how many were closed."""
        idle = sorted((c for c in self.connections if c is not self and isinstance(c, GuardedH11Protocol)
                       and c._idle_keep_alive()), key=lambda c: c._last_active)
        for c in idle[:wanted]:
            c._disarm_header_timer()
            c.transport.close()
        return min(wanted, len(idle))

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _disarm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _waiting_for_headers(self) -> bool:
        return self.conn.their_state is h11.IDLE and (self.cycle is None or self.cycle.response_complete)

    def data_received(self, data: bytes) -> None:
        self._last_active = self.loop.time()
        super().data_received(data)
        if self.transport.is_closing():
            return
        if self._waiting_for_headers():
            self._arm_header_timer()  # a keep-alive request has begun: its headers are now timed
        else:
            self._disarm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_timer()
        self._disarm_write_timer()
        super().connection_lost(exc)

    # -- answers the client does not read ------------------------------------------------------
    # uvicorn writes a whole answer into the transport and then waits for the client to read it;
    # a client that never reads held it for as long as it stayed connected (30 such clients with
    # NPZ answers: 2.08 GB). Writing stalls past ``write_timeout_s`` abort the connection, and so
    # does an answer that takes the bytes waiting in all connections' buffers past
    # ``max_unsent_bytes``: its client was not reading, and the memory is the others'.

    def pause_writing(self) -> None:
        super().pause_writing()
        unsent = sum(c.transport.get_write_buffer_size() for c in self.connections
                     if getattr(c, "transport", None) is not None and not c.transport.is_closing())
        if unsent > self.max_unsent_bytes:
            self._abort(f"{unsent} bytes of answers wait for clients to read them (at most {self.max_unsent_bytes})")
            return
        if self._write_timer is None:
            self._write_timer = self.loop.call_later(self.write_timeout_s, self._abort,
                                                     f"the client read nothing for {self.write_timeout_s:g} s")

    def resume_writing(self) -> None:
        self._disarm_write_timer()
        super().resume_writing()

    def _disarm_write_timer(self) -> None:
        timer = getattr(self, "_write_timer", None)
        if timer is not None:
            timer.cancel()
            self._write_timer = None

    def _abort(self, why: str) -> None:
        self._write_timer = None
        if not self.transport.is_closing():
            log.warning("closing a connection with an unread answer: %s", why)
        self.transport.abort()  # drops the buffered answer; the app's wait for it ends

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or not self._waiting_for_headers():
            return
        if self.conn.our_state is h11.IDLE and self.conn.their_state is h11.IDLE and self.conn.trailing_data[0]:
            self._reject("request-timeout", f"request headers did not arrive within {self.header_timeout_s:g} s")
        else:
            self.transport.close()  # nothing sent at all (or between requests): just close

    def send_400_response(self, msg: str) -> None:
        self._reject("bad-request", f"malformed HTTP request: {msg}")

    def _reject(self, slug: str, detail: str, extra: list[tuple[bytes, bytes]] | None = None) -> None:
        """Write a problem+json response and close, whatever state h11 is in. The status line is
        the problem type's, so the body and the status never disagree."""
        self._disarm_header_timer()
        status = PROBLEMS[slug][0]
        body = problem_bytes(slug, detail)
        head = [b"HTTP/1.1 %d %s" % (status, PROBLEMS[slug][1].encode()),
                b"content-type: " + PROBLEM_MEDIA_TYPE.encode(), b"content-length: %d" % len(body),
                b"connection: close", *(k + b": " + v for k, v in extra or [])]
        self.transport.write(b"\r\n".join(head) + b"\r\n\r\n" + body)
        self.transport.close()


def protocol_class(header_timeout_s: float, max_connections: int, write_timeout_s: float = 30.0,
                   max_unsent_bytes: int = 256 * 1024 * 1024) -> type[GuardedH11Protocol]:
    return type("ConfiguredH11Protocol", (GuardedH11Protocol,),
                {"header_timeout_s": header_timeout_s, "max_connections": max_connections,
                 "write_timeout_s": write_timeout_s, "max_unsent_bytes": max_unsent_bytes})
