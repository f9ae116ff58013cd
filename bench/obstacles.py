"""What live obstacles cost: a single-point gradient and a Plan-stream step with 0, 10 and 1,000
shapes and a 10,000-point cloud, as ratios against none, in one run on one live server.

    .venv/bin/python -m bench.obstacles                         # the server's first scene (lego)
    .venv/bin/python -m bench.obstacles --scene floor --calls 300 --json runs/reports/bench/obstacles.json

Over gRPC on loopback (the robot's transport), each figure the p50 of ``--calls`` calls after a
warm-up:

- **unary**: one Gradient call of one point carrying the obstacle set (the set travels, is
  checked and a cloud's k-d tree is built on every call: a stateless request pays it all);
- **stream**: one Plan-stream step; the set is sent once, in the stream's first message, and
  kept by the server (the proto's rule), so a step pays only the merge.

Obstacle sets: random spheres, boxes and capsules (equal shares) in the scene's bounds, and a
cloud of uniform points in them. Not run in CI; docs/benchmarks.md keeps the figures with their
command, commit and machine.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from bench.harness import add_json_option, add_scene_options, bench_scene, machine_line, percentiles_ms, write_json


def _sets(lo: np.ndarray, hi: np.ndarray, seed: int = 0) -> dict[str, list]:
    from nerfgrad_client import Box, Capsule, PointCloud, Sphere

    rng = np.random.default_rng(seed)
    size = float((hi - lo).max())

    def shapes(n: int) -> list:
        out: list = []
        for i in range(n):
            c = rng.uniform(lo, hi)
            r = rng.uniform(0.005, 0.02) * size
            out.append((Sphere(c, r), Box(c, [r, r / 2, r], [1, 0, 0, 0]), Capsule(c, c + r, r / 2))[i % 3])
        return out

    return {"none": [], "10 shapes": shapes(10), "1,000 shapes": shapes(1000),
            "10,000-point cloud": [PointCloud(rng.uniform(lo, hi, (10_000, 3)).astype(np.float32), 0.01 * size)]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.obstacles", description=__doc__.splitlines()[0])
    add_scene_options(ap)
    ap.add_argument("--calls", type=int, default=200, help="timed calls per figure [default 200]")
    ap.add_argument("--threads", type=int, default=1, help="server torch threads [default 1]")
    add_json_option(ap)
    a = ap.parse_args(argv)
    from nerfgrad_client import GrpcClient

    from nerfgrad.serving.batching import BatchConfig
    from tools.testing import LiveServer

    torch.set_num_threads(a.threads)
    with bench_scene(a.scenes, a.scene, a.demo) as (scenes, scene), \
            LiveServer(scenes, batch=BatchConfig(threads=a.threads), http=False) as srv, \
            GrpcClient(srv.grpc_target, timeout=60) as rpc:
        info = rpc.scene(scene)
        lo, hi = info.bounds_min, info.bounds_max
        centre = (lo + hi) / 2
        # a point and a goal in free space near the middle: the policy is evaluated, not the edges
        start, goal = centre + 0.3 * (hi - lo), centre - 0.3 * (hi - lo)
        sets = _sets(lo, hi)
        unary: dict[str, list[float]] = {k: [] for k in sets}
        steps: dict[str, list[float]] = {k: [] for k in sets}
        # round-robin over the sets, call by call, so that whatever else runs on the machine
        # falls on every set alike and the ratios stay fair
        streams = {k: rpc.open_plan_stream(scene, goal, guide="none", obstacles=o or None) for k, o in sets.items()}
        try:
            for i in range(a.calls + 5):
                for name, obs in sets.items():
                    t0 = time.perf_counter()
                    rpc.gradient(scene, [start], obstacles=obs or None)
                    t1 = time.perf_counter()
                    streams[name].step(start, [0.0, 0.0, 0.0])
                    t2 = time.perf_counter()
                    if i >= 5:
                        unary[name].append(t1 - t0)
                        steps[name].append(t2 - t1)
        finally:
            for st in streams.values():
                st.close()
        rows = {k: {"unary_gradient": percentiles_ms(unary[k]), "plan_step": percentiles_ms(steps[k])} for k in sets}
    base = rows["none"]
    for name, r in rows.items():
        r["unary_ratio_p50"] = r["unary_gradient"]["p50_ms"] / base["unary_gradient"]["p50_ms"]
        r["stream_ratio_p50"] = r["plan_step"]["p50_ms"] / base["plan_step"]["p50_ms"]
        print(f"{name:>20}: unary gradient p50 {r['unary_gradient']['p50_ms']:.2f} ms ({r['unary_ratio_p50']:.2f}x), "
              f"plan step p50 {r['plan_step']['p50_ms']:.2f} ms ({r['stream_ratio_p50']:.2f}x)")
    print(machine_line())
    if a.json:
        write_json(a.json, {"scene": scene, "calls": a.calls, "threads": a.threads, "sets": rows,
                            "machine": machine_line()}, "bench.obstacles", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
