"""Motion requests on the data plane: RMP steps, Plan streams and rollouts, for every protocol.

:class:`~nerfgrad.serving.dataplane.GeometryService` answers the geometry queries; the
:class:`MotionService` it owns (``service.motion``) answers the motion-policy requests on top of
them. The adapters decode their wire format into the plain values taken here (:class:`Robot`,
:class:`Tick`, [x, y, z] lists, parameter overrides as a mapping) and encode what comes back, so
REST (``POST /scenes/{scene}/rmp`` and ``/plan``) and gRPC (RmpStep, Plan, Rollout) share one set
of rules and one set of resources.

Rules; every error is a :mod:`nerfgrad.validation` error, which both protocols map alike:

- states are checked by :func:`nerfgrad.validation.check_points` (shape (B, 3), finite, at most
  ``limits.max_points`` robots); each robot gives a position and a goal, its velocity defaults to
  rest; positions, starts and goals lie in :func:`nerfgrad.validation.motion_box` (the scene's box
  plus a margin), velocity components within MAX_SPEED units/s;
- parameters are the scene's scene.json defaults with the request's overrides
  (:meth:`nerfgrad.motion.rmp.RmpParams.for_scene`); with the bisection distance, which is clamped
  at the top of the trained radius range, the influence radius may not go beyond it;
- a rollout takes 0..MAX_ROLLOUT_STEPS steps, a guide of :data:`nerfgrad.motion.guide.GUIDES`, and
  settings that :func:`nerfgrad.motion.rmp.check_rollout_settings` accepts (dt, tolerance,
  max_steps in their ranges); its estimated cost (:func:`nerfgrad.validation.rollout_cost`) must
  fit the server's budget (TooLarge otherwise); all of it is checked before the rollout is
  admitted to the pool. A rollout whose robot leaves +-MAX_COORDINATE (the integration diverged:
  too large a dt for the gains) ends with InvalidArgument, and no answer holding NaN or inf is
  ever returned (:func:`nerfgrad.validation.check_answer`);
- a Plan stream names its scene and goal in its first message, stays on that scene and keeps its
  guide; every message gives a position;
- the math's own errors (:class:`~nerfgrad.motion.rmp.RmpInputError`, a ValueError) become
  InvalidArgument with the same message and field.

Resources:

- every distance and gradient goes through the scene's batcher, so many robots, streams and
  rollouts share engine calls: one forward and one backward pass per control step;
- one policy merger per service (:class:`_Merger`) evaluates the policy once for all robots that
  one batched engine call answered;
- rollouts run in a bounded pool of their own (:class:`MotionConfig`): ``rollout_workers``
  threads and at most ``rollout_queue`` admitted rollouts waiting for one. A rollout beyond that
  is refused at once with Overloaded (REST 503 with Retry-After, gRPC UNAVAILABLE with
  ``retry-after-ms``, the mapping of every full queue of this service), so threads and memory
  stay bounded however many long /plan calls arrive. A rollout whose caller goes away (its task
  is cancelled: the client disconnected, the deadline passed) stops at its next control step
  and frees its slot;
- Plan streams plan their guide paths in a lane of their own (``guide_workers`` threads), so a
  stream's new goal never waits behind rollouts.

Units: positions and distances in world units, velocities units/s, accelerations units/s^2,
dt in seconds; gradients point away from obstacles.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping, Protocol, Sequence, TypeVar

import numpy as np
import torch

from nerfgrad import compiled
from nerfgrad.serving import metrics
from nerfgrad.serving.batching import BatchConfig, Batcher, Spinner
from nerfgrad.motion.guide import GUIDES, FreeSpaceGrid, GuideConfig, PathFollower, follower
from nerfgrad.motion.rmp import (
    MAX_STEPS,
    RmpInputError,
    RmpParams,
    RolloutResult,
    check_rollout_settings,
    rmp_step,
    rollout,
)
from nerfgrad.obstacles import Obstacles, distance_function
from nerfgrad.scene import Scene
from nerfgrad.settings import check, setting
from nerfgrad.validation import (
    MAX_COORDINATE,
    MAX_SPEED,
    Cost,
    InvalidArgument,
    Limits,
    Overloaded,
    check_answer,
    check_cost,
    check_in_motion_box,
    check_obstacles,
    check_points,
    obstacle_cost,
    plus,
    query_cost,
    rollout_cost,
)

log = logging.getLogger("nerfgrad")

T = TypeVar("T")

#: The most control steps one rollout may take (a 100 Hz robot for 16 minutes): the math's bound.
MAX_ROLLOUT_STEPS = MAX_STEPS
DEFAULT_MAX_STEPS = 2000
DEFAULT_TOLERANCE = 0.05  # world units
DEFAULT_GUIDE = "grid"  # rollouts follow the scene's guide grid unless asked for the pure RMP
#: How often a rollout thread waiting for its distance looks whether it was cancelled (seconds):
#: it never waits on a loop that has gone.
_CANCEL_POLL_S = 0.5
#: How long :meth:`MotionService.stop` waits for cancelled rollouts to leave their threads.
_STOP_WAIT_S = 10.0


@dataclass(frozen=True)
class MotionConfig:
    """The motion requests' resources, per server.

    rollout_workers: rollouts (REST /plan, gRPC Rollout) that run at once, each in a thread of
        its own. A rollout's thread mostly waits for its control step's batched distance, so
        concurrent rollouts share engine calls; the bound keeps threads, memory and the CPU that
        the policy math takes from growing with the number of callers.
    rollout_queue: admitted rollouts that may wait for a worker; one more is refused at once with
        Overloaded (503 / UNAVAILABLE, with retry_after_s) instead of waiting without bound.
    guide_workers: threads that plan Plan streams' guide paths (tens of milliseconds per goal),
        apart from the rollouts, so that a stream's new goal never waits for a rollout to end.
    retry_after_s: what Overloaded tells a refused rollout to wait.
    """

    rollout_workers: int = setting(4, min=1, unit="rollouts",
                                   help="rollouts (REST /plan, gRPC Rollout) that run at once, each in a thread")
    rollout_queue: int = setting(16, min=0, unit="rollouts",
                                 help="admitted rollouts that may wait for a worker; one more gets 503 / UNAVAILABLE")
    guide_workers: int = setting(2, min=1, unit="threads",
                                 help="threads that plan Plan streams' guide paths, apart from the rollouts")
    retry_after_s: int = setting(1, min=0, unit="s", help="the Retry-After a refused rollout is told")

    def __post_init__(self) -> None:
        check(self)  # a ConfigError (a ValueError) naming the field


class Geometry(Protocol):
    """What motion requests use of the data plane: :class:`nerfgrad.serving.dataplane.GeometryService`.

    Typed by its shape so that this module does not import the data plane that owns it (the
    import graph points one way: dataplane -> motion.service)."""

    limits: Limits
    batch_config: BatchConfig
    spinner: Spinner

    @property
    def scene_names(self) -> list[str]: ...

    def scene(self, name: str) -> Scene: ...

    def current(self, name: str) -> Served: ...

    def pin(self, name: str) -> contextlib.AbstractContextManager[Served]: ...


class Served(Protocol):
    """One served version of a scene (:class:`nerfgrad.serving.dataplane.LoadedScene`): a request pins one
    and finishes on it, so a scene swapped meanwhile never mixes into its answer."""

    scene: Scene
    batcher: Batcher

    async def gradient(self, points: Any, method: str | None = None,
                       obstacles: Any = None) -> tuple[np.ndarray, np.ndarray]: ...


@contextlib.contextmanager
def _invalid_argument() -> Iterator[None]:
    """The math's RmpInputError (a ValueError) as the service's InvalidArgument: same message, same field."""
    try:
        yield
    except RmpInputError as e:
        raise InvalidArgument(str(e), field=e.field) from None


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


def check_guide(guide: str | None) -> str:
    """The guide a request asked for (None: the default), or InvalidArgument."""
    guide = DEFAULT_GUIDE if guide is None else guide
    if guide not in GUIDES:
        raise InvalidArgument(f"'guide' must be one of {list(GUIDES)}, got {guide!r}", field="guide")
    return guide


# --- what the adapters decode into and get back ------------------------------------------------

@dataclass(frozen=True)
class Robot:
    """One robot's state as a request gives it; None where the request left a field out.
    position, goal: [x, y, z] world units; velocity: units/s (None: at rest)."""

    position: Any = None
    velocity: Any = None
    goal: Any = None

    def given(self) -> bool:
        return any(v is not None for v in (self.position, self.velocity, self.goal))


@dataclass(frozen=True)
class PolicyAnswer:
    """One policy evaluation for B robots."""

    acceleration: np.ndarray  # (B, 3) float32, units/s^2
    distance: np.ndarray      # (B,) float32, units, at each position
    gradient: np.ndarray      # (B, 3) float32, pointing away from obstacles


@dataclass(frozen=True)
class Tick:
    """One Plan-stream message as decoded; None where the message left a field out.

    scene: required in the first message, the same one (or none) after it. goal: required in the
    first message; a later one changes the goal (and replans a guided stream's path). params:
    overrides of the scene's parameters, kept until a later message brings others. guide: the
    first message's, or the default; later ones must repeat it or leave it out. obstacles: live
    obstacles (:func:`nerfgrad.validation.check_obstacles`): None keeps the stream's last set, an
    empty list clears it, a list replaces it (and replans a guided stream's path around them), so
    a robot sends its tracked obstacles only when they change."""

    position: Any = None
    velocity: Any = None
    goal: Any = None
    scene: str | None = None
    params: Mapping[str, Any] | None = None
    guide: str | None = None
    obstacles: Any = None


@dataclass(frozen=True)
class TickAnswer:
    """A Plan stream's answer to one message: the robot's next acceleration (units/s^2), the
    distance and gradient the policy used, and the attractor's target (world units)."""

    seq: int
    acceleration: np.ndarray  # (3,) float32
    distance: float
    gradient: np.ndarray      # (3,) float32, pointing away from obstacles
    target: list[float]


# --- policy merging ------------------------------------------------------------------------------

def _policy(items: list[tuple[np.ndarray, ...]], params: RmpParams) -> np.ndarray:
    """The policy on the concatenated states of ``items`` (x, v, goal, d, grad), float32 (B, 3):
    the compiled policy (:func:`nerfgrad.compiled.rmp`, within its stated bound of rmp_step) where
    it applies (well-conditioned parameters, d >= 0), else rmp_step in torch."""
    cat = [np.ascontiguousarray(np.concatenate(col), dtype=np.float32) for col in zip(*items)]
    if compiled.AVAILABLE and compiled.rmp_supported(params) and bool((cat[3] >= 0).all()):
        return compiled.rmp(*cat, compiled.rmp_vector(params))
    acc, _ = rmp_step(*(torch.from_numpy(c) for c in cat), params)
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


# --- the rollout pool ----------------------------------------------------------------------------

class _Cancelled(Exception):
    """Raised inside a rollout's worker thread when its caller went away or the service stops."""


class _Slot:
    """One admitted rollout's place in the pool; its fields are read and written under the pool's lock."""

    __slots__ = ("started", "abandoned")

    def __init__(self) -> None:
        self.started = False  # a worker thread took it
        self.abandoned = False  # its caller went away before that: the slot is already free


class _RolloutPool:
    """``workers`` threads for rollouts, at most ``workers + queue`` rollouts admitted at once.

    Admission is counted here, not by the executor's own (unbounded) queue, so that a full pool
    refuses at once. A slot is freed when its rollout leaves its thread, or at once when its
    caller goes away while it still waits for a thread (it then never runs).
    """

    def __init__(self, config: MotionConfig, spinner: Spinner) -> None:
        self.config, self.spinner = config, spinner
        self.capacity = config.rollout_workers + config.rollout_queue
        self._lock = threading.Lock()
        self.admitted = 0  # running + queued
        self.running = 0   # in a worker thread now
        self._executor: ThreadPoolExecutor | None = None
        self._stops: set[threading.Event] = set()  # each admitted rollout's stop flag

    def open(self) -> None:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.config.rollout_workers, thread_name_prefix="nerfgrad-rollout")

    async def close(self) -> None:
        """Refuse new rollouts; stop the admitted ones at their next step (their callers get
        Overloaded) and wait, bounded, for their threads to be free."""
        executor, self._executor = self._executor, None
        for stop in list(self._stops):
            stop.set()
        end = time.monotonic() + _STOP_WAIT_S
        while self.admitted and time.monotonic() < end:
            await asyncio.sleep(0.01)
        if self.admitted:
            log.warning("%d rollouts still in their threads after %.0f s", self.admitted, _STOP_WAIT_S)
        if executor is not None:
            executor.shutdown(wait=False)

    def _release(self, slot: _Slot) -> None:  # under self._lock
        self.admitted -= 1
        metrics.ROLLOUTS.labels("running" if slot.started else "queued").dec()

    async def run(self, fn: Callable[[], T], stop: threading.Event) -> T:
        """``fn()`` in a rollout thread, with the loop's spinner held meanwhile; Overloaded at once
        when the pool is full or closed. If the caller is cancelled, ``stop`` is set (``fn``
        should then end at its next step) and a rollout still queued never runs."""
        executor = self._executor
        retry = self.config.retry_after_s
        if executor is None:
            raise Overloaded("rollouts are not accepted now: the service is starting or shutting down",
                             retry_after_s=retry)
        slot = _Slot()
        with self._lock:
            full = self.admitted >= self.capacity
            if not full:
                self.admitted += 1
        if full:
            metrics.ROLLOUTS_REJECTED.inc()
            raise Overloaded(f"{self.capacity} rollouts are running or queued (the limit: {self.config.rollout_workers} "
                             f"workers + a queue of {self.config.rollout_queue}); retry later", retry_after_s=retry)
        metrics.ROLLOUTS.labels("queued").inc()

        def job() -> T:
            with self._lock:
                if slot.abandoned:
                    raise _Cancelled()
                slot.started = True
                self.running += 1
            metrics.ROLLOUTS.labels("queued").dec()
            metrics.ROLLOUTS.labels("running").inc()
            try:
                if stop.is_set():
                    raise _Cancelled()
                return fn()
            finally:
                with self._lock:
                    self.running -= 1
                    self._release(slot)

        self._stops.add(stop)
        try:
            return await self.spinner.in_thread(job, executor=executor)
        except _Cancelled:  # not the caller's own cancellation (that is CancelledError): the pool closed
            raise Overloaded("the service is shutting down: retry (on another replica)", retry_after_s=retry) from None
        finally:
            stop.set()  # after an answer a no-op; after a cancellation the thread ends at its next step
            self._stops.discard(stop)
            with self._lock:
                if not slot.started and not slot.abandoned:
                    slot.abandoned = True
                    self._release(slot)


# --- Plan streams --------------------------------------------------------------------------------

_ROBOT_0 = np.zeros(1, dtype=np.int64)  # a stream's follower holds one robot


class StreamGuide:
    """One Plan stream's guide: where its goal attractor pulls at each tick.

    With "grid", a shortest clear path on the scene's guide grid (with the stream's live
    obstacles in it) from the robot's position when the goal or the obstacles were set (or
    changed) to the goal, followed by pure pursuit (:class:`nerfgrad.motion.guide.PathFollower`):
    what /plan does, one client tick at a time. With "none", the goal itself. Planning a path
    takes tens of milliseconds, so it runs in the service's guide lane, once per goal and
    obstacle set (a message that repeats the goal in force plans nothing: clients that send the
    goal with every state cost one path, not one per tick); a tick costs a few small array
    operations.
    """

    def __init__(self, motion: "MotionService", scene: str, guide: str | None) -> None:
        self.motion, self.scene, self.kind = motion, scene, check_guide(guide)
        self._goal: list[float] | None = None
        self._follow: PathFollower | None = None

    async def set_goal(self, position: list[float], goal: list[float], obstacles: Obstacles | None,
                       replan: bool = False) -> None:
        """Follow ``goal`` from ``position``; ``replan``: plan again even for the goal in force
        (the obstacles changed)."""
        limits, scene = self.motion.geometry.limits, self.motion.geometry.scene(self.scene)
        for name, v in (("position", position), ("goal", goal)):  # finite and near the scene before any planning
            check_in_motion_box(scene, check_points([v], limits, name), name)
        if self._goal is not None and list(goal) == self._goal and not replan:
            return  # the goal in force, sent again (a client that sends it every tick): nothing to replan
        self._goal = list(goal)
        if self.kind == "grid":
            self._follow = await self.motion.plan_path(self.scene, position, goal, obstacles)

    @property
    def goal(self) -> list[float] | None:
        return self._goal

    @property
    def follower(self) -> PathFollower | None:
        """The path follower in force (None: the attractor pulls at the goal itself)."""
        return self._follow

    def target(self, position: list[float]) -> list[float]:
        """The attractor's target for the robot at ``position`` (world units)."""
        assert self._goal is not None, "set_goal first"
        if self._follow is None:
            return self._goal
        t, _ = self._follow.step(_ROBOT_0, np.asarray([position], dtype=np.float64))
        return t[0].tolist()


class PlanStream:
    """One Plan stream's state between its messages: scene, parameters, guide and sequence number.

    It holds no resource: a stream that ends or is cancelled leaves nothing behind but this
    object, and a cancelled tick cancels its one pending batcher request."""

    def __init__(self, motion: "MotionService") -> None:
        self.motion = motion
        self.seq = 0
        self.scene: str | None = None
        self.params: RmpParams | None = None
        self.guide: StreamGuide | None = None
        #: the live obstacles in force (Tick.obstacles: kept until a message replaces them)
        self.obstacles: Obstacles | None = None

    async def step(self, tick: Tick) -> TickAnswer:
        """Answer one message, in order: the acceleration for the robot's state."""
        m = self.motion
        if self.guide is None:  # the first message
            if not tick.scene:
                raise InvalidArgument("the first Plan message must name the 'scene'", field="scene")
            scene = m.geometry.scene(tick.scene).name
            if tick.goal is None:
                raise InvalidArgument("the first Plan message must give the 'goal'", field="goal")
            guide = StreamGuide(m, scene, tick.guide)
            self.scene, self.guide = scene, guide
        else:
            scene, guide = self.guide.scene, self.guide
            if tick.scene and tick.scene != scene:
                raise InvalidArgument(f"a Plan stream stays on one scene: opened on '{scene}', got "
                                      f"'{tick.scene}'", field="scene")
            if tick.guide and tick.guide != guide.kind:
                raise InvalidArgument(f"a Plan stream keeps its guide: opened with '{guide.kind}', got "
                                      f"'{tick.guide}'", field="guide")
        if self.params is None or tick.params is not None:
            self.params = m.params(scene, tick.params)
        if tick.position is None:
            raise InvalidArgument(f"Plan message {self.seq} has no 'position'", field="position")
        changed = tick.obstacles is not None
        if changed:
            obs = check_obstacles(tick.obstacles, m.geometry.limits)
            if obs is not None and obs.clouds:
                obs = await m.geometry.spinner.in_thread(obs.prepare)  # a large cloud's tree, off the loop
            self.obstacles = obs
        goal = tick.goal if tick.goal is not None else guide.goal
        if goal is not None and (tick.goal is not None or changed):
            await guide.set_goal(tick.position, goal, self.obstacles, replan=changed)
        fused = None if self.obstacles is not None else m.fused_tick(scene, tick, guide, self.params)
        if fused is not None:
            target, a = fused
        else:
            target = guide.target(tick.position)
            a = await m.rmp(scene, robot=Robot(tick.position, tick.velocity, target), params=self.params,
                            obstacles=self.obstacles)
        answer = TickAnswer(seq=self.seq, acceleration=a.acceleration[0], distance=float(a.distance[0]),
                            gradient=a.gradient[0], target=target)
        self.seq += 1
        return answer


# --- the service ---------------------------------------------------------------------------------

class MotionService:
    """The motion requests of one data plane (``GeometryService.motion``); ``start()`` before use."""

    def __init__(self, geometry: Geometry, config: MotionConfig = MotionConfig()) -> None:
        self.geometry = geometry
        self.config = config
        self._pool = _RolloutPool(config, geometry.spinner)
        self._guide_lane: ThreadPoolExecutor | None = None
        self._merger: _Merger | None = None
        # per served version (a swapped-out version's grid goes with it)
        self._grids: weakref.WeakKeyDictionary[Served, FreeSpaceGrid] = weakref.WeakKeyDictionary()
        self._grid_lock = threading.Lock()
        self._planning = 0  # guide paths in a lane thread now (plan_path), under _planning_lock
        self._planning_lock = threading.Lock()

    async def start(self) -> None:
        """Open the rollout pool and the guide lane, and build every scene's guide grid (in the
        guide lane, one scene after another), so that the service is ready only once the first
        guided rollout or Plan stream can start at once: a grid built on first use would make
        that caller, and every one behind it, wait for it (4.5 s on Lego). Each build's cost is
        logged (:meth:`guide_grid`)."""
        self._pool.open()
        if self._guide_lane is None:
            self._guide_lane = ThreadPoolExecutor(self.config.guide_workers, thread_name_prefix="nerfgrad-guide")
        for name in self.geometry.scene_names:
            await self.prepare(self.geometry.current(name))

    async def prepare(self, served: Served) -> None:
        """Build a served version's guide grid in the guide lane (:meth:`guide_grid`): before it
        becomes current, for a scene loaded or swapped while serving."""
        lane = self._guide_lane
        if lane is None:
            raise Overloaded("scenes are not prepared now: the service is starting or shutting down",
                             retry_after_s=self.config.retry_after_s)
        await self.geometry.spinner.in_thread(self.guide_grid, served, executor=lane)
        await self.geometry.spinner.in_thread(self._warm_compiled, served, executor=lane)

    @staticmethod
    def _warm_compiled(served: Served) -> None:
        """Call the compiled tick and policy once (the guide lane's thread), so that numba compiles
        them now, not on the event loop at a stream's first tick: a fresh install (no numba cache
        on disk) spends seconds there, which held every stream of a replica (a 24 s gap in the
        balancer's drain drill on a loaded 2-core machine)."""
        engine = served.batcher.engine
        w = engine._compiled
        if w is None or served.scene.distance.method != "bisection":
            return
        params = RmpParams.for_scene(served.scene.rmp)
        if not compiled.rmp_supported(params):
            return
        prm = compiled.rmp_vector(params)
        c = 0.5 * (np.asarray(served.scene.bounds.lo, np.float64) + np.asarray(served.scene.bounds.hi, np.float64))
        compiled.tick(w, engine._scope, c, np.zeros(3), c, None, prm)
        one = np.zeros((1, 3), np.float32)
        compiled.rmp(c[None].astype(np.float32), one, c[None].astype(np.float32), np.ones(1, np.float32), one, prm)

    async def stop(self) -> None:
        """Refuse new rollouts and stop the running ones (their callers get Overloaded); call it
        before the batchers stop, so that a rollout's step in flight is answered."""
        await self._pool.close()
        lane, self._guide_lane = self._guide_lane, None
        if lane is not None:
            lane.shutdown(wait=False)
        self._merger = None

    @property
    def running_rollouts(self) -> int:
        """Rollouts in a worker thread now (a cancelled one leaves at its next step)."""
        return self._pool.running

    @property
    def planning_paths(self) -> int:
        """Guide paths being planned in the guide lane now. A stream that ends while its path is
        planned does not stop the thread: the path is finished, then dropped. Counted from before
        the follower exists until it is the thread's return value, so once this reads 0 every
        follower ever planned is either held by its stream or already on its way to be freed."""
        return self._planning

    @property
    def admitted_rollouts(self) -> int:
        """Rollouts running or queued for a worker: at most rollout_workers + rollout_queue."""
        return self._pool.admitted

    # --- rules ---------------------------------------------------------------------------------

    def params(self, scene: str | Scene, overrides: Mapping[str, Any] | None = None) -> RmpParams:
        """The scene's default parameters (scene.json ``rmp``) with a request's overrides applied
        (``scene``: a name means the version served now).

        With the bisection distance, which is clamped at the top of the trained radius range, an
        influence radius beyond that range is rejected (the metric would act on a constant)."""
        s = self.geometry.scene(scene) if isinstance(scene, str) else scene
        with _invalid_argument():
            params = RmpParams.for_scene(s.rmp, overrides)
            if s.distance.method == "bisection":
                params.check_influence_radius(s.radius_range.world[1])
        return params

    # --- RMP steps -----------------------------------------------------------------------------

    async def rmp(self, scene: str, *, states: Sequence[Robot] | None = None, robot: Robot = Robot(),
                  params: RmpParams | Mapping[str, Any] | None = None, obstacles: Any = None) -> PolicyAnswer:
        """The next RMP acceleration for one robot (``robot``: row 0 of the answer) or many
        (``states``, answered in order; error fields then start with "states."), never both;
        ``params`` an RmpParams or overrides of the scene's.

        One batched distance-and-gradient call (merged with other callers' by the scene's
        batcher), then the policy, merged with the other robots answered by the same engine call.
        The whole step runs on the version of the scene served when it began. Live ``obstacles``
        (:func:`nerfgrad.validation.check_obstacles`) merge into the distance and gradient the
        policy sees (:func:`nerfgrad.obstacles.merge`)."""
        with self.geometry.pin(scene) as served:
            return await self._rmp(served, states, robot, params, obstacles)

    async def _rmp(self, served: Served, states: Sequence[Robot] | None, robot: Robot,
                   params: RmpParams | Mapping[str, Any] | None, obstacles: Any = None) -> PolicyAnswer:
        s = served.scene
        if states is not None:
            if robot.given():
                raise InvalidArgument("give one robot ('position', 'velocity', 'goal') or many ('states'), not both",
                                      field="states")
            if not states:
                raise InvalidArgument("'states' is empty: give at least one robot state", field="states")
            for i, st in enumerate(states):
                for name in ("position", "goal"):
                    if getattr(st, name) is None:
                        raise InvalidArgument(f"states[{i}] has no '{name}'", field=f"states.{name}")
            robots, prefix = list(states), "states."
        else:
            for name in ("position", "goal"):
                if getattr(robot, name) is None:
                    raise InvalidArgument(f"give '{name}' (one robot), or 'states' (many)", field=name)
            robots, prefix = [robot], ""
        limits = self.geometry.limits
        x = check_in_motion_box(s, check_points([r.position for r in robots], limits, f"{prefix}position"),
                                f"{prefix}position")
        v = check_points([[0.0, 0.0, 0.0] if r.velocity is None else r.velocity for r in robots], limits,
                         f"{prefix}velocity", bound=MAX_SPEED, unit="units/s")
        g = check_in_motion_box(s, check_points([r.goal for r in robots], limits, f"{prefix}goal"), f"{prefix}goal")
        p = params if isinstance(params, RmpParams) else self.params(s, params)
        obs = check_obstacles(obstacles, limits)
        check_cost(plus(query_cost(s, "gradient", len(x)), obstacle_cost(obs, len(x))), limits,
                   prefix.rstrip(".") or "position", f"an RMP step of {len(x)} robots")
        d, grad = await served.gradient(x, obstacles=obs)
        item = (x, v, g, d, grad)
        if self.geometry.batch_config.max_batch_requests == 1:
            acc = _policy([item], p)
        else:
            loop = asyncio.get_running_loop()
            if self._merger is None or self._merger.loop is not loop:
                self._merger = _Merger(loop)
            acc = await self._merger.submit(p, item)
        check_answer(f"rmp on {s.name}", acceleration=acc)
        return PolicyAnswer(acc, d, grad)

    def fused_tick(self, scene: str, tick: Tick, guide: StreamGuide,
                   params: RmpParams) -> tuple[list[float], PolicyAnswer] | None:
        """A Plan-stream tick as one compiled call (:func:`nerfgrad.compiled.tick`: the guide's
        target, the distance and gradient, the policy), on the event loop; None where it does not
        apply and the tick takes the batcher and the policy merger instead: the scene's kernel off
        or its default distance not the bisection, parameters the policy kernel does not take
        (:func:`nerfgrad.compiled.rmp_supported`), or other requests in the scene's batcher now
        (the caller is not lone: merged, many streams share one engine call). The caller keeps
        live obstacles on the other path (the merge with the scene is not compiled). The same
        rules as :meth:`rmp`: the position, velocity and target are checked alike, and the answer
        lies within the compiled kernel's stated bounds of that path's (decision 0018)."""
        with self.geometry.pin(scene) as served:
            s, batcher = served.scene, served.batcher
            engine = batcher.engine
            w = engine._compiled
            if w is None or s.distance.method != "bisection" or not compiled.rmp_supported(params) \
                    or not batcher.lone():
                return None
            limits = self.geometry.limits
            check_in_motion_box(s, check_points([tick.position], limits, "position"), "position")
            v = check_points([[0.0, 0.0, 0.0] if tick.velocity is None else tick.velocity], limits, "velocity",
                             bound=MAX_SPEED, unit="units/s")
            goal = np.asarray(guide.goal, dtype=np.float64)
            t0 = time.perf_counter()
            t, acc, d, g = compiled.tick(w, engine._scope, np.asarray(tick.position, dtype=np.float64).reshape(3),
                                         v[0].astype(np.float64), goal, guide.follower, compiled.rmp_vector(params))
            engine_s = time.perf_counter() - t0  # the one compiled call: guide step, distance, gradient, policy
            target = t.tolist()
            check_in_motion_box(s, check_points([target], limits, "goal"), "goal")
            batcher.answered_inline(engine_s)
            check_answer(f"rmp on {s.name}", acceleration=acc)
            return target, PolicyAnswer(acc[None], np.array([d], np.float32), g[None].copy())

    def stream(self) -> PlanStream:
        """A new Plan stream: call its ``step`` with each message, in order."""
        return PlanStream(self)

    # --- guides --------------------------------------------------------------------------------

    def guide_grid(self, scene: str | Served) -> FreeSpaceGrid:
        """A served scene's free-space grid for guided rollouts (:mod:`nerfgrad.motion.guide`), built
        from the engine's own distance (resolution^3 points: 4.5 s on Lego at one thread) and kept
        with that version (``scene``: a name means the version served now);
        :meth:`start` and :meth:`prepare` build each one before it is served, so a request never waits
        for one. It is a pure function of the read-only scene, so replicas stay interchangeable.
        Called from worker threads (rollouts, the guide lane); the engine is safe to share between threads."""
        served = self.geometry.current(scene) if isinstance(scene, str) else scene
        with self._grid_lock:
            grid = self._grids.get(served)
            if grid is None:
                s, engine = served.scene, served.batcher.engine
                t0 = time.perf_counter()
                grid = FreeSpaceGrid.build(lambda p: engine.esdf(p).numpy(), s.bounds.lo, s.bounds.hi, GuideConfig())
                self._grids[served] = grid
                log.info("built the guide grid of scene %s version %s (%d^3 nodes) in %.2f s", s.name, s.version,
                         grid.config.resolution, time.perf_counter() - t0)
        return grid

    async def plan_path(self, scene: str, start: Sequence[float], goal: Sequence[float],
                        obstacles: Obstacles | None = None) -> PathFollower:
        """A follower of the shortest clear grid path from ``start`` to ``goal`` (world units), around
        the scene and the live ``obstacles``, planned in the guide lane: never behind rollouts (only
        the scene's first grid build, once, is shared)."""
        lane = self._guide_lane
        if lane is None:
            raise Overloaded("paths are not planned now: the service is starting or shutting down",
                             retry_after_s=self.config.retry_after_s)

        def plan() -> PathFollower:
            with self._planning_lock:
                self._planning += 1
            try:
                grid = self.guide_grid(scene).with_obstacles(distance_function(obstacles))
                fol = follower(grid, [start], [goal])
                assert fol is not None
                return fol
            finally:
                with self._planning_lock:
                    self._planning -= 1

        return await self.geometry.spinner.in_thread(plan, executor=lane)

    # --- rollouts ------------------------------------------------------------------------------

    async def rollout(self, scene: str, start: Sequence[float], goal: Sequence[float], *, dt: float | None = None,
                      max_steps: int | None = None, tolerance: float | None = None,
                      params: Mapping[str, Any] | None = None, guide: str | None = None,
                      obstacles: Any = None) -> RolloutResult:
        """A server-side rollout of one robot from rest at ``start`` to ``goal`` ([x, y, z], world
        units), as REST /plan and gRPC Rollout.

        Every rule is checked first; then the rollout is admitted to the rollout pool (or refused
        with Overloaded) and its loop runs in a worker thread, each control step asking the
        scene's batcher for one distance and gradient, so concurrent rollouts and streams share
        engine calls. If the caller is cancelled (client gone, deadline passed) the rollout stops
        at its next step. A bisection scene's distance bottoms out at its floor
        (:func:`collision_distance`, just above the smallest trained radius), so reaching that
        value counts as a collision.

        ``guide``: "grid" (the default) lets the goal attractor follow a shortest clear path on the
        scene's guide grid (:mod:`nerfgrad.motion.guide`), which takes the robot around faces where
        the pure RMP stalls; "none" is the pure reactive RMP of docs/rmp.md.

        The whole rollout runs on the version of the scene served when it began (a swap meanwhile
        leaves it alone). Live ``obstacles`` stay where they are for the whole rollout: the policy
        sees them merged with the scene at every step and the guide's path goes around them.
        """
        with self.geometry.pin(scene) as served:
            return await self._rollout(served, start, goal, dt, max_steps, tolerance, params, guide, obstacles)

    async def _rollout(self, served: Served, start: Sequence[float], goal: Sequence[float], dt: float | None,
                       max_steps: int | None, tolerance: float | None, params: Mapping[str, Any] | None,
                       guide: str | None, obstacles: Any = None) -> RolloutResult:
        s = served.scene
        limits = self.geometry.limits
        x0 = check_in_motion_box(s, check_points([start], limits, "start"), "start")
        g0 = check_in_motion_box(s, check_points([goal], limits, "goal"), "goal")
        steps = DEFAULT_MAX_STEPS if max_steps is None else max_steps
        kind = check_guide(guide)
        p = self.params(s, params)
        period = p.dt if dt is None else dt
        tol = DEFAULT_TOLERANCE if tolerance is None else tolerance
        collision = collision_distance(s)
        with _invalid_argument():
            check_rollout_settings(dt=period, max_steps=steps, tolerance=tol, collision_distance=collision)
        obs = check_obstacles(obstacles, limits)
        nodes = GuideConfig().resolution ** 3
        per_step = obstacle_cost(obs, 1)
        obs_cost = obstacle_cost(obs, nodes if kind == "grid" else 0)
        check_cost(plus(rollout_cost(s, steps, kind, nodes),
                        Cost((steps + 1) * per_step.evaluations + obs_cost.evaluations, obs_cost.bytes)),
                   limits, "max_steps", f"a rollout of {steps} steps")
        loop = asyncio.get_running_loop()
        stop = threading.Event()

        def distance_and_gradient(points: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
            if stop.is_set():
                raise _Cancelled()
            if not bool((points.abs() <= MAX_COORDINATE).all()):  # NaN fails it too
                raise InvalidArgument(f"the rollout diverged: the robot reached {points[0].tolist()}, beyond "
                                      f"+-{MAX_COORDINATE:g} world units; lower 'dt' ({period:g} s) or the "
                                      "parameters' gains", field="dt")
            fut = asyncio.run_coroutine_threadsafe(served.gradient(points.numpy(), obstacles=obs), loop)
            while True:  # never blocked for good on a loop that went away: the stop flag is seen
                try:
                    return fut.result(timeout=_CANCEL_POLL_S)
                except concurrent.futures.TimeoutError:
                    if stop.is_set():
                        fut.cancel()
                        raise _Cancelled() from None

        def run() -> RolloutResult:
            if obs is not None:
                obs.prepare()  # a cloud's tree, in this thread
            grid = self.guide_grid(served).with_obstacles(distance_function(obs)) if kind == "grid" else None
            fol = follower(grid, x0, g0)
            return rollout(distance_and_gradient, x0[0], g0[0], p, dt=period, max_steps=steps, tolerance=tol,
                           collision_distance=collision, guide=fol)

        with _invalid_argument():
            result = await self._pool.run(run, stop)
        tr = result.trajectory(0)
        check_answer(f"rollout on {s.name}", positions=tr["positions"].numpy(), velocities=tr["velocities"].numpy(),
                     accelerations=tr["accelerations"].numpy(), distance=tr["distance"].numpy(),
                     min_clearance=result.min_clearance.numpy(), path_length=result.path_length.numpy())
        return result
