"""A client-side distance cache that proves states and motions free from answers it already holds.

Why: a sampling-based planner (RRT*, PRM) checks tens of thousands of states and motions a second,
one at a time; asked one by one over the network, the service would hold it to a few hundred. The
served distance d changes at most L times as fast as the position (|d(x) - d(y)| <= L |x - y|, L
the scene's measured Lipschitz bound, ``SceneInfo.lipschitz``), so each answer d(c) the cache
holds bounds the distance everywhere near c:

    d(c) - L |x - c|  <=  d(x)  <=  d(c) + L |x - c|

**The safety rule.** The cache answers "free" (d > margin) only where a lower bound proves it, and
"occupied" only where an upper bound or the server's own answer does; everything else it asks the
server, in one batched request per call. A motion a -> b is free when balls on which a lower bound
exceeds the margin cover the whole segment (sphere tracing: from a point p with lower bound l > margin,
every point nearer than (l - margin) / L is free), so a motion that grazes an obstacle between its
ends is refused even when both ends are far from it. The rule is exact given the server's distance
and its bound L; where the cache cannot prove a motion free within ``max_rounds`` requests, it
answers "not free" (never the other way round).

What it holds, and bounds on it:
- every answer (point, distance), in a spatial hash of cells of the lower-bound grid's size,
  at most ``max_entries`` (the oldest half is dropped when full; about 200 bytes an entry);
- a grid over the scene's box (``grid`` cells along its longest edge, float32) holding, per cell,
  the best lower bound proven for every point of the cell, so that most checks cost one look-up.

It is tied to the scene's version: every answer the server sends names the version that computed
it (``esdf_versioned``), and one of another version empties the cache and restarts the call, so an
answer is never mixed with answers of another version. It is thread-safe (one lock around its
tables; requests are made outside it).

Units: world units for points, margins and distances, as the service's.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any, Callable, Generator, Union

import numpy as np

from .errors import InvalidArgumentError, NerfgradError
from .grpc_client import AsyncGrpcClient, GrpcClient
from .http_client import AsyncClient, Client
from .types import SceneInfo, VersionedDistance

SyncClient = Union[Client, GrpcClient]
AnyAsyncClient = Union[AsyncClient, AsyncGrpcClient]

#: Default cells of the lower-bound grid along the scene box's longest edge.
GRID = 96
#: Default most answers held.
MAX_ENTRIES = 200_000
#: Default most requests one motion check may make before it gives up and answers "not free".
MAX_ROUNDS = 8
#: Points asked per undecided motion per request: the first undecided point and the next ones, at
#: most half a grid cell apart, so that most motions are settled by one request (its cost is the
#: round trip, hardly the points).
LOOKAHEAD = 32
#: A sphere-tracing step shorter than this many grid cells asks the server instead (a trace that
#: grazes a surface would otherwise crawl), and one trace takes at most MAX_TRACE_STEPS steps.
MIN_STEP = 0.05
MAX_TRACE_STEPS = 512
#: The most times one call restarts because the scene's version changed under it.
MAX_RESTARTS = 3
#: The most points a prefetch lattice may have along one axis.
MAX_PREFETCH = 256

Decision = Union[bool, None]
Ask = np.ndarray  # (K, 3) points to ask; the driver sends back their distances (K,)


class SceneVersionChanged(NerfgradError):
    """The scene's version changed more than MAX_RESTARTS times during one call."""


@dataclass
class CacheStats:
    """Counters since the cache was made (``DistanceCache.stats``)."""

    states: int = 0           # points checked (is_free, clearance_lower_bound)
    motions: int = 0          # motions checked
    decided: int = 0          # states and motions settled without a request
    asked_points: int = 0     # points sent to the server
    requests: int = 0         # requests made (prefetch and scene info included)
    clears: int = 0           # times a new scene version emptied the cache


class _Store:
    """The tables: answers in a spatial hash, and the lower-bound grid. Pure computation, no I/O."""

    def __init__(self, info: SceneInfo, lipschitz: float, grid: int, max_entries: int) -> None:
        self.L = float(lipschitz)
        self.lo = tuple(float(v) for v in info.bounds_min)
        extent = np.asarray(info.bounds_max, dtype=np.float64) - np.asarray(self.lo)
        self.h = float(extent.max()) / grid
        self.shape = tuple(int(v) for v in np.maximum(1, np.ceil(extent / self.h - 1e-9)).astype(int))
        self.max_entries = max_entries
        #: the most of an answer the grid uses: the served distance saturates at the radius range's
        #: top inside the box, and larger answers (outside it) would touch the whole grid each
        self.cap = float(info.radius_range[1])
        self.lock = threading.RLock()
        self.version = info.version
        self.clear()

    def clear(self) -> None:
        self.lb = np.full(self.shape, -np.inf, dtype=np.float32)
        self.entries: list[tuple[float, float, float, float]] = []  # (x, y, z, d), oldest first
        self.cells: dict[tuple[int, int, int], list[tuple[float, float, float, float]]] = {}

    # --- insertion --------------------------------------------------------------------------

    def insert(self, pts: np.ndarray, d: np.ndarray) -> None:
        with self.lock:
            if len(self.entries) + len(pts) > self.max_entries:
                self._compact(len(pts))
            h, cells = self.h, self.cells
            for p, v in zip(pts.tolist(), np.asarray(d, dtype=np.float64).tolist()):
                e = (p[0], p[1], p[2], v)
                self.entries.append(e)
                cells.setdefault((math.floor(p[0] / h), math.floor(p[1] / h), math.floor(p[2] / h)), []).append(e)
                self._raise_grid(np.asarray(p), v)

    def _compact(self, incoming: int) -> None:
        """Drop the oldest answers so that ``incoming`` more fit in half the capacity: memory stays
        bounded. The grid keeps what they proved (it is still true of this version)."""
        keep = max(0, min(len(self.entries), self.max_entries // 2 - incoming))
        self.entries = self.entries[len(self.entries) - keep:] if keep else []
        h = self.h
        self.cells = {}
        for e in self.entries:
            self.cells.setdefault((math.floor(e[0] / h), math.floor(e[1] / h), math.floor(e[2] / h)), []).append(e)

    def _raise_grid(self, p: np.ndarray, d: float) -> None:
        """lb[cell] = max(lb[cell], d - L * (distance from p to the cell's farthest corner)) for the
        grid cells near p where that is positive: a bound true at every point of the cell."""
        d = min(d, self.cap)  # a weaker bound, still true: beyond the radius range it only grows the block
        if d <= 0.0:
            return
        reach = d / self.L
        rel = (p - self.lo) / self.h
        i0 = np.maximum(0, np.floor(rel - reach / self.h).astype(int))
        i1 = np.minimum(np.array(self.shape), np.floor(rel + reach / self.h).astype(int) + 1)
        if np.any(i1 <= i0):
            return
        axes = []
        for k in range(3):
            idx = np.arange(i0[k], i1[k])
            lo_k, hi_k = self.lo[k] + idx * self.h, self.lo[k] + (idx + 1) * self.h
            axes.append(np.maximum(np.abs(p[k] - lo_k), np.abs(p[k] - hi_k)) ** 2)
        far = np.sqrt(axes[0][:, None, None] + axes[1][None, :, None] + axes[2][None, None, :])
        block = self.lb[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        np.maximum(block, (d - self.L * far).astype(np.float32), out=block)

    # --- bounds -----------------------------------------------------------------------------

    def bounds(self, x: float, y: float, z: float) -> tuple[float, float]:
        """(lower, upper) bounds on d at (x, y, z) from everything held (-inf, inf if nothing)."""
        with self.lock:  # one consistent view: a new version's clear cannot land half-way through
            return self._bounds(x, y, z)

    def _bounds(self, x: float, y: float, z: float) -> tuple[float, float]:
        L, h = self.L, self.h
        lower, upper = self.grid_bound(x, y, z), math.inf
        ci, cj, ck = math.floor(x / h), math.floor(y / h), math.floor(z / h)
        cells = self.cells
        for a in (ci - 1, ci, ci + 1):
            for b in (cj - 1, cj, cj + 1):
                for c in (ck - 1, ck, ck + 1):
                    members = cells.get((a, b, c))
                    if not members:
                        continue
                    for px, py, pz, v in members:
                        r = L * math.sqrt((x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2)
                        if v - r > lower:
                            lower = v - r
                        if v + r < upper:
                            upper = v + r
        return lower, upper

    def grid_bound(self, x: float, y: float, z: float) -> float:
        """The grid's lower bound at (x, y, z): one look-up, the common case's whole cost."""
        h, lo, shape = self.h, self.lo, self.shape
        gi, gj, gk = (x - lo[0]) / h, (y - lo[1]) / h, (z - lo[2]) / h
        if 0 <= gi < shape[0] and 0 <= gj < shape[1] and 0 <= gk < shape[2]:
            return float(self.lb[int(gi), int(gj), int(gk)])
        return -math.inf

    def decide(self, x: float, y: float, z: float, margin: float) -> Decision:
        """True: proven free (d > margin); False: proven occupied; None: the server must say."""
        if self.grid_bound(x, y, z) > margin:
            return True
        lower, upper = self.bounds(x, y, z)
        if lower > margin:
            return True
        if upper <= margin:
            return False
        return None

    def trace(self, a: np.ndarray, b: np.ndarray, t: float, margin: float) -> tuple[Decision, float]:
        """Sphere-trace a -> b from parameter length ``t``: (True, len) when the rest is proven free,
        (False, t) when the point at t is proven occupied, (None, t) at the first point that is
        neither (the server must be asked there)."""
        ab = b - a
        length = math.sqrt(float(ab @ ab))
        u = ab / length if length > 0 else ab
        min_step = MIN_STEP * self.h
        for _ in range(MAX_TRACE_STEPS):
            p = a + u * min(t, length)
            x, y, z = float(p[0]), float(p[1]), float(p[2])
            lower, upper = self.grid_bound(x, y, z), math.inf
            if lower <= margin:
                lower, upper = self.bounds(x, y, z)
            if lower > margin:
                step = (lower - margin) / self.L  # every point nearer than this to p is free
                if t + step > length:
                    return True, length
                if step >= min_step:
                    t += step
                    continue
                lower, upper = self.bounds(x, y, z)  # the grid's bound crawls: try the answers near p
                step = (lower - margin) / self.L
                if t + step > length:
                    return True, length
                if step >= min_step:
                    t += step
                    continue
                return None, t  # grazing: only the server's answer here can move on
            return (False if upper <= margin else None), t
        return None, t


def _as_points(points: Any, name: str = "points") -> tuple[np.ndarray, bool]:
    a = np.asarray(points, dtype=np.float64)
    single = a.shape == (3,)
    a = a.reshape(1, 3) if single else a
    if a.ndim != 2 or a.shape[1] != 3:
        raise InvalidArgumentError(f"{name} must have shape (3,) or (N, 3), got {np.shape(points)}", status="client")
    if not np.isfinite(a).all():
        raise InvalidArgumentError(f"{name} must be finite", status="client")
    return a, single


def _margin(margin: float) -> float:
    m = float(margin)
    if not math.isfinite(m) or m < 0:
        raise InvalidArgumentError(f"margin must be a finite number >= 0 (world units), got {margin!r}",
                                   status="client")
    return m


# --- the computations, as generators that yield the points they need asked (sans I/O) ----------

Job = Generator[Ask, np.ndarray, Any]


def _states_job(store: _Store, pts: np.ndarray, margin: float, stats: CacheStats) -> Job:
    out = np.zeros(len(pts), dtype=bool)
    todo = []
    for i, p in enumerate(pts):
        r = store.decide(float(p[0]), float(p[1]), float(p[2]), margin)
        if r is None:
            todo.append(i)
        else:
            out[i] = r
    stats.states += len(pts)
    stats.decided += len(pts) - len(todo)
    if todo:
        d = yield pts[todo]
        out[todo] = d > margin
    return out


def _lower_bound_job(store: _Store, pts: np.ndarray, ask_below: float | None, stats: CacheStats) -> Job:
    out = np.array([store.bounds(float(p[0]), float(p[1]), float(p[2]))[0] for p in pts])
    stats.states += len(pts)
    todo = np.flatnonzero(out < ask_below) if ask_below is not None else np.zeros(0, dtype=int)
    stats.decided += len(pts) - len(todo)
    if len(todo):
        out[todo] = yield pts[todo]
    return out


def _motions_job(store: _Store, a: np.ndarray, b: np.ndarray, margin: float, max_rounds: int,
                 stats: CacheStats) -> Job:
    n = len(a)
    out = np.zeros(n, dtype=bool)
    t = np.zeros(n)
    live = list(range(n))
    stats.motions += n
    for round_ in range(max_rounds + 1):
        asks: list[np.ndarray] = []
        owners: list[int] = []
        still = []
        for i in live:
            r, t[i] = store.trace(a[i], b[i], t[i], margin)
            if r is not None:
                out[i] = r
                continue
            still.append(i)
            ab = b[i] - a[i]
            length = float(np.linalg.norm(ab))
            u = ab / length if length > 0 else ab
            rest = length - t[i]  # ask the rest of the segment, at most half a cell apart
            ts = t[i] + (np.linspace(0.0, rest, LOOKAHEAD) if rest <= 0.5 * store.h * (LOOKAHEAD - 1)
                         else 0.5 * store.h * np.arange(LOOKAHEAD))
            asks.append(a[i] + ts[:, None] * u)
            owners.append(i)
        if round_ == 0:
            stats.decided += n - len(still)
        live = still
        if not live or round_ == max_rounds:
            break  # the undecided rest stays False: not proven free
        d = yield np.concatenate(asks)
        for i, v in zip(owners, d.reshape(len(owners), LOOKAHEAD).min(axis=1)):
            if v <= margin:  # the server itself calls a point of the segment occupied
                out[i] = False
                live.remove(i)
    return out


def _lattice(lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    axes = [np.linspace(lo[k], hi[k], n) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


class _Base:
    """What the sync and async caches share: arguments, the store, the version rule."""

    def __init__(self, scene: str, info: SceneInfo, lipschitz: float | None, grid: int, max_entries: int,
                 max_rounds: int) -> None:
        L = info.lipschitz if lipschitz is None else float(lipschitz)
        if L is None:
            raise InvalidArgumentError(
                f"scene '{scene}' declares no Lipschitz bound (SceneInfo.lipschitz); measure one with "
                "'nerfgrad eval-lipschitz NAME --write' on the server, or pass lipschitz= yourself", status="client")
        if not math.isfinite(L) or L < 1.0:
            raise InvalidArgumentError(f"lipschitz must be a finite number >= 1, got {L!r}", status="client")
        if not 4 <= grid <= 512:
            raise InvalidArgumentError(f"grid must be in [4, 512] cells, got {grid}", status="client")
        if max_entries < 2 * LOOKAHEAD:
            raise InvalidArgumentError(f"max_entries must be at least {2 * LOOKAHEAD}", status="client")
        self.scene = scene
        self.info = info
        self.max_rounds = int(max_rounds)
        self.max_points = info.max_points or 100_000
        self._store = _Store(info, L, grid, max_entries)
        self.stats = CacheStats()

    @property
    def lipschitz(self) -> float:
        return self._store.L

    @property
    def version(self) -> str:
        """The scene version every answer held belongs to."""
        return self._store.version

    def _accept(self, pts: np.ndarray, answers: list[VersionedDistance]) -> np.ndarray:
        """Insert answers of the cache's version; on another version, empty the cache, hold the new
        answers, and raise _Restart so the call is redone against them alone."""
        d = np.concatenate([np.asarray(r.distance, dtype=np.float64) for r in answers])
        versions = {r.scene_version for r in answers}
        self.stats.asked_points += len(pts)
        self.stats.requests += len(answers)
        store = self._store
        with store.lock:
            if versions != {store.version}:
                store.clear()
                self.stats.clears += 1
                store.version = answers[-1].scene_version
                if len(versions) == 1:
                    store.insert(pts, d)
                raise _Restart
            store.insert(pts, d)
        return d

    def _sync(self, info: SceneInfo) -> bool:
        with self._store.lock:
            if info.version == self._store.version:
                return False
            self._store.clear()
            self._store.version = info.version
            self.stats.clears += 1
            return True

    def clear(self) -> None:
        """Forget every answer (the version stays)."""
        with self._store.lock:
            self._store.clear()

    @property
    def entries(self) -> int:
        """Answers held now (at most max_entries)."""
        return len(self._store.entries)

    def _chunks(self, pts: np.ndarray) -> list[np.ndarray]:
        return [pts[i:i + self.max_points] for i in range(0, len(pts), self.max_points)]

    def _prefetch_points(self, lo: Any, hi: Any, n: int) -> np.ndarray:
        if not 2 <= n <= MAX_PREFETCH:
            raise InvalidArgumentError(f"n must be in [2, {MAX_PREFETCH}] points per axis, got {n}", status="client")
        lo_ = np.asarray(self.info.bounds_min if lo is None else lo, dtype=np.float64).reshape(3)
        hi_ = np.asarray(self.info.bounds_max if hi is None else hi, dtype=np.float64).reshape(3)
        if not (np.isfinite(lo_).all() and np.isfinite(hi_).all() and (lo_ < hi_).all()):
            raise InvalidArgumentError(f"prefetch box needs finite lo < hi, got {lo_} and {hi_}", status="client")
        return _lattice(lo_, hi_, n)


class _Restart(Exception):
    """The scene's version changed under a call: redo it."""


class DistanceCache(_Base):
    """The cache over a blocking client (:class:`Client` or :class:`GrpcClient`); see the module doc.

        cache = DistanceCache(GrpcClient("127.0.0.1:50051"), "lego")
        cache.prefetch()                                 # one binary request: a lattice over the box
        cache.is_free(points, margin=0.02)               # (N,) bool
        cache.motion_free(a, b, margin=0.02)             # (N,) bool: every point of each segment
    """

    def __init__(self, client: SyncClient, scene: str, *, lipschitz: float | None = None, grid: int = GRID,
                 max_entries: int = MAX_ENTRIES, max_rounds: int = MAX_ROUNDS, info: SceneInfo | None = None) -> None:
        self.client = client
        super().__init__(scene, info or client.scene(scene), lipschitz, grid, max_entries, max_rounds)
        self.stats.requests += info is None

    def _run(self, make: Callable[[], Job]) -> Any:
        for _ in range(MAX_RESTARTS + 1):
            job = make()
            try:
                pts = next(job)
                while True:
                    answers = [self.client.esdf_versioned(self.scene, c) for c in self._chunks(pts)]
                    pts = job.send(self._accept(pts, answers))
            except StopIteration as done:
                return done.value
            except _Restart:
                continue
        raise SceneVersionChanged(f"scene '{self.scene}' changed version {MAX_RESTARTS + 1} times during one call",
                                  status="client")

    def is_free(self, points: Any, margin: float) -> Any:
        """Whether d > margin at each point: (N,) bool, or a bool for one (3,) point."""
        pts, single = _as_points(points)
        m = _margin(margin)
        out = self._run(lambda: _states_job(self._store, pts, m, self.stats))
        return bool(out[0]) if single else out

    def clearance_lower_bound(self, points: Any, *, ask_below: float | None = None) -> Any:
        """A proven lower bound on d at each point (-inf where nothing is known), from what is held;
        points whose bound is below ``ask_below`` are asked, and get the server's distance."""
        pts, single = _as_points(points)
        out = self._run(lambda: _lower_bound_job(self._store, pts, ask_below, self.stats))
        return float(out[0]) if single else out

    def motion_free(self, a: Any, b: Any, margin: float) -> Any:
        """Whether d > margin at every point of each segment a -> b: (N,) bool, or a bool."""
        pa, single = _as_points(a, "a")
        pb, _ = _as_points(b, "b")
        if pa.shape != pb.shape:
            raise InvalidArgumentError(f"a and b must have the same shape, got {pa.shape} and {pb.shape}",
                                       status="client")
        m = _margin(margin)
        out = self._run(lambda: _motions_job(self._store, pa, pb, m, self.max_rounds, self.stats))
        return bool(out[0]) if single else out

    def prefetch(self, lo: Any = None, hi: Any = None, n: int = 32) -> int:
        """Ask an n x n x n lattice over the box lo..hi (default the scene's bounds) in as few
        requests as the server's max_points allows (one, up to n = 46 on a default server), binary
        on both transports. Returns the points asked."""
        pts = self._prefetch_points(lo, hi, n)

        def job() -> Job:
            yield pts
        self._run(job)
        return len(pts)

    def sync(self) -> bool:
        """Ask the scene's metadata; if its version changed, empty the cache. True if it changed."""
        info = self.client.scene(self.scene)
        self.stats.requests += 1
        return self._sync(info)


class AsyncDistanceCache(_Base):
    """The twin of :class:`DistanceCache` over :class:`AsyncClient` or :class:`AsyncGrpcClient`.
    Build it with ``await AsyncDistanceCache.create(client, scene)``; the methods are coroutines."""

    def __init__(self, client: AnyAsyncClient, scene: str, info: SceneInfo, *, lipschitz: float | None = None,
                 grid: int = GRID, max_entries: int = MAX_ENTRIES, max_rounds: int = MAX_ROUNDS) -> None:
        self.client = client
        super().__init__(scene, info, lipschitz, grid, max_entries, max_rounds)

    @classmethod
    async def create(cls, client: AnyAsyncClient, scene: str, **kw: Any) -> "AsyncDistanceCache":
        cache = cls(client, scene, await client.scene(scene), **kw)
        cache.stats.requests += 1
        return cache

    async def _run(self, make: Callable[[], Job]) -> Any:
        for _ in range(MAX_RESTARTS + 1):
            job = make()
            try:
                pts = next(job)
                while True:
                    answers = [await self.client.esdf_versioned(self.scene, c) for c in self._chunks(pts)]
                    pts = job.send(self._accept(pts, answers))
            except StopIteration as done:
                return done.value
            except _Restart:
                continue
        raise SceneVersionChanged(f"scene '{self.scene}' changed version {MAX_RESTARTS + 1} times during one call",
                                  status="client")

    async def is_free(self, points: Any, margin: float) -> Any:
        pts, single = _as_points(points)
        m = _margin(margin)
        out = await self._run(lambda: _states_job(self._store, pts, m, self.stats))
        return bool(out[0]) if single else out

    async def clearance_lower_bound(self, points: Any, *, ask_below: float | None = None) -> Any:
        pts, single = _as_points(points)
        out = await self._run(lambda: _lower_bound_job(self._store, pts, ask_below, self.stats))
        return float(out[0]) if single else out

    async def motion_free(self, a: Any, b: Any, margin: float) -> Any:
        pa, single = _as_points(a, "a")
        pb, _ = _as_points(b, "b")
        if pa.shape != pb.shape:
            raise InvalidArgumentError(f"a and b must have the same shape, got {pa.shape} and {pb.shape}",
                                       status="client")
        m = _margin(margin)
        out = await self._run(lambda: _motions_job(self._store, pa, pb, m, self.max_rounds, self.stats))
        return bool(out[0]) if single else out

    async def prefetch(self, lo: Any = None, hi: Any = None, n: int = 32) -> int:
        pts = self._prefetch_points(lo, hi, n)

        def job() -> Job:
            yield pts
        await self._run(job)
        return len(pts)

    async def sync(self) -> bool:
        info = await self.client.scene(self.scene)
        self.stats.requests += 1
        return self._sync(info)
