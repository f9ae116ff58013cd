"""The voxel-grid NeRF: its interpolation and hand-written backward, its artifact, and a short
training on a small capture through the same trainer, renderer, evaluation and bake as the MLP."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_any import HW, sphere_capture

from nerfgrad.pipeline.bake import BakeConfig, bake_density
from nerfgrad.pipeline.nerf.artifact import load_nerf, save_nerf
from nerfgrad.pipeline.nerf.grid import GridNeRF, GridNerfConfig, _corners, _Trilinear
from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig, render_rays
from nerfgrad.pipeline.stages import trunk_source
from nerfgrad.model.nerf import NeRF

torch.set_num_threads(1)


def test_trilinear_backward_is_the_gradient_of_its_forward() -> None:
    torch.manual_seed(0)
    table = torch.randn(5 ** 3, 3, dtype=torch.float64, requires_grad=True)
    x = torch.rand(40, 3, dtype=torch.float64) * 2 - 1
    idx, w = _corners(x, torch.full((3,), -1.0, dtype=torch.float64), torch.ones(3, dtype=torch.float64), 5)
    assert torch.autograd.gradcheck(lambda t: _Trilinear.apply(t, idx, w), (table,))
    # and it is the interpolation autograd would differentiate through plain indexing
    ref = (table[idx] * w[..., None]).sum(1)
    assert torch.allclose(_Trilinear.apply(table, idx, w), ref)


def test_density_is_trilinear_in_the_raw_table_with_the_nodes_on_the_box() -> None:
    cfg = GridNerfConfig(density_res=3, feature_res=2, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0))
    m = GridNeRF(cfg)
    with torch.no_grad():
        m.density_grid.copy_(torch.arange(27, dtype=torch.float32)[:, None] * 0.1)
    raw = lambda x: torch.log(torch.expm1(m.density(x) / m.scale)) - m.shift  # noqa: E731
    node = torch.tensor([[0.0, 1.0, -1.0]])  # node (1, 2, 0): flat index 1*9 + 2*3 + 0 = 15
    assert torch.allclose(raw(node), torch.tensor([1.5]), atol=1e-4)
    mid = torch.tensor([[0.5, 1.0, -1.0]])  # half way to node (2, 2, 0) = 24
    assert torch.allclose(raw(mid), torch.tensor([(1.5 + 2.4) / 2]), atol=1e-4)
    # at raw 0 the density is density_init, in world units whatever the resolution
    assert torch.allclose(GridNeRF(cfg).density(torch.zeros(1, 3)), torch.tensor([cfg.density_init]), rtol=1e-4)
    assert (m.density(torch.tensor([[9.0, 9.0, 9.0]])) == m.density(torch.tensor([[1.0, 1.0, 1.0]]))).all()


def test_the_artifact_round_trips_and_names_a_bad_kind(tmp_path: Path) -> None:
    torch.manual_seed(1)
    m = GridNeRF(GridNerfConfig(density_res=9, feature_res=5, features=4, width=8, lo=(-2, -1, -1), hi=(2, 1, 1.5)))
    with torch.no_grad():
        m.density_grid.normal_()
    grid, rcfg = OccupancyGrid.full((-2, -1, -1), (2, 1, 1.5), res=4), RenderConfig(0.0, float("inf"), 16, 0.5)
    save_nerf(tmp_path / "nerf", m, grid, rcfg)
    back, g2, r2, meta = load_nerf(tmp_path / "nerf")
    assert isinstance(back, GridNeRF) and meta["model"]["kind"] == "grid" and back.config == m.config
    x, d = torch.rand(50, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    for a, b in zip(m(x, d), back(x, d)):
        assert torch.equal(a, b)
    assert r2 == rcfg and torch.equal(g2.occupied, grid.occupied)
    meta_path = tmp_path / "nerf" / "nerf.json"
    meta["model"]["kind"] = "hash"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"nerf\.json: field 'model.kind' is 'hash', expected 'mlp' or 'grid'"):
        load_nerf(tmp_path / "nerf")


def test_colour_is_decoded_only_where_a_sample_can_show() -> None:
    """The renderer asks a grid model for colour only at samples of weight > 1e-4; the result is
    the full render's to within that bound."""
    torch.manual_seed(2)
    m = GridNeRF(GridNerfConfig(density_res=17, feature_res=9, features=4, width=8, lo=(-1,) * 3, hi=(1,) * 3))
    with torch.no_grad():  # an opaque ball in an empty box
        c = torch.linspace(-1, 1, 17)
        r = torch.stack(torch.meshgrid(c, c, c, indexing="ij"), -1).norm(dim=-1).reshape(-1, 1)
        m.density_grid.copy_(torch.where(r < 0.5, 12.0, -8.0))
    calls = []
    colour = m.colour
    m.colour = lambda x, d: (calls.append(len(x)), colour(x, d))[1]  # type: ignore[method-assign]
    o = torch.tensor([[0.0, 0.0, -3.0]]).expand(64, 3)
    d = torch.nn.functional.normalize(torch.cat((torch.rand(64, 2) * 0.2 - 0.1, torch.ones(64, 1)), 1), dim=-1)
    cfg = RenderConfig(0.0, float("inf"), 128, 1.0)
    out = render_rays(m, OccupancyGrid.full(-1, 1), o, d, cfg, perturb=False)
    assert sum(calls) < 0.3 * 64 * 128  # most samples are empty space or behind the ball's front
    assert (out["acc"] > 0.99).all()  # every ray meets the ball (at most 0.3 off the axis at its centre)
    # every ray ends in the ball's front: what full decoding would give, to within the skipped weight
    full = render_rays(NoSkip(m), OccupancyGrid.full(-1, 1), o, d, cfg, perturb=False)
    assert torch.allclose(out["rgb"], full["rgb"], atol=128 * 1e-4)


class NoSkip(torch.nn.Module):
    """The same model without ``colour``: the renderer's one-pass path."""

    def __init__(self, m: GridNeRF) -> None:
        super().__init__()
        self.m = m

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.m.density(x), self.m.__class__.colour(self.m, x, d)


def test_a_grid_nerf_has_a_seeded_random_trunk_and_an_mlp_its_own() -> None:
    grid = GridNeRF(GridNerfConfig(density_res=4, feature_res=2))
    a, note = trunk_source(grid, 0)
    b, _ = trunk_source(grid, 0)
    assert isinstance(a, NeRF) and "random" in note
    assert torch.equal(a.pts_linears[0].weight, b.pts_linears[0].weight)
    assert not torch.equal(a.pts_linears[0].weight, trunk_source(grid, 1)[0].pts_linears[0].weight)
    mlp = NeRF()
    assert trunk_source(mlp, 0)[0] is mlp


@pytest.mark.slow
def test_a_short_grid_training_renders_the_held_out_views_and_bakes(tmp_path: Path) -> None:
    """~15 s: the RGBA sphere capture, trained as a grid NeRF, renders its two held-out views well and
    bakes to a ball of the capture's radius (0.35)."""
    sphere_capture(tmp_path / "data", alpha=True)
    from nerfgrad.pipeline.nerf.evaluate import evaluate
    from nerfgrad.pipeline.nerf.train import TrainConfig, train

    cfg = TrainConfig(data=str(tmp_path / "data"), run_dir=str(tmp_path / "run"), resolution=HW, steps=200,
                      model="grid", density_res=24, feature_res=8, lr=1e-2, grid_lr=0.3, batch_rays=512, samples=96, grid_res=32,
                      grid_update_start=100, grid_update_every=100, checkpoint_every_s=1e9, threads=1)
    train(cfg, export_dir=str(tmp_path / "nerf"))
    # 8 views of 16x16 pin a coarse table down; the MLP's smoothness does better on so little (35 dB)
    assert evaluate(tmp_path / "nerf", tmp_path / "data", 2, threads=1)["psnr_db"] > 25.0
    model, occ, _, meta = load_nerf(tmp_path / "nerf")
    assert isinstance(model, GridNeRF) and meta["provenance"]["method"].startswith("voxel-grid NeRF")
    baked = bake_density(model, occ, BakeConfig(res=64, floor=1.0, threads=1), progress=False)
    # the cells at or above the median stored density: a ball of the capture's radius (0.35), its
    # farthest centre within a bake cell (0.047) of the sphere, not a haze spread over the hull
    r = np.linalg.norm(baked.points(float(np.median(baked.sigma))), axis=1)
    assert 0.30 < float(r.max()) < 0.42 and float(np.median(r)) < 0.35


@pytest.mark.parametrize("device, why", [("tpu", "expected cpu or cuda"), ("nonsense", "expected cpu or cuda")]
                         + ([] if torch.cuda.is_available() else [("cuda", "sees no CUDA device here; use --device cpu")]))
def test_a_device_torch_cannot_train_on_is_one_line_and_exit_2(tmp_path: Path, device: str, why: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from nerfgrad.commands.nerf import main_train

    sphere_capture(tmp_path / "data", alpha=True)
    with pytest.raises(SystemExit) as e:
        main_train(["--data", str(tmp_path / "data"), "--run-dir", str(tmp_path / "run"), "--device", device])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith(f"nerfgrad nerf train: --device {device}: ")
    assert why in err[0] and not (tmp_path / "run").exists()


def test_growing_the_tables_keeps_the_field_they_render() -> None:
    """Coarse to fine (``--density-res-start``): the finer tables render, at their nodes, the
    density and features the coarser ones did, so a growth changes the field only between them."""
    torch.manual_seed(0)
    cfg = GridNerfConfig(density_res=9, feature_res=5, density_init=0.05, lo=(-1.0, -0.5, -1.0), hi=(1.0, 1.5, 1.0))
    m = GridNeRF(cfg, density_res=5, feature_res=3)
    with torch.no_grad():
        m.density_grid.normal_(0.0, 3.0)
        m.feature_grid.normal_(0.0, 1.0)
    nodes = torch.stack(torch.meshgrid(*[torch.linspace(lo, hi, 9) for lo, hi in zip(cfg.lo, cfg.hi)],
                                       indexing="ij"), -1).reshape(-1, 3)
    sigma = m.density(nodes)
    feat = _Trilinear.apply(m.feature_grid, *_corners(nodes, m.lo, m.hi, m.feature_res))
    m.grow(9, 5)
    assert (m.density_res, m.feature_res) == (9, 5) and m.density_grid.shape == (9 ** 3, 1)
    assert torch.allclose(m.density(nodes), sigma, rtol=1e-4, atol=1e-6)
    assert torch.allclose(_Trilinear.apply(m.feature_grid, *_corners(nodes, m.lo, m.hi, 5)), feat, atol=1e-6)
    # a grown model is the config's: what the artifact reloads at the full sizes
    assert torch.equal(GridNeRF(cfg).scale * torch.ones(1), m.scale * torch.ones(1)) and GridNeRF(cfg).shift == m.shift


def test_the_coarse_to_fine_schedule_doubles_at_most_and_ends_full_by_half_the_steps() -> None:
    from nerfgrad.pipeline.nerf.train import GROW_UNTIL, TrainConfig, table_schedule

    rows = table_schedule(TrainConfig(data="x", density_res=160, feature_res=80, steps=1000, density_res_start=16))
    assert rows[0] == (0, 16, 8) and rows[-1] == (round(GROW_UNTIL * 1000), 160, 80)
    assert all(b[1] <= 2 * a[1] and b[0] > a[0] and b[2] >= a[2] for a, b in zip(rows, rows[1:]))
    assert table_schedule(TrainConfig(data="x", steps=1000)) == [(0, 160, 80)]  # no start: full from step 0
    assert table_schedule(TrainConfig(data="x", model="mlp", density_res_start=16)) == [(0, 160, 80)]


@pytest.mark.slow
def test_a_coarse_to_fine_training_resumes_mid_growth_and_exports_full_tables(tmp_path: Path, monkeypatch) -> None:
    """~10 s: a run stopped while its tables are coarse resumes at their sizes and ends at the full ones."""
    sphere_capture(tmp_path / "data", alpha=True)
    from nerfgrad.pipeline.nerf import train as trainer

    cfg = trainer.TrainConfig(data=str(tmp_path / "data"), run_dir=str(tmp_path / "run"), resolution=HW, steps=40,
                              model="grid", density_res=24, feature_res=8, density_res_start=6, batch_rays=256,
                              samples=48, grid_res=16, grid_update_start=1000, checkpoint_every_s=0.0, threads=1)
    grown = []
    real = trainer.grow_tables

    def stop_after_first(model, opt, d, f):  # the first growth happens, then the run is "killed"
        real(model, opt, d, f)
        grown.append(d)
        if len(grown) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(trainer, "grow_tables", stop_after_first)
    with pytest.raises(KeyboardInterrupt):
        trainer.train(cfg)
    ck = torch.load(tmp_path / "run" / "ckpt.pt", weights_only=False)
    assert ck["model"]["density_grid"].shape[0] == 6 ** 3  # the last checkpoint: before the growth
    trainer.train(cfg, export_dir=str(tmp_path / "nerf"))
    assert grown[1:] == [d for _, d, _ in trainer.table_schedule(cfg)[1:]]  # every growth, the first one again
    model, _, _, _ = load_nerf(tmp_path / "nerf")
    assert isinstance(model, GridNeRF) and (model.density_res, model.feature_res) == (24, 8)


def test_a_full_grid_is_crossed_by_every_ray_that_crosses_its_box() -> None:
    """The shortcut for data without masks: on a full grid, the rays kept are those the sampled
    look-up keeps (every one crossing the box within [near, far]); on a grid with a hole, the
    look-up still decides."""
    from nerfgrad.pipeline.nerf.render import ray_segment
    from nerfgrad.pipeline.nerf.train import _hitting_rays

    gen = torch.Generator().manual_seed(7)
    o = torch.rand(4000, 3, generator=gen) * 6.0 - 3.0  # inside and outside the box
    d = torch.nn.functional.normalize(torch.randn(4000, 3, generator=gen), dim=-1)
    cfg = RenderConfig(near=0.1, far=6.0, samples=32)
    full = OccupancyGrid.full(-1.5, 1.5, res=8)
    tn, tf = ray_segment(full, o, d, cfg)
    u = (torch.arange(64, dtype=torch.float32) + 0.5) / 64
    looked = (full.lookup(o[:, None] + d[:, None] * (tn[:, None] + (tf - tn)[:, None] * u)[..., None]).any(-1)
              & (tf > tn)).nonzero().squeeze(-1)
    got = _hitting_rays(full, o, d, cfg, chunk=1000)
    assert 500 < len(got) < 4000 and torch.equal(got, looked)
    holed = OccupancyGrid(full.occupied.clone(), full.lo, full.hi)
    holed.occupied[:4] = False  # the low-x half empty
    kept = _hitting_rays(holed, o, d, cfg, chunk=1000)
    assert len(kept) < len(got) and set(kept.tolist()) <= set(got.tolist())
