"""Where a NeRF put its matter, against an environment's exact geometry; and a NeRF started from it.

    python -m tools.synth depth NERF_DIR --data DIR [--views 8]
    python -m tools.synth seed-truth --data DIR --run-dir RUN [nerf train flags]; nerfgrad nerf train --data DIR --run-dir RUN [the same flags]

Why: PSNR cannot tell a room from a haze painted in front of each camera (docs/training.md, "The
room scene"). Along each pixel's ray, the depth where the NeRF's transmittance first falls below
one half, against the depth of the mesh's first hit, can: it is the test that found the inside-out
failure, and the one any fix has to pass.

``seed-truth`` writes a step-0 trainer checkpoint whose density table is the true geometry
(opaque inside the shapes, clear outside) and whose colours are untrained; ``nerf train`` resumes
from it. Why: it separates "the representation and its rays cannot hold this scene" from "the
optimiser does not find it": a NeRF that keeps the truth and renders its test views well from
there has a sound pipeline and a wrong basin.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from nerfgrad.pipeline.nerf.artifact import load_nerf
from nerfgrad.pipeline.nerf.data import load_split
from nerfgrad.pipeline.nerf.render import render_rays
from nerfgrad.pipeline.nerf.stereo import CLEAR_RAW, OPAQUE_RAW  # the table's opaque and clear values, one definition
from nerfgrad.groundtruth import AnalyticTruth

#: points farther than this from every shape (world units) count as free space in the density figures
FREE = 0.15
#: points within this of a surface count as at it
AT_SURFACE = 0.02


def _mean(values: list[float]) -> float:
    """Mean over the views where the figure exists; NaN where no ray of any view turned opaque."""
    v = np.asarray(values)
    return float(v[~np.isnan(v)].mean()) if (~np.isnan(v)).any() else math.nan


def _environment(data: Path) -> dict:
    return json.loads((data / "environment.json").read_text())


def mesh_depth(rays: RayMeshIntersector, o: torch.Tensor, d: torch.Tensor) -> np.ndarray:
    """Distance (world units) along each ray (o, d: (N, 3), d unit) to the mesh's first hit; NaN where none."""
    oo, dd = o.double().numpy(), d.double().numpy()
    _, ray, loc = rays.intersects_id(oo, dd, multiple_hits=False, return_locations=True)
    true = np.full(oo.shape[0], np.nan)
    true[ray] = np.linalg.norm(loc - oo[ray], axis=1)
    return true


def depth_report(nerf_dir: Path, data: Path, views: int = 8, threads: int = 2) -> dict:
    """Per split (train, test; the first ``views`` of each): PSNR, the median |NeRF depth - mesh
    depth| (world units) averaged over views, the median ratio of the two, the share of rays that
    never turn opaque, and the density's median in free space and at the surfaces."""
    torch.set_num_threads(threads)
    model, grid, rcfg, meta = load_nerf(nerf_dir)
    res = int(meta.get("training", {}).get("config", {}).get("resolution", 100))
    rays = RayMeshIntersector(trimesh.load(data / "mesh.ply", force="mesh"))
    out: dict = {"nerf": str(nerf_dir), "data": str(data), "resolution": res}
    for split in ("train", "test"):
        v = load_split(data, split, res, limit=views)
        o, d = v.rays()
        psnr, err, ratio, miss = [], [], [], []
        for i in range(o.shape[0]):
            oo, dd = o[i].reshape(-1, 3), d[i].reshape(-1, 3)
            with torch.no_grad():
                r = render_rays(model, grid, oo, dd, rcfg, perturb=False)
            psnr.append(-10 * math.log10(max(float(((r["rgb"].clamp(0, 1) - v.rgb[i].reshape(-1, 3)) ** 2).mean()), 1e-12)))
            true = mesh_depth(rays, oo, dd)
            trans = r["transmittance"]
            first = (trans < 0.5).float().argmax(-1)
            got = r["t"].gather(1, first[:, None])[:, 0].double().numpy()
            never = (trans[:, -1] >= 0.5).numpy()
            got[never] = np.nan
            ok = ~np.isnan(true) & ~np.isnan(got)
            err.append(float(np.median(np.abs(got[ok] - true[ok]))) if ok.any() else math.nan)
            ratio.append(float(np.median(got[ok] / true[ok])) if ok.any() else math.nan)
            miss.append(float(never.mean()))
        out[split] = {"views": len(psnr), "psnr_db": float(np.mean(psnr)), "depth_error": _mean(err),
                      "depth_ratio": _mean(ratio), "never_opaque": float(np.mean(miss))}
    env = _environment(data)
    truth = AnalyticTruth.from_environment(data / "environment.json")
    lo, hi = (env["look_region"] if env.get("look_region") else (grid.lo.tolist(), grid.hi.tolist()))
    p = np.random.default_rng(0).uniform(lo, hi, (50_000, 3))
    sd = truth.signed_distance(p)
    with torch.no_grad():
        sigma = model.density(torch.tensor(p, dtype=torch.float32)).numpy()
    out["density_free_median"] = float(np.median(sigma[sd > FREE]))
    out["density_surface_median"] = float(np.median(sigma[np.abs(sd) < AT_SURFACE]))
    return out


def print_report(r: dict) -> None:
    for split in ("train", "test"):
        s = r[split]
        print(f"{split}: {s['views']} views, PSNR {s['psnr_db']:.2f} dB, median |depth - mesh depth| "
              f"{s['depth_error']:.3f} (depth / mesh depth {s['depth_ratio']:.2f}), never opaque {s['never_opaque']:.1%}")
    print(f"density per world unit, median: {r['density_free_median']:.2f} in free space (> {FREE} from any shape), "
          f"{r['density_surface_median']:.2f} within {AT_SURFACE} of a surface")


def seed_truth(argv: list[str]) -> Path:
    """Write ``RUN/ckpt.pt`` at step 0 with the true geometry in the density table; see the module docstring."""
    from nerfgrad.pipeline.nerf.datasets import read_dataset
    from nerfgrad.pipeline.nerf.grid import GridNeRF
    from nerfgrad.pipeline.nerf.train import TrainConfig, make_model, make_optimizer
    from nerfgrad.settings import Table

    table = Table.of(TrainConfig, env_prefix=None)
    ap = argparse.ArgumentParser(prog="python -m tools.synth seed-truth", description=seed_truth.__doc__)
    table.add_to(ap)
    cfg, _ = table.parse_args(ap, argv)
    if cfg.model != "grid":
        raise SystemExit("seed-truth: only the grid model has a density table to seed (--model grid)")
    ds = read_dataset(cfg.data, cfg.resolution, ("train",), box=cfg.box)
    torch.manual_seed(cfg.seed)  # what train() does before it builds the model
    model = make_model(cfg, ds.box.lo, ds.box.hi, outer=cfg.outer_on(ds.train.alpha is not None))  # as train() makes it
    assert isinstance(model, GridNeRF)
    n = model.density_res
    axes = [np.linspace(float(a), float(b), n) for a, b in zip(ds.box.lo, ds.box.hi)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = AnalyticTruth.from_environment(Path(cfg.data) / "environment.json").signed_distance(nodes) < 0
    with torch.no_grad():
        model.density_grid.copy_(torch.tensor(np.where(inside, OPAQUE_RAW, CLEAR_RAW) - model.shift,
                                              dtype=torch.float32)[:, None])
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.save({"model": model.state_dict(), "optim": make_optimizer(model, cfg).state_dict(), "step": 0,
                "elapsed_s": 0.0, "rng": gen.get_state(), "torch_rng": torch.get_rng_state(), "config": asdict(cfg)},
               run / "ckpt.pt")
    print(f"wrote {run / 'ckpt.pt'}: step 0, {int(inside.sum())} of {n ** 3} density nodes inside the shapes; "
          f"now run nerfgrad nerf train with the same flags")
    return run / "ckpt.pt"


def main_depth(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.synth depth", description=depth_report.__doc__)
    ap.add_argument("nerf", type=Path, metavar="NERF_DIR", help="an exported NeRF (nerf train --export)")
    ap.add_argument("--data", type=Path, required=True, metavar="DIR", help="the environment's data set (tools.synth)")
    ap.add_argument("--views", type=int, default=8, help="views per split [default 8]")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures here")
    a = ap.parse_args(argv)
    r = depth_report(a.nerf, a.data, a.views)
    print_report(r)
    if a.json:
        a.json.write_text(json.dumps(r, indent=2) + "\n")
    return 0
