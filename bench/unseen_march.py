"""The unseen rule's camera march: seconds a camera, leaping over empty space by a distance
transform against the cell-by-cell march, on the same occupancy and cameras (issue 39).

    .venv/bin/python -m bench.unseen_march [--env room] [--res 256] [--cameras 8]

The occupancy is tools.synth's environment voxelised from its exact shapes (cells whose centre is
inside a shape) over the box a build of it serves ([-1.5, 1.5]^3, as the splat's percentile box
rounds to on the room), the cameras are the first ``--cameras`` of the training rig
``tools.synth splat`` writes beside the PLY, at a ray per cell across a 400 x 400 frame as the
build's unseen rule. Prints wall seconds a camera for each march on one torch thread (as the
build runs it), their ratio, the distance transform's one-off cost, and whether the two marches saw
the same cells (they must: the leap only skips samples it proves free).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from bench.harness import add_json_option, machine_line, write_json


def occupancy(env_name: str, res: int, lo: float, hi: float) -> np.ndarray:
    from tools.synth.environments import ENVIRONMENTS
    from tools.synth.primitives import truth_of

    env = ENVIRONMENTS[env_name](0)
    exact = truth_of(list(env.primitives))
    c = lo + (np.arange(res) + 0.5) * (hi - lo) / res
    occ = np.empty((res, res, res), dtype=bool)
    yz = np.stack(np.meshgrid(c, c, indexing="ij"), -1).reshape(-1, 2)
    for i, x in enumerate(c):  # a slab at a time: 65,536 points, not 16.8 M at once
        occ[i] = (exact.signed_distance(np.column_stack([np.full(len(yz), x), yz])) <= 0).reshape(res, res)
    return occ


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="room", choices=("floor", "room", "box_room"))
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--cameras", type=int, default=8)
    add_json_option(ap)
    a = ap.parse_args(argv)
    from nerfgrad.pipeline.bake import observed_cells
    from tools.synth.environments import ENVIRONMENTS
    from tools.synth.render import camera_rig

    torch.set_num_threads(1)
    lo, hi, frame = -1.5, 1.5, 400
    env = ENVIRONMENTS[a.env](0)
    occ = occupancy(a.env, a.res, lo, hi)
    c2w = np.stack(camera_rig(env, a.cameras, np.random.default_rng(env.seed + 1000)))
    f = 0.5 * frame / np.tan(0.5 * env.camera_angle_x)
    s = a.res / frame
    k = torch.tensor([[f * s, f * s, 0.5 * frame * s, 0.5 * frame * s]], dtype=torch.float64)
    n = int(round(frame * s))

    t = time.perf_counter()
    march = observed_cells(occ, lo, hi, c2w, k, n, n, accelerate=False)
    t_march = time.perf_counter() - t
    t = time.perf_counter()
    observed_cells(occ, lo, hi, c2w[:0], k, n, n)  # no camera: the distance transform and set-up alone
    t_setup = time.perf_counter() - t
    t = time.perf_counter()
    leap = observed_cells(occ, lo, hi, c2w, k, n, n)
    t_leap = time.perf_counter() - t
    out = {"env": a.env, "res": a.res, "cameras": a.cameras, "rays_per_camera": n * n,
           "occupied_share": round(float(occ.mean()), 4), "seen_share_of_free": round(float(leap.sum() / (~occ).sum()), 4),
           "march_s_per_camera": round(t_march / a.cameras, 3), "leap_s_per_camera": round((t_leap - t_setup) / a.cameras, 3),
           "leap_setup_s": round(t_setup, 2), "ratio_march_over_leap_whole": round(t_march / t_leap, 2),
           "same_cells": bool((leap == march).all())}
    print(json.dumps(out, indent=2))
    print(machine_line())
    if a.json:
        write_json(a.json, out, "bench.unseen_march", argv)
    return 0 if out["same_cells"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
