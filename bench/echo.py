"""Zero-work gRPC echo streams: the transport floors the gRPC benchmarks read their figures against.

    .venv/bin/python -m bench.echo aio 127.0.0.1:50099    # serve one floor on an address until SIGTERM

Each floor is a bidirectional stream that answers every message with itself (raw bytes, no
protobuf, no engine), served in a process of its own (:func:`echo_servers`, through
tools.testing.ServerProcess, the launcher every benchmark uses; all started at once) and
driven in lock step (:func:`lock_step`: send, wait for the echo, send the next), as a control
loop drives a Plan stream. Why several: issue 18's lever 3 asks what the server model and the channel options cost
per message, which only the same loop on each of them, on one machine, can say.

The floors (:data:`FLOORS`):

- ``aio``: grpc.aio on asyncio's loop with gRPC's default options, the client likewise: issue
  18's echo floor (:func:`transport_floor`, as bench.grpc_api and bench.control_loop report it).
- ``aio-serve``: grpc.aio on nerfgrad serve's event loop (uvloop) with the options it sets
  (:func:`nerfgrad.api.grpc_base.server_options`), the client with nerfgrad_client's
  (:func:`~nerfgrad_client.grpc_client.channel_options`): this server's own floor.
- ``latency``, ``no-bdp-probe``, ``minimal-stack``: aio-serve plus one channel option on both
  ends (``grpc.optimization_target=latency``; ``grpc.http2.bdp_probe=0``; ``grpc.minimal_stack=1``,
  which also drops the message-size and deadline filters).
- ``sync``: grpc.server over a thread pool, no event loop: a thread per stream.
- ``sync-hop``: sync, with each message handed to an event loop in another thread and back
  (``run_coroutine_threadsafe``): what a thread-per-stream server would pay per message to keep
  nerfgrad's batcher, which lives on the event loop and merges concurrent streams there.
- ``drain-read``: aio-serve, reading as nerfgrad's Plan handler does
  (:class:`nerfgrad.api.grpc_base._Messages`: each read a task raced against the drain).
- ``plan-zero-work``: aio-serve serving the real Plan RPC (nerfgrad.api.grpc.GeometryServicer,
  the one proto's messages) over a data plane that answers every tick at once, driven by the
  real client (``AsyncGrpcClient.open_plan_stream``): the Plan API's own floor, protobuf and
  handler included, engine and policy left out.
- ``plan-busy``: plan-zero-work whose every tick holds the event loop busy for :data:`BUSY_MS`
  first, as the engine and policy hold it: its step less BUSY_MS is what a step pays outside the
  handler when the handler takes as long as a real one (client and server wait longer for each
  other, and on a shared machine a longer wait is a longer way back onto a core).

A floor's server process imports only what its floor serves: the imports at the top are grpc,
numpy and the torch-free pieces (nerfgrad.api.grpc_base, nerfgrad.serving.eventloop, nerfgrad_client's
channel options), so that the pure-gRPC floors start in well under a second. The plan-* floors
import nerfgrad's servicer (and so torch) when they start serving, and the client side
(bench.harness, tools.testing: torch too) is imported in the functions that drive the floors.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, AsyncIterator, Awaitable, Callable, Iterator, Literal, Sequence

import grpc
import numpy as np
from grpc import aio

# _Messages: the Plan handler's own reader, measured as it is (drain-read)
from nerfgrad.api.grpc_base import _DONE, GrpcConfig, _Messages, server_options
from nerfgrad.serving.eventloop import loop_factory
from nerfgrad_client import AsyncGrpcClient
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.grpc_client import channel_options

SERVICE, METHOD = "nerfgrad.bench.Echo", "Echo"
ECHO = f"/{SERVICE}/{METHOD}"
#: A Plan step's messages are about this size (position, velocity, goal; acceleration, distance, gradient).
MESSAGE_BYTES = 64
#: plan-busy's work per tick (ms): about a real Plan tick's time in the handler on the 2 vCPU VM
#: without AVX-512 (the torch path; bench.grpc_transport's Plan split measures it).
BUSY_MS = 4.0

Options = tuple[tuple[str, Any], ...]
_SERVE: Options = tuple(server_options(GrpcConfig()))
_CLIENT: Options = tuple(channel_options())


@dataclass(frozen=True)
class Floor:
    """One echo server's model, its event loop (sync-hop: the loop it hands messages to) and
    options, and the client's options."""

    name: str
    server: Literal["aio", "sync", "sync-hop", "drain-read", "plan-zero-work", "plan-busy"]
    loop: Literal["asyncio", "serve"]  # serve: nerfgrad serve's (nerfgrad.server.loop_factory: uvloop)
    server_options: Options
    client_options: Options
    what: str


def _both(name: str, option: tuple[str, Any], what: str) -> Floor:
    """aio-serve with ``option`` added on both ends."""
    return Floor(name, "aio", "serve", _SERVE + (option,), _CLIENT + (option,), what)


FLOORS: tuple[Floor, ...] = (
    Floor("aio", "aio", "asyncio", (), (), "grpc.aio, asyncio loop, gRPC's default options (issue 18's echo floor)"),
    Floor("aio-serve", "aio", "serve", _SERVE, _CLIENT,
          "grpc.aio, serve's loop (uvloop), nerfgrad serve's and its client's options"),
    _both("latency", ("grpc.optimization_target", "latency"), "aio-serve + grpc.optimization_target=latency"),
    _both("no-bdp-probe", ("grpc.http2.bdp_probe", 0), "aio-serve + grpc.http2.bdp_probe=0"),
    _both("minimal-stack", ("grpc.minimal_stack", 1), "aio-serve + grpc.minimal_stack=1 (no size or deadline filters)"),
    Floor("sync", "sync", "asyncio", _SERVE, _CLIENT, "grpc.server over a thread pool: a thread per stream"),
    Floor("sync-hop", "sync-hop", "serve", _SERVE, _CLIENT,
          "sync, each message through an event loop in another thread and back"),
    Floor("drain-read", "drain-read", "serve", _SERVE, _CLIENT,
          "aio-serve, each read a task raced against the drain (nerfgrad's Plan handler)"),
    Floor("plan-zero-work", "plan-zero-work", "serve", _SERVE, _CLIENT,
          "aio-serve, the real Plan RPC, handler and client over a data plane that does nothing"),
    Floor("plan-busy", "plan-busy", "serve", _SERVE, _CLIENT,
          "plan-zero-work, each tick busy on the loop for BUSY_MS first (less BUSY_MS in the table)"),
)
BY_NAME = {f.name: f for f in FLOORS}


def _handler(fn: Callable[..., Any]) -> grpc.GenericRpcHandler:
    return grpc.method_handlers_generic_handler(SERVICE, {METHOD: grpc.stream_stream_rpc_method_handler(fn)})


async def _aio_echo(requests: AsyncIterator[bytes], context: Any) -> AsyncIterator[bytes]:
    async for m in requests:
        yield m


async def _drain_read_echo(requests: AsyncIterator[bytes], context: Any) -> AsyncIterator[bytes]:
    messages, never = _Messages(requests), asyncio.get_running_loop().create_future()  # a drain that never comes
    try:
        while (m := await messages.next(until=never)) is not _DONE:
            yield m
    finally:
        messages.close()
        never.cancel()


class _ZeroWorkStream:
    """A Plan stream that answers every tick at once (after ``busy_s`` of busy-waiting on the
    loop) with ``answer`` (nerfgrad.serving.motion.TickAnswer, which :func:`_serve_aio` imports
    and hands in): the data plane's place, with no work."""

    def __init__(self, busy_s: float, answer: Callable[..., Any]) -> None:
        self.seq, self.busy_s, self.answer = 0, busy_s, answer

    async def step(self, tick: Any) -> Any:
        t_end = time.perf_counter() + self.busy_s
        while time.perf_counter() < t_end:
            pass
        self.seq += 1
        return self.answer(seq=self.seq - 1, acceleration=np.zeros(3, np.float32), distance=1.0,
                           gradient=np.zeros(3, np.float32), target=[0.0, 0.0, 0.0])


class _ZeroWorkService:
    """What GeometryServicer.Plan asks of the data plane (``service.motion.stream()``), and no more."""

    def __init__(self, busy_s: float, answer: Callable[..., Any]) -> None:
        self.motion, self.busy_s, self.answer = self, busy_s, answer

    def stream(self) -> _ZeroWorkStream:
        return _ZeroWorkStream(self.busy_s, self.answer)


async def _serve_aio(floor: Floor, address: str) -> None:
    server = aio.server(options=list(floor.server_options))
    if floor.server in ("plan-zero-work", "plan-busy"):
        # only these floors need nerfgrad's servicer (the data plane, torch): imported here, not at the top
        from nerfgrad.api.grpc import GeometryServicer
        from nerfgrad.serving.motion import TickAnswer
        service = _ZeroWorkService(BUSY_MS * 1e-3 if floor.server == "plan-busy" else 0.0, TickAnswer)
        pb_grpc.add_GeometryServicer_to_server(GeometryServicer(service), server)  # type: ignore[arg-type]
    else:
        server.add_generic_rpc_handlers((_handler(_drain_read_echo if floor.server == "drain-read" else _aio_echo),))
    server.add_insecure_port(address)
    await server.start()
    await server.wait_for_termination()


def _serve_sync(floor: Floor, address: str) -> None:
    if floor.server == "sync-hop":
        loop = (loop_factory() or asyncio.new_event_loop)()
        threading.Thread(target=loop.run_forever, daemon=True, name="event-loop").start()

        async def on_loop(m: bytes) -> bytes:
            return m

        def echo(requests: Iterator[bytes], context: Any) -> Iterator[bytes]:
            for m in requests:
                yield asyncio.run_coroutine_threadsafe(on_loop(m), loop).result()
    else:
        def echo(requests: Iterator[bytes], context: Any) -> Iterator[bytes]:
            yield from requests

    server = grpc.server(ThreadPoolExecutor(max_workers=4), options=list(floor.server_options))
    server.add_generic_rpc_handlers((_handler(echo),))
    server.add_insecure_port(address)
    server.start()
    server.wait_for_termination()


def serve_echo(name: str, address: str) -> None:
    """Serve floor ``name`` on ``address`` (host:port) until the process is stopped."""
    floor = BY_NAME[name]
    if floor.server in ("sync", "sync-hop"):
        _serve_sync(floor, address)
    else:
        with asyncio.Runner(loop_factory=loop_factory() if floor.loop == "serve" else None) as runner:
            runner.run(_serve_aio(floor, address))


@contextlib.contextmanager
def echo_servers(names: Sequence[str]) -> Iterator[dict[str, int]]:
    """Each named floor's server in a process of its own, all started at once (then each waited
    for): name -> port. Ready once its port accepts connections; stopped (SIGTERM) when the
    context ends."""
    from bench.harness import ROOT
    from tools.testing import HOST, ServerProcess, free_port

    with contextlib.ExitStack() as stack:
        ports, procs = {}, []
        for name in names:
            port = free_port()
            proc = ServerProcess([sys.executable, "-m", "bench.echo", name, f"{HOST}:{port}"], port, cwd=ROOT,
                                 ready_path=None, ready_timeout=60, stop_timeout=30).start()
            stack.push(proc.__exit__)
            procs.append(proc)
            ports[name] = port
        for proc in procs:
            proc.wait_ready()
        yield ports


def lock_step(call: Any, size: int = MESSAGE_BYTES) -> Callable[[], Awaitable[None]]:
    """One lock-step step on an open echo stream: write a message, read its echo."""
    msg = b"x" * size

    async def step() -> None:
        await call.write(msg)
        await call.read()

    return step


Step = Callable[[], Awaitable[Any]]


def open_stream(floor: Floor, channel: aio.Channel) -> tuple[Step, Step]:
    """A stream on ``floor``'s server over ``channel``: (one lock-step step, close). The Plan
    floor's is the real client's stream, each step the same state (position, velocity)."""
    if floor.server not in ("plan-zero-work", "plan-busy"):
        call = channel.stream_stream(ECHO)()
        return lock_step(call), call.done_writing
    stream = AsyncGrpcClient(channel=channel).open_plan_stream("zero-work", [0.5, 0.5, 0.5])
    x, v = np.array([0.1, -0.2, 0.3]), np.zeros(3)
    return (lambda: stream.step(x, v)), stream.close


async def _floor(port: int, steps: int, keep: list[float] | None = None) -> dict[str, float]:
    """``steps`` timed lock-step round trips on a fresh echo stream (``keep``: their times in
    seconds are appended to it, for a caller that pools rounds)."""
    from bench.harness import atime_calls, percentiles_ms
    from tools.testing import HOST

    async with aio.insecure_channel(f"{HOST}:{port}") as ch:
        call = ch.stream_stream(ECHO)()
        step = lock_step(call)
        for _ in range(50):  # warm-up, outside the wall time
            await step()
        t0 = time.perf_counter()
        ts = await atime_calls(step, steps)
        wall = time.perf_counter() - t0
        await call.done_writing()
    if keep is not None:
        keep.extend(ts)
    return {**percentiles_ms(ts), "n": len(ts), "steps_per_s": steps / wall, "wall_s": wall,
            "message_bytes": MESSAGE_BYTES}


def transport_floor(steps: int) -> dict[str, float]:
    """Issue 18's echo floor (``aio``) alone: ``steps`` lock-step round trips after 50 untimed
    ones; p50/p99 (ms), steps/s."""
    with echo_servers(["aio"]) as ports:
        return asyncio.run(_floor(ports["aio"], steps))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.echo", description=__doc__.splitlines()[0])
    ap.add_argument("floor", choices=sorted(BY_NAME))
    ap.add_argument("address", help="host:port to listen on (echo_servers passes tools.testing.HOST and a free port)")
    a = ap.parse_args(argv)
    serve_echo(a.floor, a.address)
    return 0


if __name__ == "__main__":
    sys.exit(main())
