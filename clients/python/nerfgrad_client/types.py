"""What the client returns: numpy arrays in small named containers, the same on both transports.

Units and signs: positions, distances and radii in world (scene) units; velocities units/s;
accelerations units/s^2. ``gradient`` is the gradient of the obstacle distance and points AWAY
from the nearest obstacle; a zero gradient means no obstacle within the trained radius range.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np


@dataclass(frozen=True)
class SceneInfo:
    """A scene's metadata, the same from both transports (REST GET /scenes, gRPC ListScenes and
    GetScene carry the same fields). ``metadata`` is the full scene.json content the server exposes."""

    name: str
    units: str
    bounds_min: np.ndarray          # (3,) world units
    bounds_max: np.ndarray          # (3,)
    radius_range: tuple[float, float]  # world units: valid occupancy radii
    distance_method: str
    default_params: dict[str, float] = field(default_factory=dict)  # every RMP parameter a motion call starts from
    max_points: int | None = None   # the most points (robot states) one request may carry on this server
    metadata: dict[str, Any] = field(default_factory=dict)
    version: str = ""               # a hash of the scene's scene.json and weights ("" from a server without versions)
    lipschitz: float | None = None  # measured bound L: |d(x) - d(y)| <= L |x - y| (None: never measured)
    #: the scene's distance table (the accelerated path; None: none): resolution, margin (world
    #: units), memory_bytes, error against the head, false_free_vs_head
    table: dict[str, Any] | None = None


@dataclass(frozen=True)
class BoxAnswer:
    """A box query's answer: the distance on every node of the box, node (i, j, k) at
    lo + (hi - lo) * (i/(nx-1), j/(ny-1), k/(nz-1)) (an axis of one node: lo), world units."""

    distance: np.ndarray             # (nx, ny, nz) float32, world units
    gradient: np.ndarray | None      # (nx, ny, nz, 3) float32, pointing away from obstacles; None unless asked
    lo: np.ndarray                   # (3,) the box's corners as asked
    hi: np.ndarray
    method: str                      # the distance method that answered ("table": the accelerated path)
    scene_version: str

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.distance.shape)  # type: ignore[return-value]

    def nodes(self) -> np.ndarray:
        """The nodes' coordinates, (nx, ny, nz, 3) float64, world units."""
        axes = [np.full(1, self.lo[a]) if n == 1 else self.lo[a] + (self.hi[a] - self.lo[a]) * np.arange(n) / (n - 1)
                for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


class Distances(NamedTuple):
    """Distance and gradient at N points."""

    distance: np.ndarray  # (N,) float32, world units
    gradient: np.ndarray  # (N, 3) float32, grad d, pointing away from obstacles


class VersionedDistance(NamedTuple):
    """Distance at N points, with the version of the scene that computed it (what a cache keys on)."""

    distance: np.ndarray  # (N,) float32, world units
    scene_version: str    # SceneInfo.version of the scene that answered


class RmpResult(NamedTuple):
    """One motion-policy evaluation for B robots."""

    acceleration: np.ndarray  # (B, 3) units/s^2
    distance: np.ndarray      # (B,) units, at each robot's position
    gradient: np.ndarray      # (B, 3) grad d at each position, pointing away from obstacles


class PlanStep(NamedTuple):
    """The answer to one state sent on a plan stream."""

    acceleration: np.ndarray  # (3,) units/s^2: apply until the next tick
    distance: float           # units, at the sent position
    gradient: np.ndarray      # (3,) grad d, pointing away from obstacles
    seq: int                  # 0-based index of the state this answers, on the stream that answered it
    target: np.ndarray | None = None  # (3,) units: where the goal attractor pulled (the goal without a guide)
    reconnects: int = 0       # plan_stream(reconnect=True): streams reopened so far (seq restarts at 0 on each)


@dataclass(frozen=True)
class Rollout:
    """A server-side rollout from start to goal (REST /plan, gRPC Rollout)."""

    status: str                # "reached" | "collided" | "max_steps" | "stalled"
    positions: np.ndarray      # (S+1, 3) units, the state at each evaluation
    velocities: np.ndarray     # (S+1, 3) units/s
    accelerations: np.ndarray  # (S, 3) units/s^2, applied from state t to t+1
    distance: np.ndarray       # (S+1,) units, at each position
    min_clearance: float       # units
    path_length: float         # units
    steps: int                 # S
