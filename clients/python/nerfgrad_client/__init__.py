"""nerfgrad-client: call a nerfgrad geometry service from a planner, over HTTP or gRPC.

    from nerfgrad_client import Client, GrpcClient
    with GrpcClient("127.0.0.1:50051") as c:
        d, g = c.gradient("lego", points)            # (N,), (N, 3): numpy in and out
        for step in c.plan_stream("lego", states(), goal=goal):
            ...                                      # step.acceleration, units/s^2

Twins: :class:`Client` / :class:`AsyncClient` (HTTP, httpx) and :class:`GrpcClient` /
:class:`AsyncGrpcClient` (gRPC) have the same query methods and raise the same typed errors
(:mod:`nerfgrad_client.errors`). No torch.

:class:`DistanceCache` (and :class:`AsyncDistanceCache`) wraps any of them for planners that check
states and motions one at a time: it proves most of them free or occupied from answers it already
holds (the distance's Lipschitz bound) and asks the server, batched, only where it cannot.

Units and signs: positions, distances and radii in world (scene) units, velocities in units/s,
accelerations in units/s^2. ``gradient`` is the gradient of the obstacle distance and points
AWAY from the nearest obstacle.

Live obstacles (:class:`Sphere`, :class:`Box`, :class:`Capsule`, :class:`PointCloud`) travel with
any query or motion call (``obstacles=``) and merge with the scene for that call, or on a Plan
stream until a step replaces them.
"""

from .cache import AsyncDistanceCache, CacheStats, DistanceCache, SceneVersionChanged
from .errors import (DeadlineExceededError, InvalidArgumentError, NerfgradError, NotFoundError, OverloadedError,
                     ServerError, TooLargeError, TransportError)
from .grpc_client import AsyncGrpcClient, AsyncPlanStream, GrpcClient, PlanStream
from .http_client import AsyncClient, Client
from .obstacles import Box, Capsule, PointCloud, Sphere
from .types import BoxAnswer, Distances, PlanStep, RmpResult, Rollout, SceneInfo, VersionedDistance

__version__ = "0.1.0"

__all__ = [
    "AsyncClient", "AsyncDistanceCache", "AsyncGrpcClient", "AsyncPlanStream", "Box", "BoxAnswer", "CacheStats",
    "Capsule", "Client", "PointCloud", "Sphere",
    "DeadlineExceededError", "DistanceCache", "Distances", "GrpcClient", "InvalidArgumentError", "NerfgradError",
    "NotFoundError", "OverloadedError", "PlanStep", "PlanStream", "RmpResult", "Rollout", "SceneInfo",
    "SceneVersionChanged", "ServerError", "TooLargeError", "TransportError", "VersionedDistance",
]
