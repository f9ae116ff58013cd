"""What the free-space loss does to a trained NeRF in a few steps: a copy of a trainer's run dir is
resumed for ``--steps`` more steps with ``--free-space W``, and the held-out sight lines' optical
depth is printed before and after (decision 0022's weight probe).

    .venv/bin/python -m bench.free_space RUN_DIR --data DIR [--weights 0.05,0.5] [--steps 40]

RUN_DIR is a trainer's run dir (a build's ``<work>/nerf-run``, its ckpt.pt); DIR the capture
(with its COLMAP sparse model). The run dir itself is never written: each weight resumes its own
copy, so every weight starts from the same checkpoint. One JSON line a weight.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.free_space")
    ap.add_argument("run")
    ap.add_argument("--data", required=True)
    ap.add_argument("--weights", default="0.05,0.5")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    from bench.nerf_geometry import sight_line_depth
    from nerfgrad.pipeline.nerf.datasets import read_dataset
    from nerfgrad.pipeline.nerf.train import TrainConfig, checkpoint_model, train

    ck = torch.load(Path(a.run) / "ckpt.pt", weights_only=False, map_location="cpu")
    base = replace(TrainConfig.from_dict(ck["config"]), data=a.data, threads=a.threads, checkpoint_every_s=1e9)
    box = read_dataset(a.data, base.resolution, ("train",), box=base.box).box
    lo, hi = np.asarray(box.lo, dtype=np.float64), np.asarray(box.hi, dtype=np.float64)

    def depth(c: dict) -> dict:
        model = checkpoint_model(c, base, torch.tensor(box.lo), torch.tensor(box.hi)).eval()
        return sight_line_depth(model, a.data, lo, hi)["held_out"]

    before = depth(ck)
    for w in (float(v) for v in a.weights.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            run = Path(tmp) / "run"
            shutil.copytree(a.run, run)
            cfg = replace(base, run_dir=str(run), steps=int(ck["step"]) + a.steps, free_space=w)
            summary = train(cfg)
            after = depth(torch.load(run / "ckpt.pt", weights_only=False, map_location="cpu"))
        print(json.dumps({"run": a.run, "from_step": int(ck["step"]), "steps": a.steps, "free_space": w,
                          "held_out_before": before, "held_out_after": after,
                          "train_psnr_ema_db": summary["final_train_psnr_ema_db"],
                          "s_per_step": round(summary["wall_s"] - float(ck.get("elapsed_s", 0.0)), 1) / a.steps}))


if __name__ == "__main__":
    main()
