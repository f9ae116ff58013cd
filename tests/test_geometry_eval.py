"""`nerfgrad eval-geometry`: its measures on fields whose errors are known, and end to end on the
demo scene judged against the shapes it was trained on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SCENE

from nerfgrad.pipeline.demo import DEMO_TRUTH
from nerfgrad.groundtruth import AnalyticTruth, Box, Cylinder, Sphere
from nerfgrad.commands.evaluate import main_eval_geometry
from nerfgrad.evaluation.geometry import evaluate_geometry

LO, HI = np.full(3, -1.5), np.full(3, 1.5)
RR = (0.0075, 0.375)


def _env(truth: AnalyticTruth) -> dict:
    prims = []
    for i, s in enumerate(truth.shapes):
        if isinstance(s, Sphere):
            prims.append({"kind": "sphere", "name": f"s{i}", "centre": list(s.centre), "radius": s.radius})
        elif isinstance(s, Box):
            c, h = np.asarray(s.centre), np.asarray(s.half)
            prims.append({"kind": "box", "name": f"b{i}", "lo": list(c - h), "hi": list(c + h)})
        else:
            assert isinstance(s, Cylinder)
            prims.append({"kind": "cylinder", "name": f"c{i}", "centre": list(s.centre), "radius": s.radius,
                          "z0": s.z0, "z1": s.z1})
    return {"name": "t", "primitives": prims}


@pytest.mark.parametrize("bias", [0.05, 0.01, -0.05])
def test_false_free_is_the_share_claiming_more_clearance_than_the_margin(bias: float) -> None:
    """A field off by a constant: false-free exactly where its clipped value exceeds the clipped truth
    by more than 0.02 (so never for a bias under the margin, nor for one towards obstacles)."""
    truth = DEMO_TRUTH
    served = lambda p: (truth.signed_distance(p) + bias, truth.signed_distance_gradient(p))  # noqa: E731
    res, arrays = evaluate_geometry(served, truth, LO, HI, RR, n=2000, seed=1, bake=truth.signed_distance)
    m = res["served_vs_truth"]
    t = arrays["true"]
    near = t <= RR[1]
    want = np.mean((np.clip(t + bias, *RR) - np.clip(t, *RR) > 0.02)[near])
    assert m["false_free_rate"] == want and (want > 0.5 if bias > 0.02 else want == 0.0)
    assert abs(m["median_abs_in_range"] - abs(bias)) < 1e-9 and m["gradient_cosine_median"] > 0.999
    assert m["points_near"] > 1000  # half the points are drawn near obstacles
    # the split: the "bake" here is exact, so the head's share carries all of the error
    assert res["bake_vs_truth"]["median_abs_in_range"] == 0.0 and res["served_vs_bake"]["false_free_rate"] == want


def test_a_gradient_that_points_into_obstacles_scores_minus_one() -> None:
    served = lambda p: (DEMO_TRUTH.signed_distance(p), -DEMO_TRUTH.signed_distance_gradient(p))  # noqa: E731
    res, _ = evaluate_geometry(served, DEMO_TRUTH, LO, HI, RR, n=1000, seed=2)
    assert res["served_vs_truth"]["gradient_cosine_median"] < -0.999


def test_the_environment_file_reads_back_every_shape_and_names_a_bad_one(tmp_path: Path) -> None:
    truth = AnalyticTruth([Sphere((0.1, 0.2, 0.3), 0.4), Box((0.0, 0.0, -1.0), (1.0, 1.0, 0.1)),
                           Cylinder((0.5, -0.5), 0.1, -0.9, 0.4)])
    f = tmp_path / "environment.json"
    f.write_text(json.dumps(_env(truth)))
    back = AnalyticTruth.from_environment(f)
    p = np.random.default_rng(0).uniform(-1.5, 1.5, (500, 3))
    assert np.allclose(back.signed_distance(p), truth.signed_distance(p))
    f.write_text(json.dumps({"primitives": [{"kind": "torus", "name": "donut"}]}))
    with pytest.raises(ValueError, match=r"environment\.json: not an environment's shapes \(shape 'donut': unknown kind"):
        AnalyticTruth.from_environment(f)


@pytest.mark.slow
def test_the_demo_scene_against_the_shapes_it_was_trained_on(scenes_dir: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    env = tmp_path / "environment.json"
    env.write_text(json.dumps(_env(DEMO_TRUTH)))
    assert main_eval_geometry([SCENE, "--truth", str(env), "--scenes", str(scenes_dir), "--points", "3000",
                               "--out", str(tmp_path / "reports")]) == 0
    res = json.loads((tmp_path / "reports" / f"geometry-{SCENE}.json").read_text())["served_vs_truth"]
    # a head trained for seconds (6 epochs) is blurry: it overestimates clearance near the shapes by
    # about 0.07, which is exactly what this report exists to show; its gradient still points away
    assert 0.0 < res["median_abs_in_range"] < 0.15 and res["gradient_cosine_median"] > 0.5
    assert 0.0 < res["false_free_rate"] <= 1.0 and res["points_near"] > 2000
    md = (tmp_path / "reports" / f"geometry-{SCENE}.md").read_text()
    assert "| served vs exact |" in md and (tmp_path / "reports" / f"geometry-{SCENE}-slice.png").stat().st_size > 10_000
    assert main_eval_geometry([SCENE, "--truth", str(tmp_path / "missing.json"), "--scenes", str(scenes_dir)]) == 2
    assert "missing.json: not an environment's shapes" in capsys.readouterr().err


@pytest.mark.slow
def test_planning_is_judged_against_the_exact_shapes_with_truth(scenes_dir: Path, tmp_path: Path) -> None:
    from nerfgrad.commands.evaluate import main_eval_planning

    env = tmp_path / "environment.json"
    env.write_text(json.dumps(_env(DEMO_TRUTH)))
    argv = [SCENE, "--scenes", str(scenes_dir), "--truth", str(env), "--pairs", "4", "--max-steps", "400",
            "--bench-steps", "2", "--plots", "0", "--out", str(tmp_path), "--threads", "1", "--no-progress"]
    assert main_eval_planning(argv) == 0
    out = json.loads((tmp_path / f"planning-{SCENE}-exact.json").read_text())
    assert out["summary"]["pairs"] == 4 and not list(tmp_path.glob("*.png"))  # --plots 0: no pictures
    # no bake work dir is needed: the shapes judge; a bad shapes file is a usage error
    env.write_text("{}")
    with pytest.raises(SystemExit):
        main_eval_planning(argv)


def test_a_point_behind_a_wall_is_not_observed_and_one_in_front_is() -> None:
    from nerfgrad.evaluation.geometry import observed
    from tools.synth.render import look_at

    wall = AnalyticTruth([Box((0.0, 0.0, 0.0), (1.0, 0.05, 1.0))])  # a wall in the plane y = 0
    cam = look_at(np.array([0.0, -4.0, 0.0]), np.zeros(3))[None]
    pts = np.array([[0.0, -0.5, 0.0], [0.0, 0.5, 0.0], [0.2, 0.3, 0.1], [3.0, -0.5, 0.0]])
    # in front; behind the wall; behind it too; in front but out of the camera's frame (fov 0.69 rad)
    assert observed(pts, wall, cam, 0.69).tolist() == [True, False, False, False]


def _shell() -> AnalyticTruth:
    """A closed 2-unit room (walls 0.1 thick) in the middle of the 3-unit box."""
    return AnalyticTruth([Box((0.0, 0.0, c), (1.0, 1.0, 0.05)) for c in (-0.95, 0.95)]
                         + [Box((c, 0.0, 0.0), (0.05, 1.0, 1.0)) for c in (-0.95, 0.95)]
                         + [Box((0.0, c, 0.0), (1.0, 0.05, 1.0)) for c in (-0.95, 0.95)])


def test_reachable_space_is_the_free_component_holding_a_camera() -> None:
    from nerfgrad.evaluation.geometry import reachable_space

    room = _shell()
    pts = np.array([[0.0, 0.0, 0.0], [0.5, -0.6, 0.3],  # inside the room
                    [1.3, 0.0, 0.0], [0.0, -1.4, 1.4],  # beyond its walls
                    [0.0, 0.0, -0.95], [0.0, 0.0, -1.05]])  # in the floor slab; beneath it, 0.15 from the inside
    inside = reachable_space(room, LO, HI, np.array([[0.2, 0.1, 0.0]]), reach=0.05, res=64)(pts)
    assert inside.tolist() == [True, True, False, False, True, False]
    # a camera outside the box (outside-in) reaches every free point that touches the box's faces
    outside = reachable_space(room, LO, HI, np.array([[0.0, -4.6, 1.0]]), reach=0.05, res=64)(pts)
    # (the slab's middle is 0.05 from either side, so within reach of both spaces)
    assert outside.tolist() == [False, False, True, True, True, True]


def test_the_reachable_rows_leave_out_what_lies_beyond_a_room_s_walls() -> None:
    """Served as occupied everywhere outside the room (as a NeRF serves space no camera saw), exact
    inside: over the whole box the error shows; where a robot in the room can reach, it is zero."""
    from tools.synth.render import look_at

    room = _shell()
    inner = lambda p: np.all(np.abs(p) < 0.9, axis=1)  # noqa: E731

    def served(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = room.signed_distance(p)
        return np.where(inner(p), d, RR[0]), room.signed_distance_gradient(p)

    cams = (look_at(np.array([0.0, -0.5, 0.0]), np.zeros(3))[None], 1.0)
    res, arrays = evaluate_geometry(served, room, LO, HI, RR, n=3000, seed=3, cameras=cams)
    assert res["served_vs_truth"]["median_abs_in_range"] > 0.05
    assert res["served_vs_truth_reachable"]["median_abs_in_range"] == 0.0
    assert 0.2 < res["reachable_points"]["share"] < 0.8
