"""The gRPC server's pieces that need neither torch nor the data plane: its settings
(:class:`GrpcConfig`) and the core channel arguments they set (:func:`server_options`), and the Plan
handler's stream reader (:class:`_Messages`).

Apart from nerfgrad.api.grpc (which re-exports them, and is where they are used) so that a
process that needs only these imports only these: bench.echo's floor servers run with exactly the
server's options and reader, and start in well under a second instead of the ~5 s that importing
the servicer (the data plane, torch) takes.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any, AsyncIterator

from nerfgrad.settings import check, setting

#: Explicit message-size limits, both directions (the client sets the same): 64 MiB holds the
#: largest batch the data plane admits (100,000 points = 1.2 MB of float32) many times over.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

_DONE, _DRAINED = object(), object()


class _Messages:
    """A stream's messages, one at a time, from one pending read that outlives an interrupted
    wait: the drain may interrupt a wait and then wait for the same message again."""

    def __init__(self, requests: AsyncIterator[Any]) -> None:
        self._it = aiter(requests)
        self._read: asyncio.Future | None = None

    async def next(self, until: asyncio.Future | None = None, timeout: float | None = None) -> Any:
        """The next message; _DONE when the client half-closed; _DRAINED if ``until`` completed
        or ``timeout`` (s) passed first (the read stays pending, for the next call)."""
        if self._read is None:
            self._read = asyncio.ensure_future(anext(self._it))
        try:
            done, _ = await asyncio.wait([self._read] + ([until] if until is not None else []), timeout=timeout,
                                         return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:  # the call was cancelled (client gone, deadline): leave nothing behind
            self.close()
            raise
        if self._read not in done:
            return _DRAINED
        read, self._read = self._read, None
        try:
            return read.result()
        except StopAsyncIteration:
            return _DONE

    def close(self) -> None:
        if self._read is not None:
            self._read.cancel()
            self._read = None


@dataclass(frozen=True)
class GrpcConfig:
    """The gRPC server's settings. Under ``nerfgrad serve``, host, port and drain_grace_s come from
    ServeConfig's host, grpc_port and shutdown_grace_s (see :func:`nerfgrad.api.grpc.side_server`)."""

    host: str = setting("127.0.0.1", help="address to listen on")
    port: int = setting(50051, min=0, max=65535, help="port to listen on (0: any free port, as tests use)")
    max_message_bytes: int = setting(MAX_MESSAGE_BYTES, min=1, unit="bytes",
                                     help="largest gRPC message, each direction (RESOURCE_EXHAUSTED beyond)")
    max_concurrent_streams: int = setting(1024, min=1, unit="streams",
                                          help="HTTP/2 streams (calls in progress) per client connection")
    drain_grace_s: float = setting(5.0, min=0, unit="s",
                                   help="how long stop() lets in-flight calls finish before cancelling them")
    keepalive_s: float = setting(60.0, min=0, max=86_400, unit="s",
                                 help="ping a client connection after this long without traffic, so streams of a client "
                                      "that vanished without closing TCP end (0: gRPC's default, 2 hours)")
    keepalive_timeout_s: float = setting(20.0, min=0.001, max=3_600, unit="s",
                                         help="close a connection whose ping is not acknowledged within this long")
    handshake_timeout_s: float = setting(10.0, min=0.001, max=3_600, unit="s",
                                         help="a client connection must complete its HTTP/2 handshake within this of "
                                              "connecting, else it is closed (as REST's header timeout; gRPC "
                                              "core's own deadline held a silent connection 20 s here)")

    def __post_init__(self) -> None:
        check(self)


def server_options(config: GrpcConfig) -> list[tuple[str, int]]:
    """The gRPC core channel arguments :class:`nerfgrad.api.grpc.GrpcServer` runs with, from its config: explicit
    message limits, streams per connection, no port sharing, a handshake deadline, keepalive.

    A function of its own so that bench.echo's floors run with exactly these (the floor of *this*
    server's setup, not of gRPC's defaults). The latency options measured there
    (``grpc.optimization_target``, ``grpc.http2.bdp_probe``, ``grpc.minimal_stack``) bought
    nothing a lock-step stream could see, so none is among them (docs/benchmarks.md, "The gRPC
    per-message cost")."""
    opts = [("grpc.max_send_message_length", config.max_message_bytes),
            ("grpc.max_receive_message_length", config.max_message_bytes),
            ("grpc.max_concurrent_streams", config.max_concurrent_streams),
            ("grpc.so_reuseport", 0),
            # a connection that never sends the HTTP/2 preface is closed, not held open forever
            ("grpc.server_handshake_timeout_ms", int(config.handshake_timeout_s * 1000))]
    if config.keepalive_s > 0:  # a vanished peer's streams end (cancelled) instead of lingering for hours
        opts += [("grpc.keepalive_time_ms", int(config.keepalive_s * 1000)),
                 ("grpc.keepalive_timeout_ms", int(config.keepalive_timeout_s * 1000)),
                 ("grpc.http2.ping_timeout_ms", int(config.keepalive_timeout_s * 1000)),
                 ("grpc.http2.max_pings_without_data", 0)]  # an idle stream is still pinged
    return opts
