"""Rollouts (rmp.rollout) and the planning evaluation (nerfgrad.evaluation.planning) on analytic scenes with an
exact SDF and gradient: no network, no server, no /work/shared."""

from __future__ import annotations

import json
from dataclasses import replace
import math

import numpy as np
import pytest
import torch

from nerfgrad.groundtruth import AnalyticTruth, Box, Sphere
from nerfgrad.evaluation.planning import (
    EvalConfig,
    analytic_distance_and_gradient,
    demo_scene,
    evaluate_planning,
    ground_truth_check,
    sample_pairs,
    straight_line_clearance,
)
from nerfgrad.commands.evaluate import main_eval_planning
from nerfgrad.motion.guide import FreeSpaceGrid
from nerfgrad.motion.rmp import RmpInputError, RmpParams, rollout


P = RmpParams()
WALL = AnalyticTruth([Box((0.0, 0.0, 0.0), (0.05, 1.0, 1.0))])  # a wall across x = 0, 0.1 thick


def free_space(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nothing within reach: d far beyond r, and no gradient direction."""
    return torch.full((len(points),), 10.0), torch.zeros(len(points), 3)


class Counting:
    """Wraps a distance_and_gradient callable and records the batch size of every call."""

    def __init__(self, fn):
        self.fn, self.sizes = fn, []

    def __call__(self, pts):
        self.sizes.append(len(pts))
        return self.fn(pts)


@pytest.mark.parametrize("params,overshoot", [
    (P.replace({"goal_alpha": 4.0, "goal_beta": 8.0}), 1.05),  # well damped: nearly straight, small overshoot
    (P, 1.3),  # the Lego defaults: lightly damped (see RmpParams), they overshoot, then settle
])
def test_goal_attractor_alone_converges_in_free_space(params, overshoot):
    start, goal = [0.0, 0.0, 0.0], [2.0, -1.0, 0.5]
    res = rollout(free_space, start, goal, params, max_steps=2000, tolerance=0.01, speed_tolerance=0.02)
    assert res.status == ["reached"]
    tr = res.trajectory(0)
    assert torch.linalg.vector_norm(tr["positions"][-1] - torch.tensor(goal)) < 0.01
    assert torch.linalg.vector_norm(tr["velocities"][-1]) < 0.02
    straight = math.dist(start, goal)
    assert straight * 0.98 < float(res.path_length[0]) < straight * overshoot
    # the path is a straight line: the attractor alone never leaves the start-goal line
    u = torch.tensor(goal) / straight
    off_line = tr["positions"] - (tr["positions"] @ u)[:, None] * u
    assert float(off_line.norm(dim=-1).max()) < 1e-5
    # cruise speed is alpha/beta (units/s): the terminal speed, approached from below (|s(v)| < 1)
    cruise = params.goal_alpha / params.goal_beta
    assert 0.85 * cruise < float(tr["velocities"].norm(dim=-1).max()) <= cruise
    assert int(res.steps[0]) == len(tr["accelerations"]) == len(tr["positions"]) - 1


def test_semi_implicit_euler_step_by_hand():
    p = P.replace({"dt": 0.1})
    res = rollout(free_space, [0.0, 0.0, 0.0], [5.0, 0.0, 0.0], p, max_steps=1)
    a = p.goal_alpha * 5.0 / (5.0 + p.goal_c * math.log1p(math.exp(-2 * p.goal_c * 5.0)))
    v1 = a * 0.1
    assert res.accelerations[0, 0, 0].item() == pytest.approx(a, rel=1e-6)
    assert res.velocities[0, 1, 0].item() == pytest.approx(v1, rel=1e-6)
    assert res.positions[0, 1, 0].item() == pytest.approx(v1 * 0.1, rel=1e-6)  # x += (xd + a dt) dt
    assert res.status == ["max_steps"] and res.calls == 2


def test_rollout_stops_at_a_collision_when_avoidance_is_off():
    dg = Counting(analytic_distance_and_gradient(WALL))
    off = P.replace({"obstacle_eta_rep": 0.0, "obstacle_eta_damp": 0.0})
    res = rollout(dg, [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], off, max_steps=2000)
    assert res.status == ["collided"]
    d = res.trajectory(0)["distance"]
    assert d[-1] <= 0.0 and (d[:-1] > 0).all()  # it stopped at the first state inside the wall
    assert float(res.min_clearance[0]) == pytest.approx(float(d[-1]))
    assert -0.05 - 0.02 < float(res.final_position[0, 0]) < 0.0
    assert len(dg.sizes) == res.calls == int(res.steps[0]) + 1


def test_the_same_robot_avoids_the_wall_with_avoidance_on():
    truth = AnalyticTruth([Box((0.0, 0.0, 0.0), (0.05, 0.5, 0.5))])
    res = rollout(analytic_distance_and_gradient(truth), [-1.0, -0.2, 0.0], [1.0, 0.8, 0.3], P, max_steps=3000)
    assert res.status == ["reached"]
    assert float(res.min_clearance[0]) > 0.02


def test_collision_check_between_steps_catches_a_jump_through_a_thin_plate():
    # with a huge dt the robot jumps over a 2 mm plate: no evaluated state is inside it
    plate = AnalyticTruth([Box((0.0, 0.0, 0.0), (0.001, 1.0, 1.0))])
    dg = analytic_distance_and_gradient(plate)
    off = P.replace({"obstacle_eta_rep": 0.0, "obstacle_eta_damp": 0.0, "dt": 0.25})
    blind = rollout(dg, [-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], off, max_steps=40)
    assert "collided" not in blind.status
    cfg = EvalConfig(subsamples=200, collision_margin=0.0)
    res = rollout(dg, [-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], off, max_steps=40,
                  collision_check=ground_truth_check(plate.signed_distance, cfg))
    assert res.status == ["collided"]
    tr = res.trajectory(0)["positions"]
    assert tr[-2, 0] < 0 < tr[-1, 0]  # stopped right after the segment that crossed the plate


def test_stalled_by_definition_without_motion():
    # alpha = 0: nothing moves, the best distance to the goal never improves, so the robot is
    # declared stalled exactly ceil(stall_time/dt) steps in.
    p = P.replace({"goal_alpha": 0.0, "dt": 0.02})
    res = rollout(free_space, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], p, stall_time=1.0, stall_progress=0.01, max_steps=500)
    assert res.status == ["stalled"] and int(res.steps[0]) == 50


def test_stalled_in_front_of_a_wall_with_the_goal_straight_behind_it():
    # head-on: the wall's normal is exactly opposite to the goal, a local minimum of the policy
    res = rollout(analytic_distance_and_gradient(WALL), [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], P, max_steps=3000)
    assert res.status == ["stalled"]
    assert float(res.min_clearance[0]) > 0.02
    assert float(res.final_position[0, 0]) < -0.05


def test_reached_needs_a_small_speed():
    # at the goal but fast: not reached at t=0; it comes back and settles
    res = rollout(free_space, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], P, start_velocity=[0.5, 0.0, 0.0], max_steps=2000)
    assert res.status == ["reached"] and int(res.steps[0]) > 0
    res0 = rollout(free_space, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], P, max_steps=10)
    assert res0.status == ["reached"] and int(res0.steps[0]) == 0 and res0.calls == 1


def test_batch_one_call_per_step_and_stopped_robots_stay_put():
    dg = Counting(analytic_distance_and_gradient(WALL))
    starts = [[-0.5, 0.0, 0.0], [-1.0, 0.3, 0.3], [-1.0, 0.0, 0.0]]
    goals = [[-0.5, 0.0, 0.0], [-1.5, 0.3, 0.3], [1.0, 0.0, 0.0]]
    off_goal = P  # robot 0 starts at its goal, robot 1 goes away from the wall, robot 2 stalls at it
    res = rollout(dg, starts, goals, off_goal, max_steps=3000)
    assert res.status == ["reached", "reached", "stalled"]
    assert res.calls == len(dg.sizes) == int(res.steps.max()) + 1
    # every call carried exactly the robots still moving, in one batch
    moving = [sum(int(s) >= t for s in res.steps) for t in range(res.calls)]
    assert dg.sizes == moving
    assert dg.sizes[0] == 3 and dg.sizes[-1] == 1
    k = int(res.steps[1])
    assert torch.isnan(res.positions[1, k + 1:]).all() and not torch.isnan(res.positions[1, : k + 1]).any()
    assert torch.equal(res.final_position[1], res.positions[1, k])
    assert res.positions.shape == (3, int(res.steps.max()) + 1, 3)
    assert res.accelerations.shape == (3, int(res.steps.max()), 3)


def test_rollout_rejects_bad_arguments():
    for kw, words in (({"start": [0.0, math.nan, 0.0]}, "finite"), ({"goal": [[0, 0, 0], [1, 1, 1]]}, "goal"),
                      ({"start": [0.0, 0.0]}, "shape"), ({"dt": -0.1}, "dt"), ({"max_steps": 1.5}, "max_steps"),
                      ({"tolerance": math.inf}, "tolerance")):
        args = {"start": [[0.0, 0.0, 0.0]] * 3, "goal": [1.0, 0.0, 0.0], **kw}
        with pytest.raises(RmpInputError, match=words):
            rollout(free_space, params=P, **args)
    with pytest.raises(ValueError, match="non-finite"):
        rollout(lambda x: (torch.full((len(x),), math.nan), torch.zeros(len(x), 3)), [0, 0, 0], [1, 0, 0], P)


SMALL = AnalyticTruth([Box((0.0, 0.0, -0.2), (0.5, 0.35, 0.2)), Sphere((0.2, 0.0, 0.3), 0.2),
                       Box((0.7, 0.0, 0.0), (0.03, 0.4, 0.3))])


def test_pairs_are_seeded_free_and_many_cross_the_model():
    cfg = EvalConfig(pairs=30, seed=3, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0))
    pairs = sample_pairs(SMALL.signed_distance, cfg)
    s, g, crossing = pairs.starts, pairs.goals, pairs.crossing
    again = sample_pairs(SMALL.signed_distance, cfg)
    s2, g2 = again.starts, again.goals
    assert not pairs.passage.any() and pairs.unseen_excluded == 0
    assert np.array_equal(s, s2) and np.array_equal(g, g2)
    assert (SMALL.signed_distance(s) > cfg.margin).all() and (SMALL.signed_distance(g) > cfg.margin).all()
    assert (np.linalg.norm(g - s, axis=-1) >= cfg.min_separation).all()
    assert crossing.sum() == 18  # 60 %
    assert (straight_line_clearance(SMALL.signed_distance, s[crossing], g[crossing]) <= cfg.collision_margin).all()


def test_passage_pairs_thread_the_passage_and_unseen_points_are_never_drawn():
    # a wall at x in [-0.05, 0.05] with a 0.3-wide slot (|y| < 0.15) through it
    wall = AnalyticTruth([Box((0.0, 0.6, 0.0), (0.05, 0.45, 1.0)), Box((0.0, -0.6, 0.0), (0.05, 0.45, 1.0))])
    slot = ((-0.5, 0.0, 0.0), (0.5, 0.0, 0.0))
    cfg = EvalConfig(pairs=40, seed=2, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0), passages=(slot,),
                     passage_fraction=0.25, margin=0.05)
    seen = lambda q: q[:, 2] < 0.5  # noqa: E731  (the cameras never saw the top of the box)
    pairs = sample_pairs(wall.signed_distance, cfg, seen)
    p = pairs.passage
    assert p.sum() == 10 and len(pairs.starts) == 40
    # both ways through, each end near its side's point, and the straight line through the slot
    forward = pairs.starts[p, 0] < 0
    assert 0 < forward.sum() < 10
    ends = np.where(forward[:, None], pairs.starts[p], pairs.goals[p])
    assert np.abs(ends - slot[0]).max() <= cfg.passage_jitter + 1e-12
    assert (straight_line_clearance(wall.signed_distance, pairs.starts[p], pairs.goals[p]) > 0.05).all()
    assert not pairs.crossing[p].any()
    # no start or goal where no camera saw, and the dropped ones are counted
    assert (pairs.starts[:, 2] < 0.5).all() and (pairs.goals[:, 2] < 0.5).all()
    assert pairs.unseen_excluded > 0
    assert not sample_pairs(wall.signed_distance, replace(cfg, passages=())).passage.any()


def test_a_map_with_no_free_space_is_refused_in_words():
    # an opaque block over the whole box (a failed build's map): one clear line, not numpy's
    # "zero-size array to reduction operation" from an empty set of drawn points
    block = AnalyticTruth([Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0))])
    cfg = EvalConfig(pairs=8, seed=0, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0))
    assert straight_line_clearance(block.signed_distance, np.empty((0, 3)), np.empty((0, 3))).shape == (0,)
    with pytest.raises(RuntimeError, match="no free space to plan in"):
        sample_pairs(block.signed_distance, cfg)
    with pytest.raises(RuntimeError, match="where a training camera saw"):
        sample_pairs(SMALL.signed_distance, cfg, seen=lambda q: np.zeros(len(q), dtype=bool))


@pytest.mark.slow
def test_evaluate_planning_on_an_analytic_scene(tmp_path):
    cfg = EvalConfig(pairs=24, seed=0, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0), max_steps=1500,
                     bench_robots=(1, 16), bench_steps=10, plots=3)
    occupied = np.random.default_rng(0).uniform(-0.5, 0.5, size=(200, 3))
    grid = FreeSpaceGrid.build(lambda q: SMALL.signed_distance(q.astype(np.float64)), (-1.5,) * 3, (1.5,) * 3)
    rep = evaluate_planning(analytic_distance_and_gradient(SMALL), SMALL.signed_distance, occupied, P, cfg,
                            out_dir=tmp_path, name="small", progress=False, guide_grid=grid)
    s = rep.summary
    assert s["guide"] == "grid" and s["guide_paths_found"] == 24
    assert s["pairs"] == 24 and s["collisions"] == 0
    assert s["success_rate"] >= 0.8
    assert sum(s["status"].values()) == 24
    assert s["min_clearance_ground_truth"]["p0"] > cfg.collision_margin
    assert s["path_ratio_reached"]["p50"] >= 0.95
    assert [b["robots"] for b in s["control_rate"]] == [1, 16] and all(b["steps_per_s"] > 0 for b in s["control_rate"])
    assert len(rep.images) == 3 and all((tmp_path / f).stat().st_size > 1000 for f in rep.images)
    saved = json.loads((tmp_path / "planning-small.json").read_text())
    assert saved["summary"]["success_rate"] == s["success_rate"] and len(saved["per_pair"]) == 24
    assert "success rate" in (tmp_path / "planning-small.md").read_text()


def test_ground_truth_judge_counts_collisions_of_a_blind_policy():
    cfg = EvalConfig(pairs=12, seed=1, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0), crossing_fraction=1.0,
                     max_steps=800, bench_robots=(1,), bench_steps=2, guide="none")
    blind = P.replace({"obstacle_eta_rep": 0.0, "obstacle_eta_damp": 0.0})
    rep = evaluate_planning(analytic_distance_and_gradient(SMALL), SMALL.signed_distance, np.zeros((0, 3)), blind,
                            cfg, progress=False)
    assert rep.summary["collisions"] == 12 and rep.summary["success_rate"] == 0.0
    assert rep.summary["status"]["collided"] == 12


@pytest.mark.slow
def test_main_eval_planning_analytic(tmp_path, capsys):
    argv = ["--analytic", "--pairs", "8", "--max-steps", "1500", "--out", str(tmp_path), "--threads", "1",
            "--no-progress", "--bench-steps", "3", "--plots", "1", "--params", '{"obstacle_r": 0.25}']
    assert main_eval_planning(argv) == 0
    out = json.loads((tmp_path / "planning-analytic.json").read_text())
    assert out["params"]["obstacle_r"] == 0.25 and out["summary"]["pairs"] == 8 and len(out["images"]) == 1
    assert (tmp_path / out["images"][0]).is_file()
    assert "success" in capsys.readouterr().out
    assert demo_scene().signed_distance(np.zeros((1, 3)))[0] < 0  # the toy's origin is inside its body


def test_main_eval_planning_needs_exactly_one_scene_choice():
    with pytest.raises(SystemExit):
        main_eval_planning([])
    with pytest.raises(SystemExit):
        main_eval_planning(["lego", "--analytic"])
