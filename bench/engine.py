"""Engine throughput (points/s) for occupancy, esdf and gradient at batch 1, 64, 4096 and 65536,
against a roofline of plain torch.matmul over the same layer shapes, as a ratio, in one run.

    .venv/bin/python -m bench.engine                       # scenes/lego if it has a scene.json
    .venv/bin/python -m bench.engine --demo                # a synthetic scene of the paper's layer widths
    .venv/bin/python -m bench.engine --scenes DIR --scene NAME --threads 1 --seconds 1 --json reports/bench/engine.json

Roofline: for each query, the matrix products it cannot avoid, each timed alone as
``torch.matmul`` of a random (batch x in) by (in x out) matrix, summed with their multiplicity:

- occupancy: trunk layers 1..k, the trunk half of l_add's first layer, and the per-radius head
  layers (l_ir, the radius half of l_add's first layer, the rest of l_add), once;
- esdf, logit: the same; esdf, bisection: the trunk and the trunk half once, the per-radius
  layers ``steps`` times;
- gradient: the esdf's products, plus (bisection) the per-radius layers once more at r* for the
  implicit-function gradient, plus the backward pass's input-gradient products (batch x out) by
  (out x in) of every layer.

Two rooflines, both printed: the **layer-shape** one times the network's own layer shapes (l_add's
first layer as its whole [trunk, l_ir] -> hidden product at every radius, as issue 2 defines the
roofline), the **split-head** one only the products the engine cannot avoid (that layer's trunk
half once per query, its radius half per radius; stricter, see :func:`roofline_products`).
ratio = roofline time / engine time (1.0 would mean no cost beyond those matmuls: no encoding,
activations, bisection bookkeeping or per-op overhead; above 1 the engine avoids work, or keeps
in cache what a lone large matmul streams through memory). Not run in CI. Timings
depend on the machine and what else runs on it: say which.
"""

from __future__ import annotations

import argparse
import platform
import sys

import torch
from tqdm import tqdm

from bench.harness import add_json_option, add_scene_options, bench_scene, paper_shape, time_calls, write_json
from nerfgrad.engine import Engine
from nerfgrad.scene import Scene, load_scene

BATCHES = (1, 64, 4096, 65536)


def _timeit(fn, seconds: float) -> float:
    """Best (minimum) seconds per call over at least 3 calls or ``seconds``, after one warm-up
    call. The minimum, not the median: on a shared machine other jobs only ever add time, and
    engine and roofline are then compared at their best."""
    return float(time_calls(fn, min_calls=3, seconds=seconds).min())


def layer_shapes(scene: Scene) -> tuple[list[tuple[int, int]], tuple[int, int], list[tuple[int, int]]]:
    """(trunk layers, the trunk half of l_add's first layer, the per-radius head layers), each as
    (in, out) in evaluation order. The per-radius part is l_ir, the radius half of l_add's first
    layer, and the rest of l_add: what a radius changes, once the trunk half is computed."""
    net = scene.net
    trunk = [(m.in_features, m.out_features) for m in net.trunk.pts_linears]
    first, *rest = [m for m in net.head.l_add if isinstance(m, torch.nn.Linear)]
    a = first.a_features
    per_radius = [(net.head.l_ir.in_features, net.head.l_ir.out_features), (first.in_features - a, first.out_features)]
    per_radius += [(m.in_features, m.out_features) for m in rest]
    return trunk, (a, first.out_features), per_radius


def roofline_products(scene: Scene, kind: str, method: str, split: bool = True) -> dict[tuple[int, int], int]:
    """(in, out) -> how many (batch x in) @ (in x out) products the query cannot avoid.

    The trunk and the trunk half of l_add's first layer once; the per-radius layers once per
    radius (a bisection: once per step, as step-by-step bisection needs them; the engine's
    few-point path evaluates more radii per step, which counts against it); a gradient adds one
    more per-radius pass at r* and the backward pass's input-gradient products, (batch x out) by
    (out x in), for every layer.
    """
    trunk, left, per_radius = layer_shapes(scene)
    if not split:  # the network's own layer shapes: l_add's first layer whole, once per radius
        per_radius = [per_radius[0], (left[0] + per_radius[1][0], left[1])] + per_radius[2:]
        left_once: list[tuple[int, int]] = []
    else:
        left_once = [left]
    count: dict[tuple[int, int], int] = {}

    def add(shapes: list[tuple[int, int]], times: int = 1) -> None:
        for s in shapes:
            count[s] = count.get(s, 0) + times

    steps = scene.distance.bisection_steps
    add(trunk + left_once)
    add(per_radius, 1 if kind == "occupancy" or method == "logit" else steps)
    if kind == "gradient":
        if method == "bisection":
            add(per_radius)  # the head at r*, which the implicit-function gradient differentiates
        add([(o, i) for i, o in trunk + left_once + per_radius])  # backward: input gradients
    return count


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_options(ap)
    ap.add_argument("--demo-shape", choices=("small", "paper"), default="paper",
                    help="demo layer widths: 'paper' = NeRF W=128, L=10, head l_ir 16 + l_add (128, 128) as the "
                         "Lego scene; 'small' = the test fixture's (W=64, L=4, head 8 + (64, 64))")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=1.0, help="time budget per measurement")
    ap.add_argument("--batches", default=",".join(map(str, BATCHES)))
    add_json_option(ap)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    shape = paper_shape() if a.demo_shape == "paper" else {}
    with bench_scene(a.scenes, a.scene, a.demo, threads=a.threads, **shape) as (scenes_dir, name):
        return _run(a, load_scene(scenes_dir, name), name, argv)


def _run(a: argparse.Namespace, scene: Scene, name: str, argv: list[str] | None) -> int:
    engine = Engine(scene)
    method = scene.distance.method
    batches = [int(b) for b in a.batches.split(",")]
    queries = {"occupancy": lambda x: engine.occupancy(x, 0.5 * (engine.r_min + engine.r_max)),
               "esdf": lambda x: engine.esdf(x, method),
               "gradient": lambda x: engine.gradient(x, method)}
    lo, hi = torch.tensor(scene.bounds.lo), torch.tensor(scene.bounds.hi)
    rows = []
    bar = tqdm(total=len(batches) * len(queries), desc="engine bench", ncols=100)
    for b in batches:
        x = lo + (hi - lo) * torch.rand(b, 3)
        mats = {}
        for kind, fn in queries.items():
            t_engine = _timeit(lambda: fn(x), a.seconds)
            t_roof = {}
            for split in (True, False):
                t_roof[split] = 0.0
                for (i, o), times in roofline_products(scene, kind, method, split).items():
                    if (i, o) not in mats:
                        m1, m2 = torch.randn(b, i), torch.randn(i, o)
                        mats[(i, o)] = _timeit(lambda: torch.matmul(m1, m2), a.seconds / 4)
                    t_roof[split] += times * mats[(i, o)]
            rows.append({"kind": kind, "batch": b, "points_per_s": b / t_engine, "ms": 1e3 * t_engine,
                         "roofline_points_per_s": b / t_roof[True], "ratio": t_roof[True] / t_engine,
                         "layer_roofline_points_per_s": b / t_roof[False],
                         "layer_ratio": t_roof[False] / t_engine})
            bar.update(1)
    bar.close()

    env = (f"{platform.machine()}, {torch.get_num_threads()} torch thread(s), torch {torch.__version__}, "
           f"scene '{name}' (k={scene.k}, width {scene.nerf_config.width}, head {list(scene.head_config.add_hidden)}, "
           f"distance {method}" + (f", {scene.distance.bisection_steps} bisection steps)" if method == "bisection" else ")"))
    print(f"\n{env}\n")
    print("| query | batch | ms / call | points/s | layer-shape roofline points/s | ratio | "
          "split-head roofline points/s | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['kind']} | {r['batch']} | {r['ms']:.3f} | {r['points_per_s']:,.0f} | "
              f"{r['layer_roofline_points_per_s']:,.0f} | {r['layer_ratio']:.2f} | "
              f"{r['roofline_points_per_s']:,.0f} | {r['ratio']:.2f} |")
    if a.json:
        write_json(a.json, {"environment": env, "rows": rows}, "bench.engine", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
