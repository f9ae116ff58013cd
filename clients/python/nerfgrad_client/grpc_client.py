"""gRPC client: `GrpcClient` (blocking) and `AsyncGrpcClient` (asyncio) twins, numpy in and out.

Use gRPC from control loops: `plan_stream()` keeps one HTTP/2 stream open and answers each state
you send with the next acceleration, in lock step (one state in flight at a time, so the state
you send is always the one you just integrated). Unary calls are retried on UNAVAILABLE with
backoff; streams are not (a control loop decides itself what to do when its stream breaks).

Units and signs: world units in and out; ``gradient`` points away from obstacles.
"""

from __future__ import annotations

import asyncio
import json
import queue
import time
from typing import Any, AsyncIterable, AsyncIterator, Iterable, Iterator, Mapping, Sequence

import grpc
import grpc.aio
import numpy as np

from . import errors
from .proto import geometry_pb2 as pb
from .proto.geometry_pb2_grpc import GeometryStub
from ._retry import RETRYABLE, RetryPolicy
from .wire import (FIELD_KEY, RETRY_AFTER_KEY, WireError, decode_f32, encode_f32, from_vec3, params_dict,
                   params_message, vec3)
from .obstacles import Obstacles, to_proto
from .types import BoxAnswer, Distances, PlanStep, RmpResult, Rollout, SceneInfo, VersionedDistance

DEFAULT_TARGET = "127.0.0.1:50051"
#: Explicit message-size limits (the gRPC default of 4 MiB would cap a batch at ~300k points but
#: differs between implementations); the server sets the same.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

_CODE_ERRORS: dict[grpc.StatusCode, type[errors.NerfgradError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: errors.InvalidArgumentError,
    grpc.StatusCode.OUT_OF_RANGE: errors.InvalidArgumentError,
    grpc.StatusCode.NOT_FOUND: errors.NotFoundError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: errors.TooLargeError,
    grpc.StatusCode.DEADLINE_EXCEEDED: errors.DeadlineExceededError,
    grpc.StatusCode.CANCELLED: errors.TransportError,
}


def channel_options(max_message_bytes: int = MAX_MESSAGE_BYTES) -> list[tuple[str, Any]]:
    return [("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes)]


def _metadata_value(md: Any, key: str) -> str | None:
    for k, v in md or ():
        if k == key:
            return v if isinstance(v, str) else v.decode()
    return None


def map_rpc_error(e: grpc.RpcError) -> errors.NerfgradError:
    """The typed error for a failed call. UNAVAILABLE with the server's ``retry-after-ms``
    trailer is an overloaded scene; without it, the server could not be reached."""
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    details = (e.details() if hasattr(e, "details") else None) or str(e)
    message = f"{code.name}: {details}"
    trailing = e.trailing_metadata() if hasattr(e, "trailing_metadata") else None
    if code == grpc.StatusCode.UNAVAILABLE:
        hint = _metadata_value(trailing, RETRY_AFTER_KEY)
        if hint is not None:
            return errors.OverloadedError(message, status=code.name, retry_after=float(hint) / 1000.0)
        return errors.TransportError(message, status=code.name)
    return _CODE_ERRORS.get(code, errors.ServerError)(message, status=code.name,
                                                       field=_metadata_value(trailing, FIELD_KEY))


def _points(points: Any, name: str = "points") -> bytes:
    try:
        return encode_f32(points, 3, name)
    except (WireError, ValueError, TypeError) as e:
        raise errors.InvalidArgumentError(str(e), status="client") from None


def _states(position: Any, velocity: Any, goal: Any) -> list[pb.RobotState]:
    p = np.atleast_2d(np.asarray(position, dtype=np.float64))
    v = np.zeros_like(p) if velocity is None else np.atleast_2d(np.asarray(velocity, dtype=np.float64))
    g = np.atleast_2d(np.asarray(goal, dtype=np.float64))
    if p.ndim != 2 or p.shape[1] != 3:
        raise errors.InvalidArgumentError(f"position must have shape (3,) or (B, 3), got {np.shape(position)}",
                                          status="client")
    try:
        v, g = np.broadcast_to(v, p.shape), np.broadcast_to(g, p.shape)
    except ValueError:
        raise errors.InvalidArgumentError(
            f"velocity {np.shape(velocity)} and goal {np.shape(goal)} must match position {p.shape}",
            status="client") from None
    return [pb.RobotState(position=vec3(a), velocity=vec3(b), goal=vec3(c)) for a, b, c in zip(p, v, g)]


def _params(params: Mapping[str, float] | None) -> pb.RmpParams | None:
    try:
        return params_message(params)
    except WireError as e:
        raise errors.InvalidArgumentError(str(e), status="client") from None


def _scene_info(m: pb.Scene) -> SceneInfo:
    return SceneInfo(name=m.name, units=m.units, bounds_min=from_vec3(m.bounds_min),
                     bounds_max=from_vec3(m.bounds_max), radius_range=(m.radius_min, m.radius_max),
                     distance_method=m.distance_method, default_params=params_dict(m.default_params),
                     max_points=m.max_points or None,
                     metadata=json.loads(m.metadata_json) if m.metadata_json else {},
                     version=m.version, lipschitz=m.lipschitz or None,
                     table=json.loads(m.table_json) if m.table_json else None)


def _box_request(scene: str, lo: Any, hi: Any, shape: Any, gradient: bool, method: str | None,
                 obstacles: Obstacles | None = None) -> pb.EsdfBoxRequest:
    try:
        nx, ny, nz = (int(n) for n in shape)
        lo_, hi_ = (np.asarray(v, dtype=np.float64).reshape(3) for v in (lo, hi))
    except (TypeError, ValueError) as e:
        raise errors.InvalidArgumentError(f"a box is lo (3,), hi (3,) and shape (nx, ny, nz): {e}",
                                          status="client") from None
    if min(nx, ny, nz) < 0:
        raise errors.InvalidArgumentError(f"node counts must be positive, got {(nx, ny, nz)}", status="client",
                                          field="shape")
    return pb.EsdfBoxRequest(scene=scene, lo=vec3(lo_), hi=vec3(hi_), nx=nx, ny=ny, nz=nz, gradient=gradient,
                             method=method or "", obstacles=to_proto(obstacles))


def _box_answer(r: pb.EsdfBoxResponse, lo: Any, hi: Any, gradient: bool) -> BoxAnswer:
    shape = (r.nx, r.ny, r.nz)
    d = decode_f32(r.distance, None, "distance").reshape(shape)
    g = decode_f32(r.gradient, 3, "gradient").reshape(*shape, 3) if gradient else None
    return BoxAnswer(distance=d, gradient=g, lo=np.asarray(lo, np.float64).reshape(3),
                     hi=np.asarray(hi, np.float64).reshape(3), method=r.method, scene_version=r.scene_version)


def _occupancy_request(scene: str, points: Any, radius: float | None, radii: Any,
                       obstacles: Obstacles | None = None) -> pb.OccupancyRequest:
    if (radius is None) == (radii is None):
        raise errors.InvalidArgumentError("give exactly one of radius and radii", status="client")
    req = pb.OccupancyRequest(scene=scene, points=_points(points), obstacles=to_proto(obstacles))
    if radius is not None:
        req.radius = float(radius)
    else:
        req.radii = np.ascontiguousarray(radii, dtype="<f4").reshape(-1).tobytes()
    return req


def _rmp_result(r: pb.RmpStepResponse) -> RmpResult:
    res = r.results
    return RmpResult(acceleration=np.array([from_vec3(x.acceleration) for x in res]).reshape(-1, 3),
                     distance=np.array([x.distance for x in res], dtype=np.float64),
                     gradient=np.array([from_vec3(x.gradient) for x in res]).reshape(-1, 3))


def _rollout_request(scene: str, start: Any, goal: Any, dt: float | None, max_steps: int | None,
                     tolerance: float | None, params: Mapping[str, float] | None,
                     guide: str | None = None, obstacles: Obstacles | None = None) -> pb.RolloutRequest:
    req = pb.RolloutRequest(scene=scene, start=vec3(start), goal=vec3(goal), params=_params(params),
                            guide=guide or "", obstacles=to_proto(obstacles))
    if dt is not None:
        req.dt = float(dt)
    if max_steps is not None:
        req.max_steps = int(max_steps)
    if tolerance is not None:
        req.tolerance = float(tolerance)
    return req


class _RolloutAssembler:
    """Joins a Rollout stream's chunks into one :class:`Rollout`."""

    def __init__(self) -> None:
        self.parts: dict[str, list[np.ndarray]] = {k: [] for k in ("positions", "velocities", "distance",
                                                                    "accelerations")}
        self.summary: pb.RolloutSummary | None = None

    def add(self, m: pb.RolloutResponse) -> None:
        if m.HasField("summary"):
            self.summary = m.summary
            return
        c = m.chunk
        self.parts["positions"].append(decode_f32(c.positions, 3, "positions"))
        self.parts["velocities"].append(decode_f32(c.velocities, 3, "velocities"))
        self.parts["distance"].append(decode_f32(c.distance, None, "distance"))
        self.parts["accelerations"].append(decode_f32(c.accelerations, 3, "accelerations"))

    def result(self) -> Rollout:
        if self.summary is None:
            raise errors.TransportError("Rollout stream ended without a summary")
        cat = {k: (np.concatenate(v) if v else np.empty((0, 3) if k != "distance" else (0,), np.float32))
               for k, v in self.parts.items()}
        s = self.summary
        return Rollout(status=s.status, steps=int(s.steps), min_clearance=float(s.min_clearance),
                       path_length=float(s.path_length), **cat)


def _plan_request(seq: int, scene: str, position: Any, velocity: Any, goal: Any,
                  params: Mapping[str, float] | None, guide: str | None = None,
                  obstacles: Obstacles | None = None) -> pb.PlanRequest:
    req = pb.PlanRequest(position=vec3(position), guide=guide or "", obstacles=to_proto(obstacles))
    if velocity is not None:
        req.velocity.CopyFrom(vec3(velocity))
    if goal is not None:
        req.goal.CopyFrom(vec3(goal))
    if seq == 0:
        req.scene = scene
    if params:
        req.params.CopyFrom(_params(params))
    return req


def _plan_step(m: pb.PlanResponse) -> PlanStep:
    return PlanStep(acceleration=from_vec3(m.acceleration), distance=float(m.distance),
                    gradient=from_vec3(m.gradient), seq=int(m.seq), target=from_vec3(m.target))


class _Resume:
    """What a reopened plan stream needs to carry on: the goal in force (the last one a state
    gave, else the stream's), the live obstacles in force (the server's stream kept them; a new
    stream must be given them again), and how many times it was reopened."""

    def __init__(self, goal: Any, obstacles: Obstacles | None = None) -> None:
        self.goal, self.reconnects = goal, 0
        self.obstacles = None if obstacles is None else list(obstacles)

    def state(self, state: Any) -> tuple[Any, Any, Any, Any]:
        p, v, g, o = _split_state(state)
        if g is not None:
            self.goal = g
        if o is not None:
            self.obstacles = list(o)
        return p, v, g, o


def _split_state(state: Any) -> tuple[Any, Any, Any, Any]:
    """A state from a user's iterable: (position, velocity), (position, velocity, goal) or
    (position, velocity, goal, obstacles); a goal or obstacles of None keep the stream's."""
    if len(state) in (2, 3, 4):
        p, v, g, o = (*state, None, None)[:4]
        return p, v, g, o
    raise errors.InvalidArgumentError("each state must be (position, velocity), (position, velocity, goal) or "
                                      "(position, velocity, goal, obstacles)", status="client")


# ----------------------------------------------------------------------------------------------
# Blocking client.


class PlanStream:
    """One open Plan stream (blocking). ``step()`` sends a state and returns its answer.

    Close it (or use it as a context manager) to end the stream; the server then frees what it
    held. Not thread-safe: one control loop drives one stream.
    """

    _END = object()

    def __init__(self, stub: GeometryStub, scene: str, goal: Any, params: Mapping[str, float] | None,
                 timeout: float | None, guide: str | None = None, obstacles: Obstacles | None = None) -> None:
        self._scene, self._goal, self._params, self._guide = scene, goal, params, guide
        self._obstacles = obstacles
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._call = stub.Plan(iter(self._requests.get, self._END), timeout=timeout)
        self._seq = 0
        self._closed = False

    def step(self, position: Any, velocity: Any = None, goal: Any = None,
             params: Mapping[str, float] | None = None, obstacles: Obstacles | None = None) -> PlanStep:
        """Send the robot's state (units, units/s); get the acceleration to apply (units/s^2).

        ``goal`` and ``params`` change the stream's goal and parameter overrides from now on;
        ``obstacles`` replaces the live obstacles (an empty list: none any more; None: keep them),
        so send them only when they change.
        """
        if self._closed:
            raise errors.TransportError("plan stream is closed")
        first = self._seq == 0
        req = _plan_request(self._seq, self._scene, position, velocity,
                            self._goal if first and goal is None else goal,
                            self._params if first and params is None else params,
                            self._guide if first else None,
                            self._obstacles if first and obstacles is None else obstacles)
        self._requests.put(req)
        try:
            m = next(self._call)
        except StopIteration:
            self._closed = True
            raise errors.TransportError("plan stream ended by the server") from None
        except grpc.RpcError as e:
            self._closed = True
            raise map_rpc_error(e) from None
        self._seq += 1
        return _plan_step(m)

    def close(self) -> None:
        """End the stream cleanly (half-close, then wait for the server to finish)."""
        if self._closed:
            return
        self._closed = True
        self._requests.put(self._END)
        try:
            for _ in self._call:
                pass
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.CANCELLED:
                raise map_rpc_error(e) from None

    def cancel(self) -> None:
        """Abort the stream at once (the server sees CANCELLED and frees the stream)."""
        self._closed = True
        self._call.cancel()
        self._requests.put(self._END)

    def __enter__(self) -> "PlanStream":
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.cancel()


class GrpcClient:
    """Blocking gRPC client for a nerfgrad server.

    ``timeout`` (s) is each call's deadline unless a call gives its own (``timeout=None`` on a
    call keeps the default; for streams it bounds the whole stream). ``retries`` extra attempts
    are made on UNAVAILABLE, with exponential backoff from ``backoff`` seconds.
    """

    def __init__(self, target: str = DEFAULT_TARGET, *, timeout: float | None = 10.0, retries: int = 3,
                 backoff: float = 0.05, max_message_bytes: int = MAX_MESSAGE_BYTES,
                 channel: grpc.Channel | None = None) -> None:
        self._channel = channel or grpc.insecure_channel(target, options=channel_options(max_message_bytes))
        self._stub = GeometryStub(self._channel)
        self.timeout = timeout
        self.retry = RetryPolicy(retries=retries, backoff=backoff)

    def _unary(self, method: str, request: Any, timeout: float | None) -> Any:
        fn = getattr(self._stub, method)
        deadline = self.timeout if timeout is None else timeout

        def once() -> Any:
            try:
                return fn(request, timeout=deadline)
            except grpc.RpcError as e:
                raise map_rpc_error(e) from None

        return self.retry.call(once)

    def list_scenes(self, *, timeout: float | None = None) -> list[SceneInfo]:
        return [_scene_info(s) for s in self._unary("ListScenes", pb.ListScenesRequest(), timeout).scenes]

    def scene(self, scene: str, *, timeout: float | None = None) -> SceneInfo:
        return _scene_info(self._unary("GetScene", pb.GetSceneRequest(scene=scene), timeout))

    def occupancy(self, scene: str, points: Any, radius: float | None = None, *, radii: Any = None,
                  obstacles: Obstacles | None = None,
                  timeout: float | None = None) -> np.ndarray:
        """P(an obstacle within radius) at each of N points: (N,) float32."""
        r = self._unary("Occupancy", _occupancy_request(scene, points, radius, radii, obstacles), timeout)
        return decode_f32(r.probability, None, "probability")

    def esdf_box(self, scene: str, lo: Any, hi: Any, shape: Any, *, gradient: bool = False,
                 method: str | None = None, obstacles: Obstacles | None = None,
                 timeout: float | None = None) -> BoxAnswer:
        """The distance (and gradient) on every node of the box [lo, hi] with (nx, ny, nz) nodes,
        world units; the scene's distance table answers by default (see Client.esdf_box)."""
        r = self._unary("EsdfBox", _box_request(scene, lo, hi, shape, gradient, method, obstacles), timeout)
        return _box_answer(r, lo, hi, gradient)

    def esdf(self, scene: str, points: Any, *, method: str | None = None,
             obstacles: Obstacles | None = None,
             timeout: float | None = None) -> np.ndarray:
        """Obstacle distance at each of N points: (N,) float32, world units. ``method`` picks the
        distance method ("bisection" or "logit"; None: the scene's default)."""
        r = self._unary("Esdf", pb.EsdfRequest(scene=scene, points=_points(points), method=method or "",
                             obstacles=to_proto(obstacles)), timeout)
        return decode_f32(r.distance, None, "distance")

    def esdf_versioned(self, scene: str, points: Any, *, timeout: float | None = None) -> VersionedDistance:
        """The bisection distance at N points, with the version of the scene that answered."""
        r = self._unary("Esdf", pb.EsdfRequest(scene=scene, points=_points(points), method="bisection"), timeout)
        return VersionedDistance(decode_f32(r.distance, None, "distance"), r.scene_version)

    def gradient(self, scene: str, points: Any, *, method: str | None = None,
                 obstacles: Obstacles | None = None,
                 timeout: float | None = None) -> Distances:
        """Distance (N,) and its gradient (N, 3), pointing away from obstacles."""
        req = pb.GradientRequest(scene=scene, points=_points(points), method=method or "",
                                 obstacles=to_proto(obstacles))
        r = self._unary("Gradient", req, timeout)
        return Distances(decode_f32(r.distance, None, "distance"), decode_f32(r.gradient, 3, "gradient"))

    def rmp_step(self, scene: str, position: Any, velocity: Any, goal: Any,
                 params: Mapping[str, float] | None = None, *, obstacles: Obstacles | None = None,
                 timeout: float | None = None) -> RmpResult:
        """The next acceleration for one robot ((3,) inputs) or B robots ((B, 3) inputs)."""
        req = pb.RmpStepRequest(scene=scene, states=_states(position, velocity, goal), params=_params(params),
                                obstacles=to_proto(obstacles))
        return _rmp_result(self._unary("RmpStep", req, timeout))

    def rollout(self, scene: str, start: Any, goal: Any, *, dt: float | None = None,
                max_steps: int | None = None, tolerance: float | None = None,
                params: Mapping[str, float] | None = None, guide: str | None = None,
                obstacles: Obstacles | None = None,
                timeout: float | None = None) -> Rollout:
        """A server-side rollout (REST POST /plan): the whole trajectory and how it ended."""
        req = _rollout_request(scene, start, goal, dt, max_steps, tolerance, params, guide, obstacles)
        deadline = self.timeout if timeout is None else timeout

        def once() -> Rollout:
            acc = _RolloutAssembler()
            try:
                for m in self._stub.Rollout(req, timeout=deadline):
                    acc.add(m)
            except grpc.RpcError as e:
                raise map_rpc_error(e) from None
            return acc.result()

        return self.retry.call(once)

    def open_plan_stream(self, scene: str, goal: Any, params: Mapping[str, float] | None = None, *,
                         timeout: float | None = None, guide: str | None = None,
                         obstacles: Obstacles | None = None) -> PlanStream:
        """Open a Plan stream toward ``goal``; drive it with ``step()``. ``timeout`` bounds the
        whole stream (None: no deadline). ``guide``: "grid" (the server's default: accelerations
        follow a clear path to the goal, replanned when the goal changes) or "none" (the pure RMP).
        ``obstacles``: the live obstacles from the first step on (each step may replace them)."""
        return PlanStream(self._stub, scene, goal, params, timeout, guide, obstacles)

    def plan_stream(self, scene: str, states: Iterable[Sequence[Any]], goal: Any,
                    params: Mapping[str, float] | None = None, *, timeout: float | None = None,
                    guide: str | None = None, reconnect: bool = False,
                    obstacles: Obstacles | None = None) -> Iterator[PlanStep]:
        """Yield one :class:`PlanStep` per state taken from ``states``, in lock step.

        ``states`` yields (position, velocity), (position, velocity, goal) or (position, velocity,
        goal, obstacles), a goal or obstacles of None keeping the stream's. It is read lazily,
        one state after each answer, so a generator may compute the next state from the last
        acceleration. The stream closes when ``states`` is exhausted or the loop stops early.

        ``reconnect=True``: when the stream ends with a retryable error (UNAVAILABLE: the replica
        drains or went away, behind a balancer or not), a new stream is opened, with the goal in
        force, the parameters and the live obstacles in force, and the state that went unanswered
        is sent on it: the robot
        resumes from its current state, on whichever replica the new stream reaches. At most
        ``retries`` reopenings per state, with the client's backoff; each step's ``reconnects``
        counts them, and ``seq`` restarts at 0 on each new stream. ``timeout`` bounds each stream.
        """
        resume = _Resume(goal, obstacles)
        stream = self.open_plan_stream(scene, goal, params, timeout=timeout, guide=guide, obstacles=obstacles)
        ok = False
        try:
            for state in states:
                p, v, g, o = resume.state(state)
                for attempt in range(self.retry.retries + 1):
                    try:
                        step = stream.step(p, v, g, obstacles=o)
                        break
                    except RETRYABLE as e:
                        if not reconnect or attempt == self.retry.retries:
                            raise
                        stream.cancel()
                        time.sleep(self.retry.delay(attempt, e))
                        stream, g, o = self.open_plan_stream(scene, resume.goal, params, timeout=timeout, guide=guide,
                                                             obstacles=resume.obstacles), None, None
                        resume.reconnects += 1
                yield step._replace(reconnects=resume.reconnects)
            ok = True
        finally:
            stream.close() if ok else stream.cancel()

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "GrpcClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# asyncio client.


class _CallStatus(grpc.RpcError):
    """A finished aio call's status, in the shape :func:`map_rpc_error` reads."""

    def __init__(self, code: grpc.StatusCode, details: str | None, trailing: Any) -> None:
        self._c, self._d, self._t = code, details, trailing

    def code(self) -> grpc.StatusCode:
        return self._c

    def details(self) -> str | None:
        return self._d

    def trailing_metadata(self) -> Any:
        return self._t


async def _final_error(call: Any, fallback: str) -> errors.NerfgradError:
    """The typed error for an aio stream that ended: its status, or ``fallback`` if it was OK."""
    code = await call.code()
    if code == grpc.StatusCode.OK:
        return errors.TransportError(fallback, status=code.name)
    return map_rpc_error(_CallStatus(code, await call.details(), await call.trailing_metadata()))


async def _write_error(call: Any, e: Exception) -> errors.NerfgradError:
    """The typed error for a state that could not be written to an aio stream: it had ended.

    Whatever ended the stream is the call's status, not the write's: a write after the end raises
    InvalidStateError, and the call's status is the server's (the UNAVAILABLE of a drain, say). A
    write that races the end fails inside gRPC, which then reports the call itself as INTERNAL
    ("Internal error from Core") and drops the server's status; that is a stream the server
    closed, so it is reported as one: UNAVAILABLE, a TransportError (reconnect and go on)."""
    if isinstance(e, grpc.RpcError) and e.code() == grpc.StatusCode.INTERNAL:
        details = e.details() if hasattr(e, "details") else str(e)
        return errors.TransportError(f"UNAVAILABLE: the stream ended before this state was sent ({details})",
                                     status=grpc.StatusCode.UNAVAILABLE.name)
    if isinstance(e, grpc.RpcError):
        return map_rpc_error(e)
    return await _final_error(call, "plan stream ended by the server")


class AsyncPlanStream:
    """One open Plan stream (asyncio); ``await step(...)`` sends a state and returns its answer."""

    def __init__(self, stub: GeometryStub, scene: str, goal: Any, params: Mapping[str, float] | None,
                 timeout: float | None, guide: str | None = None, obstacles: Obstacles | None = None) -> None:
        self._scene, self._goal, self._params, self._guide = scene, goal, params, guide
        self._obstacles = obstacles
        self._call = stub.Plan(timeout=timeout)
        self._seq = 0
        self._closed = False

    async def step(self, position: Any, velocity: Any = None, goal: Any = None,
                   params: Mapping[str, float] | None = None, obstacles: Obstacles | None = None) -> PlanStep:
        """As :meth:`PlanStream.step`."""
        if self._closed:
            raise errors.TransportError("plan stream is closed")
        first = self._seq == 0
        req = _plan_request(self._seq, self._scene, position, velocity,
                            self._goal if first and goal is None else goal,
                            self._params if first and params is None else params,
                            self._guide if first else None,
                            self._obstacles if first and obstacles is None else obstacles)
        try:
            await self._call.write(req)
        except (grpc.RpcError, asyncio.InvalidStateError) as e:
            self._closed = True
            raise await _write_error(self._call, e) from None
        try:
            m = await self._call.read()
        except grpc.RpcError as e:
            self._closed = True
            raise map_rpc_error(e) from None
        if m is grpc.aio.EOF:
            self._closed = True
            raise await _final_error(self._call, "plan stream ended by the server")
        self._seq += 1
        return _plan_step(m)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            await self._call.done_writing()
            while await self._call.read() is not grpc.aio.EOF:
                pass
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.CANCELLED:
                raise map_rpc_error(e) from None
        code = await self._call.code()
        if code not in (grpc.StatusCode.OK, grpc.StatusCode.CANCELLED):
            raise await _final_error(self._call, "plan stream failed")

    def cancel(self) -> None:
        self._closed = True
        self._call.cancel()

    async def __aenter__(self) -> "AsyncPlanStream":
        return self

    async def __aexit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            await self.close()
        else:
            self.cancel()


class AsyncGrpcClient:
    """The asyncio twin of :class:`GrpcClient` (same methods, awaited)."""

    def __init__(self, target: str = DEFAULT_TARGET, *, timeout: float | None = 10.0, retries: int = 3,
                 backoff: float = 0.05, max_message_bytes: int = MAX_MESSAGE_BYTES,
                 channel: grpc.aio.Channel | None = None) -> None:
        self._channel = channel or grpc.aio.insecure_channel(target, options=channel_options(max_message_bytes))
        self._stub = GeometryStub(self._channel)
        self.timeout = timeout
        self.retry = RetryPolicy(retries=retries, backoff=backoff)

    async def _unary(self, method: str, request: Any, timeout: float | None) -> Any:
        fn = getattr(self._stub, method)
        deadline = self.timeout if timeout is None else timeout

        async def once() -> Any:
            try:
                return await fn(request, timeout=deadline)
            except grpc.RpcError as e:
                raise map_rpc_error(e) from None

        return await self.retry.acall(once)

    async def list_scenes(self, *, timeout: float | None = None) -> list[SceneInfo]:
        return [_scene_info(s) for s in (await self._unary("ListScenes", pb.ListScenesRequest(), timeout)).scenes]

    async def scene(self, scene: str, *, timeout: float | None = None) -> SceneInfo:
        return _scene_info(await self._unary("GetScene", pb.GetSceneRequest(scene=scene), timeout))

    async def occupancy(self, scene: str, points: Any, radius: float | None = None, *, radii: Any = None,
                        obstacles: Obstacles | None = None,
                        timeout: float | None = None) -> np.ndarray:
        r = await self._unary("Occupancy", _occupancy_request(scene, points, radius, radii, obstacles), timeout)
        return decode_f32(r.probability, None, "probability")

    async def esdf_box(self, scene: str, lo: Any, hi: Any, shape: Any, *, gradient: bool = False,
                       method: str | None = None, obstacles: Obstacles | None = None,
                       timeout: float | None = None) -> BoxAnswer:
        r = await self._unary("EsdfBox", _box_request(scene, lo, hi, shape, gradient, method, obstacles), timeout)
        return _box_answer(r, lo, hi, gradient)

    async def esdf(self, scene: str, points: Any, *, method: str | None = None,
                   obstacles: Obstacles | None = None,
                   timeout: float | None = None) -> np.ndarray:
        req = pb.EsdfRequest(scene=scene, points=_points(points), method=method or "",
                             obstacles=to_proto(obstacles))
        r = await self._unary("Esdf", req, timeout)
        return decode_f32(r.distance, None, "distance")

    async def esdf_versioned(self, scene: str, points: Any, *, timeout: float | None = None) -> VersionedDistance:
        req = pb.EsdfRequest(scene=scene, points=_points(points), method="bisection")
        r = await self._unary("Esdf", req, timeout)
        return VersionedDistance(decode_f32(r.distance, None, "distance"), r.scene_version)

    async def gradient(self, scene: str, points: Any, *, method: str | None = None,
                       obstacles: Obstacles | None = None,
                       timeout: float | None = None) -> Distances:
        req = pb.GradientRequest(scene=scene, points=_points(points), method=method or "",
                                 obstacles=to_proto(obstacles))
        r = await self._unary("Gradient", req, timeout)
        return Distances(decode_f32(r.distance, None, "distance"), decode_f32(r.gradient, 3, "gradient"))

    async def rmp_step(self, scene: str, position: Any, velocity: Any, goal: Any,
                       params: Mapping[str, float] | None = None, *, obstacles: Obstacles | None = None,
                       timeout: float | None = None) -> RmpResult:
        req = pb.RmpStepRequest(scene=scene, states=_states(position, velocity, goal), params=_params(params),
                                obstacles=to_proto(obstacles))
        return _rmp_result(await self._unary("RmpStep", req, timeout))

    async def rollout(self, scene: str, start: Any, goal: Any, *, dt: float | None = None,
                      max_steps: int | None = None, tolerance: float | None = None,
                      params: Mapping[str, float] | None = None, guide: str | None = None,
                      obstacles: Obstacles | None = None,
                      timeout: float | None = None) -> Rollout:
        req = _rollout_request(scene, start, goal, dt, max_steps, tolerance, params, guide, obstacles)
        deadline = self.timeout if timeout is None else timeout

        async def once() -> Rollout:
            acc = _RolloutAssembler()
            try:
                async for m in self._stub.Rollout(req, timeout=deadline):
                    acc.add(m)
            except grpc.RpcError as e:
                raise map_rpc_error(e) from None
            return acc.result()

        return await self.retry.acall(once)

    def open_plan_stream(self, scene: str, goal: Any, params: Mapping[str, float] | None = None, *,
                         timeout: float | None = None, guide: str | None = None,
                         obstacles: Obstacles | None = None) -> AsyncPlanStream:
        return AsyncPlanStream(self._stub, scene, goal, params, timeout, guide, obstacles)

    async def plan_stream(self, scene: str, states: Iterable[Sequence[Any]] | AsyncIterable[Sequence[Any]],
                          goal: Any, params: Mapping[str, float] | None = None, *, timeout: float | None = None,
                          guide: str | None = None, reconnect: bool = False,
                          obstacles: Obstacles | None = None) -> AsyncIterator[PlanStep]:
        """Async generator: one :class:`PlanStep` per state, read lazily in lock step;
        ``reconnect`` as :meth:`GrpcClient.plan_stream`."""
        resume = _Resume(goal, obstacles)
        stream = self.open_plan_stream(scene, goal, params, timeout=timeout, guide=guide, obstacles=obstacles)

        async def step(state: Sequence[Any]) -> PlanStep:
            nonlocal stream
            p, v, g, o = resume.state(state)
            for attempt in range(self.retry.retries + 1):
                try:
                    return (await stream.step(p, v, g, obstacles=o))._replace(reconnects=resume.reconnects)
                except RETRYABLE as e:
                    if not reconnect or attempt == self.retry.retries:
                        raise
                    stream.cancel()
                    await asyncio.sleep(self.retry.delay(attempt, e))
                    stream, g, o = self.open_plan_stream(scene, resume.goal, params, timeout=timeout, guide=guide,
                                                         obstacles=resume.obstacles), None, None
                    resume.reconnects += 1
            raise AssertionError("unreachable")

        ok = False
        try:
            if hasattr(states, "__aiter__"):
                async for state in states:  # type: ignore[union-attr]
                    yield await step(state)
            else:
                for state in states:  # type: ignore[union-attr]
                    yield await step(state)
            ok = True
        finally:
            if ok:
                await stream.close()
            else:
                stream.cancel()

    async def close(self) -> None:
        await self._channel.close()

    async def __aenter__(self) -> "AsyncGrpcClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()
