"""The gRPC adapter (grpc.aio): proto/nerfgrad/v1/geometry.proto over the shared data plane.

Thin on purpose, like api/rest.py: each RPC decodes its message into numpy arrays and plain
values, calls the one :class:`~nerfgrad.serving.dataplane.GeometryService` (the same engines, batchers and
validation rules as REST), and encodes the answer. The stubs are the client package's
(``nerfgrad_client.proto``), generated once from the one .proto, so server and client cannot
disagree on the contract; so is the float32 byte layout (``nerfgrad_client.wire``).

Errors: a :class:`~nerfgrad.validation.ServiceError` carries its gRPC code (INVALID_ARGUMENT,
NOT_FOUND, RESOURCE_EXHAUSTED, UNAVAILABLE with a ``retry-after-ms`` trailer) and its message;
undecodable bytes are INVALID_ARGUMENT. Deadlines and cancellation are grpc.aio's: the handler
task is cancelled, which cancels its pending batcher request (dropped before it is computed) and
stops a rollout at its next step. Health (grpc.health.v1) and reflection are served beside it.

Units: world (scene) units in and out; gradients point away from obstacles.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from dataclasses import replace
from functools import wraps
from typing import Any, AsyncIterator, Awaitable, Callable

import grpc
import grpc.aio
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from nerfgrad.serving import metrics
from nerfgrad.api import errors
# the torch-free pieces, apart so that bench.echo's floor servers can use them without the engine
from nerfgrad.api.grpc_base import _DONE, _DRAINED, GrpcConfig, _Messages, server_options
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.serving.motion import Robot, Tick
from nerfgrad.validation import InvalidArgument, Overloaded, ServiceError
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.wire import (
    FIELD_KEY,
    REQUEST_ID_KEY,
    RETRY_AFTER_KEY,
    VERSION_KEY,
    WireError,
    decode_f32,
    encode_f32,
    params_dict,
    params_message,
    vec3,
)

log = logging.getLogger("nerfgrad.grpc")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Geometry"].full_name  # "nerfgrad.v1.Geometry"
#: After the last call in progress ends, how long a stop waits for a call that gRPC core accepted
#: before the stop but whose handler has not started yet, before closing what is left.
STOP_SETTLE_S = 0.05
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
        if e.field:  # the offending field, as REST's problem body names it
            trailing += ((FIELD_KEY, str(e.field)),)
        await context.abort(_code(e), e.detail, trailing_metadata=trailing)
    # the last resort, as REST's (api/errors.LastResort): logged once, under an id the caller is told
    rid = errors.new_request_id()
    log.error("internal error in a gRPC call (request id %s)", rid, exc_info=e)
    await context.abort(grpc.StatusCode.INTERNAL, f"internal error (request id {rid}); see the server log",
                        trailing_metadata=((REQUEST_ID_KEY, rid),))


def _observe(method: str, t0: float, context: grpc.aio.ServicerContext) -> None:
    code = context.code() if hasattr(context, "code") else None
    status = code.name if isinstance(code, grpc.StatusCode) else "OK" if code is None else str(code)
    metrics.REQUESTS.labels("grpc", method, status).inc()
    metrics.LATENCY.labels("grpc", method).observe(time.perf_counter() - t0)


@contextlib.asynccontextmanager
async def _call(method: str, context: grpc.aio.ServicerContext) -> AsyncIterator[None]:
    """One call's error mapping and metrics, unary or streaming: a ServiceError or WireError aborts
    with its status, anything unexpected with INTERNAL (logged); cancellation (client gone,
    deadline) and aborts pass through."""
    t0 = time.perf_counter()
    try:
        yield
    except (ServiceError, WireError) as e:
        await _abort(context, e)
    except (asyncio.CancelledError, grpc.aio.AbortError):
        raise
    except Exception as e:  # noqa: BLE001 - reported as INTERNAL, logged
        await _abort(context, e)
    finally:
        _observe(method, t0, context)


def _unary(fn: Callable[..., Awaitable[Any]]) -> Callable[..., Awaitable[Any]]:
    """Error mapping and metrics for a unary handler."""
    method = fn.__name__

    @wraps(fn)
    async def handler(self: "GeometryServicer", request: Any, context: grpc.aio.ServicerContext) -> Any:
        self.calls.enter()
        try:
            async with _call(method, context):
                return await fn(self, request, context)
        finally:
            self.calls.leave()

    return handler


def _points(data: bytes, field: str = "points") -> np.ndarray:
    """float32 points from bytes: (N, 3) when the length is whole rows, else left 1-D so that the
    shared validation rejects the shape with the same message as REST. Only a length that is
    not whole float32 values fails here (it cannot be decoded at all), naming ``field``."""
    try:
        flat = decode_f32(data, None, field).copy()
    except WireError as e:
        raise InvalidArgument(str(e), field=field) from None  # a writable array of our own, not the message's buffer
    return flat.reshape(-1, 3) if flat.size % 3 == 0 else flat


_DRAIN_MESSAGE = "server is shutting down: reconnect (to another replica) and continue"
#: On a drain, how long a Plan stream waits for its client's next message before it ends anyway
#: (at most the drain grace): a control loop of 1 Hz or faster sends one within it.
DRAIN_LAST_READ_S = 1.0


def _vec(m: pb.Vec3) -> list[float]:
    return [m.x, m.y, m.z]


def _opt_vec(msg: Any, name: str) -> list[float] | None:
    """The message's Vec3 field ``name``, None when it is not set (proto3 presence)."""
    return _vec(getattr(msg, name)) if msg.HasField(name) else None


def _obstacles(msg: Any) -> list[dict[str, Any]] | None:
    """The message's live obstacles as the shared validation takes them (REST's JSON layout, a
    cloud's points as an (P, 3) array): None when its ``obstacles`` is unset, a list (maybe empty)
    when set, so that a Plan stream tells "keep" from "none any more"."""
    if not msg.HasField("obstacles"):
        return None
    out: list[dict[str, Any]] = []
    for i, o in enumerate(msg.obstacles.obstacles):
        kind = o.WhichOneof("shape")
        if kind == "sphere":
            out.append({"sphere": {"center": _opt_vec(o.sphere, "center"), "radius": o.sphere.radius}})
        elif kind == "box":
            b = o.box
            q = [b.rotation.w, b.rotation.x, b.rotation.y, b.rotation.z] if b.HasField("rotation") else None
            out.append({"box": {"center": _opt_vec(b, "center"), "half_extents": _opt_vec(b, "half_extents"),
                                "rotation": q}})
        elif kind == "capsule":
            c = o.capsule
            out.append({"capsule": {"a": _opt_vec(c, "a"), "b": _opt_vec(c, "b"), "radius": c.radius}})
        elif kind == "points":
            out.append({"points": {"points": _points(o.points.points, f"obstacles[{i}].points.points"),
                                   "radius": o.points.radius}})
        else:
            out.append({})  # no shape set: refused by the validation, naming obstacles[i]
    return out


def _version_trailer(context: grpc.aio.ServicerContext, version: str) -> None:
    """The answer's scene version as trailing metadata too (``scene-version``), as REST's
    X-Scene-Version header: a proxy or a generic client sees it without decoding the message."""
    context.set_trailing_metadata(((VERSION_KEY, version),))


def _opt_params(msg: Any) -> dict[str, float] | None:
    """The message's RMP parameter overrides, None when it carries none."""
    return params_dict(msg.params) if msg.HasField("params") else None


class _Calls:
    """The Geometry calls in progress, so that a stop waits for calls, not for connections: a
    connection that never became a call (a silent TCP connection, a handshake under way) would
    otherwise hold gRPC core's shutdown for the whole grace."""

    def __init__(self) -> None:
        self.count = 0
        self._idle = asyncio.Event()
        self._idle.set()

    def enter(self) -> None:
        self.count += 1
        self._idle.clear()

    def leave(self) -> None:
        self.count -= 1
        if self.count == 0:
            self._idle.set()

    async def idle(self) -> None:
        await self._idle.wait()


class GeometryServicer(pb_grpc.GeometryServicer):
    """nerfgrad.v1.Geometry over a :class:`GeometryService`."""

    def __init__(self, service: GeometryService) -> None:
        self.service = service
        self.calls = _Calls()  # unary and streaming Geometry calls in progress (GrpcServer.stop waits for them)
        self.draining = asyncio.Event()  # set by GrpcServer.stop(): Plan streams end after their tick
        self.drain_last_read_s = DRAIN_LAST_READ_S  # GrpcServer.stop() caps it at its grace
        self.open_streams = 0  # Plan and Rollout calls in progress

    def _scene_message(self, name: str) -> pb.Scene:
        """The data plane's scene summary, the one REST's GET /scenes lists, as a Scene message."""
        s = self.service.summary(name)
        return pb.Scene(name=s["name"], units=s["units"], bounds_min=vec3(s["bounds"]["lo"]),
                        bounds_max=vec3(s["bounds"]["hi"]), radius_min=s["radius_range"][0],
                        radius_max=s["radius_range"][1], distance_method=s["distance_method"],
                        max_points=s["max_points"], default_params=params_message(s["default_params"]),
                        metadata_json=json.dumps(s["metadata"], sort_keys=True), version=s["version"],
                        lipschitz=s["lipschitz"] or 0.0,
                        table_json=json.dumps(s["table"], sort_keys=True) if s["table"] is not None else "")

    @_unary
    async def ListScenes(self, request: pb.ListScenesRequest, context: grpc.aio.ServicerContext) -> pb.ListScenesResponse:
        return pb.ListScenesResponse(scenes=[self._scene_message(n) for n in self.service.scene_names])

    @_unary
    async def GetScene(self, request: pb.GetSceneRequest, context: grpc.aio.ServicerContext) -> pb.Scene:
        return self._scene_message(request.scene)

    @_unary
    async def Occupancy(self, request: pb.OccupancyRequest, context: grpc.aio.ServicerContext) -> pb.OccupancyResponse:
        with self.service.pin(request.scene) as served:  # validated, computed and labelled on one version
            pts = _points(request.points)
            radius = request.radius if request.HasField("radius") else None
            radii = decode_f32(request.radii, None, "radii") if request.radii else None
            p = await served.occupancy(pts, radius=radius, radii=radii, obstacles=_obstacles(request))
        _version_trailer(context, served.version)
        return pb.OccupancyResponse(probability=encode_f32(p), scene_version=served.version)

    @_unary
    async def Esdf(self, request: pb.EsdfRequest, context: grpc.aio.ServicerContext) -> pb.EsdfResponse:
        with self.service.pin(request.scene) as served:
            d = await served.esdf(_points(request.points), request.method or None, _obstacles(request))
        _version_trailer(context, served.version)
        return pb.EsdfResponse(distance=encode_f32(d), scene_version=served.version)

    @_unary
    async def Gradient(self, request: pb.GradientRequest, context: grpc.aio.ServicerContext) -> pb.GradientResponse:
        with self.service.pin(request.scene) as served:
            d, g = await served.gradient(_points(request.points), request.method or None, _obstacles(request))
        _version_trailer(context, served.version)
        return pb.GradientResponse(distance=encode_f32(d), gradient=encode_f32(g), scene_version=served.version)

    @_unary
    async def EsdfBox(self, request: pb.EsdfBoxRequest, context: grpc.aio.ServicerContext) -> pb.EsdfBoxResponse:
        with self.service.pin(request.scene) as served:
            lo = _vec(request.lo) if request.HasField("lo") else None
            hi = _vec(request.hi) if request.HasField("hi") else None
            d, g, method = await served.esdf_box(lo, hi, [request.nx, request.ny, request.nz],
                                                 gradient=request.gradient, method=request.method or None,
                                                 obstacles=_obstacles(request))
        _version_trailer(context, served.version)
        return pb.EsdfBoxResponse(distance=encode_f32(d), gradient=encode_f32(g) if g is not None else b"",
                                  nx=request.nx, ny=request.ny, nz=request.nz, method=method,
                                  scene_version=served.version)

    # --- motion policies (service.motion: the same rules, batching and rollout pool as REST) ----

    @_unary
    async def RmpStep(self, request: pb.RmpStepRequest, context: grpc.aio.ServicerContext) -> pb.RmpStepResponse:
        states = [Robot(_opt_vec(st, "position"), _vec(st.velocity), _opt_vec(st, "goal")) for st in request.states]
        a = await self.service.motion.rmp(request.scene, states=states, params=_opt_params(request),
                                          obstacles=_obstacles(request))
        return pb.RmpStepResponse(results=[
            pb.RmpResult(acceleration=vec3(acc), distance=float(d), gradient=vec3(g))
            for acc, d, g in zip(a.acceleration, a.distance, a.gradient)])

    @contextlib.asynccontextmanager
    async def _stream(self, method: str, context: grpc.aio.ServicerContext) -> AsyncIterator[None]:
        """A streaming call (Plan, Rollout): counted in ``open_streams``, errors and metrics as
        :func:`_call`. The handler's task is cancelled when the client goes or the deadline
        passes, which stops its work (a rollout at its next step)."""
        self.open_streams += 1
        self.calls.enter()
        try:
            async with _call(method, context):
                yield
        finally:
            self.open_streams -= 1
            self.calls.leave()

    async def Plan(self, requests: AsyncIterator[pb.PlanRequest],
                   context: grpc.aio.ServicerContext) -> AsyncIterator[pb.PlanResponse]:
        """Closed loop: answer each state, in order, until the client half-closes.

        The stream (:class:`~nerfgrad.serving.motion.PlanStream`) holds nothing but its scene,
        goal, parameters and guide between ticks; a cancelled stream (client gone, deadline)
        cancels its one pending batcher request and its pending read.

        On a drain the stream ends with UNAVAILABLE only once its client has read the last
        answer, which a lock-step client shows by sending its next state (that state is not
        answered); one that sends nothing for ``drain_last_read_s`` is ended then. Ending it at
        once would close the stream under the client's next write, which the gRPC client
        library reports as INTERNAL ("Internal error from Core"), the UNAVAILABLE lost.
        """
        stream = self.service.motion.stream()
        messages = _Messages(requests)
        drained = asyncio.ensure_future(self.draining.wait())
        async with self._stream("Plan", context):
            try:
                while True:
                    if self.draining.is_set():
                        if await messages.next(timeout=self.drain_last_read_s) is _DONE:
                            break  # the client ended the stream itself
                        await context.abort(grpc.StatusCode.UNAVAILABLE, _DRAIN_MESSAGE)
                    req = await messages.next(until=drained)
                    if req is _DRAINED:
                        continue
                    if req is _DONE:
                        break
                    t0 = time.perf_counter()
                    a = await stream.step(Tick(position=_opt_vec(req, "position"), velocity=_vec(req.velocity),
                                               goal=_opt_vec(req, "goal"), scene=req.scene or None,
                                               params=_opt_params(req), guide=req.guide or None,
                                               obstacles=_obstacles(req)))
                    answer = pb.PlanResponse(acceleration=vec3(a.acceleration), distance=a.distance,
                                             gradient=vec3(a.gradient), seq=a.seq, target=vec3(a.target))
                    # the handler's share of a step: what the client's round trip holds beyond it is the
                    # transport's (bench.grpc_transport splits a step with it)
                    metrics.PLAN_TICK.observe(time.perf_counter() - t0)
                    yield answer
            finally:
                drained.cancel()
                messages.close()

    async def Rollout(self, request: pb.RolloutRequest,
                      context: grpc.aio.ServicerContext) -> AsyncIterator[pb.RolloutResponse]:
        """REST /plan's rollout, streamed as chunks of states and then the summary. A full
        rollout pool is Overloaded: UNAVAILABLE with retry-after-ms, like a full batcher queue."""
        async with self._stream("Rollout", context):
            r = await self.service.motion.rollout(
                request.scene, _vec(request.start), _vec(request.goal),
                dt=request.dt if request.HasField("dt") else None,
                max_steps=request.max_steps if request.HasField("max_steps") else None,
                tolerance=request.tolerance if request.HasField("tolerance") else None,
                params=_opt_params(request), guide=request.guide or None, obstacles=_obstacles(request))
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


# ----------------------------------------------------------------------------------------------
# The server: Geometry + health + reflection, explicit limits, graceful drain.


class GrpcServer:
    """grpc.aio server for one :class:`GeometryService`, in the caller's event loop.

    ``start()`` binds and returns the port, and reports SERVING on the health service once the
    data plane is ready. ``stop()`` drains: health goes NOT_SERVING (load balancers stop
    sending), open Plan streams end with UNAVAILABLE after their current tick, once the client
    has read its answer (:meth:`GeometryServicer.Plan`), so their clients reconnect elsewhere;
    in-flight unary calls and rollouts get ``drain_grace_s`` to finish,
    then the rest is cancelled. Stop the data plane only after this.
    """

    def __init__(self, service: GeometryService, config: GrpcConfig = GrpcConfig()) -> None:
        self.service = service
        self.config = config
        self.servicer = GeometryServicer(service)
        self.health = health.aio.HealthServicer()
        self._stopping = False
        self._tasks: set[asyncio.Task] = set()
        self.port: int | None = None
        self.server = grpc.aio.server(options=server_options(config))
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
        self.service.listeners.append(self._follow_readiness)
        log.info("gRPC listening on %s:%d", self.config.host, port)
        return port

    def _follow_readiness(self) -> None:
        """Scenes that come and go (nerfgrad.serving.repository) change readiness: health follows it."""
        if not self._stopping:
            task = asyncio.get_running_loop().create_task(self.set_serving(self.service.ready))
            self._tasks.add(task)  # held until done: the loop keeps only a weak reference
            task.add_done_callback(self._tasks.discard)

    async def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def stop(self, grace: float | None = None) -> None:
        grace = self.config.drain_grace_s if grace is None else grace
        self._stopping = True
        await self.health.enter_graceful_shutdown()
        self.servicer.drain_last_read_s = min(DRAIN_LAST_READ_S, grace / 2)  # streams end well within the grace
        self.servicer.draining.set()
        # gRPC core's stop waits out the grace for every connection, those that never made a call
        # included (a silent one held a SIGTERM for the full 10 s). It stops accepting at once;
        # once the calls in progress are done there is nothing left to wait for: stop(0) then
        # closes what remains (idle and handshaking connections, health watches) at once.
        stopping = asyncio.ensure_future(self.server.stop(grace))
        idle = asyncio.ensure_future(self.servicer.calls.idle())
        try:
            await asyncio.wait([stopping, idle], return_when=asyncio.FIRST_COMPLETED)
            if not stopping.done():
                await asyncio.sleep(STOP_SETTLE_S)  # a call core accepted just before the stop reaches its handler
                idle_again = asyncio.ensure_future(self.servicer.calls.idle())
                await asyncio.wait([stopping, idle_again], return_when=asyncio.FIRST_COMPLETED)
                idle_again.cancel()
                if not stopping.done():
                    await self.server.stop(0)
            await stopping
        finally:
            idle.cancel()

    async def wait_for_termination(self) -> None:
        await self.server.wait_for_termination()


class _Disabled:
    """What :func:`side_server` gives when gRPC is off (``--grpc-port off``): nothing to run."""

    async def start(self) -> None:
        return None

    async def stop(self, grace_s: float) -> None:
        return None


def side_server(service: GeometryService, cfg: Any) -> GrpcServer | _Disabled:
    """The factory server.py's SIDE_SERVERS calls: gRPC on ``cfg.host:cfg.grpc_port``, beside REST,
    over the same data plane (``cfg`` is a :class:`nerfgrad.server.ServeConfig`)."""
    if cfg.grpc_port is None:
        return _Disabled()
    # the fields ServeConfig.grpc declares bound: one host, and one grace for every server's drain
    return GrpcServer(service, replace(cfg.grpc, host=cfg.host, port=cfg.grpc_port, drain_grace_s=cfg.shutdown_grace_s))
