"""`nerfgrad nerf eval`: PSNR on the held-out test views and a picture of renders beside ground truth.

PSNR is computed per view and averaged (the usual NeRF-synthetic convention), on images
composited on white at the resolution the NeRF was trained at.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from nerfgrad.build.nerf.artifact import load_nerf
from nerfgrad.build.nerf.data import load_split
from nerfgrad.build.nerf.render import render_image


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = torch.mean((a - b) ** 2).item()
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def evaluate(nerf_dir: str | Path, data: str | Path, views: int, resolution: int | None = None,
             strip: str | Path | None = None, threads: int = 2) -> dict:
    torch.set_num_threads(threads)
    model, grid, rcfg, meta = load_nerf(nerf_dir)
    res = resolution or int(meta.get("training", {}).get("config", {}).get("resolution", 100))
    test = load_split(data, "test", res, limit=views)
    h, w = test.hw
    scores, renders = [], []
    for i in tqdm(range(len(test.names)), desc="render test views", ncols=100):
        img = render_image(model, grid, test.c2w[i], h, w, test.focal, rcfg)
        scores.append(psnr(img, test.rgb[i]))
        renders.append(img)
    result = {"psnr_db": float(np.mean(scores)), "per_view_db": scores, "views": len(scores), "resolution": res}
    if strip:
        save_strip(strip, renders[:8], [test.rgb[i] for i in range(min(8, len(renders)))], scores[:8])
        result["strip"] = str(strip)
    return result


def save_strip(path: str | Path, renders: list[torch.Tensor], truth: list[torch.Tensor], scores: list[float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(renders)
    fig, axes = plt.subplots(2, n, figsize=(2 * n, 4.3), squeeze=False)
    for i in range(n):
        axes[0, i].imshow(renders[i].numpy())
        axes[0, i].set_title(f"render {scores[i]:.1f} dB", fontsize=8)
        axes[1, i].imshow(truth[i].numpy())
        axes[1, i].set_title("ground truth", fontsize=8)
        for r in range(2):
            axes[r, i].axis("off")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main_eval(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="nerfgrad nerf eval", description="PSNR of a NeRF artifact on the test views.")
    ap.add_argument("scene_dir", help="a scene directory holding nerf/ (e.g. scenes/lego) or a nerf/ directory itself")
    ap.add_argument("--views", type=int, default=200, help="the first N of the 200 test views")
    ap.add_argument("--data", default="../shared/data/lego", help="NeRF-synthetic data set root")
    ap.add_argument("--resolution", type=int, default=None, help="default: the training resolution")
    ap.add_argument("--strip", default=None, help="PNG of renders beside ground truth (default: <nerf dir>/test_strip.png)")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    d = Path(a.scene_dir)
    nerf_dir = d / "nerf" if (d / "nerf" / "nerf.json").is_file() else d
    strip = a.strip or str(nerf_dir / "test_strip.png")
    res = evaluate(nerf_dir, a.data, a.views, a.resolution, strip, a.threads)
    summary = {k: v for k, v in res.items() if k != "per_view_db"}
    (nerf_dir / "test_metrics.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(summary))
    print(f"PSNR {res['psnr_db']:.2f} dB over {res['views']} test views")


def main_import(argv: list[str] | None = None) -> None:
    from nerfgrad.build.nerf.artifact import import_nerf_pytorch

    ap = argparse.ArgumentParser(prog="nerfgrad nerf import", description="Convert a nerf-pytorch .tar checkpoint to safetensors.")
    ap.add_argument("checkpoint")
    ap.add_argument("--out", required=True, help="output nerf directory, e.g. scenes/myscene/nerf")
    ap.add_argument("--coarse", action="store_true", help="take network_fn even where a fine network exists")
    a = ap.parse_args(argv)
    out = import_nerf_pytorch(a.checkpoint, a.out, use_fine=not a.coarse)
    print(f"wrote {out}")
