"""The scenes directory as a model repository: scenes that appear, change or go while the server runs.

Why polling, and not SIGHUP or inotify: a scenes volume is filled by something outside the
process (a Kubernetes init container or sidecar syncing a bucket, ``docker cp``, ``rsync``), on
filesystems where inotify may see nothing (network volumes, overlay mounts, the symlink swap of
a ConfigMap or git-sync), and in a container nobody is there to send a signal. A poll of a few
``stat`` calls every ``--scenes-poll-s`` seconds (5 by default; 0 turns it off) notices every
kind of change everywhere and costs nothing measurable.

Each poll (:meth:`SceneRepository.sync`):

- lists the directory with the one scene lister (:func:`nerfgrad.scene.list_scenes`);
- a scene whose files' fingerprint (inode, size and mtime of scene.json and the weights, links
  followed) differs from the one last seen, and has stayed the same for ``settle_s`` seconds
  (one poll interval by default: a sync tool that replaces the files one by one, or a copy still
  growing, is not read half-done), is loaded by the one loader
  (:func:`nerfgrad.scene.load_scene`) in a worker thread; if its content hash (the version)
  differs from the version served, it is swapped in atomically (:meth:`GeometryService.put`:
  made ready first, then one assignment; requests in flight finish on the version they started
  on);
- a scene that fails to load is logged, counted on /metrics (``nerfgrad_scene_loads_total``
  with result "failed", ``nerfgrad_scenes_failing``) and shown by ``GET /scenes/{scene}``
  (``serving.last_error``); the version served before, if any, stays served. It is tried again
  when its files change again;
- a scene that is gone from the directory is unloaded (requests that hold it finish first).

Writers should replace a scene whole (write it beside, then rename the directory, or swap a
link), but need not: a half-copied scene fails to load, is kept out, and is loaded once its
files stop changing into something valid. Start-up is stricter (a scene that fails stops the
start, :meth:`GeometryService.from_dir`); from then on a bad scene never takes a good one down.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from nerfgrad.serving import metrics
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.scene import SCENE_JSON, WEIGHTS, SceneError, list_scenes, load_scene

log = logging.getLogger("nerfgrad.serving.repository")

#: The default seconds between two polls of the scenes directory.
DEFAULT_POLL_S = 5.0

Fingerprint = tuple[tuple[int, int, int, int], ...]
Change = Literal["loaded", "swapped", "unchanged", "unloaded", "failed"]


def fingerprint(scenes_dir: Path, name: str) -> Fingerprint | None:
    """What a change of the scene's files changes: (device, inode, size, mtime in ns) of scene.json
    and the weights, through links (a swapped link is a change). None when either is missing."""
    out = []
    for f in (SCENE_JSON, WEIGHTS):
        try:
            st = os.stat(scenes_dir / name / f)
        except OSError:
            return None
        out.append((st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns))
    return tuple(out)


@dataclass
class SyncReport:
    """What one poll did, scene by scene (scenes it left alone are not listed)."""

    changes: dict[str, Change] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return any(c != "unchanged" for c in self.changes.values())


class SceneRepository:
    """Keeps a :class:`GeometryService`'s scenes equal to its scenes directory (see the module doc).

    ``await start()`` after the service has started (it takes the fingerprints of what the service
    loaded as its baseline), ``await stop()`` before the service stops. :meth:`sync` is one poll;
    polls never overlap."""

    def __init__(self, service: GeometryService, scenes_dir: str | Path, *, poll_s: float = DEFAULT_POLL_S,
                 settle_s: float | None = None, follow_symlinks: bool = False) -> None:
        """``settle_s``: how long a change's fingerprint must stay the same before it is read
        (None: ``poll_s``; 0: at once, as the tests that call :meth:`sync` themselves use)."""
        self.service = service
        self.scenes_dir = Path(scenes_dir)
        self.poll_s = poll_s
        self.settle_s = poll_s if settle_s is None else settle_s
        self.follow_symlinks = follow_symlinks
        self._seen: dict[str, Fingerprint | None] = {}
        self._settling: dict[str, tuple[Fingerprint | None, float]] = {}  # a change seen, and since when
        self._lock = asyncio.Lock()
        self._task: asyncio.Task | None = None

    def baseline(self, fingerprints: dict[str, Fingerprint | None] | None = None) -> None:
        """Take what the service serves now as what the directory holds: ``fingerprints`` taken
        before those scenes were read (so that a change during start-up is seen at the first
        poll), else the files' fingerprints now."""
        fps = fingerprints or {}
        self._seen = {n: fps.get(n, fingerprint(self.scenes_dir, n)) for n in self.service.scene_names}

    async def start(self) -> None:
        if not self._seen:
            self.baseline()
        if self.poll_s > 0 and self._task is None:
            self._task = asyncio.create_task(self._run(), name="scenes-poll")
            log.info("watching %s for scene changes every %g s", self.scenes_dir, self.poll_s)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(self.poll_s)
            try:
                await self.sync()
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - a poll that fails must not end the watching; logged
                log.exception("polling the scenes directory %s failed; trying again in %g s",
                              self.scenes_dir, self.poll_s)

    async def sync(self) -> SyncReport:
        """One poll: load what is new or changed, unload what is gone (see the module doc)."""
        async with self._lock:
            report = SyncReport()
            if not self.scenes_dir.is_dir():  # an unmounted volume is no reason to unload everything
                log.error("scenes directory %s is gone, keeping the %d scenes loaded", self.scenes_dir,
                          len(self.service.scene_names))
                return report
            try:
                names = await asyncio.to_thread(list_scenes, self.scenes_dir)
            except SceneError as e:  # the directory itself cannot be read: keep serving what is loaded
                log.error("scenes directory unreadable, keeping the %d scenes loaded: %s",
                          len(self.service.scene_names), e)
                return report
            now = time.monotonic()
            for name in names:
                fp = fingerprint(self.scenes_dir, name)
                if name in self._seen and fp == self._seen[name]:
                    self._settling.pop(name, None)
                    continue
                first, since = self._settling.get(name, (None, now))
                if first != fp:
                    first, since = fp, now
                    self._settling[name] = (fp, now)
                if now - since < self.settle_s:
                    continue  # still changing, or not yet seen unchanged for settle_s
                self._settling.pop(name, None)
                report.changes[name] = await self._load(name, fp)
            for name in [n for n in self._seen if n not in names]:
                await self.service.remove(name)
                del self._seen[name]
                report.changes[name] = "unloaded"
                metrics.SCENE_LOADS.labels("unloaded").inc()
                log.info("unloaded scene %s: gone from %s", name, self.scenes_dir)
            for name in [n for n in self.service.failures if n not in names]:
                self.service.failures.pop(name)  # a broken scene that was removed fails no more
            metrics.SCENES_FAILING.set(len(self.service.failures))
            return report

    async def _load(self, name: str, fp: Fingerprint | None) -> Change:
        self._seen[name] = fp  # tried once per change of its files, whatever the outcome
        try:
            scene = await asyncio.to_thread(load_scene, self.scenes_dir, name, follow_symlinks=self.follow_symlinks)
        except (SceneError, OSError) as e:
            return self._failed(name, str(e))
        try:
            served = self.service.current(name) if name in self.service.scene_names else None
            if served is not None and served.version == scene.version:
                self.service.failures.pop(name, None)  # the files are back to what is served
                return "unchanged"
            await self.service.put(scene)
        except Exception as e:  # noqa: BLE001 - a scene that cannot be made ready is a failed load, logged
            log.exception("scene %s loaded but could not be made ready", name)
            return self._failed(name, f"{type(e).__name__}: {e}")
        change: Change = "loaded" if served is None else "swapped"
        metrics.SCENE_LOADS.labels(change).inc()
        log.info("%s scene %s version %s%s", change, name, scene.version,
                 "" if served is None else f" (was {served.version})")
        return change

    def _failed(self, name: str, message: str) -> Change:
        self.service.record_failure(name, message)
        metrics.SCENE_LOADS.labels("failed").inc()
        kept = name in self.service.scene_names
        log.error("scene %s failed to load%s: %s", name,
                  f", version {self.service.current(name).version} stays served" if kept else "", message)
        return "failed"
