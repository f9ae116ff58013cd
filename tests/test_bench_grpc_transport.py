"""bench.grpc_transport runs in its --quick form (CI checks that it runs, not its numbers): every
floor of bench.echo answers in lock step, and the Plan split reads the server's metrics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bench.echo import FLOORS
from bench.grpc_transport import main
from nerfgrad.scene import default_scenes_dir


@pytest.mark.slow
def test_the_transport_bench_runs_every_floor_and_splits_a_plan_step(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "transport.json"
    assert main(["--quick", "--scenes", str(default_scenes_dir()), "--scene", "lego", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert list(report["floors"]) == [f.name for f in FLOORS]
    for name, f in report["floors"].items():
        assert f["n"] > 0 and all(math.isfinite(f[k]) and f[k] > 0 for k in ("steps_per_s", "p50_ms", "p99_ms")), name
        assert math.isfinite(f["x_aio"]) and math.isfinite(f["x_aio_serve"]), name
    for guide in ("grid", "none"):
        p = report["plan"][guide]
        # every timed step was one handler tick with one engine call; the split adds up
        assert p["ticks"] == 10 and p["engine_calls_per_step"] == 1.0, guide
        assert 0 < p["engine_ms"] <= p["handler_ms"] < p["step_ms"], guide
        assert p["outside_ms"] == pytest.approx(p["step_ms"] - p["handler_ms"]), guide
    assert isinstance(report["stamp"]["machine"]["avx512"], (bool, type(None)))
    printed = capsys.readouterr().out
    assert "| `plan-zero-work` |" in printed and "| in the server's handler (nerfgrad_plan_tick_seconds) |" in printed
