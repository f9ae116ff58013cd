"""Issue 18, lever 3 (the gRPC per-message cost), measured in one run: what one lock-step message
costs by server model and channel options, and where a real Plan step's time goes beyond that.

    .venv/bin/python -m bench.grpc_transport                  # about two minutes
    .venv/bin/python -m bench.grpc_transport --quick          # what CI runs (numbers meaningless)
    .venv/bin/python -m bench.grpc_transport --no-plan --floors aio-serve,sync,sync-hop --rounds 16
    .venv/bin/python -m bench.grpc_transport --json reports/bench/grpc-transport.json

**Floors** (bench.echo's: zero-work echo streams of 64-byte messages, and the real Plan RPC over a
data plane that does nothing). Every floor's server runs in its own process, all at once; one
grpc.aio client in this process drives one stream on each in lock step, in rounds in which the
floors take turns (the order rotating), so that drift on a shared machine (another job's load
coming and going) hits every floor alike. Per floor: the median over rounds of its steps/s, its
steps/s over each reference floor's in the same round (median over rounds: ``x_aio`` against
issue 18's echo floor, ``x_aio_serve`` against aio-serve, nerfgrad's own setup), and p50/p99
over every timed step. plan-busy's figures are net of its busy-wait.

**The Plan split.** One Plan stream in lock step on the real server (``nerfgrad serve``, 1 torch
thread, tools.testing.serve_process), guided and unguided (bench.grpc_api's robot). The
server's /metrics, read once the stream is open and again after its last step, give the
handler's mean time per message (``nerfgrad_plan_tick_seconds``: from the message's arrival in
the handler to its answer) and the engine's (``nerfgrad_engine_seconds``). The client's mean step
(wall time / steps) less the handler's is the time outside the handler: both gRPC stacks,
protobuf, the socket, the client's own loop. Beside it, the floors' mean steps: aio-serve's (the
transport), plan-zero-work's (the Plan API with no work) and plan-busy's less its work (the Plan
API when the handler takes as long as a real tick).

Timings depend on the machine and on what else runs on it: the stamp says which, and its load.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import statistics
import sys
import time
from pathlib import Path
from typing import Sequence

import httpx
import numpy as np
from grpc import aio
from prometheus_client.parser import text_string_to_metric_families
from tqdm import tqdm

from bench.echo import BUSY_MS, FLOORS, echo_servers, open_stream
from bench.grpc_api import streams
from bench.harness import add_json_option, add_scene_options, bench_scene, machine_line, percentiles_ms, stamp, \
    write_json
from tools.testing import HOST, serve_process
from nerfgrad_client import AsyncGrpcClient

#: The floors every ratio is taken against: issue 18's echo floor, and nerfgrad's own setup.
REFERENCES = ("aio", "aio-serve")
#: Untimed steps on each stream before each of its rounds (the stream sat idle while the others ran).
ROUND_WARMUP = 20


async def compare(ports: dict[str, int], rounds: int, steps: int, warmup: int) -> dict[str, dict[str, float]]:
    """Every floor in ``ports`` in lock step: ``warmup`` untimed steps each, then ``rounds``
    rounds of ``steps`` timed steps per floor, the floors taking turns."""
    floors = [f for f in FLOORS if f.name in ports]
    ts: dict[str, list[np.ndarray]] = {f.name: [] for f in floors}
    rate: dict[str, list[float]] = {f.name: [] for f in floors}
    async with contextlib.AsyncExitStack() as stack:
        step, close = {}, {}
        for f in floors:
            ch = await stack.enter_async_context(aio.insecure_channel(f"{HOST}:{ports[f.name]}",
                                                                      options=list(f.client_options)))
            step[f.name], close[f.name] = open_stream(f, ch)
        for fn in step.values():
            for _ in range(warmup):
                await fn()
        order = [f.name for f in floors]
        for r in range(rounds):
            for name in order[r % len(order):] + order[:r % len(order)]:
                fn = step[name]
                for _ in range(ROUND_WARMUP):
                    await fn()
                t = np.empty(steps)
                t_start = time.perf_counter()
                for i in range(steps):
                    t0 = time.perf_counter()
                    await fn()
                    t[i] = time.perf_counter() - t0
                rate[name].append(steps / (time.perf_counter() - t_start))
                ts[name].append(t)
        for done in close.values():
            await done()
    out = {}
    for f in floors:
        if f.server == "plan-busy":  # net of the busy-wait: what the step costs outside the handler
            ts[f.name] = [t - BUSY_MS * 1e-3 for t in ts[f.name]]
            rate[f.name] = [1.0 / (1.0 / r - BUSY_MS * 1e-3) for r in rate[f.name]]
        row = {"steps_per_s": statistics.median(rate[f.name]), **percentiles_ms(np.concatenate(ts[f.name])),
               "n": rounds * steps, "rounds_steps_per_s": rate[f.name], "what": f.what}
        for ref in REFERENCES:
            if ref in rate:
                row[f"x_{ref.replace('-', '_')}"] = statistics.median(a / b for a, b in zip(rate[f.name], rate[ref]))
        out[f.name] = row
    return out


def scrape(url: str, scene: str) -> dict[str, float]:
    """The Plan-tick and engine histograms' sums and counts on the server's /metrics now (the
    engine's for ``scene``, every kind: a Plan step asks only gradients)."""
    want = {"nerfgrad_plan_tick_seconds_sum": "tick_s", "nerfgrad_plan_tick_seconds_count": "ticks",
            "nerfgrad_engine_seconds_sum": "engine_s", "nerfgrad_engine_seconds_count": "engine_calls"}
    out = dict.fromkeys(want.values(), 0.0)
    for family in text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=30).text):
        for s in family.samples:
            if s.name in want and s.labels.get("scene", scene) == scene:
                out[want[s.name]] += s.value
    return out


async def _plan(target: str, url: str, scene: str, steps: int, guide: str) -> dict[str, float]:
    before: dict[str, float] = {}
    async with AsyncGrpcClient(target, timeout=120) as client:
        with tqdm(total=steps, desc=f"Plan, guide {guide}", leave=False) as bar:
            r = await streams(client, scene, 1, steps, bar, guide,
                              before_clock=lambda: before.update(scrape(url, scene)))
    after = scrape(url, scene)
    d = {k: after[k] - before[k] for k in after}
    ticks = max(d["ticks"], 1.0)
    step_ms = 1e3 / r["steps_per_s"]
    handler_ms = 1e3 * d["tick_s"] / ticks
    return {"steps_per_s": r["steps_per_s"], "p50_ms": r["p50_ms"], "p99_ms": r["p99_ms"], "step_ms": step_ms,
            "handler_ms": handler_ms, "engine_ms": 1e3 * d["engine_s"] / ticks,
            "engine_calls_per_step": d["engine_calls"] / ticks, "outside_ms": step_ms - handler_ms,
            "ticks": d["ticks"]}


def plan_split(scenes: Path, scene: str, steps: int, serve_args: Sequence[str] = ()) -> dict[str, dict[str, float]]:
    """One Plan stream, guided then unguided, on one real server (``serve_args`` added to its
    command line): the step, split at the handler."""
    with serve_process(scenes, ["--threads", "1", *serve_args]) as srv:
        return {guide: asyncio.run(_plan(srv.grpc_target, srv.http_url, scene, steps, guide))
                for guide in ("grid", "none")}


def tables(floors: dict[str, dict[str, float]], plan: dict[str, dict[str, float]]) -> list[str]:
    """The two markdown tables: the floors, and the Plan step's split."""
    lines = ["| floor | what | steps/s | x aio | x aio-serve | p50 ms | p99 ms |",
             "|---|---|---:|---:|---:|---:|---:|"] if floors else []
    for name, f in floors.items():
        lines.append(f"| `{name}` | {f['what']} | {f['steps_per_s']:,.0f} | {f.get('x_aio', float('nan')):.2f} | "
                     f"{f.get('x_aio_serve', float('nan')):.2f} | {f['p50_ms']:.3f} | {f['p99_ms']:.3f} |")

    def step_ms(name: str) -> float:  # a floor's mean step, from its median steps/s
        return 1e3 / floors[name]["steps_per_s"] if name in floors else float("nan")

    if not plan:
        return lines
    lines += ["", "| one Plan stream, per step (means, ms) | guided | unguided |", "|---|---:|---:|"]
    g, n = plan["grid"], plan["none"]
    for label, key in (("the client's step (wall time / steps)", "step_ms"),
                       ("in the server's handler (nerfgrad_plan_tick_seconds)", "handler_ms"),
                       ("of which the engine (nerfgrad_engine_seconds)", "engine_ms"),
                       ("outside the handler (both gRPC stacks, protobuf, socket, client)", "outside_ms")):
        lines.append(f"| {label} | {g[key]:.3f} | {n[key]:.3f} |")
    for name, label in (("aio-serve", "`aio-serve`'s step"), ("plan-zero-work", "`plan-zero-work`'s step"),
                        ("plan-busy", f"`plan-busy`'s step less its {BUSY_MS:g} ms of work")):
        lines.append(f"| {label}, for comparison | {step_ms(name):.3f} | {step_ms(name):.3f} |")
    z = step_ms("plan-zero-work")
    lines.append(f"| outside the handler beyond `plan-zero-work`'s step | {g['outside_ms'] - z:.3f} | "
                 f"{n['outside_ms'] - z:.3f} |")
    lines.append(f"| steps/s (p99 ms) | {g['steps_per_s']:.0f} ({g['p99_ms']:.2f}) | "
                 f"{n['steps_per_s']:.0f} ({n['p99_ms']:.2f}) |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.grpc_transport", description=__doc__.split("\n\n")[0])
    add_scene_options(ap)
    ap.add_argument("--rounds", type=int, default=8, help="rounds of every floor [default 8]")
    ap.add_argument("--steps", type=int, default=500, help="timed steps per floor and round [default 500]")
    ap.add_argument("--plan-steps", type=int, default=1500, help="timed Plan steps per guide [default 1500]")
    ap.add_argument("--serve-arg", action="append", default=[],
                    help="extra `nerfgrad serve` argument for the Plan split (repeat)")
    ap.add_argument("--floors", type=lambda v: [n for n in v.split(",") if n], default=[f.name for f in FLOORS],
                    metavar="NAME,...", help="the floors to run (default: all; '' for none, the Plan split only): "
                                             + ", ".join(f.name for f in FLOORS))
    ap.add_argument("--no-plan", dest="plan", action="store_false", help="the floors only, no Plan split")
    ap.add_argument("--quick", action="store_true", help="a few steps of everything (CI: it runs, not its numbers)")
    add_json_option(ap)
    a = ap.parse_args(argv)
    warmup = 200
    if a.quick:
        a.rounds, a.steps, a.plan_steps, warmup = 2, 10, 10, 5
    st = stamp("bench.grpc_transport", argv)
    unknown = set(a.floors) - {f.name for f in FLOORS}
    if unknown:
        ap.error(f"unknown floors: {', '.join(sorted(unknown))}")
    floors: dict[str, dict[str, float]] = {}
    if a.floors:
        with echo_servers(a.floors) as ports:
            floors = asyncio.run(compare(ports, a.rounds, a.steps, warmup))
    plan: dict[str, dict[str, float]] = {}
    scene = None
    if a.plan:
        with bench_scene(a.scenes, a.scene, a.demo) as (scenes, scene):
            plan = plan_split(scenes, scene, a.plan_steps, a.serve_arg)
    load = f"load average {st['load']['loadavg_1m']} at the start"
    lines = [f"Command: `{st['command']}` · commit {(st['commit'] or '?')[:7]} · machine: {machine_line()} · {load}",
             "", *tables(floors, plan)]
    print("\n".join(lines))
    if a.json:
        write_json(a.json, {"scene": scene, "floors": floors, "plan": plan, "stamp": st, "table": lines},
                   "bench.grpc_transport", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
