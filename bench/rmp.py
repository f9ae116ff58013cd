"""Motion-policy benchmark, in one run: control steps/s of the batched RMP (the engine's distance and
gradient, one forward + one backward pass, then rmp_step and the Euler update) for 1 and 1024
robots, in-process and over REST (POST /scenes/{scene}/rmp), and the REST/in-process ratios.

    .venv/bin/python -m bench.rmp                  # scenes/lego if it has a scene.json, else --demo
    .venv/bin/python -m bench.rmp --demo           # the synthetic demo scene, built in seconds
    .venv/bin/python -m bench.rmp --steps 200 --threads 2 --json reports/bench/rmp.json

- in-process: nerfgrad.evaluation.planning.control_rate, i.e. rmp.rollout on Engine.distance_and_gradient with
  every robot kept moving; plus the split of one step into the engine call and rmp_step alone.
- REST: the real server (`nerfgrad serve`, a subprocess on free ports: tools.testing's
  serve_process; bench.http1's keep-alive HTTP/1.1 client), one /rmp request per control step
  carrying every robot's state ({"states": [...]}), closed loop: the client integrates the answer
  before it sends the next step. JSON encoding and decoding on the client are part of the time, as for a real planner.

A "step" is one control period for all B robots at once; robot-steps/s = B * steps/s. The
in-process and server runs use the same torch thread count (--threads). Not run in CI; timings
depend on the machine: say which, and what else ran on it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bench import http1
from bench.harness import add_json_option, add_scene_options, bench_scene, time_calls, write_json
from nerfgrad.engine import Engine
from nerfgrad.evaluation.planning import control_rate
from nerfgrad.motion.rmp import RmpParams, rmp_step
from nerfgrad.scene import load_scene
from tools.testing import serve_process


def _states(robots: int, seed: int, lo: float = -1.2, hi: float = 1.2) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, (robots, 3)), rng.uniform(lo, hi, (robots, 3))


def _best(fn, reps: int) -> float:
    """Best wall time of ``reps`` calls after one untimed (other jobs on a shared machine only ever add time)."""
    return float(time_calls(fn, min_calls=reps).min())


def in_process(engine: Engine, params: RmpParams, robots: int, steps: int, reps: int) -> dict:
    starts, goals = _states(robots, 0)
    rate = control_rate(engine.distance_and_gradient, params, starts, goals, robots, steps)
    x = torch.from_numpy(starts.astype(np.float32))
    v = torch.zeros_like(x)
    g = torch.from_numpy(goals.astype(np.float32))
    d, grad = engine.distance_and_gradient(x)
    t_engine = _best(lambda: engine.distance_and_gradient(x), reps)
    t_policy = _best(lambda: rmp_step(x, v, g, d, grad, params), reps)
    return {"robots": robots, "steps": steps, "steps_per_s": rate["steps_per_s"],
            "robot_steps_per_s": rate["robot_steps_per_s"], "engine_ms": 1e3 * t_engine, "rmp_step_ms": 1e3 * t_policy}


async def over_rest(port: int, scene: str, params: RmpParams, robots: int, steps: int) -> dict:
    """Closed loop over one keep-alive connection: POST the states, integrate the answers."""
    starts, goals = _states(robots, 0)
    x, v = starts.copy(), np.zeros_like(starts)
    goal_rows = goals.tolist()
    conn = await http1.connect(port)
    path = f"/scenes/{scene}/rmp"

    async def step() -> None:
        nonlocal x, v
        body = json.dumps({"states": [{"position": p, "velocity": q, "goal": r}
                                      for p, q, r in zip(x.tolist(), v.tolist(), goal_rows)]}).encode()
        status, _, out = await http1.roundtrip(conn, http1.request("POST", path, body,
                                                                   {"Content-Type": "application/json"}))
        if status != 200:
            raise SystemExit(f"/rmp answered {status}: {out[:300]!r}")
        a = np.asarray(json.loads(out)["acceleration"], dtype=np.float64)
        v = v + a * params.dt
        x = x + v * params.dt

    try:
        for _ in range(3):  # warm-up
            await step()
        t0 = time.perf_counter()
        for _ in range(steps):
            await step()
        wall = time.perf_counter() - t0
    finally:
        conn[1].close()
    return {"robots": robots, "steps": steps, "steps_per_s": steps / wall, "robot_steps_per_s": robots * steps / wall,
            "ms_per_step": 1e3 * wall / steps}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_options(ap)
    ap.add_argument("--robots", default="1,1024", help="comma-separated batch sizes")
    ap.add_argument("--steps", type=int, default=100, help="control steps timed per configuration")
    ap.add_argument("--reps", type=int, default=10, help="repetitions of the engine/rmp_step split (best of)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads, in-process and in the server")
    add_json_option(ap)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    with bench_scene(a.scenes, a.scene, a.demo) as (scenes, name):
        return _run(a, scenes, name, argv)


def _run(a: argparse.Namespace, scenes: Path, name: str, argv: list[str] | None) -> int:
    robots = [int(r) for r in a.robots.split(",")]
    scene = load_scene(scenes, name)
    engine = Engine(scene)
    engine.warm_up()
    params = RmpParams.for_scene(scene.rmp)

    local = {}
    for b in robots:
        local[b] = in_process(engine, params, b, a.steps, a.reps)
        r = local[b]
        print(f"in-process {b:5} robots: {r['steps_per_s']:8.1f} steps/s ({r['robot_steps_per_s']:,.0f} robot-steps/s); "
              f"engine {r['engine_ms']:.2f} ms + rmp_step {r['rmp_step_ms']:.2f} ms", flush=True)
    remote = {}
    with serve_process(scenes, ["--threads", str(a.threads)]) as srv:
        for b in robots:
            remote[b] = asyncio.run(over_rest(srv.port, name, params, b, a.steps))
            r = remote[b]
            print(f"REST       {b:5} robots: {r['steps_per_s']:8.1f} steps/s ({r['robot_steps_per_s']:,.0f} robot-steps/s)",
                  flush=True)

    env = f"{platform.machine()}, torch threads {a.threads}, scene '{name}', {a.steps} steps per configuration"
    print(f"\n{env}\n")
    print("| robots | in-process steps/s | robot-steps/s | engine ms | rmp_step ms | REST steps/s | robot-steps/s | "
          "REST / in-process |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for b in robots:
        lo, re_ = local[b], remote[b]
        print(f"| {b} | {lo['steps_per_s']:.0f} | {lo['robot_steps_per_s']:,.0f} | {lo['engine_ms']:.2f} | "
              f"{lo['rmp_step_ms']:.2f} | {re_['steps_per_s']:.0f} | {re_['robot_steps_per_s']:,.0f} | "
              f"{re_['steps_per_s'] / lo['steps_per_s']:.2f} |")
    if len(robots) > 1:
        b0, b1 = robots[0], robots[-1]
        for label, res in (("in-process", local), ("REST", remote)):
            gain = res[b1]["robot_steps_per_s"] / res[b0]["robot_steps_per_s"]
            print(f"{label}: {b1} robots give {gain:.0f}x the robot-steps/s of {b0}")
    if a.json:
        write_json(a.json, {"environment": env, "in_process": local, "rest": remote}, "bench.rmp", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
