"""REST benchmark, in one run: single-point gradient requests/s and p50/p99 latency at 1 and 32
concurrent clients with dynamic batching on and off (the ratio), and JSON against raw float32
bodies for one 50,000-point gradient request; at 1 client also the paper's distance
(``method=logit``: one forward and one backward pass, where the Lego scene's default bisection
runs the head 16 more times) and the default with the loop's spinning off (``--spin-us 0``, see
nerfgrad.serving.batching.Spinner: the ratio is what spinning buys one caller); one client at
``--paced-hz`` (100: a planner's control loop) with the default spin window and one of twice the
period; and the latency floor:
the same load against a zero-work ASGI app under uvicorn and a zero-work FastAPI route that
parses nerfgrad's request model, each in its own process. What the floor costs no service can save.

    .venv/bin/python -m bench.rest                  # scenes/lego if it has a scene.json, else --demo
    .venv/bin/python -m bench.rest --demo           # the synthetic demo scene, built in seconds
    .venv/bin/python -m bench.rest --seconds 5 --json reports/bench/rest.json
    .venv/bin/python -m bench.rest --ab-a='--spin-us 0' --ab-b='' --seconds 2   # A/B, alternating windows

Each configuration runs the real server (`python -m nerfgrad serve`, a subprocess on free ports:
tools.testing.serve_process, the tests' launcher) and drives it from this process over
keep-alive HTTP/1.1 connections with bench.http1's minimal asyncio client (pre-encoded requests,
no HTTP library), so that the client costs the server's 2 cores as
little as possible. Batching off is `--no-batching`: one request per engine call, through the
same queue and worker thread. Targets (issue 2): single-point p50 < 2 ms; at 32 clients batching
on >= 3x the requests/s of batching off. Not run in CI; say which machine and what else ran.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import platform
import sys
from pathlib import Path

import numpy as np

from bench import http1
from bench.harness import (
    ROOT,
    add_json_option,
    add_scene_options,
    atime_calls,
    bench_scene,
    paced,
    paper_shape,
    time_calls,
    write_json,
)
from tools.testing import ServerProcess, free_port, serve_process


async def _paced(port: int, req: bytes, hz: float, seconds: float) -> dict:
    """One client sending ``req`` at ``hz`` on one keep-alive connection (harness.paced)."""
    conn = await http1.connect(port)
    try:
        return await paced(lambda: http1.roundtrip(conn, req), hz, seconds)
    finally:
        conn[1].close()


async def _big(port: int, reqs: dict[str, bytes], reps: int) -> dict:
    """Each request ``reps`` times after one untimed: the best time, and the bytes each way."""
    out = {}
    conn = await http1.connect(port)
    try:
        for name, req in reqs.items():
            size = [0]

            def check(r: tuple[int, dict, bytes]) -> None:
                assert r[0] == 200, r[2][:300]
                size[0] = len(r[2])
            ts = await atime_calls(lambda: http1.roundtrip(conn, req), reps, warmup=1, check=check)
            # the best of the repetitions: the engine's share is the same for both encodings, and
            # other jobs on a shared machine only ever add time
            out[name] = {"ms": 1e3 * float(np.min(ts)), "request_bytes": len(req), "response_bytes": size[0]}
    finally:
        conn[1].close()
    return out


#: The answer the floor servers return: a one-point gradient response of the usual size.
FLOOR_BODY = b'{"distance":[0.12345679],"gradient":[[0.12345679,-0.9876543,0.01234568]]}'


def floor_app(kind: str):
    """A zero-work HTTP server for the latency floor: ``asgi`` answers every request with
    FLOOR_BODY from a bare ASGI callable; ``fastapi`` routes POST /scenes/{scene}/gradient in
    FastAPI and parses the body with nerfgrad's own GradientRequest model, then answers the same."""
    if kind == "asgi":
        async def app(scope, receive, send):
            if scope["type"] != "http":
                return
            more = True
            while more:
                more = (await receive()).get("more_body", False)
            await send({"type": "http.response.start", "status": 200,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(FLOOR_BODY)).encode())]})
            await send({"type": "http.response.body", "body": FLOOR_BODY})
        return app
    from fastapi import FastAPI, Request
    from starlette.responses import Response

    from nerfgrad.api.schemas import GradientRequest

    api = FastAPI()

    async def gradient(scene: str, request: Request) -> Response:
        GradientRequest.model_validate_json(await request.body())
        return Response(FLOOR_BODY, media_type="application/json")

    # the annotations as objects: under `from __future__ import annotations` they are strings that
    # FastAPI resolves in this module's globals, where these local imports are not, and it would
    # then read `request` as a required query parameter and answer every call 422
    gradient.__annotations__ = {"scene": str, "request": Request, "return": Response}
    api.post("/scenes/{scene}/gradient")(gradient)

    @api.get("/readyz")
    async def readyz() -> dict:
        return {"status": "ready"}
    return api


def floor_server(kind: str) -> ServerProcess:
    """uvicorn serving :func:`floor_app` in a subprocess (this module's hidden --floor-server),
    started and stopped as `nerfgrad serve` is; both floor apps answer the GET /readyz probe."""
    port = free_port()
    return ServerProcess([sys.executable, "-m", "bench.rest", "--floor-server", kind, str(port)], port, cwd=ROOT)


def _gc_metrics(port: int) -> dict[str, float]:
    """The server's nerfgrad_gc_pause_seconds totals (count, seconds), all generations."""
    _, _, body = asyncio.run(http1.once(port, http1.request("GET", "/metrics")))
    out = {"count": 0.0, "sum": 0.0, "over_10ms": 0.0}
    for line in body.decode().splitlines():
        if line.startswith("nerfgrad_gc_pause_seconds_count"):
            out["count"] += float(line.split()[-1])
        elif line.startswith("nerfgrad_gc_pause_seconds_sum"):
            out["sum"] += float(line.split()[-1])
        elif line.startswith("nerfgrad_gc_pause_seconds_bucket") and 'le="0.01"' in line:
            out["over_10ms"] -= float(line.split()[-1])
    out["over_10ms"] += out["count"]
    return out


def _gc_pauses(scenes: Path) -> dict[str, float]:
    """A full garbage collection of a server-like heap (the service with its scenes started, the
    REST app and the gRPC servicer built, in this process), timed before and after
    nerfgrad.server.freeze_heap, which the server calls once it has started."""
    import gc

    from nerfgrad.api.grpc import side_server
    from nerfgrad.api.rest import create_app
    from nerfgrad.serving.dataplane import GeometryService
    from nerfgrad.server import ServeConfig, freeze_heap

    async def build() -> GeometryService:
        service = GeometryService.from_dir(scenes)
        await service.start()
        create_app(service, own_lifecycle=False)
        side_server(service, ServeConfig(scenes_dir=scenes))
        return service

    service = asyncio.run(build())

    def full() -> float:
        return 1e3 * float(time_calls(gc.collect, min_calls=3, warmup=0).min())

    before = full()
    frozen = freeze_heap()
    after = full()
    gc.unfreeze()
    del service
    return {"objects": len(gc.get_objects()), "frozen": frozen, "full_ms": before, "full_ms_frozen": after}


def _ab(scenes: Path, req: bytes, a: argparse.Namespace) -> int:
    """--ab: both servers up at once, measured in turns, so slow drift of the machine hits both."""
    given = [a.ab_a or "", a.ab_b or ""]
    flags = [f.split() for f in given]
    p50: list[list[float]] = [[], []]
    with contextlib.ExitStack() as stack:
        servers = [stack.enter_context(serve_process(scenes, ["--threads", str(a.threads), *f])) for f in flags]
        for _ in range(a.rounds):
            for i, srv in enumerate(servers):
                p50[i].append(asyncio.run(http1.load(srv.port, req, 1, a.seconds))["p50_ms"])
    for f, v in zip(given, p50):
        print(f"{f or '(defaults)'!r:40} p50 per round {' '.join(f'{x:.2f}' for x in v)} ms; median {np.median(v):.2f}")
    wins = sum(b < x for x, b in zip(*p50))
    print(f"B / A median p50: {np.median(p50[1]) / np.median(p50[0]):.3f}; B faster in {wins} of {a.rounds} rounds")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_options(ap)
    ap.add_argument("--seconds", type=float, default=3.0, help="per load configuration")
    ap.add_argument("--big", type=int, default=50_000, help="points in the JSON-vs-binary request")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="server torch threads")
    ap.add_argument("--paced-hz", type=float, default=100.0, help="the control-loop client's rate")
    ap.add_argument("--ab-a", default=None, metavar="FLAGS",
                    help="with --ab-b, instead of the full run: two servers at once with these `nerfgrad serve` "
                         "flags (write --ab-a='--spin-us 0'; '' for the defaults), one client's single-point p50 in "
                         "alternating windows of --seconds, --rounds times: an A/B the machine's drift cancels from")
    ap.add_argument("--ab-b", default=None, metavar="FLAGS")
    ap.add_argument("--rounds", type=int, default=8, help="rounds of the A/B")
    ap.add_argument("--server-args", default="", help="more `nerfgrad serve` flags for the batching-on server, "
                                                      "e.g. '--max-wait-us 0'")
    add_json_option(ap)
    ap.add_argument("--floor-server", nargs=2, metavar=("KIND", "PORT"), default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.floor_server:
        import uvicorn

        uvicorn.run(floor_app(a.floor_server[0]), host="127.0.0.1", port=int(a.floor_server[1]), log_level="warning",
                    access_log=False)
        return 0
    with bench_scene(a.scenes, a.scene, a.demo, **paper_shape()) as (scenes, name):
        return _run(a, scenes, name, argv)


def _run(a: argparse.Namespace, scenes: Path, name: str, argv: list[str] | None) -> int:
    one = json.dumps({"points": [[0.1, 0.2, 0.3]]}).encode()
    single = http1.request("POST", f"/scenes/{name}/gradient", one, {"Content-Type": "application/json"})
    one_logit = json.dumps({"points": [[0.1, 0.2, 0.3]], "method": "logit"}).encode()
    single_logit = http1.request("POST", f"/scenes/{name}/gradient", one_logit, {"Content-Type": "application/json"})
    x = np.random.default_rng(0).uniform(-1, 1, size=(a.big, 3)).astype(np.float32)
    big = {"json": http1.request("POST", f"/scenes/{name}/gradient", json.dumps({"points": x.tolist()}).encode(),
                                 {"Content-Type": "application/json"}),
           "binary": http1.request("POST", f"/scenes/{name}/gradient", x.astype("<f4").tobytes(),
                                   {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream",
                                    "X-Shape": f"{a.big},3"})}
    if a.ab_a is not None or a.ab_b is not None:
        return _ab(scenes, single, a)
    results: dict = {"load": {}, "big": {}}
    for mode, extra in (("on", a.server_args.split()), ("off", ["--no-batching"])):
        with serve_process(scenes, ["--threads", str(a.threads), *extra]) as srv:
            for clients in (1, 32):
                gc0 = _gc_metrics(srv.port)
                r = asyncio.run(http1.load(srv.port, single, clients, a.seconds))
                if mode == "on" and clients == 1:  # the pauses one caller of one-point requests meets
                    gc1 = _gc_metrics(srv.port)
                    results["gc_in_server"] = {k: gc1[k] - gc0[k] for k in gc1} | {"seconds": 1.0 + a.seconds}
                results["load"][f"{mode}/{clients}"] = r
                print(f"batching {mode:3} clients {clients:2}: {r['rps']:8.1f} req/s  p50 {r['p50_ms']:.2f} ms  "
                      f"p99 {r['p99_ms']:.2f} ms  ({r['requests']} requests, {r['errors']} errors)", flush=True)
            if mode == "on":
                r = asyncio.run(http1.load(srv.port, single_logit, 1, a.seconds))
                results["load"]["on/1/logit"] = r
                print(f"batching on  clients  1, method=logit: {r['rps']:8.1f} req/s  p50 {r['p50_ms']:.2f} ms  "
                      f"p99 {r['p99_ms']:.2f} ms", flush=True)
                results["big"] = asyncio.run(_big(srv.port, big, a.reps))
    with serve_process(scenes, ["--threads", str(a.threads), *a.server_args.split(), "--spin-us", "0"]) as srv:
        r = asyncio.run(http1.load(srv.port, single, 1, a.seconds))
        results["load"]["on/1/no-spin"] = r
        print(f"batching on  clients  1, --spin-us 0:   {r['rps']:8.1f} req/s  p50 {r['p50_ms']:.2f} ms  "
              f"p99 {r['p99_ms']:.2f} ms", flush=True)
    # a planner's control loop: one client at --paced-hz, with the default spin window (shorter than
    # the period: the loop sleeps between ticks) and with a window longer than the period
    results["paced"] = {}
    for spin in (None, str(int(2e6 / a.paced_hz))):
        extra = [] if spin is None else ["--spin-us", spin]
        with serve_process(scenes, ["--threads", str(a.threads), *a.server_args.split(), *extra]) as srv:
            r = asyncio.run(_paced(srv.port, single, a.paced_hz, a.seconds))
            results["paced"]["default" if spin is None else f"spin-us {spin}"] = r
            print(f"paced {a.paced_hz:.0f} Hz, {'default spin' if spin is None else '--spin-us ' + spin}: "
                  f"p50 {r['p50_ms']:.2f} ms  p99 {r['p99_ms']:.2f} ms  ({r['requests']} requests)", flush=True)
    results["floor"] = {}
    for kind in ("asgi", "fastapi"):
        with floor_server(kind) as srv:
            r = asyncio.run(http1.load(srv.port, single, 1, a.seconds))
            results["floor"][kind] = r
            print(f"floor {kind:7} clients  1: {r['rps']:8.1f} req/s  p50 {r['p50_ms']:.2f} ms  "
                  f"p99 {r['p99_ms']:.2f} ms", flush=True)
    # the same 50k-point gradient in this process, engine alone: what the transport adds is the rest
    import torch

    from nerfgrad.engine import Engine
    from nerfgrad.scene import load_scene

    torch.set_num_threads(a.threads)
    engine = Engine(load_scene(scenes, name))
    t_engine = time_calls(lambda: engine.gradient(x), min_calls=a.reps)
    results["big"]["engine_alone"] = {"ms": 1e3 * float(t_engine.min()), "request_bytes": 0, "response_bytes": 0}
    results["gc"] = _gc_pauses(scenes)
    load, bg = results["load"], results["big"]
    env = f"{platform.machine()}, server torch threads {a.threads}, scene '{name}'"
    print(f"\n{env}\n")
    print("| clients | batching on req/s | p50 ms | p99 ms | batching off req/s | p50 ms | p99 ms | on/off |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for c in (1, 32):
        on, off = load[f"on/{c}"], load[f"off/{c}"]
        print(f"| {c} | {on['rps']:.0f} | {on['p50_ms']:.2f} | {on['p99_ms']:.2f} | {off['rps']:.0f} | "
              f"{off['p50_ms']:.2f} | {off['p99_ms']:.2f} | {on['rps'] / off['rps']:.2f}x |")
    fl = results["floor"]
    print(f"\nOne client, one point, p50 / p99 ms: zero-work ASGI app under uvicorn "
          f"{fl['asgi']['p50_ms']:.2f} / {fl['asgi']['p99_ms']:.2f}; zero-work FastAPI route (nerfgrad's request "
          f"model) {fl['fastapi']['p50_ms']:.2f} / {fl['fastapi']['p99_ms']:.2f}; nerfgrad, method=logit "
          f"{load['on/1/logit']['p50_ms']:.2f} / {load['on/1/logit']['p99_ms']:.2f}; nerfgrad, the scene's default "
          f"method {load['on/1']['p50_ms']:.2f} / {load['on/1']['p99_ms']:.2f}; the same with spinning off "
          f"(--spin-us 0) {load['on/1/no-spin']['p50_ms']:.2f} / {load['on/1/no-spin']['p99_ms']:.2f} "
          f"(p50 {load['on/1/no-spin']['p50_ms'] / load['on/1']['p50_ms']:.2f}x)")
    print(f"\n| {a.big:,}-point gradient | request bytes | response bytes | ms (best of {a.reps}) |")
    print("|---|---:|---:|---:|")
    for k, v in bg.items():
        print(f"| {k} | {v['request_bytes']:,} | {v['response_bytes']:,} | {v['ms']:.1f} |")
    e = bg["engine_alone"]["ms"]
    over_j, over_b = bg['json']['ms'] - e, bg['binary']['ms'] - e
    # the engine alone runs in this process, the requests in the server: when binary's overhead
    # comes out below zero, it is smaller than their run-to-run difference, not negative
    ratio = f"{over_j / over_b:.0f}x less" if over_b > 0 else "within the run-to-run noise of the engine time"
    print(f"\nbinary is {bg['json']['ms'] / bg['binary']['ms']:.1f}x faster than JSON end to end; beyond the engine's "
          f"{e:.0f} ms, JSON adds {over_j:.0f} ms and binary {over_b:.0f} ms ({ratio})")
    pd, pl = results["paced"]["default"], [v for k, v in results["paced"].items() if k != "default"][0]
    print(f"\nOne client at {a.paced_hz:.0f} Hz (a control loop), p50 / p99 ms: the default spin window "
          f"{pd['p50_ms']:.2f} / {pd['p99_ms']:.2f}; --spin-us {int(2e6 / a.paced_hz)} (twice the period) "
          f"{pl['p50_ms']:.2f} / {pl['p99_ms']:.2f}")
    g, gs = results["gc"], results["gc_in_server"]
    print(f"\nGarbage collection: a full collection of a server-like heap ({g['objects']:,} objects) takes "
          f"{g['full_ms']:.1f} ms, {1e3 * g['full_ms_frozen']:.1f} us once start-up's {g['frozen']:,} objects are frozen "
          f"(nerfgrad.server.freeze_heap, which the server runs); in the {gs['seconds']:.0f} s of one client's "
          f"one-point requests (warm-up included) the server paused {gs['count']:.0f} times for "
          f"{1e3 * gs['sum']:.1f} ms in all, "
          f"{gs['over_10ms']:.0f} pauses over 10 ms (nerfgrad_gc_pause_seconds)")
    if a.json:
        write_json(a.json, {"environment": env, **results}, "bench.rest", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
