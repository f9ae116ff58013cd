"""Nothing the NeRF did not model is served as free (issue 38, item 1).

A built scene's bounds, bake grid and ground truth span its data box (what the NeRF modelled,
from the data or ``--box``), not the cube around it, and the box's exterior is an obstacle: to
the ground truth the head learns from, and to the server, which answers no clearance beyond the
bounds. Before this, a box smaller than its cube left a margin inside the served bounds that the
NeRF never modelled (zero density, so "seen" and free), and the server answered clearance there
and beyond the bounds. All data are made here: the demo scene, tiny grids, a tiny build.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from nerfgrad.commands.build import main_build
from nerfgrad.engine import Engine
from nerfgrad.groundtruth import PointCloudTruth
from nerfgrad.pipeline.bake import BAKE_FILE, BakeConfig, BakedDensity
from nerfgrad.pipeline.build import BuildConfig, _bake_config
from nerfgrad.pipeline.stages import bake_normalisation
from nerfgrad.scene import load_scene, update_scene_json
from nerfgrad.serving.batching import BatchConfig
from test_build import BLOCKS, TINY

from tools.synth.render import write_dataset
from tools.testing import LiveServer

SCENE = "spheres"


def test_the_exterior_of_the_box_is_an_obstacle_to_the_ground_truth() -> None:
    """A 16^3 grid over a box that is not a cube, one occupied cell in the middle: near a face the
    distance is the face's, beyond the box everything is inside an obstacle."""
    lo, hi = np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.6])
    occ = np.zeros((16, 16, 16), bool)
    occ[8, 8, 8] = True
    truth = PointCloudTruth.from_voxels(occ, lo, hi).with_exterior(lo, hi)
    near_face = np.array([[0.0, 0.45, 0.3], [-0.95, 0.0, 0.3], [0.0, 0.0, 0.58]])
    np.testing.assert_allclose(truth.signed_distance(near_face), [0.05, 0.05, 0.02], atol=1e-12)
    assert (truth.label(near_face, np.array([0.06, 0.06, 0.03])) == 1).all()
    assert (truth.label(near_face, np.array([0.04, 0.04, 0.01])) == 0).all()
    g = truth.signed_distance_gradient(near_face)
    np.testing.assert_allclose(g, [[0, -1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)  # away from the face
    beyond = np.array([[0.0, 0.0, 0.9], [1.3, 0.0, 0.3], [0.0, -0.7, -0.2]])
    assert truth.inside(beyond).all() and (truth.label(beyond, 0.0075) == 1).all()
    np.testing.assert_allclose(truth.signed_distance(beyond), [-0.3, -0.3, -np.hypot(0.2, 0.2)], atol=1e-12)
    # without the exterior (the rule before): the same points are free, metres of "clearance"
    plain = PointCloudTruth.from_voxels(occ, lo, hi)
    assert (plain.signed_distance(beyond) > 0.3).all()


def test_a_bake_over_a_box_that_is_not_a_cube_keeps_its_box() -> None:
    """Cell centres, the saved and loaded box and the exterior flag of a per-axis grid."""
    lo, hi = (-1.0, -0.5, 0.0), (1.0, 0.5, 0.6)
    cfg = BakeConfig(res=4, lo=lo, hi=hi)
    np.testing.assert_allclose(cfg.cells3(), [0.5, 0.25, 0.15])
    assert cfg.cell() == 0.5
    baked = BakedDensity(res=4, lo=lo, hi=hi, floor=0.5, cells=np.array([0, 63], np.uint32),
                         sigma=np.array([1.0, 2.0], np.float32), evaluated=64, exterior_occupied=True)
    np.testing.assert_allclose(baked.points(), [[-0.75, -0.375, 0.075], [0.75, 0.375, 0.525]])
    truth = baked.truth(0.5)
    assert truth.exterior is not None and truth.inside(np.array([[0.0, 0.0, 0.7]])).all()


def test_round_trip_of_a_baked_box(tmp_path: Path) -> None:
    baked = BakedDensity(res=4, lo=(-1.0, -0.5, 0.0), hi=(1.0, 0.5, 0.6), floor=0.5, cells=np.array([5], np.uint32),
                         sigma=np.array([1.0], np.float32), evaluated=64, exterior_occupied=True)
    back = BakedDensity.load(baked.save(tmp_path / BAKE_FILE))
    assert back.lo == (-1.0, -0.5, 0.0) and back.hi == (1.0, 0.5, 0.6) and back.exterior_occupied
    cube = BakedDensity(res=4, lo=-1.5, hi=1.5, floor=0.5, cells=np.array([5], np.uint32),
                        sigma=np.array([1.0], np.float32), evaluated=64)
    old = BakedDensity.load(cube.save(tmp_path / "cube.npz"))  # a cube stays one number per bound
    assert old.lo == -1.5 and old.hi == 1.5 and not old.exterior_occupied


def test_the_build_bakes_and_serves_the_data_box_not_the_cube_around_it() -> None:
    box = {"lo": [-1.2, -1.0, -0.9], "hi": [1.2, 1.0, 0.5]}
    cfg = _bake_config(BuildConfig(name="x", data="d"), box)
    assert cfg.bake.lo == (-1.2, -1.0, -0.9) and cfg.bake.hi == (1.2, 1.0, 0.5) and cfg.bake.exterior_occupied
    norm = bake_normalisation(cfg.bake)  # the head's cube: around the box, centred on it
    np.testing.assert_allclose(norm.centre, [0.0, 0.0, -0.2])
    assert norm.scale == pytest.approx(1.2)


@pytest.fixture()
def smaller_box(scenes_dir: Path, tmp_path: Path) -> Path:
    """The demo scene with its bounds shrunk to a box smaller than its [-1.5, 1.5]^3 cube (as a
    build's data box is): the head knows the margin, the box says it was never modelled."""
    shutil.copytree(scenes_dir / SCENE, tmp_path / SCENE)

    def shrink(meta: dict) -> None:
        meta["bounds"] = {"lo": [-1.5, -1.5, -1.5], "hi": [1.5, 1.5, 0.6]}
    update_scene_json(tmp_path, SCENE, shrink)
    return tmp_path


def _margin(n: int = 500) -> torch.Tensor:
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.4, 1.4, size=(n, 3))
    x[:, 2] = rng.uniform(0.62, 1.45, size=n)  # between the box's top (0.6) and the cube's (1.5)
    return torch.from_numpy(x).float()


def test_a_query_in_the_margin_gets_no_clearance(smaller_box: Path) -> None:
    """The issue's defect: the served bounds were the cube, and the margin between the data box and
    the cube was answered as free. Every method now answers no clearance there, occupancy 1."""
    engine = Engine(load_scene(smaller_box, SCENE))
    x = _margin()
    for method in ("bisection", "logit"):
        d, g = engine.gradient(x, method)
        assert (d <= engine.r_min + 1e-6).all(), (method, float(d.max()))
        assert (g[:, 2] < 0).all()  # back down into the box
    assert torch.equal(engine.occupancy(x, engine.r_min), torch.ones(len(x)))


@pytest.mark.slow
@pytest.mark.e2e
def test_a_build_with_a_box_smaller_than_its_cube_serves_no_margin(tmp_path: Path) -> None:
    """End to end: a tiny build with --box narrower than the cube around it. scene.json and GET
    /scenes carry the box, the bake spans it, and points in the old margin (above the box's top,
    inside the cube that was served before) get no clearance from the head or the table."""
    write_dataset(BLOCKS, tmp_path / "data", size=32, views={"train": 16, "val": 2, "test": 4}, progress=False)
    box = [-1.2, -1.2, -0.9, 1.2, 1.2, 0.5]
    assert main_build(["blocks", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "scenes"), "--report",
                       str(tmp_path / "reports"), "--work", str(tmp_path / "work"), *TINY,
                       "--box=" + ",".join(str(v) for v in box)]) == 0
    scene = load_scene(tmp_path / "scenes", "blocks")
    assert list(scene.bounds.lo) == box[:3] and list(scene.bounds.hi) == box[3:]
    baked = BakedDensity.load(tmp_path / "work" / "bake" / BAKE_FILE)
    assert baked.lo == tuple(box[:3]) and baked.hi == tuple(box[3:]) and baked.exterior_occupied
    meta = json.loads((tmp_path / "scenes" / "blocks" / "scene.json").read_text())
    assert meta["provenance"]["bake"]["exterior_occupied"] is True
    x = np.array([[0.0, 0.0, 0.9], [0.5, -0.5, 1.1], [-0.8, 0.3, 0.7]], np.float32)  # the old margin
    with LiveServer(tmp_path / "scenes", batch=BatchConfig(threads=1, max_wait_us=0)) as srv:
        listed = httpx.get(f"{srv.http_url}/scenes", timeout=30).json()
        for method in ("bisection", "table"):
            r = httpx.post(f"{srv.http_url}/scenes/blocks/esdf", params={"method": method},
                           json={"points": x.tolist()}, timeout=30)
            assert r.status_code == 200, r.text
            assert max(r.json()["distance"]) <= scene.radius_range.world[0] + 1e-6, (method, r.json())
    entry = next(s for s in (listed["scenes"] if isinstance(listed, dict) else listed) if s["name"] == "blocks")
    assert entry["bounds"] == {"lo": box[:3], "hi": box[3:]}
