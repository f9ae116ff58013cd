"""A first guess at the geometry from the images alone: plane-sweep depth maps, fused into the
density table a grid NeRF starts from (``nerf train --init stereo``).

Why: inside a room, a NeRF started from a uniform fog settles into the wrong basin. Near a camera
its own rays outnumber every other camera's by the square of the distance ratio, so the optimiser
paints each view's colours on a shell just in front of the camera that took it (docs/training.md,
"Why: a shell in front of each camera"). Started from the true geometry the same trainer holds
the room (36 dB, depth error 0.024), so what is missing is a start in the right basin. Multi-view
stereo gives one without the truth: a surface is where neighbouring views agree on its colour, and
a shell in front of one camera is exactly what its neighbours disagree with.

The sweep: for each view (at most ``max_views`` of them, evenly spread, area-downsampled to at
most ``max_px`` wide: its cost is per pixel, and the start needs the walls, not the texture),
depths along every pixel's ray in equal steps of inverse depth; at each, the pixel's colour
against what each of its nearest neighbouring views sees there (bilinear), as
the sum of absolute RGB differences, box-filtered over a window so that a texture edge anywhere
in it decides; the mean of the better half of the neighbours, so that a neighbour that sees
something in front does not veto the surface. A pixel's depth is the argmin; it is trusted where
the best cost beats the pixel's median cost over all depths by a margin (a flat patch matches
everywhere and is not trusted).

The fusion: every density node between a view's camera and a trusted depth, by more than a
tolerance, is a free-space vote; within it, a surface vote. A node opaque in the start has surface
votes from at least ``min_votes`` views and more surface votes than free ones; a node clear in the
start has free votes from ``min_votes`` views and no surface vote at all; the rest keep the
trainer's usual fog. Why no surface vote: a clear node is all but dead to the trainer (softplus at
CLEAR_RAW has a slope of 5e-5, and the occupancy grid then carves the cell for good), so a node
goes clear only where no view saw a surface there. In the room, views that matched the checker a
period off voted the true +y wall free, 5 to 0 at its face, and the NeRF built the wall 0.3 behind
it; the fog keeps such a node open for the photometric loss to decide.

Units: depths are distances along unit rays from the camera centre, world units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from nerfgrad.pipeline.nerf.render import ray_box
from nerfgrad.pipeline.nerf.views import Views, image_coords, project

#: raw density-table value of an opaque node, in cell optical depths (softplus(3) ~ 3: opaque
#: within a cell), and of a clear one
OPAQUE_RAW, CLEAR_RAW = 3.0, -10.0


@dataclass(frozen=True)
class StereoConfig:
    """How the sweep and the fusion look; the defaults are the ones docs/training.md measured."""

    planes: int = 96  # depths per pixel, equal steps of inverse depth
    neighbours: int = 6  # views compared with each view
    window: int = 5  # px, the box filter over the matching cost
    near: float = 0.05  # world units: the nearest depth tried
    trust: float = 0.5  # a depth is trusted where best cost <= trust x the pixel's median cost
    min_votes: int = 2  # views that must agree before a node is set opaque or clear
    surface_share: float = 0.5  # a node is opaque only where more than this share of its votes say surface
    clear_veto: bool = True  # a node any view calls surface is never set clear (fog instead)
    tolerance_cells: float = 1.5  # surface band half-width, in density-table cells ...
    tolerance_planes: float = 0.0  # ... or this share of a plane's spacing at that depth, the larger
    max_px: int = 64  # views wider than this are area-downsampled for the sweep (its cost is per pixel)
    max_views: int = 256  # reference views, evenly spread over the training views; every view is a neighbour


@dataclass
class DepthMaps:
    """The sweep's answer, one map per view."""

    depth: torch.Tensor  # (N, H, W) float32 world units along each pixel's unit ray; NaN where not trusted
    step: torch.Tensor  # (N, H, W) float32 the sweep's depth spacing at that depth, world units
    score: torch.Tensor  # (N, H, W) float32 best cost over the pixel's median cost (lower: surer); inf where none
    c2w: torch.Tensor  # (N, 4, 4) the reference views' poses (OpenGL convention)
    intrinsics: torch.Tensor  # (N, 4) fx, fy, cx, cy in pixels of these maps
    views: list[int]  # which training views they are

    @property
    def trusted(self) -> float:
        return float((~torch.isnan(self.depth)).float().mean())


def _smaller(views: Views, max_px: int) -> Views:
    """The views area-downsampled so that the wider side is at most ``max_px``; intrinsics scaled
    with them (pixel centres at +0.5 stay the convention)."""
    h, w = views.hw
    if max(h, w) <= max_px:
        return views
    s = max_px / max(h, w)
    ht, wt = max(1, round(h * s)), max(1, round(w * s))
    rgb = F.interpolate(views.rgb.permute(0, 3, 1, 2), size=(ht, wt), mode="area").permute(0, 2, 3, 1).contiguous()
    k = views.intrinsics.clone()
    k[:, 0] *= wt / w
    k[:, 2] *= wt / w
    k[:, 1] *= ht / h
    k[:, 3] *= ht / h
    return Views(rgb=rgb, alpha=None, c2w=views.c2w, intrinsics=k, names=views.names)


def _neighbours(c2w: torch.Tensor, k: int) -> torch.Tensor:
    """(N, k) for each view the k nearest views by camera centre among those looking within 75
    degrees of its own axis (falling back to the nearest by centre where too few do)."""
    centre = c2w[:, :3, 3]
    axis = -c2w[:, :3, 2]
    dist = torch.cdist(centre, centre)
    cos = axis @ axis.T
    score = dist + 1e3 * (cos < 0.26).float()
    score.fill_diagonal_(float("inf"))
    return score.topk(min(k, c2w.shape[0] - 1), largest=False).indices


def _far(o: torch.Tensor, d: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Distance along each ray to where it leaves the box; 0 where it misses."""
    t_in, t_out = ray_box(o, d, lo, hi)
    return torch.where(t_out > t_in.clamp(min=0), t_out, torch.zeros_like(t_out))


def _sample(img: torch.Tensor, pts: torch.Tensor, c2w: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Colours (P, 3) of world points (P, 3) in one view, bilinear, NaN behind the camera or off-frame."""
    h, w = img.shape[:2]
    px, py, z = image_coords(pts, c2w, k)
    ok = (z > 1e-6) & (px >= 0.5) & (px <= w - 0.5) & (py >= 0.5) & (py <= h - 0.5)
    grid = torch.stack((px / w * 2 - 1, py / h * 2 - 1), -1)[None, None]  # align_corners=False pixel centres
    col = F.grid_sample(img.permute(2, 0, 1)[None], grid, mode="bilinear", align_corners=False)[0, :, 0].T
    return torch.where(ok[:, None], col, torch.full_like(col, float("nan")))


def sweep(views: Views, lo: tuple[float, float, float], hi: tuple[float, float, float],
          config: StereoConfig = StereoConfig(), progress: bool = True) -> DepthMaps:
    """Plane-sweep depth per pixel of every view; see the module docstring for the rule."""
    c = config
    views = _smaller(views, c.max_px)
    n, (h, w) = views.rgb.shape[0], views.hw
    refs = sorted({round(v) for v in np.linspace(0, n - 1, min(n, c.max_views))})
    o, d = views.rays()
    lo_t, hi_t = torch.tensor(lo, dtype=torch.float32), torch.tensor(hi, dtype=torch.float32)
    far = _far(o.reshape(-1, 3), d.reshape(-1, 3), lo_t, hi_t).reshape(n, h, w)
    t_far = float(far.max())
    inv = torch.linspace(1.0 / c.near, 1.0 / max(t_far, 2 * c.near), c.planes)
    ts = 1.0 / inv  # (J,) near to far
    near = _neighbours(views.c2w, c.neighbours)
    keep = max(1, near.shape[1] // 2)
    depth = torch.full((len(refs), h, w), float("nan"))
    spacing = torch.zeros((len(refs), h, w))
    scores = torch.full((len(refs), h, w), float("inf"))
    pad = c.window // 2
    for r, i in enumerate(tqdm(refs, desc="stereo sweep", unit="view", disable=not progress)):
        oi, di = o[i].reshape(-1, 3), d[i].reshape(-1, 3)
        ref = views.rgb[i].reshape(1, -1, 3)
        pts = (oi[None] + ts[:, None, None] * di[None]).reshape(-1, 3)  # (J*P, 3), plane-major
        per = []
        for m in near[i].tolist():
            col = _sample(views.rgb[m], pts, views.c2w[m], views.intrinsics[m]).reshape(c.planes, h * w, 3)
            e = (col - ref).abs().sum(-1)
            valid = ~torch.isnan(e)
            e = torch.where(valid, e, torch.zeros_like(e)).reshape(c.planes, 1, h, w)
            cnt = valid.float().reshape(c.planes, 1, h, w)
            es = F.avg_pool2d(F.pad(e, (pad,) * 4, mode="replicate"), c.window, 1)
            cs = F.avg_pool2d(F.pad(cnt, (pad,) * 4, mode="replicate"), c.window, 1)
            # a neighbour that sees under half the window here has no say
            per.append(torch.where(cs > 0.5, es / cs.clamp(min=1e-6), torch.full_like(es, float("inf"))).reshape(c.planes, -1))
        best = torch.stack(per).sort(0).values[:keep]  # (keep, J, P): the better half of the neighbours
        cost = torch.where(torch.isinf(best).any(0), torch.full_like(best[0], float("inf")), best.mean(0))
        cost[ts[:, None] > far[i].reshape(1, -1)] = float("inf")
        bc, bj = cost.min(0)
        finite = torch.where(torch.isinf(cost), torch.full_like(cost, float("nan")), cost)
        med = finite.nanmedian(0).values
        score = torch.where(torch.isfinite(bc) & (med > 0), bc / med.clamp(min=1e-12), torch.full_like(bc, float("inf")))
        ok = score <= c.trust
        scores[r] = score.reshape(h, w)
        # sub-plane: a parabola through the best plane and its two neighbours, in inverse depth
        jm, jp = (bj - 1).clamp(min=0), (bj + 1).clamp(max=c.planes - 1)
        cm, cp = cost.gather(0, jm[None])[0], cost.gather(0, jp[None])[0]
        curv = cm - 2 * bc + cp
        shift = torch.where(torch.isfinite(curv) & (curv > 1e-9) & (jm < bj) & (jp > bj),
                            0.5 * (cm - cp) / curv.clamp(min=1e-9), torch.zeros_like(bc)).clamp(-0.5, 0.5)
        dinv = inv[1] - inv[0]
        t_best = 1.0 / (inv[bj] + shift * dinv)
        depth[r] = torch.where(ok, t_best, torch.full_like(bc, float("nan"))).reshape(h, w)
        spacing[r] = (t_best ** 2 * dinv.abs()).reshape(h, w)  # one plane's spacing at that depth
    return DepthMaps(depth, spacing, scores, views.c2w[refs], views.intrinsics[refs], refs)


def fuse(maps: DepthMaps, nodes: torch.Tensor, cell: float,
         config: StereoConfig = StereoConfig()) -> tuple[torch.Tensor, torch.Tensor]:
    """(surface votes, free votes), each (M,) int32, for world points ``nodes`` (M, 3): per view, a
    node nearer than its pixel's trusted depth by more than the tolerance is free, within it surface."""
    h, w = maps.depth.shape[1:]
    surf = torch.zeros(nodes.shape[0], dtype=torch.int32)
    free = torch.zeros(nodes.shape[0], dtype=torch.int32)
    for i in range(maps.depth.shape[0]):
        c2w = maps.c2w[i]
        pix = project(nodes, c2w, maps.intrinsics[i], h, w)  # -1 behind the camera or off-frame
        ok = pix >= 0
        flat = pix.clamp(min=0)
        dm = maps.depth[i].reshape(-1)[flat]
        tol = torch.maximum(config.tolerance_planes * maps.step[i].reshape(-1)[flat], torch.tensor(config.tolerance_cells * cell))
        t = (nodes - c2w[:3, 3]).norm(dim=-1)
        seen = ok & ~torch.isnan(dm)
        free += (seen & (t < dm - tol)).int()
        surf += (seen & ((t - dm).abs() <= tol)).int()
    return surf, free


def initial_density(maps: DepthMaps, lo: tuple[float, float, float], hi: tuple[float, float, float],
                    res: int, fog: float, config: StereoConfig = StereoConfig()) -> tuple[torch.Tensor, dict]:
    """Raw density-table values (res^3,) over the box's nodes (x slowest, the table's order), before
    the model's shift: opaque, clear, or ``fog`` (the trainer's usual start) by the fusion's votes;
    and counts for the log."""
    axes = [torch.linspace(a, b, res) for a, b in zip(lo, hi)]
    nodes = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    cell = min(b - a for a, b in zip(lo, hi)) / (res - 1)
    surf, free = fuse(maps, nodes, cell, config)
    opaque = (surf >= config.min_votes) & (surf > config.surface_share * (surf + free))
    clear = ~opaque & (free >= config.min_votes)
    if config.clear_veto:
        clear &= surf == 0
    raw = torch.full((nodes.shape[0],), float(fog))
    raw[opaque] = OPAQUE_RAW
    raw[clear] = CLEAR_RAW
    return raw, {"nodes": int(nodes.shape[0]), "opaque": int(opaque.sum()), "clear": int(clear.sum()),
                 "trusted_pixels": maps.trusted}


def ray_targets(maps: DepthMaps, n_views: int, h: int, w: int, cell: float,
                config: StereoConfig = StereoConfig()) -> tuple[torch.Tensor, torch.Tensor]:
    """Each training ray's trusted stereo depth and its band half-width, both (n_views * H * W,)
    world units in the rays' order (view, row, column); NaN depth where the sweep trusted none.

    A training pixel takes the depth of the map pixel it falls in (the maps are the views at most
    ``max_px`` wide). Its ray differs from the map pixel's by under a map pixel, which on a surface
    seen head-on moves the depth far less than the band; the band is the fusion's (``fuse``)."""
    hm, wm = maps.depth.shape[1:]
    rows = torch.div(torch.arange(h) * hm, h, rounding_mode="floor")
    cols = torch.div(torch.arange(w) * wm, w, rounding_mode="floor")
    depth = torch.full((n_views, h, w), float("nan"))
    band = torch.full((n_views, h, w), float(config.tolerance_cells * cell))
    for r, v in enumerate(maps.views):
        depth[v] = maps.depth[r][rows][:, cols]
        band[v] = torch.clamp(config.tolerance_planes * maps.step[r][rows][:, cols], min=config.tolerance_cells * cell)
    return depth.reshape(-1), band.reshape(-1)


def depth_prior(weights: torch.Tensor, t: torch.Tensor, depth: torch.Tensor, band: torch.Tensor) -> torch.Tensor:
    """Per ray (R,), world units: how far the ray's compositing weight sits outside the band
    around its trusted stereo depth, sum_i w_i max(0, |t_i - D| - band); 0 where D is NaN.

    Why: the photometric loss alone lets a surface slide along the rays that see it wherever the
    views stay consistent (a room's wall 0.3 behind the true one, docs/training.md, "The room
    scene"); the stereo start puts it right and this term keeps it there, as depth-supervised NeRF
    (Deng et al. 2022) does with structure-from-motion points. It is linear in the distance, so one
    wrong stereo depth pulls with bounded force, and zero inside the band, so it does not fight
    the photometric loss over the surface's exact place."""
    ok = ~torch.isnan(depth)
    d = torch.where(ok, depth, torch.zeros_like(depth))
    excess = torch.relu((t - d[:, None]).abs() - band[:, None])
    return torch.where(ok, (weights * excess).sum(-1), torch.zeros_like(depth))
