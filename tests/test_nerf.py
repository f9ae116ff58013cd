"""The vanilla NeRF: layer layout, rendering maths, checkpoint import, and that training learns."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from nerfgrad.pipeline.nerf.artifact import import_nerf_pytorch, load_nerf, save_nerf
from nerfgrad.pipeline.nerf.data import DATA_ENV, DATASET_SOURCE, area_downsample, camera_rays, load_split
from nerfgrad.commands.nerf import main_eval, main_train
from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig, composite, ray_box, render_rays, visual_hull
from nerfgrad.pipeline.nerf.train import TrainConfig, train
from nerfgrad.model.nerf import NeRF, NerfConfig, PositionalEncoding
from tools.synth.render import look_at

torch.set_num_threads(1)


@pytest.mark.parametrize("width", [128, 256])
def test_layer_shapes_and_skip(width: int) -> None:
    m = NeRF(NerfConfig(width=width))
    assert m.embed_pos.out_dims == 63 and m.embed_dir.out_dims == 27
    assert len(m.pts_linears) == 8
    ins = [layer.in_features for layer in m.pts_linears]
    # skips=[4]: the encoded input is concatenated to the fifth layer's output, so the sixth layer is wider
    assert ins == [63] + [width] * 4 + [width + 63] + [width] * 2
    assert m.views_linears[0].in_features == width + 27 and m.views_linears[0].out_features == width // 2
    x, d = torch.randn(5, 3), torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    sigma, rgb = m(x, d)
    assert sigma.shape == (5,) and rgb.shape == (5, 3)
    assert torch.allclose(m.density(x), sigma)


def test_trunk_features_follow_the_full_forward_pass() -> None:
    torch.manual_seed(0)
    m = NeRF()
    x = torch.randn(7, 3)
    enc = m.embed_pos(x)
    h = enc
    per_layer = []
    for i, layer in enumerate(m.pts_linears):
        h = torch.relu(layer(h))
        per_layer.append(h)
        if i == 4:
            h = torch.cat((enc, h), dim=-1)
    for k in range(1, 9):
        assert torch.allclose(m.trunk_features(x, k), per_layer[k - 1], atol=1e-6)
    with pytest.raises(ValueError):
        m.trunk_features(x, 9)


def test_positional_encoding_matches_nerf_pytorch_ordering() -> None:
    pe = PositionalEncoding(2)
    x = torch.tensor([[0.1, 0.2, 0.3]])
    expect = torch.cat([x, torch.sin(x), torch.cos(x), torch.sin(2 * x), torch.cos(2 * x)], dim=-1)
    assert torch.allclose(pe(x), expect)


def test_composite_matches_analytic_transmittance_and_depth() -> None:
    # constant density sigma on [a, b] along the ray, zero elsewhere: T(t) = exp(-sigma (t - a)),
    # opacity 1 - exp(-sigma (b - a)), expected depth = a + 1/sigma - L e^{-sigma L} / (1 - e^{-sigma L})
    sigma0, a, b, n = 2.0, 1.0, 2.0, 20000
    t = torch.linspace(0.0, 3.0, n + 1)[:-1] + 1.5 / n
    delta = torch.full((1, n), 3.0 / n)
    sigma = torch.where((t > a) & (t < b), torch.tensor(sigma0), torch.tensor(0.0))[None]
    out = composite(sigma, torch.ones(1, n, 3), t[None], delta, background=0.0)
    L = b - a
    assert out["acc"].item() == pytest.approx(1 - math.exp(-sigma0 * L), abs=1e-3)
    expect_depth = a + 1 / sigma0 - L * math.exp(-sigma0 * L) / (1 - math.exp(-sigma0 * L))
    assert (out["depth"] / out["acc"]).item() == pytest.approx(expect_depth, abs=2e-3)
    i = int(torch.searchsorted(t, torch.tensor(1.5)))
    assert out["transmittance"][0, i].item() == pytest.approx(math.exp(-sigma0 * (t[i].item() - a)), abs=2e-3)
    white = composite(sigma, torch.zeros(1, n, 3), t[None], delta, background=1.0)
    assert white["rgb"][0, 0].item() == pytest.approx(math.exp(-sigma0 * L), abs=1e-3)


def test_ray_box() -> None:
    o = torch.tensor([[0.0, 0.0, 5.0], [3.0, 3.0, 5.0]])
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    tn, tf = ray_box(o, d, torch.full((3,), -1.0), torch.full((3,), 1.0))
    assert tn[0].item() == pytest.approx(4.0) and tf[0].item() == pytest.approx(6.0)
    assert tn[1] > tf[1]  # misses


def _nerf_pytorch_state(model: NeRF) -> dict:
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("width", [128, 256])
def test_import_nerf_pytorch_round_trips(tmp_path: Path, width: int) -> None:
    torch.manual_seed(1)
    coarse, fine = NeRF(NerfConfig(width=width)), NeRF(NerfConfig(width=width))
    ckpt = tmp_path / "200000.tar"
    torch.save({"global_step": 200000, "network_fn_state_dict": _nerf_pytorch_state(coarse),
                "network_fine_state_dict": _nerf_pytorch_state(fine), "optimizer_state_dict": {}}, ckpt)
    out = import_nerf_pytorch(ckpt, tmp_path / "nerf")
    model, grid, _, meta = load_nerf(out)
    assert model.config.width == width and model.config.skips == (4,)
    assert meta["provenance"]["network"] == "network_fine_state_dict"
    x, d = torch.randn(9, 3), torch.nn.functional.normalize(torch.randn(9, 3), dim=-1)
    for a, b in zip(model(x, d), fine(x, d)):
        assert torch.equal(a, b)
    assert bool(grid.lookup(x.clamp(-1.4, 1.4)).all())  # no grid in nerf-pytorch: the whole box is live


def test_load_nerf_names_the_file_and_field(tmp_path: Path) -> None:
    save_nerf(tmp_path, NeRF(NerfConfig(width=32)), OccupancyGrid.full(), RenderConfig())
    meta = json.loads((tmp_path / "nerf.json").read_text())
    del meta["grid"]
    (tmp_path / "nerf.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"nerf\.json.*'grid'"):
        load_nerf(tmp_path)


# --- a tiny synthetic NeRF-synthetic data set: a red ball on white, seen from a ring of cameras ---

def _look_at(eye: np.ndarray) -> np.ndarray:
    """An OpenGL camera-to-world at ``eye`` looking at the origin (tools.synth's camera rig)."""
    return look_at(np.asarray(eye, dtype=np.float64), np.zeros(3))


def make_ball_dataset(root: Path, n_views: int = 12, size: int = 32, radius: float = 0.6) -> None:
    angle = 0.69
    focal = 0.5 * size / math.tan(0.5 * angle)
    for split in ("train", "test"):
        (root / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for v in range(n_views):
            th = 2 * math.pi * v / n_views + (0.3 if split == "test" else 0.0)
            eye = np.array([4.0 * math.cos(th), 4.0 * math.sin(th), 1.5])
            c2w = _look_at(eye)
            o, d = camera_rays(torch.tensor(c2w, dtype=torch.float32), size, size, focal)
            b = (o * d).sum(-1)
            disc = b ** 2 - ((o * o).sum(-1) - radius ** 2)
            hit = (disc > 0).numpy()
            rgba = np.zeros((size, size, 4), dtype=np.uint8)
            rgba[hit] = [220, 30, 30, 255]
            Image.fromarray(rgba, "RGBA").save(root / split / f"r_{v}.png")
            frames.append({"file_path": f"./{split}/r_{v}", "transform_matrix": c2w.tolist()})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))


def test_reader_composites_on_white_and_area_downsamples(tmp_path: Path) -> None:
    make_ball_dataset(tmp_path, n_views=2, size=32)
    full, half = load_split(tmp_path, "train", 32), load_split(tmp_path, "train", 16)
    assert full.rgb.shape == (2, 32, 32, 3) and half.rgb.shape == (2, 16, 16, 3)
    assert torch.allclose(full.rgb[0, 0, 0], torch.ones(3))  # background is white
    assert torch.allclose(half.rgb, torch.stack([torch.from_numpy(area_downsample(im.numpy(), 2)) for im in full.rgb]))
    assert half.focal == pytest.approx(full.focal / 2)


def test_visual_hull_keeps_the_ball(tmp_path: Path) -> None:
    make_ball_dataset(tmp_path, n_views=8, size=32)
    v = load_split(tmp_path, "train", 32)
    grid = visual_hull(v.alpha, v.c2w, v.focal, res=32)
    pts = torch.nn.functional.normalize(torch.randn(500, 3), dim=-1) * 0.55
    assert bool(grid.lookup(pts).all())
    assert grid.occupied.float().mean() < 0.3  # and carves most of the box away
    assert not bool(grid.lookup(torch.tensor([[1.3, 1.3, 1.3]])).any())


@pytest.mark.slow
def test_a_few_training_steps_lower_the_loss_and_resume(tmp_path: Path) -> None:
    make_ball_dataset(tmp_path / "data", n_views=8, size=32)
    cfg = TrainConfig(data=str(tmp_path / "data"), run_dir=str(tmp_path / "run"), resolution=16, steps=60,
                      model="mlp", batch_rays=256, width=32, samples=32, grid_res=32, lr=3e-3, lr_final=1e-3,
                      grid_update_start=1000, checkpoint_every_s=0.0, threads=1)
    model = NeRF(NerfConfig(width=32))
    torch.manual_seed(cfg.seed)
    views = load_split(cfg.data, "train", 16)
    grid = visual_hull(views.alpha, views.c2w, views.focal, res=32)
    o, d = camera_rays(views.c2w, 16, 16, views.focal)
    o, d, tgt = o.reshape(-1, 3), d.reshape(-1, 3), views.rgb.reshape(-1, 3)
    before = torch.mean((render_rays(model, grid, o, d, RenderConfig(samples=32), False)["rgb"] - tgt) ** 2).item()
    summary = train(cfg, export_dir=str(tmp_path / "nerf"))
    trained, grid2, rcfg, meta = load_nerf(tmp_path / "nerf")
    with torch.no_grad():
        after = torch.mean((render_rays(trained, grid2, o, d, rcfg, False)["rgb"] - tgt) ** 2).item()
    assert summary["steps"] == 60 and meta["training"]["config"]["steps"] == 60
    # NeRF-synthetic: the paper's near/far and white, as the shipped Lego NeRF was trained; the provenance says so
    assert meta["render"] == {"near": 2.0, "far": 6.0, "samples": 32, "background": 1.0, "white_background": True}
    prov = meta["provenance"]["data"]
    assert prov["format"] == "NeRF-synthetic" and prov["has_alpha"] and prov["background_mode"] == "white"
    assert prov["box"]["lo"] == [-1.5] * 3 and prov["resolution"] == 16 and prov["name"] == "data"
    assert after < 0.5 * before
    # a rerun with a longer schedule resumes from the checkpoint instead of starting over
    cont = train(TrainConfig(**{**cfg.__dict__, "steps": 70}))
    assert cont["steps"] == 70


# --- `nerfgrad nerf eval` and `nerf train` on the command line ---

def _tiny_scene(root: Path) -> tuple[Path, Path]:
    """A scene directory as shipped (an untrained tiny NeRF with its own test_metrics.json and
    strip), and a two-view data set for it."""
    make_ball_dataset(root / "data", n_views=2, size=16)
    scene = root / "scenes" / "tiny"
    save_nerf(scene / "nerf", NeRF(NerfConfig(width=32)), OccupancyGrid.full(), RenderConfig(samples=8))
    (scene / "nerf" / "test_metrics.json").write_text('{"psnr_db": 31.0, "views": 200}\n')
    (scene / "nerf" / "test_strip.png").write_bytes(b"\x89PNG the shipped picture")
    return scene, root / "data"


def _snapshot(d: Path) -> dict[Path, bytes]:
    return {p.relative_to(d): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _exit_2(run, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as e:
        run(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    return err


def test_nerf_eval_writes_a_report_dir_and_leaves_the_scene_byte_for_byte(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    scene, data = _tiny_scene(tmp_path)
    before = _snapshot(scene)
    monkeypatch.chdir(tmp_path)
    main_eval([str(scene), "--data", str(data), "--views", "2", "--resolution", "16", "--threads", "1"])
    out = tmp_path / "runs" / "reports" / "tiny" / "nerf-eval"  # the default report dir: runs/reports/<scene>/nerf-eval
    res = json.loads((out / "test_metrics.json").read_text())
    assert res["views"] == 2 and res["resolution"] == 16 and len(res["per_view_db"]) == 2
    assert math.isfinite(res["psnr_db"]) and (out / "test_strip.png").read_bytes()[:4] == b"\x89PNG"
    assert "PSNR" in capsys.readouterr().out
    # the nerf/ directory itself, with --out elsewhere: the scene is still untouched
    main_eval([str(scene / "nerf"), "--data", str(data), "--views", "1", "--resolution", "16", "--threads", "1",
               "--out", str(tmp_path / "elsewhere")])
    assert json.loads((tmp_path / "elsewhere" / "test_metrics.json").read_text())["views"] == 1
    assert _snapshot(scene) == before


def test_nerf_eval_refuses_to_write_into_the_scene(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene, data = _tiny_scene(tmp_path)
    before = _snapshot(scene)
    for flag, target in (("--out", scene / "nerf"), ("--out", scene), ("--strip", scene / "nerf" / "test_strip.png")):
        err = _exit_2(main_eval, [str(scene), "--data", str(data), "--resolution", "16", flag, str(target)], capsys)
        assert f"{flag} {target}" in err and "never into a shipped artifact" in err
    assert _snapshot(scene) == before


def test_commands_that_read_the_data_set_say_where_to_get_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    scene, _ = _tiny_scene(tmp_path)
    missing = tmp_path / "no-data"
    monkeypatch.delenv(DATA_ENV, raising=False)
    err = _exit_2(main_train, ["--run-dir", str(tmp_path / "run")], capsys)
    assert "--data is required" in err and DATA_ENV in err
    err = _exit_2(main_eval, [str(scene)], capsys)
    assert "--data is required" in err and DATA_ENV in err
    for run, argv in ((main_train, ["--data", str(missing)]), (main_eval, [str(scene), "--data", str(missing)])):
        err = " ".join(_exit_2(run, argv, capsys).split())
        assert f"{missing}" in err and DATASET_SOURCE in err
    monkeypatch.setenv(DATA_ENV, str(missing))  # the variable stands in for --data
    assert f"{missing}" in _exit_2(main_eval, [str(scene)], capsys)
    assert not (tmp_path / "run").exists()
