"""The gRPC adapter (grpc.aio): proto/nerfgrad/v1/geometry.proto over the shared data plane.

Thin on purpose, like api/rest.py: each RPC decodes its message into numpy arrays and plain
values, calls the one :class:`~nerfgrad.dataplane.GeometryService` (the same engines, batchers and
validation rules as REST), and encodes the answer. The stubs are the client package's
(``nerfgrad_client._proto``), generated once from the one .proto, so server and client cannot
disagree on the contract; so is the float32 byte layout (``nerfgrad_client._wire``).

Errors: a :class:`~nerfgrad.validation.ServiceError` carries its gRPC code (INVALID_ARGUMENT,
NOT_FOUND, RESOURCE_EXHAUSTED, UNAVAILABLE with a ``retry-after-ms`` trailer) and its message;
undecodable bytes are INVALID_ARGUMENT. Deadlines and cancellation are grpc.aio's: the handler
task is cancelled, which cancels its pending batcher request (dropped before it is computed) and
stops a rollout at its next step. Health (grpc.health.v1) and reflection are served beside it.

Units: world (scene) units in and out; gradients point away from obstacles.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass
from functools import wraps
from typing import Any, AsyncIterator, Awaitable, Callable

import grpc
import grpc.aio
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from nerfgrad import metrics
from nerfgrad.dataplane import GeometryService
from nerfgrad.motion import policy
from nerfgrad.validation import InvalidArgument, Overloaded, ServiceError
from nerfgrad_client._proto import geometry_pb2 as pb
from nerfgrad_client._proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client._wire import WireError, decode_f32, encode_f32, params_dict, vec3

log = logging.getLogger("nerfgrad.grpc")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Geometry"].full_name  # "nerfgrad.v1.Geometry"
#: Explicit message-size limits, both directions (the client sets the same): 64 MiB holds the
#: largest batch the data plane admits (100,000 points = 1.2 MB of float32) many times over.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
RETRY_AFTER_KEY = "retry-after-ms"
#: States per RolloutChunk message: 256 states = 10 KB, so a long rollout streams steadily.
ROLLOUT_CHUNK = 256


def _code(err: ServiceError) -> grpc.StatusCode:
    return getattr(grpc.StatusCode, err.grpc_code, grpc.StatusCode.INTERNAL)


async def _abort(context: grpc.aio.ServicerContext, e: Exception) -> None:
    """Abort the call with the status an error maps to (raises)."""
    if isinstance(e, WireError):
        e = InvalidArgument(str(e))
    if isinstance(e, ServiceError):
        trailing = ((RETRY_AFTER_KEY, str(int(1000 * e.retry_after_s))),) if isinstance(e, Overloaded) else ()
        await context.abort(_code(e), e.detail, trailing_metadata=trailing)
    log.exception("internal error in a gRPC call")
    await context.abort(grpc.StatusCode.INTERNAL, f"internal error: {type(e).__name__}")


def _observe(method: str, t0: float, context: grpc.aio.ServicerContext) -> None:
    code = context.code() if hasattr(context, "code") else None
    status = code.name if isinstance(code, grpc.StatusCode) else "OK" if code is None else str(code)
    metrics.REQUESTS.labels("grpc", method, status).inc()
    metrics.LATENCY.labels("grpc", method).observe(time.perf_counter() - t0)


def _unary(fn: Callable[..., Awaitable[Any]]) -> Callable[..., Awaitable[Any]]:
    """Error mapping and metrics for a unary handler."""
    method = fn.__name__

    @wraps(fn)
    async def handler(self: "GeometryServicer", request: Any, context: grpc.aio.ServicerContext) -> Any:
        t0 = time.perf_counter()
        try:
            return await fn(self, request, context)
        except (ServiceError, WireError) as e:
            await _abort(context, e)
        except (asyncio.CancelledError, grpc.aio.AbortError):
            raise
        except Exception as e:  # noqa: BLE001 - reported as INTERNAL, logged
            await _abort(context, e)
        finally:
            _observe(method, t0, context)

    return handler


def _points(data: bytes, field: str = "points") -> np.ndarray:
    """float32 points from bytes: (N, 3) when the length is whole rows, else left 1-D so that the
    shared validation rejects the shape with the same message as REST. Only a length that is
    not whole float32 values fails here (it cannot be decoded at all)."""
    flat = decode_f32(data, None, field).copy()  # a writable array of our own, not the message's buffer
    return flat.reshape(-1, 3) if flat.size % 3 == 0 else flat


_DONE, _DRAINED = object(), object()
_DRAIN_MESSAGE = "server is shutting down: reconnect (to another replica) and continue"


async def _next_unless(requests: AsyncIterator[Any], stop: asyncio.Future) -> Any:
    """The stream's next message; _DONE when the client half-closed; _DRAINED if ``stop`` came
    first (the pending read is then cancelled: the call is about to be aborted)."""
    if stop.done():
        return _DRAINED
    read = asyncio.ensure_future(anext(requests))
    try:
        await asyncio.wait((read, stop), return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:  # the call was cancelled (client gone, deadline): leave nothing behind
        read.cancel()
        raise
    if not read.done():
        read.cancel()
        return _DRAINED
    try:
        return read.result()
    except StopAsyncIteration:
        return _DONE


def _vec(m: pb.Vec3) -> list[float]:
    return [m.x, m.y, m.z]


class GeometryServicer(pb_grpc.GeometryServicer):
    """nerfgrad.v1.Geometry over a :class:`GeometryService`."""

    def __init__(self, service: GeometryService) -> None:
        self.service = service
        self.draining = asyncio.Event()  # set by GrpcServer.stop(): Plan streams end after their tick
        self.open_streams = 0  # Plan and Rollout calls in progress

    def _scene_message(self, name: str) -> pb.Scene:
        meta = self.service.describe(name)
        s = self.service.scene(name)
        defaults = policy.params_for(self.service, name, None).to_dict()
        return pb.Scene(name=s.name, units=s.units, bounds_min=vec3(s.bounds.lo), bounds_max=vec3(s.bounds.hi),
                        radius_min=s.radius_range.world[0], radius_max=s.radius_range.world[1],
                        distance_method=s.distance.method, max_points=self.service.limits.max_points,
                        default_params=pb.RmpParams(**{k: float(v) for k, v in defaults.items()}),
                        metadata_json=json.dumps(meta, sort_keys=True))

    @_unary
    async def ListScenes(self, request: pb.ListScenesRequest, context: grpc.aio.ServicerContext) -> pb.ListScenesResponse:
        return pb.ListScenesResponse(scenes=[self._scene_message(n) for n in self.service.scene_names])

    @_unary
    async def GetScene(self, request: pb.GetSceneRequest, context: grpc.aio.ServicerContext) -> pb.Scene:
        return self._scene_message(request.scene)

    @_unary
    async def Occupancy(self, request: pb.OccupancyRequest, context: grpc.aio.ServicerContext) -> pb.OccupancyResponse:
        self.service.scene(request.scene)
        pts = _points(request.points)
        radius = request.radius if request.HasField("radius") else None
        radii = decode_f32(request.radii, None, "radii") if request.radii else None
        p = await self.service.occupancy(request.scene, pts, radius=radius, radii=radii)
        return pb.OccupancyResponse(probability=encode_f32(p))

    @_unary
    async def Esdf(self, request: pb.EsdfRequest, context: grpc.aio.ServicerContext) -> pb.EsdfResponse:
        self.service.scene(request.scene)
        d = await self.service.esdf(request.scene, _points(request.points), request.method or None)
        return pb.EsdfResponse(distance=encode_f32(d))

    @_unary
    async def Gradient(self, request: pb.GradientRequest, context: grpc.aio.ServicerContext) -> pb.GradientResponse:
        self.service.scene(request.scene)
        d, g = await self.service.gradient(request.scene, _points(request.points), request.method or None)
        return pb.GradientResponse(distance=encode_f32(d), gradient=encode_f32(g))

    # --- motion policies ---------------------------------------------------------------------

    @_unary
    async def RmpStep(self, request: pb.RmpStepRequest, context: grpc.aio.ServicerContext) -> pb.RmpStepResponse:
        self.service.scene(request.scene)
        if not request.states:
            raise InvalidArgument("'states' is empty: give at least one robot state", field="states")
        for i, st in enumerate(request.states):
            for name in ("position", "goal"):
                if not st.HasField(name):
                    raise InvalidArgument(f"states[{i}] has no '{name}'", field=f"states.{name}")
        cols = [[_vec(st.position) for st in request.states], [_vec(st.velocity) for st in request.states],
                [_vec(st.goal) for st in request.states]]
        params = params_dict(request.params) if request.HasField("params") else None
        a = await policy.rmp(self.service, request.scene, *cols, params=params)
        return pb.RmpStepResponse(results=[
            pb.RmpResult(acceleration=vec3(acc), distance=float(d), gradient=vec3(g))
            for acc, d, g in zip(a.acceleration, a.distance, a.gradient)])

    async def Plan(self, requests: AsyncIterator[pb.PlanRequest],
                   context: grpc.aio.ServicerContext) -> AsyncIterator[pb.PlanResponse]:
        """Closed loop: answer each state, in order, until the client half-closes.

        The stream holds nothing but its scene name, goal and parameters between ticks; a
        cancelled stream (client gone, deadline) cancels its one pending batcher request.
        """
        t0 = time.perf_counter()
        self.open_streams += 1
        seq = 0
        scene: str | None = None
        goal: list[float] | None = None
        params = None
        guide: policy.StreamGuide | None = None
        requests = aiter(requests)
        drained = asyncio.ensure_future(self.draining.wait())
        try:
            while True:
                req = await _next_unless(requests, drained)
                if req is _DONE:
                    break
                if req is _DRAINED:  # an idle stream when the server drains: end it now, not at the grace
                    await context.abort(grpc.StatusCode.UNAVAILABLE, _DRAIN_MESSAGE)
                if seq == 0:
                    if not req.scene:
                        raise InvalidArgument("the first Plan message must name the 'scene'", field="scene")
                    scene = self.service.scene(req.scene).name
                    if not req.HasField("goal"):
                        raise InvalidArgument("the first Plan message must give the 'goal'", field="goal")
                elif req.scene and req.scene != scene:
                    raise InvalidArgument(f"a Plan stream stays on one scene: opened on '{scene}', got "
                                          f"'{req.scene}'", field="scene")
                assert scene is not None
                if seq == 0:
                    guide = policy.StreamGuide(self.service, scene, req.guide or None)
                elif req.guide and guide is not None and req.guide != guide.kind:
                    raise InvalidArgument(f"a Plan stream keeps its guide: opened with '{guide.kind}', got "
                                          f"'{req.guide}'", field="guide")
                if seq == 0 or req.HasField("params"):
                    params = policy.params_for(self.service, scene,
                                               params_dict(req.params) if req.HasField("params") else None)
                if not req.HasField("position"):
                    raise InvalidArgument(f"Plan message {seq} has no 'position'", field="position")
                position = _vec(req.position)
                assert guide is not None
                if req.HasField("goal"):
                    goal = _vec(req.goal)
                    await guide.set_goal(position, goal)
                target = guide.target(position)
                a = await policy.rmp(self.service, scene, [position], [_vec(req.velocity)], [target], params)
                yield pb.PlanResponse(acceleration=vec3(a.acceleration[0]), distance=float(a.distance[0]),
                                      gradient=vec3(a.gradient[0]), seq=seq, target=vec3(target))
                seq += 1
                if self.draining.is_set():
                    await context.abort(grpc.StatusCode.UNAVAILABLE, _DRAIN_MESSAGE)
        except (ServiceError, WireError) as e:
            await _abort(context, e)
        except (asyncio.CancelledError, grpc.aio.AbortError):
            raise
        except Exception as e:  # noqa: BLE001
            await _abort(context, e)
        finally:
            drained.cancel()
            self.open_streams -= 1
            _observe("Plan", t0, context)

    async def Rollout(self, request: pb.RolloutRequest,
                      context: grpc.aio.ServicerContext) -> AsyncIterator[pb.RolloutResponse]:
        """REST /plan's rollout, streamed as chunks of states and then the summary."""
        t0 = time.perf_counter()
        self.open_streams += 1
        try:
            self.service.scene(request.scene)
            r = await policy.plan(
                self.service, request.scene, [_vec(request.start)], [_vec(request.goal)],
                dt=request.dt if request.HasField("dt") else None,
                max_steps=request.max_steps if request.HasField("max_steps") else None,
                tolerance=request.tolerance if request.HasField("tolerance") else None,
                params=params_dict(request.params) if request.HasField("params") else None,
                guide=request.guide or None)
            tr = r.trajectory(0)
            n = tr["positions"].shape[0]
            for a in range(0, n, ROLLOUT_CHUNK):
                b = min(n, a + ROLLOUT_CHUNK)
                yield pb.RolloutResponse(chunk=pb.RolloutChunk(
                    first_step=a, positions=encode_f32(tr["positions"][a:b].numpy()),
                    velocities=encode_f32(tr["velocities"][a:b].numpy()),
                    distance=encode_f32(tr["distance"][a:b].numpy()),
                    accelerations=encode_f32(tr["accelerations"][a:b].numpy())))
            yield pb.RolloutResponse(summary=pb.RolloutSummary(
                status=r.status[0], steps=int(r.steps[0]), min_clearance=float(r.min_clearance[0]),
                path_length=float(r.path_length[0])))
        except (ServiceError, WireError) as e:
            await _abort(context, e)
        except (asyncio.CancelledError, grpc.aio.AbortError):
            raise
        except Exception as e:  # noqa: BLE001
            await _abort(context, e)
        finally:
            self.open_streams -= 1
            _observe("Rollout", t0, context)


# ----------------------------------------------------------------------------------------------
# The server: Geometry + health + reflection, explicit limits, graceful drain.


@dataclass(frozen=True)
class GrpcConfig:
    host: str = "127.0.0.1"
    port: int = 50051  # 0: any free port (tests)
    max_message_bytes: int = MAX_MESSAGE_BYTES
    max_concurrent_streams: int = 1024  # HTTP/2 streams per connection
    drain_grace_s: float = 5.0  # how long stop() lets in-flight calls finish before cancelling them


class GrpcServer:
    """grpc.aio server for one :class:`GeometryService`, in the caller's event loop.

    ``start()`` binds and returns the port, and reports SERVING on the health service once the
    data plane is ready. ``stop()`` drains: health goes NOT_SERVING (load balancers stop
    sending), open Plan streams end after their current tick with UNAVAILABLE so their clients
    reconnect elsewhere, in-flight unary calls and rollouts get ``drain_grace_s`` to finish,
    then the rest is cancelled. Stop the data plane only after this.
    """

    def __init__(self, service: GeometryService, config: GrpcConfig = GrpcConfig()) -> None:
        self.service = service
        self.config = config
        self.servicer = GeometryServicer(service)
        self.health = health.aio.HealthServicer()
        self.port: int | None = None
        opts = [("grpc.max_send_message_length", config.max_message_bytes),
                ("grpc.max_receive_message_length", config.max_message_bytes),
                ("grpc.max_concurrent_streams", config.max_concurrent_streams),
                ("grpc.so_reuseport", 0)]
        self.server = grpc.aio.server(options=opts)
        pb_grpc.add_GeometryServicer_to_server(self.servicer, self.server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
            self.server)

    async def start(self) -> int:
        address = f"{self.config.host}:{self.config.port}"
        port = self.server.add_insecure_port(address)
        if port == 0:
            raise OSError(f"gRPC could not bind {address}")
        await self.server.start()
        self.port = port
        await self.set_serving(self.service.ready)
        log.info("gRPC listening on %s:%d", self.config.host, port)
        return port

    async def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def stop(self, grace: float | None = None) -> None:
        grace = self.config.drain_grace_s if grace is None else grace
        await self.health.enter_graceful_shutdown()
        self.servicer.draining.set()
        await self.server.stop(grace)

    async def wait_for_termination(self) -> None:
        await self.server.wait_for_termination()


class _Disabled:
    """What :func:`side_server` gives when ``--grpc-port`` is not set: nothing to run."""

    async def start(self) -> None:
        return None

    async def stop(self, grace_s: float) -> None:
        return None


def side_server(service: GeometryService, cfg: Any) -> GrpcServer | _Disabled:
    """The factory server.py's SIDE_SERVERS calls: gRPC on ``cfg.host:cfg.grpc_port``, beside REST,
    over the same data plane (``cfg`` is a :class:`nerfgrad.server.ServeConfig`)."""
    if cfg.grpc_port is None:
        return _Disabled()
    return GrpcServer(service, GrpcConfig(host=cfg.host, port=cfg.grpc_port,
                                          drain_grace_s=getattr(cfg, "shutdown_grace_s", GrpcConfig.drain_grace_s)))
