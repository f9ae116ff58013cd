"""Density baking and the silhouette-IoU threshold choice, on synthetic NeRF-like densities."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerfgrad.pipeline.bake import (BakeConfig, BakedDensity, bake_density, choose_threshold, observed_cells, project,
                                  silhouette_iou)
from nerfgrad.groundtruth import voxel_centres
from nerfgrad.pipeline.nerf.data import camera_rays
from nerfgrad.pipeline.nerf.render import OccupancyGrid
from nerfgrad.model.nerf import NeRF, NerfConfig


class BallDensity(NeRF):
    """sigma(x) = 100 (1 - |x| / 0.5): {sigma >= t} is the ball of radius 0.5 (1 - t / 100)."""

    def __init__(self) -> None:
        super().__init__(NerfConfig(depth=2, width=8, pos_freqs=1, dir_freqs=1, skips=()))
        self.calls = 0

    def density(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += x.shape[0]
        return 100.0 * (1.0 - x.norm(dim=-1) / 0.5)


def radius_of(t: float) -> float:
    return 0.5 * (1.0 - t / 100.0)


def look_at(pos: np.ndarray) -> torch.Tensor:
    """OpenGL camera-to-world at pos looking at the origin (camera looks down -z)."""
    f = -pos / np.linalg.norm(pos)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -f, pos
    return torch.tensor(m, dtype=torch.float32)


def sphere_masks(radius: float, n_views: int = 6, hw: int = 40, focal: float = 100.0):
    c2w = torch.stack([look_at(4.0 * np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)]))
                       for a, e in zip(np.linspace(0, 2 * math.pi, n_views, endpoint=False),
                                       np.linspace(-0.6, 0.8, n_views))])
    o, d = camera_rays(c2w, hw, hw, focal)
    # distance from the origin to each pixel's ray (the rays start outside the sphere, look at it)
    closest = o - (o * d).sum(-1, keepdim=True) * d
    return (closest.norm(dim=-1) < radius).float(), c2w, focal


def test_bake_evaluates_only_inside_the_grid_and_keeps_what_is_dense() -> None:
    model = BallDensity()
    occ = torch.zeros(2, 2, 2, dtype=torch.bool)
    occ[0] = True  # only x < 0 may hold matter: density is zero elsewhere by definition
    grid = OccupancyGrid(occ, torch.full((3,), -1.5), torch.full((3,), 1.5))
    res = 30
    baked = bake_density(model, grid, BakeConfig(res=res, floor=1.0, chunk=1000, threads=1), progress=False)
    assert baked.evaluated == res ** 3 // 2 == model.calls
    c = voxel_centres(np.argwhere(np.ones((res,) * 3, bool)), np.full(3, -1.5), np.full(3, 1.5), res)
    sig = 100.0 * (1.0 - np.linalg.norm(c, axis=-1) / 0.5)
    want = np.flatnonzero((sig >= 1.0) & (c[:, 0] < 0))
    np.testing.assert_array_equal(np.sort(baked.cells), want)
    np.testing.assert_allclose(baked.sigma[np.argsort(baked.cells)], sig[want], rtol=2e-3)  # float16 storage
    assert baked.occupancy(50.0).sum() == int(((sig >= 50.0) & (c[:, 0] < 0)).sum())


def test_bake_round_trips_through_its_file(tmp_path) -> None:
    baked = bake_density(BallDensity(), OccupancyGrid.full(), BakeConfig(res=20, floor=1.0, threads=1), progress=False)
    back = BakedDensity.load(baked.save(tmp_path / "baked.npz"))
    np.testing.assert_array_equal(back.cells, baked.cells)
    np.testing.assert_array_equal(back.sigma, baked.sigma)  # sigma is float16-rounded already in memory
    assert (back.res, back.lo, back.hi, back.floor, back.evaluated) == (20, -1.5, 1.5, 1.0, baked.evaluated)
    np.testing.assert_array_equal(back.points(30.0), baked.points(30.0))


def test_projection_matches_the_data_readers_rays() -> None:
    c2w = look_at(np.array([3.0, -2.0, 1.5]))
    o, d = camera_rays(c2w, 24, 32, 40.0)
    pts = (o + 2.5 * d).reshape(-1, 3)  # a point on each pixel's central ray
    np.testing.assert_array_equal(project(pts, c2w, 40.0, 24, 32).numpy(), np.arange(24 * 32))


def test_silhouette_iou_on_a_hand_made_case() -> None:
    maxsig = torch.tensor([[[0.0, 5.0], [10.0, 20.0]]])
    masks = torch.tensor([[[False, True], [True, False]]])
    # t=1: pred {5,10,20} vs mask {5,10}: 2/3;  t=8: {10,20}: 1/3;  t=15: {20}: 0/3;  t=30: {}: 0/2
    np.testing.assert_allclose(silhouette_iou(maxsig, masks, [1.0, 8.0, 15.0, 30.0]), [2 / 3, 1 / 3, 0.0, 0.0])


def test_threshold_choice_recovers_the_sphere_seen_by_the_masks() -> None:
    # The masks show a sphere of radius 0.3, i.e. the density level t = 40 of BallDensity.
    baked = bake_density(BallDensity(), OccupancyGrid.full(), BakeConfig(res=96, floor=1.0, threads=1), progress=False)
    alpha, c2w, focal = sphere_masks(0.3)
    choice = choose_threshold(baked, alpha, c2w, focal, progress=False)
    assert abs(radius_of(choice.chosen) - 0.3) < 0.02, choice  # half a pixel at the sphere's distance
    assert choice.chosen_iou > 0.9
    assert choice.kept == int((baked.sigma >= choice.chosen).sum())
    # the sweep has a peak: much lower and much higher thresholds match the masks worse
    ious = dict(zip(choice.thresholds, choice.iou))
    assert ious[min(ious)] < choice.chosen_iou - 0.2 and ious[max(ious)] < choice.chosen_iou - 0.2


RES, LO, HI = 32, -1.5, 1.5
CELL = (HI - LO) / RES


def _hollow_box() -> tuple[np.ndarray, np.ndarray]:
    """(shell, inner) on a 32^3 grid over [-1.5, 1.5]^3: a box of half-size 0.5 with walls one cell thick."""
    c = LO + (np.arange(RES) + 0.5) * CELL
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    box = (np.abs(x) < 0.5) & (np.abs(y) < 0.5) & (np.abs(z) < 0.5)
    inner = (np.abs(x) < 0.4) & (np.abs(y) < 0.4) & (np.abs(z) < 0.4)
    return box & ~inner, inner


def _front_camera() -> tuple[np.ndarray, torch.Tensor]:
    """A camera at z = 4 looking down -z (OpenGL) at the box: a 128-pixel frame of horizontal field of view 0.6 rad."""
    front = np.eye(4)
    front[:3, 3] = [0.0, 0.0, 4.0]
    f = 64 / math.tan(0.3)
    return front, torch.tensor([[f, f, 64.0, 64.0]], dtype=torch.float64)


def _at(s: np.ndarray, p: tuple[float, float, float]) -> bool:
    return bool(s[tuple(int((v - LO) / CELL) for v in p)])


def test_observed_cells_are_the_free_cells_a_camera_sees_past_the_occupancy() -> None:
    """A hollow box in front of a camera: the cells between them are seen, the box's inside and
    its shadow are not, nor anything outside the frame; a second camera behind sees the shadow."""

    occ, inner = _hollow_box()
    front, k = _front_camera()
    lo, hi, at = LO, HI, _at
    seen = observed_cells(occ, lo, hi, front[None], k, 128, 128)

    assert not (seen & occ).any()  # only free cells are ever seen
    assert not seen[inner].any()  # a hollow inside no ray reaches
    assert at(seen, (0.0, 0.0, 1.0)) and at(seen, (0.3, -0.2, 1.4))  # between the camera and the box
    assert not at(seen, (0.0, 0.0, -1.0)) and not at(seen, (0.2, 0.2, -1.4))  # in the box's shadow
    assert not at(seen, (1.45, 0.0, 1.0))  # outside the frame (half-angle 0.3 rad at depth 3: 0.93)
    back = np.diag([-1.0, 1.0, -1.0, 1.0])  # turned around: looks down +z
    back[:3, 3] = [0.0, 0.0, -4.0]
    both = observed_cells(occ, lo, hi, np.stack([front, back]), k, 128, 128)
    assert at(both, (0.0, 0.0, -1.0)) and not both[inner].any()
    assert (both >= seen).all()


def test_a_faint_wall_below_the_threshold_still_hides_what_is_behind_it() -> None:
    """The room's failure: a shell the NeRF made faint (no cell kept by the threshold) is opaque in
    the renders. Marched through the occupancy alone, the camera "sees" through it; with the density,
    its rays stop where the transmittance falls to 1/2, so the inside and the shadow stay unseen,
    while a haze too thin to stop any ray changes nothing."""

    shell, inner = _hollow_box()
    occ = np.zeros_like(shell)  # the threshold kept nothing
    cam, k = _front_camera()
    lo, hi, at = LO, HI, _at

    blind = observed_cells(occ, lo, hi, cam[None], k, 128, 128)
    assert blind[inner].all() and at(blind, (0.0, 0.0, -1.0))  # seen straight through the shell
    # a shell wall is one cell (0.094) thick: density 10 per unit crosses optical depth 0.94 > ln 2
    faint = np.where(shell, 10.0, 0.0).astype(np.float32)
    seen = observed_cells(occ, lo, hi, cam[None], k, 128, 128, sigma=faint)
    assert not seen[inner].any() and not at(seen, (0.0, 0.0, -1.0))  # stopped at the shell
    assert at(seen, (0.0, 0.0, 1.0)) and at(seen, (0.3, -0.2, 1.4))  # in front of it, still seen
    assert (seen <= blind).all()  # a ray only ever stops earlier
    # 0.2 per unit: even a ray grazing along a wall crosses at most ~1.5 units of it, optical depth 0.3
    haze = np.where(shell, 0.2, 0.0).astype(np.float32)
    assert (observed_cells(occ, lo, hi, cam[None], k, 128, 128, sigma=haze) == blind).all()
    with pytest.raises(ValueError, match="not the occupancy"):
        observed_cells(occ, lo, hi, cam[None], k, 128, 128, sigma=faint[:-1])


def test_leaping_over_empty_space_sees_exactly_the_cells_the_cell_by_cell_march_sees() -> None:
    """The distance-transform leap is a speed-up only: on scattered blobs of every size, thin walls
    and an anisotropic box, with cameras inside and outside, each ray stops at the same sample."""
    rng = np.random.default_rng(7)
    res = 40
    occ = rng.random((res, res, res)) < 0.004  # single cells: the thinnest obstacles a leap could jump
    occ[5:9, 10:30, 12:20] = True
    occ[25, :, :] = rng.random((res, res)) < 0.5  # a wall full of holes
    lo, hi = (-1.0, -1.0, -0.5), (1.0, 1.0, 0.5)
    cams = []
    for eye, target in (((0.1, 0.2, 0.3), (-0.5, 0.0, 0.0)), ((0.3, 0.0, 3.0), (0.0, 0.0, 0.0)),
                        ((2.5, -1.5, 0.4), (0.0, 0.2, -0.1)), ((-0.9, 0.9, -0.4), (0.5, -0.5, 0.2))):
        back = np.subtract(eye, target) / np.linalg.norm(np.subtract(eye, target))  # OpenGL: looks down -z
        right = np.cross((0.0, 0.0, 1.0), back)
        right /= np.linalg.norm(right)
        c = np.eye(4)
        c[:3, :3] = np.stack([right, np.cross(back, right), back], -1)
        c[:3, 3] = eye
        cams.append(c)
    c2w = np.stack(cams)
    f = 24 / math.tan(0.6)
    k = torch.tensor([[f, f, 24.0, 18.0]], dtype=torch.float64)
    leap = observed_cells(occ, lo, hi, c2w, k, 36, 48)
    march = observed_cells(occ, lo, hi, c2w, k, 36, 48, accelerate=False)
    assert leap.sum() > 0.3 * (~occ).sum()  # the cameras see much of the box, so the rays did march
    assert (leap == march).all()
    assert (observed_cells(np.zeros_like(occ), lo, hi, c2w, k, 36, 48)
            == observed_cells(np.zeros_like(occ), lo, hi, c2w, k, 36, 48, accelerate=False)).all()
    # with a density (a NeRF's faint walls) the march visits every sample; the bricks still cull
    sigma = np.where(rng.random(occ.shape) < 0.05, 30.0, 0.0).astype(np.float32)
    faint = observed_cells(occ, lo, hi, c2w, k, 36, 48, sigma=sigma)
    assert (faint == observed_cells(occ, lo, hi, c2w, k, 36, 48, sigma=sigma, accelerate=False)).all()
    assert 0 < faint.sum() < leap.sum()
