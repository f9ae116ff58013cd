"""One process serving every protocol over one :class:`~nerfgrad.serving.dataplane.GeometryService`.

uvicorn runs the REST app; the servers registered in :data:`SIDE_SERVERS` (gRPC) run beside it on
the same event loop, sharing the scenes, engines and batchers.

Graceful shutdown: this module, not uvicorn, owns SIGINT and SIGTERM. On the first signal every
server stops accepting and drains what it has in flight (HTTP requests, open streams) while the
batchers keep answering; then the batchers answer what they admitted and stop, and the process
exits 0. A second SIGINT forces the HTTP server down. (uvicorn's own handler would re-raise the
signal after its shutdown and kill the process before the other servers had drained.)
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch
import uvicorn

from nerfgrad.serving import metrics
from nerfgrad.api.grpc import GrpcConfig
from nerfgrad.api.http import HttpConfig, protocol_class
from nerfgrad.api.rest import create_app
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.serving.eventloop import loop_factory
from nerfgrad.serving.motion import MotionConfig
from nerfgrad.serving.repository import DEFAULT_POLL_S, SceneRepository, fingerprint
from nerfgrad.scene import default_scenes_dir, list_scenes
from nerfgrad.settings import check, group, resolve, setting
from nerfgrad.validation import Limits

log = logging.getLogger("nerfgrad")


#: uvicorn's log levels (it adds "trace" to logging's when imported).
LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")


@dataclass(frozen=True)
class ServeConfig:
    """Everything ``nerfgrad serve`` runs with. Each field is a flag and a NERFGRAD_* variable
    (:mod:`nerfgrad.settings` makes them from this dataclass and the groups it holds)."""

    scenes_dir: Path = setting(default_factory=default_scenes_dir, flag="scenes", metavar="DIR",
                               help="the scenes to serve: one subdirectory per scene",
                               default_text="the repository's scenes/ when run from a checkout, else ./scenes")
    scenes_poll_s: float = setting(DEFAULT_POLL_S, min=0, max=3600, unit="s",
                                   help="how often the scenes directory is polled for scenes that appear, change or go: "
                                        "each is loaded, swapped or unloaded without a restart (0: never, the scenes "
                                        "loaded at start are served until exit)")
    follow_symlinks: bool = setting(False, help="serve scenes that are symbolic links out of the scenes directory "
                                               "(by default such a scene stops the start, exit 2)")
    host: str = setting("127.0.0.1", metavar="ADDR",
                        help="address REST and gRPC listen on (0.0.0.0: every interface, as in a container)")
    http_port: int = setting(8000, min=0, max=65535, metavar="PORT", help="REST port (0: any free port)")
    grpc_port: int | None = setting(50051, min=0, max=65535, metavar="PORT", none="off",
                                    help="gRPC port (0: any free port; off: no gRPC server)")
    batching: bool = setting(True, help="merge concurrent requests into one engine call; --no-batching: one "
                                        "request per engine call, through the same queue (for comparisons)")
    batch: BatchConfig = group(BatchConfig, title="batching (per scene)")
    limits: Limits = group(Limits, title="request limits")
    motion: MotionConfig = group(MotionConfig, title="motion (rollouts and Plan streams)", prefix="motion-")
    # the gRPC server listens where ServeConfig says, and drains within the one shutdown grace
    grpc: GrpcConfig = group(GrpcConfig, title="gRPC", prefix="grpc-",
                             bound={"host": "host", "port": "grpc_port", "drain_grace_s": "shutdown_grace_s"})
    # REST's connection layer: read deadlines, the head size cap, connections per client (api/http.py)
    http: HttpConfig = group(HttpConfig, title="HTTP connections (slow clients)", prefix="http-")
    access_log: bool = setting(False, help="one log line per request (costs latency at control rates)")
    log_level: str = setting("info", choices=LOG_LEVELS, help="log level of the server and uvicorn")
    shutdown_grace_s: float = setting(10.0, min=0, unit="s",
                                      help="on SIGTERM or SIGINT, how long in-flight HTTP requests, gRPC calls and "
                                           "streams get to finish before they are cancelled")

    def __post_init__(self) -> None:
        check(self)


class SideServer(Protocol):
    """A server that runs beside REST: started after the scenes are warm, stopped on shutdown."""

    async def start(self) -> None: ...

    async def stop(self, grace_s: float) -> None: ...


#: "module:factory" of each server that runs beside REST; ``factory(service, config) -> SideServer``.
SIDE_SERVERS: list[str] = ["nerfgrad.api.grpc:side_server"]


class _Uvicorn(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self):  # signals are handled in run()
        yield


async def run(cfg: ServeConfig) -> None:
    """Load the scenes, warm them up, serve until SIGINT/SIGTERM, then shut down gracefully."""
    if cfg.batch.threads:
        torch.set_num_threads(cfg.batch.threads)
    batch = cfg.batch if cfg.batching else cfg.batch.unbatched()
    before = {n: fingerprint(cfg.scenes_dir, n) for n in list_scenes(cfg.scenes_dir)}  # a change while loading is seen
    service = GeometryService.from_dir(cfg.scenes_dir, batch, cfg.limits, motion=cfg.motion,
                                       follow_symlinks=cfg.follow_symlinks)
    await service.start()
    repository = SceneRepository(service, cfg.scenes_dir, poll_s=cfg.scenes_poll_s, follow_symlinks=cfg.follow_symlinks)
    repository.baseline(before)
    await repository.start()
    log.info("froze %d objects out of the garbage collector's reach", freeze_heap())
    metrics.watch_gc()  # after the freeze: /metrics shows the pauses of serving, not start-up's one
    http = _Uvicorn(uvicorn.Config(create_app(service, own_lifecycle=False), host=cfg.host, port=cfg.http_port,
                                   log_level=cfg.log_level, access_log=cfg.access_log, lifespan="on",
                                   timeout_graceful_shutdown=cfg.shutdown_grace_s, http=protocol_class(cfg.http)))
    sides: list[SideServer] = [resolve(p)(service, cfg) for p in SIDE_SERVERS]
    for s in sides:
        await s.start()
    stopping = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_signal(sig: signal.Signals) -> None:
        log.info("received %s: shutting down", sig.name)
        if http.should_exit and sig == signal.SIGINT:
            http.force_exit = True
        http.should_exit = True
        stopping.set()

    async def stop_sides() -> None:
        await stopping.wait()
        await asyncio.gather(*(s.stop(cfg.shutdown_grace_s) for s in sides))

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig)
    sides_stopped = asyncio.create_task(stop_sides())
    log.info("serving %s from %s on http://%s:%d", ", ".join(service.scene_names) or "no scenes",
             cfg.scenes_dir, cfg.host, cfg.http_port)
    try:
        await http.serve()
    finally:
        stopping.set()
        await repository.stop()
        await sides_stopped
        await service.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        log.info("stopped")


def freeze_heap() -> int:
    """Collect once, then move every object alive into the collector's permanent generation
    (``gc.freeze``); returns how many objects that froze.

    Why: a full (generation 2) collection walks every container object the process holds, and a
    server with torch, FastAPI, grpcio and its scenes loaded holds hundreds of thousands of them
    that live as long as the process: one full collection took 72-136 ms here (bench/rest.py prints
    it), and the request (or gRPC stream step) that happened to trigger it waited that long, with
    every other caller. Called once start-up is done (scenes loaded, engines warmed up): later
    full collections walk only what was made since. The frozen objects were all reachable (a collection ran first), so
    nothing that could be freed is kept. ``nerfgrad_gc_pause_seconds`` on /metrics shows the pauses.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def serve(cfg: ServeConfig) -> None:
    with asyncio.Runner(loop_factory=loop_factory()) as runner:
        runner.run(run(cfg))
