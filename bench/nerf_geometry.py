"""Where a NeRF put its matter, against a capture's exact shapes: the NeRF stage's geometry before
any bake (issue 38; decision 0020's figures).

    .venv/bin/python -m bench.nerf_geometry NERF --truth ENVIRONMENT.json [--data DIR]

NERF is a NeRF artifact dir (a build's ``<work>/nerf``) or a trainer's run dir (``<work>/nerf-run``,
its ckpt.pt: a build still training). ``--truth`` is the environment.json that `tools.synth`
writes beside a capture (exact signed distances, positive outside). Printed, as one JSON line:

- the share of the box the occupancy grid keeps, of the true surface band (inside matter, within
  0.05 of its surface), of free space (more than 0.1 from any matter) and of deep inside matter;
- the share of each whose density is above 0.5, 2 and 5 per world unit, and their median density
  (the start's fog is 1: a median there is space the rays never changed);
- with ``--data``, over 4,000 training rays: the box's share of the ray's opacity, for rays whose
  exact first hit is inside the box and for those whose hit is beyond it (with an outer volume,
  what the box explains of each), rendered by the current renderer;
- with ``--data`` of a capture with a COLMAP sparse model: the mean optical depth inside the box of
  its sight lines (camera to observed point, stopping two density cells short), for the held-out
  fifth the self-check judges by and for the rest the free-space loss trains on, and the median
  density on each (:mod:`nerfgrad.pipeline.nerf.free_space`).

Random points are drawn with a fixed seed, so two artifacts are compared on the same points.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

BAND, FREE = 0.05, 0.1


def _load(path: Path):
    """(model, occupancy grid) of an artifact dir or a run dir's checkpoint."""
    from nerfgrad.pipeline.nerf.artifact import load_nerf
    from nerfgrad.pipeline.nerf.datasets import read_dataset
    from nerfgrad.pipeline.nerf.render import OccupancyGrid
    from nerfgrad.pipeline.nerf.train import TrainConfig, checkpoint_model

    if (path / "ckpt.pt").is_file():
        ck = torch.load(path / "ckpt.pt", weights_only=False, map_location="cpu")
        cfg = TrainConfig.from_dict(ck["config"])
        box = read_dataset(cfg.data, cfg.resolution, ("train",), box=cfg.box).box
        model = checkpoint_model(ck, cfg, box.lo, box.hi)
        lo, hi = torch.tensor(box.lo, dtype=torch.float32), torch.tensor(box.hi, dtype=torch.float32)
        return model.eval(), OccupancyGrid(ck["grid"], lo, hi), None, int(ck["step"])
    model, grid, rcfg, _ = load_nerf(path)
    return model, grid, rcfg, None


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.nerf_geometry")
    ap.add_argument("nerf")
    ap.add_argument("--truth", required=True)
    ap.add_argument("--data", default=None, help="the capture: adds the training rays' figures")
    ap.add_argument("--points", type=int, default=300_000)
    a = ap.parse_args()
    torch.set_num_threads(1)
    from nerfgrad.groundtruth import AnalyticTruth

    model, grid, rcfg, step = _load(Path(a.nerf))
    truth = AnalyticTruth.from_environment(a.truth)
    lo, hi = grid.lo.numpy().astype(np.float64), grid.hi.numpy().astype(np.float64)
    x = lo + np.random.default_rng(0).random((a.points, 3)) * (hi - lo)
    xt = torch.tensor(x, dtype=torch.float32)
    with torch.no_grad():
        sigma = model.density(xt).numpy()
    kept = grid.lookup(xt).numpy()
    sd = truth.signed_distance(x)
    parts = {"surface_band": (sd < 0) & (sd > -BAND), "free": sd > FREE, "deep_inside": sd < -FREE}
    row: dict = {"nerf": a.nerf, "step": step, "outer": getattr(model, "outer", None) is not None,
                 "grid_kept_box": round(float(kept.mean()), 4)}
    for name, m in parts.items():
        live = np.where(kept[m], sigma[m], 0.0)  # what the renderer reads: zero where the grid skips
        row[name] = {"grid_kept": round(float(kept[m].mean()), 4),
                     **{f"density>{c:g}": round(float((live > c).mean()), 4) for c in (0.5, 2.0, 5.0)},
                     "median_density": round(float(np.median(sigma[m])), 3)}
    if a.data:
        row["rays"] = _rays(model, grid, rcfg, a.data, truth)
        row["sight_lines"] = sight_line_depth(model, a.data, lo, hi)
    print(json.dumps(row))


def sight_line_depth(model, data: str, lo: np.ndarray, hi: np.ndarray, samples: int = 100_000) -> dict | None:
    """The optical depth of the capture's sight lines inside the box, held-out and training shares
    (None where the data has no sparse model)."""
    from nerfgrad.pipeline.nerf.free_space import SightLines

    cell = float(np.min(hi - lo)) / (model.density_res - 1)
    out = {}
    for name, held in (("held_out", True), ("training", False)):
        lines = SightLines.from_capture(data, tuple(lo), tuple(hi), cell, held=held)
        if lines is None:
            return None
        with torch.no_grad():
            s = model.density(lines.sample(samples, torch.Generator().manual_seed(0)))
        out[name] = {"lines_in_box": len(lines), "optical_depth": round(lines.mean_span * float(s.mean()), 3),
                     "median_density": round(float(s.median()), 3), "density>2": round(float((s > 2).float().mean()), 4)}
    return out


def _rays(model, grid, rcfg, data: str, truth) -> dict:
    from nerfgrad.pipeline.nerf.datasets import read_dataset
    from nerfgrad.pipeline.nerf.render import RenderConfig, render_rays

    ds = read_dataset(data, 100, ("train",))
    if rcfg is None:
        rcfg = RenderConfig(near=ds.near_far[0], far=ds.near_far[1], samples=256, background=0.5)
    o, d = ds.train.rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    idx = torch.randint(o.shape[0], (4000,), generator=torch.Generator().manual_seed(0))
    o, d = o[idx], d[idx]
    on, dn = o.numpy().astype(np.float64), d.numpy().astype(np.float64)
    t = np.zeros(len(on))
    for _ in range(300):  # sphere tracing the exact shapes to each ray's first hit
        t += np.maximum(truth.signed_distance(on + dn * t[:, None]), 1e-4)
    hit = on + dn * t[:, None]
    inside = ((hit >= grid.lo.numpy()) & (hit <= grid.hi.numpy())).all(1)
    with torch.no_grad():
        out = render_rays(model, grid, o, d, rcfg, perturb=False)
    box = out.get("acc_box", out["acc"]).numpy()
    acc = out["acc"].numpy()
    return {"rays": int(len(on)), "hit_in_box": int(inside.sum()),
            "box_opacity_hit_in_box": round(float(box[inside].mean()), 4),
            "box_opacity_hit_beyond": round(float(box[~inside].mean()), 4) if (~inside).any() else None,
            "ray_opacity": round(float(acc.mean()), 4)}


if __name__ == "__main__":
    main()
