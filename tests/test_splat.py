"""`nerfgrad build NAME --splat FILE.ply`: the splat's density against a value computed by hand,
the dataparser frame, bad PLYs (one line, exit 2, nothing written), tools.synth's splat against
its exact shapes, and a PLY of a few hundred Gaussians imported end to end and served."""

from __future__ import annotations

import json
import math
from pathlib import Path

import httpx
import numpy as np
import pytest
from nerfgrad.commands.build import main_build
from nerfgrad.pipeline import splat as splat_mod
from nerfgrad.pipeline.build import LEDGER
from nerfgrad.pipeline.splat import (
    CUTOFF,
    Frame,
    SplatDensity,
    SplatRules,
    clean,
    dataparser_frame,
    read_cameras,
    read_splat,
)
from nerfgrad.pipeline.stages import BUILT_SCENE_RMP
from nerfgrad.serving.batching import BatchConfig
from plyfile import PlyData, PlyElement
from test_nerf import _snapshot

from tools.synth.environments import Environment
from tools.synth.primitives import Box, Sphere, truth_of
from tools.synth.render import cameras
from tools.synth.splat import capture_splat, surface_splat, write_ply

#: a crate and a ball: a few hundred Gaussians at spacing 0.08
SMALL = Environment("small", (Box("crate", (0.7, 0.4, 0.2), (-0.5, -0.4, -0.5), (0.1, 0.2, 0.0)),
                              Sphere("ball", (0.3, 0.6, 0.8), (0.3, 0.3, 0.2), 0.25)), (0.0, 0.0, 0.0), 0)


def _raw_ply(path: Path, rows: list[dict[str, float]], names: tuple[str, ...] | None = None) -> Path:
    names = names or tuple(rows[0]) if rows else names or ("x", "y", "z")
    arr = np.zeros(len(rows), dtype=[(k, "<f4") for k in names])
    for i, r in enumerate(rows):
        for k in names:
            arr[k][i] = r[k]
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))
    return path


def _gaussian(x: float, y: float, z: float, opacity: float, scales: tuple[float, float, float],
              quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)) -> dict[str, float]:
    """One row of the Inria layout from activated values: opacity as a logit, scales as logs."""
    row = {"x": x, "y": y, "z": z, "opacity": math.log(opacity / (1 - opacity))}
    row.update({f"scale_{i}": math.log(s) for i, s in enumerate(scales)})
    row.update({f"rot_{i}": q for i, q in enumerate(quat)})
    return row


def test_the_density_is_the_formula_at_a_hand_computed_point(tmp_path: Path) -> None:
    # Gaussian 1: at the origin, standard deviations (0.1, 0.2, 0.05) turned 90 degrees about z (an
    # unnormalised quaternion, w first), so its axes are (0.2, 0.1, 0.05) along x, y, z; opacity 0.8.
    # Gaussian 2: round, 0.1, at (0.3, 0, 0), opacity 0.5. Gaussian 3: beyond its cutoff from x.
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    ply = _raw_ply(tmp_path / "three.ply", [
        _gaussian(0.0, 0.0, 0.0, 0.8, (0.1, 0.2, 0.05), (2 * c, 0.0, 0.0, 2 * s)),
        _gaussian(0.3, 0.0, 0.0, 0.5, (0.1, 0.1, 0.1)),
        _gaussian(0.05, 0.1 + 0.31, 0.02, 0.9, (0.1, 0.1, 0.1))])
    g = read_splat(ply)
    x = np.array([[0.05, 0.1, 0.02]])
    # by hand: q1 = (0.05/0.2)^2 + (0.1/0.1)^2 + (0.02/0.05)^2 = 1.2225; q2 = (0.25^2 + 0.1^2 + 0.02^2) / 0.01 = 7.29
    want = 2.0 * (0.8 * math.exp(-0.5 * 1.2225) + 0.5 * math.exp(-0.5 * 7.29))  # 0.31^2 / 0.01 = 9.61 > 3^2: out
    assert CUTOFF == 3.0
    got = SplatDensity(g, scale=2.0)(x)
    assert got.shape == (1,) and got[0] == pytest.approx(want, rel=1e-5)  # the PLY holds float32
    # widening to a thickness floor keeps the peak and never lowers the density
    assert SplatDensity(g, 2.0, min_sigma=0.15)(np.zeros((1, 3)))[0] >= SplatDensity(g, 2.0)(np.zeros((1, 3)))[0]


def test_the_dataparser_transform_puts_the_splat_in_the_capture_frame(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    capture = _raw_ply(tmp_path / "capture.ply", [
        _gaussian(*rng.uniform(-2, 2, 3), 0.7, tuple(rng.uniform(0.01, 0.1, 3)), tuple(q[i])) for i in range(5)])
    g = read_splat(capture)
    # nerfstudio's training frame: x_train = scale * (R x + t)
    ang = 0.7
    r = np.array([[math.cos(ang), -math.sin(ang), 0.0], [math.sin(ang), math.cos(ang), 0.0], [0.0, 0.0, 1.0]])
    t, scale = np.array([0.3, -1.0, 2.0]), 0.4
    trained = splat_mod.Gaussians(scale * (g.means @ r.T + t), g.scales * scale,
                                  np.einsum("ij,njk->nik", r, g.rotations), g.opacity)
    dp = tmp_path / "dataparser_transforms.json"
    dp.write_text(json.dumps({"transform": np.hstack([r, t[:, None]]).tolist(), "scale": scale}))
    frame = dataparser_frame(dp)
    back = frame.apply(trained)
    assert np.allclose(back.means, g.means, atol=1e-9) and np.allclose(back.covariances(), g.covariances(), atol=1e-12)
    assert "capture" in frame.name and Frame().apply(g) is g


def _small_splat(root: Path, *, capture: bool = False) -> Path:
    """A PLY of SMALL at spacing 0.08 (a few hundred Gaussians), with 12 cameras beside it."""
    root.mkdir(parents=True, exist_ok=True)
    g = surface_splat(SMALL, 0.08)
    if capture:
        g = capture_splat(SMALL, g, 0.08, seed=0, floaters=0.05)
    write_ply(root / "scene.ply", g)
    rig = cameras(12, np.random.default_rng(1), np.zeros(3), radius=3.0)
    (root / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.9, "frames": [
        {"file_path": f"r_{i}", "transform_matrix": c.tolist()} for i, c in enumerate(rig)]}))
    return root / "scene.ply"


#: tiny settings: every stage runs, each in a second or two on one core
TINY = ["--quick", "--bake-res", "32", "--head-epochs", "3", "--planning-pairs", "2", "--threads", "1"]


def _build(tmp: Path, ply: Path, *extra: str, name: str = "splat") -> int:
    return main_build([name, "--splat", str(ply), "--out", str(tmp / "scenes"), "--report", str(tmp / "reports"),
                       "--work", str(tmp / "work"), *TINY, *extra])


def test_synth_splat_lies_on_the_exact_shapes_and_the_capture_adds_floaters_and_background() -> None:
    g = surface_splat(SMALL, 0.08)
    d = truth_of(list(SMALL.primitives)).signed_distance(g["means"])
    assert 200 <= len(d) <= 1000 and np.abs(d).max() < 1e-9
    assert np.allclose(np.linalg.det(g["rot"]), 1.0) and (g["scales"][:, 2] < g["scales"][:, 0]).all()  # flat
    cap = capture_splat(SMALL, g, 0.08, seed=0, floaters=0.05)
    extra = cap["means"][len(d):]
    assert len(extra) >= 0.05 * len(d) and (np.linalg.norm(extra, axis=1) > 2.0).sum() >= 20  # background far off
    rules = clean(read_splat_from(cap), SplatRules(), None)
    assert rules.counts["below the opacity floor"] > 0 and rules.counts["centre outside the box"] >= 20


def read_splat_from(g: dict) -> splat_mod.Gaussians:
    return splat_mod.Gaussians(g["means"], g["scales"], g["rot"], g["opacity"])


@pytest.mark.slow
@pytest.mark.e2e
def test_a_small_splat_is_built_served_and_queried(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tools.testing import LiveServer

    ply = _small_splat(tmp_path / "data", capture=True)
    assert _build(tmp_path, ply) == 0
    out = capsys.readouterr().out
    assert "built splat from" in out
    ledger = json.loads((tmp_path / "work" / LEDGER).read_text())["stages"]
    assert ledger["nerf"]["result"] == {"skipped": "a splat build has no NeRF"} and "scene.json" in ledger
    meta = json.loads((tmp_path / "scenes" / "splat" / "scene.json").read_text())
    assert "frame" in meta["units"] and meta["provenance"]["splat"]["gaussians"]["read"] > 200
    assert meta["provenance"]["splat"]["cameras"].endswith("transforms.json")
    # a built scene carries the built-scene gains (decision 0021), not Lego's
    assert {k: meta["rmp"][k] for k in BUILT_SCENE_RMP} == BUILT_SCENE_RMP and meta["rmp"]["obstacle_eta_rep"] != 30.0
    report = (tmp_path / "reports" / "splat.md").read_text()
    assert "opacity below the floor" in report and "Unseen space: cells no camera saw count as occupied" in report
    with LiveServer(tmp_path / "scenes", batch=BatchConfig(threads=1, max_wait_us=0)) as srv:
        r = httpx.post(f"{srv.http_url}/scenes/splat/gradient", json={"points": [[0.0, 0.0, 0.9], [1.0, -0.5, 0.2]]},
                       timeout=30)
    assert r.status_code == 200, r.text
    body = r.json()
    assert all(math.isfinite(v) for v in body["distance"]) and len(body["gradient"]) == 2
    # --resume skips every finished stage
    assert _build(tmp_path, ply, "--resume") == 0
    assert "stage bake: done in an earlier run" in capsys.readouterr().out


def _bad(tmp: Path, kind: str) -> Path:
    ok = _gaussian(0.0, 0.0, 0.0, 0.8, (0.1, 0.1, 0.1))
    if kind == "not a PLY":
        p = tmp / "bad.ply"
        p.write_text("this is not a ply file\n")
        return p
    if kind == "missing properties":  # a mesh's PLY: positions only
        return _raw_ply(tmp / "bad.ply", [{"x": 0.0, "y": 0.0, "z": 0.0}])
    if kind == "NaN":
        return _raw_ply(tmp / "bad.ply", [ok, dict(ok, opacity=float("nan"))])
    if kind == "zero Gaussians":
        return _raw_ply(tmp / "bad.ply", [], names=tuple(ok))
    if kind == "zero quaternion":
        return _raw_ply(tmp / "bad.ply", [ok, dict(ok, rot_0=0.0)])
    if kind == "too many":
        return _raw_ply(tmp / "bad.ply", [dict(ok, x=0.01 * i) for i in range(12)])
    raise ValueError(kind)


@pytest.mark.parametrize("kind, words", [
    ("not a PLY", "not a readable PLY file"), ("missing properties", "missing properties opacity"),
    ("NaN", "vertex[1].opacity is nan"), ("zero Gaussians", "zero Gaussians"),
    ("zero quaternion", "vertex[1].rot_0..3 is a quaternion of length 0"), ("too many", "more than this build takes (10)")])
def test_a_bad_ply_exits_2_in_one_line_and_writes_nothing(tmp_path: Path, kind: str, words: str,
                                                          capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(splat_mod, "MAX_GAUSSIANS", 10)
    ply = _bad(tmp_path, kind)
    scenes = tmp_path / "scenes"
    (scenes / "splat").mkdir(parents=True)
    (scenes / "splat" / "scene.json").write_text("{}")  # an existing scene of that name stays as it was
    before = _snapshot(scenes)
    with pytest.raises(SystemExit) as e:
        _build(tmp_path, ply)
    assert e.value.code == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("nerfgrad build: ")]
    assert len(lines) == 1 and str(ply) in lines[0] and words in lines[0] and "Traceback" not in err, err
    assert _snapshot(scenes) == before
    assert not (tmp_path / "work").exists() and not (tmp_path / "reports").exists()


def test_one_of_data_and_splat(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main_build(["x", "--out", str(tmp_path / "scenes")]) == 2
    assert main_build(["x", "--data", "d", "--splat", "s.ply", "--out", str(tmp_path / "scenes")]) == 2
    assert "give one of --data DIR" in capsys.readouterr().err and not (tmp_path / "scenes").exists()


def _inria_cameras_json(c2w_gl: np.ndarray, w: int, h: int, fx: float, fy: float) -> list[dict]:
    """cameras.json as the Inria 3DGS code writes it (scene/cameras.py camera_to_JSON): from a
    COLMAP world-to-camera pose, Rt = [R | T] inverted, 'position' and 'rotation' its
    camera-to-world translation and rotation, OpenCV camera axes (x right, y down, z ahead)."""
    out = []
    for i, m in enumerate(c2w_gl):
        w2c = np.linalg.inv(m @ np.diag([1.0, -1.0, -1.0, 1.0]))  # COLMAP's world-to-camera (OpenCV axes)
        R, T = w2c[:3, :3].T, w2c[:3, 3]  # as the Inria code stores a camera: R transposed
        Rt = np.eye(4)
        Rt[:3, :3], Rt[:3, 3] = R.T, T
        C2W = np.linalg.inv(Rt)  # the code calls this W2C; it is the camera-to-world matrix
        out.append({"id": i, "img_name": f"frame_{i:05d}", "width": w, "height": h, "position": C2W[:3, 3].tolist(),
                    "rotation": [r.tolist() for r in C2W[:3, :3]], "fy": fy, "fx": fx})
    return out


def test_inria_cameras_json_gives_the_same_cameras_as_transforms_json(tmp_path: Path) -> None:
    """The Inria code's cameras.json and a transforms.json of the same cameras read alike: the
    same OpenGL poses, and every world point projects to the same pixel."""
    rng = np.random.default_rng(5)
    c2w = []
    for _ in range(6):  # cameras on a sphere looking at the origin, OpenGL (looking down -z)
        eye = rng.normal(size=3)
        eye *= 3.0 / np.linalg.norm(eye)
        z = eye / np.linalg.norm(eye)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, eye
        c2w.append(m)
    c2w = np.stack(c2w)
    w, h, fx, fy = 320, 240, 300.0, 310.0
    (tmp_path / "cameras.json").write_text(json.dumps(_inria_cameras_json(c2w, w, h, fx, fy)))
    (tmp_path / "transforms.json").write_text(json.dumps({
        "w": w, "h": h, "fl_x": fx, "fl_y": fy, "cx": w / 2, "cy": h / 2,
        "frames": [{"file_path": f"f{i}.png", "transform_matrix": m.tolist()} for i, m in enumerate(c2w)]}))
    inria = read_cameras(tmp_path / "cameras.json")
    ns = read_cameras(tmp_path / "transforms.json")
    np.testing.assert_allclose(inria.c2w, c2w, atol=1e-9)
    np.testing.assert_allclose(inria.k, ns.k)
    assert (inria.h, inria.w) == (ns.h, ns.w) == (h, w)
    # a point in front of every camera projects to the same pixel through both readings
    p = np.array([0.1, -0.2, 0.3, 1.0])
    for a, b, k in zip(inria.c2w, ns.c2w, inria.k):
        for m in (a, b):
            q = np.linalg.inv(m) @ p  # camera frame, OpenGL: in front is -z
            assert q[2] < 0
        uv = [(k[0] * q[0] / -q[2] + k[2], k[3] - k[1] * q[1] / -q[2]) for q in (np.linalg.inv(a) @ p,
                                                                                   np.linalg.inv(b) @ p)]
        np.testing.assert_allclose(uv[0], uv[1], atol=1e-9)
