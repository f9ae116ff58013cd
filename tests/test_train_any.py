"""The NeRF trainer, renderer, evaluation and bake threshold on data that is not NeRF-synthetic: a
nerfstudio transforms.json of a sphere, 16x16 views with per-frame, off-centre principal points,
with alpha and without. Each view's intrinsics are used (the hull, the rays, the renders, the
silhouettes), the box is the data's, the background is handled per case, and what was done is
recorded in the artifact."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from test_nerf import _exit_2, _look_at, _snapshot
from test_occupancy_bake import BallDensity, radius_of

from nerfgrad.pipeline.bake import BakeConfig, bake_density
from nerfgrad.pipeline.nerf.artifact import load_nerf
from nerfgrad.pipeline.nerf.datasets import RANDOM_MEAN, read_dataset
from nerfgrad.commands.nerf import main_eval, main_train
from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig, render_image, render_rays, visual_hull
from nerfgrad.pipeline.nerf.views import pinhole_rays
from nerfgrad.pipeline.stages import PipelineConfig, stage_threshold
from nerfgrad.model.nerf import NeRF, NerfConfig

torch.set_num_threads(1)

HW, RADIUS, VIEWS = 16, 0.35, 10  # frames 0 and 8 are held out for testing (every 8th), 8 train
FX, FY = 30.0, 31.0
#: (cx, cy) of even and odd frames, pixels: off-centre by 3 to 2.5 px, and not one camera for all frames
PRINCIPAL = ((5.0, 10.0), (10.5, 5.5))
SPHERE_RGB = np.array([0.9, 0.35, 0.2])
BACKDROP_RGB = np.array([0.25, 0.5, 0.85])  # what a capture without alpha shows behind the sphere


def sphere_capture(root: Path, alpha: bool) -> dict:
    """A nerfstudio folder (transforms.json + images/) of a ball of radius RADIUS at the origin,
    rendered exactly through each frame's own pinhole; returns the JSON written."""
    frames = []
    for i in range(VIEWS):
        a, e = 2 * math.pi * i / VIEWS, (0.5 if i % 2 else -0.3)
        c2w = _look_at(3.2 * np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)]))
        cx, cy = PRINCIPAL[i % 2]
        o, d = pinhole_rays(torch.tensor(c2w, dtype=torch.float32), HW, HW, FX, FY, cx, cy)
        b = (o * d).sum(-1)
        hit = (b ** 2 - ((o * o).sum(-1) - RADIUS ** 2) > 0).numpy()
        px = np.zeros((HW, HW, 4 if alpha else 3))
        px[..., :3] = 0.0 if alpha else BACKDROP_RGB
        px[hit, :3] = SPHERE_RGB
        if alpha:
            px[hit, 3] = 1.0
        name = f"images/frame_{i + 1:05d}.png"
        (root / "images").mkdir(parents=True, exist_ok=True)
        Image.fromarray((px * 255).round().astype(np.uint8), "RGBA" if alpha else "RGB").save(root / name)
        frames.append({"file_path": name, "transform_matrix": c2w.tolist(), "cx": cx, "cy": cy})
    meta = {"camera_model": "PINHOLE", "w": HW, "h": HW, "fl_x": FX, "fl_y": FY, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    return meta


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> dict[bool, Path]:
    """The capture with alpha (True) and without (False), written once for the module."""
    out = {}
    for alpha in (True, False):
        out[alpha] = tmp_path_factory.mktemp("alpha" if alpha else "opaque")
        sphere_capture(out[alpha], alpha=alpha)
    return out


@pytest.fixture(params=[True, False], ids=["alpha", "no-alpha"])
def capture(request: pytest.FixtureRequest, captures: dict[bool, Path]) -> tuple[Path, bool]:
    return captures[request.param], request.param


def test_the_reader_sees_a_per_frame_off_centre_camera(capture: tuple[Path, bool]) -> None:
    root, alpha = capture
    ds = read_dataset(root, HW)
    assert not ds.train.shared_pinhole and (ds.train.alpha is not None) == alpha
    assert ds.near_far == (0.0, math.inf)  # not NeRF-synthetic: the box alone bounds a ray
    assert ds.box.lo != (-1.5,) * 3 and all(lo < -RADIUS and hi > RADIUS for lo, hi in zip(ds.box.lo, ds.box.hi))


def test_visual_hull_projects_through_each_views_intrinsics(captures: dict[bool, Path]) -> None:
    ds = read_dataset(captures[True], HW, ("train",))
    v, box = ds.train, (ds.box.lo, ds.box.hi)
    ball = torch.nn.functional.normalize(torch.randn(2000, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    ball = ball * RADIUS * torch.rand(2000, 1, generator=torch.Generator().manual_seed(1)) ** (1 / 3) * 0.95
    hull = visual_hull(v.alpha, v.c2w, v.intrinsics, res=32, lo=box[0], hi=box[1])
    assert bool(hull.lookup(ball).all())  # every point of the ball survives
    assert hull.occupied.float().mean() < 0.5  # and the box is carved (conservatively: masks padded by 2 of 16 px)
    # the same masks read as one centred pinhole carve the ball itself: the principal point matters
    centred = visual_hull(v.alpha, v.c2w, FX, res=32, lo=box[0], hi=box[1])
    assert centred.lookup(ball).float().mean() < 0.97  # (0.93: 7% of the ball carved away)


def test_render_image_takes_each_views_intrinsics(capture: tuple[Path, bool]) -> None:
    root, _ = capture
    v = read_dataset(root, HW, ("test",)).test
    torch.manual_seed(0)
    model, grid, cfg = NeRF(NerfConfig(width=16)), OccupancyGrid.full(-1.0, 1.0), RenderConfig(0.0, math.inf, 16)
    o, d = v.rays()
    for i in range(len(v.names)):
        img = render_image(model, grid, v.c2w[i], HW, HW, v.intrinsics[i], cfg)
        with torch.no_grad():
            want = render_rays(model, grid, o[i].reshape(-1, 3), d[i].reshape(-1, 3), cfg, False)["rgb"]
        assert torch.allclose(img, want.reshape(HW, HW, 3).clamp(0, 1), atol=1e-6)


def _train(root: Path, out: Path, *extra: str) -> dict:
    main_train(["--data", str(root), "--run-dir", str(out / "run"), "--export", str(out / "scene" / "nerf"),
                "--resolution", str(HW), "--steps", "6", "--batch-rays", "128", "--density-res", "16", "--feature-res", "8", "--samples", "16",
                "--grid-res", "16", "--grid-update-start", "3", "--grid-update-every", "3",
                "--checkpoint-every-s", "0", "--threads", "1", *extra])
    return json.loads((out / "scene" / "nerf" / "nerf.json").read_text())


@pytest.mark.parametrize(("alpha", "background"), [(True, "auto"), (True, "random"), (False, "auto")],
                         ids=["alpha-white", "alpha-random", "no-alpha-random"])
def test_train_export_and_eval_record_what_the_data_is(
        captures: dict[bool, Path], alpha: bool, background: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    root = captures[alpha]
    data_before = _snapshot(root)
    meta = _train(root, tmp_path, "--background", background)
    out = capsys.readouterr().out
    assert ("no visual hull (no alpha in the images)" in out) == (not alpha)
    ds = read_dataset(root, HW, ("train",))
    # the grid and every ray's segment are the data's box, with no near/far planes of NeRF-synthetic's
    assert meta["grid"]["lo"] == pytest.approx(list(ds.box.lo)) and meta["grid"]["hi"] == pytest.approx(list(ds.box.hi))
    mode = "random" if background == "random" or not alpha else "white"
    assert meta["render"]["near"] == 0.0 and meta["render"]["far"] is None
    assert meta["render"]["background"] == (1.0 if alpha else RANDOM_MEAN)  # test images on white; opaque ones on grey
    prov = meta["provenance"]["data"]
    assert prov["format"] == "nerfstudio" and prov["name"] == root.name and prov["has_alpha"] == alpha
    assert prov["box"]["lo"] == pytest.approx(list(ds.box.lo)) and prov["box"]["source"] == ds.box.source
    assert prov["resolution"] == HW and prov["splits"]["train"] == {"views": 8, "hw": [HW, HW]}
    assert prov["background_mode"] == mode and ("random background" in prov["background"]) == (mode == "random")
    assert "lego" not in json.dumps(meta["provenance"]).lower()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["steps"] == 6 and summary["background"]["mode"] == mode
    assert summary["background"]["handling"] == prov["background"]
    _, _, rcfg, _ = load_nerf(tmp_path / "scene" / "nerf")
    assert math.isinf(rcfg.far)

    # `nerf eval` renders each test view through its own intrinsics, into its report dir only
    scene_before = _snapshot(tmp_path / "scene")
    main_eval([str(tmp_path / "scene"), "--data", str(root), "--out", str(tmp_path / "report"), "--threads", "1"])
    res = json.loads((tmp_path / "report" / "test_metrics.json").read_text())
    assert res["views"] == 2 and res["resolution"] == HW and all(math.isfinite(p) for p in res["per_view_db"])
    assert 0.5 < res["box_coverage"] < 1.0 and res["background"] == meta["render"]["background"]
    assert (tmp_path / "report" / "test_strip.png").is_file()
    assert _snapshot(tmp_path / "scene") == scene_before and _snapshot(root) == data_before


@pytest.mark.slow
def test_a_short_training_renders_the_held_out_views_through_their_own_intrinsics(tmp_path: Path) -> None:
    """~6 s: 300 steps on the RGBA capture reach about 35 dB on its two held-out views, which a
    render through a centred principal point (3 px off) could not (about 12 dB)."""
    sphere_capture(tmp_path / "data", alpha=True)
    from nerfgrad.pipeline.nerf.evaluate import evaluate
    from nerfgrad.pipeline.nerf.train import TrainConfig, train

    cfg = TrainConfig(data=str(tmp_path / "data"), run_dir=str(tmp_path / "run"), resolution=HW, steps=300,
                      model="mlp", batch_rays=512, width=32, samples=32, grid_res=32, lr=3e-3, lr_final=5e-4, grid_update_start=100,
                      grid_update_every=100, checkpoint_every_s=1e9, threads=1)
    train(cfg, export_dir=str(tmp_path / "nerf"))
    assert evaluate(tmp_path / "nerf", tmp_path / "data", 2, threads=1)["psnr_db"] > 28.0


def test_bake_threshold_takes_any_layout(capture: tuple[Path, bool], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    root, alpha = capture
    baked = bake_density(BallDensity(), OccupancyGrid.full(), BakeConfig(res=64, floor=1.0, threads=1), progress=False)
    cfg = replace(PipelineConfig.quick(), iou_resolution=HW, iou_views=8, held_out_views=2)
    if alpha:  # the masks' ball (radius 0.35) is BallDensity's level 30; the silhouettes go through each view's cx, cy
        th = stage_threshold(baked, str(root), None, cfg, tmp_path)
        assert abs(radius_of(th["chosen"]) - RADIUS) < 0.06 and th["chosen_iou"] > 0.7, th
        assert th["held_out"]["views"] == 2 and th["held_out"]["iou"] > 0.6
        return
    # no masks: the rendered surface. Along a ray through the centre sigma = 100 s / 0.5 at depth s
    # into the ball, so its opacity crosses 1/2 at s = sqrt(ln 2 / 100) = 0.083, radius 0.417; a ray
    # off the centre crosses the shell obliquely, so nearer the ball's edge (0.5)
    th = stage_threshold(baked, str(root), None, cfg, tmp_path)
    assert 0.5 - math.sqrt(math.log(2) / 100) - 3.0 / 64 < radius_of(th["chosen"]) < radius_of(baked.floor), th
    i = th["thresholds"].index(th["chosen"])
    assert th["depth_error"][i] <= min(th["depth_error"]) + 0.05 * 3.0 / 64 < th["depth_error"][0] < th["depth_error"][-1]
    assert th["surface_rays"] > 0 and not th["sparse"] and "accumulated opacity crosses 1/2" in th["rule"]
    assert json.loads((tmp_path / "threshold.json").read_text())["chosen"] == th["chosen"]
    (tmp_path / "threshold.json").unlink()
    err = _exit_2(lambda argv: stage_threshold(baked, None, None, cfg, tmp_path), [], capsys)
    assert len(err.strip().splitlines()) == 1 and "no --data given" in err and "--threshold SIGMA" in err
    missing = tmp_path / "nowhere"
    err = _exit_2(lambda argv: stage_threshold(baked, str(missing), None, cfg, tmp_path), [], capsys)
    assert err.startswith(f"nerfgrad bake: {missing}: not found") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "threshold.json").exists()


def test_near_keeps_every_ray_off_its_own_camera(captures: dict[bool, Path], tmp_path: Path) -> None:
    """``--near`` (world units) replaces the data's rule, is recorded in the artifact, and no sample
    the renderer takes lies nearer its camera than that."""
    meta = _train(captures[False], tmp_path, "--near", "0.3")
    assert meta["render"]["near"] == 0.3 and meta["render"]["far"] is None
    model, grid, rcfg, _ = load_nerf(tmp_path / "scene" / "nerf")
    o, d = read_dataset(captures[False], HW, ("train",)).train.rays()
    out = render_rays(model, grid, o[0].reshape(-1, 3), d[0].reshape(-1, 3), rcfg, False)
    live = out["weights"] > 0
    assert live.any() and float(out["t"][live].min()) >= 0.3
    with pytest.raises(SystemExit):  # a negative near is refused like every bounded flag
        main_train(["--data", str(captures[False]), "--run-dir", str(tmp_path / "r2"), "--near", "-1"])
