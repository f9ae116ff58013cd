"""Ground truth against brute force: labels, distances, the ESDF and its gradient.

The kd-tree truth over a voxel bake keeps only surface voxels, boundary free cells and a coarse
distance grid for speed; all three shortcuts claim to be exact, so every answer here is compared
with a brute-force scan over *all* occupied (or free) cell centres.
"""

from __future__ import annotations

import numpy as np
import pytest

from nerfgrad.groundtruth import (
    AnalyticTruth,
    Box,
    CoarseDistanceBounds,
    PointCloudTruth,
    Sphere,
    boundary_free,
    surface_voxels,
    voxel_centres,
)

LO, HI = np.full(3, -1.5), np.full(3, 1.5)


def brute_distance(x: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.sqrt(((x[:, None, :] - pts[None, :, :]) ** 2).sum(-1)).min(axis=1)


def blob_grid(res: int = 24, seed: int = 0) -> np.ndarray:
    """A few random balls and a slab on a res^3 grid: concave gaps, thin parts, solid interiors."""
    rng = np.random.default_rng(seed)
    c = voxel_centres(np.argwhere(np.ones((res,) * 3, bool)), LO, HI, res).reshape(res, res, res, 3)
    occ = np.zeros((res,) * 3, bool)
    for _ in range(4):
        centre, rad = rng.uniform(-0.9, 0.9, 3), rng.uniform(0.2, 0.5)
        occ |= np.linalg.norm(c - centre, axis=-1) <= rad
    occ |= (np.abs(c[..., 2] + 0.8) < 0.08) & (np.abs(c[..., 0]) < 1.0)
    return occ


def test_point_cloud_labels_match_brute_force() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, size=(300, 3))
    truth = PointCloudTruth(pts, workers=1)
    x = rng.uniform(-1.5, 1.5, size=(2000, 3))
    r = rng.uniform(0.0075, 0.375, size=2000)
    d = brute_distance(x, pts)
    np.testing.assert_allclose(truth.distance(x), d, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(truth.label(x, r), (d <= r).astype(np.float32))
    assert 0.05 < truth.label(x, r).mean() < 0.95  # both classes present: the comparison means something


@pytest.mark.slow
def test_voxel_truth_is_exact_with_surface_only_trees_and_coarse_bounds() -> None:
    occ = blob_grid()
    res = occ.shape[0]
    truth = PointCloudTruth.from_voxels(occ, LO, HI, workers=1)
    assert truth.bounds is not None
    assert len(truth.points) < occ.sum()  # the interior really was dropped from the tree
    all_occ = voxel_centres(np.argwhere(occ), LO, HI, res)
    all_free = voxel_centres(np.argwhere(~occ), LO, HI, res)
    rng = np.random.default_rng(2)
    x = rng.uniform(-1.5, 1.5, size=(3000, 3))
    r = rng.uniform(0.0075, 0.375, size=3000)
    ins = truth.inside(x)
    d_occ = brute_distance(x, all_occ)
    # labels: a kept centre within r, or x inside a kept cell
    np.testing.assert_array_equal(truth.label(x, r), ((d_occ <= r) | ins).astype(np.float32))
    # ESDF: + distance to the nearest kept centre outside, - distance to the nearest free centre inside
    esdf = np.where(ins, -brute_distance(x, all_free), d_occ)
    np.testing.assert_allclose(truth.signed_distance(x), esdf, rtol=0, atol=1e-12)
    assert ins.any() and (~ins).any()
    # the coarse bounds bracket the exact distance everywhere outside
    lower, upper = truth.bounds.bounds(x)
    assert np.all(lower[~ins] <= d_occ[~ins] + 1e-12) and np.all(upper[~ins] >= d_occ[~ins] - 1e-12)


def test_inside_matches_the_grid_and_outside_box_is_free() -> None:
    occ = blob_grid()
    truth = PointCloudTruth.from_voxels(occ, LO, HI, workers=1)
    idx = np.argwhere(occ)[:50]
    assert truth.inside(voxel_centres(idx, LO, HI, occ.shape[0])).all()
    assert not truth.inside(np.array([[2.0, 0.0, 0.0], [0.0, -1.6, 0.0]])).any()


def test_surface_and_boundary_sets() -> None:
    occ = np.zeros((5, 5, 5), bool)
    occ[1:4, 1:4, 1:4] = True  # a 3^3 cube: 26 surface cells around one interior cell
    assert surface_voxels(occ).sum() == 26 and not surface_voxels(occ)[2, 2, 2]
    free = boundary_free(occ)
    assert free.sum() == 6 * 9 and not free[0, 0, 0]  # face neighbours only, no corners


def test_esdf_gradient_points_away_from_obstacles() -> None:
    occ = blob_grid()
    truth = PointCloudTruth.from_voxels(occ, LO, HI, workers=1)
    rng = np.random.default_rng(3)
    x = rng.uniform(-1.5, 1.5, size=(400, 3))
    g = truth.signed_distance_gradient(x)
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0, atol=1e-9)
    # moving a little along the gradient increases the ESDF (away from the nearest obstacle)
    e0 = truth.signed_distance(x)
    e1 = truth.signed_distance(x + 0.004 * g)
    assert np.mean(e1 > e0) > 0.95


def test_analytic_truth_sphere_and_box() -> None:
    t = AnalyticTruth([Sphere((0.0, 0.0, 0.0), 0.5), Box((1.0, 0.0, 0.0), (0.1, 0.1, 0.1))])
    x = np.array([[0.0, 0.0, 0.8], [0.0, 0.0, 0.0], [1.0, 0.0, 0.3]])
    np.testing.assert_allclose(t.signed_distance(x), [0.3, -0.5, 0.2], atol=1e-12)
    np.testing.assert_array_equal(t.label(x, np.array([0.25, 0.01, 0.25])), [0.0, 1.0, 1.0])
    np.testing.assert_allclose(t.signed_distance_gradient(x[[0, 2]]), [[0, 0, 1], [0, 0, 1]], atol=1e-6)


def test_coarse_bounds_on_a_full_grid_and_odd_resolution() -> None:
    full = CoarseDistanceBounds(np.ones((7, 7, 7), bool), LO, HI)
    lo, up = full.bounds(np.zeros((1, 3)))
    assert lo[0] <= 0.0 <= up[0]
    occ = np.zeros((7, 7, 7), bool)
    occ[3, 3, 3] = True  # odd res: the coarse grid pads, the bounds must still hold
    cb = CoarseDistanceBounds(occ, LO, HI)
    x = np.random.default_rng(4).uniform(-1.5, 1.5, size=(500, 3))
    d = np.linalg.norm(x - voxel_centres(np.array([[3, 3, 3]]), LO, HI, 7), axis=-1)
    lo, up = cb.bounds(x)
    assert np.all(lo <= d + 1e-12) and np.all(up >= d - 1e-12)


def test_from_voxels_rejects_an_empty_grid() -> None:
    with pytest.raises(ValueError, match="no occupied cell"):
        PointCloudTruth.from_voxels(np.zeros((4, 4, 4), bool), LO, HI)
