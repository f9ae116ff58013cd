"""Motion-policy queries on the data plane: validated RMP steps and rollouts, for every protocol.

The geometry queries have :class:`~nerfgrad.dataplane.GeometryService`; this module adds the
two policy queries on top of it, protocol-free, so that gRPC (RmpStep, Plan, Rollout) and REST
(``POST /scenes/{scene}/rmp`` and ``/plan``) share one set of rules:

- states are validated by :func:`nerfgrad.validation.check_points` (shape (B, 3), finite, at most
  ``limits.max_points`` robots); parameters are the scene's scene.json defaults with the request's
  overrides (:meth:`nerfgrad.motion.rmp.RmpParams.for_scene`), whose errors are INVALID_ARGUMENT;
- every distance and gradient goes through the scene's batcher, so many robots, streams and
  rollouts share engine calls: one forward and one backward pass per control step;
- the policy math is :func:`nerfgrad.motion.rmp.rmp_step` / :func:`nerfgrad.motion.rmp.rollout`, unchanged.

Units: positions and distances in world units, velocities units/s, accelerations units/s^2,
dt in seconds; gradients point away from obstacles.
"""

from __future__ import annotations

import asyncio
import threading
import weakref
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch

from nerfgrad.dataplane import GeometryService
from nerfgrad.motion.guide import GUIDES, follower
from nerfgrad.motion.rmp import RmpParams, RolloutResult, rmp_step, rollout
from nerfgrad.scene import Scene
from nerfgrad.validation import InvalidArgument, check_points

#: The most control steps one rollout may take (a 100 Hz robot for 16 minutes).
MAX_ROLLOUT_STEPS = 100_000
DEFAULT_MAX_STEPS = 2000
DEFAULT_TOLERANCE = 0.05  # world units
DEFAULT_GUIDE = "grid"  # rollouts follow the scene's guide grid unless asked for the pure RMP


def params_for(service: GeometryService, scene: str, overrides: Mapping[str, Any] | None) -> RmpParams:
    """The scene's default parameters (scene.json ``rmp``) with a request's overrides applied.

    With the bisection distance, which is clamped at the top of the trained radius range, an
    influence radius beyond that range is rejected (the metric would act on a constant).
    """
    s = service.scene(scene)
    params = RmpParams.for_scene(s.rmp, overrides)
    if s.distance.method == "bisection":
        params.check_influence_radius(s.radius_range.world[1])
    return params


def collision_distance(scene: Scene) -> float:
    """The distance at or below which the scene's default distance says "collided" (world units).

    The logit distance is signed: 0. The bisection distance cannot go below its floor, which is
    not r_min itself but the midpoint of the last bisection interval, r_min + (r_max - r_min) /
    2^(steps + 1) (head.bisection_radius returns 0.5 (lo + hi)); a robot within r_min of an
    obstacle reads exactly that value. Computed here with the same float32 arithmetic, so that
    ``d <= collision_distance(scene)`` holds exactly there (a threshold of r_min never would).
    Used by every rollout on a served scene: REST /plan, gRPC Rollout and eval-planning.
    """
    if scene.distance.method != "bisection":
        return 0.0
    r_lo, r_hi = scene.radius_range.world
    lo, hi = torch.tensor(r_lo, dtype=torch.float32), torch.tensor(r_hi, dtype=torch.float32)
    for _ in range(scene.distance.bisection_steps):
        hi = 0.5 * (lo + hi)  # every probe finds an obstacle: the interval shrinks toward r_lo
    return float(0.5 * (lo + hi))


def _states(service: GeometryService, position: Any, velocity: Any, goal: Any,
            prefix: str = "") -> tuple[np.ndarray, ...]:
    x = check_points(position, service.limits, f"{prefix}position")
    v = np.zeros_like(x) if velocity is None else check_points(velocity, service.limits, f"{prefix}velocity")
    g = check_points(goal, service.limits, f"{prefix}goal")
    for name, a in ((f"{prefix}velocity", v), (f"{prefix}goal", g)):
        if a.shape[0] not in (1, x.shape[0]):
            raise InvalidArgument(f"'{name}' has {a.shape[0]} rows for {x.shape[0]} positions", field=name)
    return x, np.broadcast_to(v, x.shape), np.broadcast_to(g, x.shape)


@dataclass(frozen=True)
class PolicyAnswer:
    """One policy evaluation for B robots."""

    acceleration: np.ndarray  # (B, 3) float32, units/s^2
    distance: np.ndarray      # (B,) float32, units, at each position
    gradient: np.ndarray      # (B, 3) float32, pointing away from obstacles


def _policy(items: list[tuple[np.ndarray, ...]], params: RmpParams) -> np.ndarray:
    """rmp_step on the concatenated states of ``items`` (x, v, goal, d, grad), float32 (B, 3)."""
    cat = [torch.from_numpy(np.ascontiguousarray(np.concatenate(col), dtype=np.float32)) for col in zip(*items)]
    acc, _ = rmp_step(*cat, params)
    return acc.numpy()


class _Merger:
    """Evaluates the policy once for all robots whose distances came back in the same event-loop
    turn, i.e. from the same batched engine call.

    The batcher merges the geometry of concurrent streams into one forward and backward pass;
    without this, each stream would then run the (small, fixed-cost) policy math on its own, in
    series on the event loop, and 64 streams would pay it 64 times. Nothing waits: a flush is
    scheduled for the next loop turn, after the continuations that are already ready. Robots
    with different parameters are evaluated in separate groups. Not used when batching is off
    (``max_batch_requests == 1``), so that "off" means no merging of anything.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.pending: list[tuple[RmpParams, tuple[np.ndarray, ...], asyncio.Future]] = []

    def submit(self, params: RmpParams, item: tuple[np.ndarray, ...]) -> asyncio.Future:
        fut = self.loop.create_future()
        if not self.pending:
            self.loop.call_soon(self._flush)
        self.pending.append((params, item, fut))
        return fut

    def _flush(self) -> None:
        batch, self.pending = self.pending, []
        groups: dict[RmpParams, list[tuple[tuple[np.ndarray, ...], asyncio.Future]]] = {}
        for params, item, fut in batch:
            if not fut.done():  # a caller that went away is skipped
                groups.setdefault(params, []).append((item, fut))
        for params, members in groups.items():
            try:
                acc = _policy([it for it, _ in members], params)
            except Exception as e:  # noqa: BLE001 - handed to each caller of the group
                for _, fut in members:
                    if not fut.done():
                        fut.set_exception(e)
                continue
            a = 0
            for it, fut in members:
                n = it[0].shape[0]
                if not fut.done():
                    fut.set_result(acc[a:a + n])
                a += n


_mergers: "weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, _Merger]" = weakref.WeakKeyDictionary()


async def rmp(service: GeometryService, scene: str, position: Any, velocity: Any, goal: Any,
              params: RmpParams | Mapping[str, Any] | None = None, *, field_prefix: str = "") -> PolicyAnswer:
    """The next RMP acceleration for B robots: position/velocity (B, 3) or (3,)-like rows, goal
    one row for all or one per robot; ``params`` an RmpParams or overrides of the scene's.
    ``field_prefix`` (e.g. "states.") goes before the field names in error messages.

    One batched distance-and-gradient call (merged with other callers' by the scene's batcher),
    then the policy, merged with the other robots answered by the same engine call."""
    x, v, g = _states(service, position, velocity, goal, field_prefix)
    p = params if isinstance(params, RmpParams) else params_for(service, scene, params)
    d, grad = await service.gradient(scene, x)
    item = (x, v, g, d, grad)
    if service.batch_config.max_batch_requests == 1:
        return PolicyAnswer(_policy([item], p), d, grad)
    loop = asyncio.get_running_loop()
    merger = _mergers.get(loop)
    if merger is None:
        merger = _mergers[loop] = _Merger(loop)
    return PolicyAnswer(await merger.submit(p, item), d, grad)


def check_guide(guide: str | None) -> str:
    """The guide a request asked for (None: the default), or InvalidArgument."""
    guide = DEFAULT_GUIDE if guide is None else guide
    if guide not in GUIDES:
        raise InvalidArgument(f"'guide' must be one of {list(GUIDES)}, got {guide!r}", field="guide")
    return guide


_ROBOT_0 = np.zeros(1, dtype=np.int64)  # a stream's follower holds one robot


class StreamGuide:
    """One Plan stream's guide: where its goal attractor pulls at each tick.

    With "grid", a shortest clear path on the scene's guide grid from the robot's position when
    the goal was set (or changed) to the goal, followed by pure pursuit
    (:class:`nerfgrad.motion.guide.PathFollower`): what /plan does, one client tick at a time. With
    "none", the goal itself. Planning a path takes tens of milliseconds, so it runs in a worker
    thread, once per goal; a tick costs a few small tensor operations.
    """

    def __init__(self, service: GeometryService, scene: str, guide: str | None) -> None:
        self.service, self.scene, self.kind = service, scene, check_guide(guide)
        self._goal: list[float] | None = None
        self._follow = None

    async def set_goal(self, position: list[float], goal: list[float]) -> None:
        for name, v in (("position", position), ("goal", goal)):  # finite before any planning
            check_points([v], self.service.limits, name)
        self._goal = list(goal)
        if self.kind == "grid":
            grid = await self.service.in_thread(self.service.guide_grid, self.scene)
            self._follow = await self.service.in_thread(follower, grid, [position], [goal])

    def target(self, position: list[float]) -> list[float]:
        """The attractor's target for the robot at ``position`` (world units)."""
        assert self._goal is not None, "set_goal first"
        if self._follow is None:
            return self._goal
        t, _ = self._follow.step(_ROBOT_0, np.asarray([position], dtype=np.float64))
        return t[0].tolist()


class _Cancelled(Exception):
    """Raised inside a rollout's worker thread when its caller went away."""


_running = 0
_running_lock = threading.Lock()


def running_rollouts() -> int:
    """Rollout threads still running in this process (a cancelled one ends at its next step)."""
    return _running


async def plan(service: GeometryService, scene: str, start: Any, goal: Any, *, dt: float | None = None,
               max_steps: int | None = None, tolerance: float | None = None,
               params: Mapping[str, Any] | None = None, guide: str | None = None) -> RolloutResult:
    """A server-side rollout from ``start`` to ``goal`` (one robot), as REST /plan and gRPC Rollout.

    The rollout loop runs in a worker thread; each of its control steps asks the scene's batcher
    for one distance and gradient, so concurrent rollouts and streams share engine calls. If the
    caller is cancelled (client gone, deadline passed) the rollout stops at its next step.
    A bisection scene's distance bottoms out at its floor (:func:`collision_distance`, just above
    the smallest trained radius), so reaching that value counts as a collision.

    ``guide``: "grid" (the default) lets the goal attractor follow a shortest clear path on the
    scene's guide grid (:mod:`nerfgrad.motion.guide`), which takes the robot around faces where the
    pure RMP stalls; "none" is the pure reactive RMP of docs/rmp.md.
    """
    s = service.scene(scene)
    x0 = check_points(start, service.limits, "start")
    g0 = check_points(goal, service.limits, "goal")
    if x0.shape[0] != 1 or g0.shape[0] != 1:
        raise InvalidArgument("a rollout has one 'start' and one 'goal' [x, y, z]", field="start")
    steps = DEFAULT_MAX_STEPS if max_steps is None else max_steps
    if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= MAX_ROLLOUT_STEPS:
        raise InvalidArgument(f"'max_steps' must be an integer in 0..{MAX_ROLLOUT_STEPS}, got {steps!r}",
                              field="max_steps")
    guide = check_guide(guide)
    p = params_for(service, scene, params)
    collision = collision_distance(s)
    loop = asyncio.get_running_loop()
    cancelled = threading.Event()

    def distance_and_gradient(points: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        if cancelled.is_set():
            raise _Cancelled()
        fut = asyncio.run_coroutine_threadsafe(service.gradient(scene, points.numpy()), loop)
        return fut.result()

    def run() -> RolloutResult:
        global _running
        with _running_lock:
            _running += 1
        try:
            fol = follower(service.guide_grid(scene), x0, g0) if guide == "grid" else None
            return rollout(distance_and_gradient, x0[0], g0[0], p, dt=dt, max_steps=steps,
                           tolerance=DEFAULT_TOLERANCE if tolerance is None else tolerance,
                           collision_distance=collision, guide=fol)
        finally:
            with _running_lock:
                _running -= 1

    try:
        return await service.in_thread(run)
    except BaseException:
        cancelled.set()  # the thread stops at its next step; nothing else holds resources
        raise
