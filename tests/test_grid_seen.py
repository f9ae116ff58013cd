"""The NeRF stage's occupancy grid on data without masks (issue 38): cells the training rays' light
never reaches are pruned, so a fog-started grid shrinks; a wall's own cells and the space in
front of it are kept."""

from __future__ import annotations

import torch

from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig, render_rays
from nerfgrad.pipeline.nerf.train import SEEN_MIN_NO_MASKS, SIGMA_MIN, TrainConfig, note_seen, refine_grid


class Wall(torch.nn.Module):
    """Fog of density 1 everywhere, and an opaque slab 0.2 < x < 0.4 (density 200 per unit)."""

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return torch.where((x[..., 0] > 0.2) & (x[..., 0] < 0.4), 200.0, 1.0)

    def colour(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0], 3), 0.5)


def _rays(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from x = -3 towards +x through the middle of the box's y, z (|y|, |z| < 0.5)."""
    yz = (torch.rand(n, 2, generator=gen) - 0.5)
    o = torch.cat((torch.full((n, 1), -3.0), yz), -1)
    d = torch.tensor([[1.0, 0.0, 0.0]]).expand(n, 3).contiguous()
    return o, d


def test_cells_behind_a_wall_or_outside_every_ray_are_pruned() -> None:
    gen = torch.Generator().manual_seed(0)
    full = OccupancyGrid.full(-1.0, 1.0, res=16)
    cfg = RenderConfig(near=0.0, far=float("inf"), samples=128, background=0.5)
    seen = torch.zeros(full.occupied.shape)
    model = Wall()
    for _ in range(8):
        o, d = _rays(512, gen)
        note_seen(seen, full, o, d, render_rays(model, full, o, d, cfg, perturb=True))
    cx = (torch.arange(16) + 0.5) / 16 * 2 - 1  # cell centres along each axis
    mid = (cx.abs() < 0.4).nonzero().squeeze(-1)  # y, z rows the rays cover
    front = (cx < 0.15).nonzero().squeeze(-1)
    behind = (cx > 0.55).nonzero().squeeze(-1)
    lit = seen[:, mid][:, :, mid]
    assert (lit[front] > 0.3).all()  # the fog in front of the wall lets most of the light through
    assert (lit[behind] < 1e-6).all()  # 0.2 units at 200 per unit: e^-40
    assert (seen[:, cx.abs() > 0.6] == 0).all()  # no ray there at all

    by_density = refine_grid(model, full, 0.5, gen)
    assert by_density.occupied.all()  # fog 1 > the 0.5 cut: density alone prunes nothing (the finding)
    grid = refine_grid(model, full, 0.5, gen, seen=seen, seen_min=SEEN_MIN_NO_MASKS)
    occ = grid.occupied
    wall = ((cx > 0.2) & (cx < 0.4)).nonzero().squeeze(-1)
    assert occ[front][:, mid][:, :, mid].all() and occ[wall][:, mid][:, :, mid].all()
    assert not occ[behind[1:]].any()  # one cell behind the wall's back face survives by the dilation only
    assert not occ[:, cx.abs() > 0.7].any()
    assert occ.float().mean() < 0.35

    # without masks the cut is above the start's fog (2 x density_init 1): what the rays' loss
    # left at the fog is dropped as well; the wall, and its cells dilated by one, stay
    cut = TrainConfig(data="unused", outer="off").sigma_cut(has_alpha=False)
    assert cut == 2.0
    lean = refine_grid(model, full, cut, gen, seen=seen, seen_min=SEEN_MIN_NO_MASKS).occupied
    near_wall = ((cx > 0.2 - 0.25) & (cx < 0.4 + 0.25)).nonzero().squeeze(-1)  # a partly filled cell, dilated
    assert lean[wall][:, mid][:, :, mid].all()
    assert not lean[(cx < 0.2 - 0.25)].any() and not lean[(cx > 0.4 + 0.25)].any()
    assert lean[near_wall].any() and lean.float().mean() < 0.15


def test_seen_rule_and_fog_cut_are_off_with_masks_and_on_without() -> None:
    cfg = TrainConfig(data="unused")
    assert cfg.sigma_cut(has_alpha=True) == SIGMA_MIN == 0.5
    assert TrainConfig(data="unused", density_init=0.1, outer="off").sigma_cut(has_alpha=False) == SIGMA_MIN
    # an outer volume lets the rays see through the box, so they lower the fog themselves: the masked cut
    assert cfg.sigma_cut(has_alpha=False) == SIGMA_MIN
    assert TrainConfig(data="unused", outer="off").sigma_cut(has_alpha=False) == 2.0
    assert TrainConfig(data="unused", grid_sigma_min=0.7).sigma_cut(has_alpha=False) == 0.7
    assert cfg.seen_min(has_alpha=True) == 0.0
    assert cfg.seen_min(has_alpha=False) == SEEN_MIN_NO_MASKS
    assert TrainConfig(data="unused", grid_seen_min=0.0).seen_min(has_alpha=False) == 0.0
    assert TrainConfig(data="unused", grid_seen_min=0.05).seen_min(has_alpha=True) == 0.05
