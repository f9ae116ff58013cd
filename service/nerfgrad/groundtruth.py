"""Ground truth for the head: "is there an obstacle within r of x?" and the signed distance.

Pluggable so that the same training and evaluation code runs on the kd-tree over baked NeRF
points (the paper), on any point cloud, and on analytic shapes with exact answers (tests).
All coordinates and distances are world units.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


class GroundTruth(Protocol):
    def distance(self, x: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) from points (N,3) to the nearest obstacle point."""

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """ESDF (N,): positive outside, negative inside obstacles."""

    def label(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """1.0 where an obstacle lies within r of x, else 0.0."""

    def signed_distance_gradient(self, x: np.ndarray) -> np.ndarray:
        """Unit ESDF gradient (N,3), pointing away from obstacles (for evaluating served gradients)."""


class PointCloudTruth:
    """Obstacles are the given points (e.g. NeRF samples above a density threshold).

    Inside/outside comes from an optional boolean occupancy grid over ``lo..hi`` (the grid the
    points were baked on): the ESDF inside is minus the distance to the nearest free cell centre,
    and a point inside counts as "obstacle within r" for every r. Without a grid everything is
    outside and the ESDF is the unsigned distance.

    Only *boundary* free cells (a free cell with an occupied 6-neighbour) go into the free-space
    tree. That is exact, not an approximation: for a point p in an occupied cell and its nearest
    free centre f, a one-cell step from f towards p along the axis of largest offset gives a
    centre strictly closer to p, which must therefore be occupied, so f is a boundary cell. The
    same argument lets :meth:`from_voxels` keep only the surface voxels as obstacle points, which
    makes the trees of a 500^3 bake a few hundred thousand points instead of ~10^8.
    """

    def __init__(self, points: np.ndarray, occupancy: np.ndarray | None = None,
                 lo: np.ndarray | None = None, hi: np.ndarray | None = None, workers: int = -1) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3 or len(self.points) == 0:
            raise ValueError(f"need a non-empty (N,3) point set, got shape {self.points.shape}")
        self.tree = cKDTree(self.points)
        self.workers = workers
        self.occupancy = occupancy
        self.free_tree = None
        self.bounds: CoarseDistanceBounds | None = None  # set by from_voxels, where points == the voxels
        #: the box whose exterior counts as an obstacle (:meth:`with_exterior`); None: no such box
        self.exterior: tuple[np.ndarray, np.ndarray] | None = None
        if occupancy is not None:
            occupancy = np.asarray(occupancy, dtype=bool)
            if occupancy.ndim != 3 or len(set(occupancy.shape)) != 1:
                raise ValueError(f"occupancy must be a cubic (G,G,G) grid, got shape {occupancy.shape}")
            self.occupancy = occupancy
            self.lo = np.asarray(lo, dtype=np.float64)
            self.hi = np.asarray(hi, dtype=np.float64)
            free = np.argwhere(boundary_free(occupancy))
            if len(free):
                self.free_tree = cKDTree(voxel_centres(free, self.lo, self.hi, occupancy.shape[0]))

    @staticmethod
    def from_voxels(occupancy: np.ndarray, lo, hi, workers: int = -1) -> "PointCloudTruth":
        """Truth over the occupied cells of a voxel grid, represented by their centres (exactly)."""
        occupancy = np.asarray(occupancy, dtype=bool)
        surf = np.argwhere(surface_voxels(occupancy))
        if len(surf) == 0:
            raise ValueError("the occupancy grid has no occupied cell")
        pts = voxel_centres(surf, np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), occupancy.shape[0])
        truth = PointCloudTruth(pts, occupancy, lo, hi, workers=workers)
        truth.bounds = CoarseDistanceBounds(occupancy, truth.lo, truth.hi)
        return truth

    def with_exterior(self, lo, hi) -> PointCloudTruth:
        """This truth with everything outside the box lo..hi an obstacle too (returns self).

        Why: a NeRF models only its box; what lies beyond (the walls and rooms of a real capture)
        was never seen as what it is, so a distance that lets clearance reach across a face claims
        space nobody modelled (issue 38). The exterior is the union's second member: the distance
        is the smaller of the points' and the box faces' (exact for a union outside both), a point
        outside the box is inside an obstacle, minus its distance to the box."""
        lo3, hi3 = np.asarray(lo, dtype=np.float64).reshape(3), np.asarray(hi, dtype=np.float64).reshape(3)
        if not (lo3 < hi3).all():
            raise ValueError(f"the exterior's box needs lo < hi on every axis, got {lo3} .. {hi3}")
        self.exterior = (lo3, hi3)
        return self

    def exterior_distance(self, x: np.ndarray) -> np.ndarray:
        """Signed distance (N,) to the exterior of the box: to the nearest face inside it (> 0),
        minus the distance to the box outside it; +inf everywhere without one."""
        x = np.asarray(x, dtype=np.float64)
        if self.exterior is None:
            return np.full(len(x), np.inf)
        lo, hi = self.exterior
        inner = np.minimum(x - lo, hi - x).min(axis=-1)
        out = np.linalg.norm(x - np.clip(x, lo, hi), axis=-1)
        return np.where(out > 0, -out, inner)

    def _exterior_gradient(self, x: np.ndarray) -> np.ndarray:
        """Unit gradient (N,3) of :meth:`exterior_distance`: into the box, away from the exterior."""
        lo, hi = self.exterior  # type: ignore[misc]
        e = x - np.clip(x, lo, hi)
        n = np.linalg.norm(e, axis=-1, keepdims=True)
        lo_gap, hi_gap = x - lo, hi - x
        gaps = np.concatenate((lo_gap, hi_gap), axis=-1)  # (N, 6)
        k = np.argmin(gaps, axis=-1)
        face = np.zeros_like(x)
        face[np.arange(len(x)), k % 3] = np.where(k < 3, 1.0, -1.0)
        return np.where(n > 0, -e / np.maximum(n, 1e-300), face)

    def nearest(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,), nearest obstacle point (N,3)), world units: of the points only (the
        exterior, where there is one, is :meth:`exterior_distance`)."""
        d, i = self.tree.query(np.asarray(x, dtype=np.float64), workers=self.workers)
        return d, self.points[i]

    def distance(self, x: np.ndarray) -> np.ndarray:
        d = self.tree.query(np.asarray(x, dtype=np.float64), workers=self.workers)[0]
        if self.exterior is not None:
            d = np.minimum(d, np.maximum(self.exterior_distance(x), 0.0))
        return d

    def inside(self, x: np.ndarray) -> np.ndarray:
        ext = self.exterior_distance(x) < 0 if self.exterior is not None else np.zeros(len(x), dtype=bool)
        if self.occupancy is None:
            return ext
        g = self.occupancy.shape[0]
        u = (np.asarray(x) - self.lo) / (self.hi - self.lo)
        ok = np.all((u >= 0) & (u < 1), axis=-1)
        idx = np.clip((u * g).astype(int), 0, g - 1)
        return ext | (ok & self.occupancy[idx[:, 0], idx[:, 1], idx[:, 2]])

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        d = self.tree.query(x, workers=self.workers)[0]
        grid = self.inside(x) if self.exterior is None else self._inside_grid(x)
        if grid.any() and self.free_tree is not None:
            d = d.copy()
            d[grid] = -self.free_tree.query(x[grid], workers=self.workers)[0]
        if self.exterior is not None:
            d = np.minimum(d, self.exterior_distance(x))
        return d

    def _inside_grid(self, x: np.ndarray) -> np.ndarray:
        """Inside an occupied cell of the grid (the exterior aside)."""
        saved, self.exterior = self.exterior, None
        try:
            return self.inside(x)
        finally:
            self.exterior = saved

    def signed_distance_gradient(self, x: np.ndarray) -> np.ndarray:
        """Unit gradient (N,3) of the ESDF, pointing away from obstacles.

        Outside: from the nearest obstacle point towards x (the exact gradient of the distance to
        a point set, away from its medial axis). Inside: from x towards the nearest free cell.
        """
        x = np.asarray(x, dtype=np.float64)
        d, p = self.nearest(x)
        g = x - p
        ins = self._inside_grid(x)
        if ins.any() and self.free_tree is not None:
            _, j = self.free_tree.query(x[ins], workers=self.workers)
            g[ins] = self.free_tree.data[j] - x[ins]
            d = d.copy()
            d[ins] = -np.linalg.norm(g[ins], axis=-1)
        n = np.linalg.norm(g, axis=-1, keepdims=True)
        g = g / np.maximum(n, 1e-12)
        if self.exterior is not None:  # where the exterior is the nearer obstacle, its gradient
            nearer = self.exterior_distance(x) < d
            g[nearer] = self._exterior_gradient(x[nearer])
        return g

    def label(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        r = np.broadcast_to(np.asarray(r, dtype=np.float64), (len(x),))
        hit = self.inside(x)
        if self.exterior is not None:  # the exterior within r
            hit |= self.exterior_distance(x) <= r
        todo = ~hit
        if self.bounds is not None:  # settle most samples from the coarse bounds, exactly
            lower, upper = self.bounds.bounds(x)
            hit |= upper <= r
            todo = ~hit & (lower <= r)
        if todo.any():
            hit[todo] = self._within(x[todo], r[todo])
        return hit.astype(np.float32)

    def _within(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        # nearest-neighbour distance <= r is exactly "some point within r", in one query; the
        # search stops at max(r), which is what makes it ~5x cheaper than a full distance query
        bound = float(np.max(r)) * (1 + 1e-9) + 1e-12
        return self.tree.query(x, distance_upper_bound=bound, workers=self.workers)[0] <= r


class CoarseDistanceBounds:
    """Exact lower and upper bounds on the distance from any x to a voxel set, from a 2x coarser EDT.

    Why: a kd-tree query costs ~10 us a point on a 500^3 bake, and the head's labels only need
    to know whether that distance is <= r. Let the coarse grid mark a cell occupied when any
    fine voxel in it is, E(c) be the exact distance between coarse centres (scipy's EDT), q the
    centre of x's coarse cell and rho the coarse half-diagonal. Every fine centre lies within rho
    of an occupied coarse centre and every occupied coarse cell holds a fine centre within rho
    of its centre, so by the triangle inequality

        E(q) - |x - q| - rho  <=  d(x)  <=  E(q) + |x - q| + rho.

    Labels whose r falls outside that interval (about 90% of them) need no query at all.
    """

    def __init__(self, occupancy: np.ndarray, lo: np.ndarray, hi: np.ndarray, factor: int = 2) -> None:
        occ = np.asarray(occupancy, dtype=bool)
        g = occ.shape[0]
        gc = -(-g // factor)
        pad = gc * factor - g
        if pad:
            occ = np.pad(occ, ((0, pad),) * 3)
        coarse = occ.reshape(gc, factor, gc, factor, gc, factor).any(axis=(1, 3, 5))
        self.lo = np.asarray(lo, dtype=np.float64)
        self.cell = (np.asarray(hi, dtype=np.float64) - self.lo) / g * factor
        self.gc = gc
        self.rho = 0.5 * float(np.linalg.norm(self.cell))
        if coarse.all():
            self.edt = np.zeros(coarse.shape, dtype=np.float32)
        else:
            self.edt = ndimage.distance_transform_edt(~coarse, sampling=self.cell).astype(np.float32)

    def bounds(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.clip(np.floor((x - self.lo) / self.cell).astype(np.int64), 0, self.gc - 1)
        q = self.lo + (idx + 0.5) * self.cell
        e = self.edt[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64)
        slack = np.linalg.norm(x - q, axis=-1) + self.rho + 1e-9
        return e - slack, e + slack


def voxel_centres(index: np.ndarray, lo: np.ndarray, hi: np.ndarray, res: int) -> np.ndarray:
    """World centres (N,3) of integer voxel indices (N,3) of a res^3 grid over lo..hi."""
    return np.asarray(lo, dtype=np.float64) + (np.asarray(index, dtype=np.float64) + 0.5) * (
        (np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)) / res)


def _six_neighbour_any(mask: np.ndarray) -> np.ndarray:
    """True where any 6-neighbour is True (outside the grid counts as False)."""
    out = np.zeros_like(mask)
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    out[:, :, 1:] |= mask[:, :, :-1]
    out[:, :, :-1] |= mask[:, :, 1:]
    return out


def surface_voxels(occupancy: np.ndarray) -> np.ndarray:
    """Occupied cells with a free 6-neighbour, or on the grid's border (nothing known beyond it)."""
    occ = np.asarray(occupancy, dtype=bool)
    border = np.ones_like(occ)
    border[1:-1, 1:-1, 1:-1] = False
    return occ & (_six_neighbour_any(~occ) | border)


def boundary_free(occupancy: np.ndarray) -> np.ndarray:
    """Free cells with an occupied 6-neighbour: the only candidates for "nearest free cell"."""
    occ = np.asarray(occupancy, dtype=bool)
    return ~occ & _six_neighbour_any(occ)


@dataclass
class Sphere:
    centre: tuple[float, float, float]
    radius: float

    def sdf(self, x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x - np.asarray(self.centre), axis=-1) - self.radius


@dataclass
class Box:
    centre: tuple[float, float, float]
    half: tuple[float, float, float]

    def sdf(self, x: np.ndarray) -> np.ndarray:
        q = np.abs(x - np.asarray(self.centre)) - np.asarray(self.half)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


@dataclass
class Cylinder:
    """A vertical (z-axis) capped cylinder: its axis at ``centre`` (x, y), from z0 to z1."""

    centre: tuple[float, float]
    radius: float
    z0: float
    z1: float

    def sdf(self, x: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(x[..., :2] - np.asarray(self.centre), axis=-1) - self.radius
        h = np.abs(x[..., 2] - (self.z0 + self.z1) / 2) - (self.z1 - self.z0) / 2
        q = np.stack((r, h), axis=-1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def shape_from_dict(d: dict) -> "Sphere | Box | Cylinder":
    """A shape of an ``environment.json`` (tools/synth): kind box (lo, hi), sphere (centre, radius)
    or cylinder (centre x, y; radius; z0, z1), world units. Errors name the field."""
    try:
        kind = d["kind"]
        if kind == "box":
            lo, hi = np.asarray(d["lo"], dtype=np.float64), np.asarray(d["hi"], dtype=np.float64)
            return Box(tuple((lo + hi) / 2), tuple((hi - lo) / 2))
        if kind == "sphere":
            return Sphere(tuple(float(v) for v in d["centre"]), float(d["radius"]))
        if kind == "cylinder":
            return Cylinder(tuple(float(v) for v in d["centre"]), float(d["radius"]), float(d["z0"]), float(d["z1"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"shape {d.get('name', '?')!r}: {e!r}") from None
    raise ValueError(f"shape {d.get('name', '?')!r}: unknown kind {kind!r} (box, sphere or cylinder)")


@dataclass
class AnalyticTruth:
    """A union of spheres, boxes and cylinders with an exact ESDF (the minimum of the shapes' SDFs:
    exact outside every shape; inside an overlap, minus the deepest single shape's depth)."""

    shapes: list = field(default_factory=list)

    @staticmethod
    def from_environment(path: str | Path) -> "AnalyticTruth":
        """The shapes of an ``environment.json`` written by ``python -m tools.synth``."""
        f = Path(path)
        try:
            prims = json.loads(f.read_text())["primitives"]
            return AnalyticTruth([shape_from_dict(d) for d in prims])
        except (OSError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{f}: not an environment's shapes ({e})") from None

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return np.min(np.stack([s.sdf(x) for s in self.shapes]), axis=0)

    def distance(self, x: np.ndarray) -> np.ndarray:
        return np.maximum(self.signed_distance(x), 0.0)

    def label(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        return (self.signed_distance(x) <= np.asarray(r)).astype(np.float32)

    def signed_distance_gradient(self, x: np.ndarray, h: float = 1e-4) -> np.ndarray:
        """Unit ESDF gradient (N,3) by central differences (exact shapes, so h can be tiny)."""
        x = np.asarray(x, dtype=np.float64)
        g = np.stack([(self.signed_distance(x + h * e) - self.signed_distance(x - h * e)) / (2 * h)
                      for e in np.eye(3)], axis=-1)
        return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
