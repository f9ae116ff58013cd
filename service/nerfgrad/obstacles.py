"""Live obstacles: exact signed distances, gradients and occupancy of shapes a request carries.

A scene is a snapshot; people, carts and other robots that no capture holds travel with the
request instead (the service stays stateless). This module is the math of those shapes, kept
apart from the service (numpy and scipy only) so that validation, the data plane and the motion
requests share one definition:

- ``sphere`` (center, radius), ``box`` (center, half extents, rotation as a unit quaternion
  w, x, y, z taking box axes to world axes), ``capsule`` (segment a-b, radius) and ``points``
  (a point cloud, each point grown by one radius: what a depth camera sees);
- :meth:`Obstacles.distance_and_gradient` answers the exact signed distance to the union of all
  shapes (negative inside one, world units) and its gradient, a unit vector pointing AWAY from the
  nearest shape, the service's sign convention. Where the direction is undefined (the centre of a
  sphere, a point of a cloud with radius 0 at the query itself, the axis of a capsule) the
  gradient is +z: any unit vector is a valid choice there and a fixed one keeps answers
  reproducible;
- :func:`merge` combines a scene's answer with the obstacles': distance = min(scene, obstacles),
  and the gradient of whichever is nearer. At a tie the scene's gradient is kept (the comparison
  is strict). Why that is safe for the motion policy: the distance itself is the true minimum
  either way, so the collision check, the obstacle metric's weight and the damping all see the
  nearest surface; only the push direction at the tie set (the medial surface between two
  obstacles, of measure zero) is one of the two valid "away" directions, and a step along it
  leaves the tie set, after which the nearer one's gradient is used;
- :func:`merge_occupancy`: P(obstacle within r of x) = 1 - (1 - P_scene)(1 - P_obstacles), with
  P_obstacles exact for the shapes: 1 where the signed distance is at most r, else 0.

Point clouds are answered through a k-d tree (scipy's cKDTree, built once per cloud on first use,
O(P log P)), so a query costs O(log P) per point, never a dense P x N sum. Dense shapes (spheres,
boxes, capsules) are evaluated in chunks that bound the temporary memory to about
:data:`CHUNK_ELEMENTS` point-shape pairs. Lengths in world units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

#: The most point-shape pairs one chunk of a dense evaluation holds (x 3 components x 8 bytes:
#: about 6 MB of temporaries).
CHUNK_ELEMENTS = 1 << 18
#: The shape kinds, as requests tag them.
KINDS = ("sphere", "box", "capsule", "points")
_UP = np.array([0.0, 0.0, 1.0])


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@dataclass(frozen=True)
class Cloud:
    """One point cloud: points (P, 3) float64, world units, each grown by ``radius``."""

    points: np.ndarray
    radius: float

    @cached_property
    def tree(self) -> cKDTree:
        """The k-d tree, built on first use (in whatever thread asks first: the data plane asks
        from a worker thread, so a large cloud never holds the event loop)."""
        return cKDTree(self.points)


def _unit(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """v / n per row, +z where n is 0 (the direction is undefined there)."""
    out = np.empty_like(v)
    zero = n <= 0
    np.divide(v, np.where(zero, 1.0, n)[..., None], out=out)
    out[zero] = _UP
    return out


@dataclass(frozen=True)
class Obstacles:
    """A set of shapes, world units (already checked: :func:`nerfgrad.validation.check_obstacles`)."""

    sphere_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sphere_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    #: (B, 3, 3): world-from-box rotations
    box_rotation: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    capsule_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    capsule_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    capsule_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    clouds: tuple[Cloud, ...] = ()

    @property
    def shapes(self) -> int:
        """Spheres, boxes and capsules (the densely evaluated shapes)."""
        return len(self.sphere_radius) + len(self.box_half) + len(self.capsule_radius)

    @property
    def cloud_points(self) -> int:
        return sum(len(c.points) for c in self.clouds)

    @property
    def empty(self) -> bool:
        return self.shapes == 0 and not self.clouds

    def __len__(self) -> int:
        return self.shapes + len(self.clouds)

    def prepare(self) -> "Obstacles":
        """Build every cloud's k-d tree now (call it off the event loop for a large cloud)."""
        for c in self.clouds:
            _ = c.tree
        return self

    # --- the field ---------------------------------------------------------------------------

    def distance_and_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance to the nearest shape (N,) and its unit gradient (N, 3), float64, world
        units; +inf and a zero gradient where there is no shape at all."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        best = np.full(len(x), np.inf)
        grad = np.zeros((len(x), 3))
        for fn, arrays in ((_spheres, (self.sphere_center, self.sphere_radius)),
                           (_boxes, (self.box_center, self.box_half, self.box_rotation)),
                           (_capsules, (self.capsule_a, self.capsule_b, self.capsule_radius))):
            m = len(arrays[0])
            if m == 0:
                continue
            step = max(1, CHUNK_ELEMENTS // m)
            for i in range(0, len(x), step):
                d, g = fn(x[i:i + step], *arrays)
                _keep_nearer(best[i:i + step], grad[i:i + step], d, g)
        for c in self.clouds:
            dist, idx = c.tree.query(x, k=1)
            _keep_nearer(best, grad, dist - c.radius, _unit(x - c.points[idx], dist))
        return best, grad

    def distance(self, x: np.ndarray) -> np.ndarray:
        return self.distance_and_gradient(x)[0]

    def occupancy(self, x: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """P(an obstacle within ``radius`` of x) for the shapes: exactly 1 or 0 (N,) float64."""
        return (self.distance(x) <= np.asarray(radius, dtype=np.float64)).astype(np.float64)


def _keep_nearer(best: np.ndarray, grad: np.ndarray, d: np.ndarray, g: np.ndarray) -> None:
    nearer = d < best
    best[nearer] = d[nearer]
    grad[nearer] = g[nearer]


def _pick(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, the nearest shape per row) of a distance matrix (n, M)."""
    return np.arange(len(d)), d.argmin(1)


def _spheres(x: np.ndarray, c: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest sphere per point by a distance matrix (scipy's cdist), then its exact distance
    and gradient for that one alone: the (n, M, 3) differences are never formed."""
    rows, k = _pick(cdist(x, c) - r[None])
    diff = x - c[k]
    n = np.linalg.norm(diff, axis=1)
    return n - r[k], _unit(diff, n)


def _boxes(x: np.ndarray, c: np.ndarray, h: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Oriented boxes: p = R^T (x - c) in box axes, q = |p| - h; outside the distance is
    |max(q, 0)|, inside max(q) (negative), the gradient the direction of the nearest face or
    edge, rotated back to world axes (for the nearest box alone)."""
    # R^T (x - c) for every box as one matrix product: x @ [R_1 | R_2 | ...] - [c_1 R_1 | ...]
    m = len(c)
    R = rot.transpose(1, 0, 2).reshape(3, 3 * m)  # R[:, 3m + i] = rot[m][:, i]
    cR = np.einsum("mj,mji->mi", c, rot).reshape(-1)
    p = (x @ R - cR[None]).reshape(len(x), m, 3)
    q = np.abs(p) - h[None]
    n_out = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    rows, k = _pick(np.where(n_out > 0, n_out, q.max(-1)))
    p, q, n_out = p[rows, k], q[rows, k], n_out[rows, k]  # (n, 3), (n, 3), (n,)
    sign = np.where(p < 0, -1.0, 1.0)
    inside = n_out <= 0
    d = np.where(inside, q.max(-1), n_out)
    g_local = _unit(sign * np.maximum(q, 0.0), n_out)
    if inside.any():
        face = q.argmax(-1)
        g_in = np.zeros_like(p)
        g_in[np.arange(len(p)), face] = sign[np.arange(len(p)), face]
        g_local = np.where(inside[:, None], g_in, g_local)
    return d, np.einsum("nij,nj->ni", rot[k], g_local)


def _capsules(x: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest capsule per point by matrix products (|x - a|^2, (x - a).ab, the clamped
    parameter t), then its exact distance and gradient for that one alone."""
    ab = b - a
    L2 = (ab * ab).sum(-1)
    xa_ab = x @ ab.T - (a * ab).sum(-1)[None]  # (n, M): (x - a).ab
    t = np.clip(np.divide(xa_ab, L2[None], out=np.zeros_like(xa_ab), where=L2[None] > 0), 0, 1)
    d2 = cdist(x, a, "sqeuclidean") - 2 * t * xa_ab + t * t * L2[None]
    rows, k = _pick(np.sqrt(np.maximum(d2, 0.0)) - r[None])
    diff = x - a[k] - t[rows, k][:, None] * ab[k]
    n = np.linalg.norm(diff, axis=1)
    return n - r[k], _unit(diff, n)


# --- merging with a scene's answers ----------------------------------------------------------

def merge(d_scene: np.ndarray, g_scene: np.ndarray | None, d_obs: np.ndarray,
          g_obs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """(min(scene, obstacles), the nearer one's gradient), float32; the scene's at a tie (see the
    module docstring for why that is safe)."""
    d_scene = np.asarray(d_scene, dtype=np.float32)
    d_obs32 = np.asarray(d_obs, dtype=np.float32)  # compared as sent: a tie is a tie in the answer
    nearer = d_obs32 < d_scene
    d = np.where(nearer, d_obs32, d_scene)
    if g_scene is None or g_obs is None:
        return d, None
    return d, np.where(nearer[:, None], g_obs, g_scene).astype(np.float32)


def merge_occupancy(p_scene: np.ndarray, p_obs: np.ndarray) -> np.ndarray:
    """1 - (1 - P_scene)(1 - P_obstacles), float32."""
    return (1.0 - (1.0 - np.asarray(p_scene, dtype=np.float64)) * (1.0 - p_obs)).astype(np.float32)


def distance_function(obstacles: "Obstacles | None") -> Callable[[np.ndarray], np.ndarray] | None:
    """The obstacles' distance as a plain function of world points (what the guide grid takes, so
    that the motion math need not know this module), or None without obstacles."""
    if obstacles is None or obstacles.empty:
        return None
    return obstacles.distance


def tree_work(points: int) -> float:
    """Point evaluations' worth of building a k-d tree over ``points``: P log2 P steps at 25-40 ns
    each (measured here), counted as 1/8 of a ~0.4 us network pass, a little above that."""
    return points * math.log2(points + 1) / 8 if points else 0.0
