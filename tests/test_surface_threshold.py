"""The density threshold of a capture without masks (issue 38, item 2): where the training rays'
accumulated opacity crosses 1/2, checked by the capture's sparse points; on a bake made here."""

from __future__ import annotations

import math

import numpy as np
import torch

from nerfgrad.pipeline.bake import SPARSE_COVER_MIN, BakedDensity, surface_threshold

RES, LO, HI = 40, -1.0, 1.0
CELL = (HI - LO) / RES


def _bake(haze: float, solid: float = 200.0, blob: float | None = None) -> BakedDensity:
    """A cube |x|, |y|, |z| < 0.45 at ``solid`` per unit in a haze of ``haze`` everywhere else;
    ``blob``: a faint ball of that density at (0, 0, 0.75), radius 0.15, on top of the cube."""
    c = LO + (np.arange(RES) + 0.5) * CELL
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    sigma = np.full(x.shape, haze, dtype=np.float32)
    sigma[(np.abs(x) < 0.45) & (np.abs(y) < 0.45) & (np.abs(z) < 0.45)] = solid
    if blob is not None:
        sigma[x ** 2 + y ** 2 + (z - 0.75) ** 2 < 0.15 ** 2] = blob
    flat = sigma.reshape(-1)
    keep = np.flatnonzero(flat >= 0.5)
    return BakedDensity(res=RES, lo=LO, hi=HI, floor=0.5, cells=keep.astype(np.uint32), sigma=flat[keep],
                        evaluated=RES ** 3)


def _cameras(n: int = 12, dist: float = 2.6) -> tuple[torch.Tensor, torch.Tensor]:
    """OpenGL camera-to-world poses on a ring at height 0.8 looking at the origin, and their pinholes."""
    poses = []
    for a in np.linspace(0, 2 * math.pi, n, endpoint=False):
        eye = np.array([dist * math.cos(a), dist * math.sin(a), 0.8])
        fwd = -eye / np.linalg.norm(eye)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -fwd, eye
        poses.append(m)
    k = torch.tensor([[80.0, 80.0, 16.0, 16.0]]).expand(n, 4).contiguous()
    return torch.tensor(np.array(poses), dtype=torch.float32), k


def test_threshold_puts_the_first_kept_cell_at_the_rendered_surface_not_in_the_haze() -> None:
    c2w, k = _cameras()
    ch = surface_threshold(_bake(haze=0.8), c2w, k, 32, 32, rays=3000)
    # the haze (0.8 per unit, optical depth ln 2 in 0.87 units) is not kept; the cube is
    assert 0.8 < ch.chosen <= 200.0
    i = ch.thresholds.index(ch.chosen)
    # the lowest thresholds keep the haze: every ray's first kept cell is the box's face, 0.87 units
    # (clipped at 10 cells) before its opacity crosses 1/2; above the haze the cube's rays are right
    # and only the few that miss it (through the haze to the box's far face) are off
    assert ch.depth_error[0] == 10 * CELL and ch.depth_error[i] < 0.2 * ch.depth_error[0]
    assert ch.surface_rays > 0.5 * ch.rays and not ch.sparse


def test_sparse_points_on_a_faint_surface_lower_the_threshold() -> None:
    c2w, k = _cameras()
    # matter the NeRF left as a haze of 1.2 per unit (a ball on the cube, say): the rendered surface
    # alone does not keep it, since then every ray's first kept cell is the box's face
    baked = _bake(haze=1.2)
    alone = surface_threshold(baked, c2w, k, 32, 32, rays=3000)
    assert alone.chosen > 1.2
    rng = np.random.default_rng(0)
    u = rng.normal(size=(200, 3))
    on_ball = np.array([0.0, 0.0, 0.75]) + 0.14 * u / np.linalg.norm(u, axis=1, keepdims=True)
    on_cube = rng.uniform(-0.45, 0.45, size=(200, 3))
    on_cube[np.arange(200), rng.integers(0, 3, 200)] = 0.45 * rng.choice([-1, 1], 200)
    checked = surface_threshold(baked, c2w, k, 32, 32, points=np.concatenate((on_ball, on_cube)), rays=3000)
    assert checked.sparse["lowered"] and checked.chosen <= 1.2
    assert checked.sparse["covered"][checked.thresholds.index(checked.chosen)] >= SPARSE_COVER_MIN
    assert checked.by_opacity == alone.chosen
    cube_only = surface_threshold(baked, c2w, k, 32, 32, points=on_cube, rays=3000)
    assert not cube_only.sparse["lowered"] and cube_only.chosen == alone.chosen
    assert cube_only.sparse["points"] == 200 and cube_only.sparse["covered"][-1] >= SPARSE_COVER_MIN


def test_a_build_without_masks_hands_the_bake_its_captures_sparse_points(tmp_path) -> None:
    """BuildRun.sparse_points: the self-check's reader (the command layer's, stubbed here) gives the
    points in the served frame, written where stage_threshold reads them; none where there is no
    sparse model, and a stale file from an earlier run is removed."""
    from nerfgrad.pipeline.build import BuildConfig, BuildRun
    from nerfgrad.pipeline.stages import SPARSE_POINTS_FILE

    run = BuildRun.__new__(BuildRun)
    run.cfg = BuildConfig(name="x", data=str(tmp_path))
    run.name, run.work, run.data = "x", tmp_path / "work", tmp_path / "served"
    run.bake_work = run.work / "bake"
    pts = np.array([[0.1, 0.2, 0.3], [-0.4, 0.5, 0.0]])
    calls = []
    run.capture = lambda name, scenes, data, threads, out, dry: calls.append((data, dry)) or {"points": pts}
    run.sparse_points()
    assert calls == [(tmp_path / "served", True)]  # read in the served frame, dry: no scene is judged
    assert np.array_equal(np.load(run.bake_work / SPARSE_POINTS_FILE), pts)
    run.capture = lambda *a: None  # no sparse model
    run.sparse_points()
    assert not (run.bake_work / SPARSE_POINTS_FILE).exists()
