"""The plane-sweep stereo start (nerfgrad.pipeline.nerf.stereo) on a small interior rendered here,
judged against the mesh it was rendered from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from nerfgrad.pipeline.nerf.datasets import read_dataset
import torch

from nerfgrad.pipeline.nerf.render import composite
from nerfgrad.pipeline.nerf.stereo import (CLEAR_RAW, OPAQUE_RAW, DepthMaps, StereoConfig, depth_prior, initial_density,
                                        ray_targets, sweep)
from tools.synth.environments import box_room
from tools.synth.primitives import union_sdf
from tools.synth.render import write_dataset


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory):
    """The box room seen from inside, 24 views at 32 px: the inside-out case a fog start fails on."""
    root = tmp_path_factory.mktemp("stereo") / "box"
    env = box_room(0)
    write_dataset(env, root, size=32, views={"train": 24, "val": 1, "test": 1}, progress=False)
    ds = read_dataset(root, 32, ("train",), box=0.75)
    return env, root, ds


def _mesh_depth(root: Path, views) -> np.ndarray:
    """(N, H, W) distance to the mesh's first hit along every pixel's ray; NaN where none."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from tools.synth.depth import mesh_depth

    o, d = views.rays()
    true = mesh_depth(RayMeshIntersector(trimesh.load(root / "mesh.ply", force="mesh")), o.reshape(-1, 3), d.reshape(-1, 3))
    return true.reshape(views.rgb.shape[:3])


def test_trusted_depths_sit_on_the_mesh(room) -> None:
    """Where the sweep trusts a depth, it is the mesh's to within a few plane spacings for most
    pixels, and the flat patches it cannot match are left out, not guessed."""
    _, root, ds = room
    maps = sweep(ds.train, ds.box.lo, ds.box.hi, StereoConfig(planes=64), progress=False)
    true = _mesh_depth(root, ds.train)
    got = maps.depth.numpy()
    ok = ~np.isnan(got) & ~np.isnan(true)
    assert 0.1 < maps.trusted < 0.95
    err = np.abs(got[ok] - true[ok])
    assert np.median(err) < 0.05  # the room is 1.4 across
    assert np.median(got[ok] / true[ok]) == pytest.approx(1.0, abs=0.05)  # no shell in front of the camera
    assert (err < 2 * maps.step.numpy()[ok] + 0.05).mean() > 0.7


def test_the_fused_start_is_clear_in_front_of_the_cameras_and_opaque_at_the_walls(room) -> None:
    """No clear node lies inside a shape; the opaque ones hug the surfaces; no node around a camera
    starts opaque and many start clear, which is what keeps the trainer off the shell in front of it."""
    env, _, ds = room
    maps = sweep(ds.train, ds.box.lo, ds.box.hi, StereoConfig(planes=64), progress=False)
    res = 24
    raw, counts = initial_density(maps, ds.box.lo, ds.box.hi, res, fog=-1.0)
    assert counts["opaque"] > 0 and counts["clear"] > 0
    axes = [np.linspace(a, b, res) for a, b in zip(ds.box.lo, ds.box.hi)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sd = union_sdf(list(env.primitives), nodes)
    cell = 1.5 / (res - 1)
    raw = raw.numpy()
    assert set(np.unique(raw)) <= {OPAQUE_RAW, CLEAR_RAW, -1.0}
    assert (sd[raw == CLEAR_RAW] > 0).all()
    assert (sd[raw == OPAQUE_RAW] < 2 * cell).mean() > 0.8
    eyes = ds.train.c2w[:, :3, 3].numpy()
    near_eye = np.linalg.norm(nodes[:, None] - eyes[None], axis=-1).min(1) < 0.1
    # nodes behind a camera are seen by no ray of its own and may stay fog; none may start opaque
    assert (raw[near_eye] == CLEAR_RAW).mean() > 0.2 and not (raw[near_eye] == OPAQUE_RAW).any()


def test_the_depth_prior_is_zero_in_the_band_and_pulls_a_wall_forward() -> None:
    """A ray whose surface sits at its stereo depth costs nothing; one whose surface sits 0.3
    behind costs its distance outside the band, and the gradient raises the density at the stereo
    depth and lowers it behind; a ray with no trusted depth costs nothing."""
    t = torch.linspace(0.05, 2.0, 40)[None].repeat(3, 1)  # samples 0.05 apart
    delta = torch.full_like(t, 0.05)
    sigma = torch.zeros(3, 40)
    at = int(torch.argmin((t[0] - 1.1).abs()))
    behind = int(torch.argmin((t[0] - 1.4).abs()))
    sigma[0, at] = sigma[2, at] = 200.0
    sigma[1, behind] = 200.0
    sigma.requires_grad_(True)
    w = composite(sigma, torch.zeros(3, 40, 3), t, delta, 0.0)["weights"]
    depth = torch.tensor([1.1, 1.1, float("nan")])
    band = torch.full((3,), 0.04)
    loss = depth_prior(w, t, depth, band)
    assert loss[0].item() == pytest.approx(0.0, abs=1e-6)
    assert loss[1].item() == pytest.approx(float(t[1, behind]) - 1.1 - 0.04, abs=1e-3)
    assert loss[2].item() == 0.0
    loss.sum().backward()
    assert sigma.grad[1, at] < 0 < sigma.grad[1, behind]  # descent: denser at the stereo depth, clearer behind it
    assert torch.isfinite(sigma.grad).all() and (sigma.grad[2] == 0).all()


def test_ray_targets_give_each_training_pixel_its_map_pixels_depth() -> None:
    """Training views twice the maps' width take the depth of the map pixel they fall in; a view
    the sweep left out, and an untrusted pixel, have none; the band is the fusion's."""
    d = torch.tensor([[[1.0, 2.0], [3.0, float("nan")]]])
    maps = DepthMaps(depth=d, step=torch.full_like(d, 0.5), score=torch.zeros_like(d), c2w=torch.eye(4)[None],
                     intrinsics=torch.ones(1, 4), views=[1])
    depth, band = ray_targets(maps, n_views=2, h=4, w=4, cell=0.1, config=StereoConfig(tolerance_cells=1.5,
                                                                                       tolerance_planes=0.2))
    depth, band = depth.reshape(2, 4, 4), band.reshape(2, 4, 4)
    assert torch.isnan(depth[0]).all()
    assert depth[1, 0, 1].item() == 1.0 and depth[1, 1, 3].item() == 2.0 and depth[1, 3, 0].item() == 3.0
    assert torch.isnan(depth[1, 2:, 2:]).all()
    assert band[1, 0, 0].item() == pytest.approx(0.15) and band[0, 0, 0].item() == pytest.approx(0.15)
    maps.step.fill_(1.0)
    assert ray_targets(maps, 2, 4, 4, 0.1, StereoConfig(tolerance_planes=0.2))[1].reshape(2, 4, 4)[1, 0, 0].item() \
        == pytest.approx(0.2)


def test_train_refuses_a_depth_prior_without_a_stereo_start(tmp_path: Path, room) -> None:
    from nerfgrad.commands.nerf import main_train

    _, root, _ = room
    with pytest.raises(SystemExit) as e:
        main_train(["--data", str(root), "--depth-prior", "0.1", "--steps", "1", "--run-dir", str(tmp_path / "run")])
    assert e.value.code == 2
    assert not (tmp_path / "run").exists()


def test_train_refuses_a_stereo_start_without_a_density_table(tmp_path: Path, room) -> None:
    from nerfgrad.commands.nerf import main_train

    _, root, _ = room
    with pytest.raises(SystemExit) as e:
        main_train(["--data", str(root), "--model", "mlp", "--init", "stereo", "--steps", "1",
                    "--run-dir", str(tmp_path / "run")])
    assert e.value.code == 2
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_stereo_started_nerf_has_its_matter_at_the_walls(tmp_path: Path, room) -> None:
    """~20 s: ``nerf train --init stereo`` writes the start into the table before step 0, so after
    a handful of steps the rendered depth is the mesh's (within a few table cells), where a fog
    start's is not."""
    from nerfgrad.commands.nerf import main_train
    from tools.synth.depth import depth_report

    _, root, _ = room
    flags = ["--data", str(root), "--resolution", "32", "--box", "0.75", "--density-res", "32",
             "--feature-res", "8", "--samples", "64", "--steps", "5", "--batch-rays", "256", "--threads", "1",
             "--grid-update-start", "100"]
    main_train([*flags, "--run-dir", str(tmp_path / "stereo"), "--export", str(tmp_path / "stereo-nerf"),
                "--init", "stereo"])
    main_train([*flags, "--run-dir", str(tmp_path / "fog"), "--export", str(tmp_path / "fog-nerf")])
    # the depth prior: its targets are kept in the run dir, and a resumed run holds them without sweeping again
    main_train([*flags, "--run-dir", str(tmp_path / "prior"), "--export", str(tmp_path / "prior-nerf"),
                "--init", "stereo", "--depth-prior", "0.1"])
    kept = torch.load(tmp_path / "prior" / "stereo-depth.pt", weights_only=True)
    assert kept["depth"].shape == (24 * 32 * 32,) and 0.1 < float((~torch.isnan(kept["depth"])).float().mean()) < 0.95
    main_train([*flags, "--steps", "8", "--run-dir", str(tmp_path / "prior"), "--init", "stereo",
                "--depth-prior", "0.1"])
    prior = depth_report(tmp_path / "prior-nerf", root, views=4, threads=1)
    stereo = depth_report(tmp_path / "stereo-nerf", root, views=4, threads=1)
    fog = depth_report(tmp_path / "fog-nerf", root, views=4, threads=1)
    cell = 1.5 / 31
    assert stereo["train"]["never_opaque"] < 0.25
    assert stereo["train"]["depth_error"] < 3 * cell
    assert 0.85 < stereo["train"]["depth_ratio"] < 1.15
    assert prior["train"]["depth_error"] < 3 * cell and 0.85 < prior["train"]["depth_ratio"] < 1.15
    # the fog start's rays turn opaque (if at all) wherever the fog's optical depth runs out, not at the walls
    assert fog["train"]["never_opaque"] > 0.9 or fog["train"]["depth_error"] > 2 * stereo["train"]["depth_error"]
