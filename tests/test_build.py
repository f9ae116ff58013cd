"""`nerfgrad build`: a tiny scene (boxes and spheres on a floor, 16 views at 32x32, rendered here by
tools.synth) from images to a served scene at tiny settings, interrupted and resumed on the way;
bad data that leaves the scenes dir as it was; and --budget-min turning a measured step time into
NeRF steps."""

from __future__ import annotations

import json
import math
from pathlib import Path

import httpx
import pytest
from test_nerf import _snapshot, make_ball_dataset

from nerfgrad.serving.batching import BatchConfig
from nerfgrad.pipeline.bake import BAKE_FILE, BakedDensity
from nerfgrad.commands.build import main_build
from nerfgrad.pipeline.build import LEDGER, PROBE_STEPS
from nerfgrad.pipeline.stages import OBSERVED_FILE, THRESHOLD_FILE, load_observed
from tools.testing import LiveServer
from tools.synth.environments import Environment
from tools.synth.primitives import Box, Sphere
from tools.synth.render import write_dataset

#: the end-to-end build's scene: a floor, two boxes and two spheres (world units)
BLOCKS = Environment("blocks", (Box("floor", (0.5, 0.45, 0.4), (-1.0, -1.0, -0.8), (1.0, 1.0, -0.7)),
                                Box("crate", (0.7, 0.3, 0.2), (-0.6, -0.5, -0.7), (-0.1, 0.0, -0.2)),
                                Box("pillar", (0.3, 0.4, 0.7), (0.3, 0.3, -0.7), (0.5, 0.5, 0.4)),
                                Sphere("ball", (0.9, 0.8, 0.2), (0.3, -0.4, -0.4), 0.3),
                                Sphere("lamp", (0.2, 0.7, 0.4), (-0.4, 0.5, 0.3), 0.2)), (0.0, 0.0, -0.2), 0)

#: tiny settings: every stage runs, each in a second or two on one core
TINY = ["--quick", "--steps", "30", "--density-res", "24", "--feature-res", "8", "--resolution", "32", "--batch-rays", "256", "--width", "32", "--samples", "32",
        "--grid-res", "32", "--eval-views", "4", "--bake-res", "48", "--head-epochs", "3", "--planning-pairs", "4",
        "--table-res", "12",
        "--threads", "1"]


def _build(tmp: Path, *extra: str, name: str = "ball") -> int:
    return main_build([name, "--data", str(tmp / "data"), "--out", str(tmp / "scenes"), "--report",
                       str(tmp / "reports"), "--work", str(tmp / "work"), *TINY, *extra])


@pytest.mark.slow
@pytest.mark.e2e
def test_build_interrupted_resumed_then_served_and_queried(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a few boxes and spheres on a floor, rendered here by tools.synth: 16 views at 32x32
    write_dataset(BLOCKS, tmp_path / "data", size=32, views={"train": 16, "val": 2, "test": 4}, progress=False)
    old = tmp_path / "scenes" / "blocks"
    old.mkdir(parents=True)
    (old / "old-scene.txt").write_text("an earlier build")  # replaced only when the new scene is complete
    # an interruption after the NeRF: the scenes dir as it was, the ledger holds what finished
    with pytest.raises(SystemExit) as e:
        _build(tmp_path, "--stop-after", "nerf eval", name="blocks")
    assert e.value.code == 0
    assert sorted(p.name for p in old.iterdir()) == ["old-scene.txt"] and not (tmp_path / "reports").exists()
    done = json.loads((tmp_path / "work" / LEDGER).read_text())["stages"]
    assert list(done) == ["data", "budget", "nerf", "nerf eval"]
    nerf_key = done["nerf"]["key"]
    capsys.readouterr()

    assert _build(tmp_path, "--resume", name="blocks") == 0
    out = capsys.readouterr()
    text = out.out + out.err
    for s in ("data", "budget", "nerf", "nerf eval"):
        assert f"stage {s}: done in an earlier run" in text
    assert "stage bake ..." in text and "resumed: skipped data, budget, nerf, nerf eval (" in text
    ledger = json.loads((tmp_path / "work" / LEDGER).read_text())["stages"]
    assert ledger["nerf"]["key"] == nerf_key and "scene.json" in ledger and "report" in ledger
    for word in ("time per stage", "test PSNR", "held-out accuracy", "distance MAE", "gradient cosine"):
        assert word in out.out
    report = (tmp_path / "reports" / "blocks.md").read_text()
    assert "test PSNR" in report and "| nerf |" in report
    # the accelerated path is built with the scene: method "table" and the box query work at once
    assert "table" in ledger and "| distance table (method 'table'): nodes per axis, margin" in report
    from nerfgrad.scene import load_scene

    tabled = load_scene(tmp_path / "scenes", "blocks")
    assert tabled.table is not None and tabled.table.resolution == 12
    assert tabled.distance.table["false_free_vs_head"] <= 0.005  # measured on its second held-out set
    scenes = tmp_path / "scenes"
    assert sorted(p.name for p in scenes.iterdir()) == ["blocks"]  # no staging dir left behind
    assert (old / "scene.json").is_file() and not (old / "old-scene.txt").exists()

    # --unseen occupied (the default): the cells no training camera saw were counted as occupied
    baked = BakedDensity.load(tmp_path / "work" / "bake" / BAKE_FILE)
    th = json.loads((tmp_path / "work" / "bake" / THRESHOLD_FILE).read_text())
    seen = load_observed(tmp_path / "work" / "bake" / OBSERVED_FILE, baked.res)
    occ = baked.occupancy(float(th["chosen"]))
    assert not (seen & occ).any() and 0 < seen.sum() < (~occ).sum()  # some free cells seen, not all

    with LiveServer(scenes, batch=BatchConfig(threads=1, max_wait_us=0)) as srv:
        r = httpx.post(f"{srv.http_url}/scenes/blocks/gradient", json={"points": [[0.0, 0.0, 0.9], [1.0, -0.5, 0.2]]},
                       timeout=30)
    assert r.status_code == 200, r.text
    body = r.json()
    nums = [v for g in body["gradient"] for v in g] + [v for k, vs in body.items() if k != "gradient"
                                                        and isinstance(vs, list) for v in vs if isinstance(v, float)]
    assert len(body["gradient"]) == 2 and all(math.isfinite(v) for v in nums)


def test_bad_data_exits_2_naming_the_file_and_leaves_the_scenes_dir(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "transforms_train.json").write_text('{"camera_angle_x": 0.7, "frames": [')
    scenes = tmp_path / "scenes"
    (scenes / "ball").mkdir(parents=True)
    (scenes / "ball" / "scene.json").write_text("{}")  # an existing scene of that name stays as it was
    before = _snapshot(scenes)
    with pytest.raises(SystemExit) as e:
        _build(tmp_path)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "nerfgrad build: " in err and "transforms_train.json: not valid JSON" in err and "Traceback" not in err
    assert _snapshot(scenes) == before and sorted(p.name for p in scenes.iterdir()) == ["ball"]
    assert not (tmp_path / "work").exists() and not (tmp_path / "reports").exists()


@pytest.mark.slow
def test_budget_turns_a_measured_step_time_into_nerf_steps(tmp_path: Path) -> None:
    make_ball_dataset(tmp_path / "data", n_views=16, size=32)
    with pytest.raises(SystemExit):
        _build(tmp_path, "--budget-min", "0.01", "--stop-after", "budget")
    rec = json.loads((tmp_path / "work" / LEDGER).read_text())["stages"]["budget"]["result"]
    # 60% of 0.6 s fits only a few steps at this per-step time, never fewer than the probe's, never more than --steps
    assert PROBE_STEPS <= rec["steps"] <= 30 and rec["per_step_s"] > 0 and "fit 60% of 0.01 min" in rec["rule"]
    assert not (tmp_path / "work" / "nerf-probe").exists()


@pytest.mark.slow
def test_a_study_build_on_a_grid_nerf_reports_why_there_is_no_attachment_study(tmp_path: Path) -> None:
    """--study runs the research extras; on a grid NeRF the attachment study and the random-trunk
    control measure trained layers it does not have: the report says so instead of failing."""
    make_ball_dataset(tmp_path / "data", n_views=16, size=32)
    assert _build(tmp_path, "--study") == 0
    report = (tmp_path / "reports" / "ball.md").read_text()
    section = report.split("## 3. Attachment study")[1].split("## 4.")[0]
    assert "Not run: the head's trunk is a seeded random layer of the vanilla NeRF's shape" in section
    scene = json.loads((tmp_path / "scenes" / "ball" / "scene.json").read_text())
    assert "random" in scene["provenance"]["trunk"]["source"] and scene["trunk"]["k"] == 1


@pytest.mark.parametrize("flag", [("--near", "-0.1"), ("--near", "nan"), ("--density-res-start", "2"),
                                  ("--init", "stereo", "--model", "mlp"), ("--head-slope-penalty", "-1"),
                                  ("--head-slope-penalty", "nan")])
def test_an_out_of_range_nerf_flag_exits_2_before_anything_is_written(tmp_path: Path, flag: tuple[str, ...],
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    make_ball_dataset(tmp_path / "data", n_views=4, size=16)
    with pytest.raises(SystemExit) as e:
        _build(tmp_path, *flag)
    assert e.value.code == 2 and flag[0] in capsys.readouterr().err
    assert not (tmp_path / "work").exists() and not (tmp_path / "scenes").exists()
