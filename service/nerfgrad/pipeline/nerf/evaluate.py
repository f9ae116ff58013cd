"""`nerfgrad nerf eval`: PSNR on the held-out test views and a picture of renders beside ground truth.

PSNR is computed per view and averaged (the usual NeRF-synthetic convention), at the resolution
the NeRF was trained at, each view rendered through its own intrinsics (fx, fy, cx, cy). Images
with alpha are compared composited on white, as the NeRF renders them; images without alpha as
captured, against renders on the grey level the artifact records (``render.background``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from nerfgrad.pipeline.nerf.artifact import load_nerf
from nerfgrad.pipeline.nerf.data import load_split
from nerfgrad.pipeline.nerf.render import ray_segment, render_image
from nerfgrad.pipeline.nerf.views import pinhole_rays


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
    scores, renders, covered = [], [], 0
    for i in tqdm(range(len(test.names)), desc="render test views", ncols=100):
        img = render_image(model, grid, test.c2w[i], h, w, test.intrinsics[i], rcfg)
        scores.append(psnr(img, test.rgb[i]))
        renders.append(img)
        o, d = pinhole_rays(test.c2w[i], h, w, *(float(v) for v in test.intrinsics[i]))
        tn, tf = ray_segment(grid, o.reshape(-1, 3), d.reshape(-1, 3), rcfg)
        covered += int((tf > tn).sum())
    # pixels whose ray misses the box render the background and are never learnt: with alpha they are
    # background in the data too; without alpha they are the capture's surroundings, outside the scene box
    result = {"psnr_db": float(np.mean(scores)), "per_view_db": scores, "views": len(scores), "resolution": res,
              "box_coverage": covered / (len(scores) * h * w), "background": rcfg.background}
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
