"""The C++ client (clients/cpp) against the Python client: one Plan stream, and a unary floor.

    .venv/bin/python -m bench.cpp_client                          # --steps 2000 --calls 2000 --reps 2
    .venv/bin/python -m bench.cpp_client --json reports/bench/cpp_client.json

Two figures, each from both clients in one run on one machine:

- **Plan stream**: one `nerfgrad serve` (started through the CLI on free loopback ports, the
  shipped scenes), one Plan stream on Lego driven in lock step (send the state, wait for its
  answer, send the next; the point robot's start state every tick), ``--steps`` timed ticks after
  50 untimed ones: steps/s and p50/p99 per tick, from the C++ client's PlanStream and from the
  Python client's (``GrpcClient.open_plan_stream``). The reps alternate C++ and Python, so both
  see the same load.
- **Unary floor**: a zero-work Geometry server that answers every Gradient call with the same
  pre-encoded one-point GradientResponse (no protobuf decode, no engine), on bench.echo's
  ``aio-serve`` floor's server model, event loop and options (:data:`bench.echo.BY_NAME`), so the
  figure is the client's and the transport's alone: p50/p99 of single-point Gradient calls from
  the C++ client and from the Python client.

The C++ timing loops are clients/cpp/bench/client_bench.cpp, built here with CMake into
clients/cpp/build/bench (needs cmake and Debian's gRPC C++ dev packages). Times are wall clock,
in ms in the summaries (bench.harness's percentiles).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Iterator

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CPP = ROOT / "clients" / "cpp"
BUILD = CPP / "build" / "bench"
HOST = "127.0.0.1"
SCENE = "lego"
START, GOAL = (1.4, 0.0, 0.6), (-1.4, 0.0, 0.6)  # the point robot's (units)
GRADIENT = "/nerfgrad.v1.Geometry/Gradient"


# --- the zero-work server --------------------------------------------------------------------

def _zero_work_answer() -> bytes:
    """A one-point GradientResponse (distance 1, gradient 0, scene_version "zero-work"), encoded by
    hand: protobuf's wire format for three length-delimited fields, no generated code needed."""
    def field(number: int, data: bytes) -> bytes:
        return bytes([(number << 3) | 2, len(data)]) + data

    return (field(1, np.float32([1.0]).astype("<f4").tobytes()) + field(2, np.zeros(3, "<f4").tobytes())
            + field(3, b"zero-work"))


async def _serve_zero_work(address: str) -> None:
    import grpc
    from grpc import aio

    from bench.echo import BY_NAME

    floor = BY_NAME["aio-serve"]
    answer = _zero_work_answer()

    async def gradient(request: bytes, context: object) -> bytes:
        return answer

    service, method = GRADIENT.strip("/").split("/")
    server = aio.server(options=list(floor.server_options))
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
        service, {method: grpc.unary_unary_rpc_method_handler(gradient)}),))
    server.add_insecure_port(address)
    await server.start()
    await server.wait_for_termination()


def serve_zero_work(address: str) -> None:
    """Serve the zero-work Gradient on ``address`` until stopped, on aio-serve's event loop."""
    from bench.echo import BY_NAME

    loop = None
    if BY_NAME["aio-serve"].loop == "serve":
        with contextlib.suppress(ImportError):
            from bench.echo import loop_factory  # nerfgrad serve's loop (uvloop), as bench.echo's floors use
            loop = loop_factory()
    with asyncio.Runner(loop_factory=loop) as runner:
        runner.run(_serve_zero_work(address))


# --- processes ---------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited {proc.returncode}")
        with contextlib.suppress(OSError), socket.create_connection((HOST, port), timeout=1):
            return
        time.sleep(0.1)
    raise RuntimeError(f"nothing listens on {HOST}:{port} after {timeout} s")


@contextlib.contextmanager
def _process(cmd: list[str], ready: "callable") -> Iterator[subprocess.Popen]:
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        ready(proc)
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextlib.contextmanager
def nerfgrad_serve() -> Iterator[str]:
    """`nerfgrad serve` on the shipped scenes, free loopback ports: its gRPC address once ready."""
    http, grpc_port = _free_port(), _free_port()
    exe = Path(sys.executable).with_name("nerfgrad")
    cmd = [str(exe) if exe.exists() else "nerfgrad", "serve", "--scenes", str(ROOT / "scenes"), "--host", HOST,
           "--http-port", str(http), "--grpc-port", str(grpc_port), "--scenes-poll-s", "0"]

    def ready(proc: subprocess.Popen) -> None:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"nerfgrad serve exited {proc.returncode}")
            with contextlib.suppress(OSError), urllib.request.urlopen(f"http://{HOST}:{http}/readyz", timeout=2):
                return
            time.sleep(0.25)
        raise RuntimeError("nerfgrad serve not ready within 180 s")

    with _process(cmd, ready):
        yield f"{HOST}:{grpc_port}"


@contextlib.contextmanager
def zero_work_server() -> Iterator[str]:
    port = _free_port()
    with _process([sys.executable, "-m", "bench.cpp_client", "zero-work", f"{HOST}:{port}"],
                  lambda p: _wait_port(port, p, 60)):
        yield f"{HOST}:{port}"


# --- the two clients -----------------------------------------------------------------------------

def build() -> Path:
    """The C++ timing loops, built (Release) into BUILD: the binary's path."""
    if shutil.which("cmake") is None:
        raise SystemExit("cmake not found: the C++ client needs cmake and Debian's libgrpc++-dev, "
                         "protobuf-compiler-grpc and libprotobuf-dev")
    subprocess.run(["cmake", "-S", str(CPP), "-B", str(BUILD), "-DCMAKE_BUILD_TYPE=Release",
                    "-DNERFGRAD_CLIENT_BUILD_TESTS=OFF", "-DNERFGRAD_CLIENT_BUILD_EXAMPLES=OFF",
                    "-DNERFGRAD_CLIENT_BUILD_BENCH=ON"], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(BUILD), "-j2", "--target", "nerfgrad_client_bench"], check=True,
                   capture_output=True)
    return BUILD / "nerfgrad_client_bench"


def cpp_times(binary: Path, mode: str, target: str, scene: str, n: int) -> np.ndarray:
    out = subprocess.run([str(binary), mode, target, scene, str(n)], check=True, capture_output=True, text=True,
                         timeout=600).stdout
    return np.array([float(x) for x in out.split()])


def python_times(mode: str, target: str, scene: str, n: int) -> np.ndarray:
    from nerfgrad_client import GrpcClient

    t = np.empty(n)
    with GrpcClient(target) as c:
        if mode == "plan":
            x, v = np.array(START), np.zeros(3)
            with c.open_plan_stream(scene, GOAL) as s:
                for _ in range(50):
                    s.step(x, v)
                for i in range(n):
                    t0 = time.perf_counter()
                    s.step(x, v)
                    t[i] = time.perf_counter() - t0
        else:
            p = np.array([[0.1, -0.2, 0.3]], dtype=np.float32)
            for _ in range(50):
                c.gradient(scene, p)
            for i in range(n):
                t0 = time.perf_counter()
                c.gradient(scene, p)
                t[i] = time.perf_counter() - t0
    return t


def summary(times: list[np.ndarray]) -> dict[str, float]:
    from bench.harness import percentiles_ms

    a = np.concatenate(times)
    return {**percentiles_ms(a), "n": int(a.size), "steps_per_s": float(a.size / a.sum())}


def run(steps: int, calls: int, reps: int) -> dict:
    binary = build()
    plan: dict[str, list[np.ndarray]] = {"cpp": [], "python": []}
    unary: dict[str, list[np.ndarray]] = {"cpp": [], "python": []}
    with nerfgrad_serve() as target:
        for _ in range(reps):  # alternating, so both clients see the same load
            plan["cpp"].append(cpp_times(binary, "plan", target, SCENE, steps))
            plan["python"].append(python_times("plan", target, SCENE, steps))
    with zero_work_server() as target:
        for _ in range(reps):
            unary["cpp"].append(cpp_times(binary, "gradient", target, "zero-work", calls))
            unary["python"].append(python_times("gradient", target, "zero-work", calls))
    return {"plan_stream": {k: summary(v) for k, v in plan.items()},
            "unary_gradient_zero_work": {k: summary(v) for k, v in unary.items()},
            "settings": {"steps": steps, "calls": calls, "reps": reps, "scene": SCENE, "start": START, "goal": GOAL}}


def report(r: dict) -> str:
    p, u = r["plan_stream"], r["unary_gradient_zero_work"]
    lines = [f"One Plan stream on {SCENE} (nerfgrad serve, lock step, {r['settings']['steps']} ticks x "
             f"{r['settings']['reps']} reps):",
             f"{'client':>8} {'steps/s':>9} {'p50 ms':>8} {'p99 ms':>8}"]
    lines += [f"{k:>8} {v['steps_per_s']:9.0f} {v['p50_ms']:8.3f} {v['p99_ms']:8.3f}" for k, v in p.items()]
    lines += [f"Unary single-point Gradient on a zero-work server (bench.echo's aio-serve model), "
              f"{r['settings']['calls']} calls x {r['settings']['reps']} reps:",
              f"{'client':>8} {'p50 ms':>8} {'p99 ms':>8}"]
    lines += [f"{k:>8} {v['p50_ms']:8.3f} {v['p99_ms']:8.3f}" for k, v in u.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["zero-work"]:
        serve_zero_work(argv[1])
        return 0
    from bench.harness import add_json_option, write_json

    ap = argparse.ArgumentParser(prog="python -m bench.cpp_client", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="timed Plan ticks per rep and client")
    ap.add_argument("--calls", type=int, default=2000, help="timed unary Gradient calls per rep and client")
    ap.add_argument("--reps", type=int, default=2, help="reps, alternating the clients")
    add_json_option(ap)
    a = ap.parse_args(argv)
    r = run(a.steps, a.calls, a.reps)
    print(report(r))
    if a.json:
        write_json(a.json, r, "bench.cpp_client", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
