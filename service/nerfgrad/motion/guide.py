"""Global guidance for RMP rollouts: a shortest clear path through the scene's free space, on a
coarse grid of the served distance, that the goal attractor then follows by pure pursuit.

Why: the RMP of docs/rmp.md is purely reactive. Its goal attractor pulls straight at the goal
and its obstacle term pushes along the distance gradient, so a robot whose goal lies behind a
large face (the Lego model's base slab, its blade) comes to rest against it: a local minimum
that no tuning removes (reports/planning-lego.md: every pure-RMP failure is such a stall). A
guide replaces the attractor's target by a point a little ahead along a path that goes around
the obstacle; the obstacle policy, the metric, the resolve and the per-step distance and
gradient are unchanged, so the robot still reacts to the served geometry at every step.

The grid is built once per scene from the engine's own distance (no other map): node distances
on a ``resolution``^3 lattice over the scene bounds. Nodes closer than ``clearance`` to an
obstacle are blocked; a 26-connected edge costs its length times 1 + ``clearance_weight`` *
(the shortfall of its clearance below ``preferred_clearance``, relative), so paths keep away
from surfaces where they can. Dijkstra (scipy.sparse.csgraph) gives the path, and a greedy
shortcut pass (each vertex joined to the farthest later one whose straight segment stays
``clearance`` clear, by trilinear interpolation of the grid) straightens it. Units: world units.
A pair with no clear path (start or goal enclosed) gets no guide: the rollout then pulls at the
goal directly, as without guidance.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np
import torch
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from nerfgrad.model.fields import DistanceField

GUIDES = ("grid", "none")


@dataclass(frozen=True)
class GuideConfig:
    """resolution: grid nodes per axis over the scene bounds. clearance: the least distance
    (world units) of a grid node and of a shortcut segment. preferred_clearance and
    clearance_weight: how much an edge closer than preferred_clearance costs extra. lookahead:
    how far ahead along the path (world units) the attractor's target runs."""

    resolution: int = 48
    clearance: float = 0.1
    preferred_clearance: float = 0.25
    clearance_weight: float = 4.0
    lookahead: float = 0.3

    def __post_init__(self) -> None:
        if self.resolution < 4 or not 0 < self.clearance <= self.preferred_clearance or self.clearance_weight < 0 \
                or self.lookahead <= 0:
            raise ValueError(f"invalid guide config {self}")

    def to_dict(self) -> dict:
        return asdict(self)


_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)])  # 13: one of each opposite pair


class FreeSpaceGrid:
    """The served distance sampled on a lattice over the scene bounds, and paths through it."""

    def __init__(self, lo: Sequence[float], hi: Sequence[float], distance: np.ndarray,
                 config: GuideConfig = GuideConfig()) -> None:
        self.lo, self.hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        self.config = config
        self.distance = np.asarray(distance, dtype=np.float32)
        n = self.distance.shape
        if len(n) != 3 or min(n) < 2:
            raise ValueError(f"grid distance must be a 3-D array, got shape {n}")
        self.step = (self.hi - self.lo) / (np.asarray(n) - 1)
        self.free = self.distance >= config.clearance
        self._graph = self._build_graph()
        self._nodes = self.nodes()
        self._free_ids = np.flatnonzero(self.free.reshape(-1))

    @staticmethod
    def build(esdf: DistanceField, lo: Sequence[float], hi: Sequence[float],
              config: GuideConfig = GuideConfig()) -> "FreeSpaceGrid":
        """Sample ``esdf`` at every node (one call of resolution^3 points)."""
        n = config.resolution
        axes = [np.linspace(a, b, n) for a, b in zip(lo, hi)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
        return FreeSpaceGrid(lo, hi, np.asarray(esdf(pts), dtype=np.float32).reshape(n, n, n), config)

    def with_obstacles(self, distance: Callable[[np.ndarray], np.ndarray] | None) -> "FreeSpaceGrid":
        """This grid with more obstacles (a request's live ones): node distances min(grid,
        ``distance(nodes)``), world units; ``self`` when none is given or none comes nearer than
        the grid's own. Building the graph again costs about as much as a path (tens of ms at
        48^3), so a Plan stream pays it once per obstacle set, not per tick. Obstacles outside the
        grid's box are not in the grid (the path ignores them there); the policy still reacts to
        them at every step, as it does to everything the grid cannot resolve."""
        if distance is None:
            return self
        extra = np.asarray(distance(self._nodes), dtype=np.float32).reshape(self.distance.shape)
        merged = np.minimum(self.distance, extra)
        if np.array_equal(merged, self.distance):
            return self
        return FreeSpaceGrid(self.lo, self.hi, merged, self.config)

    def nodes(self) -> np.ndarray:
        n = self.distance.shape
        idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
        return self.lo + idx * self.step

    def _build_graph(self) -> sparse.csr_matrix:
        cfg, n = self.config, self.distance.shape
        ids = np.arange(self.distance.size).reshape(n)
        rows, cols, weights = [], [], []
        for off in _OFFSETS:
            a = tuple(slice(max(0, -o), k - max(0, o)) for o, k in zip(off, n))
            b = tuple(slice(max(0, o), k - max(0, -o)) for o, k in zip(off, n))
            ok = self.free[a] & self.free[b]
            clear = np.minimum(self.distance[a], self.distance[b])[ok]
            length = float(np.linalg.norm(off * self.step))
            short = np.clip((cfg.preferred_clearance - clear) / cfg.preferred_clearance, 0, None)
            rows.append(ids[a][ok])
            cols.append(ids[b][ok])
            weights.append(length * (1 + cfg.clearance_weight * short))
        N = self.distance.size
        return sparse.csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))

    def interpolate(self, points: np.ndarray) -> np.ndarray:
        """The grid distance at world points (M,3): trilinear inside the grid's box; outside it the
        served distance's own bound, sqrt(max(g(p), 0)^2 + |x - p|^2) + min(g(p), 0) with p the
        nearest box point (docs/architecture.md, "Outside the scene bounds"), computed in float64."""
        x = np.asarray(points, dtype=np.float64)
        p = np.clip(x, self.lo, self.hi)
        g = ndimage.map_coordinates(self.distance, ((p - self.lo) / self.step).T, order=1, mode="nearest")
        e2 = ((x - p) ** 2).sum(-1)
        if not e2.any():
            return g
        g64 = g.astype(np.float64)
        return np.where(e2 > 0, np.sqrt(np.maximum(g64, 0) ** 2 + e2) + np.minimum(g64, 0), g64)

    def _clip(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For segments a -> b[c] (a (3,), b (C,3)): the parameters [t0, t1] (C,) of the part that
        lies within ``clearance`` of the grid's box (Liang-Barsky; t0 > t1 when none does). Only
        that part can come closer than ``clearance`` to an obstacle: every obstacle is in the box."""
        lo, hi = self.lo - self.config.clearance, self.hi + self.config.clearance
        d = b - a
        t0, t1 = np.zeros(len(b)), np.ones(len(b))
        for k in range(3):
            dk = d[:, k]
            moving = dk != 0
            safe = np.where(moving, dk, 1.0)
            ta, tb = (lo[k] - a[k]) / safe, (hi[k] - a[k]) / safe
            inside = lo[k] <= a[k] <= hi[k]
            t0 = np.maximum(t0, np.where(moving, np.minimum(ta, tb), -np.inf if inside else np.inf))
            t1 = np.minimum(t1, np.where(moving, np.maximum(ta, tb), np.inf if inside else -np.inf))
        return t0, t1

    def _nearest_free(self, p: np.ndarray, nodes: np.ndarray, free_ids: np.ndarray) -> int:
        return int(free_ids[np.argmin(((nodes[free_ids] - p) ** 2).sum(-1))])

    def path(self, start: Sequence[float], goal: Sequence[float]) -> np.ndarray | None:
        """A clear polyline (K,3) from ``start`` to ``goal``, world units, or None if the grid
        has no free path between the free nodes nearest to them."""
        start, goal = np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
        nodes, free_ids = self._nodes, self._free_ids
        if free_ids.size == 0:
            return None
        s, g = self._nearest_free(start, nodes, free_ids), self._nearest_free(goal, nodes, free_ids)
        dist, pred = csgraph.dijkstra(self._graph, directed=False, indices=s, return_predecessors=True)
        if not math.isfinite(dist[g]):
            return None
        chain = [g]
        while chain[-1] != s:
            chain.append(int(pred[chain[-1]]))
        pts = np.concatenate([start[None], nodes[chain[::-1]], goal[None]])
        return self._shortcut(pts)

    def _shortcut(self, pts: np.ndarray) -> np.ndarray:
        """Greedy: from each kept vertex, jump to the farthest later vertex in clear sight.

        A segment is sampled every half grid step over its part near the box (:meth:`_clip`),
        so its samples are bounded by the box's size, never by the distance of a start or goal
        far outside it; candidates are tried farthest first, in blocks of _SHORTCUT_BLOCK, so
        memory stays bounded by the grid too. (Inside the box this is the plain sampling of the
        whole segment, the segment's own two ends excepted: they are the robot's start and goal.)"""
        h = float(self.step.min()) / 2
        out, i = [pts[0]], 0
        while i < len(pts) - 1:
            j = i + 1
            for first in range(len(pts) - 1, i, -_SHORTCUT_BLOCK):
                cand = np.arange(first, max(i, first - _SHORTCUT_BLOCK), -1)
                ok = self._in_sight(pts[i], pts[cand], h)
                if ok.any():
                    j = int(cand[np.argmax(ok)])
                    break
            out.append(pts[j])
            i = j
        return np.asarray(out)

    def _in_sight(self, a: np.ndarray, b: np.ndarray, h: float) -> np.ndarray:
        """Whether each segment a -> b[c] stays ``clearance`` clear, sampled every ``h`` (C,) bool."""
        t0, t1 = self._clip(a, b)
        # a segment with no part near the box (t0 > t1) is clear; its parameters are infinite
        # when it runs parallel to a face outside the box (Liang-Barsky's non-moving axis), and
        # inf * 0 would make NaN samples: sample it at t = 0 instead, and let `away` clear it
        away = t0 > t1
        t0, t1 = np.where(away, 0.0, t0), np.where(away, 0.0, t1)
        seg = b - a
        span = np.clip(t1 - t0, 0, None)
        m = max(2, int(np.ceil((np.linalg.norm(seg, axis=1) * span).max() / h)) + 1)
        t = t0[:, None] + span[:, None] * np.linspace(0, 1, m)[None, :]  # (C, m)
        samples = a + t[..., None] * seg[:, None, :]  # (C, m, 3)
        clear = self.interpolate(samples.reshape(-1, 3)).reshape(len(b), m) >= self.config.clearance
        # the segment's own ends may sit closer (the start and goal are the robot's own)
        clear[:, 0] |= t0 <= 0
        clear[:, -1] |= t1 >= 1
        return (clear | away[:, None]).all(1)


#: Shortcut candidates sampled at once: with at most ~4 resolution samples each, a few MB.
_SHORTCUT_BLOCK = 256


class PathFollower:
    """Pure pursuit along one polyline per robot: the attractor's target is the point
    ``lookahead`` ahead (in arc length) of the robot's progress along its path.

    Progress only moves forward: each step it becomes the arc length of the path point nearest
    the robot within [progress, progress + 2 lookahead] (so a path that passes near itself
    cannot make a robot skip ahead). A robot without a path
    (None) is pulled at its goal directly. ``remaining`` (path length still ahead, plus the
    robot's offset from the path) is what stall detection watches instead of the straight
    distance to the goal, which may grow while a robot goes around an obstacle.
    """

    def __init__(self, paths: Sequence[np.ndarray | None], goals: np.ndarray, lookahead: float,
                 dtype: torch.dtype = torch.float32) -> None:
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 3)
        self.paths = list(paths)
        polys = [p if p is not None and len(p) >= 2 else np.stack([g, g]) for p, g in zip(paths, goals)]
        K = max(len(p) for p in polys)
        # numpy, float64: a stream asks for one robot per tick, where numpy's per-op cost is a
        # fraction of torch's; a rollout's few hundred robots vectorise as well either way
        self.vertices = np.stack([np.concatenate([p, np.repeat(p[-1:], K - len(p), 0)]) for p in polys])  # (B, K, 3)
        self.seg_len = np.linalg.norm(self.vertices[:, 1:] - self.vertices[:, :-1], axis=-1)  # (B, K-1)
        self.arc = np.concatenate((np.zeros((len(polys), 1)), np.cumsum(self.seg_len, 1)), 1)  # (B, K)
        self.total = self.arc[:, -1]
        self.progress = np.zeros(len(polys))
        self.lookahead, self.dtype = float(lookahead), dtype

    def _point_at(self, idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        arc, v = self.arc[idx], self.vertices[idx]
        s = np.minimum(s, self.total[idx])
        k = np.clip((arc <= s[:, None]).sum(1) - 1, 0, arc.shape[1] - 2)  # the segment holding s
        rows = np.arange(len(idx))
        a0, L = arc[rows, k], self.seg_len[idx][rows, k]
        u = np.clip(np.divide(s - a0, L, out=np.zeros_like(L), where=L > 0), 0, 1)
        p0, p1 = v[rows, k], v[rows, k + 1]
        return p0 + u[:, None] * (p1 - p0)

    def step(self, idx: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(targets (n,3), remaining (n,)), float64, for robots ``idx`` at positions x (n,3)."""
        x = np.asarray(x, dtype=np.float64)
        v = self.vertices[idx]
        p0, d = v[:, :-1], v[:, 1:] - v[:, :-1]
        L, a0 = self.seg_len[idx], self.arc[idx, :-1]
        s_now = self.progress[idx][:, None]
        far = s_now + 2 * self.lookahead
        # the part of each segment inside the search window [progress, progress + 2 lookahead]
        safe_L = np.where(L > 0, L, 1.0)
        u_lo, u_hi = np.clip((s_now - a0) / safe_L, 0, 1), np.clip((far - a0) / safe_L, 0, 1)
        inside = (a0 + L >= s_now - 1e-9) & (a0 <= far)
        L2 = (d * d).sum(-1)
        u = np.divide(((x[:, None] - p0) * d).sum(-1), L2, out=np.zeros_like(L2), where=L2 > 0)
        u = np.minimum(np.maximum(u, u_lo), u_hi)
        off = np.where(inside, np.linalg.norm(x[:, None] - (p0 + u[..., None] * d), axis=-1), np.inf)  # (n, K-1)
        rows = np.arange(len(idx))
        best = off.argmin(1)
        off_best = off[rows, best]
        has = np.isfinite(off_best)
        s_new = np.where(has, np.maximum(s_now[:, 0], (a0 + u * L)[rows, best]), s_now[:, 0])
        self.progress[idx] = s_new
        target = self._point_at(idx, s_new + self.lookahead)
        offset = np.where(has, off_best, np.linalg.norm(x - target, axis=-1))
        return target, (self.total[idx] - s_new) + offset

    def __call__(self, idx: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`step` for :func:`nerfgrad.motion.rmp.rollout` (its ``guide``): torch in and out."""
        target, remaining = self.step(np.asarray(idx, dtype=np.int64), x.detach().double().numpy())
        return torch.from_numpy(target).to(self.dtype), torch.from_numpy(remaining).to(self.dtype)


def follower(grid: FreeSpaceGrid | None, starts: np.ndarray, goals: np.ndarray,
             dtype: torch.dtype = torch.float32) -> PathFollower | None:
    """A :class:`PathFollower` over the grid's paths for B start/goal pairs (None without a grid)."""
    if grid is None:
        return None
    starts, goals = np.asarray(starts, dtype=np.float64).reshape(-1, 3), np.asarray(goals, dtype=np.float64).reshape(-1, 3)
    paths = [grid.path(s, g) for s, g in zip(starts, goals)]
    return PathFollower(paths, goals, grid.config.lookahead, dtype)
