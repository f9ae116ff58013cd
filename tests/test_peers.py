"""The peer baselines (nerfgrad.evaluation.peers) on analytic scenes with known answers, and the
peers benchmark (bench.peers) end to end.

The voxel ESDF and the kd-tree must give near-exact distances and gradients on a sphere, the
trilinear interpolant must be exact on a linear field, the finite-difference sampling gradient
must be central differences at S=6 and point away from a density blob, and the whole run
(every method, the report and its figures) must work end to end on the demo scene.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from nerfgrad.pipeline.demo import DEMO_TRUTH
from nerfgrad.pipeline.evaluate import cosine_stats
from nerfgrad.groundtruth import PointCloudTruth, Sphere, voxel_centres
from nerfgrad.engine import Engine
from nerfgrad.evaluation import peers

LO, HI, RES = -1.0, 1.0, 40
SPHERE = Sphere((0.1, -0.05, 0.0), 0.45)


def _sphere_occupancy() -> np.ndarray:
    idx = np.stack(np.meshgrid(*[np.arange(RES)] * 3, indexing="ij"), -1).reshape(-1, 3)
    inside = SPHERE.sdf(voxel_centres(idx, np.full(3, LO), np.full(3, HI), RES)) <= 0
    return inside.reshape((RES,) * 3)


def _shell_points(n: int, lo: float, hi: float, seed: int = 0) -> np.ndarray:
    """n points at distance lo..hi outside the sphere, inside the box."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return (np.asarray(SPHERE.centre) + v * (SPHERE.radius + rng.uniform(lo, hi, (n, 1)))).astype(np.float32)


def test_voxel_esdf_and_kdtree_near_exact_on_a_sphere() -> None:
    occ = _sphere_occupancy()
    index = np.argwhere(occ)
    voxel = (HI - LO) / RES
    x = _shell_points(2000, 0.05, 0.4)
    exact = SPHERE.sdf(x.astype(np.float64))
    outward = (x - np.asarray(SPHERE.centre)) / np.linalg.norm(x - np.asarray(SPHERE.centre), axis=-1, keepdims=True)
    truth = PointCloudTruth.from_voxels(occ, [LO] * 3, [HI] * 3, workers=1)

    grid = peers.grid_method(index, RES, LO, HI, RES, extra_row=False)
    d, g = grid.query(x)
    assert grid.memory_bytes == RES ** 3 * 4
    # voxelisation moves the surface by at most half a voxel diagonal, interpolation adds a little
    assert np.abs(d - exact).max() < voxel
    assert np.abs(d - truth.signed_distance(x)).mean() < 0.1 * voxel
    assert cosine_stats(g, outward)["median"] > 0.99

    kd = peers.kdtree_method(voxel_centres(index, np.full(3, LO), np.full(3, HI), RES), "kd", workers=1)
    dk, gk = kd.query(x)
    np.testing.assert_allclose(dk, truth.distance(x), rtol=1e-6)  # the truth is a tree over the same surface
    assert np.abs(dk - exact).max() < voxel
    np.testing.assert_allclose(np.linalg.norm(gk, axis=-1), 1.0, rtol=1e-5)
    assert cosine_stats(gk, outward)["median"] > 0.98
    assert kd.memory_bytes >= len(index) * (3 * 8 + 8)


def test_signed_edt_is_the_ground_truth_at_voxel_centres() -> None:
    occ = _sphere_occupancy()
    voxel = (HI - LO) / RES
    sdf = peers.signed_edt(occ, voxel)
    truth = PointCloudTruth.from_voxels(occ, [LO] * 3, [HI] * 3, workers=1)
    idx = np.stack(np.meshgrid(*[np.arange(0, RES, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centres = voxel_centres(idx, np.full(3, LO), np.full(3, HI), RES)
    np.testing.assert_allclose(sdf[idx[:, 0], idx[:, 1], idx[:, 2]], truth.signed_distance(centres), atol=1e-5)
    assert (sdf[occ] < 0).all() and (sdf[~occ] > 0).all()


def test_trilinear_is_exact_on_a_linear_field() -> None:
    res, lo, hi = 9, -1.5, 1.5
    a, b = np.array([0.3, -1.2, 2.0]), 0.7
    idx = np.stack(np.meshgrid(*[np.arange(res)] * 3, indexing="ij"), -1).reshape(-1, 3)
    values = (voxel_centres(idx, np.full(3, lo), np.full(3, hi), res) @ a + b).reshape((res,) * 3)
    f = peers.VoxelEsdf(values.astype(np.float32), lo, hi)
    h = (hi - lo) / res
    x = np.random.default_rng(1).uniform(lo + h / 2, hi - h / 2, (500, 3)).astype(np.float32)
    d, g = f(x)
    np.testing.assert_allclose(d, x @ a + b, atol=1e-4)
    np.testing.assert_allclose(g, np.broadcast_to(a, g.shape), atol=1e-3)
    # beyond the outer voxel centres the field is held constant: zero derivative on that axis
    _, g_out = f(np.array([[hi - 0.01, 0.0, 0.0]], dtype=np.float32))
    assert g_out[0, 0] == 0 and abs(g_out[0, 1] - a[1]) < 1e-3


def test_stencils() -> None:
    for s in peers.STENCILS:
        o = peers.stencil(s, 0.2, seed=3)
        assert o.shape == (s, 3)
        assert np.linalg.norm(o, axis=-1).max() <= 0.2 * np.sqrt(3) + 1e-12
        assert np.linalg.matrix_rank(o.T @ o) == 3
    assert not (np.abs(peers.stencil(26, 1.0)).sum(-1) == 0).any()  # no centre in the 26
    assert (np.abs(peers.stencil(125, 1.0)).sum(-1) == 0).sum() == 1  # the centre is in the 125
    assert np.linalg.norm(peers.stencil(500, 0.2), axis=-1).max() <= 0.2
    np.testing.assert_allclose(peers.stencil(500, 0.2, seed=3), peers.stencil(500, 0.2, seed=3))


def _blob_density(p: torch.Tensor) -> torch.Tensor:
    """A smooth density that is high inside the sphere and falls off outside it."""
    r = torch.linalg.norm(p - torch.tensor(SPHERE.centre, dtype=p.dtype), dim=-1)
    return 10 * torch.sigmoid((SPHERE.radius - r) / 0.1)


def test_sampling_gradient_is_central_differences_and_points_away() -> None:
    rho = 0.05
    x = _shell_points(300, 0.05, 0.3, seed=2)
    cost, g = peers.sampling_query(_blob_density, peers.stencil(6, rho))(x)
    xt = torch.from_numpy(x)
    cd = torch.stack([(_blob_density(xt + rho * e) - _blob_density(xt - rho * e)) / (2 * rho)
                      for e in torch.eye(3)], -1)
    np.testing.assert_allclose(g, -cd.numpy(), rtol=1e-4, atol=1e-4)  # distance gradient = -grad sigma
    mean6 = torch.stack([_blob_density(xt + rho * e) for e in torch.cat((torch.eye(3), -torch.eye(3)))]).mean(0)
    np.testing.assert_allclose(cost, mean6.numpy(), rtol=1e-5)
    outward = (x - np.asarray(SPHERE.centre)) / np.linalg.norm(x - np.asarray(SPHERE.centre), axis=-1, keepdims=True)
    for s in peers.STENCILS:
        _, g = peers.sampling_query(_blob_density, peers.stencil(s, 0.1, seed=0), chunk_points=4096)(x)
        assert cosine_stats(g, outward)["median"] > 0.98, s


def test_occupancy_at_other_resolutions() -> None:
    occ = _sphere_occupancy()
    index = np.argwhere(occ)
    np.testing.assert_array_equal(peers.occupancy_at(index, RES, RES), occ)
    half = peers.occupancy_at(index, RES, RES // 2)  # a voxel is occupied if a source centre falls in it
    np.testing.assert_array_equal(half, occ.reshape(RES // 2, 2, RES // 2, 2, RES // 2, 2).any(axis=(1, 3, 5)))
    double = peers.occupancy_at(index, RES, 2 * RES)  # the source cell under each centre
    np.testing.assert_array_equal(double[::2, ::2, ::2], occ)
    assert double.sum() == 8 * occ.sum()


@pytest.mark.slow
def test_run_writes_the_report_on_the_demo_scene(engine: Engine, tmp_path: Path) -> None:
    """bench.peers' run on the demo scene (analytic truth voxelised at 32^3): every method
    measured, then the report. The one test of bench/: the benchmark's own run and report
    writer, which no other test reaches."""
    from bench import peers as bench_peers

    res_, lo, hi = 32, -1.5, 1.5
    idx = np.stack(np.meshgrid(*[np.arange(res_)] * 3, indexing="ij"), -1).reshape(-1, 3)
    occ = (DEMO_TRUTH.signed_distance(voxel_centres(idx, np.full(3, lo), np.full(3, hi), res_)) <= 0).reshape((res_,) * 3)
    truth = PointCloudTruth.from_voxels(occ, [lo] * 3, [hi] * 3, workers=1)

    def density(p: torch.Tensor) -> torch.Tensor:
        return 10 * torch.sigmoid(-torch.from_numpy(DEMO_TRUTH.signed_distance(p.double().numpy())).float() / 0.05)

    cfg = bench_peers.Config(n_uniform=200, n_near=200, grad_n_sampling=50, sweep_n=30, sweep_radii=(0.1, 0.3),
                             grids=(16, 32), issue_grids=(32,), batches=(1, 64), table_batches=(64, 256), min_time=0.0,
                             max_calls=1, cap_s=30.0)
    qs = peers.QuerySet.draw(truth, engine.scene.normalisation, cfg.n_uniform, cfg.n_near, cfg.near, cfg.seed)
    res = bench_peers.run(cfg, engine, density, 1234, truth, qs, np.argwhere(occ), res_, lo, hi, threads=1,
                          service=None, info={"scene": "spheres", "command": "pytest", "threshold": 0.0, "bake_res": res_})
    names = [r["name"] for r in res["methods"]]
    assert len(names) == 2 + 4 + 2 + 2 and sum("(served)" in n for n in names) == 1
    by = {r["name"]: r for r in res["methods"]}
    exact = by["ESDF grid 32^3"]["accuracy"]  # the same voxels as the truth: exact at centres
    assert exact["mae_clipped"] < 0.02 and exact["cosine"]["median"] > 0.95
    assert by["kd-tree, surface cells"]["accuracy"]["cosine"]["median"] > 0.999
    for r in res["methods"]:
        assert set(r["throughput"]) == {1, 64, 256}
        assert all(v["points_per_s"] > 0 for v in r["throughput"].values())
        assert r["has_distance"] == (r["family"] != "sampling")
    path = bench_peers.write_report(res, tmp_path)
    text = path.read_text()
    for n in names:
        assert f"| {n} |" in text
    assert "Target 1, S=500" in text and "Target 2" in text
    for png in ("peers_accuracy.png", "peers_batch.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert (tmp_path / "peers.json").is_file()
