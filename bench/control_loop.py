"""Issue 18's ratios in one run: a control loop's cost against the transport's own floor, with the
compiled few-point kernel (nerfgrad.compiled) on and off.

    .venv/bin/python -m bench.control_loop                     # scenes/lego
    .venv/bin/python -m bench.control_loop --quick             # seconds: what CI runs (numbers meaningless)
    .venv/bin/python -m bench.control_loop --json reports/bench/control-loop.json

Measured, each against its floor in the same run:

- **engine**: one point's distance and gradient in process (``Engine.gradient``), kernel against
  the torch path: the median of back-to-back calls.
- **REST**: one client's single-point gradient with ``nerfgrad_client.Client`` (httpx, what a
  planner uses), against a zero-work FastAPI route that parses the same JSON body with nerfgrad's
  own request model and answers a gradient of the same size (bench.rest's floor server). Target:
  p50 <= 1.5x the floor's.
- **gRPC**: one Plan stream in lock step (``AsyncGrpcClient``), guided and unguided, against a
  zero-work grpc.aio echo stream in the same lock step (bench.echo's transport floor).
  Targets: >= 0.5x the floor's steps/s, p99 <= 2x the floor's. Each configuration and the floor
  alternate in ``--rounds`` rounds of ``--steps / --rounds`` steps (a fresh stream each), with
  the echo server up beside the Plan server throughout, each round's stream after 50 untimed
  steps (the floor's own warm-up); steps/s is all steps over all timed wall, p99 is over the
  pooled step times. Why rounds: the echo floor alone moved 3,539 to 4,095
  steps/s between runs on a quiet 2-core machine, and a floor timed minutes after the Plan
  streams it judged carried that drift into the ratio (docs/benchmarks.md, cf38782's two runs).

Every server is a subprocess (``nerfgrad serve`` through tools.testing.serve_process, 1 torch
thread), started one at a time. Timings depend on the machine and on what else runs: say which.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from bench.echo import echo_servers
from bench.grpc_api import streams
from bench.harness import add_json_option, add_scene_options, bench_scene, machine_line, percentiles_ms, stamp, \
    time_calls, write_json
from bench.rest import floor_server
from nerfgrad.engine import Engine
from nerfgrad.scene import load_scene
from tools.testing import serve_process
from nerfgrad_client import AsyncGrpcClient, Client

POINT = np.array([[0.3, -0.2, 0.5]])
#: untimed steps at the start of each round's Plan stream, as bench.echo's floor has on its own
WARMUP_STEPS = 50


def engine_ratio(scenes: Path, scene: str, seconds: float) -> dict[str, float]:
    """Median seconds of one point's gradient, kernel and torch, alternated in rounds."""
    s = load_scene(scenes, scene)
    on, off = Engine(s), Engine(s, use_kernel=False)
    x = torch.from_numpy(POINT.astype(np.float32))
    ts: dict[str, list[np.ndarray]] = {"kernel": [], "torch": []}
    for _ in range(4):  # alternate, so that drift on a shared machine hits both alike
        ts["kernel"].append(time_calls(lambda: on.gradient(x), min_calls=20, seconds=seconds / 8, warmup=20))
        ts["torch"].append(time_calls(lambda: off.gradient(x), min_calls=20, seconds=seconds / 8, warmup=20))
    med = {k: float(np.median(np.concatenate(v))) for k, v in ts.items()}
    return {"kernel_us": 1e6 * med["kernel"], "torch_us": 1e6 * med["torch"], "speedup": med["torch"] / med["kernel"],
            "kernel_on": on._compiled is not None}


def rest_latency(url: str, scene: str, calls: int, desc: str) -> dict[str, float]:
    with Client(url, retries=0) as c:
        for _ in range(50):
            c.gradient(scene, POINT)
        ts = []
        for _ in tqdm(range(calls), desc=desc, leave=False):
            t = time.perf_counter()
            c.gradient(scene, POINT)
            ts.append(time.perf_counter() - t)
    return percentiles_ms(ts)


async def _plan_rounds(target: str, echo_port: int, scene: str, steps: int, rounds: int, guide: str,
                      desc: str) -> tuple[dict[str, float], dict[str, float]]:
    """One Plan stream configuration and the echo floor, alternated in ``rounds`` rounds (module
    doc): (the Plan figures, the floor's), each pooled over its rounds."""
    from bench.echo import _floor

    per = max(1, steps // rounds)
    plan_ts: list[float] = []
    floor_ts: list[float] = []
    plan_wall = floor_wall = 0.0
    async with AsyncGrpcClient(target, timeout=120) as client:
        with tqdm(total=per * rounds, desc=desc, leave=False) as bar:
            for _ in range(rounds):
                floor_wall += (await _floor(echo_port, per, keep=floor_ts))["wall_s"]
                plan_wall += (await streams(client, scene, 1, per, bar, guide, keep=plan_ts,
                                            warmup=WARMUP_STEPS))["wall_s"]
    return ({**percentiles_ms(plan_ts), "n": len(plan_ts), "steps_per_s": len(plan_ts) / plan_wall, "rounds": rounds},
            {**percentiles_ms(floor_ts), "n": len(floor_ts), "steps_per_s": len(floor_ts) / floor_wall,
             "rounds": rounds})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.control_loop", description=__doc__.split("\n\n")[0])
    add_scene_options(ap)
    ap.add_argument("--calls", type=int, default=3000, help="REST calls per server [default 3000]")
    ap.add_argument("--steps", type=int, default=3000, help="Plan-stream steps per configuration [default 3000]")
    ap.add_argument("--rounds", type=int, default=6,
                    help="Plan-stream and echo-floor rounds, alternated, per configuration [default 6]")
    ap.add_argument("--engine-seconds", type=float, default=8.0, help="in-process timing [default 8]")
    ap.add_argument("--quick", action="store_true", help="a few calls of everything (CI: it runs, not its numbers)")
    add_json_option(ap)
    a = ap.parse_args(argv)
    if a.quick:
        a.calls, a.steps, a.engine_seconds, a.rounds = 30, 30, 0.2, 2
    st = stamp("bench.control_loop", argv)
    with bench_scene(a.scenes, a.scene, a.demo) as (scenes, scene):
        out: dict[str, object] = {"scene": scene, "engine": engine_ratio(scenes, scene, a.engine_seconds)}
        with floor_server("fastapi") as fl:
            out["rest_floor"] = rest_latency(fl.http_url, scene, a.calls, "REST floor")
        servers = (("kernel", []), ("torch", ["--no-compiled"]))
        with echo_servers(["aio"]) as ports:
            for label, extra in servers:
                with serve_process(scenes, ["--threads", "1", *extra]) as srv:
                    out[f"rest_{label}"] = rest_latency(srv.http_url, scene, a.calls, f"REST {label}")
                    for guide in ("grid", "none"):
                        out[f"plan_{guide}_{label}"], out[f"grpc_floor_{guide}_{label}"] = asyncio.run(_plan_rounds(
                            srv.grpc_target, ports["aio"], scene, a.steps, a.rounds, guide, f"Plan {guide} {label}"))
    rf = out["rest_floor"]["p50_ms"]  # type: ignore[index]
    rows = [("engine, one point's gradient (µs)", f"{out['engine']['kernel_us']:.0f}",  # type: ignore[index]
             f"{out['engine']['torch_us']:.0f}", f"kernel {out['engine']['speedup']:.2f}x faster", "")]  # type: ignore[index]
    ratios: dict[str, float] = {}
    for label in ("kernel", "torch"):
        r = out[f"rest_{label}"]
        ratios[f"rest_p50_{label}"] = r["p50_ms"] / rf  # type: ignore[index]
    rows.append(("REST single-point gradient p50 (ms), httpx", f"{out['rest_kernel']['p50_ms']:.2f}",  # type: ignore[index]
                 f"{out['rest_torch']['p50_ms']:.2f}", f"floor {rf:.2f}",  # type: ignore[index]
                 f"{ratios['rest_p50_kernel']:.2f}x / {ratios['rest_p50_torch']:.2f}x the floor (bar <= 1.5x)"))
    for guide in ("grid", "none"):
        for label in ("kernel", "torch"):
            p, floor = out[f"plan_{guide}_{label}"], out[f"grpc_floor_{guide}_{label}"]
            ratios[f"plan_{guide}_{label}_steps"] = p["steps_per_s"] / floor["steps_per_s"]  # type: ignore[index]
            ratios[f"plan_{guide}_{label}_p99"] = p["p99_ms"] / floor["p99_ms"]  # type: ignore[index]
        k, t = out[f"plan_{guide}_kernel"], out[f"plan_{guide}_torch"]
        fk, ft = out[f"grpc_floor_{guide}_kernel"], out[f"grpc_floor_{guide}_torch"]
        rows.append((f"one Plan stream, guide {guide}: steps/s (p99 ms)",
                     f"{k['steps_per_s']:.0f} ({k['p99_ms']:.2f})", f"{t['steps_per_s']:.0f} ({t['p99_ms']:.2f})",  # type: ignore[index]
                     f"echo floor, in the same rounds: {fk['steps_per_s']:.0f} ({fk['p99_ms']:.2f}) / "
                     f"{ft['steps_per_s']:.0f} ({ft['p99_ms']:.2f})",
                     f"{ratios[f'plan_{guide}_kernel_steps']:.2f}x / {ratios[f'plan_{guide}_torch_steps']:.2f}x the "
                     f"floor's steps/s (bar >= 0.5x); p99 {ratios[f'plan_{guide}_kernel_p99']:.2f}x / "
                     f"{ratios[f'plan_{guide}_torch_p99']:.2f}x (bar <= 2x)"))
    out["ratios"] = ratios
    lines = [f"Command: `{st['command']}` · commit {st['commit']} · machine: {machine_line()}", "",
             "| measure | kernel on | kernel off (`--no-compiled`) | floor | ratio (on / off) |",
             "|---|---:|---:|---:|---|"] + [f"| {' | '.join(r)} |" for r in rows]
    print("\n".join(lines))
    if a.json:
        write_json(a.json, {**out, "stamp": st, "table": lines}, "bench.control_loop", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
