"""bench.ompl_cache's account of its requests: the motions the cache asked about, by how near the
server's obstacles they pass, against an exact field (a sphere) whose answer a test knows.
Skips with a reason where the ompl wheel is missing (the bench imports nerfgrad_client.ompl)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ompl") is None,
                                reason="the ompl wheel is not installed (pip install 'nerfgrad-client[ompl]')")


class Sphere:
    """The exact distance to a unit sphere at the origin, asked as a client asks the server."""

    def esdf(self, scene: str, points, method: str | None = None) -> np.ndarray:
        return np.linalg.norm(np.asarray(points, dtype=np.float64), axis=1) - 1.0


def test_asked_motions_are_measured_by_how_near_they_pass() -> None:
    from bench.ompl_cache import Record, asked_motions

    rec = Record(checked_motions=10)
    rec.asked = [((-2.0, 0.0, 0.0), (2.0, 0.0, 0.0)),     # through the sphere: least distance -1
                 ((-2.0, 1.08, 0.0), (2.0, 1.08, 0.0)),   # passes 0.08 from it
                 ((-2.0, 1.3, 0.0), (2.0, 1.3, 0.0))]     # passes 0.3 from it
    q = asked_motions(Sphere(), "s", rec, margin=0.05, spacing=0.005, lipschitz=2.0)  # type: ignore[arg-type]
    assert q["motions"] == 3 and q["of"] == 10
    assert q["share_blocked"] == pytest.approx(1 / 3, abs=1e-3)
    assert q["share_within_2_margins"] == pytest.approx(2 / 3, abs=1e-3)
    p5, p50, p95 = q["least_distance_p5_p50_p95"]
    assert p50 == pytest.approx(0.08, abs=1e-4) and p5 < 0 < p95 <= 0.3 + 1e-4
    assert q["proof_radius_at_p50"] == pytest.approx((0.08 - 0.05) / 2.0, abs=1e-4)
    assert asked_motions(Sphere(), "s", Record(checked_motions=4), 0.05, 0.005, 2.0) == {"motions": 0, "of": 4}  # type: ignore[arg-type]


def test_where_the_time_goes_splits_waits_validators_and_the_planner() -> None:
    """The report's account of a mode's wall time: waiting on the server, and outside the
    validators (the planner's own work), with the clearance costs priced per check."""
    from bench.ompl_cache import _planner_part, _waits

    plans = [{"wall_s": 2.0, "request_s": 0.5, "validator_s": 0.8, "requests": 100, "points_asked": 3200,
              "states": 10, "motions": 990, "costs": 60_000},
             {"wall_s": 2.0, "request_s": 0.3, "validator_s": 1.2, "requests": 60, "points_asked": 1920,
              "states": 0, "motions": 1000, "costs": 100_000}]
    w = _waits(plans)
    assert w["server_share"] == pytest.approx(0.2) and w["ms_per_request"] == pytest.approx(5.0)
    assert w["points_per_request"] == pytest.approx(32.0)
    assert w["planner_share"] == pytest.approx(0.5) and w["costs_per_check"] == pytest.approx(80.0)
    assert _planner_part(w) == ", and spends 50% outside the validators, 80.0 clearance costs a check"
    old = [{k: v for k, v in p.items() if k not in ("validator_s", "costs", "request_s")} for p in plans]
    assert _waits(old) == {"server_share": None, "ms_per_request": None, "points_per_request": None,
                           "planner_share": None, "costs_per_check": None}  # reports made before these figures
    assert _planner_part(_waits(old)) == ""
