"""End to end: `nerfgrad bake` on a tiny NeRF artifact and data set made here, then the service's
own loader and engine on the scene it wrote, against the bake's offline evaluation.

The NeRF is small and its density is fitted for a second to a ball (so the density threshold
has something to find); the "data set" is four silhouette views of a ball of the radius a
density level matches. Everything is tiny; the point is that every stage runs and that what the
service answers is exactly what the report measured.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from test_nerf import _look_at

from nerfgrad.pipeline.bake import BakeConfig
from nerfgrad.pipeline.evaluate import distance_metrics, slice_points
from nerfgrad.pipeline.nerf.artifact import save_nerf
from nerfgrad.pipeline.nerf.data import camera_rays
from nerfgrad.pipeline.nerf.render import OccupancyGrid, RenderConfig
from nerfgrad.commands.bake import main_report
from nerfgrad.pipeline.stages import PipelineConfig, load_truth, run_bake
from nerfgrad.engine import Engine
from nerfgrad.model.config import HeadTrainConfig
from nerfgrad.model.nerf import NeRF, NerfConfig
from nerfgrad.scene import load_scene

pytestmark = pytest.mark.slow  # every test here bakes or trains

BALL = 0.6  # density 40 (1 - |x| / BALL): the level t is the ball of radius BALL (1 - t / 40)
MASK_R = 0.4  # the masks show level t = 40/3
HW, FOCAL = 40, 60.0


def _ball_nerf() -> tuple[NeRF, OccupancyGrid]:
    torch.manual_seed(0)
    model = NeRF(NerfConfig(depth=4, width=32, skips=(2,)))
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(150):
        x = torch.rand(2048, 3, generator=g) * 1.6 - 0.8
        target = (40.0 * (1.0 - x.norm(dim=-1) / BALL)).clamp(min=0.0)
        loss = ((torch.relu(model.density(x)) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    occ = OccupancyGrid.full(-1.5, 1.5, res=12)
    occ.occupied = (occ.cell_centres().norm(dim=-1) < 0.8)  # density is zero outside, by definition
    return model.eval(), occ


def _write_dataset(root: Path) -> None:
    """A NeRF-synthetic-format data set: RGBA silhouettes of a ball of radius MASK_R."""
    angle = 2 * math.atan(0.5 * HW / FOCAL)
    for split, n in (("train", 4), ("test", 2)):
        (root / split).mkdir(parents=True)
        frames = []
        for i in range(n):
            a, e = 2 * math.pi * (i + 0.5 * (split == "test")) / n, 0.3 * (-1) ** i
            c2w = _look_at(4.0 * np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)]))
            o, d = camera_rays(torch.tensor(c2w, dtype=torch.float32), HW, HW, FOCAL)
            hit = ((o - (o * d).sum(-1, keepdim=True) * d).norm(dim=-1) < MASK_R).numpy()
            rgba = np.zeros((HW, HW, 4), np.uint8)
            rgba[..., :3] = 128
            rgba[..., 3] = np.where(hit, 255, 0)
            Image.fromarray(rgba, "RGBA").save(root / split / f"r_{i}.png")
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w.tolist()})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))


def _tiny_config() -> PipelineConfig:
    head = HeadTrainConfig(k=2, epochs=4, batches_per_epoch=25, lr=1e-2, lr_final=1e-4, seed=0, threads=1)
    return PipelineConfig(
        bake=BakeConfig(res=40, threads=1), served=head, baseline_epochs=2,
        study=replace(head, epochs=1, batches_per_epoch=10, seed=10), study_ks=(1, 2), study_at_served_sigma=True,
        sigma_sweep=(0.0, 0.3), iou_resolution=HW, iou_views=4, held_out_views=2, curve_n=1000, acc_n=2000,
        calib_n=5000, test_n=3000, slice_n=24, quiver_n=8, grad_n=500, baseline_pool=5000, threads=1, head_threads=1)


@pytest.fixture(scope="module")
def baked(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("bake")
    model, grid = _ball_nerf()
    save_nerf(root / "nerf", model, grid, RenderConfig())
    _write_dataset(root / "data")
    out = root / "scenes" / "tiny"
    rec = run_bake("tiny", root / "nerf", out, root / "work", _tiny_config(), str(root / "data"), None, reuse=True,
                   argv=["bake", "tiny"], report_dir=root / "reports")
    return root, rec


def test_the_bake_writes_a_scene_the_service_loads(baked) -> None:
    root, rec = baked
    scene = load_scene(root / "scenes", "tiny")
    assert scene.k == 2 and scene.distance.method == rec["distance_choice"]["method"]
    assert scene.metrics["distance_method"] == rec["distance_choice"]["method"]
    assert scene.provenance["trunk"]["encoding_sigma"] == rec["metrics"]["served"]["encoding_sigma"]
    assert rec["metrics"]["served"]["k"] == scene.k  # the record names the served depth, not a head's name
    assert scene.bounds.lo == (-1.5, -1.5, -1.5) and scene.bounds.hi == (1.5, 1.5, 1.5)
    assert scene.distance.logit_calibration.scale > 0
    # the IoU choice found the ball the masks show (level 40/3 <-> radius 0.4), roughly at this size
    th = rec["threshold"]
    assert th["chosen_iou"] > 0.7 and 5.0 < th["chosen"] < 25.0, th
    assert (root / "reports" / "tiny.md").is_file() and (root / "reports" / "tiny" / "quiver_x0.png").is_file()


def test_engine_answers_match_the_offline_evaluation(baked) -> None:
    root, rec = baked
    engine = Engine(load_scene(root / "scenes", "tiny"))
    cfg = _tiny_config()
    with np.load(root / "work" / "eval.npz") as ev:
        xs = slice_points(cfg.slice_n, -1.5, 1.5, x0=0.0)
        for method in ("bisection", "logit"):
            served = engine.esdf(torch.from_numpy(xs).float(), method=method).numpy()
            offline = ev[f"slice_{method}"].reshape(-1)
            # the same network and the same bisection: equal up to float32 summation order
            np.testing.assert_allclose(served, offline, rtol=0, atol=2e-4)
        # and the report's numbers follow from what the engine serves
        truth, _ = load_truth(root / "work", workers=1)
        m = distance_metrics(engine.esdf(torch.from_numpy(xs).float()).numpy().astype(np.float64),
                             truth.signed_distance(xs), _rr(rec))
        want = rec["evaluation"]["slice_x0"][rec["distance_choice"]["method"]]
        assert m["mae_world_clipped"] == pytest.approx(want["mae_world_clipped"], abs=1e-4)


def test_report_regenerates_from_the_work_dir(baked, tmp_path: Path) -> None:
    root, rec = baked
    assert main_report(["tiny", "--work", str(root / "work"), "--out", str(tmp_path)]) == 0
    text = (tmp_path / "tiny.md").read_text()
    assert "nerfgrad bake tiny" in text and f"{rec['metrics']['served']['held_out_accuracy']:.4f}" in text
    for fig in ("threshold.png", "slice_x0.png", "quiver_x0.png", "attachment_sigma0.png"):
        assert (tmp_path / "tiny" / fig).is_file()


def test_a_second_bake_reuses_the_density_bake(baked, capsys) -> None:
    root, _ = baked
    cfg = replace(_tiny_config(), sigma=0.3, sigma_sweep=(), study_ks=(2,), control=False)
    run_bake("tiny", root / "nerf", root / "scenes2" / "tiny", root / "work", cfg, str(root / "data"), 13.0,
             reuse=True, argv=["bake", "tiny"], report_dir=None)
    assert "reusing" in capsys.readouterr().out
    assert load_scene(root / "scenes2", "tiny").provenance["bake"]["density_threshold"] == 13.0


def _rr(rec: dict):
    from nerfgrad.model.config import RadiusRange

    return RadiusRange.from_world(*rec["radius_range_world"], scale=1.0)


def test_heads_trained_in_threads_equal_heads_trained_one_by_one() -> None:
    from nerfgrad.groundtruth import AnalyticTruth, Sphere
    from nerfgrad.pipeline.stages import HeadJob, train_many
    from nerfgrad.model.config import Normalisation

    torch.manual_seed(0)
    nerf = NeRF(NerfConfig(width=32))
    truth, norm = AnalyticTruth([Sphere((0.0, 0.0, 0.0), 0.5)]), Normalisation()
    jobs = [HeadJob(f"k={k}", nerf, HeadTrainConfig(k=k, epochs=2, batches_per_epoch=10, seed=k, threads=1))
            for k in (1, 2, 3)]
    one = train_many(jobs, truth, norm, workers=1)
    two = train_many(jobs, truth, norm, workers=2)
    for (a, _), (b, _) in zip(one, two):
        for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
            assert ka == kb and torch.equal(va, vb), ka
