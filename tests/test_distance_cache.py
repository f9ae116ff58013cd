"""The client-side distance cache (issue 21): its Lipschitz rule against an exact synthetic field,
motions that graze an obstacle between their ends, the version rule, its memory bound, threads,
and against a real server every state and motion it calls free checked point by point.

The synthetic field is a distance function answered through the same interface a client has
(``scene`` and ``esdf_versioned``): the cache's logic is what is under test, and an exact field
is what lets a test know the right answer everywhere. The end-to-end test uses a served scene."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from nerfgrad_client import AsyncDistanceCache, DistanceCache, InvalidArgumentError, SceneInfo, VersionedDistance

MARGIN = 0.02


class SphereField:
    """Exact distance to a few spheres (1-Lipschitz), with a version that a test can change."""

    def __init__(self, centres, radii, version: str = "v1", lipschitz: float | None = 1.0) -> None:
        self.set(centres, radii, version)
        self.lipschitz = lipschitz
        self.requests = 0
        self.points = 0

    def set(self, centres, radii, version: str) -> None:
        self.centres, self.radii, self.version = np.asarray(centres, float), np.asarray(radii, float), version

    def distance(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float).reshape(-1, 3)
        return (np.linalg.norm(p[:, None] - self.centres[None], axis=2) - self.radii[None]).min(axis=1)

    def scene(self, name: str) -> SceneInfo:
        return SceneInfo(name=name, units="m", bounds_min=np.full(3, -1.0), bounds_max=np.full(3, 1.0),
                         radius_range=(0.005, 0.5), distance_method="bisection", max_points=5000,
                         version=self.version, lipschitz=self.lipschitz)

    def esdf_versioned(self, scene: str, points) -> VersionedDistance:
        self.requests += 1
        self.points += len(points)
        return VersionedDistance(self.distance(points).astype(np.float32), self.version)


class AsyncSphereField(SphereField):
    async def scene(self, name: str) -> SceneInfo:  # type: ignore[override]
        return SphereField.scene(self, name)

    async def esdf_versioned(self, scene: str, points) -> VersionedDistance:  # type: ignore[override]
        return SphereField.esdf_versioned(self, scene, points)


def _field() -> SphereField:
    return SphereField([[0.0, 0.0, 0.0], [0.5, 0.5, -0.3]], [0.2, 0.15])


def test_states_match_the_server_exactly_and_repeat_for_free() -> None:
    f = _field()
    cache = DistanceCache(f, "s", grid=48)  # type: ignore[arg-type]
    cache.prefetch(n=24)
    pts = np.random.default_rng(0).uniform(-1, 1, (3000, 3))
    got = cache.is_free(pts, MARGIN)
    assert np.array_equal(got, f.distance(pts) > MARGIN)  # decided by bound or asked: the same answer
    assert cache.stats.decided > 0.8 * len(pts)
    before = f.requests
    assert np.array_equal(cache.is_free(pts, MARGIN), got) and f.requests == before  # all held now
    lb = cache.clearance_lower_bound(pts)
    assert (lb <= f.distance(pts) + 1e-6).all()  # a lower bound, everywhere
    exact = cache.clearance_lower_bound(pts[:5], ask_below=np.inf)
    assert np.allclose(exact, f.distance(pts[:5]), atol=1e-6)
    assert cache.is_free(np.zeros(3), MARGIN) is False and cache.is_free([0.9, 0.9, 0.9], 0.0) is True


class SlowField(SphereField):
    """The sphere field, answering after a known wait: what request_seconds must account for."""

    WAIT = 0.02

    def esdf_versioned(self, scene: str, points) -> VersionedDistance:
        time.sleep(self.WAIT)
        return SphereField.esdf_versioned(self, scene, points)


def test_request_seconds_counts_the_waits_on_the_server_and_nothing_decided_locally() -> None:
    f = SlowField([[0.0, 0.0, 0.0]], [0.2])
    cache = DistanceCache(f, "s", grid=32)  # type: ignore[arg-type]
    assert cache.stats.request_seconds == 0.0
    cache.is_free(np.array([[0.5, 0.5, 0.5], [-0.6, 0.1, 0.0]]), MARGIN)
    assert f.requests == 1 and SlowField.WAIT <= cache.stats.request_seconds < SlowField.WAIT + 0.5
    held = cache.stats.request_seconds
    cache.is_free(np.array([[0.5, 0.5, 0.5]]), MARGIN)  # proven by the answer held: no request, no wait
    assert f.requests == 1 and cache.stats.request_seconds == held


def test_a_motion_that_grazes_an_obstacle_between_its_ends_is_refused() -> None:
    f = _field()
    cache = DistanceCache(f, "s")  # type: ignore[arg-type]
    cache.prefetch(n=16)
    a, b = np.array([-0.9, 0.0, 0.19]), np.array([0.9, 0.0, 0.19])  # ends far away, the middle 0.01 deep
    assert cache.is_free(a, MARGIN) and cache.is_free(b, MARGIN)
    assert cache.motion_free(a, b, MARGIN) is False
    # just above the margin: free, and proven (every point of it checked here)
    a2, b2 = np.array([-0.9, 0.0, 0.25]), np.array([0.9, 0.0, 0.25])
    assert cache.motion_free(a2, b2, MARGIN) is True
    seg = a2 + np.linspace(0, 1, 20001)[:, None] * (b2 - a2)
    assert (f.distance(seg) > MARGIN).all()
    # many random motions: never free where a dense check finds an occupied point
    rng = np.random.default_rng(1)
    s, e = rng.uniform(-1, 1, (400, 3)), rng.uniform(-1, 1, (400, 3))
    free = cache.motion_free(s, e, MARGIN)
    for ok, x, y in zip(free, s, e):
        if ok:
            assert (f.distance(x + np.linspace(0, 1, 4001)[:, None] * (y - x)) > MARGIN).all()
    assert 0 < free.sum() < len(free)


def test_the_lipschitz_bound_is_the_scenes_and_steeper_fields_need_it() -> None:
    """A field twice as steep as a distance: with the scene's bound 2 the cache stays right; told
    1, it would call occupied points free, which is why the bound is the scene's, measured."""
    class Steep(SphereField):
        def distance(self, p):
            return 2.0 * SphereField.distance(self, p)

    f = Steep([[0.0, 0.0, 0.0]], [0.3], lipschitz=2.0)
    cache = DistanceCache(f, "s")  # type: ignore[arg-type]
    assert cache.lipschitz == 2.0
    cache.prefetch(n=20)
    pts = np.random.default_rng(2).uniform(-1, 1, (2000, 3))
    assert np.array_equal(cache.is_free(pts, MARGIN), f.distance(pts) > MARGIN)
    wrong = DistanceCache(f, "s", lipschitz=1.0)  # type: ignore[arg-type]
    wrong.prefetch(n=20)
    assert (wrong.is_free(pts, MARGIN) & ~(f.distance(pts) > MARGIN)).any()
    with pytest.raises(InvalidArgumentError, match="declares no Lipschitz bound"):
        DistanceCache(SphereField([[0, 0, 0]], [0.1], lipschitz=None), "s")  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="lipschitz must be"):
        DistanceCache(_field(), "s", lipschitz=0.5)  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="margin"):
        DistanceCache(_field(), "s").is_free(np.zeros(3), float("nan"))  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="shape"):
        DistanceCache(_field(), "s").is_free(np.zeros((2, 2)), MARGIN)  # type: ignore[arg-type]


def test_a_new_scene_version_empties_the_cache() -> None:
    f = _field()
    cache = DistanceCache(f, "s")  # type: ignore[arg-type]
    cache.prefetch(n=16)
    far = np.array([0.8, -0.8, 0.8])
    assert cache.is_free(far, MARGIN) and cache.entries > 0
    f.set([[0.8, -0.8, 0.8]], [0.1], "v2")  # an obstacle where there was none
    assert cache.sync() is True and cache.entries == 0 and cache.version == "v2"
    assert cache.is_free(far, MARGIN) is False
    # a version seen in an answer, not by sync: the call is redone against the new answers alone
    f.set([[0.0, 0.0, 0.0]], [0.2], "v3")
    near = np.array([0.6, -0.8, 0.8])  # undecided under v2 (0.2 from its obstacle), so it is asked
    assert cache.is_free(near, MARGIN) is True
    assert cache.version == "v3" and cache.stats.clears == 2 and cache.entries == 1


def test_memory_is_bounded() -> None:
    f = _field()
    cache = DistanceCache(f, "s", max_entries=500)  # type: ignore[arg-type]
    rng = np.random.default_rng(3)
    for _ in range(20):
        pts = rng.uniform(-1, 1, (300, 3))
        assert np.array_equal(cache.is_free(pts, MARGIN), f.distance(pts) > MARGIN)
        assert cache.entries <= 500


def test_one_answer_set_larger_than_the_bound_is_held_in_part_and_still_proves() -> None:
    """A prefetch of more points than max_entries holds an even subset (the bound holds), and
    the grid still proves from all of them; answers of a later, small call keep older ones."""
    f = _field()
    cache = DistanceCache(f, "s", max_entries=500)  # type: ignore[arg-type]
    asked = cache.prefetch(n=24)  # 13,824 points in one call (max_points 5000: three requests)
    assert asked == 24 ** 3 and cache.entries == 250  # one insert (the requests are joined): an even half
    rng = np.random.default_rng(5)
    far = rng.uniform(-1, 1, (2000, 3))
    far = far[f.distance(far) > 0.3][:50]
    before = f.requests
    assert cache.is_free(far, MARGIN).all() and f.requests == before  # proven without a request
    pts = rng.uniform(-1, 1, (100, 3))
    assert np.array_equal(cache.is_free(pts, MARGIN), f.distance(pts) > MARGIN)
    assert 250 < cache.entries <= 500


def test_threads_share_one_cache() -> None:
    f = _field()
    cache = DistanceCache(f, "s")  # type: ignore[arg-type]
    rng = np.random.default_rng(4)
    batches = [rng.uniform(-1, 1, (200, 3)) for _ in range(16)]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda p: cache.is_free(p, MARGIN), batches))
    for p, g in zip(batches, got):
        assert np.array_equal(g, f.distance(p) > MARGIN)
    assert threading.active_count() >= 1


def test_async_twin() -> None:
    async def go() -> None:
        f = AsyncSphereField([[0.0, 0.0, 0.0]], [0.2])
        cache = await AsyncDistanceCache.create(f, "s")  # type: ignore[arg-type]
        await cache.prefetch(n=12)
        pts = np.random.default_rng(5).uniform(-1, 1, (500, 3))
        assert np.array_equal(await cache.is_free(pts, MARGIN), f.distance(pts) > MARGIN)
        assert await cache.motion_free([-0.9, 0, 0.19], [0.9, 0, 0.19], MARGIN) is False
        assert await cache.motion_free([-0.9, 0, 0.3], [0.9, 0, 0.3], MARGIN) is True
        f.set([[0.0, 0.0, 0.0]], [0.5], "v2")
        assert await cache.sync() is True
    asyncio.run(go())


def test_answers_are_clipped_where_the_field_is_steep() -> None:
    """A field of slope 1 below 0.3 and 3 above (a learned distance is steepest near its top): the
    scene's table says min(d, 0.3) has bound 1, so the cache clips there and proves with 1, and is
    still exactly right; margins at or above the clip are always asked."""
    class Kinked(SphereField):
        def distance(self, p):
            d = SphereField.distance(self, p)
            return np.where(d < 0.3, d, np.minimum(0.3 + 3.0 * (d - 0.3), 0.5))

        def scene(self, name):
            info = SphereField.scene(self, name)
            return SceneInfo(**{**info.__dict__, "metadata": {"distance": {"lipschitz": {
                "bound": 3.0, "clipped": [[0.3, 1.0], [0.5, 3.0]]}}}})

    f = Kinked([[0.0, 0.0, 0.0]], [0.2], lipschitz=3.0)
    cache = DistanceCache(f, "s")  # type: ignore[arg-type]
    assert (cache.clip, cache.lipschitz) == (0.3, 1.0)
    cache.prefetch(n=20)
    pts = np.random.default_rng(6).uniform(-1, 1, (2000, 3))
    assert np.array_equal(cache.is_free(pts, MARGIN), f.distance(pts) > MARGIN)
    before = f.requests
    assert np.array_equal(cache.is_free(pts[:50], 0.35), f.distance(pts[:50]) > 0.35)
    assert f.requests == before + 1  # above the clip: asked, every one
    a, b = np.array([-0.9, 0.0, 0.25]), np.array([0.9, 0.0, 0.25])
    assert cache.motion_free(a, b, MARGIN) is True and cache.motion_free(a, b - [0, 0, 0.1], MARGIN) is False


def test_a_motion_through_an_obstacle_is_refused_from_answers_held_inside_it() -> None:
    f = _field()
    cache = DistanceCache(f, "s")  # type: ignore[arg-type]
    cache.prefetch(n=24, refine=1)  # the refinement also places answers inside the spheres
    q = np.linspace(-1, 1, 24)[12]  # a lattice line through the first sphere's middle
    a, b = np.array([-0.9, q, q]), np.array([0.9, q, q])
    assert cache.is_free(a, MARGIN) and cache.is_free(b, MARGIN)
    before = f.requests
    assert cache.motion_free(a, b, MARGIN) is False and f.requests == before  # no request: proven blocked
    # the proof is an upper bound: every motion it refuses has a point the field calls occupied
    store = cache._store
    rng = np.random.default_rng(3)
    s, e = rng.uniform(-1, 1, (600, 3)), rng.uniform(-1, 1, (600, 3))
    refused = [(x, y) for x, y in zip(s, e) if store.blocked(x, y, 0.0, MARGIN)]
    assert len(refused) > 50
    for x, y in refused:
        assert f.distance(x + np.linspace(0, 1, 4001)[:, None] * (y - x)).min() <= MARGIN + 1e-6
    # a free motion is never refused by it, and a clear one still is proven free
    a2, b2 = np.array([-0.9, 0.0, 0.25]), np.array([0.9, 0.0, 0.25])
    assert not store.blocked(a2, b2, 0.0, MARGIN) and cache.motion_free(a2, b2, MARGIN) is True


def test_prefetch_refines_near_surfaces_and_inside_matter() -> None:
    f = _field()
    plain = DistanceCache(f, "s")  # type: ignore[arg-type]
    n0 = plain.prefetch(n=16)
    fine = DistanceCache(f, "s")  # type: ignore[arg-type]
    n1 = fine.prefetch(n=16, refine=1)
    lattice = 16 ** 3
    assert n0 == lattice and lattice < n1 < 9 * lattice  # children only around the near points
    pts = np.random.default_rng(7).uniform(-1, 1, (3000, 3))
    truth = f.distance(pts) > MARGIN
    assert np.array_equal(plain.is_free(pts, MARGIN), truth) and np.array_equal(fine.is_free(pts, MARGIN), truth)
    assert fine.stats.decided > plain.stats.decided  # finer answers where bounds were weakest
    with pytest.raises(InvalidArgumentError, match="refine"):
        fine.prefetch(n=4, refine=9)
