"""gRPC benchmark: unary gradient latency, and Plan-stream step round trips for 1 and 64 streams,
with dynamic batching on against off, in one run.

    .venv/bin/python -m bench.grpc_api                        # scenes/lego if it has a scene.json, else --demo
    .venv/bin/python -m bench.grpc_api --demo                 # a synthetic scene built in seconds
    .venv/bin/python -m bench.grpc_api --scenes DIR --scene NAME --steps 2000 --json reports/bench/grpc.json

Each configuration runs the real server (`nerfgrad serve`, REST and gRPC in one process) in its
own subprocess (tools.testing.serve_process), one at a time, and drives it from this process
with the asyncio client (nerfgrad_client.AsyncGrpcClient): what a planner would see, client
overhead included.

- unary: sequential single-point Gradient calls -> p50/p99 round trip.
- stream x1: one Plan stream in lock step (send a state, wait for its acceleration, integrate,
  send the next) -> step round trip p50/p99 and steps/s.
- stream x64: 64 such streams at once -> per-step round trip p50/p99 and total steps/s.
Batching off is `--no-batching` (one request per engine call, same queue and worker thread).
Targets (issue 6): one stream >= 1,000 steps/s with p99 < 2 ms; 64 streams >= 4x the
throughput without batching.

- transport floor: the same lock-step loop on a zero-work grpc.aio echo stream (raw 64-byte
  messages, no protobuf, no engine; server in its own process; bench.echo's ``aio``): the most
  any grpc.aio Plan stream could reach on this machine, to read the single-stream figures
  against (bench.grpc_transport compares it with other server models and options). Not run in
  CI. Timings depend on the machine: say which, and what else ran on it.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from bench.echo import transport_floor
from bench.harness import (
    add_json_option,
    add_scene_options,
    atime_calls,
    bench_scene,
    command,
    percentiles_ms,
    write_json,
)
from tools.testing import serve_process
from nerfgrad_client import AsyncGrpcClient


def _pct(ts: list[float] | np.ndarray) -> dict[str, float]:
    return {**percentiles_ms(ts), "n": len(ts)}


async def unary(client: AsyncGrpcClient, scene: str, n: int, bar: tqdm) -> dict[str, float]:
    x = np.array([[0.3, -0.2, 0.5]])
    return _pct(await atime_calls(lambda: client.gradient(scene, x), n, warmup=20, each=bar.update))


async def _robot(client: AsyncGrpcClient, scene: str, steps: int, seed: int, ts: list[float], bar: tqdm,
                 start_gate: asyncio.Event, opened: list[int], all_open: asyncio.Event, k: int,
                 guide: str | None, warmup: int = 0, timed_from: list[float] | None = None) -> None:
    """One 100 Hz point robot on its own Plan stream, from one box corner region to the opposite;
    ``warmup`` untimed steps once the clock may start, before the timed ones."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.9, 1.3, 3) * rng.choice([-1, 1], 3)
    goal, v, dt = -x, np.zeros(3), 0.01
    stream = client.open_plan_stream(scene, goal, guide=guide)
    await stream.step(x, v)  # open the stream (and plan its path, when guided) before the clock starts
    opened[0] += 1
    if opened[0] == k:
        all_open.set()
    await start_gate.wait()
    for i in range(warmup + steps):
        t = time.perf_counter()
        if i == warmup and timed_from is not None:
            timed_from.append(t)
        s = await stream.step(x, v)
        if i >= warmup:
            ts.append(time.perf_counter() - t)
        v = v + s.acceleration * dt
        x = x + v * dt
        bar.update()
    await stream.close()


async def streams(client: AsyncGrpcClient, scene: str, k: int, steps: int, bar: tqdm,
                  guide: str | None = None, before_clock: Callable[[], object] | None = None,
                  keep: list[float] | None = None, warmup: int = 0) -> dict[str, float]:
    """``k`` robots on Plan streams of their own, ``steps`` lock-step steps each, timed from when
    every stream is open: per-step round-trip percentiles and total steps/s. ``before_clock()``
    runs once every stream is open and before the first timed step (bench.grpc_transport reads
    the server's metrics there, so that the streams' opening steps are not in its figures)."""
    ts: list[float] = []
    gate, all_open, opened = asyncio.Event(), asyncio.Event(), [0]
    timed_from: list[float] = []
    tasks = [asyncio.create_task(_robot(client, scene, steps, i, ts, bar, gate, opened, all_open, k, guide, warmup,
                                        timed_from)) for i in range(k)]
    await asyncio.wait_for(all_open.wait(), timeout=600)  # every stream open (a guided one planned its path)
    if before_clock is not None:
        before_clock()
    await asyncio.sleep(0.2)
    t0 = time.perf_counter()
    gate.set()
    await asyncio.gather(*tasks)
    wall = time.perf_counter() - (min(timed_from) if warmup and timed_from else t0)
    if keep is not None:  # the step times, for a caller that pools rounds
        keep.extend(ts)
    return {**_pct(ts), "steps_per_s": k * steps / wall, "wall_s": wall, "streams": k}


async def measure(target: str, scene: str, args: argparse.Namespace, label: str) -> dict[str, object]:
    out: dict[str, object] = {}
    async with AsyncGrpcClient(target, timeout=120) as client:
        with tqdm(total=args.unary, desc=f"{label}: unary gradient", leave=False) as bar:
            out["unary_gradient"] = await unary(client, scene, args.unary, bar)
        with tqdm(total=args.steps, desc=f"{label}: 1 stream", leave=False) as bar:
            out["stream_1"] = await streams(client, scene, 1, args.steps, bar, args.guide)
        with tqdm(total=args.concurrency * args.steps_many, desc=f"{label}: {args.concurrency} streams",
                  leave=False) as bar:
            out[f"stream_{args.concurrency}"] = await streams(client, scene, args.concurrency, args.steps_many, bar,
                                                              args.guide)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_options(ap)
    ap.add_argument("--threads", type=int, default=None, help="torch threads of the server (default: its own)")
    ap.add_argument("--unary", type=int, default=1000, help="unary calls")
    ap.add_argument("--steps", type=int, default=2000, help="steps of the single stream")
    ap.add_argument("--concurrency", type=int, default=64, help="streams at once")
    ap.add_argument("--steps-many", type=int, default=100, help="steps of each concurrent stream")
    ap.add_argument("--guide", choices=("grid", "none"), default=None,
                    help="the Plan streams' guide (default: the server's, grid); a guided stream plans its path "
                         "when it opens, before the clock starts, and then pays a pure-pursuit lookup per tick")
    add_json_option(ap)
    ap.add_argument("--serve-arg", action="append", default=[], help="extra `nerfgrad serve` argument (repeat)")
    args = ap.parse_args(argv)
    with bench_scene(args.scenes, args.scene, args.demo, progress=True) as (scenes, scene):
        return _run(args, scenes, scene, argv)


def _run(args: argparse.Namespace, scenes: Path, scene: str, argv: list[str] | None) -> int:
    common = [*args.serve_arg] + (["--threads", str(args.threads)] if args.threads else [])
    results: dict[str, object] = {}
    for label, extra in (("batching on", []), ("batching off", ["--no-batching"])):
        with serve_process(scenes, common + extra) as srv:
            results[label] = asyncio.run(measure(srv.grpc_target, scene, args, label))

    floor = transport_floor(args.steps)
    on, off = results["batching on"], results["batching off"]
    many = f"stream_{args.concurrency}"
    ratio = on[many]["steps_per_s"] / off[many]["steps_per_s"]  # type: ignore[index]
    report = {"scene": scene, "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs",
              "command": command("bench.grpc_api", argv),
              "results": results, f"stream_{args.concurrency}_batching_ratio": ratio, "transport_floor": floor}
    print(f"\nnerfgrad gRPC bench, scene {scene!r}, {report['machine']}")
    print(f"{'':14} {'unary p50/p99 ms':>18} {'1 stream p50/p99 ms':>21} {'steps/s':>9} "
          f"{f'{args.concurrency} streams p50/p99 ms':>23} {'steps/s':>9}")
    for label, r in results.items():
        u, s1, sk = r["unary_gradient"], r["stream_1"], r[many]  # type: ignore[index]
        print(f"{label:14} {u['p50_ms']:8.2f} /{u['p99_ms']:7.2f}   {s1['p50_ms']:9.2f} /{s1['p99_ms']:7.2f}   "
              f"{s1['steps_per_s']:9.0f} {sk['p50_ms']:11.2f} /{sk['p99_ms']:7.2f}   {sk['steps_per_s']:9.0f}")
    print(f"{args.concurrency} streams, batching on / off: {ratio:.2f}x the steps/s")
    print(f"transport floor (a zero-work grpc.aio echo stream, {floor['message_bytes']}-byte messages, same "
          f"lock step): p50 {floor['p50_ms']:.2f} ms, p99 {floor['p99_ms']:.2f} ms, {floor['steps_per_s']:.0f} steps/s")
    if args.json:
        write_json(args.json, report, "bench.grpc_api", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
