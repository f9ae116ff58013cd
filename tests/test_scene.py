"""The scene artifact: write_scene -> load_scene round trip, list_scenes, and every loader error
naming the file and the field; damaged scene directories stop `nerfgrad serve` with one line and
exit 2, entries that are no scene are skipped with a log line (issue 17, item 7)."""

from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
from conftest import SCENE
from safetensors.torch import load_file, save_file

from nerfgrad import cli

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
from tools.testing import ServerStartError, http_ready, serve_process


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


def _non_scenes(d: Path) -> dict[str, str]:
    """Put one of each kind of entry that is no scene into ``d``; name -> the reason list_scenes logs."""
    (d / "README.md").write_text("not a scene")
    (d / ".cache").mkdir()
    (d / "Bad Name").mkdir()
    (d / "Bad Name" / SCENE_JSON).write_text("{}")
    (d / "no-json").mkdir()
    (d / "dangling").symlink_to(d / "nowhere")
    os.mkfifo(d / "fifo")
    (d / "to-readme").symlink_to(d / "README.md")
    return {"README.md": "a file, not a scene directory", ".cache": "hidden", "Bad Name": "not a scene name",
            "no-json": "no scene.json", "dangling": f"a symbolic link to {d / 'nowhere'}, which does not exist",
            "fifo": "a FIFO, not a scene directory", "to-readme": "a file (through a symbolic link), not a scene directory"}


def test_list_scenes_skips_and_logs_what_is_not_a_scene(scene_copy: Path, caplog: pytest.LogCaptureFixture) -> None:
    why = _non_scenes(scene_copy)
    with caplog.at_level(logging.INFO, logger="nerfgrad.scene"):
        assert list_scenes(scene_copy) == [SCENE]
    logged = {r.getMessage(): r.levelno for r in caplog.records}
    for name, reason in why.items():
        line = f"skipped {scene_copy / name}: {reason}"
        assert any(m.startswith(line) for m in logged), (line, logged)
    quiet = {m: lvl for m, lvl in logged.items() if lvl == logging.INFO}  # plainly no scene: info, the rest warns
    assert sorted(quiet) == sorted(f"skipped {scene_copy / n}: {why[n]}" for n in ("README.md", ".cache"))
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="nerfgrad.scene"):
        assert list_scenes(scene_copy / "absent") == []
    assert f"scenes directory {scene_copy / 'absent'} does not exist" in caplog.text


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
    ("bounds.lo", [float("nan"), 0, 0], "field 'bounds.lo[0]': NaN is not a finite number"),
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
    ("distance.lipschitz", 2.0, "field 'distance.lipschitz': expected an object"),
    ("distance.lipschitz", {"bound": 0.5}, "field 'distance.lipschitz.bound': 0.5 outside [1, 100]"),
    ("distance.lipschitz", {"bound": float("inf")}, "field 'distance.lipschitz.bound'"),
    ("distance.lipschitz", {"max": 2.0}, "field 'distance.lipschitz.bound': missing"),
    ("distance.lipschitz", {"bound": 2.0, "clipped": [[0.3, 0.5]]}, "field 'distance.lipschitz.clipped[0]'"),
    ("distance.lipschitz", {"bound": 2.0, "clipped": {"0.3": 1.5}}, "field 'distance.lipschitz.clipped'"),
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


def test_loader_refuses_numbers_no_field_can_hold(scene_copy: Path) -> None:
    """A 10^6-digit integer (beyond Python's int-from-string limit, a bare ValueError inside
    json.loads), NaN, Infinity and floats beyond float64 are refused naming the file and the
    field, wherever they sit (metrics would otherwise be served as invalid JSON)."""
    path = scene_copy / SCENE / SCENE_JSON
    text = path.read_text()
    for old, new, message in [
        ('"format_version": 1', '"format_version": 1' + "0" * 1_000_000,
         "field 'format_version': an integer of 1000001 digits (at most 19)"),
        ('"metrics": {', '"metrics": {"bad": [1, NaN], ', "field 'metrics.bad[1]': NaN is not a finite number"),
        ('"metrics": {', '"metrics": {"bad": -Infinity, ', "field 'metrics.bad': -Infinity is not a finite number"),
        ('"metrics": {', '"metrics": {"bad": {"x": 1e400}, ', "field 'metrics.bad.x': 1e400 is beyond float64"),
    ]:
        assert old in text
        path.write_text(text.replace(old, new, 1))
        with pytest.raises(SceneError) as e:
            load_scene(scene_copy, SCENE)
        assert str(e.value) == f"{path}: {message}"


def test_loader_refuses_unreadable_scene_json(scene_copy: Path) -> None:
    path = scene_copy / SCENE / SCENE_JSON
    path.write_text("[" * 100_000)
    with pytest.raises(SceneError, match=rf"{path}: not valid JSON \(nested too deeply\)"):
        load_scene(scene_copy, SCENE)
    path.write_bytes(b'{"name": "\xff"}')
    with pytest.raises(SceneError, match=rf"{path}: not valid JSON \(not UTF-8"):
        load_scene(scene_copy, SCENE)
    path.write_text(" " * (4 << 20) + "{}")
    with pytest.raises(SceneError, match=rf"{path}: 4194306 bytes, more than a scene.json may hold"):
        load_scene(scene_copy, SCENE)
    path.unlink()
    os.mkfifo(path)  # reading it would block the start for ever
    with pytest.raises(SceneError, match=rf"{path}: a FIFO, not a regular file"):
        load_scene(scene_copy, SCENE)


def test_write_scene_refuses_what_the_loader_would(scene: Scene, tmp_path: Path) -> None:
    cfg = _train_config(scene)
    with pytest.raises(SceneError, match=r"field 'metrics.loss': NaN is not a finite number"):
        write_scene(tmp_path, "x", scene.net, cfg, scene.normalisation, scene.distance, metrics={"loss": float("nan")})
    assert not (tmp_path / "x").exists()


def test_symlinks_out_of_the_scenes_dir_are_refused_unless_followed(scene_copy: Path, tmp_path_factory) -> None:
    """A scene directory, or one of its files, that is a link out of the scenes directory stops
    the start (a scenes volume must not point the server at other files of the host) unless
    follow_symlinks; links that stay inside, and a scenes directory that is itself a link, are fine."""
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    shutil.move(scene_copy / SCENE, elsewhere / SCENE)
    (scene_copy / SCENE).symlink_to(elsewhere / SCENE)
    assert list_scenes(scene_copy) == [SCENE]  # listed: that it cannot be served stops the start, not a silent skip
    with pytest.raises(SceneError) as e:
        load_scene(scene_copy, SCENE)
    assert str(e.value) == (f"{scene_copy / SCENE}: a symbolic link out of the scenes directory (to "
                            f"{elsewhere / SCENE}): refused (nerfgrad serve --follow-symlinks serves it)")
    assert load_scene(scene_copy, SCENE, follow_symlinks=True).name == SCENE
    # a file of the scene that leads out
    (scene_copy / SCENE).unlink()
    shutil.copytree(elsewhere / SCENE, scene_copy / SCENE)
    (scene_copy / SCENE / WEIGHTS).unlink()
    (scene_copy / SCENE / WEIGHTS).symlink_to(elsewhere / SCENE / WEIGHTS)
    with pytest.raises(SceneError, match=rf"{scene_copy / SCENE / WEIGHTS}: a symbolic link out of the scenes"):
        load_scene(scene_copy, SCENE)
    # links inside the scenes directory, and a scenes directory reached through a link
    (scene_copy / SCENE / WEIGHTS).unlink()
    shutil.copy(elsewhere / SCENE / WEIGHTS, scene_copy / "weights.bin")
    (scene_copy / SCENE / WEIGHTS).symlink_to(scene_copy / "weights.bin")
    assert load_scene(scene_copy, SCENE).name == SCENE
    (elsewhere / "via").symlink_to(scene_copy)
    assert load_scene(elsewhere / "via", SCENE).name == SCENE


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


# --- damaged scenes stop `nerfgrad serve`: one line, exit 2 --------------------------------------

def _damage(d: Path, case: str) -> str:
    """Damage the scene ``d`` (one of DAMAGED); the start of the line `nerfgrad serve` then prints."""
    meta, weights = d / SCENE_JSON, d / WEIGHTS
    if case == "truncated safetensors":
        data = weights.read_bytes()
        weights.write_bytes(data[: len(data) // 2])
        return f"{weights}: not a readable safetensors file (Error while deserializing header: incomplete metadata"
    if case == "wrong tensor shapes":
        _rewrite_weights(d, lambda t: t.__setitem__("head.l_ir.bias", torch.zeros(3)))
        return f"{weights}: tensor 'head.l_ir.bias': shape [3] does not match scene.json"
    if case == "pickle instead of safetensors":
        weights.write_bytes(pickle.dumps({k: v.numpy() for k, v in load_file(str(weights)).items()}))
        return f"{weights}: not a readable safetensors file (Error while deserializing header: header too large)"
    if case == "bad JSON":
        meta.write_text(meta.read_text().replace('"units":', '"units"', 1))
        return f"{meta}: not valid JSON (Expecting ':' delimiter: line"
    if case == "huge integer":
        meta.write_text(meta.read_text().replace('"format_version": 1', '"format_version": 1' + "0" * 1_000_000))
        return f"{meta}: field 'format_version': an integer of 1000001 digits (at most 19)"
    if case == "symlink out of the dir":
        out = d.parent.parent / "elsewhere"
        out.mkdir()
        shutil.move(d, out / SCENE)
        d.symlink_to(out / SCENE)
        return f"{d}: a symbolic link out of the scenes directory (to {out / SCENE}): refused"
    raise AssertionError(case)


DAMAGED = ("truncated safetensors", "wrong tensor shapes", "pickle instead of safetensors", "bad JSON", "huge integer",
           "symlink out of the dir")


@pytest.mark.parametrize("case", DAMAGED)
def test_serve_stops_on_a_damaged_scene_with_one_line(case: str, scenes_dir: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    """`nerfgrad serve`'s own code path, in this process: exit 2, one line naming the file and field."""
    shutil.copytree(scenes_dir / SCENE, tmp_path / "scenes" / SCENE)
    says = _damage(tmp_path / "scenes" / SCENE, case)
    rc = cli.main(["serve", "--scenes", str(tmp_path / "scenes"), "--http-port", "0", "--grpc-port", "off"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith(f"nerfgrad serve: {says}"), err


@pytest.mark.e2e
@pytest.mark.slow
def test_serve_process_damaged_scenes_and_skipped_entries(scenes_dir: Path, tmp_path: Path) -> None:
    """The real process: damaged scenes exit 2 with the one line and no traceback; entries that
    are no scene are skipped with a log line, and --follow-symlinks serves a scene that is a
    link out of the scenes directory. The processes start side by side (each imports torch)."""
    cases = ("huge integer", "symlink out of the dir")
    says = {}
    for i, case in enumerate(cases):
        shutil.copytree(scenes_dir / SCENE, tmp_path / f"c{i}" / "scenes" / SCENE)
        says[case] = _damage(tmp_path / f"c{i}" / "scenes" / SCENE, case)
    ok = tmp_path / "ok" / "scenes"
    ok.mkdir(parents=True)
    why = _non_scenes(ok)
    (ok / SCENE).symlink_to(scenes_dir / SCENE)

    def fails(i: int) -> str:
        with pytest.raises(ServerStartError) as e, serve_process(tmp_path / f"c{i}" / "scenes", capture=True):
            pass
        return str(e.value)

    def serves() -> str:
        with serve_process(ok, ["--follow-symlinks", "--grpc-port", "off"], log_level="info", capture=True) as srv:
            assert http_ready(srv.port)
            srv.stop()
            return srv.output()

    with ThreadPoolExecutor(len(cases) + 1) as pool:
        failed = list(pool.map(fails, range(len(cases))))
        log = pool.submit(serves).result(timeout=300)
    for case, out in zip(cases, failed):
        assert "exited with 2" in out and "Traceback" not in out, out
        assert out.strip().splitlines()[-1].startswith(f"nerfgrad serve: {says[case]}"), out
    for name, reason in why.items():
        assert f"skipped {ok / name}: {reason}" in log, log
    assert f"loaded scene {SCENE}" in log and "Traceback" not in log, log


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


def test_version_follows_the_content_and_nothing_else(scene_copy: Path) -> None:
    """The version a client cache keys on: the same files give the same version (a reload, another
    replica); a measurement added to scene.json or a changed weight gives another."""
    from nerfgrad.pipeline.lipschitz import stamp

    first = load_scene(scene_copy, SCENE)
    assert len(first.version) == 16 and load_scene(scene_copy, SCENE).version == first.version
    assert first.distance.lipschitz_bound is None
    record = stamp(scene_copy, SCENE, points=2000)
    stamped = load_scene(scene_copy, SCENE)
    assert stamped.version != first.version
    assert stamped.distance.lipschitz_bound == record["bound"] >= 1.0
    assert record["bound"] >= record["max_gradient_norm"] * record["safety_factor"] - 1e-9
    assert stamped.metadata()["distance"]["lipschitz"] == record
    w = scene_copy / SCENE / WEIGHTS
    tensors = load_file(str(w))
    key = sorted(tensors)[0]
    tensors[key] = tensors[key] + 1e-3
    save_file(tensors, str(w))
    assert load_scene(scene_copy, SCENE).version not in (first.version, stamped.version)


def test_a_bound_too_steep_for_scene_json_is_not_written(scene_copy: Path, monkeypatch, capsys) -> None:
    """The writer never stamps what the loader refuses: a bound above the ceiling leaves the scene
    declaring none (and removes an older one), and the scene still loads."""
    from nerfgrad.pipeline import lipschitz

    lipschitz.stamp(scene_copy, SCENE, points=2000)
    assert load_scene(scene_copy, SCENE).distance.lipschitz_bound is not None
    monkeypatch.setattr(lipschitz, "MAX_LIPSCHITZ", 1.0)  # as if this head were steeper than any scene may declare
    record = lipschitz.stamp(scene_copy, SCENE, points=2000)
    assert record["bound"] > 1.0 and all(row[1] <= 1.0 for row in record["clipped"])
    assert load_scene(scene_copy, SCENE).distance.lipschitz_bound is None
    assert "scene.json declares none" in capsys.readouterr().err


def test_the_secant_check_measures_slopes_where_a_cache_proves(scene_copy: Path, capsys) -> None:
    """`eval-lipschitz --secant TAU`: the steepest slope between two points of min(d, tau) at each
    pair length, through the steepest points sampled. Over the shortest pair laid along a point's
    gradient the slope is that gradient's norm, so the check sees at least most of it; nothing
    is written to scene.json."""
    from nerfgrad.pipeline import lipschitz

    before = (scene_copy / SCENE / "scene.json").read_text()
    scene = load_scene(scene_copy, SCENE)
    tau = 0.9 * scene.radius_range.world[1]
    out = lipschitz.secant(scene, tau, points=2000)
    assert [row[0] for row in out["max_secant_slope"]] == list(lipschitz.SECANT_LENGTHS)
    slopes = [row[1] for row in out["max_secant_slope"]]
    assert all(0.0 <= v < 100.0 for v in slopes)
    assert slopes[0] >= 0.75 * out["steepest_gradient_norm"] > 0.0
    assert cli.main(["eval-lipschitz", SCENE, "--scenes", str(scene_copy), "--points", "500", "--secant", str(tau)]) == 0
    assert json.loads(capsys.readouterr().out)["secant"]["tau"] == round(tau, 6)
    assert (scene_copy / SCENE / "scene.json").read_text() == before
    with pytest.raises(SystemExit) as e:
        cli.main(["eval-lipschitz", SCENE, "--scenes", str(scene_copy), "--secant", "-1"])
    assert e.value.code == 2
