"""The dynamic micro-batcher: many concurrent callers, one torch call per scene and query kind.

Modelled on Triton's dynamic batcher. Each scene has one :class:`Batcher` with a bounded queue and
one worker thread that owns the engine. The event-loop task that forms batches works like this:

1. Wait for a request. It opens a batch.
2. Add queued requests, in arrival order, while the batch has fewer than ``max_batch_points``
   points (and fewer than ``max_batch_requests`` requests, when set). Requests that are already
   queued join at once: under load, requests pile up while the worker computes and merge with
   no waiting at all. When the queue runs dry the batch waits for more, at most ``max_wait_us``
   after its first request's admission, but only if the previous batch merged several requests
   (callers are arriving concurrently): a lone caller is never held back.
3. Group the batch by (kind, method) and run each group as ONE engine call in the worker thread,
   or on the event loop itself for a batch of a few points (``inline_max_points``; cheaper than
   the thread hop) (occupancy requests carry one radius per point, so requests with different radii merge),
   then hand each caller its own slice of the result. The engine is batch-invariant (see
   :meth:`nerfgrad.engine.Engine._pad`), so a merged answer is bit-for-bit the answer the
   request would have got alone.

A request larger than ``max_batch_points`` runs as a batch of its own (requests are bounded by
:class:`~nerfgrad.validation.Limits` before they get here). At most ``queue_size`` requests are
admitted and not yet answered; beyond that :meth:`Batcher.submit` raises
:class:`~nerfgrad.validation.Overloaded` at once (HTTP 503 with Retry-After), so memory stays
bounded under any load. ``BatchConfig.unbatched()`` turns merging off (one request per engine
call, through the same queue and thread) for benchmarks. A cancelled request (a client that went
away) is dropped before it is computed.
"""

from __future__ import annotations

import asyncio
import collections
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, Callable, Literal, TypeVar

import numpy as np
import torch

from nerfgrad.serving import metrics
from nerfgrad.engine import Engine
from nerfgrad.settings import check, setting
from nerfgrad.validation import Overloaded

T = TypeVar("T")
Kind = Literal["occupancy", "esdf", "gradient"]
KINDS: tuple[Kind, ...] = ("occupancy", "esdf", "gradient")


@dataclass(frozen=True)
class BatchConfig:
    """Batching knobs for every scene of a server (each field's help says what it does).

    threads is 1 by default: on a small shared machine a second thread mostly waits for a core
    (and the event loop needs one); raise it for throughput on large batches.

    inline_max_points: why run a lone caller's small batch on the event loop? A single point costs
    the engine ~1 ms, and handing it to a thread and back costs about as much again here (the
    hop's wake-ups, and torch ops run slower in a freshly woken thread), while the loop is blocked
    for no longer than that. "Lone": the previous batch held one request and this one arrived at
    least ``inline_idle_us`` after it was answered. Under concurrent load requests arrive while a
    batch computes, and the loop must stay free to admit them so they merge (gRPC delivers calls
    to the loop only while it runs), so such batches, and every bigger batch, go to the worker
    thread.

    spin_us costs up to a core while callers come back within spin_us of their last answer, and
    lowers the latency of each of their calls (see :class:`Spinner`).
    """

    max_batch_points: int = setting(65536, min=1, unit="points",
                                    help="the most points one engine call takes from merged requests")
    max_wait_us: int = setting(200, min=0, unit="µs",
                               help="how long a batch waits for more requests after its first was admitted, "
                                    "only while callers arrive concurrently (the previous batch merged several)")
    queue_size: int = setting(1024, min=1, unit="requests",
                              help="requests admitted per scene and not yet answered; beyond that 503 / UNAVAILABLE")
    max_batch_requests: int = setting(0, min=0,
                                      help="the most requests merged into one engine call "
                                           "(0: no limit, 1: batching off)")
    threads: int | None = setting(1, min=1, help="torch intra-op threads of each scene's worker thread "
                                                 "(none: torch's default, one per core)")
    retry_after_s: int = setting(1, min=0, unit="s", help="the Retry-After an overloaded scene tells callers")
    compiled: bool = setting(True, help="answer batches of up to 64 points with the compiled kernel "
                                        "(nerfgrad.compiled: within a stated bound of torch, several times faster); "
                                        "--no-compiled: the torch path for every batch (for comparisons)")
    inline_max_points: int = setting(64, min=0, unit="points",
                                     help="a lone caller's batch of at most this many points runs on the event loop "
                                          "instead of the worker thread, saving the thread hop (0: never)")
    inline_idle_us: int = setting(100, min=0, unit="µs",
                                  help="a caller counts as lone for --inline-max-points when its request arrives at "
                                       "least this long after the previous (single-request) batch was answered")
    spin_us: int = setting(2000, min=0, unit="µs",
                           help="after each answer the event loop polls without sleeping for this long, so a caller "
                                "that comes straight back is answered sooner, at the cost of a busy core meanwhile "
                                "(0: sleep at once)")

    def __post_init__(self) -> None:
        check(self)

    def unbatched(self) -> "BatchConfig":
        """The same config with merging off: every request is its own engine call."""
        return replace(self, max_wait_us=0, max_batch_requests=1)


#: A spin round shorter than this handled nothing but the poll itself (a request takes longer).
_EMPTY_ROUND_S = 20e-6


class Spinner:
    """Keeps an event loop busy-polling for a while after each answer, so that a caller who comes
    straight back finds the core awake.

    Why: on this kind of machine (a small VM) a thread that sleeps, even for 0.1 ms, comes back to
    a core whose caches and branch predictors something else has used: the engine call right after
    such a sleep takes about 1.7x its back-to-back time, while busy-waiting instead costs nothing
    (bench/wakeup.py), and an idle event loop sleeps in epoll between every two requests of a
    single caller. Spinning
    is the answer low-latency runtimes give (OpenMP's active wait policy, ONNX Runtime's spinning
    thread pool, busy-polling network stacks); here it is bounded: ``spin_us`` after the last
    answer, then the loop sleeps as before, so an idle server costs nothing.

    One spinner per event loop, shared by the loop's batchers. It must not spin while another
    thread runs Python: the spinning loop holds the GIL, and the thread would wait for it at
    every torch op (a server-side rollout ran 30-55% slower per step). So whatever hands work
    to a thread goes through :meth:`in_thread`, which holds the spinner meanwhile: the batchers'
    engine calls, and (through :meth:`nerfgrad.serving.dataplane.GeometryService.in_thread`) rollouts
    and path planning. Giving the GIL away each round instead (``time.sleep(0)``) made single requests
    slower than no spinning at all: a system call per round. Every method is called from the
    loop's own thread (no locks needed).
    """

    def __init__(self, spin_us: int) -> None:
        self.spin_s = spin_us * 1e-6
        self._until = 0.0
        self._held = 0
        self._event: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._users = 0
        self.rounds = 0  # loop rounds spun so far: for tests and benchmarks

    @property
    def held(self) -> bool:
        return self._held > 0

    async def start(self) -> None:
        """Start spinning on the running loop (once; every batcher that shares it calls this)."""
        self._users += 1
        if self._task is None and self.spin_s > 0:
            self._event = asyncio.Event()
            self._task = asyncio.create_task(self._run(), name="spinner")

    async def stop(self) -> None:
        self._users -= 1
        if self._users <= 0 and self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    def poke(self) -> None:
        """A caller was answered: keep polling for spin_us from now."""
        self._until = time.perf_counter() + self.spin_s
        if self._event is not None:
            self._event.set()

    async def in_thread(self, fn: Callable[..., T], *args: Any, executor: Executor | None = None) -> T:
        """``fn(*args)`` in a worker thread (``executor``'s, else asyncio's default one), with no
        spinning until it returns."""
        self._held += 1
        try:
            if executor is None:
                return await asyncio.to_thread(fn, *args)
            return await asyncio.get_running_loop().run_in_executor(executor, fn, *args)
        finally:
            self._held -= 1
            if self._event is not None:
                self._event.set()

    async def _run(self) -> None:
        assert self._event is not None
        idle = 0.0  # seconds of empty rounds not yet counted in metrics.SPIN_SECONDS
        while True:
            if self._held == 0 and time.perf_counter() < self._until:
                self.rounds += 1
                t0 = time.perf_counter()
                await asyncio.sleep(0)  # one loop round: sockets are polled with a zero timeout
                dt = time.perf_counter() - t0
                if dt < _EMPTY_ROUND_S:  # nothing else ran in it: pure spinning
                    idle += dt
                    if idle > 0.01:
                        metrics.SPIN_SECONDS.inc(idle)
                        idle = 0.0
            else:
                if idle:
                    metrics.SPIN_SECONDS.inc(idle)
                    idle = 0.0
                self._event.clear()
                await self._event.wait()


@dataclass(eq=False)
class _Item:
    kind: Kind
    method: str | None
    points: np.ndarray  # (n, 3) float32, validated
    radii: np.ndarray | None  # (n,) float32 for occupancy
    future: asyncio.Future
    t_admit: float

    @property
    def n(self) -> int:
        return self.points.shape[0]


class Batcher:
    """Merges concurrent requests for one scene. Create, ``await start()``, submit, ``await stop()``."""

    def __init__(self, engine: Engine, config: BatchConfig = BatchConfig(), spinner: Spinner | None = None) -> None:
        """``spinner``: the loop's :class:`Spinner` when several batchers share a loop (the
        service's); by default the batcher makes its own from ``config.spin_us``."""
        self.engine = engine
        self.config = config
        self.spinner = spinner if spinner is not None else Spinner(config.spin_us)
        self.scene = engine.scene.name
        self.engine_calls = 0  # plain counters for tests and benchmarks; Prometheus has the rest
        self.requests_done = 0
        self._queue: collections.deque[_Item] = collections.deque()
        self._pending = 0
        self._last_merged = 1  # requests in the previous batch: >1 means callers arrive concurrently
        # when the previous batch was answered (see BatchConfig.inline_max_points). time.perf_counter
        # throughout, not loop.time(): uvloop's clock ticks in whole milliseconds, which made
        # sub-millisecond gaps read 0 (lone callers then took the thread hop) and mistimed max_wait_us
        self._t_answered = -1.0
        self._wake = asyncio.Event()
        self._closing = False
        self._task: asyncio.Task | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        # labelled metric children, looked up once (a labels() call per observation costs µs)
        self._m_delay = metrics.QUEUE_DELAY.labels(self.scene)
        self._m_depth = metrics.QUEUE_DEPTH.labels(self.scene)
        self._m_rejected = metrics.REJECTED.labels(self.scene)
        self._m_kind = {k: (metrics.ENGINE_SECONDS.labels(self.scene, k), metrics.BATCH_POINTS.labels(self.scene, k),
                            metrics.BATCH_REQUESTS.labels(self.scene, k)) for k in KINDS}

    # --- lifecycle -------------------------------------------------------------------------

    async def start(self, warm_up: bool = True) -> None:
        if self._task is not None:
            return
        self._loop = asyncio.get_running_loop()
        threads = self.config.threads
        self._executor = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=f"engine-{self.scene}",
            initializer=(lambda: torch.set_num_threads(threads)) if threads else None)
        if warm_up:
            await self._loop.run_in_executor(self._executor, self.engine.warm_up)
        await self.spinner.start()
        self._task = asyncio.create_task(self._run(), name=f"batcher-{self.scene}")

    async def stop(self) -> None:
        """Stop admitting, answer everything already admitted, then release the worker thread."""
        self._closing = True
        self._wake.set()
        if self._task is not None:
            await self._task
            self._task = None
            await self.spinner.stop()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    @property
    def pending(self) -> int:
        """Requests admitted and not yet answered."""
        return self._pending

    def lone(self) -> bool:
        """Whether a request submitted now would be computed alone on the event loop: nothing
        admitted and unanswered, the previous batch a single request, and at least
        ``inline_idle_us`` since it was answered (see BatchConfig.inline_max_points). A caller
        that computes such a request itself (nerfgrad.serving.motion's fused Plan tick) then
        calls :meth:`answered_inline`."""
        cfg = self.config
        return (self._task is not None and not self._closing and self._pending == 0 and not self._queue
                and self._last_merged == 1 and cfg.inline_max_points >= 1
                and time.perf_counter() - self._t_answered >= cfg.inline_idle_us * 1e-6)

    def answered_inline(self, seconds: float | None = None, kind: Kind = "gradient", points: int = 1) -> None:
        """Count one request answered outside the queue (see :meth:`lone`), as an inline batch of
        one request; ``seconds``: its engine call's time, observed as every engine call's is
        (``nerfgrad_engine_seconds``), so the metrics still split a step that took this path."""
        if seconds is not None:
            m_seconds, m_points, m_requests = self._m_kind[kind]
            m_seconds.observe(seconds)
            m_points.observe(points)
            m_requests.observe(1)
        self.engine_calls += 1
        self.requests_done += 1
        self._t_answered = time.perf_counter()
        self.spinner.poke()

    # --- submission ------------------------------------------------------------------------

    def submit(self, kind: Kind, points: np.ndarray, *, radii: np.ndarray | None = None,
               method: str | None = None) -> asyncio.Future:
        """Admit one validated request; returns a future of its result tuple.

        Raises Overloaded when the queue is full or the batcher is stopping.
        """
        if self._task is None or self._closing:
            raise Overloaded(f"scene '{self.scene}' is not accepting requests (starting or shutting down)",
                             retry_after_s=self.config.retry_after_s)
        if self._pending >= self.config.queue_size:
            self._m_rejected.inc()
            raise Overloaded(f"scene '{self.scene}' has {self._pending} requests queued (limit "
                             f"{self.config.queue_size}); retry later", retry_after_s=self.config.retry_after_s)
        assert self._loop is not None
        fut = self._loop.create_future()
        self._queue.append(_Item(kind, method, points, radii, fut, time.perf_counter()))
        self._pending += 1
        self._m_depth.set(self._pending)
        self._wake.set()
        return fut

    async def occupancy(self, points: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """P(obstacle within radii[i] of points[i]), (N,) float32."""
        (p,) = await self.submit("occupancy", points, radii=radii)
        return p

    async def esdf(self, points: np.ndarray, method: str | None = None) -> np.ndarray:
        """Distance (N,) float32, world units."""
        (d,) = await self.submit("esdf", points, method=method)
        return d

    async def gradient(self, points: np.ndarray, method: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,), gradient (N,3)) float32; the gradient points away from obstacles."""
        d, g = await self.submit("gradient", points, method=method)
        return d, g

    # --- the batching loop -----------------------------------------------------------------

    async def _next_batch(self) -> list[_Item] | None:
        assert self._loop is not None
        while not self._queue:
            if self._closing:
                return None
            self._wake.clear()
            await self._wake.wait()
        cfg = self.config
        first = self._queue.popleft()
        batch, npts = [first], first.n
        deadline = first.t_admit + (cfg.max_wait_us * 1e-6 if self._last_merged > 1 else 0.0)
        while (cfg.max_batch_requests == 0 or len(batch) < cfg.max_batch_requests) and npts < cfg.max_batch_points:
            if self._queue:
                if npts + self._queue[0].n > cfg.max_batch_points:
                    break
                item = self._queue.popleft()
                batch.append(item)
                npts += item.n
                continue
            remaining = deadline - time.perf_counter()
            if remaining <= 0 or self._closing:
                break
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), remaining)
            except TimeoutError:
                break
        self._last_merged = len(batch)
        return batch

    async def _run(self) -> None:
        assert self._loop is not None
        while True:
            prev_merged = self._last_merged
            batch = await self._next_batch()
            if batch is None:
                return
            live = [it for it in batch if not it.future.done()]  # drop callers that went away
            self._pending -= len(batch) - len(live)
            if live:
                t0 = time.perf_counter()
                for it in live:
                    self._m_delay.observe(t0 - it.t_admit)
                cfg = self.config
                lone = (len(batch) == 1 and prev_merged == 1
                        and live[0].t_admit - self._t_answered >= cfg.inline_idle_us * 1e-6)
                if lone and live[0].n <= cfg.inline_max_points:
                    results = self._compute(live)  # cheaper than the thread hop (see BatchConfig)
                else:
                    results = await self.spinner.in_thread(self._compute, live, executor=self._executor)
                for it, res in zip(live, results):
                    if it.future.done():
                        continue
                    if isinstance(res, BaseException):
                        it.future.set_exception(res)
                    else:
                        it.future.set_result(res)
                self._pending -= len(live)
                self.requests_done += len(live)
                self._t_answered = time.perf_counter()
                self.spinner.poke()
            self._m_depth.set(self._pending)

    def _compute(self, items: list[_Item]) -> list[tuple[np.ndarray, ...] | BaseException]:
        """Worker thread: one engine call per (kind, method) group, results split per request."""
        groups: dict[tuple[str, str | None], list[int]] = {}
        for i, it in enumerate(items):
            groups.setdefault((it.kind, it.method), []).append(i)
        results: list[tuple[np.ndarray, ...] | BaseException] = [None] * len(items)  # type: ignore[list-item]
        for (kind, method), idx in groups.items():
            members = [items[i] for i in idx]
            try:
                pts = members[0].points if len(members) == 1 else np.concatenate([m.points for m in members])
                t0 = time.perf_counter()
                if kind == "occupancy":
                    radii = members[0].radii if len(members) == 1 else np.concatenate([m.radii for m in members])
                    out: tuple[np.ndarray, ...] = (self.engine.occupancy(pts, radii).numpy(),)
                elif kind == "esdf":
                    out = (self.engine.esdf(pts, method).numpy(),)
                else:
                    d, g = self.engine.gradient(pts, method)
                    out = (d.numpy(), g.numpy())
                self.engine_calls += 1
                m_seconds, m_points, m_requests = self._m_kind[kind]
                m_seconds.observe(time.perf_counter() - t0)
                m_points.observe(len(pts))
                m_requests.observe(len(members))
                a = 0
                for i, m in zip(idx, members):
                    results[i] = tuple(o[a:a + m.n] for o in out)
                    a += m.n
            except Exception as e:  # noqa: BLE001 - handed to each caller of this group
                for i in idx:
                    results[i] = e
        return results
