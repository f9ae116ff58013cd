"""The one data plane behind both protocols (KServe's pattern): scenes, validation, batching.

REST and gRPC are thin adapters: they decode their wire format into plain values and numpy
arrays, call a :class:`GeometryService` method (or, for motion requests, one of its
:class:`~nerfgrad.serving.motion.MotionService`, ``service.motion``), and encode what comes back.
Every rule of :mod:`nerfgrad.validation` is applied here, once, so the two protocols cannot drift
apart. Results are float32 numpy arrays in world units; gradients point away from obstacles.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from nerfgrad.serving.batching import BatchConfig, Batcher, Spinner
from nerfgrad.engine import Engine
from nerfgrad.motion.rmp import RmpParams
from nerfgrad.serving.motion import MotionConfig, MotionService
from nerfgrad.obstacles import Obstacles, merge, merge_occupancy
from nerfgrad.scene import Scene, SceneError, list_scenes, load_scene
from nerfgrad.table import nodes as box_nodes
from nerfgrad.validation import (
    Limits,
    box_method,
    check_box,
    NotFound,
    check_answer,
    check_cost,
    check_method,
    check_obstacles,
    check_points,
    check_radii,
    check_scene_name,
    obstacle_cost,
    plus,
    query_cost,
)

log = logging.getLogger("nerfgrad")

#: Obstacle work (point-shape pairs, tree lookups weighted 4, points of trees still to build) up
#: to which the obstacles are evaluated on the event loop: below it a thread hop costs more than
#: the work. Above it they run in a worker thread, beside the scene's batched engine call.
INLINE_OBSTACLE_WORK = 20_000


@dataclass(eq=False)
class LoadedScene:
    """One version of one scene as served: its Scene, the batcher that answers for it, and how many
    requests hold it now.

    Why a unit of its own: a scene that changes on disk is swapped (:meth:`GeometryService.put`,
    driven by :mod:`nerfgrad.serving.repository`) by replacing its LoadedScene in one assignment on the
    event loop. A request pins the LoadedScene it starts on (:meth:`GeometryService.pin`) and
    finishes on it, validation, geometry and the version its answer carries alike, so no answer
    mixes two versions; the old version's batcher stops once its last request is done.
    The queries live here, rules and all; the service's own query methods pin and call them."""

    scene: Scene
    batcher: Batcher
    owner: "GeometryService" = field(repr=False)
    #: when this version began to be served (Unix time, s)
    loaded_at: float = field(default_factory=time.time)
    users: int = 0
    retired: bool = False
    _idle: asyncio.Event = field(default_factory=asyncio.Event, repr=False)

    @property
    def name(self) -> str:
        return self.scene.name

    @property
    def version(self) -> str:
        return self.scene.version

    @property
    def limits(self) -> Limits:
        return self.owner.limits  # the server's, one for every scene and version

    async def occupancy(self, points: Any, radius: float | None = None,
                        radii: Sequence[float] | np.ndarray | None = None, obstacles: Any = None) -> np.ndarray:
        """P(obstacle within r of x), (N,) float32; one ``radius`` or per-point ``radii``; with
        live ``obstacles`` (:func:`nerfgrad.validation.check_obstacles`), 1 - (1 - P_scene)(1 -
        P_obstacles), P_obstacles exactly 1 within r of a shape, else 0."""
        s = self.scene
        pts = check_points(points, self.limits)
        r = check_radii(s, len(pts), radius, radii)
        obs = check_obstacles(obstacles, self.limits)
        check_cost(plus(query_cost(s, "occupancy", len(pts)), obstacle_cost(obs, len(pts))), self.limits, "points",
                   f"an occupancy query of {len(pts)} points")
        p, (d_obs, _) = await self._with_obstacles(self.batcher.occupancy(pts, r), obs, pts)
        if d_obs is not None:
            p = merge_occupancy(p, (d_obs <= r).astype(np.float64))
        check_answer(f"occupancy on {s.name}", probability=p)
        return p

    async def esdf(self, points: Any, method: str | None = None, obstacles: Any = None) -> np.ndarray:
        """Distance to the nearest obstacle (N,) float32, world units; with live ``obstacles``,
        min(scene, obstacles)."""
        s = self.scene
        pts = check_points(points, self.limits)
        m = check_method(s, method)
        obs = check_obstacles(obstacles, self.limits)
        check_cost(plus(query_cost(s, "esdf", len(pts), m), obstacle_cost(obs, len(pts))), self.limits, "points",
                   f"an esdf query of {len(pts)} points")
        d, (d_obs, _) = await self._with_obstacles(self.batcher.esdf(pts, m), obs, pts)
        if d_obs is not None:
            d, _ = merge(d, None, d_obs, None)
        check_answer(f"esdf on {s.name}", distance=d)
        return d

    async def gradient(self, points: Any, method: str | None = None,
                       obstacles: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,), gradient (N,3)) float32; the gradient points away from obstacles. With
        live ``obstacles``: min(scene, obstacles) and the nearer one's gradient
        (:func:`nerfgrad.obstacles.merge`)."""
        s = self.scene
        pts = check_points(points, self.limits)
        m = check_method(s, method)
        obs = check_obstacles(obstacles, self.limits)
        check_cost(plus(query_cost(s, "gradient", len(pts), m), obstacle_cost(obs, len(pts))), self.limits, "points",
                   f"a gradient query of {len(pts)} points")
        (d, g), (d_obs, g_obs) = await self._with_obstacles(self.batcher.gradient(pts, m), obs, pts)
        if d_obs is not None:
            d, g = merge(d, g, d_obs, g_obs)
        check_answer(f"gradient on {s.name}", distance=d, gradient=g)
        return d, g

    async def esdf_box(self, lo: Any, hi: Any, shape: Any, *, gradient: bool = False,
                       method: str | None = None, obstacles: Any = None) -> tuple[np.ndarray, np.ndarray | None, str]:
        """The distance (and gradient) on a box's nodes, lo + (hi - lo) * (i, j, k) / (n - 1) in C
        order (x slowest): (distance (N,), gradient (N, 3) or None, the method that answered).
        The scene's table answers by default (:func:`box_method`); live ``obstacles`` merge as in
        :meth:`gradient`."""
        s = self.scene
        m = box_method(s, method)
        lo_, hi_, dims = check_box(lo, hi, shape, self.limits, m)
        obs = check_obstacles(obstacles, self.limits)
        n = dims[0] * dims[1] * dims[2]
        check_cost(plus(query_cost(s, "gradient" if gradient else "esdf", n, m), obstacle_cost(obs, n)), self.limits,
                   "shape", f"a box query of {n:,} nodes")
        pts = box_nodes(tuple(lo_), tuple(hi_), dims)
        if gradient:
            (d, g), (d_obs, g_obs) = await self._with_obstacles(self.batcher.gradient(pts, m), obs, pts)
            if d_obs is not None:
                d, g = merge(d, g, d_obs, g_obs)
            check_answer(f"esdf box on {s.name}", distance=d, gradient=g)
            return d, g, m
        d, (d_obs, _) = await self._with_obstacles(self.batcher.esdf(pts, m), obs, pts)
        if d_obs is not None:
            d, _ = merge(d, None, d_obs, None)
        check_answer(f"esdf box on {s.name}", distance=d)
        return d, None, m

    async def _with_obstacles(self, scene_part: Any, obs: Obstacles | None,
                              pts: np.ndarray) -> tuple[Any, tuple[np.ndarray | None, np.ndarray | None]]:
        """(the scene's answer, (the obstacles' distance, their gradient)), the two computed side by
        side: the scene's part through the batcher as for any request (requests with different
        obstacles still share one engine call), the obstacles' on the event loop when small
        (:data:`INLINE_OBSTACLE_WORK`), else in a worker thread, so that a large point cloud's
        tree never holds the loop, nor the batcher's other callers."""
        if obs is None:
            return await scene_part, (None, None)
        work = len(pts) * (obs.shapes + 4 * len(obs.clouds)) + sum(
            len(c.points) for c in obs.clouds if "tree" not in c.__dict__)
        if work <= INLINE_OBSTACLE_WORK:
            return await scene_part, obs.distance_and_gradient(pts)
        field_task = asyncio.ensure_future(self.owner.spinner.in_thread(
            lambda: obs.prepare().distance_and_gradient(pts)))
        try:
            answer = await scene_part
        except BaseException:
            field_task.cancel()
            raise
        return answer, await field_task

    def release(self) -> None:
        self.users -= 1
        if self.retired and self.users == 0:
            self._idle.set()

    async def retire(self) -> None:
        """No longer current: wait for the requests that hold it, then stop its batcher."""
        self.retired = True
        if self.users == 0:
            self._idle.set()
        await self._idle.wait()
        await self.batcher.stop()


@dataclass(frozen=True)
class LoadFailure:
    """The last failed load of a scene (its version before, if any, stays served)."""

    message: str
    at: float  # Unix time, s

    def to_dict(self) -> dict[str, Any]:
        return {"message": self.message, "at": self.at}


class GeometryService:
    """Loaded scenes with one engine and one batcher each. ``await start()`` before use.

    The scenes may change while it serves (:meth:`put`, :meth:`remove`: the scenes repository
    calls them); every method runs on the service's event loop, so a swap is one assignment."""

    def __init__(self, scenes: Sequence[Scene], batch: BatchConfig = BatchConfig(), limits: Limits = Limits(),
                 motion: MotionConfig = MotionConfig()) -> None:
        self.batch_config = batch
        self.limits = limits
        self.spinner = Spinner(batch.spin_us)  # one per service (its loop), shared by the scenes' batchers
        self._loaded: dict[str, LoadedScene] = {}
        for s in scenes:
            if s.name in self._loaded:
                raise SceneError(f"scene '{s.name}' given twice")
            self._loaded[s.name] = self._wrap(s)
        #: the last failed load of each scene whose files failed to load since (cleared by a good load)
        self.failures: dict[str, LoadFailure] = {}
        #: bumped by every change of the scenes served (what the OpenAPI document's bounds depend on)
        self.generation = 0
        #: called (no arguments) after every change of the scenes served or of readiness
        self.listeners: list[Callable[[], Any]] = []
        self._retiring: set[asyncio.Task] = set()
        self.ready = False
        self._started = False
        #: the motion requests (RMP steps, Plan streams, rollouts) over this service's scenes and batchers
        self.motion = MotionService(self, motion)

    def _wrap(self, scene: Scene) -> LoadedScene:
        engine = Engine(scene, use_kernel=self.batch_config.compiled)
        return LoadedScene(scene, Batcher(engine, self.batch_config, self.spinner), self)

    @classmethod
    def from_dir(cls, scenes_dir: str | Path, batch: BatchConfig = BatchConfig(), limits: Limits = Limits(),
                 names: Sequence[str] | None = None, motion: MotionConfig = MotionConfig(),
                 follow_symlinks: bool = False) -> "GeometryService":
        """Load every scene under ``scenes_dir`` (or just ``names``). A scene that fails to load
        fails the whole start-up with the loader's message (a SceneError): a replica that silently
        serves less than it was given is worse than one that does not start. Entries that are no
        scene are skipped and logged (:func:`~nerfgrad.scene.list_scenes`); ``follow_symlinks``
        lets scenes be symbolic links out of ``scenes_dir`` (:func:`~nerfgrad.scene.load_scene`)."""
        names = list(names) if names is not None else list_scenes(scenes_dir)
        scenes = []
        for n in names:
            scenes.append(load_scene(scenes_dir, n, follow_symlinks=follow_symlinks))
            log.info("loaded scene %s from %s", n, Path(scenes_dir) / n)
        if not scenes:
            log.warning("no scenes under %s: the server will report not ready", scenes_dir)
        return cls(scenes, batch, limits, motion)

    async def start(self) -> None:
        """Start every scene's batcher and warm its engine up, then the motion requests' threads and
        every scene's guide grid (:meth:`MotionService.start`); then the service is ready, so
        that the first request of any kind finds everything built."""
        if self._started:
            return
        self._started = True
        for s in self._loaded.values():
            await s.batcher.start()
        await self.motion.start()
        self._set_ready()

    async def stop(self) -> None:
        """Answer what is admitted, then stop (graceful shutdown). Rollouts stop first, at their
        next step, while the batchers still answer the step each one has in flight."""
        self.ready = False
        await self.motion.stop()
        for s in self._loaded.values():
            await s.batcher.stop()
        if self._retiring:
            await asyncio.gather(*self._retiring)
        self._started = False

    def _set_ready(self) -> None:
        self.ready = self._started and bool(self._loaded)
        for fn in self.listeners:
            fn()

    # --- scenes ----------------------------------------------------------------------------

    @property
    def scene_names(self) -> list[str]:
        return sorted(self._loaded)

    def current(self, name: str) -> LoadedScene:
        """The version of scene ``name`` served now (NotFound if there is none; a scene whose
        files failed to load says why)."""
        check_scene_name(name)
        try:
            return self._loaded[name]
        except KeyError:
            failed = self.failures.get(name)
            why = f"; its files failed to load: {failed.message}" if failed else ""
            raise NotFound(f"no scene named '{name}' (loaded: {', '.join(self.scene_names) or 'none'}){why}",
                           field="scene") from None

    @contextlib.contextmanager
    def pin(self, name: str) -> Iterator[LoadedScene]:
        """Hold the version of scene ``name`` served now for one request: a swap meanwhile does
        not touch it, and its batcher keeps answering until every holder is done."""
        s = self.current(name)
        s.users += 1
        try:
            yield s
        finally:
            s.release()

    def scene(self, name: str) -> Scene:
        return self.current(name).scene

    def batcher(self, name: str) -> Batcher:
        return self.current(name).batcher

    async def put(self, scene: Scene) -> LoadedScene:
        """Serve ``scene``: a new scene is added, a new version of a served one replaces it.

        The new version is made ready first (its batcher started and warmed up, its guide grid
        built: :meth:`MotionService.prepare`), while the old one serves on; then one assignment
        makes it current. Requests that pinned the old version finish on it; its batcher stops
        after the last. Clears the scene's load failure."""
        new = self._wrap(scene)
        if self._started:
            await new.batcher.start()
            try:
                await self.motion.prepare(new)
            except BaseException:
                await new.batcher.stop()
                raise
        old = self._loaded.get(scene.name)
        self._loaded[scene.name] = new
        self.failures.pop(scene.name, None)
        self._changed()
        if old is not None:
            self._retire(old)
        return new

    async def remove(self, name: str) -> None:
        """Stop serving scene ``name``: requests that hold it finish first."""
        old = self._loaded.pop(name, None)
        self.failures.pop(name, None)
        if old is not None:
            self._changed()
            self._retire(old)

    def _retire(self, old: LoadedScene) -> None:
        task = asyncio.get_running_loop().create_task(old.retire(), name=f"retire-{old.name}-{old.version}")
        self._retiring.add(task)
        task.add_done_callback(self._retiring.discard)

    def _changed(self) -> None:
        self.generation += 1
        if self._started:
            self._set_ready()

    def record_failure(self, name: str, message: str) -> LoadFailure:
        """Note that scene ``name``'s files failed to load (what GET /scenes/{scene} and a 404 report)."""
        f = self.failures[name] = LoadFailure(message, time.time())
        return f

    def serving(self, name: str) -> dict[str, Any]:
        """How scene ``name`` is served: its version, since when (Unix time, s), and the last load
        of its files that failed since then (None: the files on disk are what is served)."""
        s = self.current(name)
        failed = self.failures.get(name)
        return {"version": s.version, "loaded_at": s.loaded_at, "last_error": failed.to_dict() if failed else None}

    def summary(self, name: str) -> dict[str, Any]:
        """What a client needs to know of a scene, in one answer: ``GET /scenes`` lists it and the
        gRPC ``Scene`` message carries the same values, so both clients build the same SceneInfo
        from one call. ``max_points`` is this server's limit; ``default_params`` every RMP
        parameter a policy request starts from (scene.json ``rmp``, else the class defaults);
        ``version`` the scene's content hash (every distance answer carries it too, so a client
        cache can tell when its answers went stale); ``lipschitz`` the measured bound on the
        distance's slope (None where never measured); ``metadata`` the scene.json content
        (:meth:`describe`). Lengths in world units."""
        s = self.scene(name)
        return {"name": s.name, "units": s.units, "bounds": s.bounds.to_dict(),
                "radius_range": list(s.radius_range.world), "distance_method": s.distance.method, "k": s.k,
                "max_points": self.limits.max_points, "default_params": RmpParams.for_scene(s.rmp).to_dict(),
                "version": s.version, "lipschitz": s.distance.lipschitz_bound,
                "table": None if s.distance.table is None else _table_summary(s.distance.table),
                "metadata": s.metadata()}

    async def esdf_box(self, name: str, lo: Any, hi: Any, shape: Any, *, gradient: bool = False,
                       method: str | None = None, obstacles: Any = None) -> tuple[np.ndarray, np.ndarray | None, str]:
        with self.pin(name) as s:
            return await s.esdf_box(lo, hi, shape, gradient=gradient, method=method, obstacles=obstacles)

    def describe(self, name: str) -> dict[str, Any]:
        """Everything in the scene's scene.json."""
        return self.scene(name).metadata()

    # --- queries (validated, batched) ------------------------------------------------------

    async def occupancy(self, name: str, points: Any, radius: float | None = None,
                        radii: Sequence[float] | np.ndarray | None = None, obstacles: Any = None) -> np.ndarray:
        """P(obstacle within r of x), (N,) float32; one ``radius`` or per-point ``radii``."""
        with self.pin(name) as s:
            return await s.occupancy(points, radius, radii, obstacles)

    async def esdf(self, name: str, points: Any, method: str | None = None, obstacles: Any = None) -> np.ndarray:
        """Distance to the nearest obstacle (N,) float32, world units."""
        with self.pin(name) as s:
            return await s.esdf(points, method, obstacles)

    async def gradient(self, name: str, points: Any, method: str | None = None,
                       obstacles: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,), gradient (N,3)) float32; the gradient points away from obstacles."""
        with self.pin(name) as s:
            return await s.gradient(points, method, obstacles)

    def stats(self) -> Mapping[str, dict[str, int]]:
        return {n: {"engine_calls": s.batcher.engine_calls, "requests": s.batcher.requests_done,
                    "pending": s.batcher.pending} for n, s in self._loaded.items()}


def _table_summary(record: Mapping[str, Any]) -> dict[str, Any]:
    """What GET /scenes says of a scene's distance table: its size, margin and measured error
    against the head (scene.json's distance.table has the rest, the rule among it)."""
    keys = ("resolution", "margin", "memory_bytes", "error", "false_free_vs_head", "gradient_cosine_median_near")
    return {k: record.get(k) for k in keys}
