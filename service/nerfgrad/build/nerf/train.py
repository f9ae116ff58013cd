"""CPU NeRF trainer: random ray batches over all training views, Adam with exponential decay,
resumable checkpoints that carry their config.

The trainer's own checkpoint (``ckpt.pt``) is a torch pickle that only this trainer reads; what
is shipped is exported with :func:`nerfgrad.build.nerf.artifact.save_nerf` (safetensors + JSON).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from nerfgrad.build.nerf.artifact import save_nerf
from nerfgrad.build.nerf.data import DATASET_SOURCE, check_dataset, data_setting
from nerfgrad.build.nerf.datasets import exit_on_dataset_error, read_dataset
from nerfgrad.build.nerf.render import OccupancyGrid, RenderConfig, render_rays, visual_hull
from nerfgrad.model.nerf import NeRF, NerfConfig
from nerfgrad.settings import Table, setting


@dataclass
class TrainConfig:
    """Every knob of one NeRF training run; each field is a ``nerfgrad nerf train`` flag."""

    data: str = data_setting()
    run_dir: str = setting("runs/lego-nerf", metavar="DIR",
                           help="checkpoints, config.json and summary.json; a rerun with the same dir resumes")
    resolution: int = setting(100, unit="px", help="training images are area-downsampled to this many pixels square")
    steps: int = setting(4000, help="optimiser steps in all (a resumed run continues to this many)")
    batch_rays: int = setting(4096, unit="rays", help="rays per step, drawn from every training view")
    lr: float = setting(5e-4, help="Adam learning rate at step 0")
    lr_final: float = setting(5e-5, help="learning rate at the last step (exponential decay from --lr)")
    seed: int = setting(0, help="seed of the network init and the ray draws")
    width: int = setting(128, help="units per layer of the NeRF MLP (the NeRF paper's: 256)")
    depth: int = setting(8, help="layers of the NeRF trunk (the position MLP)")
    samples: int = setting(128, help="stratified samples per ray over its segment inside the grid box")
    grid_res: int = setting(128, unit="cells", help="occupancy grid resolution per axis")
    box: float = setting(1.5, unit="world units",
                         help="the grid and sampling box is [-box, box]^3; the cameras look at it")
    grid_update_every: int = setting(500, unit="steps",
                                     help="refine the grid from the network's own density this often "
                                          "(after the first update step)")
    grid_update_start: int = setting(1000, unit="steps", help="the first grid refinement's step")
    grid_sigma_min: float = setting(0.5, help="cells whose sampled density never reaches this are skipped "
                                              "(alpha ~1.5% per sample)")
    checkpoint_every_s: float = setting(180.0, unit="s", help="wall time between checkpoints")
    threads: int = setting(2, help="torch threads")

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        return TrainConfig(**{k: v for k, v in d.items() if k in TrainConfig.__dataclass_fields__})


def _hitting_rays(grid: OccupancyGrid, o: torch.Tensor, d: torch.Tensor, cfg: RenderConfig, chunk: int = 32768) -> torch.Tensor:
    """Indices of rays that cross at least one occupied cell; the rest always render white."""
    from nerfgrad.build.nerf.render import ray_box

    keep = []
    for i in range(0, o.shape[0], chunk):
        oo, dd = o[i:i + chunk], d[i:i + chunk]
        tn, tf = ray_box(oo, dd, grid.lo, grid.hi)
        tn, tf = tn.clamp(min=cfg.near), tf.clamp(max=cfg.far)
        u = (torch.arange(cfg.samples * 2, dtype=torch.float32) + 0.5) / (cfg.samples * 2)
        x = oo[:, None] + dd[:, None] * (tn[:, None] + (tf - tn)[:, None] * u)[..., None]
        keep.append((grid.lookup(x).any(-1) & (tf > tn)).nonzero().squeeze(-1) + i)
    return torch.cat(keep)


@torch.no_grad()
def refine_grid(model: NeRF, hull: OccupancyGrid, sigma_min: float, gen: torch.Generator, jitters: int = 2,
                chunk: int = 65536) -> OccupancyGrid:
    """Keep the hull cells where the network's density reaches sigma_min at a jittered point, dilated by one cell.

    The density is re-read from the network every time, so a cell pruned early can come back at
    a boundary through the dilation; the result never leaves the visual hull.
    """
    cells = hull.occupied.nonzero()
    size = (hull.hi - hull.lo) / hull.res
    best = torch.zeros(cells.shape[0])
    for _ in range(jitters):
        x = hull.lo + (cells.float() + torch.rand(cells.shape, generator=gen)) * size
        for i in range(0, x.shape[0], chunk):
            best[i:i + chunk] = torch.maximum(best[i:i + chunk], torch.relu(model.density(x[i:i + chunk])))
    occ = torch.zeros_like(hull.occupied)
    keep = cells[best >= sigma_min]
    occ[keep[:, 0], keep[:, 1], keep[:, 2]] = True
    grown = OccupancyGrid(occ, hull.lo, hull.hi).dilate(1)
    grown.occupied &= hull.occupied
    return grown


def train(cfg: TrainConfig, export_dir: str | None = None) -> dict:
    torch.set_num_threads(cfg.threads)
    # first, so that bad data leaves no run dir behind; the box is the trainer's --box cube, checked against the cameras
    views = read_dataset(cfg.data, cfg.resolution, ("train",), box=cfg.box).train
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    ckpt_path = run / "ckpt.pt"
    torch.manual_seed(cfg.seed)
    h, w = views.hw
    rcfg = RenderConfig(samples=cfg.samples)
    if views.alpha is not None and views.shared_pinhole:
        hull = visual_hull(views.alpha, views.c2w, views.focal, res=cfg.grid_res, lo=-cfg.box, hi=cfg.box)
    else:  # no masks, or per-frame intrinsics the hull does not take: the whole box is live until refined
        hull = OccupancyGrid.full(-cfg.box, cfg.box, res=cfg.grid_res)
        print(f"[nerf] no visual hull ({'no alpha in the images' if views.alpha is None else 'not one centred pinhole camera'}): "
              "the occupancy grid starts full", flush=True)
    grid = hull
    o, d = views.rays()
    o, d, target = o.reshape(-1, 3), d.reshape(-1, 3), views.rgb.reshape(-1, 3)
    hit = _hitting_rays(grid, o, d, rcfg)
    print(f"[nerf] {len(views.names)} views at {w}x{h}; occupancy grid {grid.res}^3 keeps "
          f"{grid.occupied.float().mean().item():.1%} of the box; {hit.numel()} of {o.shape[0]} rays cross it", flush=True)

    model = NeRF(NerfConfig(depth=cfg.depth, width=cfg.width))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, elapsed = 0, 0.0
    gen = torch.Generator().manual_seed(cfg.seed)
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False)
        if ck["config"] != asdict(cfg):
            print(f"[nerf] note: resuming with a config that differs from the checkpoint's", flush=True)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        step, elapsed = ck["step"], ck.get("elapsed_s", 0.0)
        gen.set_state(ck["rng"])
        if "grid" in ck:
            grid = OccupancyGrid(ck["grid"], hull.lo, hull.hi)
        torch.set_rng_state(ck["torch_rng"])
        print(f"[nerf] resumed from {ckpt_path} at step {step}", flush=True)

    def save_ckpt() -> None:
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optim": opt.state_dict(), "step": step, "elapsed_s": elapsed,
                    "rng": gen.get_state(), "grid": grid.occupied, "torch_rng": torch.get_rng_state(), "config": asdict(cfg)}, tmp)
        tmp.replace(ckpt_path)
        (run / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")

    last_save = time.time()
    t_start = time.time() - elapsed
    bar = tqdm(total=cfg.steps, initial=step, desc="nerf", mininterval=15, dynamic_ncols=False, ncols=100)
    ema = None
    while step < cfg.steps:
        lr = cfg.lr * (cfg.lr_final / cfg.lr) ** (step / cfg.steps)
        for g_ in opt.param_groups:
            g_["lr"] = lr
        idx = hit[torch.randint(hit.numel(), (cfg.batch_rays,), generator=gen)]
        out = render_rays(model, grid, o[idx], d[idx], rcfg, perturb=True)
        loss = torch.mean((out["rgb"] - target[idx]) ** 2)
        opt.zero_grad(set_to_none=True)
        if loss.requires_grad:  # False only if no sampled point fell in an occupied cell
            loss.backward()
            opt.step()
        step += 1
        if step >= cfg.grid_update_start and (step - cfg.grid_update_start) % cfg.grid_update_every == 0:
            grid = refine_grid(model, hull, cfg.grid_sigma_min, gen)
            tqdm.write(f"[nerf] step {step}: grid refined to {grid.occupied.float().mean().item():.2%} of the box")
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        bar.set_postfix(loss=f"{ema:.5f}", psnr=f"{-10 * math.log10(ema):.2f}", lr=f"{lr:.1e}", refresh=False)
        bar.update(1)
        elapsed = time.time() - t_start
        if time.time() - last_save > cfg.checkpoint_every_s or step == cfg.steps:
            save_ckpt()
            last_save = time.time()
    bar.close()
    summary = {"steps": step, "wall_s": round(elapsed, 1), "final_train_loss_ema": ema,
               "final_train_psnr_ema_db": -10 * math.log10(ema) if ema else None,
               "hitting_rays": int(hit.numel()), "grid_fill": float(grid.occupied.float().mean())}
    (run / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if export_dir:
        save_nerf(export_dir, model.eval(), grid, rcfg,
                  extra={"training": {"config": asdict(cfg), "summary": summary},
                         "provenance": {"data": "NeRF-synthetic lego (Heinzelnisse, CC-BY-NC)",
                                        "method": "vanilla NeRF, visual-hull occupancy grid, CPU"}})
    return summary


def main_train(argv: list[str] | None = None) -> None:
    """`nerfgrad nerf train`: every TrainConfig field is a flag; rerunning resumes from --run-dir."""
    import argparse

    table = Table.of(TrainConfig, env_prefix=None)
    ap = argparse.ArgumentParser(prog="nerfgrad nerf train", description=main_train.__doc__,
                                 epilog=f"The data: {DATASET_SOURCE}.")
    table.add_to(ap)
    ap.add_argument("--export", default=None, metavar="DIR",
                    help="write the trained NeRF artifact here (e.g. scenes/lego/nerf) [default: no export]")
    cfg, rest = table.parse_args(ap, argv)
    with exit_on_dataset_error(ap.prog):  # bad data: one line naming the file and field, exit status 2
        check_dataset(cfg.data, "train")
        summary = train(cfg, export_dir=rest.export)
    print(json.dumps(summary, indent=2))
