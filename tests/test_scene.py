"""The scene artifact: write_scene -> load_scene round trip, list_scenes, and every loader error
naming the file and the field."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import SCENE
from safetensors.torch import load_file, save_file

from nerfgrad.model.config import HeadTrainConfig, Normalisation
from nerfgrad.model.head import HeadConfig, LogitCalibration
from nerfgrad.motion.rmp import RmpParams
from nerfgrad.scene import (
    SCENE_JSON,
    WEIGHTS,
    DistanceSettings,
    Scene,
    SceneError,
    list_scenes,
    load_scene,
    write_scene,
)


def _train_config(scene: Scene) -> HeadTrainConfig:
    r_min, r_max = scene.radius_range.normalised
    return HeadTrainConfig(k=scene.k, head=scene.head_config, r_min=r_min, r_max=r_max)


def test_round_trip_metadata_and_weights(scene: Scene, scenes_dir: Path) -> None:
    meta = scene.metadata()
    assert meta == json.loads((scenes_dir / SCENE / SCENE_JSON).read_text())
    assert meta["format_version"] == 1 and meta["name"] == SCENE
    assert meta["bounds"] == {"lo": [-1.5, -1.5, -1.5], "hi": [1.5, 1.5, 1.5]}
    assert meta["normalisation"] == {"centre": [0.0, 0.0, 0.0], "scale": 1.5}
    assert meta["trunk"]["k"] == 2 and meta["trunk"]["nerf"]["width"] == 64
    assert meta["radius_range"]["normalised"] == [0.005, 0.25]
    assert meta["radius_range"]["world"] == pytest.approx([0.0075, 0.375])
    assert meta["distance"]["method"] == "bisection" and meta["distance"]["bisection"] == {"steps": 20}
    assert meta["distance"]["logit_calibration"]["scale"] > 0
    assert meta["provenance"]["head_training"]["k"] == 2 and meta["metrics"]["accuracy"] > 0.9
    # weights: the trunk/head tensors, nothing else, identical to what the net holds
    stored = load_file(str(scenes_dir / SCENE / WEIGHTS))
    assert all(k.startswith(("trunk.", "head.")) for k in stored)
    net_sd = scene.net.state_dict()
    assert set(net_sd) - set(stored) == {"radius_scale"}
    assert all(torch.equal(stored[k], net_sd[k]) for k in stored)
    assert float(scene.net.radius_scale) == pytest.approx(1 / 0.375)
    assert not scene.net.training and not any(p.requires_grad for p in scene.net.parameters())


def test_metadata_is_a_copy(scene: Scene) -> None:
    scene.metadata()["metrics"]["accuracy"] = -1
    assert scene.metadata()["metrics"]["accuracy"] > 0


def test_list_scenes_skips_what_is_not_a_scene(scene_copy: Path) -> None:
    (scene_copy / "README.md").write_text("not a scene")
    (scene_copy / "Bad Name").mkdir()
    (scene_copy / "Bad Name" / SCENE_JSON).write_text("{}")
    (scene_copy / "no-json").mkdir()
    assert list_scenes(scene_copy) == [SCENE]
    assert list_scenes(scene_copy / "absent") == []


@pytest.mark.parametrize("name", ["../spheres", "Spheres", "", "a/b", "-x", "x" * 65, "sp heres", "spheres/..", "/etc"])
def test_invalid_names_rejected_before_any_path(scene_copy: Path, name: str) -> None:
    if name == "Spheres":  # even when such a directory exists, the name never reaches it
        shutil.copytree(scene_copy / SCENE, scene_copy / name)
    with pytest.raises(SceneError, match="invalid scene name"):
        load_scene(scene_copy, name)


def _edit(path: Path, dotted: str, value: object) -> None:
    meta = json.loads(path.read_text())
    *parents, last = dotted.split(".")
    obj = meta
    for p in parents:
        obj = obj[p]
    if value is _DELETE:
        del obj[last]
    else:
        obj[last] = value
    path.write_text(json.dumps(meta))


_DELETE = object()


@pytest.mark.parametrize("field,value,message", [
    ("format_version", 2, "field 'format_version': unsupported version 2"),
    ("name", "other", "field 'name': 'other' does not match its directory"),
    ("name", "Other", "field 'name'"),
    ("units", _DELETE, "field 'units': missing"),
    ("units", "", "field 'units'"),
    ("bounds.lo", [0, 0], "field 'bounds.lo': expected 3 finite numbers"),
    ("bounds.lo", [float("nan"), 0, 0], "field 'bounds.lo'"),
    ("bounds.hi", [2.0, 1.5, 1.5], "field 'bounds'"),
    ("bounds.hi", [-1.5, 1.5, 1.5], "field 'bounds': lo must be below hi"),
    ("normalisation.scale", -1, "field 'normalisation.scale': must be > 0"),
    ("normalisation.centre", "origin", "field 'normalisation.centre'"),
    ("trunk.k", 0, "field 'trunk.k'"),
    ("trunk.k", 9, "field 'trunk.k'"),
    ("trunk.nerf.width", "64", "field 'trunk.nerf.width': expected an integer"),
    ("trunk.nerf.skips", [4, 99], "field 'trunk.nerf.skips'"),
    ("trunk.nerf", _DELETE, "field 'trunk.nerf': missing"),
    ("head.add_hidden", [64, -1], "field 'head.add_hidden'"),
    ("head.radius_width", True, "field 'head.radius_width'"),
    ("radius_range.world", [0.01, 0.375], "field 'radius_range.world'"),
    ("radius_range.normalised", [0.25, 0.005], "field 'radius_range.normalised'"),
    ("distance.method", "magic", "field 'distance.method'"),
    ("distance.logit_calibration.scale", -0.1, "field 'distance.logit_calibration.scale': must be > 0"),
    ("distance.logit_calibration.radius", 1.0, "field 'distance.logit_calibration.radius'"),
    ("distance.bisection.steps", 0, "field 'distance.bisection.steps'"),
    ("distance.bisection", _DELETE, "field 'distance.bisection': missing"),
    ("rmp", [], "field 'rmp': expected an object"),
    ("rmp", {"eta_rep": 1.0}, "field 'rmp': unknown RMP parameter(s) ['eta_rep']"),
    ("rmp", {**RmpParams().to_dict(), "goal_alpha": -1.0}, "field 'rmp.goal_alpha': RMP parameter 'goal_alpha' must be"),
    ("rmp", {**RmpParams().to_dict(), "obstacle_r": 10.0}, "field 'rmp.obstacle_r': RMP parameter 'obstacle_r' = 10.0 "
                                                         "exceeds the largest distance"),
    ("metrics", _DELETE, "field 'metrics': missing"),
    ("surprise", 1, "field 'surprise': unknown field"),
])
def test_loader_names_file_and_field(scene_copy: Path, field: str, value: object, message: str) -> None:
    path = scene_copy / SCENE / SCENE_JSON
    _edit(path, field, value)
    with pytest.raises(SceneError) as e:
        load_scene(scene_copy, SCENE)
    assert str(e.value).startswith(f"{path}: "), str(e.value)
    assert message in str(e.value)


def test_loader_missing_files_and_bad_json(scene_copy: Path) -> None:
    d = scene_copy / SCENE
    (d / SCENE_JSON).write_text("{not json")
    with pytest.raises(SceneError, match=rf"{d / SCENE_JSON}: not valid JSON"):
        load_scene(scene_copy, SCENE)
    (d / SCENE_JSON).write_text("[1, 2]")
    with pytest.raises(SceneError, match="expected a JSON object"):
        load_scene(scene_copy, SCENE)
    (d / SCENE_JSON).unlink()
    with pytest.raises(SceneError, match=rf"{d / SCENE_JSON}: missing"):
        load_scene(scene_copy, SCENE)
    with pytest.raises(SceneError, match="missing"):
        load_scene(scene_copy, "absent")


def _rewrite_weights(d: Path, change) -> None:
    t = load_file(str(d / WEIGHTS))
    change(t)
    save_file(t, str(d / WEIGHTS))


@pytest.mark.parametrize("change,message", [
    (lambda t: t.pop("head.l_ir.weight"), "missing ['head.l_ir.weight']"),
    (lambda t: t.__setitem__("extra.weight", torch.zeros(2)), "unexpected ['extra.weight']"),
    (lambda t: t.__setitem__("head.l_ir.bias", torch.zeros(3)), "tensor 'head.l_ir.bias': shape [3]"),
    (lambda t: t.__setitem__("head.l_ir.bias", t["head.l_ir.bias"].double()), "tensor 'head.l_ir.bias': dtype"),
    (lambda t: t["trunk.pts_linears.0.weight"].__setitem__((0, 0), float("nan")),
     "tensor 'trunk.pts_linears.0.weight': contains NaN"),
])
def test_loader_names_the_tensor(scene_copy: Path, change, message: str) -> None:
    d = scene_copy / SCENE
    _rewrite_weights(d, change)
    with pytest.raises(SceneError) as e:
        load_scene(scene_copy, SCENE)
    assert str(e.value).startswith(f"{d / WEIGHTS}: ") and message in str(e.value), str(e.value)


def test_loader_weights_that_contradict_the_metadata(scene_copy: Path) -> None:
    d = scene_copy / SCENE
    _edit(d / SCENE_JSON, "head.add_hidden", [32, 32])  # valid JSON, wrong for these weights
    with pytest.raises(SceneError, match=rf"{d / WEIGHTS}: tensor 'head.l_add.0.weight': shape .* fields 'trunk' and 'head'"):
        load_scene(scene_copy, SCENE)
    (d / WEIGHTS).write_bytes(b"garbage")
    with pytest.raises(SceneError, match=rf"{d / WEIGHTS}: not a readable safetensors file"):
        load_scene(scene_copy, SCENE)


def test_write_scene_checks_what_it_writes(scene: Scene, tmp_path: Path) -> None:
    cfg, norm, dist = _train_config(scene), Normalisation(), scene.distance
    with pytest.raises(SceneError, match="invalid scene name"):
        write_scene(tmp_path, "../x", scene.net, cfg, norm, dist)
    with pytest.raises(SceneError, match="k=3"):
        write_scene(tmp_path, "x", scene.net, HeadTrainConfig(k=3, head=scene.head_config), norm, dist)
    with pytest.raises(SceneError, match="differs from train_config.head"):
        write_scene(tmp_path, "x", scene.net, HeadTrainConfig(k=2, head=HeadConfig()), norm, dist)
    with pytest.raises(SceneError, match="radius_scale"):
        write_scene(tmp_path, "x", scene.net, cfg, Normalisation(scale=2.0), dist)
    with pytest.raises(SceneError, match="field 'distance.method'"):
        write_scene(tmp_path, "x", scene.net, cfg, norm, DistanceSettings("magic", dist.logit_calibration))
    with pytest.raises(SceneError, match="field 'distance.logit_calibration.radius'"):
        write_scene(tmp_path, "x", scene.net, cfg, norm, DistanceSettings("logit", LogitCalibration(2.0, 0.1, 0.0)))
    assert not (tmp_path / "x").exists()  # nothing written by a rejected call
    out = write_scene(tmp_path, "copy", scene.net, cfg, norm, DistanceSettings("logit", dist.logit_calibration, 12),
                      rmp=RmpParams().replace({"goal_alpha": 2.0}).to_dict(), provenance={"from": "test"}, metrics={"m": 1})
    again = load_scene(tmp_path, "copy")
    assert out == tmp_path / "copy" and again.distance.method == "logit" and again.distance.bisection_steps == 12
    assert again.rmp["goal_alpha"] == 2.0 and again.provenance["from"] == "test" and again.metrics == {"m": 1}
    x = torch.rand(32, 3) * 2 - 1
    assert torch.equal(again.net(x, torch.full((32,), 0.1)), scene.net(x, torch.full((32,), 0.1)))
