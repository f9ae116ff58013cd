"""bench.control_loop runs in its --quick form (CI checks that it runs, not its numbers)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bench.control_loop import main
from nerfgrad.scene import default_scenes_dir


@pytest.mark.slow
def test_the_control_loop_bench_runs_and_reports_every_ratio(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "control.json"
    assert main(["--quick", "--scenes", str(default_scenes_dir()), "--scene", "lego", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["engine"]["kernel_on"] is True
    keys = {f"rest_p50_{k}" for k in ("kernel", "torch")}
    keys |= {f"plan_{g}_{k}_{m}" for g in ("grid", "none") for k in ("kernel", "torch") for m in ("steps", "p99")}
    assert keys <= set(report["ratios"]) and all(math.isfinite(v) and v > 0 for v in report["ratios"].values())
    assert "| REST single-point gradient p50" in capsys.readouterr().out
