"""The NeRF stage's occupancy-grid schedule on a capture without masks: seconds a step, and the
share of the box the grid keeps, for the build's schedule against another (issue 38).

    .venv/bin/python -m bench.grid_refine [--steps 200] [--schedules 50:50:0:0.5,50:50]

Renders tools.synth's blocks scene (a floor, boxes, spheres) at 48 px, drops the alpha (a phone
capture has no masks, so the grid starts full), trains the grid NeRF twice on one thread with the
same seed, and prints per schedule the wall and CPU time of the whole run and of its last quarter
(after the refinements; the run is stopped at three quarters and resumed from its checkpoint, so
the learning rate decays over the three quarters first), and the grid's share of the box after each
refinement. CPU seconds a step are the figure to compare on a machine shared with other work. Small on purpose: a
figure in a minute on the 2-core machine, not the chairs capture's 82 minutes.
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from contextlib import redirect_stdout
from dataclasses import replace
from io import StringIO
from pathlib import Path

import numpy as np
from PIL import Image


def capture(root: Path, size: int, views: int) -> Path:
    from tools.synth.environments import Environment
    from tools.synth.primitives import Box, Sphere
    from tools.synth.render import write_dataset

    blocks = Environment("blocks", (Box("floor", (0.5, 0.45, 0.4), (-1.0, -1.0, -0.8), (1.0, 1.0, -0.7)),
                                    Box("crate", (0.7, 0.3, 0.2), (-0.6, -0.5, -0.7), (-0.1, 0.0, -0.2)),
                                    Box("pillar", (0.3, 0.4, 0.7), (0.3, 0.3, -0.7), (0.5, 0.5, 0.4)),
                                    Sphere("ball", (0.9, 0.8, 0.2), (0.3, -0.4, -0.4), 0.3),
                                    Sphere("lamp", (0.2, 0.7, 0.4), (-0.4, 0.5, 0.3), 0.2)), (0.0, 0.0, -0.2), 0)
    write_dataset(blocks, root, size=size, views={"train": views, "val": 2, "test": 2}, progress=False)
    for p in root.rglob("*.png"):  # no alpha: composited on mid grey, as a camera sees a background
        im = np.asarray(Image.open(p).convert("RGBA"), dtype=np.float32) / 255
        rgb = im[..., :3] * im[..., 3:] + 0.5 * (1 - im[..., 3:])
        Image.fromarray((rgb * 255).round().astype(np.uint8)).save(p)
    return root


def run(data: Path, steps: int, start: int, every: int, work: Path, seen_min: float | None = None,
        sigma_min: float | None = None, outer: str = "auto") -> dict:
    from nerfgrad.pipeline.nerf.train import TrainConfig, train

    cfg = TrainConfig(data=str(data), run_dir=str(work), resolution=48, steps=steps, model="grid", density_res=48,
                      feature_res=16, batch_rays=1024, grid_res=64, threads=1, checkpoint_every_s=1e9,
                      grid_update_start=start, grid_update_every=every, grid_seen_min=seen_min,
                      grid_sigma_min=sigma_min, outer=outer)
    log = StringIO()
    head = steps - steps // 4
    t, c = time.time(), time.process_time()
    with redirect_stdout(log):  # the first three quarters, then the last quarter resumed from their checkpoint
        train(replace(cfg, steps=head))
        t_tail, c_tail = time.time(), time.process_time()
        summary = train(cfg)
    wall, cpu = time.time() - t, time.process_time() - c
    tail_wall, tail_cpu = time.time() - t_tail, time.process_time() - c_tail
    shares = [float(m) for m in re.findall(r"grid refined to ([0-9.]+)%", log.getvalue())]
    tail = max(1, steps - head)
    return {"start": start, "every": every, "outer": cfg.outer_on(False), "seen_min": cfg.seen_min(False), "sigma_min": cfg.sigma_cut(False),
            "wall_s": round(wall, 1),
            "s_per_step": round(wall / steps, 4), "cpu_s_per_step": round(cpu / steps, 4),
            "last_quarter_s_per_step": round(tail_wall / tail, 4),
            "last_quarter_cpu_s_per_step": round(tail_cpu / tail, 4), "refined_share_pct": shares,
            "summary_wall_s": summary.get("wall_s"), "train_psnr_ema_db": round(summary["final_train_psnr_ema_db"], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.grid_refine")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--schedules", default="50:50:0:0.5,50:50",
                    help="start:every[:seen-min[:sigma-min]] comma separated; left out: the trainer's defaults "
                         "without masks (--grid-seen-min, --grid-sigma-min); 0:0.5 is pruning by density alone at "
                         "the masked cut, as before issue 38's fix")
    ap.add_argument("--outer", choices=("auto", "on", "off"), default="auto",
                    help="the trainer's --outer (auto: on, as without masks); off: the box alone, as before it")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = capture(Path(tmp) / "data", 48, a.views)
        rows = []
        for i, sch in enumerate(a.schedules.split(",")):
            parts = sch.split(":")
            start, every = int(parts[0]), int(parts[1])
            seen_min = float(parts[2]) if len(parts) > 2 else None
            sigma_min = float(parts[3]) if len(parts) > 3 else None
            rows.append(run(data, a.steps, start, every, Path(tmp) / f"run{i}", seen_min, sigma_min,
                            a.outer))
            print(json.dumps(rows[-1]), flush=True)


if __name__ == "__main__":
    main()
