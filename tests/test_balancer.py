"""Three `nerfgrad serve` replicas behind nginx (deploy/nginx), all on loopback.

What a user who outgrows one process relies on: the balancer spreads requests over the
replicas, its answers are bit-identical to a lone replica's, a replica drained under load loses
no unary call and every Plan stream resumes on another replica, and a scene swapped under load
gives no failed or mixed-version answer. Skips where nginx is not installed (.ci/run installs
Debian's). The drills are tools.drills', run small here; bench/scale_out.py runs them at
the issue's size.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from conftest import SCENE

from tools import drills
from tools.testing import Balancer, ServerProcess, cluster, find_nginx
from nerfgrad_client import Client, GrpcClient

pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(find_nginx() is None, reason="nginx is not installed (Debian: apt-get install nginx; "
                                                                ".ci/run installs it)")]

START, GOAL = [-1.2, -1.2, -1.2], [1.2, 1.2, 1.2]
POINTS = np.random.default_rng(0).uniform(-1.4, 1.4, (64, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def three(scenes_dir: Path) -> Iterator[tuple[list[ServerProcess], Balancer]]:
    with cluster(scenes_dir, grace_s=5) as c:
        yield c


def test_requests_spread_over_the_replicas_and_answers_match_a_lone_replica(three) -> None:  # noqa: ANN001
    replicas, lb = three
    before = [drills.requests_served(r.http_url, "rest", drills.ESDF_ENDPOINT) for r in replicas]
    grpc_before = [drills.requests_served(r.http_url, "grpc", "Gradient") for r in replicas]
    with Client(replicas[0].http_url) as lone, Client(lb.http_url) as rest, GrpcClient(lb.grpc_target) as g:
        want_d = lone.esdf(SCENE, POINTS)
        want_dg = lone.gradient(SCENE, POINTS)
        for _ in range(12):
            np.testing.assert_array_equal(rest.esdf(SCENE, POINTS), want_d)  # bit for bit, whichever replica
            got = g.gradient(SCENE, POINTS)
            np.testing.assert_array_equal(got.distance, want_dg.distance)
            np.testing.assert_array_equal(got.gradient, want_dg.gradient)
    shares = [drills.requests_served(r.http_url, "rest", drills.ESDF_ENDPOINT) - b for r, b in zip(replicas, before)]
    grpc_shares = [drills.requests_served(r.http_url, "grpc", "Gradient") - b for r, b in zip(replicas, grpc_before)]
    assert sum(shares) == 12 + 1 and all(s >= 1 for s in shares), shares  # REST: round robin per request
    # gRPC: one HTTP/2 connection from the client, each call a stream nginx balances on its own
    assert sum(grpc_shares) == 12 and all(s >= 1 for s in grpc_shares), grpc_shares


def test_a_replica_drained_under_load_loses_no_unary_call_and_streams_resume(scenes_dir: Path) -> None:
    with cluster(scenes_dir, grace_s=5) as (replicas, lb):
        r = drills.drain(lb, replicas[1], SCENE, POINTS[:4], START, GOAL, rest_clients=3, streams=4,
                         before_s=3.0, after_s=3.0)
        survivors = [drills.requests_served(x.http_url, "rest", drills.ESDF_ENDPOINT) for x in (replicas[0], replicas[2])]
    assert r.victim_exit == 0, r  # the drained replica exited cleanly
    assert r.unary_calls > 50 and r.unary_failed == 0, r.errors[:5]
    assert r.streams_failed == 0, r.errors[:5]
    assert r.stream_steps > 100
    # the streams on the drained replica (with 4 streams round-robin over 3, at least one) moved
    assert r.streams_reconnected >= 1 and r.reconnects >= r.streams_reconnected, r
    assert 0 < r.longest_stream_gap_s < 10.0
    assert all(s > 0 for s in survivors)


def test_a_scene_swapped_under_load_gives_no_failed_or_mixed_answer(scenes_dir: Path, tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    shutil.copytree(scenes_dir / SCENE, scenes / SCENE)
    with cluster(scenes, 2, poll_s=0.2, grace_s=5) as (replicas, lb):
        r = drills.swap(lb, replicas, scenes, SCENE, POINTS[:8], clients=4, swaps=2)
    assert r.swaps == 2 and r.failed == 0 and r.mixed == 0, r.errors[:5]
    assert len(r.by_version) == 2 and all(n > 5 for n in r.by_version.values()), r.by_version  # both were served
    assert r.readyz_not_200 == 0
