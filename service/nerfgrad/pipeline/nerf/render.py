"""Volume rendering with stratified samples and empty-space skipping through an occupancy grid.

Why a grid and not coarse+fine: on 2 CPU cores every MLP evaluation counts. Hierarchical
sampling costs a second, coarse network pass on every ray; a binary occupancy grid seeded from
the visual hull of the training masks costs one table lookup per sample and lets the MLP run
only on the ~10% of samples that can hold matter. The grid is part of the model: density is
defined as zero outside it, for rendering and for baking alike, so what is rendered is what the
geometry head is trained on.

Where a ray is sampled: over its segment inside the grid's box (the data set's scene box, world
units), cut to [near, far] from the camera. NeRF-synthetic keeps the NeRF paper's near/far, 2 and
6; other data sets take the box alone (near 0, far infinite), so the box is what bounds a ray
(:attr:`nerfgrad.pipeline.nerf.datasets.Dataset.near_far`).

The background: a ray's colour is the matter it meets plus (1 - opacity) times a background
colour. Deterministic renders use the artifact's fixed ``RenderConfig.background``; the trainer
may pass one colour per ray instead (random backgrounds, :mod:`nerfgrad.pipeline.nerf.train`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from nerfgrad.pipeline.nerf.views import Camera, intrinsics_of, pinhole_rays, project
from nerfgrad.model.nerf import NeRF

#: A box corner as the grid takes it: one number for every axis (the cube [lo, hi]^3) or three.
Corner = float | Sequence[float] | torch.Tensor


def _corner(v: Corner) -> torch.Tensor:
    if isinstance(v, (int, float)):
        return torch.full((3,), float(v))
    return torch.as_tensor(v, dtype=torch.float32).reshape(3).clone()


@dataclass
class OccupancyGrid:
    """A boolean grid over an axis-aligned box; cell (i,j,k) covers lo + (i,j,k+[0,1]) * size."""

    occupied: torch.Tensor  # (G, G, G) bool, indexed [ix, iy, iz]
    lo: torch.Tensor  # (3,)
    hi: torch.Tensor  # (3,)

    @staticmethod
    def full(lo: Corner = -1.5, hi: Corner = 1.5, res: int = 1) -> "OccupancyGrid":
        """Every cell occupied, over [lo, hi] (a number for the cube, or three per axis; world units)."""
        return OccupancyGrid(torch.ones(res, res, res, dtype=torch.bool), _corner(lo), _corner(hi))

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

    def to(self, device: torch.device | str) -> "OccupancyGrid":
        """The same grid with its tensors on ``device`` (``--device cuda`` training)."""
        return OccupancyGrid(self.occupied.to(device), self.lo.to(device), self.hi.to(device))

    def dilate(self, cells: int) -> "OccupancyGrid":
        if cells <= 0:
            return self
        k = 2 * cells + 1
        grown = F.max_pool3d(self.occupied[None, None].float(), k, stride=1, padding=cells)[0, 0] > 0
        return OccupancyGrid(grown, self.lo, self.hi)


def visual_hull(alpha: torch.Tensor, c2w: torch.Tensor, camera: Camera, res: int = 128,
                lo: Corner = -1.5, hi: Corner = 1.5, alpha_min: float = 0.02,
                pad_px: int = 2, dilate_cells: int = 1) -> OccupancyGrid:
    """Carve cells whose centre projects onto background (alpha < alpha_min) in any view.

    ``camera``: one focal length (NeRF-synthetic's centred pinhole) or each view's fx, fy, cx, cy
    in pixels ((N, 4), ``Views.intrinsics``), so an off-centre principal point projects where
    its rays go. The grid spans [lo, hi] (world units; a number per corner for a cube).

    Conservative on purpose: masks are dilated by ``pad_px`` pixels and the grid by
    ``dilate_cells`` cells, so thin parts are never carved away; points that fall outside a
    view's frame are not carved by that view.
    """
    n, h, w = alpha.shape
    k = intrinsics_of(camera, n, h, w)
    fg = F.max_pool2d((alpha >= alpha_min).float()[:, None], 2 * pad_px + 1, stride=1, padding=pad_px)[:, 0] > 0
    grid = OccupancyGrid.full(lo, hi, res)
    pts = grid.cell_centres().reshape(-1, 3)
    keep = torch.ones(pts.shape[0], dtype=torch.bool)
    for v in range(n):
        pix = project(pts, c2w[v], k[v], h, w)
        inframe = pix >= 0
        hit = torch.ones_like(keep)
        hit[inframe] = fg[v].reshape(-1)[pix[inframe]]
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
    """How a ray is rendered; recorded in the NeRF artifact (``nerf.json`` field ``render``)."""

    near: float = 2.0  # world units from the camera; the segment inside the grid box is cut to [near, far]
    far: float = 6.0  # math.inf: the box alone bounds the ray
    samples: int = 128  # stratified samples per ray over its segment inside the grid box
    background: float = 1.0  # grey level deterministic renders are composited on: 1 white, 0.5 mid grey, 0 none


def ray_segment(grid: OccupancyGrid, o: torch.Tensor, d: torch.Tensor, cfg: RenderConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Where rays are sampled: their entry and exit distances through the grid's box, cut to
    [near, far] (t_near >= t_far: the ray misses)."""
    tn, tf = ray_box(o, d, grid.lo, grid.hi)
    return tn.clamp(min=cfg.near), tf.clamp(max=cfg.far)


#: a grid model's sample whose compositing weight is below this is rendered black (its colour is
#: not decoded): DVGO's "fast colour threshold"; at most this much of a ray's colour per such sample
COLOUR_WEIGHT_MIN = 1e-4


def render_rays(model: NeRF, grid: OccupancyGrid, o: torch.Tensor, d: torch.Tensor, cfg: RenderConfig,
                perturb: bool, background: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Colour, opacity and expected depth of rays (R,3), evaluating the MLP only in occupied cells.

    ``background``: each ray's background colour (R, 3), e.g. random ones while training; None
    composites on the fixed grey level ``cfg.background``.

    A grid model with an outer volume (:class:`~nerfgrad.pipeline.nerf.grid.OuterVolume`) also
    samples each ray outside the box (:func:`outer_samples`), composited in order with the box's
    samples; ``weights``, ``t``, ``delta``, ``transmittance`` and ``depth`` are then the box's
    samples alone (what the distortion loss, the light bookkeeping and depth read), ``acc`` the
    whole ray's opacity and ``acc_box`` the box's share of it."""
    r, s = o.shape[0], cfg.samples
    tn, tf = ray_segment(grid, o, d, cfg)
    hit = tf > tn
    tf = torch.where(hit, tf, tn + 1e-3)
    dev = o.device
    u = torch.arange(s, dtype=torch.float32, device=dev) / s
    u = u + (torch.rand(r, s, device=dev) if perturb else 0.5) / s
    t = tn[:, None] + (tf - tn)[:, None] * u  # (R,S)
    delta = (tf - tn)[:, None] / s * torch.ones_like(t)
    x = o[:, None] + d[:, None] * t[..., None]
    mask = grid.lookup(x) & hit[:, None]
    sigma = torch.zeros(r, s, device=dev)
    rgb = torch.zeros(r, s, 3, device=dev)
    outer = getattr(model, "outer", None)
    if outer is not None:
        return _render_with_outer(model, outer, o, d, x, t, delta, mask, tf, hit, cfg, perturb, background)
    if mask.any() and hasattr(model, "colour"):  # density first, colour only where its weight can show
        sigma = sigma.masked_scatter(mask, model.density(x[mask]))
        with torch.no_grad():
            w = composite(sigma.detach(), rgb, t, delta, 0.0)["weights"]
        live = mask & (w > COLOUR_WEIGHT_MIN)
        if live.any():
            c = model.colour(x[live], d[:, None].expand(-1, s, -1)[live])
            rgb = rgb.masked_scatter(live[..., None].expand(-1, -1, 3), c)
    elif mask.any():
        raw, c = model(x[mask], d[:, None].expand(-1, s, -1)[mask])
        sigma = sigma.masked_scatter(mask, torch.relu(raw))
        rgb = rgb.masked_scatter(mask[..., None].expand(-1, -1, 3), c)
    return composite(sigma, rgb, t, delta, cfg.background if background is None else background)


#: the outer volume's far end, in box half-sizes from the box's centre: contracted to within
#: 1e-4 of the shell's edge, so that what a ray has not met by then is the background
OUTER_FAR = 1e4


def outer_samples(outer, o: torch.Tensor, d: torch.Tensor, tf: torch.Tensor, hit: torch.Tensor,
                  near: float, perturb: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Samples of rays beyond the box: (t (R, N) world units, their contracted points (R, N, 3),
    each sample's bin length in contracted units (R, N)), in order along the ray.

    From where the ray leaves the box (a ray that misses it: from its closest approach to the
    box's centre, or ``near``) to ``OUTER_FAR`` half-sizes away, uniform in g(t) = t / (t + R)
    with R the largest half-size: even near the box, even in disparity far from it, as mip-NeRF
    360 spaces its samples. The bins' lengths are measured in the contracted space, where the
    outer volume's density lives.

    Why nothing before the box: the cameras of a capture stand around the box, in the outer
    volume's coarse shell; sampled there, it painted each view on a haze in front of its own
    camera (opacity 0.78 before the rays reached the box, on the floor's phone capture), and
    the box's surfaces never saw the light (decision 0020)."""
    n = outer.samples
    dev = o.device
    big = float(outer.half_size.max())
    t_end = torch.as_tensor(OUTER_FAR * big, device=dev)
    closest = ((outer.centre - o) * d).sum(-1)
    start = torch.where(hit, tf, closest).clamp(min=near)
    g0, g1 = start / (start + big), t_end / (t_end + big)
    g = g0[:, None] + (g1 - g0)[:, None] * torch.linspace(0, 1, n + 1, device=dev)
    edges = big * g / (1.0 - g).clamp_min(1e-12)
    lo_e, hi_e = edges[:, :-1], edges[:, 1:]
    frac = torch.rand(o.shape[0], n, device=dev) if perturb else torch.full((o.shape[0], n), 0.5, device=dev)
    t = lo_e + (hi_e - lo_e) * frac
    c_lo = outer.contract(o[:, None] + d[:, None] * lo_e[..., None])
    c_hi = outer.contract(o[:, None] + d[:, None] * hi_e[..., None])
    delta_c = (c_hi - c_lo).norm(dim=-1)
    return t, outer.contract(o[:, None] + d[:, None] * t[..., None]), delta_c


def _render_with_outer(model, outer, o: torch.Tensor, d: torch.Tensor, x: torch.Tensor, t: torch.Tensor,
                       delta: torch.Tensor, mask: torch.Tensor, tf: torch.Tensor, hit: torch.Tensor, cfg: RenderConfig,
                       perturb: bool, background: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """:func:`render_rays` for a model with an outer volume: the box's samples, then the outer
    volume's beyond it (the box's in world units, the outer ones in contracted units)."""
    r, s = t.shape
    t_out, xc, delta_c = outer_samples(outer, o, d, tf, hit, cfg.near, perturb)
    sigma_box = torch.zeros(r, s, device=o.device)
    if mask.any():
        sigma_box = sigma_box.masked_scatter(mask, model.density(x[mask]))
    sigma_out = outer.density(xc.reshape(-1, 3)).reshape(r, -1)
    sig = torch.cat((sigma_box, sigma_out), dim=1)
    dl = torch.cat((delta, delta_c), dim=1)
    with torch.no_grad():
        w = composite(sig.detach(), torch.zeros(*sig.shape, 3, device=o.device), torch.zeros_like(sig), dl, 0.0)["weights"]
    w_box, w_out = w[:, :s], w[:, s:]
    dirs = d[:, None]
    rgb_box = torch.zeros(r, s, 3, device=o.device)
    live = mask & (w_box > COLOUR_WEIGHT_MIN)
    if live.any():
        rgb_box = rgb_box.masked_scatter(live[..., None].expand(-1, -1, 3),
                                         model.colour(x[live], dirs.expand(-1, s, -1)[live]))
    rgb_out = torch.zeros(r, w_out.shape[1], 3, device=o.device)
    live_o = w_out > COLOUR_WEIGHT_MIN
    if live_o.any():
        rgb_out = rgb_out.masked_scatter(live_o[..., None].expand(-1, -1, 3),
                                         outer.colour(xc[live_o], dirs.expand(-1, w_out.shape[1], -1)[live_o]))
    out = composite(sig, torch.cat((rgb_box, rgb_out), dim=1), torch.cat((t, t_out), dim=1), dl,
                    cfg.background if background is None else background)
    wb = out["weights"][:, :s]
    return {"rgb": out["rgb"], "acc": out["acc"], "acc_box": wb.sum(-1), "depth": (wb * t).sum(-1), "weights": wb,
            "transmittance": out["transmittance"][:, :s], "t": t, "delta": delta}


def composite(sigma: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, delta: torch.Tensor,
              background: float | torch.Tensor) -> dict[str, torch.Tensor]:
    """The NeRF quadrature: w_i = T_i (1 - exp(-sigma_i delta_i)), T_i = prod_{j<i} exp(-sigma_j delta_j),
    the colour sum_i w_i c_i + (1 - sum_i w_i) * background (a grey level, or a colour per ray (R, 3))."""
    tau = sigma * delta
    alpha = 1.0 - torch.exp(-tau)
    trans = torch.exp(-torch.cumsum(torch.cat((torch.zeros_like(tau[:, :1]), tau[:, :-1]), dim=1), dim=1))
    weights = alpha * trans
    acc = weights.sum(-1)
    color = (weights[..., None] * rgb).sum(-2)
    if isinstance(background, torch.Tensor):
        color = color + (1.0 - acc[:, None]) * background
    elif background == 1.0:  # white: NeRF-synthetic's (and the shipped Lego NeRF's) arithmetic, unchanged
        color = color + (1.0 - acc[:, None])
    elif background:
        color = color + (1.0 - acc[:, None]) * float(background)
    depth = (weights * t).sum(-1)
    return {"rgb": color, "acc": acc, "depth": depth, "weights": weights, "transmittance": trans, "t": t, "delta": delta}


def distortion(weights: torch.Tensor, t: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Mip-NeRF 360's distortion loss per ray (R,), in world units: sum_ij w_i w_j |t_i - t_j| +
    1/3 sum_i w_i^2 delta_i, in O(S) through cumulative sums (the samples are in order along t).

    Why: it is small only when a ray's weight sits in one short interval, so matter becomes a thin
    opaque surface instead of a haze that is just dense enough to hide what is behind it. Renders
    cannot tell the two apart; the distance field can (the floor scene's "ball stayed a haze").
    """
    wt = weights * t
    w_before = torch.cumsum(weights, dim=-1) - weights
    wt_before = torch.cumsum(wt, dim=-1) - wt
    cross = 2.0 * (weights * (t * w_before - wt_before)).sum(-1)
    return cross + (weights.pow(2) * delta).sum(-1) / 3.0


@torch.no_grad()
def render_image(model: NeRF, grid: OccupancyGrid, c2w: torch.Tensor, h: int, w: int, camera: Camera,
                 cfg: RenderConfig, chunk: int = 8192) -> torch.Tensor:
    """(H, W, 3) render of one view, deterministic (mid-point samples), on ``cfg.background``.

    ``camera``: one focal length (a centred pinhole) or this view's fx, fy, cx, cy in pixels
    (a row of ``Views.intrinsics``)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics_of(camera, 1, h, w)[0])
    o, d = pinhole_rays(c2w, h, w, fx, fy, cx, cy)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    out = [render_rays(model, grid, o[i:i + chunk], d[i:i + chunk], cfg, perturb=False)["rgb"]
           for i in range(0, o.shape[0], chunk)]
    return torch.cat(out).reshape(h, w, 3).clamp(0, 1)
