"""The frame and unit a build serves in (issue 38, item 3): ``--scale`` (metres per world unit),
``--up`` (the floor level) and nerfstudio's ``dataparser_transforms.json`` read, so that answers are
in the capture's frame, in metres where the scale is known; scene.json and GET /scenes say so.
Every capture is made here: tools.synth's blocks scene, its poses moved into a tilted frame in
half-metre units, as a COLMAP reconstruction would give them."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest
from nerfgrad.commands.build import main_build
from nerfgrad.pipeline.nerf.frames import DatasetError
from nerfgrad.pipeline.nerf.served_frame import (
    level_rotation,
    served_frame,
    write_served_data,
)
from nerfgrad.scene import load_scene
from nerfgrad.serving.batching import BatchConfig
from test_build import BLOCKS, TINY

from tools.synth.render import write_dataset
from tools.testing import LiveServer

#: the capture's frame: the scene's tilted by about 33 degrees (the smallest rotation that takes
#: (0.3, 0.5, 0.8) onto +z, undone), in half metres
TILT = level_rotation(np.array([0.3, 0.5, 0.8])).T
METRES_PER_UNIT = 2.0


def _to_capture(p: np.ndarray) -> np.ndarray:
    """A camera-to-world pose of the scene's (metres, z up) in the capture's frame and units."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = TILT.T @ p[:3, :3], TILT.T @ p[:3, 3] / METRES_PER_UNIT
    return out


def _capture(root: Path) -> tuple[Path, dict[str, list[np.ndarray]]]:
    """BLOCKS rendered here (metres, z up), its poses then moved into the capture's frame; returns
    the data folder and the scene's own poses per split file."""
    write_dataset(BLOCKS, root, size=32, views={"train": 16, "val": 2, "test": 4}, progress=False)
    truth = {}
    for f in sorted(root.glob("transforms*.json")):
        meta = json.loads(f.read_text())
        truth[f.name] = [np.asarray(fr["transform_matrix"], dtype=np.float64) for fr in meta["frames"]]
        for fr in meta["frames"]:
            fr["transform_matrix"] = _to_capture(np.asarray(fr["transform_matrix"], dtype=np.float64)).tolist()
        meta["applied_transform"] = np.eye(4)[:3].tolist()  # COLMAP's frame = the capture's here
        f.write_text(json.dumps(meta))
    return root, truth


def test_scale_and_up_bring_a_tilted_half_metre_capture_back_to_metres_and_level(tmp_path: Path) -> None:
    data, truth = _capture(tmp_path / "data")
    up = TILT.T @ np.array([0.0, 0.0, 1.0])  # the scene's up, in the capture's frame
    frame = served_frame(data, METRES_PER_UNIT, ",".join(f"{v:.12f}" for v in up), None)
    assert frame.changed and frame.units == "metres" and frame.metres_per_unit == 2.0
    out = write_served_data(data, frame, tmp_path / "served")
    for name, poses in truth.items():
        got = [np.asarray(fr["transform_matrix"]) for fr in json.loads((out / name).read_text())["frames"]]
        # levelling turns by the smallest rotation, which fixes the frame up to a turn about z;
        # the tilt here is such a smallest rotation, so the scene's own frame comes back
        for g, p in zip(got, poses):
            np.testing.assert_allclose(g, p, atol=1e-6)
    meta = json.loads((out / "transforms_train.json").read_text())
    m = np.asarray(frame.matrix)
    np.testing.assert_allclose(np.asarray(meta["applied_transform"]), m[:3], atol=1e-12)  # COLMAP -> served
    assert (out / "train").is_symlink()  # the images are the data's own


def test_the_cameras_mean_up_vector_levels_the_floor(tmp_path: Path) -> None:
    data, truth = _capture(tmp_path / "data")
    frame = served_frame(data, None, "cameras", None)
    m = np.asarray(frame.matrix)[:3, :3]
    mean_up = np.mean([p[:3, 1] for ps in truth.values() for p in ps], axis=0)  # in the scene's frame
    mean_up /= np.linalg.norm(mean_up)
    # the served frame's +z is the cameras' mean up: the capture's mean up, mapped, is +z
    np.testing.assert_allclose(m @ (TILT.T @ mean_up), [0, 0, 1], atol=1e-9)
    assert frame.units == "the poses' world units" and "levelled" in frame.name


def test_a_dataparser_transform_is_undone(tmp_path: Path) -> None:
    r = level_rotation(np.array([0.2, -0.1, 1.0]))
    t, s = np.array([0.1, -0.3, 0.2]), 0.4
    dp = tmp_path / "dataparser_transforms.json"
    dp.write_text(json.dumps({"transform": np.hstack([r, t[:, None]]).tolist(), "scale": s}))
    (tmp_path / "d").mkdir()
    frame = served_frame(tmp_path / "d", None, None, str(dp))
    x = np.array([0.3, 0.5, -0.7])
    train = s * (r @ x + t)  # nerfstudio's training frame
    np.testing.assert_allclose((np.asarray(frame.matrix) @ np.append(train, 1))[:3], x, atol=1e-12)
    assert frame.units.startswith("the capture's units")
    dp.write_text(json.dumps({"transform": np.hstack([r, t[:, None]]).tolist(), "scale": -1}))
    with pytest.raises(DatasetError, match="scale must be a positive number"):
        served_frame(tmp_path / "d", None, None, str(dp))


@pytest.mark.parametrize("value", ["0", "-2", "nan"])
def test_a_scale_that_is_not_positive_is_one_line_and_exit_2(tmp_path: Path, value: str,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "data").mkdir()
    rc = main_build(["blocks", "--data", str(tmp_path / "data"), "--work", str(tmp_path / "work"),
                     "--out", str(tmp_path / "scenes"), "--scale", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("nerfgrad build: --scale") and "positive" in err[0]
    assert not (tmp_path / "work").exists() and not (tmp_path / "scenes").exists()


def test_two_cameras_or_two_points_a_known_distance_apart_give_the_scale(tmp_path: Path) -> None:
    """--scale-from: a tape measure between where the phone stood at two frames (or between two
    points of the scene) gives metres per unit; the capture here is in half metres."""
    data, truth = _capture(tmp_path / "data")
    meta = json.loads((data / "transforms_train.json").read_text())
    a, b = (str(Path(meta["frames"][i]["file_path"]).with_suffix("")) for i in (0, 9))  # names shared by the splits
    metres = float(np.linalg.norm(truth["transforms_train.json"][0][:3, 3] - truth["transforms_train.json"][9][:3, 3]))
    frame = served_frame(data, None, None, None, f"{a},{b},{metres!r}")
    assert frame.metres_per_unit == pytest.approx(METRES_PER_UNIT, rel=1e-9)
    assert frame.units.startswith("metres (--scale-from")
    p, q = np.array([0.1, 0.2, 0.3]), np.array([0.4, -0.2, 0.3])  # 0.5 units apart: 1 m in half-metre units
    frame = served_frame(data, None, None, None, ",".join(str(v) for v in (*p, *q, 1.0)))
    assert frame.metres_per_unit == pytest.approx(2.0, rel=1e-9)
    for bad, why in ((f"{a},nope,1", "no frame named 'nope'"), (f"{a},{a},1", "same place"),
                     (f"{a},{b},0", "positive"), (f"{a},{b},x", "expected two cameras"), ("1,2,3,4", "expected")):
        with pytest.raises(DatasetError, match=why):
            served_frame(data, None, None, None, bad)
    with pytest.raises(DatasetError, match="give one of them"):
        served_frame(data, 2.0, None, None, f"{a},{b},1")


def test_a_bad_up_is_refused(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="--up"):
        served_frame(tmp_path, None, "0,0,0", None)


@pytest.mark.slow
@pytest.mark.e2e
def test_a_build_serves_in_metres_and_says_so(tmp_path: Path) -> None:
    """The tilted half-metre capture built with --scale 2 --up: served in the scene's own frame
    (metres, z up): the box given in metres is the scene's bounds, scene.json and GET /scenes say
    'metres', and provenance.frame holds the similarity from the capture's poses."""
    data, _ = _capture(tmp_path / "data")
    up = TILT.T @ np.array([0.0, 0.0, 1.0])
    box = [-1.2, -1.2, -0.9, 1.2, 1.2, 0.5]
    assert main_build(["blocks", "--data", str(data), "--out", str(tmp_path / "scenes"), "--report",
                       str(tmp_path / "reports"), "--work", str(tmp_path / "work"), *TINY,
                       "--scale", "2", "--up=" + ",".join(f"{v:.12f}" for v in up),
                       "--box=" + ",".join(str(v) for v in box)]) == 0
    scene = load_scene(tmp_path / "scenes", "blocks")
    assert scene.units.startswith("metres; frame: ") and "levelled" in scene.units
    assert list(scene.bounds.lo) == box[:3] and list(scene.bounds.hi) == box[3:]
    fr = scene.provenance["frame"]
    assert fr["metres_per_unit"] == 2.0 and len(fr["from_poses"]) == 4
    with LiveServer(tmp_path / "scenes", batch=BatchConfig(threads=1, max_wait_us=0)) as srv:
        listed = httpx.get(f"{srv.http_url}/scenes", timeout=30).json()
        one = httpx.get(f"{srv.http_url}/scenes/blocks", timeout=30).json()
    entry = next(s for s in (listed["scenes"] if isinstance(listed, dict) else listed) if s["name"] == "blocks")
    assert entry["units"] == scene.units and one["provenance"]["frame"] == fr
