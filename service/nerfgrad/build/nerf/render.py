"""Volume rendering with stratified samples and empty-space skipping through an occupancy grid.

Why a grid and not coarse+fine: on 2 CPU cores every MLP evaluation counts. Hierarchical
sampling costs a second, coarse network pass on every ray; a binary occupancy grid seeded from
the visual hull of the training masks costs one table lookup per sample and lets the MLP run
only on the ~10% of samples that can hold matter. The grid is part of the model: density is
defined as zero outside it, for rendering and for baking alike, so what is rendered is what the
geometry head is trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from nerfgrad.model.nerf import NeRF


@dataclass
class OccupancyGrid:
    """A boolean grid over an axis-aligned box; cell (i,j,k) covers lo + (i,j,k+[0,1]) * size."""

    occupied: torch.Tensor  # (G, G, G) bool, indexed [ix, iy, iz]
    lo: torch.Tensor  # (3,)
    hi: torch.Tensor  # (3,)

    @staticmethod
    def full(lo: float = -1.5, hi: float = 1.5, res: int = 1) -> "OccupancyGrid":
        return OccupancyGrid(torch.ones(res, res, res, dtype=torch.bool), torch.full((3,), lo), torch.full((3,), hi))

    @property
    def res(self) -> int:
        return int(self.occupied.shape[0])

    def cell_centres(self) -> torch.Tensor:
        g = self.res
        t = (torch.arange(g, dtype=torch.float32) + 0.5) / g
        axes = [self.lo[a] + t * (self.hi[a] - self.lo[a]) for a in range(3)]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)  # (G,G,G,3)

    def lookup(self, x: torch.Tensor) -> torch.Tensor:
        """True where x lies in an occupied cell; False outside the box."""
        g = self.res
        u = (x - self.lo) / (self.hi - self.lo)
        inside = ((u >= 0) & (u < 1)).all(dim=-1)
        idx = (u.clamp(0, 1 - 1e-7) * g).long()
        occ = self.occupied[idx[..., 0], idx[..., 1], idx[..., 2]]
        return occ & inside

    def dilate(self, cells: int) -> "OccupancyGrid":
        if cells <= 0:
            return self
        k = 2 * cells + 1
        grown = F.max_pool3d(self.occupied[None, None].float(), k, stride=1, padding=cells)[0, 0] > 0
        return OccupancyGrid(grown, self.lo, self.hi)


def visual_hull(alpha: torch.Tensor, c2w: torch.Tensor, focal: float, res: int = 128,
                lo: float = -1.5, hi: float = 1.5, alpha_min: float = 0.02,
                pad_px: int = 2, dilate_cells: int = 1) -> OccupancyGrid:
    """Carve cells whose centre projects onto background (alpha < alpha_min) in any view.

    Conservative on purpose: masks are dilated by ``pad_px`` pixels and the grid by
    ``dilate_cells`` cells, so thin parts are never carved away; points that fall outside a
    view's frame are not carved by that view.
    """
    n, h, w = alpha.shape
    fg = F.max_pool2d((alpha >= alpha_min).float()[:, None], 2 * pad_px + 1, stride=1, padding=pad_px)[:, 0] > 0
    grid = OccupancyGrid(torch.ones(res, res, res, dtype=torch.bool), torch.full((3,), lo), torch.full((3,), hi))
    pts = grid.cell_centres().reshape(-1, 3)
    keep = torch.ones(pts.shape[0], dtype=torch.bool)
    for v in range(n):
        w2c = torch.linalg.inv(c2w[v])
        pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
        z = -pc[:, 2]
        px = focal * pc[:, 0] / z + 0.5 * w
        py = -focal * pc[:, 1] / z + 0.5 * h
        ix, iy = px.floor().long(), py.floor().long()
        inframe = (z > 0) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        hit = torch.ones_like(keep)
        hit[inframe] = fg[v, iy[inframe], ix[inframe]]
        keep &= hit
    grid.occupied = keep.reshape(res, res, res)
    return grid.dilate(dilate_cells)


def ray_box(o: torch.Tensor, d: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of rays through an axis-aligned box (t_near > t_far: a miss)."""
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    return torch.minimum(t0, t1).amax(-1), torch.maximum(t0, t1).amin(-1)


@dataclass(frozen=True)
class RenderConfig:
    near: float = 2.0
    far: float = 6.0
    samples: int = 128  # stratified samples per ray over its segment inside the grid box
    white_background: bool = True


def render_rays(model: NeRF, grid: OccupancyGrid, o: torch.Tensor, d: torch.Tensor, cfg: RenderConfig,
                perturb: bool) -> dict[str, torch.Tensor]:
    """Colour, opacity and expected depth of rays (R,3), evaluating the MLP only in occupied cells."""
    r, s = o.shape[0], cfg.samples
    tn, tf = ray_box(o, d, grid.lo, grid.hi)
    tn, tf = tn.clamp(min=cfg.near), tf.clamp(max=cfg.far)
    hit = tf > tn
    tf = torch.where(hit, tf, tn + 1e-3)
    u = torch.arange(s, dtype=torch.float32) / s
    u = u + (torch.rand(r, s) if perturb else 0.5) / s
    t = tn[:, None] + (tf - tn)[:, None] * u  # (R,S)
    delta = (tf - tn)[:, None] / s * torch.ones_like(t)
    x = o[:, None] + d[:, None] * t[..., None]
    mask = grid.lookup(x) & hit[:, None]
    sigma = torch.zeros(r, s)
    rgb = torch.zeros(r, s, 3)
    if mask.any():
        raw, c = model(x[mask], d[:, None].expand(-1, s, -1)[mask])
        sigma = sigma.masked_scatter(mask, torch.relu(raw))
        rgb = rgb.masked_scatter(mask[..., None].expand(-1, -1, 3), c)
    return composite(sigma, rgb, t, delta, cfg.white_background)


def composite(sigma: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, delta: torch.Tensor,
              white_background: bool) -> dict[str, torch.Tensor]:
    """The NeRF quadrature: w_i = T_i (1 - exp(-sigma_i delta_i)), T_i = prod_{j<i} exp(-sigma_j delta_j)."""
    tau = sigma * delta
    alpha = 1.0 - torch.exp(-tau)
    trans = torch.exp(-torch.cumsum(torch.cat((torch.zeros_like(tau[:, :1]), tau[:, :-1]), dim=1), dim=1))
    weights = alpha * trans
    acc = weights.sum(-1)
    color = (weights[..., None] * rgb).sum(-2)
    if white_background:
        color = color + (1.0 - acc[:, None])
    depth = (weights * t).sum(-1)
    return {"rgb": color, "acc": acc, "depth": depth, "weights": weights, "transmittance": trans}


@torch.no_grad()
def render_image(model: NeRF, grid: OccupancyGrid, c2w: torch.Tensor, h: int, w: int, focal: float,
                 cfg: RenderConfig, chunk: int = 8192) -> torch.Tensor:
    """(H, W, 3) render of one view, deterministic (mid-point samples)."""
    from nerfgrad.build.nerf.data import camera_rays

    o, d = camera_rays(c2w, h, w, focal)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    out = [render_rays(model, grid, o[i:i + chunk], d[i:i + chunk], cfg, perturb=False)["rgb"]
           for i in range(0, o.shape[0], chunk)]
    return torch.cat(out).reshape(h, w, 3).clamp(0, 1)
