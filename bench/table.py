"""The accelerated path (method "table") against the head and the dense-grid peer, as ratios in one run.

    .venv/bin/python -m bench.table                                    # scenes/floor, needs its table
    .venv/bin/python -m bench.table --scene lego --seconds 2 --json runs/reports/bench/table.json

What it times, each the best of its calls (other jobs only ever add time), on the same machine
and the same torch threads:

- **batch**: points/s at batch 65,536 (uniform in the scene's bounds) of the head's gradient
  (the scene's default method, as served), the table's gradient (Engine, method "table"), and
  the dense-grid peer of bench.peers (``VoxelEsdf``: a 1-channel trilinear grid with its exact
  gradient, in torch, at the table's resolution). Targets: table >= 0.5x the peer, >= 50x the head.
- **box**: the 131,072 nodes of a 64 x 64 x 32 box around a robot (its nodes made as the box
  query makes them), distance only, by the table (the engine) and by the peer; and the same box
  through the served REST route (POST /scenes/{scene}/esdf/box, float32 answer) on a live
  server on loopback. Target: the table's box within 2x the peer's.
- **memory**: the table's bytes served (float32).

Not run in CI; the figures depend on the machine and on what else runs: docs/benchmarks.md keeps
them with their command, commit and machine.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from bench.harness import add_json_option, machine_line, time_calls, write_json
from nerfgrad.engine import Engine
from nerfgrad.evaluation.peers import VoxelEsdf
from nerfgrad.scene import default_scenes_dir, load_scene
from nerfgrad.table import nodes

BATCH = 65_536
BOX_SHAPE = (64, 64, 32)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.table", description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=None, help="scenes directory [default: the repository's scenes/]")
    ap.add_argument("--scene", default="floor", help="a scene with a distance table (nerfgrad table NAME)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads [default 2]")
    ap.add_argument("--seconds", type=float, default=1.0, help="time each measurement at least this long")
    ap.add_argument("--no-rest", action="store_true", help="skip the served box (no server started)")
    add_json_option(ap)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    scenes = a.scenes or default_scenes_dir()
    scene = load_scene(scenes, a.scene)
    if scene.table is None:
        print(f"bench.table: scene {a.scene} has no table: run `nerfgrad table {a.scene}` first", file=sys.stderr)
        return 2
    engine = Engine(scene)
    engine.warm_up()
    lo, hi = np.array(scene.bounds.lo), np.array(scene.bounds.hi)
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(lo, hi, (BATCH, 3)).astype(np.float32))
    peer = VoxelEsdf(rng.uniform(0, 0.4, (scene.table.resolution,) * 3).astype(np.float32), float(lo[0]), float(hi[0]))

    def best(fn) -> float:  # noqa: ANN001
        return float(time_calls(fn, min_calls=3, seconds=a.seconds, warmup=1).min())

    method = scene.distance.method
    t_head = best(lambda: engine.gradient(x, method))
    t_table = best(lambda: engine.gradient(x, "table"))
    xn = x.numpy()
    t_peer = best(lambda: peer(xn))
    centre = (lo + hi) / 2
    box_lo, box_hi = centre - np.array([0.5, 0.5, 0.25]), centre + np.array([0.5, 0.5, 0.25])
    box = nodes(tuple(box_lo), tuple(box_hi), BOX_SHAPE)
    box_t = torch.from_numpy(box)
    t_box_table = best(lambda: engine.esdf(box_t, "table"))
    t_box_peer = best(lambda: peer(box)[0])
    out = {
        "scene": a.scene, "threads": a.threads, "batch": BATCH, "table_resolution": scene.table.resolution,
        "points_per_s": {"head_gradient": BATCH / t_head, "table_gradient": BATCH / t_table,
                         "dense_grid_peer": BATCH / t_peer},
        "ratios": {"table_vs_peer": t_peer / t_table, "table_vs_head": t_head / t_table},
        "box": {"shape": list(BOX_SHAPE), "nodes": len(box), "table_ms": 1e3 * t_box_table,
                "peer_ms": 1e3 * t_box_peer, "table_over_peer_time": t_box_table / t_box_peer},
        "memory_bytes": scene.table.nbytes,
        "machine": machine_line(),
    }
    if not a.no_rest:
        out["box"].update(_served_box(scenes, a.scene, box_lo, box_hi, a.seconds))
    print(f"batch {BATCH}: head {BATCH / t_head / 1e6:.3f} M/s, table {BATCH / t_table / 1e6:.2f} M/s, "
          f"peer {BATCH / t_peer / 1e6:.2f} M/s: table {t_peer / t_table:.2f}x the peer, {t_head / t_table:.0f}x the head")
    print(f"box {BOX_SHAPE}: table {1e3 * t_box_table:.1f} ms, peer {1e3 * t_box_peer:.1f} ms "
          f"({t_box_table / t_box_peer:.2f}x the peer's time)"
          + (f"; served over REST {out['box']['rest_ms']:.1f} ms" if "rest_ms" in out["box"] else ""))
    print(f"memory: {scene.table.nbytes / 2**20:.1f} MiB; {machine_line()}")
    if a.json:
        write_json(a.json, out, "bench.table", argv)
    return 0


def _served_box(scenes, scene: str, lo: np.ndarray, hi: np.ndarray, seconds: float) -> dict:  # noqa: ANN001
    """The same box through POST /scenes/{scene}/esdf/box on a live server (float32 answer)."""
    import httpx

    from nerfgrad.serving.batching import BatchConfig
    from tools.testing import LiveServer

    body = {"lo": lo.tolist(), "hi": hi.tolist(), "shape": list(BOX_SHAPE)}
    with LiveServer(scenes, batch=BatchConfig(threads=torch.get_num_threads(), max_wait_us=0)) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60) as c:
        def call() -> None:
            r = c.post(f"/scenes/{scene}/esdf/box", json=body, headers={"accept": "application/octet-stream"})
            r.raise_for_status()

        t = float(time_calls(call, min_calls=5, seconds=seconds, warmup=2).min())
    return {"rest_ms": 1e3 * t}


if __name__ == "__main__":
    sys.exit(main())
