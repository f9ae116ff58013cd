"""Density baking: the NeRF's density on a regular grid over the scene box, and the threshold
that turns it into obstacle points for the kd-tree ground truth (the paper's 125 * 10^6 samples).

Why this shape:
- Density is *defined* as zero outside the NeRF's occupancy grid (``grid.lookup``) and as
  ``relu(model.density(x))`` inside it, for rendering and baking alike. So the MLP runs only on
  the cells the grid keeps (a few per cent of the box); everything else is zero for free.
- The bake stores every cell with density >= ``floor`` (the lowest threshold of the sweep) as
  a flat uint32 cell index plus a float16 density: ~6 bytes a cell, in the work dir (runs/),
  so the threshold can be re-chosen and the ground truth rebuilt without touching the NeRF.
- The threshold is chosen by how well the kept points' silhouettes match the training masks:
  the density has no natural unit, the masks are the one geometric measurement the data set
  has. IoU is pooled over all pixels of all views used (sum of intersections over sum of unions).

Units: world (scene) units; cell centres are ``lo + (i + 0.5) * (hi - lo) / res`` per axis. The
grid spans the box the NeRF modelled (a build's data box, from the data or ``--box``), res cells
on every axis, so a box that is not a cube has cells of different edges per axis; ``lo`` and
``hi`` are one number each for a cube (the NeRF-synthetic [-1.5, 1.5]^3) or three. Why the data
box and not the cube around it: the NeRF's density is zero outside its box by definition, so the
margin between the box and the cube looked like seen empty space and was served as free
(issue 38). With ``exterior_occupied`` the ground truth treats everything outside the grid's box
as an obstacle (:meth:`~nerfgrad.groundtruth.PointCloudTruth.with_exterior`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from nerfgrad.groundtruth import PointCloudTruth
from nerfgrad.pipeline.nerf.render import OccupancyGrid
from nerfgrad.pipeline.nerf.views import Camera, intrinsics_of, pinhole_rays
from nerfgrad.pipeline.nerf.views import project as project_view
from nerfgrad.model.nerf import NeRF

BAKE_FILE = "baked.npz"


def axes3(v) -> np.ndarray:
    """A bound of the grid's box as three numbers (float64): one number is the same on every axis."""
    a = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))
    return a.copy()


def bound_of(v):
    """A bound as stored: one float where all three are equal (a cube, as bakes before the data box
    stored it), else a tuple of three."""
    a = axes3(v)
    return float(a[0]) if a[0] == a[1] == a[2] else tuple(float(x) for x in a)
#: where a camera's ray stops in :func:`observed_cells` given the density: transmittance 1/2, the
#: renders' median depth
SEEN_OPTICAL_DEPTH = math.log(2.0)


@dataclass(frozen=True)
class BakeConfig:
    """A res^3 grid of cell centres over the box lo..hi (one number: the same on every axis; or
    three, world units); 500 is the paper's 125 * 10^6 samples. ``exterior_occupied``: the ground
    truth counts everything outside the box as an obstacle (nothing there was modelled)."""

    res: int = 500
    lo: float | tuple[float, float, float] = -1.5
    hi: float | tuple[float, float, float] = 1.5
    floor: float = 0.5  # cells below this density are not stored (it is the lowest swept threshold)
    chunk: int = 131072  # MLP points per forward: bounds memory (~0.2 GB of activations)
    threads: int = 2
    device: str = "cpu"  # where the density is evaluated (`nerfgrad build --device cuda`); not part of the result
    exterior_occupied: bool = True

    def cell(self) -> float:
        """The longest cell edge (world units): the edge of every cell where the box is a cube."""
        return float(self.cells3().max())

    def cells3(self) -> np.ndarray:
        """The cell edge on each axis (3,), world units."""
        return (axes3(self.hi) - axes3(self.lo)) / self.res


@dataclass
class BakedDensity:
    """The sparse result of a bake: cells with density >= floor. Everything else has density < floor."""

    res: int
    lo: float | tuple[float, float, float]
    hi: float | tuple[float, float, float]
    floor: float
    cells: np.ndarray  # (N,) uint32 flat index i * res^2 + j * res + k, [ix, iy, iz] order
    sigma: np.ndarray  # (N,) float32 density (stored as float16)
    evaluated: int  # cells where the MLP ran (inside the occupancy grid)
    wall_s: float = 0.0
    #: the ground truth counts everything outside lo..hi as an obstacle (False: bakes from before
    #: the rule, loaded as they were made)
    exterior_occupied: bool = False

    @property
    def lo3(self) -> np.ndarray:
        return axes3(self.lo)

    @property
    def hi3(self) -> np.ndarray:
        return axes3(self.hi)

    def index(self, threshold: float | None = None) -> np.ndarray:
        """(M,3) int voxel indices of cells with density >= threshold (default: all stored)."""
        c = self.cells if threshold is None else self.cells[self.sigma >= threshold]
        return np.stack(np.unravel_index(c.astype(np.int64), (self.res,) * 3), axis=-1)

    def points(self, threshold: float | None = None) -> np.ndarray:
        """(M,3) float32 world cell centres of cells with density >= threshold."""
        return (self.lo3 + (self.index(threshold) + 0.5) * ((self.hi3 - self.lo3) / self.res)).astype(np.float32)

    def occupancy(self, threshold: float) -> np.ndarray:
        """Boolean (res,res,res) grid of the kept cells."""
        occ = np.zeros(self.res ** 3, dtype=bool)
        occ[self.cells[self.sigma >= threshold].astype(np.int64)] = True
        return occ.reshape((self.res,) * 3)

    def density_grid(self) -> np.ndarray:
        """Dense (res,res,res) float32 density per world unit; the cells below ``floor`` (not
        stored) are 0. For :func:`observed_cells`' transmittance: res 256 is 67 MB."""
        g = np.zeros(self.res ** 3, dtype=np.float32)
        g[self.cells.astype(np.int64)] = self.sigma
        return g.reshape((self.res,) * 3)

    def truth(self, threshold: float, workers: int = -1, seen: np.ndarray | None = None) -> PointCloudTruth:
        """The kd-tree ground truth over the kept cells (surface voxels + inside grid, exact);
        with ``seen`` (:func:`observed_cells`), every cell no camera saw counts as kept too; with
        ``exterior_occupied``, everything outside the grid's box is an obstacle."""
        if threshold < self.floor:
            raise ValueError(f"threshold {threshold} is below the bake's stored floor {self.floor}")
        occ = self.occupancy(threshold)
        if seen is not None:
            occ |= ~seen
        truth = PointCloudTruth.from_voxels(occ, self.lo3, self.hi3, workers=workers)
        return truth.with_exterior(self.lo3, self.hi3) if self.exterior_occupied else truth

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, cells=self.cells.astype(np.uint32), sigma=self.sigma.astype(np.float16),
                 meta=np.frombuffer(json.dumps({"res": self.res, "lo": self.lo, "hi": self.hi, "floor": self.floor,
                                                "evaluated": self.evaluated, "wall_s": self.wall_s,
                                                "exterior_occupied": self.exterior_occupied}).encode(), dtype=np.uint8))
        tmp.replace(path)
        return path

    @staticmethod
    def load(path: str | Path) -> "BakedDensity":
        with np.load(Path(path)) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            return BakedDensity(res=int(meta["res"]), lo=bound_of(meta["lo"]), hi=bound_of(meta["hi"]),
                                floor=float(meta["floor"]), cells=z["cells"].astype(np.uint32),
                                sigma=z["sigma"].astype(np.float32), evaluated=int(meta["evaluated"]),
                                wall_s=float(meta.get("wall_s", 0.0)),
                                exterior_occupied=bool(meta.get("exterior_occupied", False)))


@torch.no_grad()
def bake_density(model: NeRF, grid: OccupancyGrid, cfg: BakeConfig = BakeConfig(), progress: bool = True) -> BakedDensity:
    """Sigma at every cell centre of a cfg.res^3 grid, one x-slab at a time (bounded memory)."""
    torch.set_num_threads(cfg.threads)
    t0 = time.time()
    res = cfg.res
    dev = next(iter(model.parameters()), torch.empty(0)).device  # the model's device: `nerfgrad build --device cuda`
    if res > 2 ** 10:
        raise ValueError(f"res={res}: flat cell indices must fit uint32 (res <= 1024)")
    lo3, cell3 = axes3(cfg.lo), cfg.cells3()
    tx, ty, tz = (torch.from_numpy(lo3[a] + (np.arange(res) + 0.5) * cell3[a]).float() for a in range(3))
    yz = torch.stack(torch.meshgrid(ty, tz, indexing="ij"), dim=-1).reshape(-1, 2)  # (res^2, 2): [y, z] of one x-slab
    slab = max(1, cfg.chunk // (res * res))  # x-slabs per step
    cells_out, sig_out, evaluated = [], [], 0
    bar = tqdm(total=res, desc=f"bake {res}^3", disable=not progress, mininterval=5, ncols=100, unit="slab")
    for i0 in range(0, res, slab):
        i1 = min(res, i0 + slab)
        xs = tx[i0:i1]
        pts = torch.cat((xs.repeat_interleave(yz.shape[0])[:, None], yz.repeat(i1 - i0, 1)), dim=-1)
        live = grid.lookup(pts).nonzero().squeeze(-1)  # density is zero outside the grid by definition
        evaluated += live.numel()
        for c0 in range(0, live.numel(), cfg.chunk):
            idx = live[c0:c0 + cfg.chunk]
            s = torch.relu(model.density(pts[idx].to(dev))).cpu()
            keep = s >= cfg.floor
            cells_out.append((idx[keep] + i0 * res * res).numpy().astype(np.uint32))
            sig_out.append(s[keep].numpy())
        bar.update(i1 - i0)
        bar.set_postfix(evaluated=evaluated, kept=sum(len(c) for c in cells_out), refresh=False)
    bar.close()
    cells = np.concatenate(cells_out) if cells_out else np.zeros(0, np.uint32)
    # rounded to the stored float16 so that a fresh bake and a reloaded one threshold identically
    sigma = np.concatenate(sig_out).astype(np.float16).astype(np.float32) if sig_out else np.zeros(0, np.float32)
    return BakedDensity(res=res, lo=bound_of(cfg.lo), hi=bound_of(cfg.hi), floor=cfg.floor, cells=cells, sigma=sigma,
                        evaluated=evaluated, wall_s=round(time.time() - t0, 1), exterior_occupied=cfg.exterior_occupied)


# --- threshold choice -------------------------------------------------------------------------

def project(points: torch.Tensor, c2w: torch.Tensor, focal: Camera, h: int, w: int) -> torch.Tensor:
    """Flat pixel index (N,) of world points in a pinhole view (OpenGL c2w, camera looks down -z); -1 off-frame.

    The data reader's camera model (``views.project``): ``focal`` is one focal length (a centred
    pinhole) or the view's fx, fy, cx, cy in pixels.
    """
    return project_view(points, c2w, intrinsics_of(focal, 1, h, w)[0], h, w)


def max_density_images(points: np.ndarray, sigma: np.ndarray, c2w: torch.Tensor, focal: Camera, h: int, w: int,
                       progress: bool = False) -> torch.Tensor:
    """(V, H, W): per pixel, the largest density among the points that project onto it (0: none).

    A pixel is in the silhouette of {sigma >= t} iff this value is >= t, so one projection
    pass serves every threshold of the sweep.
    """
    pts = torch.from_numpy(np.asarray(points, dtype=np.float32))
    sig = torch.from_numpy(np.asarray(sigma, dtype=np.float32))
    k = intrinsics_of(focal, c2w.shape[0], h, w)  # one row per view: per-frame intrinsics project as their rays go
    out = torch.zeros(c2w.shape[0], h * w)
    for v in tqdm(range(c2w.shape[0]), desc="silhouettes", disable=not progress, mininterval=5, ncols=100):
        pix = project_view(pts, c2w[v], k[v], h, w)
        ok = pix >= 0
        out[v].scatter_reduce_(0, pix[ok], sig[ok], reduce="amax", include_self=True)
    return out.reshape(-1, h, w)


def silhouette_iou(maxsig: torch.Tensor, masks: torch.Tensor, thresholds: list[float]) -> list[float]:
    """Pooled IoU between {maxsig >= t} and the boolean masks, for each threshold t."""
    ious = []
    for t in thresholds:
        pred = maxsig >= t
        inter = (pred & masks).sum().item()
        union = (pred | masks).sum().item()
        ious.append(inter / union if union else 1.0)
    return ious


@dataclass
class ThresholdChoice:
    """The sweep and the chosen density threshold, with the rule that chose it."""

    thresholds: list[float]
    iou: list[float]
    kept_cells: list[int]  # per threshold
    chosen: float
    chosen_iou: float
    kept: int  # cells kept at the chosen threshold
    rule: str
    views: int
    resolution: int
    mask_alpha: float
    held_out: dict = field(default_factory=dict)  # {"split", "views", "iou"} at the chosen threshold

    def to_dict(self) -> dict:
        return asdict(self)


def sweep_thresholds(baked: BakedDensity, n: int = 17) -> list[float]:
    """Log-spaced from the bake's floor to the 99.9th percentile of the stored densities."""
    top = float(np.quantile(baked.sigma, 0.999)) if len(baked.sigma) else 2 * baked.floor
    top = max(top, 2 * baked.floor)
    return [float(f"{t:.4g}") for t in np.geomspace(baked.floor, top, n)]


def choose_threshold(baked: BakedDensity, alpha: torch.Tensor, c2w: torch.Tensor, focal: Camera,
                     thresholds: list[float] | None = None, mask_alpha: float = 0.5, tie: float = 0.002,
                     refine: int = 8, progress: bool = True) -> ThresholdChoice:
    """Pick the threshold whose kept cells best reproduce the masks (alpha >= mask_alpha).

    Rule: the largest pooled IoU; thresholds within ``tie`` of it count as tied and the lowest
    of them wins, because for planning an extra obstacle is safer than a missing one. The
    log-spaced sweep is refined once with ``refine`` more values between the best one's
    neighbours (the IoU curve can fall steeply just past its peak).
    """
    if len(baked.cells) == 0:
        raise ValueError(f"the bake kept no cell above its floor {baked.floor}: nothing to threshold")
    thresholds = sorted(thresholds or sweep_thresholds(baked))
    if thresholds[0] < baked.floor:
        raise ValueError(f"threshold {thresholds[0]} is below the bake's floor {baked.floor}")
    _, h, w = alpha.shape
    maxsig = max_density_images(baked.points(), baked.sigma, c2w, focal, h, w, progress=progress)
    masks = alpha >= mask_alpha
    ious = silhouette_iou(maxsig, masks, thresholds)
    if refine and len(thresholds) >= 3:
        b = int(np.argmax(ious))
        lo_t, hi_t = thresholds[max(b - 1, 0)], thresholds[min(b + 1, len(thresholds) - 1)]
        extra = [float(f"{t:.4g}") for t in np.geomspace(lo_t, hi_t, refine + 2)[1:-1]]
        extra = [t for t in extra if t not in thresholds]
        thresholds = sorted(thresholds + extra)
        ious = silhouette_iou(maxsig, masks, thresholds)
    best = max(ious)
    chosen_i = next(i for i, v in enumerate(ious) if v >= best - tie)
    kept = [int((baked.sigma >= t).sum()) for t in thresholds]
    return ThresholdChoice(thresholds=thresholds, iou=[round(v, 5) for v in ious], kept_cells=kept,
                           chosen=thresholds[chosen_i], chosen_iou=round(ious[chosen_i], 5), kept=kept[chosen_i],
                           rule=f"max pooled silhouette IoU vs masks alpha>={mask_alpha}; ties within {tie} -> lowest threshold",
                           views=int(alpha.shape[0]), resolution=int(w), mask_alpha=mask_alpha)


def held_out_iou(baked: BakedDensity, threshold: float, alpha: torch.Tensor, c2w: torch.Tensor, focal: Camera,
                 mask_alpha: float = 0.5) -> float:
    """Pooled silhouette IoU of the kept cells on other views (e.g. the test split): a check, not a choice."""
    _, h, w = alpha.shape
    sel = baked.sigma >= threshold
    maxsig = max_density_images(baked.points(threshold), baked.sigma[sel], c2w, focal, h, w)
    return round(silhouette_iou(maxsig, alpha >= mask_alpha, [threshold])[0], 5)


def alpha_per_sample(sigma: float, delta: float) -> float:
    """Opacity 1 - exp(-sigma * delta) of one render sample of length delta: what a threshold means."""
    return 1.0 - math.exp(-sigma * delta)


# --- the threshold without masks: the rendered surface -------------------------------------------

#: rays marched to choose a threshold without masks (spread over every training view), and the
#: least share of the capture's sparse points in the box that the kept cells must touch
SURFACE_RAYS = 20000
SPARSE_COVER_MIN = 0.9
#: a ray's distance from its first kept cell to its rendered surface counts at most this many cells
#: (a ray whose surface the threshold misses altogether is one miss, not the box's length); means
#: within this share of a cell of the least are tied (the lowest threshold wins)
ERROR_CLIP_CELLS = 10.0
TIE_CELLS = 0.05


@dataclass
class SurfaceChoice:
    """The threshold of a capture without masks (:func:`surface_threshold`): the sweep, each
    threshold's median distance from a ray's first kept cell to its rendered surface, and the
    sparse points' check."""

    thresholds: list[float]
    depth_error: list[float]  # per threshold, world units, mean over the rays that render a surface (clipped)
    kept_cells: list[int]
    chosen: float
    kept: int
    rule: str
    rays: int  # marched
    surface_rays: int  # of them, whose accumulated opacity reaches 1/2 inside the box
    by_opacity: float  # the threshold the rendered surface alone chose
    sparse: dict = field(default_factory=dict)  # {"points", "covered": per threshold, "lowered"}; empty: none

    def to_dict(self) -> dict:
        return asdict(self)


def _march(sigma: torch.Tensor, lo: np.ndarray, hi: np.ndarray, o: torch.Tensor, d: torch.Tensor,
           step: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(R, S) density at steps of ``step`` along rays through the box (nearest cell; 0 outside
    the ray's segment in the box), the steps' distances (R, S), and each ray's exit distance (R,)."""
    res = sigma.shape[0]
    lo_t, hi_t = torch.from_numpy(lo).float(), torch.from_numpy(hi).float()
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0 = ((lo_t - o) * inv).minimum((hi_t - o) * inv).amax(-1).clamp(min=0.0)
    t1 = ((lo_t - o) * inv).maximum((hi_t - o) * inv).amin(-1)
    n = int(math.ceil(float(np.linalg.norm(hi - lo)) / step)) + 1
    t = t0[:, None] + (torch.arange(n, dtype=torch.float32) + 0.5) * step
    x = o[:, None] + d[:, None] * t[..., None]
    ijk = ((x - lo_t) / (hi_t - lo_t) * res).floor().long().clamp(0, res - 1)
    s = sigma[ijk[..., 0], ijk[..., 1], ijk[..., 2]]
    return torch.where(t < t1[:, None], s, torch.zeros_like(s)), t, t1


def sparse_cover(baked: BakedDensity, thresholds: list[float], points: np.ndarray) -> tuple[int, list[float]]:
    """Of the sparse points inside the bake's box, how many, and per threshold the share whose
    cell or one of its 26 neighbours is kept: matter where the capture triangulated a surface."""
    lo, hi = baked.lo3, baked.hi3
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[((p >= lo) & (p < hi)).all(1)]
    if len(p) == 0:
        return 0, []
    ijk = np.clip(((p - lo) / (hi - lo) * baked.res).astype(np.int64), 0, baked.res - 1)
    dense = torch.from_numpy(baked.density_grid())[None, None]
    near = torch.nn.functional.max_pool3d(dense, 3, stride=1, padding=1)[0, 0].numpy()  # the 27 cells' top density
    top = near[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    return len(p), [round(float((top >= t).mean()), 5) for t in thresholds]


def surface_threshold(baked: BakedDensity, c2w: torch.Tensor, camera: Camera, h: int, w: int,
                      points: np.ndarray | None = None, thresholds: list[float] | None = None,
                      rays: int = SURFACE_RAYS, seed: int = 0) -> SurfaceChoice:
    """The density threshold of a capture without masks, from its training rays and, where given,
    its sparse points (world units of the bake's frame).

    Rule: along each of ``rays`` training rays (pixels drawn at random from every view) the baked
    density is marched in steps of a cell, and the ray's rendered surface is where its
    accumulated opacity crosses 1/2 (optical depth ln 2). A threshold puts the ray's surface at
    its first kept cell; the one chosen makes that nearest the rendered surface, mean over the
    rays that render one, each ray's distance clipped at ``ERROR_CLIP_CELLS`` (ties within
    ``TIE_CELLS`` of a cell: the lowest threshold, an extra obstacle being safer than a missing one). Haze is why not "the density where the opacity crosses": a ray that
    gathers its opacity from a long faint haze would call the haze a surface.

    The check: the capture's sparse points are on real surfaces, so the kept cells should touch
    them. Where fewer than ``SPARSE_COVER_MIN`` of the points in the box have a kept cell among
    their cell's 27, the threshold is lowered to the largest swept one at which that many do (the
    lowest swept one if none does); the record says so."""
    if len(baked.cells) == 0:
        raise ValueError(f"the bake kept no cell above its floor {baked.floor}: nothing to threshold")
    thresholds = sorted(thresholds or sweep_thresholds(baked, 25))
    lo, hi = baked.lo3, baked.hi3
    step = float(((hi - lo) / baked.res).min())
    sigma = torch.from_numpy(baked.density_grid())
    n_views = c2w.shape[0]
    k = intrinsics_of(camera, n_views, h, w).float()
    gen = torch.Generator().manual_seed(seed)
    view = torch.randint(n_views, (rays,), generator=gen)
    px = torch.rand(rays, 2, generator=gen) * torch.tensor([float(w), float(h)])
    th = torch.tensor(thresholds, dtype=torch.float32)
    errs, surf = [], 0
    for i in range(0, rays, 2048):
        v, uv = view[i:i + 2048], px[i:i + 2048]
        kk = k[v]
        # camera-space direction (OpenGL: x right, y up, looking down -z), then to the world
        dc = torch.stack(((uv[:, 0] - kk[:, 2]) / kk[:, 0], -(uv[:, 1] - kk[:, 3]) / kk[:, 1],
                          -torch.ones(len(v))), -1)
        rot = c2w[v, :3, :3].float()
        d = torch.einsum("rij,rj->ri", rot, dc)
        d = d / d.norm(dim=-1, keepdim=True)
        o = c2w[v, :3, 3].float()
        s, t, t1 = _march(sigma, lo, hi, o, d, step)
        tau = torch.cumsum(s * step, -1)
        crossed = tau[:, -1] >= math.log(2.0)
        if not crossed.any():
            continue
        s, t, t1, tau = s[crossed], t[crossed], t1[crossed], tau[crossed]
        surf += int(crossed.sum())
        # each step's density holds over [t - step/2, t + step/2]; tau is the optical depth at its end
        j = torch.searchsorted(tau, torch.full((len(t), 1), math.log(2.0))).clamp(max=t.shape[1] - 1)
        t_half = (t.gather(1, j) + 0.5 * step
                  - (tau.gather(1, j) - math.log(2.0)) / s.gather(1, j).clamp_min(1e-12))
        first = torch.searchsorted(torch.cummax(s, -1).values, th[None].expand(len(s), -1).contiguous())
        hit_t = torch.where(first < t.shape[1], t.gather(1, first.clamp(max=t.shape[1] - 1)) - 0.5 * step,
                            t1[:, None])
        errs.append((hit_t - t_half).abs().clamp(max=ERROR_CLIP_CELLS * step))
    if not errs:
        raise ValueError("no training ray's accumulated opacity reaches 1/2 inside the box: the bake renders no "
                         "surface to choose a threshold from; pass --threshold SIGMA")
    med = torch.cat(errs).mean(0)
    best = float(med.min())
    chosen_i = int(next(j for j in range(len(thresholds)) if float(med[j]) <= best + TIE_CELLS * step))
    by_opacity = thresholds[chosen_i]
    kept = [int((baked.sigma >= t).sum()) for t in thresholds]
    rule = (f"the rendered surface: the threshold whose first kept cell along {surf} training rays lies nearest "
            f"where their accumulated opacity crosses 1/2 (mean distance, each ray's clipped at "
            f"{ERROR_CLIP_CELLS:g} cells; within {TIE_CELLS:g} of a cell of the least, the lowest)")
    sparse: dict = {}
    if points is not None:
        n_in, covered = sparse_cover(baked, thresholds, points)
        sparse = {"points": n_in, "covered": covered, "min_share": SPARSE_COVER_MIN, "lowered": False}
        if n_in and covered[chosen_i] < SPARSE_COVER_MIN:
            ok = [j for j in range(chosen_i) if covered[j] >= SPARSE_COVER_MIN]
            chosen_i = ok[-1] if ok else 0
            sparse["lowered"] = True
            rule += (f"; lowered to {thresholds[chosen_i]:g}, where {covered[chosen_i]:.1%} of the capture's {n_in} "
                     f"sparse points in the box touch a kept cell ({covered[thresholds.index(by_opacity)]:.1%} at "
                     f"{by_opacity:g})")
        elif n_in:
            rule += f"; {covered[chosen_i]:.1%} of the capture's {n_in} sparse points in the box touch a kept cell"
    return SurfaceChoice(thresholds=thresholds, depth_error=[round(float(v), 5) for v in med], kept_cells=kept,
                         chosen=thresholds[chosen_i], kept=kept[chosen_i], rule=rule, rays=rays, surface_rays=surf,
                         by_opacity=by_opacity, sparse=sparse)


# --- what the cameras saw ---------------------------------------------------------------------


class _Bricks:
    """The free cells of a grid grouped in bricks of ``B``^3 cells, with each brick's count of cells
    no camera has seen yet: :func:`observed_cells` projects only the unseen cells of bricks a
    camera's frustum can hold."""

    B = 8

    def __init__(self, free: torch.Tensor, res: int, lo3: np.ndarray, cell3: np.ndarray) -> None:
        nb = -(-res // self.B)
        i, j, kk = torch.unravel_index(free, (res,) * 3)
        brick = ((i // self.B) * nb + j // self.B) * nb + kk // self.B
        order = torch.argsort(brick, stable=True)
        self.free, self.brick = free[order], brick[order]
        self.count = torch.bincount(self.brick, minlength=nb ** 3)
        self.start = torch.cumsum(self.count, 0) - self.count
        self.unseen = self.count.clone()
        b = torch.arange(nb ** 3)
        bijk = torch.stack(torch.unravel_index(b, (nb,) * 3), -1).to(torch.float64)
        self.centre = torch.from_numpy(lo3) + (bijk + 0.5) * self.B * torch.from_numpy(cell3)
        # every cell centre of a brick is within this of the brick's centre (the brick's half
        # diagonal), with slack for float32 rounding in the projection
        self.radius = 0.5 * self.B * float(np.linalg.norm(cell3)) * (1 + 1e-3) + 1e-6

    def candidates(self, c2w: torch.Tensor, k: tuple[float, float, float, float], h: int, w: int,
                   seen: torch.Tensor) -> torch.Tensor:
        """Indices of the unseen cells in the bricks whose bounding sphere meets the view frustum
        (OpenGL camera ``c2w``, pinhole ``k`` = fx, fy, cx, cy of an h x w frame)."""
        fx, fy, cx, cy = k
        live = (self.unseen > 0).nonzero().squeeze(-1)
        if fx > 0 and fy > 0:
            w2c = torch.linalg.inv(c2w.double())
            pc = self.centre[live] @ w2c[:3, :3].T + w2c[:3, 3]
            x, y, zf = pc[:, 0], pc[:, 1], -pc[:, 2]  # zf: depth in front of the camera
            planes = torch.tensor([[fx, 0.0, cx], [-fx, 0.0, w - cx], [0.0, -fy, cy], [0.0, fy, h - cy],
                                   [0.0, 0.0, 1.0]], dtype=torch.float64)
            planes = planes / planes.norm(dim=-1, keepdim=True)  # each side of the frame, and the camera's plane
            dist = torch.stack([x, y, zf], -1) @ planes.T
            live = live[(dist >= -self.radius).all(-1)]
        n = self.count[live]
        if n.numel() == 0:
            return torch.zeros(0, dtype=torch.long)
        first = torch.repeat_interleave(self.start[live] - (torch.cumsum(n, 0) - n), n)
        idx = first + torch.arange(int(n.sum()))
        return idx[~seen[idx]]

    def mark(self, idx: torch.Tensor) -> None:
        """The cells at ``idx`` (brick order) are now seen."""
        self.unseen -= torch.bincount(self.brick[idx], minlength=self.unseen.numel())

def observed_cells(occ: np.ndarray, lo, hi, c2w: torch.Tensor | np.ndarray, k: torch.Tensor,
                   h: int, w: int, progress: bool = False, sigma: np.ndarray | None = None,
                   optical_depth: float = SEEN_OPTICAL_DEPTH, accelerate: bool = True) -> np.ndarray:
    """(res, res, res) bool: the free cells of ``occ`` that at least one camera sees, by the
    occupancy's own occlusion. Cameras as the data reader gives them: OpenGL camera-to-world poses
    ``c2w`` (V, 4, 4) and per-view pinholes ``k`` (V, 4: fx, fy, cx, cy in pixels of an h x w
    frame; :func:`nerfgrad.pipeline.nerf.views.intrinsics_of`).

    Why: a NeRF knows only what its cameras saw. A region no training ray reached (behind a wall,
    under a table, inside a hollow shell, outside every frustum) holds no density because nothing
    was ever there to see, and a distance built on it claims clearance nobody measured. Treating
    unseen cells as occupied (``occ | ~observed``) makes the served distance conservative there.

    With ``sigma`` (the density on the same grid, per world unit: :meth:`BakedDensity.density_grid`)
    a ray also stops where the density it has crossed reaches ``optical_depth`` (ln 2: transmittance
    1/2, the renderer's median depth), whichever comes first. Why: a wall the NeRF made faint, below
    the threshold but opaque in the renders, is not in ``occ``; marched through ``occ`` alone the
    rays pass it and call the space behind it seen (the room scene: everything outside its walls).
    Its transmittance stops them where the renders put the surface. A ray can only stop earlier, so
    this never calls more cells seen than ``occ`` alone does.

    How: per camera, a ray through every pixel centre is marched through ``occ`` one cell at a
    time to its first occupied cell (a depth map); a free cell is seen when its centre projects
    into the frame and is nearer the camera than that pixel's depth by more than one cell. Cells
    already seen are not tested again. Conservative: a cell counts as seen only on this evidence
    (the one-cell margin, and pixels coarser than cells, err towards "not seen").

    ``lo`` and ``hi`` are the grid's box (one number each for a cube, or three): the rays march
    in steps of the shortest cell edge, and the margin is the longest.

    ``accelerate`` (the default; off, the plain algorithm above, which the tests hold it to) changes
    the cost, never the answer, by two shortcuts, each skipping only work whose outcome is known:

    - without ``sigma``, a ray leaps over empty space: from a sample whose cell centre is a
      distance D from the nearest occupied cell centre (one Euclidean distance transform of
      ``occ``, made once), every sample nearer than D minus a cell diagonal lies in a free cell,
      so the march goes on at the first sample beyond. The samples are the same lattice and the
      skipped ones are free, so each ray stops at the very sample the cell-by-cell march stops at.
      (With ``sigma`` every sample's density counts, and the march visits all.)
    - the free cells are held in bricks of 8^3, and a camera projects only the unseen cells of
      bricks whose bounding sphere meets its view frustum: a cell outside every side plane is
      outside the frame whatever the depth map says.

    Why: the plain march and projection cost 2 to 4 s a camera at 256^3 (``bench.unseen_march``),
    so a build marched 48 of a room capture's 300 cameras, and space only the others saw stayed
    occupied: every failed plan on the room splat started or ended there."""
    res = occ.shape[0]
    lo3, hi3 = axes3(lo), axes3(hi)
    cell3 = (hi3 - lo3) / res
    step, margin = float(cell3.min()), float(cell3.max())
    lo_t, cell_t = torch.from_numpy(lo3).float(), torch.from_numpy(cell3).float()
    lo_b, hi_b = lo_t, torch.from_numpy(hi3).float()
    occ_t = torch.from_numpy(np.ascontiguousarray(occ)).reshape(-1)
    if sigma is not None and sigma.shape != occ.shape:
        raise ValueError(f"sigma's grid {sigma.shape} is not the occupancy's {occ.shape}")
    # density times the step: the optical depth a ray gathers crossing one step
    tau_t = None if sigma is None else (torch.from_numpy(np.ascontiguousarray(sigma, dtype=np.float32)).reshape(-1) * step)
    free = torch.from_numpy(np.flatnonzero(~occ.reshape(-1)))
    bricks = _Bricks(free, res, lo3, cell3) if accelerate else None
    if bricks is not None:
        free = bricks.free  # in brick order
    centres = (lo_t + (torch.stack(torch.unravel_index(free, (res,) * 3), -1).to(torch.float32) + 0.5) * cell_t)
    seen = torch.zeros(free.numel(), dtype=torch.bool)
    c2w = torch.as_tensor(np.asarray(c2w), dtype=torch.float32)
    k = torch.as_tensor(k, dtype=torch.float64).reshape(-1, 4).expand(c2w.shape[0], 4)
    steps = int(math.ceil(float(np.linalg.norm(hi3 - lo3)) / step)) + 2
    leap_t = None  # per cell: how many samples past this one are certainly in free cells
    if accelerate and tau_t is None:
        from scipy.ndimage import distance_transform_edt

        if occ.any():
            free_d = distance_transform_edt(~occ, sampling=cell3).astype(np.float32)  # world units, centre to centre
        else:
            free_d = np.full(occ.shape, np.float32(steps * step * 2))
        leap = np.floor((free_d - np.float32(np.linalg.norm(cell3))) / np.float32(step))
        leap_t = torch.from_numpy(np.clip(leap, 1, steps).astype(np.int32).reshape(-1))
        del free_d, leap
    for v in tqdm(range(c2w.shape[0]), desc="cameras", disable=not progress, mininterval=5, ncols=100):
        if bool(seen.all()):  # every free cell seen: no camera can add one
            break
        fx, fy, cx, cy = (float(t) for t in k[v])
        o, d = pinhole_rays(c2w[v], h, w, fx, fy, cx, cy)
        origin, d = o.reshape(-1, 3)[0], d.reshape(-1, 3)
        # box entry and exit (slab method), then march cell by cell to the first occupied cell
        inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        t0 = ((lo_b - origin) * inv).minimum((hi_b - origin) * inv).amax(-1).clamp(min=0.0)
        t1 = ((lo_b - origin) * inv).maximum((hi_b - origin) * inv).amin(-1)
        depth = torch.full((d.shape[0],), float("inf"))
        alive = (t1 > t0).nonzero().squeeze(-1)
        crossed = torch.zeros(alive.numel())  # optical depth gathered so far, per alive ray
        at = torch.zeros(alive.numel())  # the sample each alive ray is at: t = t0 + (at + 1/2) step
        for _ in range(steps):
            if alive.numel() == 0:
                break
            t = t0[alive] + (at + 0.5) * step
            inside = t < t1[alive]
            ijk = ((origin + d[alive] * t[:, None] - lo_t) / cell_t).floor().long().clamp(0, res - 1)
            flat = (ijk[:, 0] * res + ijk[:, 1]) * res + ijk[:, 2]
            hit = occ_t[flat]
            if tau_t is not None:
                crossed = crossed + tau_t[flat]
                hit = hit | (crossed >= optical_depth)
            hit &= inside
            depth[alive[hit]] = t[hit]
            go = ~hit & inside
            at = at + (1 if leap_t is None else leap_t[flat])
            alive, crossed, at = alive[go], crossed[go], at[go]
        todo = (~seen).nonzero().squeeze(-1) if bricks is None else bricks.candidates(c2w[v], (fx, fy, cx, cy), h, w, seen)
        q = centres[todo]
        pix = project_view(q, c2w[v], k[v], h, w)
        ok = pix >= 0
        ok &= (q - origin).norm(dim=-1) < depth[pix.clamp(min=0)] - margin
        seen[todo[ok]] = True
        if bricks is not None:
            bricks.mark(todo[ok])
    out = np.zeros(res ** 3, dtype=bool)
    out[free.numpy()[seen.numpy()]] = True
    return out.reshape((res,) * 3)
