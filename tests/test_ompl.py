"""OMPL through the DistanceCache against a real server (issue 21): the example plans with RRT*
and PRM at small settings, and every state and motion the cache called free is asked of the
server again, directly, point by point. Skips with a reason where the ompl wheel is missing."""

from __future__ import annotations

import importlib.util
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import SCENE

from nerfgrad.pipeline.lipschitz import stamp
from tools.testing import LiveServer
from nerfgrad_client import DistanceCache, GrpcClient

pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(importlib.util.find_spec("ompl") is None,
                                 reason="the ompl wheel is not installed (pip install 'nerfgrad-client[ompl]')")]

EXAMPLE = Path(__file__).resolve().parents[1] / "clients" / "python" / "examples" / "ompl_planning.py"
MARGIN = 0.02


@pytest.fixture(scope="module")
def server(scenes_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    """The test scene with its Lipschitz bound measured, served for real (REST and gRPC)."""
    import shutil

    d = tmp_path_factory.mktemp("ompl-scenes")
    shutil.copytree(scenes_dir / SCENE, d / SCENE)
    stamp(d, SCENE, points=20_000)
    with LiveServer(d) as srv:
        yield srv


def test_example_plans_with_rrtstar_and_prm(server, capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    picture = tmp_path / "paths.png"
    argv = ["ompl_planning.py", "--target", server.grpc_target, "--scene", SCENE, "--seconds", "60", "--first-solution",
            "--prefetch", "12", "--refine", "0", "--start", "-1.2", "-1.2", "-1.2", "--goal", "1.2", "1.2", "1.2",
            "--picture", str(picture)]
    old = sys.argv
    sys.argv = argv
    try:
        with pytest.raises(SystemExit) as e:
            runpy.run_path(str(EXAMPLE), run_name="__main__")
    finally:
        sys.argv = old
    out = capsys.readouterr().out
    assert e.value.code == 0, out
    for planner in ("rrtstar", "prm"):
        (line,) = [ln for ln in out.splitlines() if ln.startswith(planner + ":")]
        assert "checks/s" in line and "min clearance" in line, line
        served = float(line.split("min clearance ")[1].split(" ")[0])
        assert served > MARGIN, line  # the path keeps the margin by the server's own distance
    assert picture.stat().st_size > 10_000


def test_every_free_answer_holds_by_the_server(server) -> None:
    """States and motions the cache calls free, asked again of the server point by point: none is
    occupied by its own distance (the Lipschitz bound of the scene, measured, is what makes it so)."""
    from nerfgrad_client.ompl import problem

    client = GrpcClient(server.grpc_target)
    cache = DistanceCache(client, SCENE)
    assert cache.lipschitz >= 1.0
    cache.prefetch(n=12)
    p = problem(cache, MARGIN, seed=None)
    p.solve([-1.2, -1.2, -1.2], [1.2, 1.2, 1.2], planner="rrtstar", seconds=0.3)
    assert p.counters.motions > 0  # the planner's questions went through the cache
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.5, 1.5, (3000, 3))
    free = cache.is_free(pts, MARGIN)
    assert not (free & (client.esdf(SCENE, pts) <= MARGIN)).any()
    a, b = rng.uniform(-1.5, 1.5, (300, 3)), rng.uniform(-1.5, 1.5, (300, 3))
    ok = cache.motion_free(a, b, MARGIN)
    assert ok.any() and not ok.all()
    for x, y in zip(a[ok], b[ok]):
        seg = x + np.linspace(0.0, 1.0, 2000)[:, None] * (y - x)
        assert (client.esdf(SCENE, seg) > MARGIN).all()
    assert cache.stats.decided > 0 and cache.stats.requests > 0


def test_counters_count_the_clearance_costs_the_planner_prices(server) -> None:
    """Counters.costs is what RRT* priced through the Python clearance objective (what the bench's
    'outside the validators' share is made of); a planner without that objective prices none."""
    from nerfgrad_client.ompl import problem

    cache = DistanceCache(GrpcClient(server.grpc_target), SCENE)
    cache.prefetch(n=12)
    start, goal = [-1.2, -1.2, -1.2], [1.2, 1.2, 1.2]
    priced = problem(cache, MARGIN, clearance_weight=0.5, seed=None)
    priced.solve(start, goal, planner="rrtstar", seconds=0.3, rewire_factor=0.5)
    assert priced.counters.motions > 0 and priced.counters.costs > 0
    for planner, weight in (("rrtstar", 0.0), ("prm", 0.5)):  # path length only: a C++ objective
        p = problem(cache, MARGIN, clearance_weight=weight, seed=None)
        p.solve(start, goal, planner=planner, seconds=0.2)
        assert p.counters.checks > 0 and p.counters.costs == 0, planner
    for bad, planner in ((0.0, "rrtstar"), (-1.0, "rrtstar"), (float("nan"), "rrtstar"), (-1.0, "prm")):
        with pytest.raises(ValueError, match="rewire_factor"):  # refused before planning, whatever the planner
            priced.solve(start, goal, planner=planner, seconds=0.1, rewire_factor=bad)
