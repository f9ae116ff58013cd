"""The rollout guide: grid paths through free space and pure pursuit along them, on analytic scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nerfgrad.groundtruth import AnalyticTruth, Box
from nerfgrad.evaluation.planning import analytic_distance_and_gradient
from nerfgrad.motion.guide import FreeSpaceGrid, GuideConfig, PathFollower, follower
from nerfgrad.motion.rmp import RmpParams, rollout

WALL = AnalyticTruth([Box((0.0, 0.0, 0.0), (0.05, 1.0, 1.0))])  # a wall across x = 0, 0.1 thick
# a closed shell around the origin: nothing gets in or out
SHELL = AnalyticTruth([Box((0.0, 0.0, c), (0.6, 0.6, 0.05)) for c in (-0.6, 0.6)]
                      + [Box((0.0, c, 0.0), (0.6, 0.05, 0.6)) for c in (-0.6, 0.6)]
                      + [Box((c, 0.0, 0.0), (0.05, 0.6, 0.6)) for c in (-0.6, 0.6)])
LO, HI = (-1.5,) * 3, (1.5,) * 3


def _grid(truth: AnalyticTruth, **cfg) -> FreeSpaceGrid:
    return FreeSpaceGrid.build(lambda p: truth.signed_distance(p.astype(np.float64)), LO, HI, GuideConfig(**cfg))


def test_grid_path_goes_around_the_wall_and_stays_clear() -> None:
    grid = _grid(WALL)
    path = grid.path([-1.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    assert path is not None
    np.testing.assert_allclose(path[0], [-1.0, 0.0, 0.0])
    np.testing.assert_allclose(path[-1], [1.0, 0.0, 0.0])
    # densely sampled, the path keeps the configured clearance from the wall (exact SDF)
    t = np.linspace(0, 1, 200)[:, None]
    dense = np.concatenate([a + t * (b - a) for a, b in zip(path[:-1], path[1:])])
    assert WALL.signed_distance(dense).min() >= 0.1 - 0.02
    # it goes around an edge of the 2x2 wall, not through it: some vertex is past |y| or |z| = 1
    assert np.abs(path[:, 1:]).max(axis=1).max() > 1.0
    # and it is short: a detour around the nearest edge, shortcut to a few straight segments
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    assert length < 3.3 and len(path) < 10


def test_no_path_out_of_a_closed_shell() -> None:
    grid = _grid(SHELL)
    assert grid.path([0.0, 0.0, 0.0], [1.2, 1.2, 1.2]) is None
    assert grid.path([1.2, -1.2, 1.2], [1.2, 1.2, -1.2]) is not None  # outside, all is connected


def test_guided_rollout_passes_the_wall_where_the_pure_rmp_stalls() -> None:
    dg = analytic_distance_and_gradient(WALL)
    start, goal = [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]
    pure = rollout(dg, start, goal, RmpParams(), max_steps=3000)
    assert pure.status == ["stalled"]  # the local minimum in front of the wall
    guided = rollout(dg, start, goal, RmpParams(), max_steps=3000, guide=follower(_grid(WALL), [start], [goal]))
    assert guided.status == ["reached"]
    pos = guided.trajectory(0)["positions"].numpy()
    assert WALL.signed_distance(pos.astype(np.float64)).min() > 0.02  # no collision on the way
    assert np.linalg.norm(pos[-1] - goal) < 0.05


def test_follower_targets_run_ahead_and_progress_never_goes_back() -> None:
    path = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    f = PathFollower([path], np.array([[1.0, 1.0, 0.0]]), lookahead=0.3)
    idx = torch.tensor([0])
    target, remaining = f(idx, torch.tensor([[0.2, 0.05, 0.0]]))
    np.testing.assert_allclose(target[0].numpy(), [0.5, 0.0, 0.0], atol=1e-6)
    assert float(remaining[0]) == pytest.approx(1.8 + 0.05, abs=1e-6)
    for x in (0.5, 0.8):
        f(idx, torch.tensor([[x, 0.0, 0.0]]))
    target, _ = f(idx, torch.tensor([[0.95, 0.0, 0.0]]))  # the target turns the corner
    np.testing.assert_allclose(target[0].numpy(), [1.0, 0.25, 0.0], atol=1e-6)
    f(idx, torch.tensor([[0.1, 0.0, 0.0]]))  # pushed back: progress stays
    assert float(f.progress[0]) == pytest.approx(0.95)  # numpy progress
    for y in (0.3, 0.6):
        f(idx, torch.tensor([[1.0, y, 0.0]]))
    target, _ = f(idx, torch.tensor([[1.0, 0.9, 0.0]]))  # near the end the target is the goal
    np.testing.assert_allclose(target[0].numpy(), [1.0, 1.0, 0.0], atol=1e-6)
    # no path: the target is the goal itself
    g = PathFollower([None], np.array([[2.0, 0.0, 0.0]]), lookahead=0.3)
    np.testing.assert_allclose(g(idx, torch.tensor([[0.0, 0.0, 0.0]]))[0][0].numpy(), [2.0, 0.0, 0.0])


def test_invalid_guide_config() -> None:
    for bad in ({"resolution": 2}, {"clearance": 0.0}, {"clearance": 0.3, "preferred_clearance": 0.2},
                {"lookahead": 0.0}):
        with pytest.raises(ValueError, match="invalid guide config"):
            GuideConfig(**bad)


def test_a_segment_parallel_to_a_face_outside_the_box_is_clear_and_finite() -> None:
    """Start and goal above the box at the same height (the motion box admits positions up to one
    box size outside the scene): the shortcut's segment runs parallel to the top face, outside it,
    where Liang-Barsky's parameters are infinite. It used to sample inf * 0 = NaN points
    (RuntimeWarning: invalid value encountered in multiply, seen under schemathesis)."""
    grid = _grid(WALL)
    start, goal = np.array([-1.0, 0.3, 2.5]), np.array([1.0, -0.4, 2.5])  # z = 2.5 > 1.5 + clearance
    with np.errstate(all="raise"):  # any NaN or inf arithmetic is an error here
        clear = grid._in_sight(start, goal[None], h=0.05)
        path = grid.path(start, goal)
    assert clear.tolist() == [True]  # nowhere near an obstacle: every obstacle is in the box
    assert path is not None and np.isfinite(path).all()
    assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
