"""The phone capture of tools.synth (a real capture's faults, with exact truth) and ``nerfgrad
eval-capture``'s self-check judged against the exact figures.

One small floor capture (16 frames at 192 x 108, its sparse model) is rendered once for the
module. The self-check is run against maps whose truth is known exactly (the exact shapes
themselves, the shapes with clearance added, the shapes with a pillar erased, an opaque block),
so its two figures are checked against exact ones without a NeRF; and against the shipped
``floor`` scene, whose frame the capture shares (slow: it runs the head)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from nerfgrad.evaluation import capture as cap_eval
from nerfgrad.groundtruth import AnalyticTruth, shape_from_dict

REPO = Path(__file__).resolve().parents[1]
SIZE = (192, 108)


@pytest.fixture(scope="module")
def phone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tools.synth.environments import floor
    from tools.synth.phone import PhoneConfig, write_capture

    out = tmp_path_factory.mktemp("phone") / "floor"
    write_capture(floor(0), out, PhoneConfig(frames=16, width=SIZE[0], height=SIZE[1], points=5000,
                                             keypoint_sigma_px=0.3), progress=False)
    return out


def _truth(phone: Path) -> AnalyticTruth:
    return AnalyticTruth.from_environment(phone / "environment.json")


# --- the capture -------------------------------------------------------------------------------

def test_the_capture_reads_as_a_phone_video_without_alpha_with_a_distorted_lens(phone: Path) -> None:
    from nerfgrad.pipeline.nerf.datasets import read_dataset

    meta = json.loads((phone / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and all(meta[k] != 0 for k in ("k1", "k2", "p1", "p2"))
    ds = read_dataset(phone, 96, ("train",))
    assert not ds.has_alpha and ds.undistorted and ds.flavour == "nerfstudio"
    assert len(ds.train.names) == 14  # 16 frames, every 8th held out
    # the surroundings are in the truth, and reach far beyond the box
    env = json.loads((phone / "environment.json").read_text())
    walls = [p for p in env["primitives"] if p["name"].startswith("world:")]
    assert walls and max(max(abs(v) for v in p["hi"]) for p in walls) > 5.0
    # exposure changes from frame to frame
    exposure = json.loads((phone / "capture.json").read_text())["exposure"]
    assert np.std(np.log(exposure)) > 0.05


def test_the_lens_model_is_colmaps(phone: Path) -> None:
    """The renderer's OPENCV projection, pycolmap's and the reader's (nerfgrad.pipeline.nerf.lens)
    put the same point at the same pixel; the renderer's inverse undoes its distortion."""
    import pycolmap
    from nerfgrad.pipeline.nerf.lens import Distortion

    from tools.synth.phone import PhoneConfig, distort, project, undistort_points

    cfg = PhoneConfig(width=SIZE[0], height=SIZE[1])
    rec = pycolmap.Reconstruction(str(phone / "colmap" / "sparse" / "0"))
    cam = rec.cameras[1]
    assert cam.model.name == "OPENCV" and np.allclose(cam.params, cfg.lens())
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.8, 0.8, (200, 2))
    xd, yd = distort(xy[:, 0], xy[:, 1], cfg)
    assert np.allclose((xd, yd), Distortion("OPENCV", cfg.k1, cfg.k2, 0, 0, cfg.p1, cfg.p2).distort(xy[:, 0], xy[:, 1]))
    assert np.allclose(undistort_points(xd, yd, cfg), (xy[:, 0], xy[:, 1]), atol=1e-9)
    c2w = np.eye(4)
    pts = np.column_stack([xy[:, 0] * 2.0, -xy[:, 1] * 2.0, np.full(200, -2.0)])  # in front of an OpenGL camera
    px, depth = project(pts, c2w, cfg)
    opencv = pts * np.array([1.0, -1.0, -1.0])
    assert np.allclose(px, cam.img_from_cam(opencv), atol=1e-9) and (depth > 0).all()


def test_the_sparse_points_lie_on_the_surfaces_their_cameras_saw_unoccluded(phone: Path) -> None:
    """Every kept point is within a few thousandths of an exact surface, and the segment from
    each camera that observed it to it crosses no shape (checked against the exact distance)."""
    c = cap_eval.read_capture(phone)
    truth = _truth(phone)
    off = np.abs(truth.signed_distance(c.points))
    assert len(c.points) >= 60 and np.median(off) < 0.005 and np.percentile(off, 95) < 0.015
    assert (off <= 0.05).all()  # kept points are pinned to within the margin's scale
    cam, pt = c.centres[c.observations[:, 0]], c.points[c.observations[:, 1]]
    t = np.linspace(0.0, 1.0, 64)[None, :, None]
    length = np.linalg.norm(pt - cam, axis=1)
    seg = cam[:, None] + t * (pt - cam)[:, None] * (1 - 0.03 / length)[:, None, None]  # stop 0.03 short
    assert (truth.signed_distance(seg.reshape(-1, 3)) > -1e-3).mean() > 0.999
    # some of the model's points are on the far surroundings, beyond any box a NeRF of the floor uses
    import pycolmap

    rec = pycolmap.Reconstruction(str(phone / "colmap" / "sparse" / "0"))
    assert max(np.abs(p.xyz).max() for p in rec.points3D.values()) > 4.0


def test_the_written_poses_carry_colmap_sized_noise(phone: Path) -> None:
    from scipy.spatial.transform import Rotation

    meta = json.loads((phone / "transforms.json").read_text())
    noisy = np.array([f["transform_matrix"] for f in meta["frames"]])
    true = np.array(json.loads((phone / "capture.json").read_text())["true_c2w"])
    ang = np.degrees(Rotation.from_matrix(np.einsum("nji,njk->nik", true[:, :3, :3], noisy[:, :3, :3])).magnitude())
    shift = np.linalg.norm(noisy[:, :3, 3] - true[:, :3, 3], axis=1)
    assert 0.02 < np.median(ang) < 0.5 and 0.0005 < np.median(shift) < 0.02
    # frames along a walk: neighbours are close, the loop goes all the way round
    step = np.linalg.norm(np.diff(true[:, :3, 3], axis=0), axis=1)
    assert step.max() < 1.5 and np.ptp(np.arctan2(true[:, 1, 3], true[:, 0, 3])) > 5.0


def test_the_room_walk_keeps_clear_of_the_furniture_and_goes_through_the_doorway() -> None:
    from tools.synth.environments import room
    from tools.synth.phone import walk
    from tools.synth.primitives import union_sdf

    env = room(0)
    c2w = walk(env, np.linspace(0, 1, 400, endpoint=False))
    assert union_sdf(list(env.primitives), c2w[:, :3, 3]).min() >= 0.1
    x = c2w[:, 0, 3]
    assert (x < 0.25).any() and (x > 0.35).any()


# --- the self-check against maps known exactly -------------------------------------------------

RR = (0.0075, 0.375)  # the shipped floor scene's radius range (world units)
LO, HI = np.full(3, -1.5), np.full(3, 1.5)


def _judge(phone: Path, served) -> dict:
    c = cap_eval.read_capture(phone)
    truth = _truth(phone)
    res, _ = cap_eval.evaluate_capture(served, c, LO, HI, RR, queries=6000, lines=1500, samples=12,
                                       truth=truth.signed_distance)
    return res


def test_the_exact_map_passes_with_no_false_clearance_and_every_sight_line_carved(phone: Path) -> None:
    truth = _truth(phone)
    res = _judge(phone, truth.signed_distance)
    assert res["lower_bound_false_free"] == 0.0 and res["exact_false_free_at_queries"] == 0.0
    assert res["carved_share"] == res["exact_carved_ceiling"] and res["carved_share"] > 0.99
    assert res["bound_premise_share"] > 0.999
    assert cap_eval.failures(res) == []


@pytest.mark.parametrize("how", ["clearance added", "pillar erased", "floor beyond 1.3 erased"])
def test_the_lower_bound_is_never_above_the_exact_false_free_rate(phone: Path, how: str) -> None:
    """Three maps that claim clearance that is not there: the bound finds some, and never more
    than the exact rate at the same points."""
    env = json.loads((phone / "environment.json").read_text())
    truth = _truth(phone)
    if how == "clearance added":
        served = lambda p: truth.signed_distance(p) + 0.08
    else:
        drop = "pillar 1" if how == "pillar erased" else "floor"
        shapes = [d for d in env["primitives"] if d["name"] != drop]
        if how != "pillar erased":  # the shipped floor scene's floor slab only
            shapes.append({"kind": "box", "name": "floor", "lo": [-1.3, -1.3, -1.0], "hi": [1.3, 1.3, -0.9]})
        served = AnalyticTruth([shape_from_dict(d) for d in shapes]).signed_distance
    res = _judge(phone, served)
    assert 0.0 < res["lower_bound_false_free"] <= res["exact_false_free_at_queries"]
    assert res["carved_share"] > 0.99  # nothing was added, so nothing blocks a sight line


def _line_points(lines: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """For each sight line (camera, end), the index of the point it runs towards (its direction
    from the camera, to 1e-6 rad)."""
    u = lines[:, 1] - lines[:, 0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    out = np.empty(len(lines), dtype=np.int64)
    for i, (c, d) in enumerate(zip(lines[:, 0], u)):
        w = pts - c
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        j = int(np.argmax(w @ d))
        assert w[j] @ d > 1 - 1e-9
        out[i] = j
    return out


def test_training_and_the_self_check_share_no_sight_line(phone: Path) -> None:
    """The NeRF's free-space loss trains on the sight lines of four fifths of the points; the
    carved share is judged only on the lines to the other fifth, the same fifth on every read.
    Every point seen by two views has lines, far ones too, each ending three of its position
    uncertainties short of it."""
    from nerfgrad.evidence import HELD_OUT_EVERY, SIGHT_STOP_SIGMAS, held_out, sight_lines

    c, again = cap_eval.read_capture(phone), cap_eval.read_capture(phone)
    held = held_out(c)
    assert 0.1 < held.mean() < 0.3 and np.array_equal(held, held_out(again))
    pts, sig, ids, obs = c.seen
    assert len(pts) == c.stats["points_two_views"] > len(c.points)  # far points draw lines, not bounds
    train, judged = sight_lines(c, held=False), sight_lines(c, held=True)
    assert 0 < len(judged) and len(train) + len(judged) <= len(obs)
    to_train, to_judged = _line_points(train, pts), _line_points(judged, pts)
    assert (ids[to_train] % HELD_OUT_EVERY != 0).all() and (ids[to_judged] % HELD_OUT_EVERY == 0).all()
    short = np.linalg.norm(pts[to_judged] - judged[:, 1], axis=1)
    np.testing.assert_allclose(short, SIGHT_STOP_SIGMAS * sig[to_judged], rtol=1e-6, atol=1e-9)
    _, arrays = cap_eval.evaluate_capture(_truth(phone).signed_distance, c, LO, HI, RR, queries=500, lines=400,
                                          samples=4)
    assert (ids[_line_points(arrays["lines"], pts)] % HELD_OUT_EVERY == 0).all()


def test_an_opaque_block_fails_on_the_carved_share_and_says_what_to_try(phone: Path) -> None:
    res = _judge(phone, lambda p: np.full(len(p), RR[0]))
    assert res["carved_share"] == 0.0 and res["lower_bound_false_free"] == 0.0
    (fail,) = cap_eval.failures(res)
    assert fail.startswith("carved share 0.0% < 90%") and "try" in fail
    # a bisection answers "in contact" a few millionths above r_min (its last step, 2^-16 of the
    # range): still a block, not carved (the phone floor's second default build was served so)
    last_step = (RR[1] - RR[0]) * 2.0 ** -16
    res = _judge(phone, lambda p: np.full(len(p), RR[0] + last_step))
    assert res["carved_share"] == 0.0 and cap_eval.failures(res)


# --- bad captures: one line, exit 2, nothing written -------------------------------------------

def _copy(phone: Path, tmp_path: Path) -> Path:
    d = tmp_path / "cap"
    shutil.copytree(phone, d, ignore=shutil.ignore_patterns("images"))
    return d


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from nerfgrad.commands.capture import main_eval_capture

    rc = main_eval_capture(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("damage, says", [
    ("no sparse model", "no COLMAP sparse model"),
    ("poses moved", "the poses disagree with the images"),
    ("mirrored frame", "scale that is not positive"),
    ("two frames", "too few views with a common view"),
])
def test_a_bad_capture_is_one_line_and_exit_2_with_nothing_written(phone: Path, tmp_path: Path, damage: str,
                                                                   says: str, capsys) -> None:
    d = _copy(phone, tmp_path)
    meta = json.loads((d / "transforms.json").read_text())
    if damage == "no sparse model":
        shutil.rmtree(d / "colmap")
    elif damage == "poses moved":
        for f in meta["frames"]:
            f["transform_matrix"][0][3] += 0.5
    elif damage == "mirrored frame":
        meta["applied_transform"] = [[-1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]]
    else:
        import pycolmap

        rec = pycolmap.Reconstruction(str(d / "colmap" / "sparse" / "0"))
        for iid in sorted(rec.reg_image_ids())[2:]:
            rec.deregister_frame(rec.images[iid].frame_id)
        rec.write(str(d / "colmap" / "sparse" / "0"))
    (d / "transforms.json").write_text(json.dumps(meta))
    out = tmp_path / "reports"
    rc, err = _run(["floor", "--data", str(d), "--scenes", str(REPO / "scenes"), "--out", str(out)], capsys)
    assert rc == 2 and says in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


# --- against a served scene --------------------------------------------------------------------

@pytest.mark.slow
def test_eval_capture_on_the_shipped_floor_scene(phone: Path, tmp_path: Path, capsys) -> None:
    """~10 s: the shipped floor scene (its NeRF saw the floor slab only to +-1.3; the phone's hall
    floor runs under the whole box) judged by the capture: the bound catches the missing floor,
    stays at or below the exact rate, and the report, its JSON and the picture are written."""
    out = tmp_path / "reports"
    rc, _ = _run(["floor", "--data", str(phone), "--scenes", str(REPO / "scenes"), "--out", str(out),
                  "--queries", "8000", "--lines", "2000", "--threads", "1"], capsys)
    assert rc == 0
    res = json.loads((out / "capture-floor.json").read_text())
    assert res["lower_bound_false_free"] <= res["exact_false_free_at_queries"]
    assert res["carved_share"] >= 0.9 and res["truth"].endswith("environment.json")
    assert (out / "capture-floor.png").stat().st_size > 10_000
    md = (out / "capture-floor.md").read_text()
    assert "lower bound on the false-free rate" in md and "commit" in md
    assert math.isfinite(res["capture"]["kept_sigma_max"])
    # the viewer's overlay: the evidence in the served frame, its figures and the scene it judged
    ov = np.load(out / "capture-floor.npz")
    assert str(ov["scene"]) == "floor" and float(ov["lower_bound"]) == pytest.approx(res["lower_bound_false_free"])
    assert ov["cameras"].shape[1] == 3 and len(ov["points"]) == res["points_in_bounds"]
    assert len(ov["flagged"]) == round(res["lower_bound_false_free"] * res["queries"]) > 0
    assert ov["sight_lines"].shape[1:] == (2, 3)


# --- the build's gate --------------------------------------------------------------------------

def test_a_build_refuses_a_bad_capture_before_writing_anything(phone: Path, tmp_path: Path, capsys) -> None:
    from nerfgrad.commands.build import main_build

    d = _copy(phone, tmp_path)
    meta = json.loads((d / "transforms.json").read_text())
    meta["applied_transform"] = [[-1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]]
    (d / "transforms.json").write_text(json.dumps(meta))
    work = tmp_path / "work"
    rc = main_build(["x", "--data", str(d), "--work", str(work), "--out", str(tmp_path / "scenes"),
                     "--report", str(tmp_path / "reports")])
    err = capsys.readouterr().err
    assert rc == 2 and "scale that is not positive" in err and len(err.strip().splitlines()) == 1
    assert not work.exists() and not (tmp_path / "scenes").exists() and not (tmp_path / "reports").exists()


@pytest.mark.parametrize("accept", [False, True])
def test_a_build_whose_self_check_fails_is_not_installed_unless_accepted(tmp_path: Path, accept: bool,
                                                                         capsys) -> None:
    """BuildRun.finish with its expensive stages stubbed: the failing self-check leads the report,
    and the scene is installed only with --accept-unsafe."""
    from nerfgrad.pipeline.build import LEDGER, Build, BuildConfig, BuildRun, Ledger

    run = BuildRun.__new__(BuildRun)
    run.cfg = BuildConfig(name="x", data=str(tmp_path), accept_unsafe=accept, report=str(tmp_path / "reports"))
    run.name, run.work, run.data, run.argv = "x", tmp_path / "work", tmp_path, []
    run.staged, run.bake_work = run.work / "scene" / "x", run.work / "bake"
    run.work.mkdir()
    run.b = Build(Ledger.open(run.work / LEDGER), False, None)
    installed = []
    run.plan = lambda: {"success_rate": 1.0, "pairs": 1, "collisions": 0}
    run.table = lambda: None
    run.install = lambda: installed.append(True) or tmp_path / "scenes" / "x"
    run.capture = lambda *a: {"figures": {"lower_bound_false_free": 0.18, "carved_share": 0.49},
                              "failures": ["lower bound on false-free 18.0% > 1%: try ...",
                                           "carved share 49.0% < 90%: try ..."], "report": str(tmp_path / "c.md")}
    summary = {"command": "nerfgrad build x", "nerf_steps": 1, "data": {
        "box": {"lo": [-1, -1, -1], "hi": [1, 1, 1]}, "format": "nerfstudio", "train_views": 2, "hw": [4, 4],
        "has_alpha": False, "background": "none"},
        "metrics": {"test_psnr_db": None, "held_out_accuracy": 0.9, "distance_method": "bisection",
                    "distance_mae_norm": 0.01, "gradient_cosine_median": 0.9}}
    if accept:
        run.finish(summary)
    else:
        with pytest.raises(SystemExit) as e:
            run.finish(summary)
        assert e.value.code == 1
        err = capsys.readouterr().err
        assert "not installed" in err and "18.0% > 1%" in err and "49.0% < 90%" in err and "--accept-unsafe" in err
    assert installed == ([True] if accept else [])
    report = (run.work / "report" / "x.md").read_text().splitlines()
    assert report[2].startswith("Self-check against the capture") and "FAILS" in report[2]
    assert json.loads((run.work / "summary.json").read_text())["self_check"]["figures"]["carved_share"] == 0.49


# --- a build from a phone capture, end to end ---------------------------------------------------

@pytest.mark.slow
def test_a_phone_capture_builds_end_to_end_and_its_self_check_is_judged_against_the_exact_shapes(
        phone: Path, tmp_path: Path, capsys) -> None:
    """`nerfgrad build` on the synthetic phone capture at smoke sizes: the NeRF trains on its sight
    lines, the self-check runs on the staged scene, and its lower bound is never above the exact
    false-free rate at the same points (the capture's environment.json). A 30-step NeRF is no map
    to trust, so it is built with --accept-unsafe; the gate itself is tested above."""
    from nerfgrad.commands.build import main_build
    from test_build import TINY

    work, scenes, reports = tmp_path / "work", tmp_path / "scenes", tmp_path / "reports"
    rc = main_build(["phone", "--data", str(phone), "--work", str(work), "--out", str(scenes), "--report",
                     str(reports), "--accept-unsafe", *TINY])
    out = capsys.readouterr().out
    assert rc == 0 and "free-space loss, weight 0.1:" in out
    summary = json.loads((work / "summary.json").read_text())
    figures = summary["self_check"]["figures"]
    res = json.loads((work / "report" / "capture-phone.json").read_text())
    assert res["lines_from"].startswith("the held-out points") and res["lines"] > 0
    assert figures["lower_bound_false_free"] == res["lower_bound_false_free"]
    assert res["lower_bound_false_free"] <= res["exact_false_free_at_queries"]
    assert 0.0 <= res["carved_share"] <= res["exact_carved_ceiling"] + 0.02
    report = (reports / "phone.md").read_text().splitlines()
    assert report[2].startswith("Self-check against the capture")
    assert (scenes / "phone" / "scene.json").is_file()
