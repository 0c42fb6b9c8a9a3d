"""Connections that cost nothing must not exhaust the server (issue 18 row 7): a cap on open connections, a deadline
for a request's headers, and a rate limit on the "Too many open files" log line.

uvicorn's own ``limit_concurrency`` answers 503 to a *request* beyond the limit, but a connection that never sends
one holds its file descriptor for ever: 1100 idle connections against a server under ``ulimit -n 1024`` made
every ``accept()`` fail with EMFILE, so the software stop timed out and asyncio logged each failure with its
traceback. :func:`guarded_protocol` makes uvicorn's h11 protocol

* give a connection ``header_timeout_s`` to deliver each request's headers (also after a keep-alive response; a
  client that trickles header bytes does not reset it), then close it;
* keep at most ``max_connections`` open: a new one beyond it closes the connection that has waited longest for its
  headers (an idle or trickling one), so a client that sends its request at once always gets in; when every open
  connection is busy with a request the new one gets a 503 and is closed.

:class:`RateLimitedLog` turns a flood of identical resource errors into one line per interval with a count.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from collections import OrderedDict

from uvicorn.protocols.http.h11_impl import H11Protocol

DEFAULT_HEADER_TIMEOUT_S = 10.0
"""Longest time a connection may take to send a request's headers; a browser or script sends them at once."""
DEFAULT_KEEP_ALIVE_S = 5.0
"""How long an idle keep-alive connection is kept after a response (uvicorn's default)."""
DEFAULT_MAX_HEADER_BYTES = 16 * 1024
"""Largest request line plus headers (h11's incomplete-event limit); a request with a key sends < 1 kB."""
BACKLOG = 32
"""The listening socket's backlog, which is also how many connections asyncio accepts at one wake-up. A connection
beyond the cap is closed three loop iterations after its accept (its transport is made, then ``connection_made``
evicts, then the socket is closed), while each iteration may accept another batch: so a flood briefly holds up to
four batches beyond the cap (uvicorn's default backlog, 2048, would exhaust a 1024 limit in one wake-up)."""
RESERVED_FDS = 192
"""File descriptors kept free of connections: four batches of :data:`BACKLOG` accepts beyond the cap, and the
server's own (about 16: the database, data files, device links, the inspection child's pipes) with room to spare."""
MAX_DEFAULT_CONNECTIONS = 1024


def default_max_connections() -> int:
    """The connection cap when none is configured: the soft ``RLIMIT_NOFILE`` less :data:`RESERVED_FDS`, at most
    :data:`MAX_DEFAULT_CONNECTIONS` and at least 16 (systemd's default soft limit 1024 gives 832)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return MAX_DEFAULT_CONNECTIONS
    return max(16, min(MAX_DEFAULT_CONNECTIONS, soft - RESERVED_FDS))


_BUSY = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\nconnection: close\r\n"
         b"content-length: 45\r\n\r\nthe server has too many connections; retry\r\n\r\n")


def guarded_protocol(*, max_connections: int, header_timeout_s: float) -> type[H11Protocol]:
    """uvicorn's h11 protocol class with the connection cap and the header deadline of the module docstring
    (``uvicorn.Config(http=...)``); one class per server, since it keeps that server's waiting connections."""
    if max_connections < 1:
        raise ValueError(f"max_connections: must be >= 1, got {max_connections!r}")
    if not header_timeout_s > 0:
        raise ValueError(f"header_timeout_s: must be > 0, got {header_timeout_s!r}")
    # Connections waiting for a request's headers, oldest first (insertion order; re-armed ones move to the end).
    waiting: OrderedDict[GuardedH11Protocol, None] = OrderedDict()

    class GuardedH11Protocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                if waiting:
                    oldest, _ = waiting.popitem(last=False)
                    oldest._close_waiting()
                else:
                    transport.write(_BUSY)
                    transport.close()
                    return
            self._await_headers()

        def _await_headers(self) -> None:
            self._stop_waiting()
            waiting[self] = None
            self._header_timer = self.loop.call_later(header_timeout_s, self._close_waiting)

        def _stop_waiting(self) -> None:
            waiting.pop(self, None)
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _close_waiting(self) -> None:
            self._stop_waiting()
            if not self.transport.is_closing():
                self.transport.close()

        def handle_events(self) -> None:
            before = self.cycle
            super().handle_events()
            if self.cycle is not before:  # a request's headers arrived
                self._stop_waiting()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._await_headers()

        def connection_lost(self, exc: Exception | None) -> None:
            self._stop_waiting()
            super().connection_lost(exc)

    return GuardedH11Protocol


class RateLimitedLog(logging.Filter):
    """Lets one record per ``interval_s`` through whose message or exception contains ``text``, as one line (its
    traceback dropped) that says how many such records were suppressed since the previous one; other records
    pass unchanged. Install it on the handlers (:meth:`install`), so that it sees every logger's records."""

    def __init__(self, text: str = "Too many open files", interval_s: float = 10.0) -> None:
        super().__init__()
        if not interval_s > 0:
            raise ValueError(f"interval_s: must be > 0, got {interval_s!r}")
        self.text = text
        self.interval_s = interval_s
        self._last = -float("inf")
        self._suppressed = 0

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if self.text not in record.getMessage() and (exc is None or self.text not in str(exc)):
            return True
        now = time.monotonic()
        if now - self._last < self.interval_s:
            self._suppressed += 1
            return False
        message = record.getMessage() + (f": {exc}" if exc is not None and self.text not in record.getMessage()
                                         else "")
        if self._suppressed:
            message += f" ({self._suppressed} more suppressed in the previous {self.interval_s:g} s)"
        record.msg, record.args, record.exc_info, record.exc_text = message, None, None, None
        self._last, self._suppressed = now, 0
        return True

    def install(self, *logger_names: str) -> None:
        """Add this filter to the handlers of the root logger and of ``logger_names`` (uvicorn's own loggers do
        not propagate to the root)."""
        for name in ("", *logger_names):
            for handler in logging.getLogger(name).handlers:
                handler.addFilter(self)
