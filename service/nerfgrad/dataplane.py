"""The one data plane behind both protocols (KServe's pattern): scenes, validation, batching.

REST and gRPC are thin adapters: they decode their wire format into plain values and numpy
arrays, call a :class:`GeometryService` method, and encode what comes back. Every rule of
:mod:`nerfgrad.validation` is applied here, once, so the two protocols cannot drift apart.
Results are float32 numpy arrays in world units; gradients point away from obstacles.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

import numpy as np

from nerfgrad.batching import BatchConfig, Batcher, Spinner
from nerfgrad.engine import Engine
from nerfgrad.motion.guide import FreeSpaceGrid, GuideConfig
from nerfgrad.scene import Scene, SceneError, list_scenes, load_scene
from nerfgrad.validation import Limits, NotFound, check_method, check_points, check_radii, check_scene_name

log = logging.getLogger("nerfgrad")

T = TypeVar("T")


class GeometryService:
    """Loaded scenes with one engine and one batcher each. ``await start()`` before use."""

    def __init__(self, scenes: Sequence[Scene], batch: BatchConfig = BatchConfig(), limits: Limits = Limits()) -> None:
        self.batch_config = batch
        self.limits = limits
        self._scenes: dict[str, Scene] = {}
        for s in scenes:
            if s.name in self._scenes:
                raise SceneError(f"scene '{s.name}' given twice")
            self._scenes[s.name] = s
        self.spinner = Spinner(batch.spin_us)  # one per service (its loop), shared by the scenes' batchers
        self._batchers = {name: Batcher(Engine(s), batch, self.spinner) for name, s in self._scenes.items()}
        self.ready = False
        self._started = False
        self._grids: dict[str, FreeSpaceGrid] = {}
        self._grid_lock = threading.Lock()

    @classmethod
    def from_dir(cls, scenes_dir: str | Path, batch: BatchConfig = BatchConfig(), limits: Limits = Limits(),
                 names: Sequence[str] | None = None) -> "GeometryService":
        """Load every scene under ``scenes_dir`` (or just ``names``). A scene that fails to load
        fails the whole start-up with the loader's message: a replica that silently serves less
        than it was given is worse than one that does not start."""
        names = list(names) if names is not None else list_scenes(scenes_dir)
        scenes = []
        for n in names:
            scenes.append(load_scene(scenes_dir, n))
            log.info("loaded scene %s from %s", n, Path(scenes_dir) / n)
        if not scenes:
            log.warning("no scenes under %s: the server will report not ready", scenes_dir)
        return cls(scenes, batch, limits)

    async def start(self) -> None:
        """Start every scene's batcher and warm its engine up; then the service is ready."""
        if self._started:
            return
        self._started = True
        for b in self._batchers.values():
            await b.start()
        self.ready = bool(self._batchers)

    async def stop(self) -> None:
        """Answer what is admitted, then stop (graceful shutdown)."""
        self.ready = False
        for b in self._batchers.values():
            await b.stop()
        self._started = False

    # --- scenes ----------------------------------------------------------------------------

    @property
    def scene_names(self) -> list[str]:
        return sorted(self._scenes)

    def scene(self, name: str) -> Scene:
        check_scene_name(name)
        try:
            return self._scenes[name]
        except KeyError:
            raise NotFound(f"no scene named '{name}' (loaded: {', '.join(self.scene_names) or 'none'})",
                           field="scene") from None

    def batcher(self, name: str) -> Batcher:
        return self._batchers[self.scene(name).name]

    def summary(self, name: str) -> dict[str, Any]:
        """The short description that ``GET /scenes`` lists."""
        s = self.scene(name)
        return {"name": s.name, "units": s.units, "bounds": s.bounds.to_dict(),
                "radius_range": list(s.radius_range.world), "distance_method": s.distance.method, "k": s.k}

    def describe(self, name: str) -> dict[str, Any]:
        """Everything in the scene's scene.json."""
        return self.scene(name).metadata()

    # --- queries (validated, batched) ------------------------------------------------------

    async def occupancy(self, name: str, points: Any, radius: float | None = None,
                        radii: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        """P(obstacle within r of x), (N,) float32; one ``radius`` or per-point ``radii``."""
        s = self.scene(name)
        pts = check_points(points, self.limits)
        r = check_radii(s, len(pts), radius, radii)
        return await self._batchers[s.name].occupancy(pts, r)

    async def esdf(self, name: str, points: Any, method: str | None = None) -> np.ndarray:
        """Distance to the nearest obstacle (N,) float32, world units."""
        s = self.scene(name)
        pts = check_points(points, self.limits)
        return await self._batchers[s.name].esdf(pts, check_method(s, method))

    async def gradient(self, name: str, points: Any, method: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,), gradient (N,3)) float32; the gradient points away from obstacles."""
        s = self.scene(name)
        pts = check_points(points, self.limits)
        return await self._batchers[s.name].gradient(pts, check_method(s, method))

    async def in_thread(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in a worker thread (rollouts, path planning), with the loop's spinner held
        meanwhile: a spinning loop would compete with the thread for the GIL (see :class:`Spinner`)."""
        return await self.spinner.in_thread(fn, *args)

    def guide_grid(self, name: str) -> FreeSpaceGrid:
        """The scene's free-space grid for guided rollouts (:mod:`nerfgrad.motion.guide`), built on first
        use from the engine's own distance (resolution^3 points, about a second here) and kept.
        It is a pure function of the read-only scene, so replicas stay interchangeable. Called
        from worker threads (rollouts run in one); the engine is safe to share between threads."""
        s = self.scene(name)
        with self._grid_lock:
            grid = self._grids.get(s.name)
            if grid is None:
                engine = self._batchers[s.name].engine
                grid = FreeSpaceGrid.build(lambda p: engine.esdf(p).numpy(), s.bounds.lo, s.bounds.hi, GuideConfig())
                self._grids[s.name] = grid
                log.info("built the guide grid of scene %s (%d^3 nodes)", s.name, grid.config.resolution)
        return grid

    def stats(self) -> Mapping[str, dict[str, int]]:
        return {n: {"engine_calls": b.engine_calls, "requests": b.requests_done, "pending": b.pending}
                for n, b in self._batchers.items()}
