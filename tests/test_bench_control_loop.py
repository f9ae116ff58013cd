"""bench.control_loop runs in its --quick form (CI checks that it runs, not its numbers)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bench.control_loop import main
from nerfgrad.engine import Engine
from nerfgrad.scene import default_scenes_dir, load_scene


@pytest.mark.slow
def test_the_control_loop_bench_runs_and_reports_every_ratio(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "control.json"
    assert main(["--quick", "--scenes", str(default_scenes_dir()), "--scene", "lego", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    # on wherever this CPU's MKL sums as the kernel does; the bench reports which (the engine's self-check)
    assert report["engine"]["kernel_on"] is (Engine(load_scene(default_scenes_dir(), "lego"))._compiled is not None)
    keys = {f"rest_p50_{k}" for k in ("kernel", "torch")}
    keys |= {f"plan_{g}_{k}_{m}" for g in ("grid", "none") for k in ("kernel", "torch") for m in ("steps", "p99")}
    assert keys <= set(report["ratios"]) and all(math.isfinite(v) and v > 0 for v in report["ratios"].values())
    assert "| REST single-point gradient p50" in capsys.readouterr().out
    # each Plan configuration is judged against the echo floor timed in the same alternated rounds
    for g in ("grid", "none"):
        for k in ("kernel", "torch"):
            plan, floor = report[f"plan_{g}_{k}"], report[f"grpc_floor_{g}_{k}"]
            assert plan["rounds"] == floor["rounds"] == 2 and plan["n"] == floor["n"] == 30
            assert report["ratios"][f"plan_{g}_{k}_p99"] == pytest.approx(plan["p99_ms"] / floor["p99_ms"])
