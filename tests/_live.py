"""A live server for end-to-end tests: REST (uvicorn) and gRPC over one GeometryService, on real
free ports, in a background thread's event loop (the same wiring as nerfgrad.server, minus the
signal handling, which only a main thread may own; tests/test_grpc.py runs `nerfgrad serve`
itself for that)."""

from __future__ import annotations

import asyncio
import socket
import threading
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Coroutine

import uvicorn

from nerfgrad.api.grpc import GrpcConfig, GrpcServer
from nerfgrad.api.rest import create_app
from nerfgrad.batching import BatchConfig
from nerfgrad.dataplane import GeometryService
from nerfgrad.validation import Limits


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """``with LiveServer(dir) as srv:`` srv.grpc_target, srv.http_url, srv.service, srv.run(coro)."""

    def __init__(self, scenes_dir: Path, batch: BatchConfig = BatchConfig(threads=1), limits: Limits = Limits(),
                 http: bool = True) -> None:
        self.scenes_dir, self.batch, self.limits, self.with_http = scenes_dir, batch, limits, http
        self._ready: Future = Future()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True, name="live-server")

    async def _main(self) -> None:
        try:
            self.loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self.service = GeometryService.from_dir(self.scenes_dir, self.batch, self.limits)
            await self.service.start()
            self.grpc = GrpcServer(self.service, GrpcConfig(port=0, drain_grace_s=1.0))
            self.grpc_target = f"127.0.0.1:{await self.grpc.start()}"
            http = None
            if self.with_http:
                port = free_port()
                http = uvicorn.Server(uvicorn.Config(create_app(self.service, own_lifecycle=False), host="127.0.0.1",
                                                     port=port, log_level="warning", lifespan="on"))
                http_task = asyncio.create_task(http.serve())
                while not http.started:
                    if http_task.done():
                        http_task.result()
                    await asyncio.sleep(0.01)
                self.http_url = f"http://127.0.0.1:{port}"
        except BaseException as e:  # noqa: BLE001 - surfaced in the test thread
            self._ready.set_exception(e)
            raise
        self._ready.set_result(None)
        await self._stop.wait()
        if http is not None:
            http.should_exit = True
            await http_task
        await self.grpc.stop(1.0)
        await self.service.stop()

    def run(self, coro: Coroutine[Any, Any, Any], timeout: float = 30.0) -> Any:
        """Run a coroutine on the server's loop (to look at the service from a test)."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def __enter__(self) -> "LiveServer":
        self._thread.start()
        self._ready.result(timeout=120)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=30)
