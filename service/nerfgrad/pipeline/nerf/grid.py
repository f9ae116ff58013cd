"""A voxel-grid NeRF (DVGO-style, Sun et al. 2022) in pure torch: the fast representation.

Why a grid and not a bigger or longer MLP: on 2 CPU cores the vanilla NeRF spends almost all of
its time in its 8-layer MLP, once per sample and again backwards. Here the density *is* a table,
read by trilinear interpolation of the raw values and a softplus after it ("post-activation",
which keeps surfaces sharp inside a cell), and the colour is a small table of features read the
same way and decoded with the view direction by a 2-layer MLP. Far fewer steps reach the same
PSNR, because a cell's parameters are touched only by the rays through it (Lego: 31 dB in 1000
steps against the MLP's 27 dB in 5000; docs/training.md, "The grid NeRF").

The interpolation is a gather of the 8 corners with an ``index_add_`` backward
(:class:`_Trilinear`), because ``F.grid_sample``'s CPU backward was most of a first version's step.

The interface is the one rendering, refinement and the bake take from the MLP:
``density(x)`` (world points -> density per world unit; non-negative already, the renderer's
ReLU is a no-op) and ``forward(x, d) -> (density, rgb)``. Coordinates are world units of the
data's poses; the grid spans the box it was built over and is clamped outside it (rendering
never samples there: the occupancy grid covers the same box).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from nerfgrad.model.nerf import PositionalEncoding


@dataclass(frozen=True)
class GridNerfConfig:
    """Architecture of one grid NeRF; recorded as ``nerf.json``'s ``model`` (``kind: "grid"``)."""

    density_res: int = 160  # cells per axis of the density table (world cell = box / (res - 1))
    feature_res: int = 80  # cells per axis of the colour-feature table
    features: int = 12  # colour features per cell
    width: int = 64  # hidden units of the colour MLP (2 layers)
    dir_freqs: int = 4  # L for the view direction's encoding
    view_dependent: bool = True  # False: colour from position alone (a Lambertian scene), no direction input
    density_init: float = 1.0  # density per world unit at initialisation: above the trainer's refinement floor
    # (0.5), so a cell no ray has trained yet is never pruned; alpha ~1.6% per 0.016-unit sample
    lo: tuple[float, float, float] = (-1.5, -1.5, -1.5)  # world box the tables span
    hi: tuple[float, float, float] = (1.5, 1.5, 1.5)
    # the world beyond the box (:class:`OuterVolume`): a capture without masks sees it in every frame
    outer: bool = False
    outer_density_res: int = 64  # cells per axis of its density table over the contracted cube [-2, 2]^3
    outer_feature_res: int = 32
    outer_samples: int = 48  # samples per ray beyond the box

    kind = "grid"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lo"], d["hi"] = list(self.lo), list(self.hi)
        return {"kind": self.kind, **d}

    @staticmethod
    def from_dict(d: dict) -> "GridNerfConfig":
        known = {k: d[k] for k in GridNerfConfig.__dataclass_fields__ if k in d}
        for key in ("lo", "hi"):
            if key in known:
                known[key] = tuple(float(v) for v in known[key])
        return GridNerfConfig(**known)


class _Trilinear(torch.autograd.Function):
    """sum_c w_c table[idx_c] over a point's 8 corners; backward scatters into a dense gradient."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(idx, w)
        ctx.rows = table.shape[0]
        return torch.einsum("pcf,pc->pf", table[idx], w)

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        idx, w = ctx.saved_tensors
        grad = torch.zeros(ctx.rows, g.shape[1], dtype=g.dtype, device=g.device)
        grad.index_add_(0, idx.reshape(-1), (w[..., None] * g[:, None, :]).reshape(-1, g.shape[1]))
        return grad, None, None


def _corners(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 8) flat corner indices and trilinear weights of world points x (P, 3) in a res^3 table
    whose nodes sit on the box's corners and every (hi - lo) / (res - 1) between them."""
    u = ((x - lo) / (hi - lo)).clamp(0.0, 1.0) * (res - 1)
    i0 = u.floor().long().clamp(0, res - 2)
    f = u - i0
    base = (i0[:, 0] * res + i0[:, 1]) * res + i0[:, 2]
    offs = torch.tensor([(a * res + b) * res + c for a in (0, 1) for b in (0, 1) for c in (0, 1)], device=x.device)
    fx, fy, fz = f.unbind(-1)
    wx, wy, wz = (torch.stack((1 - v, v), -1) for v in (fx, fy, fz))
    w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)
    return base[:, None] + offs, w


class GridNeRF(nn.Module):
    """Density and view-dependent colour from two voxel tables and a small colour MLP."""

    def __init__(self, config: GridNerfConfig = GridNerfConfig(), density_res: int | None = None,
                 feature_res: int | None = None) -> None:
        """``density_res``/``feature_res``: the tables' sizes now, when a coarse-to-fine training
        starts them smaller than the config's (:meth:`grow`); the config's by default."""
        super().__init__()
        self.config = config
        c = config
        self.density_res = density_res or c.density_res
        self.feature_res = feature_res or c.feature_res
        self.density_grid = nn.Parameter(torch.zeros(self.density_res ** 3, 1))
        self.feature_grid = nn.Parameter(torch.zeros(self.feature_res ** 3, c.features))
        nn.init.uniform_(self.feature_grid, -1e-2, 1e-2)
        self.embed_dir = PositionalEncoding(c.dir_freqs)
        dir_dims = self.embed_dir.out_dims if c.view_dependent else 0
        self.rgb_net = nn.Sequential(nn.Linear(c.features + dir_dims, c.width), nn.ReLU(),
                                     nn.Linear(c.width, c.width), nn.ReLU(), nn.Linear(c.width, 3))
        self.register_buffer("lo", torch.tensor(c.lo, dtype=torch.float32), persistent=False)
        self.register_buffer("hi", torch.tensor(c.hi, dtype=torch.float32), persistent=False)
        self.outer = OuterVolume(c) if c.outer else None

    @property
    def scale(self) -> float:
        """density = softplus(raw + shift) * scale: raw is in units of one cell's optical depth, so an
        opaque cell is raw ~ 3 whatever the resolution (DVGO's voxel-step units), and Adam's steps
        (~ its learning rate in raw) reach a surface in tens of steps, not thousands."""
        c = self.config
        return (self.density_res - 1) / min(h - l for l, h in zip(c.lo, c.hi))

    @property
    def shift(self) -> float:
        return math.log(math.expm1(self.config.density_init / self.scale))

    @torch.no_grad()
    def grow(self, density_res: int, feature_res: int) -> None:
        """Resample both tables to these sizes, keeping the field: new density nodes take the
        density the old table renders there, features their trilinear value. The parameters are
        new tensors, so an optimiser must forget the old ones' state (:func:`~nerfgrad.pipeline.nerf.train.grow_tables`).

        Why coarse to fine: a fine table lets each camera of an inside-out capture paint its view on
        an opaque shell a few cells in front of it, which no other camera contradicts enough to undo
        (docs/training.md, "The room scene"); a coarse one cannot hold a shell that thin without
        blocking the other cameras. Measured there, it moves the matter out (0.38 of the true
        depth against 0.06), and is not enough alone."""
        def resample(table: torch.Tensor, old: int, new: int) -> torch.Tensor:
            vol = table.reshape(old, old, old, -1).permute(3, 0, 1, 2)[None]
            out = F.interpolate(vol, size=(new, new, new), mode="trilinear", align_corners=True)
            return out[0].permute(1, 2, 3, 0).reshape(new ** 3, -1).contiguous()

        raw = resample(self.density_grid.data, self.density_res, density_res)
        sigma = F.softplus(raw + self.shift) * self.scale  # what the old table renders at the new nodes
        self.density_res = density_res
        y = (sigma / self.scale).clamp_min(1e-30)
        raw = torch.where(y > 20, y, torch.log(torch.expm1(y))) - self.shift  # softplus^-1, then the new shift
        self.density_grid = nn.Parameter(raw.to(self.density_grid.dtype))
        self.feature_grid = nn.Parameter(resample(self.feature_grid.data, self.feature_res, feature_res))
        self.feature_res = feature_res

    def grid_parameters(self) -> list[nn.Parameter]:
        """The tables: trained with a far larger learning rate than the MLP (DVGO's 0.1 vs 1e-3)."""
        outer = [] if self.outer is None else self.outer.field.grid_parameters()
        return [self.density_grid, self.feature_grid, *outer]

    def mlp_parameters(self) -> list[nn.Parameter]:
        outer = [] if self.outer is None else self.outer.field.mlp_parameters()
        return [*self.rgb_net.parameters(), *outer]

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Density per world unit at world points x (..., 3), shape (...,); >= 0."""
        shape = x.shape[:-1]
        x = x.reshape(-1, 3)
        idx, w = _corners(x, self.lo, self.hi, self.density_res)
        raw = _Trilinear.apply(self.density_grid, idx, w)[:, 0]
        return (F.softplus(raw + self.shift) * self.scale).reshape(shape)

    def colour(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """rgb in [0, 1] (P, 3) at world points x (P, 3) seen along unit directions d (P, 3).

        Apart from :meth:`density` so that the renderer can decode colour only where a sample's
        compositing weight matters (:func:`nerfgrad.pipeline.nerf.render.render_rays`)."""
        idx, w = _corners(x, self.lo, self.hi, self.feature_res)
        feat = _Trilinear.apply(self.feature_grid, idx, w)
        if not self.config.view_dependent:
            return torch.sigmoid(self.rgb_net(feat))
        return torch.sigmoid(self.rgb_net(torch.cat((feat, self.embed_dir(d)), dim=-1)))

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(density (P,), rgb in [0, 1] (P, 3)) at world points x (P, 3) seen along unit directions d."""
        return self.density(x), self.colour(x, d)

    def total_variation(self) -> torch.Tensor:
        """Mean squared difference of neighbouring raw densities: suppresses haze and speckle that
        the colour loss cannot see (the lesson of the floor scene: PSNR does not measure geometry)."""
        n = self.density_res
        g = self.density_grid.view(n, n, n)
        tv = ((g[1:] - g[:-1]).pow(2).mean() + (g[:, 1:] - g[:, :-1]).pow(2).mean()
              + (g[:, :, 1:] - g[:, :, :-1]).pow(2).mean())
        return tv if self.outer is None else tv + self.outer.field.total_variation()


#: the contracted cube's half-size: the box maps onto [-1, 1]^3 and the rest of space into the shell up to 2
CONTRACTED = 2.0
#: the outer volume's fog at the start, per contracted unit: thin (a ray's light crosses the whole
#: shell at ~10% opacity), so the box's fog and the outer volume start on an equal footing and the
#: rays' parallax, not the start, decides which of them holds a wall
OUTER_DENSITY_INIT = 0.1


class OuterVolume(nn.Module):
    """Density and colour beyond the box, on a grid in mip-NeRF 360's contracted coordinates.

    Why: without masks every pixel is matter somewhere, and a NeRF that has only its box must
    paint the hall around it onto the box's faces, which the bake then serves as obstacles
    hanging in the robot's space and which keeps every cell of the box sampled (issue 38). Here
    what lies beyond the box is learnt beyond it. The box maps onto [-1, 1]^3 by its own centre
    and half-sizes per axis (u = (x - centre) / half); outside it the L-infinity contraction
    u -> (2 - 1/|u|_inf) u / |u|_inf (nerfacto's, with the box norm) folds all of space into the
    shell up to |u|_inf = 2, where a second, coarse :class:`GridNeRF` spans [-2, 2]^3 (its nodes
    inside the box are never read). Its density is optical depth per *contracted* unit, so a far
    wall is as easy to make opaque as a near one.

    The outer volume is never baked or served: the served box is what the bake sees, and space
    beyond it is an obstacle (decision 0017). It only takes the blame for colours that come from
    beyond the box.
    """

    def __init__(self, config: GridNerfConfig) -> None:
        super().__init__()
        c = CONTRACTED
        self.field = GridNeRF(GridNerfConfig(density_res=config.outer_density_res, feature_res=config.outer_feature_res,
                                             features=8, width=32, dir_freqs=2, view_dependent=config.view_dependent,
                                             density_init=OUTER_DENSITY_INIT, lo=(-c, -c, -c), hi=(c, c, c)))
        lo, hi = torch.tensor(config.lo, dtype=torch.float32), torch.tensor(config.hi, dtype=torch.float32)
        self.register_buffer("centre", (lo + hi) / 2, persistent=False)
        self.register_buffer("half_size", (hi - lo) / 2, persistent=False)
        self.samples = config.outer_samples

    def contract(self, x: torch.Tensor) -> torch.Tensor:
        """World points (..., 3) -> contracted coordinates in [-2, 2]^3 (the box itself -> [-1, 1]^3)."""
        u = (x - self.centre) / self.half_size
        n = u.abs().amax(-1, keepdim=True).clamp_min(1e-9)
        return torch.where(n <= 1.0, u, (CONTRACTED - 1.0 / n) * u / n)

    def density(self, xc: torch.Tensor) -> torch.Tensor:
        """Density per contracted unit at contracted points xc (P, 3)."""
        return self.field.density(xc)

    def colour(self, xc: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return self.field.colour(xc, d)
