"""A client-side distance cache that proves states and motions free from answers it already holds.

Why: a sampling-based planner (RRT*, PRM) checks tens of thousands of states and motions a second,
one at a time; asked one by one over the network, the service would hold it to a few hundred. The
served distance d changes at most L times as fast as the position (|d(x) - d(y)| <= L |x - y|, L
the scene's measured Lipschitz bound, ``SceneInfo.lipschitz``), so each answer d(c) the cache
holds bounds the distance everywhere near c:

    d(c) - L |x - c|  <=  d(x)  <=  d(c) + L |x - c|

**Clipping.** A learned distance is steepest just below its saturation (Lego: slope 2.9 overall,
2.4 for min(d, 0.37)), and min(d, tau) is exactly as steep as d is where d < tau. The scene lists
bounds for a few tau (``distance.lipschitz.clipped``); the cache holds its answers as min(d, tau)
for the pair that proves farthest, and asks the server about every margin at or above tau.

**The safety rule.** The cache answers "free" (d > margin) only where a lower bound proves it, and
"occupied" only where an upper bound or the server's own answer does; everything else it asks the
server, in one batched request per call. A motion a -> b is free when balls on which a lower bound
exceeds the margin cover the whole segment (sphere tracing: from a point p with lower bound l > margin,
every point nearer than (l - margin) / L is free), so a motion that grazes an obstacle between its
ends is refused even when both ends are far from it. A motion is refused without a request when a
held answer c proves some point x of it occupied (d(c) + L |x - c| <= margin): a planner's long
steers cross obstacles, and answers from inside matter (a prefetch refines there too) settle most of
them. The rule is exact given the server's distance
and its bound L; where the cache cannot prove a motion free within ``max_rounds`` requests, it
answers "not free" (never the other way round).

What it holds, and bounds on it:
- every answer (point, distance), in a spatial hash of cells of the lower-bound grid's size,
  at most ``max_entries`` (the oldest are dropped when full, down to half; of one insert larger
  than half, an even subset is held; about 200 bytes an entry);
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
import time
from dataclasses import dataclass
from typing import Any, Callable, Generator, NamedTuple, Union

import numpy as np

from .errors import InvalidArgumentError, NerfgradError
from .grpc_client import AsyncGrpcClient, GrpcClient
from .http_client import AsyncClient, Client
from .types import SceneInfo, VersionedDistance

SyncClient = Union[Client, GrpcClient]
AnyAsyncClient = Union[AsyncClient, AsyncGrpcClient]

#: Default cells of the lower-bound grid along the scene box's longest edge.
GRID = 96
#: Default most answers held (about 80 MB): a 40^3 prefetch with one refinement near surfaces
#: holds 130,000-240,000, and the answers a planner then asks must fit beside them.
MAX_ENTRIES = 400_000
#: Default most requests one motion check may make before it gives up and answers "not free".
MAX_ROUNDS = 8
#: Points asked per undecided motion per request: the first undecided point and the next ones, at
#: most a grid cell apart, so that most motions are settled by one request (its cost is the round
#: trip more than the points: 1, 32 and 64 points cost 1.9, 2.7 and 3.3 ms on Lego).
LOOKAHEAD = 32
#: A sphere-tracing step shorter than this many grid cells asks the server instead (a trace that
#: grazes a surface would otherwise crawl), and one trace takes at most MAX_TRACE_STEPS steps.
MIN_STEP = 0.05
MAX_TRACE_STEPS = 512
#: The most answers a look-up cell keeps (the newest): a bound from any subset is still true.
CELL_CAP = 12
#: How far (in grid cells) one answer raises the grid: its cost grows with the cube of this. A
#: prefetch or a state's answer raises it far; the answers a motion check asks for, not at all
#: (they serve as answers; raising the grid for each cost more than it saved, bench.ompl_cache).
RAISE_CELLS = 6
RAISE_CELLS_NEAR = 0
#: Stencil cells per vectorised pass when raising the grid (about 100 MB of temporaries at most).
RAISE_ELEMENTS = 1_000_000
#: Coarser grid levels for the trace, and how many inserted answers between their rebuilds.
PYRAMID_LEVELS = 3
PYRAMID_EVERY = 32768
#: The most times one call restarts because the scene's version changed under it.
MAX_RESTARTS = 3
#: The most points a prefetch lattice may have along one axis, and the most refinements.
MAX_PREFETCH = 256
MAX_REFINE = 3

Decision = Union[bool, None]
Ask = tuple[np.ndarray, int]  # (K, 3) points to ask and how far their answers raise the grid; the
#                               driver sends back their distances (K,)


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
    #: wall time (s) spent waiting on the server's distance answers (prefetch included; scene
    #: info not): with a planner's own clock, the share of its time the server still costs
    request_seconds: float = 0.0


class _Store:
    """The tables: answers in a spatial hash, and the lower-bound grid. Pure computation, no I/O."""

    def __init__(self, info: SceneInfo, lipschitz: float, grid: int, max_entries: int, tau: float = math.inf) -> None:
        self.L = float(lipschitz)
        #: answers are held as min(d, tau), whose slope is at most L (see _clip_and_bound): no margin
        #: at or above tau can be proven either way from them
        self.tau = float(tau)
        self.lo = tuple(float(v) for v in info.bounds_min)
        extent = np.asarray(info.bounds_max, dtype=np.float64) - np.asarray(self.lo)
        self.h = float(extent.max()) / grid
        self.shape = tuple(int(v) for v in np.maximum(1, np.ceil(extent / self.h - 1e-9)).astype(int))
        self.max_entries = max_entries
        #: the most of an answer the grid uses (see _raise_grid)
        self.cap = float(info.radius_range[1])
        self.lock = threading.RLock()
        self.version = info.version
        self.clear()

    def clear(self) -> None:
        self.lb = np.full(self.shape, -np.inf, dtype=np.float32)
        self._lb_flat = memoryview(self.lb.reshape(-1)).cast("B").cast("f")  # a view: raising lb shows in it
        #: coarser copies of lb (cells 2, 4, 8 times larger, each the min of its children): a trace
        #: crosses a large proven cell in one step. Rebuilt every PYRAMID_EVERY inserted answers; a
        #: stale level is still true (lb only rises), just weaker.
        self.levels: list[np.ndarray] = []
        self._tables: list[tuple[memoryview, int, int, int, int]] = []
        self._tables_of: list[np.ndarray] | None = None  # the levels and lb the trace's tables view
        self._tables_lb: np.ndarray | None = None
        self.since_rebuild = 0
        self.entries: list[tuple[float, float, float, float]] = []  # (x, y, z, d), oldest first
        self.cells: dict[tuple[int, int, int], list[tuple[float, float, float, float]]] = {}

    # --- insertion --------------------------------------------------------------------------

    def insert(self, pts: np.ndarray, d: np.ndarray, reach_cells: int = RAISE_CELLS) -> None:
        """Hold answers d at pts, and raise the grid within ``reach_cells`` cells of each."""
        d = np.minimum(np.asarray(d, dtype=np.float64), self.tau)
        with self.lock:
            held_pts, held_d = pts, d
            half = self.max_entries // 2
            if len(pts) > half:  # more than half the capacity at once (a large prefetch): hold an even
                #                  subset, so that the bound holds and the answers still cover their region
                pick = np.linspace(0, len(pts) - 1, half).round().astype(np.int64)
                held_pts, held_d = pts[pick], d[pick]
            if len(self.entries) + len(held_pts) > self.max_entries:
                self._compact(len(held_pts))
            h, cells = self.h, self.cells
            for p, v in zip(held_pts.tolist(), held_d.tolist()):
                e = (p[0], p[1], p[2], v)
                self.entries.append(e)
                members = cells.setdefault((math.floor(p[0] / h), math.floor(p[1] / h), math.floor(p[2] / h)), [])
                members.append(e)
                if len(members) > CELL_CAP:  # the newest answers of a cell: look-ups stay quick
                    del members[0]
            self._raise_grid(pts, d, reach_cells)
            self.since_rebuild += len(pts)
            if self.since_rebuild >= PYRAMID_EVERY or not self.levels:
                self._rebuild_levels()

    def _rebuild_levels(self) -> None:
        self.levels = []
        cur = self.lb
        for _ in range(PYRAMID_LEVELS):
            pad = [(0, (-n) % 2) for n in cur.shape]
            c = np.pad(cur, pad, constant_values=-np.inf)
            n0, n1, n2 = c.shape
            cur = c.reshape(n0 // 2, 2, n1 // 2, 2, n2 // 2, 2).min(axis=(1, 3, 5))
            self.levels.append(cur)
        self.since_rebuild = 0

    def _compact(self, incoming: int) -> None:
        """Drop the oldest answers so that ``incoming`` (at most half the capacity) more fit in half
        the capacity: memory stays bounded. The grid keeps what they proved (it is still true of
        this version)."""
        keep = max(0, min(len(self.entries), self.max_entries // 2 - incoming))
        self.entries = self.entries[len(self.entries) - keep:] if keep else []
        h = self.h
        self.cells = {}
        for e in self.entries:
            members = self.cells.setdefault((math.floor(e[0] / h), math.floor(e[1] / h), math.floor(e[2] / h)), [])
            members.append(e)
            if len(members) > CELL_CAP:
                del members[0]

    def _raise_grid(self, pts: np.ndarray, d: np.ndarray, reach_cells: int) -> None:
        """lb[cell] = max(lb[cell], d - L * (distance from p to the cell's farthest corner)) for the
        grid cells near each answer p where that is positive: a bound true at every point of the
        (closed) cell. One vectorised pass over a stencil of cells around the points."""
        # Weaker, still true: the served distance saturates at the radius range's top inside the box, and
        # a reach of RAISE_CELLS cells is enough for the grid (the answers themselves keep the full bound).
        if reach_cells <= 0:
            return
        d = np.minimum(d, min(self.cap, reach_cells * self.L * self.h))
        # No cell's farthest corner is nearer than half a cell diagonal: an answer below L times that
        # proves nothing positive for any cell (the answers themselves still hold it, exactly).
        keep = d > self.L * self.h * math.sqrt(3) / 2
        pts, d = pts[keep], d[keep]
        if not len(pts):
            return
        order = np.argsort(d)  # chunks of similar reach, each with its own stencil
        pts, d = pts[order], d[order]
        i = 0
        while i < len(pts):
            R = int(math.ceil(float(d[min(len(d) - 1, i + 255)]) / self.L / self.h)) + 1
            ax = np.arange(-R, R + 1)
            off = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
            off = off[(np.maximum(np.abs(off) - 1, 0) ** 2).sum(axis=1) <= R * R]  # cells this reach can touch
            chunk = max(1, min(256, RAISE_ELEMENTS // len(off)))  # bounded temporaries, whatever the reach
            self._raise_block(pts[i:i + chunk], d[i:i + chunk], off)
            i += chunk

    def _raise_block(self, pts: np.ndarray, d: np.ndarray, off: np.ndarray) -> None:
        lo, h, L = np.asarray(self.lo), self.h, self.L
        idx = np.floor((pts - lo) / h).astype(np.int64)[:, None, :] + off[None]  # (K, S, 3)
        cell_lo = lo + idx * h
        far2 = np.maximum(np.abs(pts[:, None, :] - cell_lo), np.abs(pts[:, None, :] - cell_lo - h)) ** 2
        vals = d[:, None] - L * np.sqrt(far2.sum(axis=-1))
        shape = np.asarray(self.shape)
        ok = (vals > 0.0) & ((idx >= 0) & (idx < shape)).all(axis=-1)
        if not ok.any():
            return
        flat = np.ravel_multi_index(tuple(idx[ok].T), self.shape)
        np.maximum.at(self.lb.reshape(-1), flat, vals[ok].astype(np.float32))

    # --- bounds -----------------------------------------------------------------------------

    def bounds(self, x: float, y: float, z: float) -> tuple[float, float]:
        """(lower, upper) bounds on d at (x, y, z) from everything held (-inf, inf if nothing)."""
        with self.lock:  # one consistent view: a new version's clear cannot land half-way through
            return self._bounds(x, y, z)

    def _bounds(self, x: float, y: float, z: float) -> tuple[float, float]:
        L, h = self.L, self.h
        lower, upper = self.grid_bound(x, y, z), math.inf
        # the 2 x 2 x 2 cells nearest the point: every answer within half a cell of it, and most of the
        # nearer ones (farther answers give weaker bounds; leaving some out is safe, never wrong)
        fi, fj, fk = x / h, y / h, z / h
        ci, cj, ck = math.floor(fi), math.floor(fj), math.floor(fk)
        cells = self.cells
        for a in (ci, ci - 1 if fi - ci < 0.5 else ci + 1):
            for b in (cj, cj - 1 if fj - cj < 0.5 else cj + 1):
                for c in (ck, ck - 1 if fk - ck < 0.5 else ck + 1):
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
            return self._lb_flat[(int(gi) * shape[1] + int(gj)) * shape[2] + int(gk)]
        return -math.inf

    def decide(self, x: float, y: float, z: float, margin: float) -> Decision:
        """True: proven free (d > margin); False: proven occupied; None: the server must say."""
        if margin >= self.tau:  # answers clipped at tau say nothing at this margin
            return None
        if self.grid_bound(x, y, z) > margin:
            return True
        lower, upper = self.bounds(x, y, z)
        if lower > margin:
            return True
        if upper <= margin:
            return False
        return None

    def blocked(self, a: np.ndarray, b: np.ndarray, t: float, margin: float) -> bool:
        """Whether the held answers prove some point of the segment's rest (from parameter length
        ``t`` to b) occupied: an answer d(c) with d(c) + L * dist(c, segment) <= margin bounds d at
        the segment's point nearest c by the margin. A motion that crosses an obstacle is then
        refused without a request, with the answer the server would give: the trace alone stops at
        the obstacle's edge, where no upper bound reaches. It looks at the answers of the look-up
        cells along the segment (those within half a cell of a point every half cell along it);
        False says only that none of them proves it."""
        if margin >= self.tau:
            return False
        with self.lock:
            return self._blocked(a, b, t, margin)

    def _blocked(self, a: np.ndarray, b: np.ndarray, t: float, margin: float) -> bool:
        a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
        d0, d1, d2 = float(b[0]) - a0, float(b[1]) - a1, float(b[2]) - a2
        length = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length == 0.0 or t >= length:
            return False
        u0, u1, u2 = d0 / length, d1 / length, d2 / length
        h, L, cells = self.h, self.L, self.cells
        seen: set[tuple[int, int, int]] = set()
        n = int(math.ceil((length - t) / (0.5 * h))) + 1
        for j in range(n):
            s_ = min(t + j * 0.5 * h, length)
            fi, fj, fk = (a0 + u0 * s_) / h, (a1 + u1 * s_) / h, (a2 + u2 * s_) / h
            ci, cj, ck = math.floor(fi), math.floor(fj), math.floor(fk)
            for ka in (ci, ci - 1 if fi - ci < 0.5 else ci + 1):
                for kb in (cj, cj - 1 if fj - cj < 0.5 else cj + 1):
                    for kc in (ck, ck - 1 if fk - ck < 0.5 else ck + 1):
                        key = (ka, kb, kc)
                        if key in seen:
                            continue
                        seen.add(key)
                        for px, py, pz, v in cells.get(key, ()):
                            if v >= margin:
                                continue
                            wx, wy, wz = px - a0, py - a1, pz - a2
                            q = wx * u0 + wy * u1 + wz * u2  # the segment's point nearest the answer
                            q = t if q < t else length if q > length else q
                            ex, ey, ez = wx - q * u0, wy - q * u1, wz - q * u2
                            if v + L * math.sqrt(ex * ex + ey * ey + ez * ez) <= margin:
                                return True
        return False

    def trace(self, a: np.ndarray, b: np.ndarray, t: float, margin: float) -> tuple[Decision, float]:
        """Sphere-trace a -> b from parameter length ``t`` (every point before t already proven):
        (True, len) when the rest is proven free, (False, t) when the point at t is proven occupied,
        (None, t) at the first point that is neither (the server must be asked there).

        Each step proves a stretch [t, t + s] free and moves to its end, s the largest of: the exit
        of the coarsest grid cell (any level) holding p(t) whose bound exceeds the margin (the
        closed cell is proven, its faces included), and the ball radius (l - margin) / L around p(t)
        from the best bound l there."""
        if margin >= self.tau:
            return None, t
        with self.lock:
            return self._trace(a, b, t, margin)

    def _trace_tables(self) -> list[tuple[memoryview, int, int, int, int]]:
        """The grid levels as the trace reads them, coarsest first: (flat float32 view, size in
        fine cells, shape). Views of the arrays themselves, so raising lb shows in them;
        rebuilt where the arrays are replaced (clear, a levels rebuild)."""
        out = []
        for size, grid in reversed([(1, self.lb)] + [(2 ** (k + 1), lv) for k, lv in enumerate(self.levels)]):
            flat = memoryview(np.ascontiguousarray(grid).reshape(-1)).cast("B").cast("f")
            out.append((flat, size, grid.shape[0], grid.shape[1], grid.shape[2]))
        return out

    def _trace(self, a: np.ndarray, b: np.ndarray, t: float, margin: float) -> tuple[Decision, float]:
        # One step's whole cost is plain float arithmetic and a memoryview read per level: the trace
        # runs for every motion a planner checks, so it is written out axis by axis.
        ab = b - a
        length = math.sqrt(float(ab @ ab))
        a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
        if length == 0.0:
            r = self.decide(a0, a1, a2, margin)
            return r, 0.0 if r is not True else length
        u0, u1, u2 = float(ab[0]) / length, float(ab[1]) / length, float(ab[2]) / length
        lo0, lo1, lo2 = self.lo
        h, L = self.h, self.L
        s0, s1, s2 = self.shape
        min_step = MIN_STEP * h
        if self._tables_of is not self.levels or self._tables_lb is not self.lb:
            self._tables = self._trace_tables()
            self._tables_of, self._tables_lb = self.levels, self.lb
        tables = self._tables
        floor = math.floor
        for _ in range(MAX_TRACE_STEPS):
            x, y, z = a0 + u0 * t, a1 + u1 * t, a2 + u2 * t
            r0, r1, r2 = (x - lo0) / h, (y - lo1) / h, (z - lo2) / h
            step = 0.0
            if 0.0 <= r0 <= s0 and 0.0 <= r1 <= s1 and 0.0 <= r2 <= s2:
                for flat, size, n0, n1, n2 in tables:  # coarsest first: the first proven cell is the largest
                    q0, q1, q2 = r0 / size, r1 / size, r2 / size
                    i0, i1, i2 = floor(q0), floor(q1), floor(q2)
                    if u0 < 0.0 and q0 == i0:  # on a face, moving back: the cell behind it
                        i0 -= 1
                    if u1 < 0.0 and q1 == i1:
                        i1 -= 1
                    if u2 < 0.0 and q2 == i2:
                        i2 -= 1
                    if not (0 <= i0 < n0 and 0 <= i1 < n1 and 0 <= i2 < n2):
                        continue
                    v = flat[(i0 * n1 + i1) * n2 + i2]
                    if v > margin:
                        exit_ = math.inf
                        if u0 > 0.0:
                            exit_ = ((i0 + 1) * size * h + lo0 - x) / u0
                        elif u0 < 0.0:
                            exit_ = (i0 * size * h + lo0 - x) / u0
                        if u1 > 0.0:
                            exit_ = min(exit_, ((i1 + 1) * size * h + lo1 - y) / u1)
                        elif u1 < 0.0:
                            exit_ = min(exit_, (i1 * size * h + lo1 - y) / u1)
                        if u2 > 0.0:
                            exit_ = min(exit_, ((i2 + 1) * size * h + lo2 - z) / u2)
                        elif u2 < 0.0:
                            exit_ = min(exit_, (i2 * size * h + lo2 - z) / u2)
                        ball = (v - margin) / L
                        if exit_ >= length - t or ball > length - t:
                            return True, length  # the closed cell, or the open ball, holds b
                        step = exit_ if exit_ > ball else ball
                        break
            if step >= min_step:
                t += step
                continue
            lower, upper = self._bounds(x, y, z)  # the grid proves too little here: the answers near p
            step = (lower - margin) / L
            if step > length - t:
                return True, length
            if step >= min_step:
                t += step
                continue
            if upper <= margin:
                return False, t
            return None, t  # unknown, or grazing: only the server's answer here can move on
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
        d = yield pts[todo], RAISE_CELLS
        out[todo] = d > margin
    return out


def _lower_bound_job(store: _Store, pts: np.ndarray, ask_below: float | None, stats: CacheStats) -> Job:
    out = np.array([store.bounds(float(p[0]), float(p[1]), float(p[2]))[0] for p in pts])
    stats.states += len(pts)
    todo = np.flatnonzero(out < ask_below) if ask_below is not None else np.zeros(0, dtype=int)
    stats.decided += len(pts) - len(todo)
    if len(todo):
        out[todo] = yield pts[todo], RAISE_CELLS
    return out


def _motions_job(store: _Store, a: np.ndarray, b: np.ndarray, margin: float, max_rounds: int,
                 stats: CacheStats) -> Job:
    n = len(a)
    out = np.zeros(n, dtype=bool)
    t = np.zeros(n)
    spacing = np.full(n, store.h)  # between the points asked along a motion; narrowed at a gap
    live = list(range(n))
    stats.motions += n
    for round_ in range(max_rounds + 1):
        asks: list[np.ndarray] = []
        owners: list[int] = []
        still = []
        for i in live:
            r, t[i] = store.trace(a[i], b[i], t[i], margin)
            if r is None and store.blocked(a[i], b[i], t[i], margin):
                r = False
            if r is not None:
                out[i] = r
                continue
            still.append(i)
            ab = b[i] - a[i]
            length = float(np.linalg.norm(ab))
            u = ab / length if length > 0 else ab
            rest = length - t[i]  # ask the rest of the segment, at most `spacing` apart
            ts = t[i] + (np.linspace(0.0, rest, LOOKAHEAD) if rest <= spacing[i] * (LOOKAHEAD - 1)
                         else spacing[i] * np.arange(LOOKAHEAD))
            asks.append(a[i] + ts[:, None] * u)
            owners.append((i, ts, length))
        if round_ == 0:
            stats.decided += n - len(still)
        live = still
        if not live or round_ == max_rounds:
            break  # the undecided rest stays False: not proven free
        d = yield np.concatenate(asks), RAISE_CELLS_NEAR
        for (i, ts, length), dj in zip(owners, d.reshape(len(owners), LOOKAHEAD)):
            if dj.min() <= margin:  # the server itself calls a point of the segment occupied
                out[i] = False
                live.remove(i)
                continue
            t[i], near = _covered(ts, np.minimum(dj, store.tau), t[i], margin, store.L)
            if t[i] > length:
                out[i] = True
                live.remove(i)
            else:  # a gap where the segment passes near an obstacle: ask closer there next time
                spacing[i] = min(store.h, max(store.h / 64, 1.6 * (near - margin) / store.L))
    return out


def _covered(ts: np.ndarray, d: np.ndarray, t: float, margin: float, L: float) -> tuple[float, float]:
    """How far from t the answers d at parameters ts (ascending, ts[0] = t) prove the segment free:
    each proves the open stretch (ts - r, ts + r), r = (d - margin) / L. Returns the end of the
    proven run starting at t (the trace resumes there; past the segment's length means all of it)
    and the answers' distance at its end (how close the next points must be)."""
    r = (d - margin) / L
    reach = t  # [.., reach) is proven
    dl = d.tolist()
    for j, (tj, rj) in enumerate(zip(ts.tolist(), r.tolist())):
        if tj - rj >= reach:  # a gap: [reach, tj - rj] is not proven
            return reach, min(dl[j], dl[j - 1] if j else dl[j])
        reach = max(reach, tj + rj)
    return reach, float(d.min())


def _clip_and_bound(info: SceneInfo, bound: float) -> tuple[float, float]:
    """(tau, L) that proves farthest: the scene's metadata lists bounds of min(d, tau) for a few tau
    (distance.lipschitz.clipped, measured by nerfgrad.pipeline.lipschitz); an answer proves a ball of
    radius about min(d, tau) / L, so the pair with the largest min(tau, r_max) / L wins."""
    r_max = float(info.radius_range[1])
    best = (math.inf, float(bound))
    score = r_max / float(bound)
    try:
        table = info.metadata["distance"]["lipschitz"].get("clipped", [])
    except (KeyError, AttributeError, TypeError):
        return best
    for row in table if isinstance(table, list) else []:
        try:
            tau, L = float(row[0]), float(row[1])
        except (TypeError, ValueError, IndexError):
            continue
        if math.isfinite(tau) and tau > 0 and math.isfinite(L) and L >= 1.0 and min(tau, r_max) / L > score:
            best, score = (tau, L), min(tau, r_max) / L
    return best


def _lattice(lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    axes = [np.linspace(lo[k], hi[k], n) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


class _Base:
    """What the sync and async caches share: arguments, the store, the version rule."""

    def __init__(self, scene: str, info: SceneInfo, lipschitz: float | None, grid: int, max_entries: int,
                 max_rounds: int) -> None:
        tau = math.inf
        L = info.lipschitz if lipschitz is None else float(lipschitz)
        if lipschitz is None and L is not None:
            tau, L = _clip_and_bound(info, L)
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
        self._store = _Store(info, L, grid, max_entries, tau)
        self.stats = CacheStats()

    @property
    def lipschitz(self) -> float:
        """The slope bound the cache proves with (of its answers clipped at :attr:`clip`)."""
        return self._store.L

    @property
    def clip(self) -> float:
        """Answers are held as min(d, clip) (inf: not clipped); margins at or above it are always asked."""
        return self._store.tau

    @property
    def version(self) -> str:
        """The scene version every answer held belongs to."""
        return self._store.version

    def _accept(self, ask: Ask, answers: list[VersionedDistance]) -> np.ndarray:
        """Insert answers of the cache's version; on another version, empty the cache, hold the new
        answers, and raise _Restart so the call is redone against them alone."""
        pts, reach = ask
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
                    store.insert(pts, d, reach)
                raise _Restart
            store.insert(pts, d, reach)
        return d

    # --- the calls, validated once for both twins: a job to run and how to shape its result ----

    def _is_free_call(self, points: Any, margin: float) -> "_Call":
        pts, single = _as_points(points)
        m = _margin(margin)
        return _Call(lambda: _states_job(self._store, pts, m, self.stats), single, bool)

    def _lower_bound_call(self, points: Any, ask_below: float | None) -> "_Call":
        pts, single = _as_points(points)
        return _Call(lambda: _lower_bound_job(self._store, pts, ask_below, self.stats), single, float)

    def _motion_call(self, a: Any, b: Any, margin: float) -> "_Call":
        pa, single = _as_points(a, "a")
        pb, _ = _as_points(b, "b")
        if pa.shape != pb.shape:
            raise InvalidArgumentError(f"a and b must have the same shape, got {pa.shape} and {pb.shape}",
                                       status="client")
        m = _margin(margin)
        return _Call(lambda: _motions_job(self._store, pa, pb, m, self.max_rounds, self.stats), single, bool)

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

    def _prefetch_job(self, lo: Any, hi: Any, n: int, refine: int, band: float | None) -> Job:
        pts = self._prefetch_points(lo, hi, n)
        if not 0 <= refine <= MAX_REFINE:
            raise InvalidArgumentError(f"refine must be in [0, {MAX_REFINE}], got {refine}", status="client")
        r_max = float(self.info.radius_range[1])
        top = 0.6 * r_max if band is None else float(band)
        lo_, hi_ = pts.min(axis=0), pts.max(axis=0)
        step = (hi_ - lo_) / max(1, n - 1)
        d = yield pts, RAISE_CELLS
        asked = len(pts)
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        for _ in range(refine):
            near = pts[d < top]
            if not len(near):
                break
            pts = (near[:, None, :] + corners[None] * (step / 4)).reshape(-1, 3)
            pts = pts[((pts >= lo_) & (pts <= hi_)).all(axis=1)]
            step = step / 2
            d = yield pts, RAISE_CELLS
            asked += len(pts)
        return asked

    def _prefetch_points(self, lo: Any, hi: Any, n: int) -> np.ndarray:
        if not 2 <= n <= MAX_PREFETCH:
            raise InvalidArgumentError(f"n must be in [2, {MAX_PREFETCH}] points per axis, got {n}", status="client")
        lo_ = np.asarray(self.info.bounds_min if lo is None else lo, dtype=np.float64).reshape(3)
        hi_ = np.asarray(self.info.bounds_max if hi is None else hi, dtype=np.float64).reshape(3)
        if not (np.isfinite(lo_).all() and np.isfinite(hi_).all() and (lo_ < hi_).all()):
            raise InvalidArgumentError(f"prefetch box needs finite lo < hi, got {lo_} and {hi_}", status="client")
        return _lattice(lo_, hi_, n)


class _Call(NamedTuple):
    """A validated call: ``make`` starts its job; ``result`` shapes what the job returns (a scalar
    for a single (3,) input, else the array)."""

    make: Callable[[], Job]
    single: bool
    cast: Callable[[Any], Any]

    def result(self, out: np.ndarray) -> Any:
        return self.cast(out[0]) if self.single else out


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
                ask = next(job)
                while True:
                    t0 = time.perf_counter()
                    try:
                        answers = [self.client.esdf_versioned(self.scene, c) for c in self._chunks(ask[0])]
                    finally:
                        self.stats.request_seconds += time.perf_counter() - t0
                    ask = job.send(self._accept(ask, answers))
            except StopIteration as done:
                return done.value
            except _Restart:
                continue
        raise SceneVersionChanged(f"scene '{self.scene}' changed version {MAX_RESTARTS + 1} times during one call",
                                  status="client")

    def state_free(self, x: float, y: float, z: float, margin: float) -> bool:
        """is_free for one point given as three floats: the planner's per-state call, with no
        array made where the bound decides (a few microseconds)."""
        r = self._store.decide(x, y, z, margin)
        if r is None or not math.isfinite(margin):
            return bool(self.is_free((x, y, z), margin))
        self.stats.states += 1
        self.stats.decided += 1
        return r

    def segment_free(self, a: tuple[float, float, float], b: tuple[float, float, float], margin: float) -> bool:
        """motion_free for one segment given as two 3-tuples: the planner's per-motion call, with
        no request where the held answers prove it either way."""
        pa, pb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        r, t = self._store.trace(pa, pb, 0.0, margin)
        if r is None and math.isfinite(margin) and self._store.blocked(pa, pb, t, margin):
            r = False
        if r is None or not math.isfinite(margin):
            return bool(self.motion_free(a, b, margin))
        self.stats.motions += 1
        self.stats.decided += 1
        return r

    def grid_lower_bound(self, x: float, y: float, z: float) -> float:
        """The grid's lower bound on d at one point (-inf outside the box or where nothing is
        known): one look-up, weaker than :meth:`lower_bound` next to the answers held."""
        return self._store.grid_bound(x, y, z)

    def lower_bound(self, x: float, y: float, z: float) -> float:
        """The proven lower bound on d at one point from what is held (-inf if nothing): no request."""
        return self._store.bounds(x, y, z)[0]

    def is_free(self, points: Any, margin: float) -> Any:
        """Whether d > margin at each point: (N,) bool, or a bool for one (3,) point."""
        c = self._is_free_call(points, margin)
        return c.result(self._run(c.make))

    def clearance_lower_bound(self, points: Any, *, ask_below: float | None = None) -> Any:
        """A proven lower bound on d at each point (-inf where nothing is known), from what is held;
        points whose bound is below ``ask_below`` are asked, and get the server's distance."""
        c = self._lower_bound_call(points, ask_below)
        return c.result(self._run(c.make))

    def motion_free(self, a: Any, b: Any, margin: float) -> Any:
        """Whether d > margin at every point of each segment a -> b: (N,) bool, or a bool."""
        c = self._motion_call(a, b, margin)
        return c.result(self._run(c.make))

    def prefetch(self, lo: Any = None, hi: Any = None, n: int = 32, *, refine: int = 0,
                 band: float | None = None) -> int:
        """Ask an n x n x n lattice over the box lo..hi (default the scene's bounds) in as few
        requests as the server's max_points allows (one, up to n = 46 on a default server), binary
        on both transports. With ``refine`` = k, then k times: around every point answered so far
        with d < ``band`` (default 0.6 of the radius range's top: near a surface, where an answer
        proves least free space, and inside matter, where answers prove motions blocked), the 8
        points of the lattice twice as fine. Returns the points asked."""
        return self._run(lambda: self._prefetch_job(lo, hi, n, refine, band))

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
                ask = next(job)
                while True:
                    t0 = time.perf_counter()
                    try:
                        answers = [await self.client.esdf_versioned(self.scene, c) for c in self._chunks(ask[0])]
                    finally:
                        self.stats.request_seconds += time.perf_counter() - t0
                    ask = job.send(self._accept(ask, answers))
            except StopIteration as done:
                return done.value
            except _Restart:
                continue
        raise SceneVersionChanged(f"scene '{self.scene}' changed version {MAX_RESTARTS + 1} times during one call",
                                  status="client")

    async def is_free(self, points: Any, margin: float) -> Any:
        c = self._is_free_call(points, margin)
        return c.result(await self._run(c.make))

    async def clearance_lower_bound(self, points: Any, *, ask_below: float | None = None) -> Any:
        c = self._lower_bound_call(points, ask_below)
        return c.result(await self._run(c.make))

    async def motion_free(self, a: Any, b: Any, margin: float) -> Any:
        c = self._motion_call(a, b, margin)
        return c.result(await self._run(c.make))

    async def prefetch(self, lo: Any = None, hi: Any = None, n: int = 32, *, refine: int = 0,
                       band: float | None = None) -> int:
        return await self._run(lambda: self._prefetch_job(lo, hi, n, refine, band))

    async def sync(self) -> bool:
        info = await self.client.scene(self.scene)
        self.stats.requests += 1
        return self._sync(info)
