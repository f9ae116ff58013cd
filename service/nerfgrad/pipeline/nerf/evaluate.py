"""`nerfgrad nerf eval`: PSNR on the held-out test views and a picture of renders beside ground truth.

PSNR is computed per view and averaged (the usual NeRF-synthetic convention), at the resolution
the NeRF was trained at, each view rendered through its own intrinsics (fx, fy, cx, cy). Images
with alpha are compared composited on white, as the NeRF renders them; images without alpha as
captured, against renders on the grey level the artifact records (``render.background``).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from nerfgrad.pipeline.nerf.artifact import load_nerf
from nerfgrad.pipeline.nerf.data import DATASET_SOURCE, check_dataset, data_setting, load_split
from nerfgrad.pipeline.nerf.datasets import exit_on_dataset_error
from nerfgrad.pipeline.nerf.render import ray_segment, render_image
from nerfgrad.pipeline.nerf.views import pinhole_rays
from nerfgrad.settings import Table, check, setting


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


@dataclass(frozen=True)
class NerfEvalConfig:
    """What ``nerfgrad nerf eval`` measures and where it writes; each field is a flag."""

    data: str = data_setting()
    views: int = setting(200, min=1, help="evaluate the first N of the test views (NeRF-synthetic has 200)")
    resolution: int | None = setting(None, min=1, unit="px", default_text="the NeRF's training resolution",
                                     help="render and compare at this many pixels square")
    out: Path | None = setting(None, metavar="DIR", default_text="reports/<scene>/nerf-eval",
                               help="report directory for test_metrics.json and the picture; never the scene's "
                                    "own directory (its shipped test_metrics.json and test_strip.png stay as they are)")
    strip: Path | None = setting(None, metavar="PNG", default_text="<out>/test_strip.png",
                                 help="picture of renders beside ground truth (the first 8 views)")
    threads: int = setting(2, min=1, help="torch threads")

    def __post_init__(self) -> None:
        check(self)


def main_eval(argv: list[str] | None = None) -> None:
    """`nerfgrad nerf eval SCENE_DIR --data DIR`: PSNR of a scene's NeRF on the data set's test views,
    written to a report directory (--out), never into the scene."""
    table = Table.of(NerfEvalConfig, env_prefix=None)
    ap = argparse.ArgumentParser(prog="nerfgrad nerf eval", description=main_eval.__doc__,
                                 epilog=f"The data: {DATASET_SOURCE}.")
    ap.add_argument("scene_dir", type=Path,
                    help="a scene directory holding nerf/ (e.g. scenes/lego) or a nerf/ directory itself")
    table.add_to(ap)
    cfg, rest = table.parse_args(ap, argv)
    d: Path = rest.scene_dir
    nerf_dir = d / "nerf" if (d / "nerf" / "nerf.json").is_file() else d
    if not (nerf_dir / "nerf.json").is_file():
        ap.error(f"{d}: no NeRF artifact here (expected {d / 'nerf' / 'nerf.json'} or {d / 'nerf.json'})")
    scene = nerf_dir.parent.name if nerf_dir.name == "nerf" else nerf_dir.name
    out = cfg.out or Path("reports") / scene / "nerf-eval"
    strip = cfg.strip or out / "test_strip.png"
    artifact = (nerf_dir.parent if nerf_dir.name == "nerf" else nerf_dir).resolve()
    for flag, path in (("--out", out), ("--strip", strip)):
        if path.resolve().is_relative_to(artifact):
            ap.error(f"{flag} {path}: inside the scene {artifact}; evaluation writes to a report directory, "
                     "never into a shipped artifact")
    with exit_on_dataset_error(ap.prog):  # bad data: one line naming the file and field, exit status 2
        check_dataset(cfg.data, "test")
        res = evaluate(nerf_dir, cfg.data, cfg.views, cfg.resolution, strip, cfg.threads)
    out.mkdir(parents=True, exist_ok=True)
    (out / "test_metrics.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps({k: v for k, v in res.items() if k != "per_view_db"}))
    print(f"PSNR {res['psnr_db']:.2f} dB over {res['views']} test views; wrote {out / 'test_metrics.json'}")


def main_import(argv: list[str] | None = None) -> None:
    from nerfgrad.pipeline.nerf.artifact import import_nerf_pytorch

    ap = argparse.ArgumentParser(prog="nerfgrad nerf import", description="Convert a nerf-pytorch .tar checkpoint to safetensors.")
    ap.add_argument("checkpoint", help="a nerf-pytorch checkpoint (.tar, e.g. 200000.tar) holding "
                                       "network_fn_state_dict and, usually, network_fine_state_dict")
    ap.add_argument("--out", required=True, metavar="DIR",
                    help="output NeRF artifact directory (nerf.json and nerf.safetensors), e.g. scenes/myscene/nerf")
    ap.add_argument("--coarse", action="store_true",
                    help="take the coarse network (network_fn) even where a fine network exists "
                         "[default: the fine one]")
    a = ap.parse_args(argv)
    out = import_nerf_pytorch(a.checkpoint, a.out, use_fine=not a.coarse)
    print(f"wrote {out}")
