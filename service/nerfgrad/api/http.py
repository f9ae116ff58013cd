"""The HTTP/1.1 connection layer under the REST app: slow clients, per-client connection caps and
protocol errors, all answered as RFC 9457 problem bodies.

Why a protocol class of our own: uvicorn answers what its parser refuses (a NUL byte in a header,
Transfer-Encoding together with Content-Length, a negative Content-Length) with a plain-text 400
before any ASGI app sees the request, and it has no read timeouts: its ``timeout_keep_alive`` runs
only between requests, so a socket that never speaks, a request head sent a byte a second
(slowloris) or a body that trickles in each hold a socket and a coroutine for as long as the
client likes. None of this can be fixed in ASGI middleware, which runs only once a request's head
is complete. :func:`protocol_class` makes a subclass of uvicorn's httptools protocol (httptools is
a dependency; ``uvicorn.Config(http=...)`` takes the class) that adds, per :class:`HttpConfig`:

- a **head deadline**: a connection's first request line and headers must arrive within
  ``header_timeout_s`` of the connection (a later request's, of its first byte); else 408 and
  the connection is closed. Between requests uvicorn's keep-alive timeout (5 s) closes idle
  connections as before;
- a **body deadline**: the whole body within ``body_timeout_s`` of the head; else 408 and close
  (a deadline for the whole body, not for each read, so a body sent a byte a second is cut too);
- a **head size cap**: ``max_header_bytes`` of request line and headers; beyond, 431 and close
  (httptools would otherwise buffer a header of any length);
- a **per-client cap**: at most ``max_connections_per_client`` open connections per client IP
  address; a connection beyond it is answered 503 with ``Retry-After`` on its first request and
  closed. Counted per server (one dict shared by the connections of one class);
- **problem+json for parser errors**: 400 with the parser's reason;
- a **lingering close**: a connection closed while part of a request is unread (a 413 answered
  from the headers, a 431 or a 400) is half-closed after its answer and read on, the bytes
  discarded, until the client closes, ``close_linger_s`` passes or ``close_linger_bytes`` are
  read; only then closed. Closing at once with unread bytes makes the kernel reset the
  connection, and a client still sending its body then gets ECONNRESET instead of the answer
  (13 of 20 tries with a 20 MB body). Both bounds keep a refusal from becoming a slow read
  (nginx's ``lingering_close`` does the same). A 408 closes at once: its client is cut for
  being slow, and lingering would hand it more of the time it was cut for;
- a **last call at shutdown**: uvicorn's graceful shutdown closed every idle keep-alive
  connection at once, racing the request its client may be sending on it at that moment (the
  client sees the connection closed before any answer byte: 9-12 of 16 keep-alive clients per
  SIGTERM). An idle connection now stays open for ``RETIRE_S``: a request that arrives is
  answered with ``Connection: close``, then the connection closes; one with no request closes
  then. Answers in progress get ``Connection: close`` as before. (The race cannot vanish on the
  server's side alone, as an idle connection must close some time: the clients retry a pure
  query once on a connection closed before any answer, and a balancer retries on another
  replica.)

Timers are armed at connection_made / the first byte of a request and cancelled when the head
(or the body) is complete: two timer handles per request, a few microseconds.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any, ClassVar

import httptools
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from nerfgrad.serving import metrics
from nerfgrad.api import errors
from nerfgrad.settings import check, setting

log = logging.getLogger("nerfgrad.http")

#: The Retry-After (seconds) of a connection refused by the per-client cap.
RETRY_AFTER_S = 1
#: At shutdown, how long an idle keep-alive connection waits for a last request (module doc): a
#: busy client's next request is milliseconds away; an idle one costs the shutdown this long.
RETIRE_S = 0.5


@dataclass(frozen=True)
class HttpConfig:
    """How long, how much and how many a REST client may take before the connection is cut.

    Behind a reverse proxy every connection comes from the proxy's address: raise
    ``max_connections_per_client`` (or turn it off) there, and let the proxy apply its own cap.
    """

    header_timeout_s: float | None = setting(10.0, min=0.001, unit="s", none="off",
                                             help="a request's line and headers must arrive within this (of the "
                                                  "connection, or of the request's first byte); else 408 and close (off: no "
                                                  "deadline)")
    body_timeout_s: float | None = setting(20.0, min=0.001, unit="s", none="off",
                                           help="a request's whole body must arrive within this of its headers; "
                                                "else 408 and close (off: no deadline)")
    max_header_bytes: int = setting(64 * 1024, min=1024, unit="bytes",
                                    help="largest request line plus headers; beyond, 431 and close")
    close_linger_s: float | None = setting(5.0, min=0.001, max=60, unit="s", none="off",
                                           help="a connection closed with part of a request unread (a 413, 431 or "
                                                "400) is half-closed and read on, discarding, for at most this "
                                                "long, so that the client reads the answer instead of a reset (off: "
                                                "close at once)")
    close_linger_bytes: int = setting(64 * 1024 * 1024, min=0, max=1 << 30, unit="bytes",
                                      help="the most bytes such a lingering close reads and discards before it "
                                           "closes anyway")
    max_connections_per_client: int | None = setting(256, min=1, unit="connections", none="off",
                                                     help="open HTTP connections per client IP address; one more is "
                                                          "answered 503 with Retry-After and closed (off: no cap; "
                                                          "behind a proxy every client is the proxy: raise it or "
                                                          "set off)")

    def __post_init__(self) -> None:
        check(self)


class _LingeringTransport:
    """The connection's transport as uvicorn sees it, except that ``close()`` is the protocol's
    lingering close (uvicorn's cycle closes the transport it was given, so the wrapper is how
    that close reaches the protocol). Everything else is the real transport's."""

    def __init__(self, transport: asyncio.Transport, protocol: "GuardedHttpProtocol") -> None:
        self._transport, self._protocol = transport, protocol

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)

    def close(self) -> None:
        self._protocol._close()

    def is_closing(self) -> bool:
        return self._protocol._lingering or self._transport.is_closing()


class _HeadTooLarge(Exception):
    """Raised from a parser callback to stop parsing a head beyond the size cap."""


def protocol_class(config: HttpConfig = HttpConfig()) -> type[asyncio.Protocol]:
    """A uvicorn HTTP protocol class enforcing ``config``, with a per-client connection count of its
    own: call it once per server (``uvicorn.Config(app, http=protocol_class(cfg))``)."""
    return type("GuardedHttpProtocol", (GuardedHttpProtocol,), {"limits": config, "open_per_client": {}})


class GuardedHttpProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with the deadlines, caps and problem bodies of the module doc.
    Use :func:`protocol_class`, which binds the class attributes."""

    limits: ClassVar[HttpConfig] = HttpConfig()
    open_per_client: ClassVar[dict[str, int]] = {}

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._timer: asyncio.TimerHandle | None = None
        self._counted: str | None = None  # the client address this connection is counted under
        self._in_head = True  # between requests, or reading a request's line and headers
        self._head_bytes = 0  # bytes of data_received chunks that ended inside the head
        self._head_size = 0  # bytes of request line and headers the parser has handed over
        self._head_too_large = False
        self._deferred: tuple[int, str] | None = None  # a problem to answer once the answer in progress is sent
        self._raw: asyncio.Transport | None = None  # the real transport under _LingeringTransport
        self._in_message = False  # a request has begun and not all of it has been read
        self._lingering = False  # half-closed, reading and discarding until the real close
        self._linger_left = 0  # bytes a lingering close may still discard
        self._linger_timer: asyncio.TimerHandle | None = None
        self._abrupt = False  # the next close is at once, unread bytes or not (a 408)
        self._retiring = False  # the server is shutting down: every answer closes its connection
        self._retire_timer: asyncio.TimerHandle | None = None

    # --- connection ---

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._raw = transport
        super().connection_made(_LingeringTransport(transport, self))  # type: ignore[arg-type]
        cap = self.limits.max_connections_per_client
        host = self.client[0] if self.client else None
        if cap is not None and host is not None:
            if self.open_per_client.get(host, 0) >= cap:
                self.app = self._refuse  # answered once its request's head is in, so the client can read it
            else:
                self.open_per_client[host] = self.open_per_client.get(host, 0) + 1
                self._counted = host
        self._arm(self.limits.header_timeout_s, "line and headers")

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        for timer in (self._linger_timer, self._retire_timer):
            if timer is not None:
                timer.cancel()
        self._linger_timer = self._retire_timer = None
        if self._counted is not None:
            left = self.open_per_client.get(self._counted, 1) - 1
            if left > 0:
                self.open_per_client[self._counted] = left
            else:
                self.open_per_client.pop(self._counted, None)
            self._counted = None
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._lingering:  # the rest of a refused request: discarded, up to the byte bound
            self._linger_left -= len(data)
            if self._linger_left < 0 and self._raw is not None:
                self._raw.close()
            return
        self._unset_keepalive_if_required()
        try:
            self.parser.feed_data(data)
        except httptools.HttpParserError as e:
            if self._head_too_large:
                self._answer_and_close(431, f"request line and headers exceed {self.limits.max_header_bytes} bytes")
                return
            reason = str(e) or "unparseable"
            log.info("%s: malformed HTTP request: %s", self._who(), reason)
            self._answer_and_close(400, f"malformed HTTP request: {reason}")
            return
        except httptools.HttpParserUpgrade:
            if self._should_upgrade():
                self.handle_websocket_upgrade()
            else:
                self._unsupported_upgrade_warning()
            return
        if self._in_head and self.parser is not None:  # this chunk ended inside a request's head, which
            self._head_bytes += len(data)  # httptools buffers (a header's value until its end)
            if self._head_bytes > self.limits.max_header_bytes:
                self._answer_and_close(431, f"request line and headers exceed {self.limits.max_header_bytes} bytes")

    def send_400_response(self, msg: str) -> None:
        """uvicorn's own 400s (its parser errors), as problem bodies."""
        self._answer_and_close(400, msg)

    # --- parser callbacks ---

    def on_message_begin(self) -> None:
        self._in_message = True
        super().on_message_begin()
        self._in_head, self._head_bytes, self._head_size = True, 0, 0
        if self._timer is None:  # the first request's deadline runs from connection_made
            self._arm(self.limits.header_timeout_s, "line and headers")

    def on_url(self, url: bytes) -> None:
        super().on_url(url)
        self._grow(len(url))

    def on_header(self, name: bytes, value: bytes) -> None:
        super().on_header(name, value)
        self._grow(len(name) + len(value) + 4)  # "name: value\r\n"

    def _grow(self, n: int) -> None:
        """Count the head as the parser hands it over (a head that came in one chunk included); past
        the cap, stop parsing before the request reaches the app (data_received answers 431)."""
        self._head_size += n
        if self._head_size > self.limits.max_header_bytes:
            self._head_too_large = True
            raise _HeadTooLarge

    def on_headers_complete(self) -> None:
        self._disarm()
        self._in_head = False
        super().on_headers_complete()
        if self._retiring and self.cycle is not None:  # a last call: answered, then closed
            self.cycle.keep_alive = False
        self._arm(self.limits.body_timeout_s, "body")

    def on_message_complete(self) -> None:
        self._in_message = False
        self._disarm()
        super().on_message_complete()

    # --- closing ---

    def shutdown(self) -> None:
        """uvicorn's graceful shutdown, with the last call of the module doc."""
        self._retiring = True
        if self.cycle is not None and not self.cycle.response_complete:
            self.cycle.keep_alive = False  # the answer under way closes the connection
            return
        if self.transport is None or self.transport.is_closing():
            return
        self._unset_keepalive_if_required()
        self._retire_timer = self.loop.call_later(RETIRE_S, self._retire_idle)

    def _retire_idle(self) -> None:
        self._retire_timer = None
        idle = (self.cycle is None or self.cycle.response_complete) and not self._in_message
        if idle and self.transport is not None:
            self.transport.close()  # no last request came; one that did closes after its answer

    def _close(self) -> None:
        """Every close of this connection (uvicorn's and ours): at once when nothing of a request
        is left unread, else the lingering close of the module doc."""
        raw = self._raw
        if raw is None or self._lingering or raw.is_closing():
            return
        linger = self.limits.close_linger_s
        if not self._in_message or self._abrupt or linger is None or not raw.can_write_eof():
            raw.close()
            return
        self._disarm()
        self._lingering, self._linger_left = True, self.limits.close_linger_bytes
        raw.write_eof()  # FIN once the answer is written: the client reads it, then sees the end
        if self.flow is not None:
            self.flow.read_paused = False
        raw.resume_reading()
        self._linger_timer = self.loop.call_later(linger, raw.close)

    # --- deadlines and answers ---

    def _arm(self, seconds: float | None, what: str) -> None:
        self._disarm()
        if seconds is not None:
            self._timer = self.loop.call_later(seconds, self._timed_out, what, seconds)

    def _disarm(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _timed_out(self, what: str, seconds: float) -> None:
        self._timer = None
        log.info("%s: the request's %s did not arrive within %g s: closing", self._who(), what, seconds)
        self._abrupt = True  # a slow client is cut, not lingered on (module doc)
        self._answer_and_close(408, f"the request's {what} did not arrive within {seconds:g} s")

    def _answer_and_close(self, status: int, detail: str) -> None:
        """Answer ``status`` with a problem body and close the connection.

        A request whose app is running and has not started its answer is told it was
        disconnected (its ``receive()`` returns ``http.disconnect``, its sends are dropped), so
        the problem is its one answer; one whose answer has started is only cut off. When the
        problem is about a later (pipelined) request while an earlier one is being answered,
        reading stops and the problem follows that answer (requests queued behind are dropped).
        """
        self._disarm()
        if self.transport is None or self.transport.is_closing():
            return
        metrics.REQUESTS.labels("rest", "unmatched", str(status)).inc()
        cycle = self.cycle
        if cycle is not None and not cycle.response_complete:
            if cycle.scope is not self.scope:  # an earlier request's answer is under way
                self._deferred = (status, detail)
                self.flow.pause_reading()
                return
            if cycle.response_started:
                self.transport.close()
                return
            cycle.disconnected = True
            cycle.message_event.set()
        self._write_problem(status, detail)

    def on_response_complete(self) -> None:
        if self._deferred is None:
            return super().on_response_complete()
        self.server_state.total_requests += 1
        if not self.transport.is_closing():
            self._write_problem(*self._deferred)

    def _write_problem(self, status: int, detail: str) -> None:
        path = self.scope.get("path") if self.scope else None
        body = errors.problem_body(status, detail, instance=path)
        head = [f"HTTP/1.1 {status} {HTTPStatus(status).phrase}\r\n".encode()]
        head += [name + b": " + value + b"\r\n" for name, value in self.server_state.default_headers]
        head.append(b"content-type: %s\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
                    % (errors.PROBLEM_JSON.encode(), len(body)))
        self.transport.write(b"".join(head) + body)
        self.transport.close()

    async def _refuse(self, scope: dict, receive: Any, send: Any) -> None:
        """The ASGI app of a connection beyond the per-client cap: 503 with Retry-After, then close."""
        cap = self.limits.max_connections_per_client
        log.info("%s: more than %s connections from this client: refused", self._who(), cap)
        metrics.REQUESTS.labels("rest", "unmatched", "503").inc()
        body = errors.problem_body(503, f"too many connections from this client (at most {cap} at once); "
                                        f"retry after {RETRY_AFTER_S} s", instance=scope.get("path"),
                                   code="UNAVAILABLE")
        await errors.send_problem(send, 503, body, [(b"retry-after", str(RETRY_AFTER_S).encode()),
                                                    (b"connection", b"close")])

    def _who(self) -> str:
        return "%s:%d" % self.client if self.client else "a client"
