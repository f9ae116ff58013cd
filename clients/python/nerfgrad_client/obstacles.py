"""Live obstacles a request carries: what the robot's own sensors track and no capture holds.

    from nerfgrad_client import Sphere, Box, PointCloud
    d = client.esdf("lego", points, obstacles=[Sphere([0.3, 0.0, 0.5], 0.1), PointCloud(depth_points, 0.02)])

The server merges them with the scene for that request (or, on a Plan stream, until a later step
replaces them): distance = min(scene, obstacles), the nearer one's gradient (pointing away from
it), occupancy 1 within r of a shape. Shapes are world units in the scene's frame. Both transports
take the same objects (or their JSON form, ``{"sphere": {"center": [...], "radius": r}}``); the
server judges every value and names the field it refuses (``obstacles[2].sphere.radius``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Union

import numpy as np

from .errors import InvalidArgumentError
from .proto import geometry_pb2 as pb
from .wire import WireError, encode_f32


def _v(v: Any, n: int = 3) -> list[float]:
    """``n`` floats; plain Python for lists (a set of a thousand shapes is a thousand of these)."""
    if isinstance(v, (list, tuple)) and len(v) == n:
        return [float(e) for e in v]
    return np.asarray(v, dtype=np.float64).reshape(n).tolist()


def _vec(v: Any) -> pb.Vec3:
    x, y, z = _v(v)
    return pb.Vec3(x=x, y=y, z=z)


@dataclass(frozen=True)
class Sphere:
    """A ball: ``center`` (3,), ``radius``."""

    center: Any
    radius: float

    def to_json(self) -> dict[str, Any]:
        return {"sphere": {"center": _v(self.center), "radius": float(self.radius)}}


@dataclass(frozen=True)
class Box:
    """An oriented box: ``center`` (3,), ``half_extents`` (3,) along its own axes, ``rotation`` the
    unit quaternion (w, x, y, z) taking its axes to world axes (None: axis-aligned)."""

    center: Any
    half_extents: Any
    rotation: Any = None

    def to_json(self) -> dict[str, Any]:
        body: dict[str, Any] = {"center": _v(self.center), "half_extents": _v(self.half_extents)}
        if self.rotation is not None:
            body["rotation"] = _v(self.rotation, 4)
        return {"box": body}


@dataclass(frozen=True)
class Capsule:
    """Every point within ``radius`` of the segment ``a``-``b``."""

    a: Any
    b: Any
    radius: float

    def to_json(self) -> dict[str, Any]:
        return {"capsule": {"a": _v(self.a), "b": _v(self.b), "radius": float(self.radius)}}


@dataclass(frozen=True)
class PointCloud:
    """A depth camera's points (P, 3), each grown by ``radius`` (0: the points alone)."""

    points: Any
    radius: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {"points": {"points": np.asarray(self.points, dtype=np.float64).reshape(-1, 3).tolist(),
                           "radius": float(self.radius)}}


Obstacle = Union[Sphere, Box, Capsule, PointCloud]
#: What a call's ``obstacles`` takes: shapes, or their JSON form, in any iterable.
Obstacles = Iterable[Union[Obstacle, dict]]


def _from_json(item: dict) -> Obstacle:
    if not isinstance(item, dict) or len(item) != 1:
        raise InvalidArgumentError(f"an obstacle is one of Sphere, Box, Capsule, PointCloud or a one-key dict, got "
                                   f"{item!r:.80}", status="client", field="obstacles")
    (kind, body), = item.items()
    try:
        if kind == "sphere":
            return Sphere(body["center"], body["radius"])
        if kind == "box":
            return Box(body["center"], body["half_extents"], body.get("rotation"))
        if kind == "capsule":
            return Capsule(body["a"], body["b"], body["radius"])
        if kind == "points":
            return PointCloud(body["points"], body.get("radius") or 0.0)
    except (KeyError, TypeError) as e:
        raise InvalidArgumentError(f"obstacle {kind!r} lacks {e}", status="client", field="obstacles") from None
    raise InvalidArgumentError(f"unknown obstacle kind {kind!r}: sphere, box, capsule or points", status="client",
                               field="obstacles")


def _shapes(obstacles: Obstacles) -> list[Obstacle]:
    return [o if isinstance(o, (Sphere, Box, Capsule, PointCloud)) else _from_json(o) for o in obstacles]


def to_json(obstacles: Obstacles | None) -> list[dict[str, Any]] | None:
    """The REST body's ``obstacles`` (None: leave the field out)."""
    if obstacles is None:
        return None
    try:
        return [o.to_json() for o in _shapes(obstacles)]
    except (ValueError, TypeError) as e:
        raise InvalidArgumentError(f"obstacles: {e}", status="client", field="obstacles") from None


def to_proto(obstacles: Obstacles | None) -> pb.ObstacleSet | None:
    """The gRPC ``ObstacleSet`` (None: leave the field unset; an empty iterable: set and empty)."""
    if obstacles is None:
        return None
    out = pb.ObstacleSet()
    try:
        for o in _shapes(obstacles):
            m = out.obstacles.add()
            if isinstance(o, Sphere):
                m.sphere.center.CopyFrom(_vec(o.center))
                m.sphere.radius = float(o.radius)
            elif isinstance(o, Box):
                m.box.center.CopyFrom(_vec(o.center))
                m.box.half_extents.CopyFrom(_vec(o.half_extents))
                if o.rotation is not None:
                    w, x, y, z = _v(o.rotation, 4)
                    m.box.rotation.CopyFrom(pb.Quaternion(w=w, x=x, y=y, z=z))
            elif isinstance(o, Capsule):
                m.capsule.a.CopyFrom(_vec(o.a))
                m.capsule.b.CopyFrom(_vec(o.b))
                m.capsule.radius = float(o.radius)
            else:
                m.points.CopyFrom(pb.PointCloud(points=encode_f32(o.points, 3, "points"), radius=float(o.radius)))
    except (WireError, ValueError, TypeError) as e:
        raise InvalidArgumentError(f"obstacles: {e}", status="client", field="obstacles") from None
    return out
