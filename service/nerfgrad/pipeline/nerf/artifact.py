"""The NeRF artifact: ``nerf.safetensors`` (weights + packed occupancy grid) and ``nerf.json``.

Only safetensors and JSON, so the server never unpickles anything. nerf-pytorch checkpoints
(pickled ``.tar``) are converted once by :func:`import_nerf_pytorch`, with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from nerfgrad.pipeline.nerf.grid import GridNeRF, GridNerfConfig
from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig
from nerfgrad.model.nerf import NeRF, NerfConfig

#: what an artifact holds: the vanilla MLP (``model.kind`` absent or "mlp") or the voxel grid ("grid")
NerfModel = NeRF | GridNeRF

WEIGHTS = "nerf.safetensors"
META = "nerf.json"
FORMAT_VERSION = 1


def pack_grid(grid: OccupancyGrid) -> torch.Tensor:
    return torch.from_numpy(np.packbits(grid.occupied.numpy().reshape(-1)))


def unpack_grid(packed: torch.Tensor, res: int, lo: list[float], hi: list[float]) -> OccupancyGrid:
    bits = np.unpackbits(packed.numpy())[: res ** 3].astype(bool).reshape(res, res, res)
    return OccupancyGrid(torch.from_numpy(bits), torch.tensor(lo, dtype=torch.float32), torch.tensor(hi, dtype=torch.float32))


def render_to_dict(render: RenderConfig) -> dict[str, Any]:
    """``nerf.json``'s ``render`` field. An infinite far plane (the box alone bounds the ray) is
    written as null, since JSON has no infinity; ``white_background`` stays for readers that
    predate ``background``."""
    return {"near": render.near, "far": None if math.isinf(render.far) else render.far, "samples": render.samples,
            "background": render.background, "white_background": render.background == 1.0}


def render_from_dict(r: dict[str, Any], where: str) -> RenderConfig:
    """The inverse of :func:`render_to_dict`; artifacts without ``background`` (e.g. the shipped
    Lego NeRF) have ``white_background``: true is white (1.0), false none (0.0)."""
    try:
        far = math.inf if r["far"] is None else float(r["far"])
        bg = float(r["background"]) if "background" in r else (1.0 if r["white_background"] else 0.0)
        return RenderConfig(near=float(r["near"]), far=far, samples=int(r["samples"]), background=bg)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where}: expected near, far, samples and background (or white_background): {e!r}") from None


def save_nerf(out_dir: str | Path, model: NerfModel, grid: OccupancyGrid, render: RenderConfig,
              extra: dict[str, Any] | None = None) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    tensors["occupancy_grid"] = pack_grid(grid)
    save_file(tensors, str(out / WEIGHTS))
    meta = {
        "format_version": FORMAT_VERSION,
        "model": model.config.to_dict(),
        "render": render_to_dict(render),
        "grid": {"res": grid.res, "lo": grid.lo.tolist(), "hi": grid.hi.tolist()},
        **(extra or {}),
    }
    (out / META).write_text(json.dumps(meta, indent=2) + "\n")
    return out


def load_nerf(nerf_dir: str | Path) -> tuple[NerfModel, OccupancyGrid, RenderConfig, dict[str, Any]]:
    """Load a NeRF artifact; errors name the file and the field at fault."""
    d = Path(nerf_dir)
    meta_path, w_path = d / META, d / WEIGHTS
    for p in (meta_path, w_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: missing")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{meta_path}: not valid JSON ({e})") from e
    for key in ("model", "render", "grid"):
        if key not in meta:
            raise ValueError(f"{meta_path}: missing field '{key}'")
    kind = meta["model"].get("kind", "mlp") if isinstance(meta["model"], dict) else None
    if kind not in ("mlp", "grid"):
        raise ValueError(f"{meta_path}: field 'model.kind' is {kind!r}, expected 'mlp' or 'grid'")
    model = GridNeRF(GridNerfConfig.from_dict(meta["model"])) if kind == "grid" else NeRF(NerfConfig.from_dict(meta["model"]))
    tensors = load_file(str(w_path))
    packed = tensors.pop("occupancy_grid", None)
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise ValueError(f"{w_path}: weights do not match {meta_path} field 'model' "
                         f"(missing {missing[:4]}, unexpected {unexpected[:4]})")
    g = meta["grid"]
    grid = unpack_grid(packed, g["res"], g["lo"], g["hi"]) if packed is not None else OccupancyGrid.full(g["lo"], g["hi"])
    render = render_from_dict(meta["render"], f"{meta_path}: render")
    model.eval()
    return model, grid, render, meta


def import_nerf_pytorch(checkpoint: str | Path, out_dir: str | Path, use_fine: bool = True,
                        box: float = 1.5) -> Path:
    """Convert a nerf-pytorch ``.tar`` (``network_fn_state_dict`` / ``network_fine_state_dict``).

    The fine network is taken where present (it is the one trained on the most samples). The
    width and depth are read off the weights, so W=128 and W=256 both load. No occupancy grid
    comes with such a checkpoint, so the imported grid is the full box.
    """
    ckpt = torch.load(str(checkpoint), map_location="cpu", weights_only=True)
    key = "network_fine_state_dict" if use_fine and ckpt.get("network_fine_state_dict") else "network_fn_state_dict"
    if key not in ckpt:
        raise ValueError(f"{checkpoint}: no 'network_fn_state_dict' (not a nerf-pytorch checkpoint?)")
    sd = {k: v.float() for k, v in ckpt[key].items()}
    depth = len({k.split(".")[1] for k in sd if k.startswith("pts_linears.")})
    width = sd["pts_linears.0.weight"].shape[0]
    cin = sd["pts_linears.0.weight"].shape[1]
    pos_freqs = (cin // 3 - 1) // 2
    cdir = sd["views_linears.0.weight"].shape[1] - width
    dir_freqs = (cdir // 3 - 1) // 2
    skips = tuple(i for i in range(depth - 1) if sd[f"pts_linears.{i + 1}.weight"].shape[1] == width + cin)
    model = NeRF(NerfConfig(depth=depth, width=width, pos_freqs=pos_freqs, dir_freqs=dir_freqs, skips=skips))
    model.load_state_dict(sd, strict=True)
    return save_nerf(out_dir, model, OccupancyGrid.full(-box, box), RenderConfig(),
                     extra={"provenance": {"imported_from": Path(checkpoint).name, "network": key,
                                           "global_step": int(ckpt.get("global_step", -1))}})
