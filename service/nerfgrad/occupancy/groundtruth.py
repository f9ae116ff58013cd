"""Ground truth for the head: "is there an obstacle within r of x?" and the signed distance.

Pluggable so that the same training and evaluation code runs on the kd-tree over baked NeRF
points (the paper), on any point cloud, and on analytic shapes with exact answers (tests).
All coordinates and distances are world units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree


class GroundTruth(Protocol):
    def distance(self, x: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) from points (N,3) to the nearest obstacle point."""

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """ESDF (N,): positive outside, negative inside obstacles."""

    def label(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """1.0 where an obstacle lies within r of x, else 0.0."""


class PointCloudTruth:
    """Obstacles are the given points (e.g. NeRF samples above a density threshold).

    Inside/outside comes from an optional boolean occupancy grid over ``lo..hi`` (the grid the
    points were baked on): the ESDF inside is minus the distance to the nearest free cell.
    Without a grid everything is outside and the ESDF is the unsigned distance.
    """

    def __init__(self, points: np.ndarray, occupancy: np.ndarray | None = None,
                 lo: np.ndarray | None = None, hi: np.ndarray | None = None, workers: int = -1) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3 or len(self.points) == 0:
            raise ValueError(f"need a non-empty (N,3) point set, got shape {self.points.shape}")
        self.tree = cKDTree(self.points)
        self.workers = workers
        self.occupancy = occupancy
        if occupancy is not None:
            self.lo = np.asarray(lo, dtype=np.float64)
            self.hi = np.asarray(hi, dtype=np.float64)
            g = occupancy.shape[0]
            cell = (self.hi - self.lo) / g
            free = np.argwhere(~occupancy)
            self.free_tree = cKDTree(self.lo + (free + 0.5) * cell) if len(free) else None

    def distance(self, x: np.ndarray) -> np.ndarray:
        return self.tree.query(np.asarray(x, dtype=np.float64), workers=self.workers)[0]

    def inside(self, x: np.ndarray) -> np.ndarray:
        if self.occupancy is None:
            return np.zeros(len(x), dtype=bool)
        g = self.occupancy.shape[0]
        u = (np.asarray(x) - self.lo) / (self.hi - self.lo)
        ok = np.all((u >= 0) & (u < 1), axis=-1)
        idx = np.clip((u * g).astype(int), 0, g - 1)
        return ok & self.occupancy[idx[:, 0], idx[:, 1], idx[:, 2]]

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        d = self.distance(x)
        ins = self.inside(x)
        if ins.any() and self.free_tree is not None:
            d = d.copy()
            d[ins] = -self.free_tree.query(np.asarray(x)[ins], workers=self.workers)[0]
        return d

    def label(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        # nearest-neighbour distance <= r is exactly "some point within r", in one query
        return (self.distance(x) <= np.asarray(r)).astype(np.float32)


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
class AnalyticTruth:
    """A union of spheres and boxes with an exact ESDF (the minimum of the shapes' SDFs)."""

    shapes: list = field(default_factory=list)

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return np.min(np.stack([s.sdf(x) for s in self.shapes]), axis=0)

    def distance(self, x: np.ndarray) -> np.ndarray:
        return np.maximum(self.signed_distance(x), 0.0)

    def label(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        return (self.signed_distance(x) <= np.asarray(r)).astype(np.float32)
