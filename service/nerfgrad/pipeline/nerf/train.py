"""CPU NeRF trainer: random ray batches over all training views, Adam with exponential decay,
resumable checkpoints that carry their config.

It takes whatever :func:`~nerfgrad.pipeline.nerf.datasets.read_dataset` returns: per-frame
intrinsics (rays and the visual hull use each view's fx, fy, cx, cy), the data's scene box (the
occupancy grid and every ray's segment; ``--box`` overrides it), its near/far rule
(``Dataset.near_far``), and alpha or none (``--background``: white where there is alpha, random
colours per ray where there is not; :func:`~nerfgrad.pipeline.nerf.datasets.background_plan` says why).

The trainer's own checkpoint (``ckpt.pt``) is a torch pickle that only this trainer reads; what
is shipped is exported with :func:`nerfgrad.pipeline.nerf.artifact.save_nerf` (safetensors + JSON).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from nerfgrad.pipeline.nerf.artifact import NerfModel, save_nerf
from nerfgrad.pipeline.nerf.data import data_setting
from nerfgrad.pipeline.nerf.datasets import (
    BACKGROUND_MODES,
    BackgroundPlan,
    Dataset,
    background_plan,
    read_dataset,
)
from nerfgrad.pipeline.nerf.free_space import SAMPLES, SightLines
from nerfgrad.pipeline.nerf.grid import GridNeRF, GridNerfConfig
from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig, distortion, ray_segment, render_rays, visual_hull
from nerfgrad.pipeline.nerf.stereo import depth_prior, initial_density, ray_targets, sweep
from nerfgrad.pipeline.nerf.views import Views
from nerfgrad.model.nerf import NeRF, NerfConfig
from nerfgrad.settings import ConfigError, check, setting


#: ``--model`` choices
MODELS = ("grid", "mlp")
#: ``--init`` choices
INITS = ("fog", "stereo")


@dataclass
class TrainConfig:
    """Every knob of one NeRF training run; each field is a ``nerfgrad nerf train`` flag."""

    data: str = data_setting()
    run_dir: str = setting("runs/lego-nerf", metavar="DIR",
                           help="checkpoints, config.json and summary.json; a rerun with the same dir resumes")
    resolution: int = setting(100, unit="px", help="training images are area-downsampled to this many pixels square")
    model: str = setting("grid", choices=MODELS,
                         help="the representation: grid is the voxel-grid NeRF (fast, nerfgrad.pipeline.nerf.grid), "
                              "mlp the vanilla NeRF MLP (the paper's)")
    steps: int = setting(4000, help="optimiser steps in all (a resumed run continues to this many)")
    batch_rays: int = setting(4096, unit="rays", help="rays per step, drawn from every training view")
    lr: float | None = setting(None, default_text="5e-4 mlp, 1e-3 grid",
                               help="Adam learning rate of the MLP at step 0 (grid: its colour MLP)")
    lr_final: float | None = setting(None, default_text="--lr / 10",
                                     help="the MLP's learning rate at the last step (exponential decay from --lr)")
    grid_lr: float = setting(0.1, help="grid model: Adam learning rate of the voxel tables at step 0, decayed "
                                       "by the same factor as --lr")
    density_res: int = setting(160, unit="cells", help="grid model: density table resolution per axis")
    feature_res: int = setting(80, unit="cells", help="grid model: colour-feature table resolution per axis")
    density_res_start: int | None = setting(None, min=4, unit="cells", default_text="--density-res (no growth)",
                                            help="grid model: coarse to fine. Both tables start this many cells per "
                                                 "axis (the feature table in proportion) and double in resolution at "
                                                 "even steps until the full sizes by half the steps. An inside-out "
                                                 "capture needs it (16 for a room): a fine table from the start paints "
                                                 "each view on a shell in front of its own camera")
    density_init: float = setting(1.0, min=1e-4, help="grid model: density per world unit everywhere at the start. "
                                                     "1 keeps every untrained cell above --grid-sigma-min with masks "
                                                     "(without masks the cut is above the fog); an "
                                                     "inside-out capture wants less (a fog that thick in front of "
                                                     "every camera is what its rays learn from, not the walls)")
    init: str = setting("fog", choices=INITS,
                        help="grid model: the density table's start. fog is --density-init everywhere; stereo "
                             "is a plane-sweep stereo guess from the training views (nerfgrad.pipeline.nerf.stereo): "
                             "opaque where neighbouring views agree on a surface, clear in front of it, fog "
                             "elsewhere. An inside-out capture needs it: from a fog, each view is painted on a "
                             "shell in front of its own camera")
    view_dependent: bool = setting(True, help="grid model: colour depends on the view direction; "
                                              "--no-view-dependent: colour from position alone (a Lambertian scene), "
                                              "which keeps an inside-out capture from painting each view with haze "
                                              "near its camera")
    distortion_weight: float = setting(1e-2, help="grid model: weight of mip-NeRF 360's distortion loss (world "
                                                  "units), which makes matter thin opaque surfaces, not haze")
    depth_prior: float = setting(0.0, min=0.0, max=10.0,
                                 help="grid model with --init stereo: weight of a loss that holds each ray's "
                                      "compositing weight within the band around its pixel's trusted stereo depth "
                                      "(nerfgrad.pipeline.nerf.stereo.depth_prior, world units); 0: off. It keeps "
                                      "surfaces where the stereo start put them, where the colours alone let them "
                                      "slide (a room's walls)")
    free_space: float = setting(0.1, min=0.0, max=10.0,
                                help="grid model: weight of a loss on the mean optical depth of the capture's sight "
                                     "lines inside the box (camera centre to each sparse point it saw, stopping two "
                                     "density cells short; nerfgrad.pipeline.nerf.free_space), where the data has a "
                                     "COLMAP sparse model; the held-out fifth of the points is never used (the "
                                     "self-check judges by it). It clears the haze the colours leave between the "
                                     "cameras and what they see. 0: off")
    tv_weight: float = setting(1e-4, help="grid model: weight of the density table's total variation in the loss "
                                          "(suppresses haze the colours cannot see)")
    seed: int = setting(0, help="seed of the network init and the ray draws")
    width: int = setting(128, help="units per layer of the NeRF MLP (the NeRF paper's: 256)")
    depth: int = setting(8, help="layers of the NeRF trunk (the position MLP)")
    samples: int | None = setting(None, default_text="128 mlp, 256 grid",
                                  help="stratified samples per ray over its segment inside the grid box")
    grid_res: int = setting(128, unit="cells", help="occupancy grid resolution per axis")
    near: float | None = setting(None, min=0.0, unit="world units", default_text="the data's rule",
                                 help="no ray is sampled nearer its camera than this. A capture from inside a "
                                      "room wants about the cameras' least clearance: at near 0 the grid paints "
                                      "each view on an opaque shell a few cells in front of its own camera")
    box: str | None = setting(None, metavar="H|x0,y0,z0,x1,y1,z1", default_text="the data's scene box",
                              help="the grid and sampling box, world units: H for [-H, H]^3, or its low and high "
                                   "corners; it must be in the cameras' view")
    background: str = setting("auto", choices=BACKGROUND_MODES,
                              help="what a training ray is composited on: auto is white where the images have "
                                   "alpha and a random colour per ray where they have none")
    outer: str = setting("auto", choices=("auto", "on", "off"),
                         help="grid model: an outer volume (nerfgrad.pipeline.nerf.grid.OuterVolume) learns what the "
                              "cameras see beyond the box, in contracted coordinates, so that it is not painted onto "
                              "matter inside the box; auto is on without alpha (a real capture), off with masks")
    grid_update_every: int = setting(500, unit="steps",
                                     help="refine the grid from the network's own density this often "
                                          "(after the first update step)")
    grid_update_start: int = setting(1000, unit="steps", help="the first grid refinement's step")
    grid_sigma_min: float | None = setting(None, min=0.0, default_text="0.5 with masks or an outer volume; "
                                                                      "else 2 x --density-init (at least 0.5)",
                                           help="cells whose sampled density never reaches this are skipped "
                                                "(0.5: alpha ~1.5% per sample). Without masks and without an "
                                                "outer volume the rays' loss keeps the start's fog where it is "
                                                "harmless (random backgrounds want every ray opaque), so the cut "
                                                "is above the fog: a cell must have been raised to be kept")
    grid_seen_min: float | None = setting(None, min=0.0, max=1.0, default_text="0.01 without masks, 0 with masks",
                                          help="cells that no training sample since the last refinement reached "
                                               "with at least this transmittance (light left of the ray) are "
                                               "skipped too: they can change no training pixel by more than this "
                                               "(behind surfaces, outside every view). Without masks nothing else "
                                               "prunes the start's fog there, so every step would sample the "
                                               "whole box. 0: off")
    checkpoint_every_s: float = setting(180.0, unit="s", help="wall time between checkpoints")
    threads: int = setting(2, help="torch threads")
    device: str = setting("cpu", help="where to train: cpu (the default, and the one tested) or cuda (a GPU, "
                                      "where torch sees one); the random draws are the CPU's either way")

    def check(self) -> None:
        """Each field's bounds (:func:`nerfgrad.settings.check`), then the rules between fields;
        ConfigError naming the field, before anything is read or written."""
        check(self)
        if self.init == "stereo" and self.model != "grid":
            raise ConfigError("init", "--init stereo: only the grid model has a density table to start (--model grid)")
        if self.outer == "on" and self.model != "grid":
            raise ConfigError("outer", "--outer on: only the grid model has an outer volume (--model grid)")
        if self.depth_prior > 0 and self.init != "stereo":
            raise ConfigError("depth_prior", "--depth-prior: needs the stereo start's depths (--init stereo)")

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        return TrainConfig(**{k: v for k, v in d.items() if k in TrainConfig.__dataclass_fields__})

    @property
    def mlp_lr(self) -> float:
        return self.lr if self.lr is not None else (1e-3 if self.model == "grid" else 5e-4)

    @property
    def mlp_lr_final(self) -> float:
        return self.lr_final if self.lr_final is not None else self.mlp_lr / 10

    def sigma_cut(self, has_alpha: bool) -> float:
        """``--grid-sigma-min`` as this data takes it (its help says why it differs without masks)."""
        if self.grid_sigma_min is not None:
            return self.grid_sigma_min
        if has_alpha or self.outer_on(has_alpha):
            # with an outer volume a ray may be transparent through the box (its light comes from beyond),
            # so the rays lower the fog where they see through it; a cut above the fog pruned the surfaces
            # before the rays had raised them, while the outer volume took their colours (decision 0020)
            return SIGMA_MIN
        return max(SIGMA_MIN, FOG_CUT * self.density_init)

    def outer_on(self, has_alpha: bool) -> bool:
        """``--outer`` as this data takes it: on where there are no masks (auto), for the grid model."""
        return self.model == "grid" and (self.outer == "on" or (self.outer == "auto" and not has_alpha))

    def seen_min(self, has_alpha: bool) -> float:
        """``--grid-seen-min`` as this data takes it: 0 (off) where masks carve a visual hull."""
        if self.grid_seen_min is not None:
            return self.grid_seen_min
        return 0.0 if has_alpha else SEEN_MIN_NO_MASKS

    @property
    def ray_samples(self) -> int:
        return self.samples if self.samples is not None else (256 if self.model == "grid" else 128)


#: ``--grid-sigma-min`` with masks, and without them the cut's multiple of the start's fog
SIGMA_MIN = 0.5
FOG_CUT = 2.0
#: ``--grid-seen-min`` without masks: a cell that no training ray reaches with 1% of its light left
#: cannot change any training pixel by more than 1% (the renderer's COLOUR_WEIGHT_MIN is 1e-4 a sample)
SEEN_MIN_NO_MASKS = 0.01


#: a coarse-to-fine training reaches the full table sizes by this share of its steps
GROW_UNTIL = 0.5


def table_schedule(cfg: TrainConfig) -> list[tuple[int, int, int]]:
    """(step, density cells, feature cells) per axis of a grid model's tables: the first row is the
    start (step 0), each later one a growth at that step; one row where there is no
    ``--density-res-start``. The resolution grows by a factor of at most 2 each time, so each
    resampling keeps what the last one learnt."""
    start = cfg.density_res_start
    if cfg.model != "grid" or start is None or start >= cfg.density_res:
        return [(0, cfg.density_res, cfg.feature_res)]
    k = math.ceil(math.log2(cfg.density_res / start))
    rows = []
    for i in range(k + 1):
        d = round(start * (cfg.density_res / start) ** (i / k))
        f = max(4, round(cfg.feature_res * d / cfg.density_res))
        rows.append((round(i / k * GROW_UNTIL * cfg.steps), d, f))
    return rows[:-1] + [(rows[-1][0], cfg.density_res, cfg.feature_res)]  # exactly the full sizes, whatever the rounding


def make_model(cfg: TrainConfig, lo: torch.Tensor, hi: torch.Tensor, sizes: tuple[int, int] | None = None,
               outer: bool = False) -> NerfModel:
    """The untrained representation ``--model`` names, over the data's box (world units); a grid
    model's tables at ``sizes`` (density, feature cells per axis), by default its schedule's start,
    with an outer volume beyond the box where ``outer``."""
    if cfg.model == "grid":
        d, f = sizes or table_schedule(cfg)[0][1:]
        return GridNeRF(GridNerfConfig(density_res=cfg.density_res, feature_res=cfg.feature_res,
                                       view_dependent=cfg.view_dependent, density_init=cfg.density_init, outer=outer,
                                       lo=tuple(float(v) for v in lo), hi=tuple(float(v) for v in hi)),
                        density_res=d, feature_res=f)
    return NeRF(NerfConfig(depth=cfg.depth, width=cfg.width))


def checkpoint_outer(ck: dict) -> bool:
    """Whether the trainer checkpoint ``ck`` (a run dir's ckpt.pt) holds an outer volume."""
    return any(k.startswith("outer.") for k in ck["model"])


def checkpoint_model(ck: dict, cfg: TrainConfig, lo: torch.Tensor, hi: torch.Tensor) -> NerfModel:
    """The model the trainer checkpoint ``ck`` holds, its weights loaded (on the CPU): ``cfg``'s
    kind, with an outer volume where the checkpoint has one, and a grid model's tables at the sizes
    it had reached (a coarse-to-fine run stopped before its full sizes). A resumed run and the
    NeRF-stage benches (bench.nerf_step, bench.nerf_geometry) read a run dir alike."""
    outer = checkpoint_outer(ck)
    model = make_model(cfg, lo, hi, outer=outer)
    if isinstance(model, GridNeRF):
        sizes = tuple(round(ck["model"][k].shape[0] ** (1 / 3)) for k in ("density_grid", "feature_grid"))
        if sizes != (model.density_res, model.feature_res):
            model = make_model(cfg, lo, hi, sizes, outer=outer)  # type: ignore[arg-type]
    model.load_state_dict(ck["model"])
    return model


def grow_tables(model: GridNeRF, opt: torch.optim.Adam, density_res: int, feature_res: int) -> None:
    """Resample the tables (:meth:`GridNeRF.grow`) and start their Adam moments afresh: the old
    moments belong to cells that no longer exist (the outer volume's tables keep theirs)."""
    for p in (model.density_grid, model.feature_grid):
        opt.state.pop(p, None)
    model.grow(density_res, feature_res)
    opt.param_groups[0]["params"] = model.grid_parameters()


#: in a run dir: each training ray's trusted stereo depth and band (``--depth-prior``), kept so that
#: a resumed run holds the same targets without sweeping again
STEREO_DEPTH = "stereo-depth.pt"


def stereo_start(model: GridNeRF, views: Views, lo: tuple[float, ...], hi: tuple[float, ...],
                 depth_out: Path | None = None) -> dict:
    """Write the plane-sweep stereo guess (:mod:`nerfgrad.pipeline.nerf.stereo`) into the density table
    at its current size; Adam's state is untouched (there is none before step 0). ``depth_out``:
    also save every training ray's trusted depth and band there (:func:`ray_targets`)."""
    maps = sweep(views, lo, hi)
    raw, counts = initial_density(maps, lo, hi, model.density_res, fog=model.shift)
    if depth_out is not None:
        cell = min(b - a for a, b in zip(lo, hi)) / (model.density_res - 1)
        depth, band = ray_targets(maps, len(views.names), *views.hw, cell)
        tmp = depth_out.with_suffix(".tmp")
        torch.save({"depth": depth, "band": band}, tmp)
        tmp.replace(depth_out)
    with torch.no_grad():
        model.density_grid.copy_((raw - model.shift)[:, None].to(model.density_grid))
    print(f"[nerf] stereo start: {counts['trusted_pixels']:.0%} of pixels have a trusted depth; of "
          f"{counts['nodes']} density nodes {counts['opaque']} start opaque, {counts['clear']} clear, the rest fog",
          flush=True)
    return counts


def make_optimizer(model: NerfModel, cfg: TrainConfig) -> torch.optim.Adam:
    """Adam; the grid model's tables in their own group at ``--grid-lr`` (each group remembers its base rate)."""
    if isinstance(model, GridNeRF):
        groups = [{"params": model.grid_parameters(), "lr": cfg.grid_lr, "base_lr": cfg.grid_lr},
                  {"params": model.mlp_parameters(), "lr": cfg.mlp_lr, "base_lr": cfg.mlp_lr}]
    else:
        groups = [{"params": list(model.parameters()), "lr": cfg.mlp_lr, "base_lr": cfg.mlp_lr}]
    return torch.optim.Adam(groups)


def _hitting_rays(grid: OccupancyGrid, o: torch.Tensor, d: torch.Tensor, cfg: RenderConfig, chunk: int = 32768) -> torch.Tensor:
    """Indices of rays that cross at least one occupied cell; the rest always render the background.

    A full grid (data without masks, such as a room seen from inside) is crossed by every ray that
    crosses its box: the samples are not looked up then. Why: looking up 2 x ``samples`` points of
    each of 12 M rays (300 views at 200 px) took longer than the stereo start."""
    keep = []
    full = bool(grid.occupied.all())
    for i in range(0, o.shape[0], chunk):
        oo, dd = o[i:i + chunk], d[i:i + chunk]
        tn, tf = ray_segment(grid, oo, dd, cfg)
        if full:
            keep.append((tf > tn).nonzero().squeeze(-1) + i)
            continue
        u = (torch.arange(cfg.samples * 2, dtype=torch.float32, device=o.device) + 0.5) / (cfg.samples * 2)
        x = oo[:, None] + dd[:, None] * (tn[:, None] + (tf - tn)[:, None] * u)[..., None]
        keep.append((grid.lookup(x).any(-1) & (tf > tn)).nonzero().squeeze(-1) + i)
    return torch.cat(keep)


@torch.no_grad()
def note_seen(seen: torch.Tensor, grid: OccupancyGrid, o: torch.Tensor, d: torch.Tensor, out: dict) -> None:
    """Raise ``seen`` ((G, G, G) float, the occupancy grid's cells) to the transmittance each of a
    training step's samples reached its cell with: how much light of some training ray is left
    there. ``out`` is :func:`render_rays`'s result for the rays ``o``, ``d``."""
    g = grid.res
    x = o[:, None] + d[:, None] * out["t"][..., None]
    u = (x - grid.lo) / (grid.hi - grid.lo)
    inside = ((u >= 0) & (u < 1)).all(-1)
    idx = (u[inside].clamp(0, 1 - 1e-7) * g).long()
    flat = (idx[:, 0] * g + idx[:, 1]) * g + idx[:, 2]
    seen.view(-1).scatter_reduce_(0, flat, out["transmittance"].detach()[inside], reduce="amax")


@torch.no_grad()
def refine_grid(model: NerfModel, hull: OccupancyGrid, sigma_min: float, gen: torch.Generator, jitters: int = 2,
                chunk: int = 65536, seen: torch.Tensor | None = None, seen_min: float = 0.0) -> OccupancyGrid:
    """Keep the hull cells where the network's density reaches sigma_min at a jittered point, dilated by one cell.

    The density is re-read from the network every time, so a cell pruned early can come back at
    a boundary through the dilation; the result never leaves the visual hull.

    ``seen`` ((G, G, G), :func:`note_seen`) with ``seen_min`` > 0: a cell that no training sample
    reached with transmittance ``seen_min`` is not kept by its density either (before the
    dilation). Why: without masks the hull is the whole box, and the fog the density starts at
    stays where the rays' light never arrives (behind surfaces, outside every view), above any
    density cut, so the grid never prunes and every step samples the whole box (bench.grid_refine).
    What is pruned there can change no training pixel by more than ``seen_min``; and the bake's
    unseen rule counts such space as occupied whatever density the NeRF leaves in it.
    """
    cells = hull.occupied.nonzero()
    size = (hull.hi - hull.lo) / hull.res
    best = torch.zeros(cells.shape[0], device=cells.device)
    for _ in range(jitters):
        x = hull.lo + (cells.float() + torch.rand(cells.shape, generator=gen).to(cells.device)) * size
        for i in range(0, x.shape[0], chunk):
            best[i:i + chunk] = torch.maximum(best[i:i + chunk], torch.relu(model.density(x[i:i + chunk])))
    occ = torch.zeros_like(hull.occupied)
    dense = best >= sigma_min
    if seen is not None and seen_min > 0:
        dense &= seen[cells[:, 0], cells[:, 1], cells[:, 2]] >= seen_min
    keep = cells[dense]
    occ[keep[:, 0], keep[:, 1], keep[:, 2]] = True
    grown = OccupancyGrid(occ, hull.lo, hull.hi).dilate(1)
    grown.occupied &= hull.occupied
    return grown


#: what the artifact's provenance calls each model
METHOD = {"grid": "voxel-grid NeRF (density and colour-feature tables, DVGO-style)", "mlp": "vanilla NeRF"}


def training_device(name: str) -> torch.device:
    """``--device``: cpu, or cuda where torch sees a GPU (else one line naming the flag, exit status 2)."""
    try:
        dev = torch.device(name)
    except RuntimeError:
        dev = None
    why = ("expected cpu or cuda" if dev is None or dev.type not in ("cpu", "cuda") else
           f"torch {torch.__version__} sees no CUDA device here; use --device cpu"
           if dev.type == "cuda" and not torch.cuda.is_available() else None)
    if why:
        print(f"nerfgrad nerf train: --device {name}: {why}", file=sys.stderr)
        raise SystemExit(2)
    return dev


def data_provenance(ds: Dataset, plan: BackgroundPlan) -> dict:
    """What the exported NeRF records about its data: the dataset's own summary (format, box,
    has_alpha, split, camera model, resolution, near/far), its name, and how the background was
    handled in training (which ``--background`` may have changed from the dataset's default)."""
    summary = ds.summary()
    prov = {"name": (ds.root.parent if ds.root.is_file() else ds.root).name, "format": summary.pop("flavour"),
            **{k: v for k, v in summary.items() if k != "root"},
            "background": plan.text, "background_mode": plan.mode}
    if ds.layout == "nerf-synthetic" and prov["name"] == "lego":
        prov["credit"] = "NeRF-synthetic lego (Mildenhall et al. 2020); the Lego model by Heinzelnisse, CC-BY-NC"
    return prov


def train(cfg: TrainConfig, export_dir: str | None = None) -> dict:
    torch.set_num_threads(cfg.threads)
    dev = training_device(cfg.device)  # a flag's error before any data is read
    # first, so that bad data leaves no run dir behind; the box is the data's (or --box), checked against the cameras
    ds = read_dataset(cfg.data, cfg.resolution, ("train",), box=cfg.box)
    views = ds.train
    outer = cfg.outer_on(views.alpha is not None)
    plan = background_plan(views.alpha is not None, cfg.background, outer=outer)
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    ckpt_path = run / "ckpt.pt"
    torch.manual_seed(cfg.seed)
    h, w = views.hw
    lo, hi = ds.box.lo, ds.box.hi
    near = ds.near_far[0] if cfg.near is None else cfg.near
    rcfg = RenderConfig(near=near, far=ds.near_far[1], samples=cfg.ray_samples, background=plan.render)
    if views.alpha is not None:  # each view's own intrinsics: an off-centre principal point carves where its rays go
        hull = visual_hull(views.alpha, views.c2w, views.intrinsics, res=cfg.grid_res, lo=lo, hi=hi)
    else:  # no masks: the whole box is live until refined from the network's density
        hull = OccupancyGrid.full(lo, hi, res=cfg.grid_res)
        print("[nerf] no visual hull (no alpha in the images): the occupancy grid starts full", flush=True)
    hull = hull.to(dev)
    grid = hull
    seen_min, sigma_cut = cfg.seen_min(views.alpha is not None), cfg.sigma_cut(views.alpha is not None)
    # the light training rays carried into each cell since the last refinement (--grid-seen-min)
    seen = torch.zeros(hull.occupied.shape, device=dev) if seen_min > 0 else None
    seen_whole = True  # False: resumed from a checkpoint without it, so the window holds only part of its steps
    o, d = views.rays()
    o, d, target = o.reshape(-1, 3).to(dev), d.reshape(-1, 3).to(dev), views.rgb.reshape(-1, 3).to(dev)
    # random backgrounds on RGBA data re-composite the target: rgb_white + (1 - alpha) (bg - 1) is the image on bg
    clear = None if views.alpha is None or plan.mode != "random" else (1.0 - views.alpha.reshape(-1, 1)).to(dev)
    # with an outer volume every ray is matter somewhere, inside the box or beyond it: all of them train
    hit = torch.arange(o.shape[0], device=dev) if outer else _hitting_rays(grid, o, d, rcfg)
    print(f"[nerf] {len(views.names)} views at {w}x{h}; box {list(lo)} .. {list(hi)} ({ds.box.source}); "
          f"occupancy grid {grid.res}^3 keeps {grid.occupied.float().mean().item():.1%} of the box; "
          f"{hit.numel()} of {o.shape[0]} rays cross it", flush=True)
    print(f"[nerf] background: {plan.text}", flush=True)

    schedule = table_schedule(cfg)
    model = make_model(cfg, lo, hi, outer=outer).to(dev)
    opt = make_optimizer(model, cfg)
    step, elapsed = 0, 0.0
    gen = torch.Generator().manual_seed(cfg.seed)
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False, map_location=dev)
        if ck["config"] != asdict(cfg):
            print("[nerf] note: resuming with a config that differs from the checkpoint's", flush=True)
        had_outer = checkpoint_outer(ck)
        if had_outer != outer:  # one line, not a state-dict traceback
            print(f"nerfgrad nerf train: {ckpt_path} was trained {'with' if had_outer else 'without'} an outer volume "
                  f"and --outer {cfg.outer} means {'one' if outer else 'none'} here: resume it with --outer "
                  f"{'on' if had_outer else 'off'}, or start a new --run-dir", file=sys.stderr)
            raise SystemExit(2)
        model = checkpoint_model(ck, cfg, lo, hi).to(dev)
        opt = make_optimizer(model, cfg)
        opt.load_state_dict(ck["optim"])
        step, elapsed = ck["step"], ck.get("elapsed_s", 0.0)
        gen.set_state(ck["rng"])
        if "grid" in ck:
            grid = OccupancyGrid(ck["grid"].to(dev), hull.lo, hull.hi)
        if seen is not None:
            seen_whole = ck.get("seen") is not None and ck["seen"].shape == seen.shape
            if seen_whole:
                seen = ck["seen"].to(dev).float()
        torch.set_rng_state(ck["torch_rng"].cpu())
        print(f"[nerf] resumed from {ckpt_path} at step {step}", flush=True)
    elif cfg.init == "stereo" and isinstance(model, GridNeRF):
        stereo_start(model, views, lo, hi, depth_out=run / STEREO_DEPTH if cfg.depth_prior > 0 else None)
    prior = None
    if cfg.depth_prior > 0:
        if not (run / STEREO_DEPTH).is_file():  # a run resumed with --depth-prior that was started without it
            cell = min(b - a for a, b in zip(lo, hi)) / (model.density_res - 1)
            depth, band = ray_targets(sweep(views, lo, hi), len(views.names), h, w, cell)
            torch.save({"depth": depth, "band": band}, run / STEREO_DEPTH)
        pk = torch.load(run / STEREO_DEPTH, weights_only=True)
        prior = (pk["depth"].to(dev), pk["band"].to(dev))
        print(f"[nerf] depth prior, weight {cfg.depth_prior:g}: {float((~torch.isnan(pk['depth'])).float().mean()):.0%} "
              "of the training rays have a trusted stereo depth", flush=True)

    lines = None
    if isinstance(model, GridNeRF) and cfg.free_space > 0:
        cell = min(b - a for a, b in zip(lo, hi)) / (cfg.density_res - 1)  # the full table's, not the start's
        try:
            lines = SightLines.from_capture(cfg.data, lo, hi, cell)
        except ValueError as e:  # a sparse model that proves nothing (nerfgrad.evidence.CaptureError): no lines
            print(f"[nerf] free-space loss off: {e}", flush=True)
        if lines is not None and len(lines) == 0:
            print("[nerf] free-space loss off: none of the capture's sight lines crosses the box", flush=True)
            lines = None
        elif lines is not None:
            lines = lines.to(dev)
            print(f"[nerf] free-space loss, weight {cfg.free_space:g}: {len(lines)} of the capture's {lines.lines} "
                  f"training sight lines cross the box (mean {lines.mean_span:.3f} world units inside it)", flush=True)

    def save_ckpt() -> None:
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optim": opt.state_dict(), "step": step, "elapsed_s": elapsed,
                    "rng": gen.get_state(), "grid": grid.occupied,
                    "seen": None if seen is None else seen.to(torch.float16), "torch_rng": torch.get_rng_state(), "config": asdict(cfg)}, tmp)
        tmp.replace(ckpt_path)
        (run / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")

    last_save = time.time()
    t_start = time.time() - elapsed
    bar = tqdm(total=cfg.steps, initial=step, desc="nerf", mininterval=15, dynamic_ncols=False, ncols=100)
    ema = None
    while step < cfg.steps:
        decay = (cfg.mlp_lr_final / cfg.mlp_lr) ** (step / cfg.steps)
        for g_ in opt.param_groups:
            g_["lr"] = g_["base_lr"] * decay
        lr = cfg.mlp_lr * decay
        idx = hit[torch.randint(hit.numel(), (cfg.batch_rays,), generator=gen).to(dev)]
        if plan.mode == "random":
            bg = torch.rand(idx.numel(), 3, generator=gen).to(dev)
            out = render_rays(model, grid, o[idx], d[idx], rcfg, perturb=True, background=bg)
            tgt = target[idx] if clear is None else target[idx] + clear[idx] * (bg - 1.0)
        else:
            out = render_rays(model, grid, o[idx], d[idx], rcfg, perturb=True)
            tgt = target[idx]
        loss = torch.mean((out["rgb"] - tgt) ** 2)
        mse = loss.detach()
        if isinstance(model, GridNeRF) and cfg.tv_weight > 0:
            loss = loss + cfg.tv_weight * model.total_variation()
        if isinstance(model, GridNeRF) and cfg.distortion_weight > 0:
            loss = loss + cfg.distortion_weight * distortion(out["weights"], out["t"], out["delta"]).mean()
        if lines is not None:
            loss = loss + cfg.free_space * lines.loss(model.density, SAMPLES, gen)
        if prior is not None:
            loss = loss + cfg.depth_prior * depth_prior(out["weights"], out["t"], prior[0][idx], prior[1][idx]).mean()
        if seen is not None:
            note_seen(seen, grid, o[idx], d[idx], out)
        opt.zero_grad(set_to_none=True)
        if loss.requires_grad:  # False only if no sampled point fell in an occupied cell
            loss.backward()
            opt.step()
        step += 1
        for at, dres, fres in schedule[1:]:
            if step == at and isinstance(model, GridNeRF):
                grow_tables(model, opt, dres, fres)
                tqdm.write(f"[nerf] step {step}: tables grown to {dres}^3 density, {fres}^3 features")
        if step >= cfg.grid_update_start and (step - cfg.grid_update_start) % cfg.grid_update_every == 0:
            lit_seen = seen if seen_whole else None
            grid = refine_grid(model, hull, sigma_cut, gen, seen=lit_seen, seen_min=seen_min)
            note = ""
            if not grid.occupied.any() and sigma_cut > SIGMA_MIN:  # refined before the rays raised anything
                grid = refine_grid(model, hull, SIGMA_MIN, gen, seen=lit_seen, seen_min=seen_min)
                note = f"; nothing raised above {sigma_cut:g} yet, so cut at {SIGMA_MIN:g}"
            seen_whole = True
            lit = "" if seen is None else f" ({(seen >= seen_min).float().mean().item():.2%} reached by the rays' light)"
            tqdm.write(f"[nerf] step {step}: grid refined to {grid.occupied.float().mean().item():.2%} of the box{lit}"
                       f"{note}")
            if seen is not None:
                seen.zero_()  # each refinement judges by the light of the field as it is now
        ema = mse.item() if ema is None else 0.98 * ema + 0.02 * mse.item()
        bar.set_postfix(loss=f"{ema:.5f}", psnr=f"{-10 * math.log10(ema):.2f}", lr=f"{lr:.1e}", refresh=False)
        bar.update(1)
        elapsed = time.time() - t_start
        if time.time() - last_save > cfg.checkpoint_every_s or step == cfg.steps:
            save_ckpt()
            last_save = time.time()
    bar.close()
    summary = {"steps": step, "wall_s": round(elapsed, 1), "final_train_loss_ema": ema,
               "final_train_psnr_ema_db": -10 * math.log10(ema) if ema else None,
               "hitting_rays": int(hit.numel()), "grid_fill": float(grid.occupied.float().mean()),
               "background": {"mode": plan.mode, "render": plan.render, "handling": plan.text}}
    (run / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if export_dir:
        grid_from = "the visual hull of the masks" if views.alpha is not None else "the full box (no alpha)"
        save_nerf(export_dir, model.cpu().eval(), grid.to("cpu"), rcfg,
                  extra={"training": {"config": asdict(cfg), "summary": summary},
                         "provenance": {"data": data_provenance(ds, plan),
                                        "method": f"{METHOD[cfg.model]}, occupancy grid from {grid_from} refined from "
                                                  "the network's density, CPU"}})
    return summary
