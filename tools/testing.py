"""Servers on free loopback ports, for the tests and the benchmarks: the one launcher both use.

Why here and not in tests/ or bench/: the tests must not depend on bench/, and bench/ must not
copy test code, so the launcher lives in the package, as a development-support module. Serving
never imports it (nothing under nerfgrad.server, nerfgrad.api or nerfgrad.cli does).

- :func:`free_port`: a free TCP port on 127.0.0.1.
- :class:`LiveServer`: REST (uvicorn) and gRPC over one GeometryService in a background thread's
  event loop of this process (the wiring of nerfgrad.server minus its signal handling, which only
  a main thread may own), so that a test can look at the service while it serves.
- :class:`Balancer`: Debian's nginx in front of replicas, from deploy/nginx's template (REST
  over HTTP/1.1 keep-alive, gRPC over HTTP/2), on loopback ports; :func:`find_nginx` says
  whether there is one; :func:`cluster`: replicas and a Balancer in front of them.
- :func:`scene_variant`: a copy of a scene whose answers differ (another version), for the
  tests and benchmarks of scenes that change while served.
- :class:`ServerProcess` and :func:`serve_process`: a server command (`python -m nerfgrad serve`,
  or a benchmark's zero-work floor server) in a subprocess, ready once GET /readyz answers 200,
  stopped by SIGTERM: the real process, signals and start-up included.

Every server binds 127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import os
import shutil
import signal
import socket
import string
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable, Coroutine, Iterator, Sequence, TypeVar

import uvicorn

from nerfgrad.api.grpc import GrpcConfig, GrpcServer
from nerfgrad.api.http import HttpConfig, protocol_class
from nerfgrad.api.rest import create_app
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.serving.motion import MotionConfig
from nerfgrad.serving.repository import SceneRepository
from nerfgrad.scene import SCENE_JSON, WEIGHTS, check_scene_name
from nerfgrad.validation import Limits

HOST = "127.0.0.1"
T = TypeVar("T")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def wait_until(predicate: Callable[[], T], timeout: float, what: str, interval: float = 0.05) -> T:
    """Poll ``predicate`` every ``interval`` s until it returns something true, and return that.

    The tests' one way to wait for something another thread or process does. ``timeout`` only
    bounds a hang, so make it generous: reaching it fails the test with AssertionError naming
    ``what``, and nothing here claims how fast anything is (the guide: never assert a time). The
    predicate may raise to stop the wait early (a process that exited, say)."""
    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise AssertionError(f"still waiting for {what} after {timeout:g} s")
        time.sleep(interval)
    return value


class LiveServer:
    """``with LiveServer(dir) as srv:`` srv.grpc_target, srv.http_url, srv.service, srv.run(coro).

    ``http=False`` serves gRPC only (no uvicorn); ``http_config`` sets REST's connection limits
    (read deadlines, connections per client: nerfgrad.api.http), ``grpc_config`` gRPC's (its port
    is the one it binds: 0 for a free one); ``scenes_poll_s`` > 0 watches the
    scenes directory as ``nerfgrad serve`` does (nerfgrad.serving.repository; ``srv.repository``).
    """

    def __init__(self, scenes_dir: Path, batch: BatchConfig = BatchConfig(threads=1), limits: Limits = Limits(),
                 http: bool = True, motion: MotionConfig = MotionConfig(),
                 http_config: HttpConfig = HttpConfig(), scenes_poll_s: float = 0.0,
                 grpc_config: GrpcConfig = GrpcConfig(port=0, drain_grace_s=1.0)) -> None:
        self.scenes_dir, self.batch, self.limits, self.with_http = scenes_dir, batch, limits, http
        self.scenes_poll_s = scenes_poll_s
        self.http_config = http_config
        self.grpc_config = grpc_config
        self.motion = motion
        self._ready: Future = Future()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True, name="live-server")

    async def _main(self) -> None:
        try:
            self.loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self.service = GeometryService.from_dir(self.scenes_dir, self.batch, self.limits, motion=self.motion)
            await self.service.start()
            self.repository = SceneRepository(self.service, self.scenes_dir, poll_s=self.scenes_poll_s)
            await self.repository.start()
            self.grpc = GrpcServer(self.service, self.grpc_config)
            self.grpc_target = f"{HOST}:{await self.grpc.start()}"
            http = None
            if self.with_http:
                port = free_port()
                http = uvicorn.Server(uvicorn.Config(create_app(self.service, own_lifecycle=False), host=HOST,
                                                     port=port, log_level="warning", lifespan="on",
                                                     http=protocol_class(self.http_config)))
                http_task = asyncio.create_task(http.serve())
                while not http.started:
                    if http_task.done():
                        http_task.result()
                    await asyncio.sleep(0.01)
                self.http_url = f"http://{HOST}:{port}"
        except BaseException as e:  # noqa: BLE001 - surfaced in the caller's thread
            self._ready.set_exception(e)
            raise
        self._ready.set_result(None)
        await self._stop.wait()
        if http is not None:
            http.should_exit = True
            await http_task
        await self.repository.stop()
        await self.grpc.stop(1.0)
        await self.service.stop()

    def run(self, coro: Coroutine[Any, Any, Any], timeout: float = 30.0) -> Any:
        """Run a coroutine on the server's loop (to look at the service from the caller's thread)."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def __enter__(self) -> "LiveServer":
        self._thread.start()
        self._ready.result(timeout=120)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=30)


#: deploy/nginx's template, which the compose file's nginx renders too (one config for both).
NGINX_TEMPLATE = Path(__file__).resolve().parents[1] / "deploy" / "nginx" / "nerfgrad.conf.template"
#: What the access log of :class:`Balancer` writes per request: the replicas tried (comma-separated
#: when nginx retried on another), their statuses, and the status answered.
_LB_LOG_FORMAT = "$upstream_addr|$upstream_status|$status"


def find_nginx() -> str | None:
    """The nginx binary (PATH, then Debian's /usr/sbin), or None."""
    return shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None)


class Balancer:
    """nginx on two free loopback ports (``http_url``, ``grpc_target``) in front of ``replicas``
    (:class:`ServerProcess` objects with gRPC ports), configured by deploy/nginx's template, from
    ``with`` until the context ends. ``log_path`` holds one line per request
    (:data:`_LB_LOG_FORMAT`); :meth:`retried` counts the requests nginx sent to a second replica.

    Everything nginx writes (config, pid, temp files, logs) is in a temporary directory of its
    own; it runs in the foreground (``daemon off``) under this process."""

    def __init__(self, replicas: Sequence["ServerProcess"], *, fail_timeout_s: float = 2.0) -> None:
        nginx = find_nginx()
        if nginx is None:
            raise FileNotFoundError("nginx is not installed (Debian: apt-get install nginx)")
        self.replicas = list(replicas)
        self.http_port, self.grpc_port = free_port(), free_port()
        self._dir = tempfile.TemporaryDirectory(prefix="nerfgrad-lb-")
        d = Path(self._dir.name)
        os.chmod(d, 0o755)
        for sub in ("body", "proxy", "fastcgi", "uwsgi", "scgi"):
            (d / sub).mkdir()
            os.chmod(d / sub, 0o777)  # nginx's workers drop root (to nobody) and must write here
        self.log_path = d / "access.log"

        def servers(ports: list[int]) -> str:
            return "\n    ".join(f"server {HOST}:{p} max_fails=1 fail_timeout={fail_timeout_s:g}s;" for p in ports)

        site = string.Template(NGINX_TEMPLATE.read_text()).safe_substitute(  # nginx's own $variables stay
            LB_REST_SERVERS=servers([r.port for r in self.replicas]),
            LB_GRPC_SERVERS=servers([r.grpc_port for r in self.replicas]),  # type: ignore[misc]
            LB_REST_PORT=f"{HOST}:{self.http_port}", LB_GRPC_PORT=f"{HOST}:{self.grpc_port}")
        if "${LB_" in site:
            raise ValueError(f"{NGINX_TEMPLATE}: a placeholder the harness does not fill: {site[site.index('${LB_'):][:40]}")
        (d / "nerfgrad.conf").write_text(site)
        (d / "nginx.conf").write_text(f"""daemon off;
worker_processes 1;
pid {d}/nginx.pid;
error_log {d}/error.log warn;
events {{ worker_connections 4096; }}
http {{
    log_format lb '{_LB_LOG_FORMAT}';
    access_log {self.log_path} lb;
    client_body_temp_path {d}/body;
    proxy_temp_path {d}/proxy;
    fastcgi_temp_path {d}/fastcgi;
    uwsgi_temp_path {d}/uwsgi;
    scgi_temp_path {d}/scgi;
    include {d}/nerfgrad.conf;
}}
""")
        self.process = ServerProcess([nginx, "-p", str(d), "-c", str(d / "nginx.conf"), "-e", str(d / "error.log")],
                                     self.http_port, grpc_port=self.grpc_port, ready_path=None, capture=True,
                                     ready_timeout=30, stop_timeout=10)

    @property
    def http_url(self) -> str:
        return f"http://{HOST}:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"{HOST}:{self.grpc_port}"

    def log(self) -> list[tuple[list[str], list[str], str]]:
        """The access log so far: per request, the replicas tried, their statuses, the answer's status."""
        out = []
        for line in self.log_path.read_text().splitlines() if self.log_path.exists() else []:
            addrs, statuses, status = line.split("|")
            out.append(([a.strip() for a in addrs.split(",")], [x.strip() for x in statuses.split(",")], status))
        return out

    def retried(self) -> int:
        """Requests nginx sent on to another replica after the first one failed."""
        return sum(len(addrs) > 1 for addrs, _, _ in self.log())

    def __enter__(self) -> "Balancer":
        self.process.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.process.__exit__(*exc)
        self._dir.cleanup()


@contextlib.contextmanager
def cluster(scenes: Path, replicas: int = 3, *, poll_s: float = 0.0, grace_s: float = 10.0,
            memory_cap_bytes: int | None = 4 * 2**30) -> Iterator[tuple[list["ServerProcess"], Balancer]]:
    """``replicas`` `nerfgrad serve` processes of ``scenes`` (one torch thread each, no
    busy-polling: they share the machine's cores with each other and their clients; scenes polled
    every ``poll_s`` s, 0: never), and a :class:`Balancer` in front of them."""
    with contextlib.ExitStack() as stack:
        procs = [serve_process(scenes, ["--threads", "1", "--spin-us", "0", "--scenes-poll-s", str(poll_s),
                                        "--shutdown-grace-s", str(grace_s)],
                               capture=True, memory_cap_bytes=memory_cap_bytes) for _ in range(replicas)]
        for p in procs:
            stack.enter_context(p)
        yield procs, stack.enter_context(Balancer(procs))


#: The weights' key of the head's last bias: the occupancy logit's offset.
_LOGIT_BIAS = "head.l_add.4.bias"


def scene_variant(scenes_dir: Path, name: str, out_dir: Path, logit_shift: float = 1.0) -> Path:
    """Write scene ``name`` of ``scenes_dir`` into ``out_dir`` (scene.json as it is, the weights
    with ``logit_shift`` added to the occupancy logit's offset): another version of the same
    scene, whose occupancy is higher and distances shorter everywhere (``logit_shift`` > 0), as a
    retrained scene would differ. The files are written beside and renamed into place, as a
    scenes volume should be updated. Returns the scene's directory."""
    from safetensors.torch import load_file, save_file  # only here: the launcher itself needs neither

    check_scene_name(name)
    src, dst = Path(scenes_dir) / name, Path(out_dir) / name
    tensors = load_file(str(src / WEIGHTS))
    tensors[_LOGIT_BIAS] = tensors[_LOGIT_BIAS] + logit_shift
    dst.mkdir(parents=True, exist_ok=True)
    for f, write in ((SCENE_JSON, lambda p: p.write_bytes((src / SCENE_JSON).read_bytes())),
                     (WEIGHTS, lambda p: save_file(tensors, str(p)))):
        tmp = dst / f".{f}.tmp"
        write(tmp)
        os.replace(tmp, dst / f)
    return dst


class ServerStartError(RuntimeError):
    """The server process exited, or was not ready in time; the message carries its output when captured."""


def http_ready(port: int, path: str = "/readyz", timeout: float = 2.0) -> bool:
    """Whether GET ``path`` on 127.0.0.1:``port`` answers 200 now (False when nothing listens)."""
    conn = http.client.HTTPConnection(HOST, port, timeout=timeout)
    try:
        conn.request("GET", path)
        return conn.getresponse().status == 200
    except (OSError, http.client.HTTPException):
        return False
    finally:
        conn.close()


def tcp_ready(port: int, timeout: float = 0.5) -> bool:
    """Whether 127.0.0.1:``port`` accepts a TCP connection now."""
    try:
        socket.create_connection((HOST, port), timeout=timeout).close()
        return True
    except OSError:
        return False


#: Sets its own address-space cap (argv[1], bytes), then execs the rest of argv: what a capped
#: ServerProcess runs. Why not a preexec_fn: that runs Python in a forked copy of this process,
#: whose at-fork handlers (grpc's, when another thread is inside grpc) can abort the child before it
#: ever execs (CI saw "Epoll1Poller ... epoll_wait error: Bad file descriptor", exit -6). Without a
#: preexec_fn, subprocess starts the child without running any Python in a fork.
_CAPPED = ("import os, resource, sys; n = int(sys.argv[1]); resource.setrlimit(resource.RLIMIT_AS, (n, n)); "
           "os.execvp(sys.argv[2], sys.argv[2:])")


class ServerProcess:
    """``cmd`` in a subprocess, serving HTTP on ``port`` (and gRPC on ``grpc_port``, when given),
    from ``with`` until the context ends (SIGTERM, graceful; killed after ``stop_timeout`` s).
    ``with`` is :meth:`start` then :meth:`wait_ready`, which several servers can also call apart
    (start them all, then wait for each), so that their start-ups overlap.

    Ready when GET ``ready_path`` answers 200, or, with ``ready_path=None``, when ``port`` accepts
    a TCP connection (a server with no HTTP). ``capture=True`` keeps the process's stdout and
    stderr in a temporary file (never a pipe, which a chatty server could fill and block on) for
    :meth:`output`; otherwise they go to this process's. ``env`` is added to this environment.
    ``memory_cap_bytes`` caps the process's address space (RLIMIT_AS, set by a small Python that
    then becomes ``cmd``: :data:`_CAPPED`), so that a request that would exhaust memory fails in the
    server, not the machine.
    """

    def __init__(self, cmd: Sequence[str], port: int, *, grpc_port: int | None = None,
                 env: dict[str, str] | None = None, cwd: Path | None = None, capture: bool = False,
                 ready_path: str | None = "/readyz", ready_timeout: float = 180.0, stop_timeout: float = 60.0,
                 memory_cap_bytes: int | None = None) -> None:
        self.cmd, self.port, self.grpc_port = list(cmd), port, grpc_port
        self.memory_cap_bytes = memory_cap_bytes
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.cwd, self.ready_path = cwd, ready_path
        self.ready_timeout, self.stop_timeout = ready_timeout, stop_timeout
        self._log = tempfile.TemporaryFile(mode="w+b") if capture else None

    @property
    def http_url(self) -> str:
        return f"http://{HOST}:{self.port}"

    @property
    def grpc_target(self) -> str:
        if self.grpc_port is None:
            raise AttributeError("this server has no gRPC port")
        return f"{HOST}:{self.grpc_port}"

    def output(self) -> str:
        """What the process has written to stdout and stderr so far ('' unless ``capture``)."""
        if self._log is None:
            return ""
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    def _ready(self) -> bool:
        return tcp_ready(self.port) if self.ready_path is None else http_ready(self.port, self.ready_path)

    def start(self) -> "ServerProcess":
        """Start the process and return at once (not ready yet): :meth:`wait_ready` next. Apart
        from ``with`` (which does both) so that several servers can start at once."""
        cap = self.memory_cap_bytes
        argv = self.cmd if cap is None else [sys.executable, "-c", _CAPPED, str(cap), *self.cmd]
        self.proc = subprocess.Popen(argv, env=self.env, cwd=self.cwd, stdout=self._log,
                                     stderr=None if self._log is None else subprocess.STDOUT)
        self._deadline = time.monotonic() + self.ready_timeout
        return self

    def wait_ready(self) -> "ServerProcess":
        """Wait until the started process is ready (at most ``ready_timeout`` s after :meth:`start`);
        ServerStartError if it exits first or is not ready in time (then it is stopped)."""
        what = " ".join(self.cmd[:4])
        while not self._ready():
            if self.proc.poll() is not None:
                raise ServerStartError(f"{what} exited with {self.proc.returncode}\n{self.output()}")
            if time.monotonic() > self._deadline:
                self.stop()
                raise ServerStartError(f"{what} not ready in {self.ready_timeout:g} s\n{self.output()}")
            time.sleep(0.1)
        return self

    def __enter__(self) -> "ServerProcess":
        return self.start().wait_ready()

    def stop(self, sig: int = signal.SIGTERM) -> int:
        """Send ``sig`` and wait for the exit (kill after ``stop_timeout`` s); the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=self.stop_timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def __exit__(self, *exc: Any) -> None:
        self.stop()
        if self._log is not None:
            self._log.close()


def serve_process(scenes: Path | None, args: Sequence[str] = (), *, log_level: str | None = "warning",
                  env: dict[str, str] | None = None, capture: bool = False,
                  memory_cap_bytes: int | None = None) -> ServerProcess:
    """`python -m nerfgrad serve` on 127.0.0.1 (whatever NERFGRAD_HOST says) and two free ports
    (REST ``port``, gRPC ``grpc_port``), with ``args`` after them; ``scenes=None`` passes no
    --scenes (the server reads NERFGRAD_SCENES or its default), ``log_level=None`` no --log-level
    (the server's default, info); ``memory_cap_bytes`` as :class:`ServerProcess`."""
    http_port, grpc_port = free_port(), free_port()
    cmd = [sys.executable, "-m", "nerfgrad", "serve", "--host", HOST, "--http-port", str(http_port),
           "--grpc-port", str(grpc_port)]
    cmd += [] if scenes is None else ["--scenes", str(scenes)]
    cmd += [] if log_level is None else ["--log-level", log_level]
    return ServerProcess([*cmd, *args], http_port, grpc_port=grpc_port, env=env, capture=capture,
                         memory_cap_bytes=memory_cap_bytes)
