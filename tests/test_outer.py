"""The outer volume: what cameras see beyond the box is learnt beyond it, not painted into it (issue 38)."""

from __future__ import annotations

import math

import torch

from nerfgrad.pipeline.nerf.artifact import load_nerf, save_nerf
from nerfgrad.pipeline.nerf.grid import GridNeRF, GridNerfConfig
from nerfgrad.pipeline.nerf.train import SIGMA_MIN
from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig, outer_samples, ray_segment, render_rays

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
RCFG = RenderConfig(near=0.0, far=math.inf, samples=32, background=0.5)


def _model(outer: bool, seed: int = 0) -> GridNeRF:
    torch.manual_seed(seed)
    return GridNeRF(GridNerfConfig(density_res=16, feature_res=8, outer=outer, outer_density_res=24,
                                   outer_feature_res=12, outer_samples=24, view_dependent=False, lo=BOX[0], hi=BOX[1]))


def test_contraction_keeps_the_box_and_folds_the_rest_into_the_shell() -> None:
    outer = _model(True).outer
    inside = torch.rand(1000, 3) * 2 - 1
    assert torch.allclose(outer.contract(inside), inside)
    far = torch.randn(1000, 3)
    far = far / far.abs().amax(-1, keepdim=True) * torch.logspace(0.01, 6, 1000)[:, None]
    c = outer.contract(far).abs().amax(-1)
    assert (c > 1).all() and (c < 2).all()
    ray = torch.tensor([[1.0, 0.0, 0.0]]) * torch.linspace(1.0, 500.0, 200)[:, None]
    assert (outer.contract(ray)[:, 0].diff() > 0).all()  # monotone along a ray


def test_outer_samples_lie_beyond_the_box_in_order() -> None:
    outer = _model(True).outer
    grid = OccupancyGrid.full(*BOX, res=8)
    gen = torch.Generator().manual_seed(1)
    o = torch.cat((torch.rand(64, 3, generator=gen) * 1.6 - 0.8, torch.full((64, 3), 3.0)))
    d = torch.nn.functional.normalize(torch.randn(128, 3, generator=gen), dim=-1)
    tn, tf = ray_segment(grid, o, d, RCFG)
    hit = tf > tn
    t, xc, delta_c = outer_samples(outer, o, d, tf, hit, RCFG.near, perturb=True)
    x = o[:, None] + d[:, None] * t[..., None]
    assert (x.abs().amax(-1) >= 1 - 1e-4).all()  # never inside the box
    assert (t[hit] >= tf[hit, None] - 1e-5).all()  # nothing between a camera and the box it looks at
    assert (t.diff(dim=1) > 0).all() and (delta_c > 0).all()
    assert (xc.abs().amax(-1) < 2).all()
    # a ray's contracted length beyond the box is at most the shell's diagonal crossing
    assert (delta_c.sum(-1) <= 2 * 2 * math.sqrt(3) + 1e-3).all()


def _wall_rays(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cameras inside the box looking at a checkered wall at x = 6 (far beyond the box), nothing
    in the box: every pixel's colour comes from beyond it."""
    o = torch.rand(n, 3, generator=gen) * 1.6 - 0.8
    d = torch.nn.functional.normalize(torch.cat((torch.ones(n, 1), torch.rand(n, 2, generator=gen) * 1.2 - 0.6), -1), dim=-1)
    t = (6.0 - o[:, 0]) / d[:, 0]
    p = o + d * t[:, None]
    check = ((torch.floor(p[:, 1] / 1.5) + torch.floor(p[:, 2] / 1.5)) % 2)[:, None]
    return o, d, 0.2 + 0.6 * check * torch.tensor([1.0, 0.8, 0.3])


def _train(outer: bool, steps: int = 150) -> tuple[GridNeRF, float, float, float]:
    model = _model(outer)
    grid = OccupancyGrid.full(*BOX, res=8)
    opt = torch.optim.Adam([{"params": model.grid_parameters(), "lr": 0.1}, {"params": model.mlp_parameters(), "lr": 1e-2}])
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        o, d, tgt = _wall_rays(256, gen)
        bg = torch.rand(256, 3, generator=gen)  # a random colour per ray, as for a capture without alpha
        out = render_rays(model, grid, o, d, RCFG, perturb=True, background=bg)
        loss = ((out["rgb"] - tgt) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        o, d, tgt = _wall_rays(512, torch.Generator().manual_seed(99))
        out = render_rays(model, grid, o, d, RCFG, perturb=False)
        box_acc = float(out.get("acc_box", out["acc"]).mean())
        mse = float(((out["rgb"] - tgt) ** 2).mean())
        # what a refinement would keep of the box by density (TrainConfig.sigma_cut): the cut with an
        # outer volume, below the start's fog 1, so a cell must have been lowered to be dropped
        kept = float((model.density(torch.rand(20000, 3, generator=gen) * 2 - 1) > SIGMA_MIN).float().mean())
    return model, box_acc, mse, kept


def test_a_far_wall_is_learnt_beyond_the_box_not_painted_into_it() -> None:
    """Without an outer volume the only way to match a random background's pixels is opaque matter
    inside the box (the phone capture's "opaque block"); with one, the box stays clear."""
    _, box_off, mse_off, kept_off = _train(outer=False)
    _, box_on, mse_on, kept_on = _train(outer=True)
    assert box_off > 0.9 and kept_off > 0.9, (box_off, kept_off)  # the box was filled to paint the wall
    assert box_on < 0.5 and kept_on < 0.6, (box_on, kept_on)  # the wall went beyond the box; the fog is going
    assert mse_on < 0.5 * mse_off  # and the pixels are matched better where they come from


def test_the_artifact_keeps_the_outer_volume(tmp_path) -> None:
    model, _, _, _ = _train(outer=True, steps=20)
    grid = OccupancyGrid.full(*BOX, res=8)
    save_nerf(tmp_path, model, grid, RCFG)
    back, grid2, rcfg, meta = load_nerf(tmp_path)
    assert meta["model"]["outer"] is True and back.outer is not None
    o, d, _ = _wall_rays(64, torch.Generator().manual_seed(5))
    with torch.no_grad():
        a = render_rays(model, grid, o, d, RCFG, perturb=False)["rgb"]
        b = render_rays(back, grid2, o, d, rcfg, perturb=False)["rgb"]
    assert torch.equal(a, b)
    # the bake reads the box's density alone: the outer volume changes nothing there
    x = torch.rand(100, 3) * 2 - 1
    assert torch.equal(back.density(x), model.density(x))


def test_a_run_resumed_with_the_other_outer_setting_is_one_line_and_exit_2(tmp_path, capsys) -> None:
    import pytest

    from nerfgrad.commands.nerf import main_train
    from tools.synth.environments import box_room
    from tools.synth.render import write_dataset

    write_dataset(box_room(0), tmp_path / "box", size=16, views={"train": 4, "val": 1, "test": 1}, progress=False)
    flags = ["--data", str(tmp_path / "box"), "--resolution", "16", "--box", "0.75", "--density-res", "16",
             "--feature-res", "8", "--samples", "16", "--steps", "1", "--batch-rays", "32", "--threads", "1",
             "--run-dir", str(tmp_path / "run")]
    main_train([*flags, "--outer", "off"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main_train([*flags, "--steps", "2"])  # --outer auto: on, since the images have no alpha
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "without an outer volume" in err[0] and "--outer off" in err[0]
    main_train([*flags, "--steps", "2", "--outer", "off"])  # resumed as it was trained
