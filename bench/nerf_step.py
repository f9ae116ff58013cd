"""CPU seconds of one NeRF training step at a run's checkpoint, with its refined occupancy grid
and with the full box (the grid before any pruning), by part, on one thread (issue 38's speed
target: what a refinement buys on a real-size capture, and what a step spends where).

    .venv/bin/python -m bench.nerf_step RUN_DIR [--steps 3]

RUN_DIR is a `nerf train` run dir or a build's `<work>/nerf-run` (its ckpt.pt and config). The
same ray batches are drawn for both grids; the loss is the trainer's (photometric on random
backgrounds, total variation, distortion) and the light grid is noted as the trainer does. Read
the checkpoint only: nothing is written. A step's parts: render (density, compositing, colour),
backward, Adam, the light grid; and the share of the rays' samples that fall in kept cells, which
is what render and backward scale with.
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.nerf_step")
    ap.add_argument("run_dir")
    ap.add_argument("--steps", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(1)
    from nerfgrad.pipeline.nerf.datasets import background_plan, read_dataset
    from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig, distortion, render_rays
    from nerfgrad.pipeline.nerf.train import TrainConfig, checkpoint_model, checkpoint_outer, make_optimizer, note_seen

    ck = torch.load(f"{a.run_dir}/ckpt.pt", weights_only=False, map_location="cpu")
    cfg = TrainConfig.from_dict(ck["config"])
    ds = read_dataset(cfg.data, cfg.resolution, ("train",), box=cfg.box)
    outer = checkpoint_outer(ck)  # the run's model had an outer volume
    plan = background_plan(ds.train.alpha is not None, cfg.background, outer=outer)
    o, d = ds.train.rays()
    o, d, tgt = o.reshape(-1, 3), d.reshape(-1, 3), ds.train.rgb.reshape(-1, 3)
    near = ds.near_far[0] if cfg.near is None else cfg.near
    rc = RenderConfig(near=near, far=ds.near_far[1], samples=cfg.ray_samples, background=plan.render)
    lo, hi = torch.tensor(ds.box.lo, dtype=torch.float32), torch.tensor(ds.box.hi, dtype=torch.float32)
    refined = OccupancyGrid(ck["grid"], lo, hi)
    gen = torch.Generator().manual_seed(1)
    batches = [torch.randint(o.shape[0], (cfg.batch_rays,), generator=gen) for _ in range(a.steps)]
    rows = {"step": ck["step"], "kept_share_of_box": round(float(ck["grid"].float().mean()), 4), "outer": outer}
    for name, grid in (("refined", refined), ("full", OccupancyGrid(torch.ones_like(ck["grid"]), lo, hi))):
        model = checkpoint_model(ck, cfg, ds.box.lo, ds.box.hi)
        opt = make_optimizer(model, cfg)
        seen = torch.zeros(grid.occupied.shape)
        t = dict.fromkeys(("render", "backward", "adam", "light"), 0.0)
        live = 0.0
        g2 = torch.Generator().manual_seed(2)
        for idx in batches:
            bg = torch.rand(idx.numel(), 3, generator=g2)
            c = time.process_time()
            out = render_rays(model, grid, o[idx], d[idx], rc, perturb=True, background=bg)
            t["render"] += time.process_time() - c
            loss = (((out["rgb"] - tgt[idx]) ** 2).mean() + cfg.tv_weight * model.total_variation()
                    + cfg.distortion_weight * distortion(out["weights"], out["t"], out["delta"]).mean())
            c = time.process_time()
            note_seen(seen, grid, o[idx], d[idx], out)
            t["light"] += time.process_time() - c
            c = time.process_time()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            t["backward"] += time.process_time() - c
            c = time.process_time()
            opt.step()
            t["adam"] += time.process_time() - c
            x = o[idx][:, None] + d[idx][:, None] * out["t"][..., None]
            live += float(grid.lookup(x).float().mean())
        rows[name] = {**{k: round(v / a.steps, 3) for k, v in t.items()},
                      "total": round(sum(t.values()) / a.steps, 3),
                      "samples_in_kept_cells": round(live / a.steps, 3)}
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
