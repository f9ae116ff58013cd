"""Reader for the NeRF-synthetic (Blender) format: transforms_{split}.json plus RGBA PNGs."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from nerfgrad.settings import setting


#: Where the NeRF-synthetic scenes come from: the NeRF authors' release (each scene, e.g. lego/,
#: is a folder of transforms_{train,val,test}.json and PNGs; no copy ships with this repository).
DATASET_SOURCE = ("nerf_synthetic.zip from the NeRF authors' data release, "
                  "https://drive.google.com/drive/folders/128yBriW1IG_3NJ5Rp7APSTZsJqdJdfc1 "
                  "(unzip it, e.g. into data/, and pass the scene's folder: --data data/nerf_synthetic/lego)")
#: The variable the commands that read a data set take ``--data`` from when the flag is not given.
DATA_ENV = "NERFGRAD_DATA"


def data_setting() -> Any:
    """The ``data`` field of a command's config dataclass: ``--data DIR``, required, or $NERFGRAD_DATA."""
    return setting(help="NeRF-synthetic scene folder (holds transforms_train.json and transforms_test.json), "
                        "e.g. data/nerf_synthetic/lego", env=DATA_ENV, metavar="DIR")


def check_dataset(root: str | Path, split: str = "train") -> Path:
    """``root`` if it holds ``split`` of a NeRF-synthetic scene; else FileNotFoundError saying
    where to download one."""
    meta_path = Path(root) / f"transforms_{split}.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path}: not found (expected a NeRF-synthetic scene folder). "
                                f"Download {DATASET_SOURCE}")
    return Path(root)


@dataclass
class Views:
    """One split at one resolution. Images are composited on white, as the NeRF paper does."""

    rgb: torch.Tensor  # (N, H, W, 3) float32 in [0,1]
    alpha: torch.Tensor  # (N, H, W) float32 in [0,1], area-averaged coverage
    c2w: torch.Tensor  # (N, 4, 4) camera-to-world, OpenGL convention (camera looks down -z)
    focal: float  # pixels, at this resolution
    names: list[str]

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])


def area_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks: the box filter that keeps sums, so coverage stays coverage."""
    if factor == 1:
        return img
    h, w = img.shape[:2]
    if h % factor or w % factor:
        raise ValueError(f"image {w}x{h} is not divisible by the downsampling factor {factor}")
    return img.reshape(h // factor, factor, w // factor, factor, *img.shape[2:]).mean(axis=(1, 3))


def load_split(root: str | Path, split: str, resolution: int, limit: int | None = None) -> Views:
    """Load a split, downsampled by area averaging to ``resolution`` x ``resolution`` pixels."""
    root = check_dataset(root, split)
    meta = json.loads((root / f"transforms_{split}.json").read_text())
    frames = meta["frames"][:limit] if limit else meta["frames"]
    rgbs, alphas, poses, names = [], [], [], []
    full_w = None
    for fr in frames:
        path = root / (fr["file_path"].removeprefix("./") + ".png")
        im = np.asarray(Image.open(path).convert("RGBA"), dtype=np.float32) / 255.0
        full_w = im.shape[1]
        if full_w % resolution:
            raise ValueError(f"{path}: width {full_w} is not a multiple of resolution {resolution}")
        factor = full_w // resolution
        rgb = im[..., :3] * im[..., 3:] + (1.0 - im[..., 3:])  # composite on white
        rgbs.append(area_downsample(rgb, factor))
        alphas.append(area_downsample(im[..., 3], factor))
        poses.append(np.asarray(fr["transform_matrix"], dtype=np.float32))
        names.append(fr["file_path"])
    focal = 0.5 * resolution / math.tan(0.5 * float(meta["camera_angle_x"]))
    return Views(
        rgb=torch.from_numpy(np.stack(rgbs)).float(),
        alpha=torch.from_numpy(np.stack(alphas)).float(),
        c2w=torch.from_numpy(np.stack(poses)).float(),
        focal=focal,
        names=names,
    )


def camera_rays(c2w: torch.Tensor, h: int, w: int, focal: float) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space ray origins and unit directions through pixel centres, each (..., H, W, 3)."""
    j, i = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    dirs = torch.stack(((i + 0.5 - 0.5 * w) / focal, -(j + 0.5 - 0.5 * h) / focal, -torch.ones_like(i)), dim=-1)
    rot = c2w[..., None, None, :3, :3]
    d = (rot @ dirs[..., None]).squeeze(-1)
    d = d / d.norm(dim=-1, keepdim=True)
    o = c2w[..., None, None, :3, 3].expand_as(d)
    return o, d
