"""The one data plane behind both protocols (KServe's pattern): scenes, validation, batching.

REST and gRPC are thin adapters: they decode their wire format into plain values and numpy
arrays, call a :class:`GeometryService` method (or, for motion requests, one of its
:class:`~nerfgrad.motion.service.MotionService`, ``service.motion``), and encode what comes back.
Every rule of :mod:`nerfgrad.validation` is applied here, once, so the two protocols cannot drift
apart. Results are float32 numpy arrays in world units; gradients point away from obstacles.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from nerfgrad.batching import BatchConfig, Batcher, Spinner
from nerfgrad.engine import Engine
from nerfgrad.motion.rmp import RmpParams
from nerfgrad.motion.service import MotionConfig, MotionService
from nerfgrad.scene import Scene, SceneError, list_scenes, load_scene
from nerfgrad.validation import (
    Limits,
    NotFound,
    check_answer,
    check_cost,
    check_method,
    check_points,
    check_radii,
    check_scene_name,
    query_cost,
)

log = logging.getLogger("nerfgrad")


class GeometryService:
    """Loaded scenes with one engine and one batcher each. ``await start()`` before use."""

    def __init__(self, scenes: Sequence[Scene], batch: BatchConfig = BatchConfig(), limits: Limits = Limits(),
                 motion: MotionConfig = MotionConfig()) -> None:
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
        #: the motion requests (RMP steps, Plan streams, rollouts) over this service's scenes and batchers
        self.motion = MotionService(self, motion)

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
        for b in self._batchers.values():
            await b.start()
        await self.motion.start()
        self.ready = bool(self._batchers)

    async def stop(self) -> None:
        """Answer what is admitted, then stop (graceful shutdown). Rollouts stop first, at their
        next step, while the batchers still answer the step each one has in flight."""
        self.ready = False
        await self.motion.stop()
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
                "version": s.version, "lipschitz": s.distance.lipschitz_bound, "metadata": s.metadata()}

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
        check_cost(query_cost(s, "occupancy", len(pts)), self.limits, "points", f"an occupancy query of {len(pts)} points")
        p = await self._batchers[s.name].occupancy(pts, r)
        check_answer(f"occupancy on {s.name}", probability=p)
        return p

    async def esdf(self, name: str, points: Any, method: str | None = None) -> np.ndarray:
        """Distance to the nearest obstacle (N,) float32, world units."""
        s = self.scene(name)
        pts = check_points(points, self.limits)
        m = check_method(s, method)
        check_cost(query_cost(s, "esdf", len(pts), m), self.limits, "points", f"an esdf query of {len(pts)} points")
        d = await self._batchers[s.name].esdf(pts, m)
        check_answer(f"esdf on {s.name}", distance=d)
        return d

    async def gradient(self, name: str, points: Any, method: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,), gradient (N,3)) float32; the gradient points away from obstacles."""
        s = self.scene(name)
        pts = check_points(points, self.limits)
        m = check_method(s, method)
        check_cost(query_cost(s, "gradient", len(pts), m), self.limits, "points",
                   f"a gradient query of {len(pts)} points")
        d, g = await self._batchers[s.name].gradient(pts, m)
        check_answer(f"gradient on {s.name}", distance=d, gradient=g)
        return d, g

    def stats(self) -> Mapping[str, dict[str, int]]:
        return {n: {"engine_calls": b.engine_calls, "requests": b.requests_done, "pending": b.pending}
                for n, b in self._batchers.items()}
