"""The dynamic batcher: merged requests get exactly the numbers of separate calls; bounded queue;
batching off; cancellation; errors; graceful stop."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from nerfgrad.serving import metrics
from nerfgrad.serving.batching import BatchConfig, Batcher
from nerfgrad.engine import Engine
from nerfgrad.validation import Overloaded


def _requests(engine: Engine, n: int, seed: int = 0) -> list[tuple[str, np.ndarray, np.ndarray | None, str | None]]:
    """Mixed kinds, methods, sizes (1 to 300 points, some outside the bounds) and radii."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        k = int(rng.choice([1, 1, 2, 5, 17, 64, 300]))
        pts = rng.uniform(-1.8, 1.8, size=(k, 3)).astype(np.float32)
        kind = ("occupancy", "esdf", "gradient")[i % 3]
        radii = rng.uniform(engine.r_min, engine.r_max, size=k).astype(np.float32) if kind == "occupancy" else None
        method = None if kind == "occupancy" else ("bisection", "logit")[(i // 3) % 2]
        out.append((kind, pts, radii, method))
    return out


def _alone(engine: Engine, kind: str, pts: np.ndarray, radii: np.ndarray | None, method: str | None) -> tuple:
    if kind == "occupancy":
        return (engine.occupancy(pts, radii).numpy(),)
    if kind == "esdf":
        return (engine.esdf(pts, method).numpy(),)
    d, g = engine.gradient(pts, method)
    return d.numpy(), g.numpy()


async def _run(engine: Engine, config: BatchConfig, reqs: list) -> tuple[list, Batcher]:
    b = Batcher(engine, config)
    await b.start(warm_up=False)
    try:
        res = await asyncio.gather(*(b.submit(k, p, radii=r, method=m) for k, p, r, m in reqs))
    finally:
        await b.stop()
    return res, b


def test_merged_requests_get_exactly_the_numbers_of_separate_calls(engine: Engine) -> None:
    reqs = _requests(engine, 60)
    expected = [_alone(engine, *r) for r in reqs]
    got, b = asyncio.run(_run(engine, BatchConfig(max_wait_us=50_000), reqs))
    for want, have, (kind, pts, _, _) in zip(expected, got, reqs):
        assert len(want) == len(have)
        for w, h in zip(want, have):
            assert h.shape[0] == len(pts) and np.array_equal(w, h), kind
    # they really were merged: one call per (kind, method) group, not one per request
    assert b.engine_calls <= 5 and b.requests_done == 60 and b.pending == 0


def test_batching_off_is_one_call_per_request_with_the_same_numbers(engine: Engine) -> None:
    reqs = _requests(engine, 12, seed=1)
    got, b = asyncio.run(_run(engine, BatchConfig().unbatched(), reqs))
    assert b.engine_calls == 12
    for r, have in zip(reqs, got):
        assert all(np.array_equal(w, h) for w, h in zip(_alone(engine, *r), have))


def test_max_batch_points_splits_batches_and_big_requests_run_alone(engine: Engine) -> None:
    reqs = [("esdf", np.full((150, 3), 0.1, np.float32), None, "bisection")]
    reqs += [("esdf", np.full((40, 3), 0.2 + 0.01 * i, np.float32), None, "bisection") for i in range(5)]
    got, b = asyncio.run(_run(engine, BatchConfig(max_batch_points=100, max_wait_us=20_000), reqs))
    # 150 alone, then 40+40, 40+40, 40: never more than 100 points merged
    assert b.engine_calls == 4
    for r, have in zip(reqs, got):
        assert np.array_equal(_alone(engine, *r)[0], have[0])


def test_a_full_queue_refuses_at_once_and_memory_stays_bounded(engine: Engine) -> None:
    async def go() -> None:
        b = Batcher(engine, BatchConfig(queue_size=3, max_wait_us=300_000, retry_after_s=2))
        await b.start(warm_up=False)
        pts = np.zeros((1, 3), np.float32)
        admitted = [b.submit("esdf", pts, method="bisection") for _ in range(3)]
        assert b.pending == 3
        with pytest.raises(Overloaded) as e:
            b.submit("esdf", pts, method="bisection")
        assert e.value.retry_after_s == 2 and "queued" in e.value.detail
        assert b.pending == 3  # the refused request holds nothing
        await asyncio.gather(*admitted)
        assert b.pending == 0
        (d,) = await b.submit("esdf", pts, method="bisection")  # room again
        assert d.shape == (1,)
        await b.stop()

    asyncio.run(go())


def test_a_cancelled_request_is_dropped_and_the_rest_answered(engine: Engine) -> None:
    async def go() -> None:
        b = Batcher(engine, BatchConfig(max_wait_us=100_000))
        await b.start(warm_up=False)
        pts = np.full((3, 3), 0.3, np.float32)
        keep = asyncio.ensure_future(b.gradient(pts, "logit"))
        gone = asyncio.ensure_future(b.gradient(pts, "logit"))
        await asyncio.sleep(0)  # both admitted
        gone.cancel()
        d, g = await keep
        assert gone.cancelled() and b.requests_done == 1 and b.pending == 0
        assert np.array_equal(d, engine.gradient(pts, "logit")[0].numpy())
        await b.stop()

    asyncio.run(go())


def test_an_engine_error_reaches_only_its_group(engine: Engine) -> None:
    async def go() -> None:
        b = Batcher(engine, BatchConfig(max_wait_us=50_000))
        await b.start(warm_up=False)
        pts = np.zeros((2, 3), np.float32)
        bad = b.submit("esdf", pts, method="magic")  # validation normally stops this before
        good = b.submit("esdf", pts, method="logit")
        res = await asyncio.gather(bad, good, return_exceptions=True)
        assert isinstance(res[0], ValueError) and "unknown distance method" in str(res[0])
        assert np.array_equal(res[1][0], engine.esdf(pts, "logit").numpy())
        await b.stop()

    asyncio.run(go())


def test_stop_answers_what_was_admitted_then_refuses(engine: Engine) -> None:
    async def go() -> None:
        b = Batcher(engine, BatchConfig(max_wait_us=2_000_000))
        with pytest.raises(Overloaded, match="not accepting"):
            b.submit("esdf", np.zeros((1, 3), np.float32))  # not started
        await b.start(warm_up=False)
        futs = [b.submit("esdf", np.full((1, 3), 0.1 * i, np.float32), method="bisection") for i in range(4)]
        await b.stop()  # does not wait out the 2 s: stopping ends the wait and drains
        assert all(f.done() and not f.exception() for f in futs)
        with pytest.raises(Overloaded, match="not accepting"):
            b.submit("esdf", np.zeros((1, 3), np.float32))

    asyncio.run(go())


@pytest.mark.parametrize("bad", [dict(max_batch_points=0), dict(max_wait_us=-1), dict(queue_size=0),
                                 dict(max_batch_requests=-1), dict(threads=0), dict(spin_us=-1)])
def test_invalid_config(bad: dict) -> None:
    with pytest.raises(ValueError):
        BatchConfig(**bad)


def test_the_wait_applies_only_while_callers_arrive_concurrently(engine: Engine) -> None:
    async def go() -> None:
        b = Batcher(engine, BatchConfig(max_wait_us=60_000_000, max_batch_requests=2))
        await b.start(warm_up=False)
        pts = np.zeros((1, 3), np.float32)
        # a lone caller is not held for the 60 s window
        await asyncio.wait_for(b.esdf(pts, "bisection"), timeout=10)
        assert b.engine_calls == 1
        # two at once merge (and tell the batcher that callers are concurrent) ...
        await asyncio.gather(b.esdf(pts, "bisection"), b.esdf(pts, "bisection"))
        assert b.engine_calls == 2
        # ... so the next batch waits for a second request that comes 50 ms later, and merges it
        first = asyncio.ensure_future(b.esdf(pts, "bisection"))
        await asyncio.sleep(0.05)
        assert not first.done()
        await asyncio.wait_for(asyncio.gather(first, b.esdf(pts, "bisection")), timeout=10)
        assert b.engine_calls == 3
        await b.stop()

    asyncio.run(go())


def test_small_batches_run_on_the_loop_thread_and_big_ones_in_the_worker(engine: Engine) -> None:
    """inline_max_points: a few points skip the thread hop; the answers are the same either way."""
    import threading

    seen: list[str] = []
    real = engine.gradient

    def spy(points, method=None):
        seen.append(threading.current_thread().name)
        return real(points, method)

    rng = np.random.default_rng(5)
    small, big = rng.uniform(-1, 1, (3, 3)).astype(np.float32), rng.uniform(-1, 1, (100, 3)).astype(np.float32)
    engine.gradient = spy  # type: ignore[method-assign]
    try:
        for inline in (64, 0):
            seen.clear()
            got, _ = asyncio.run(_run(engine, BatchConfig(inline_max_points=inline), [("gradient", small, None, None)]))
            assert seen == ([threading.main_thread().name] if inline else [seen[0]]) and seen[0].startswith(
                "MainThread" if inline else "engine-")
            np.testing.assert_array_equal(got[0][1], real(small)[1].numpy())
        seen.clear()
        got, _ = asyncio.run(_run(engine, BatchConfig(inline_max_points=64), [("gradient", big, None, None)]))
        assert len(seen) == 1 and seen[0].startswith("engine-")
        np.testing.assert_array_equal(got[0][1], real(big)[1].numpy())
    finally:
        del engine.gradient


def test_lone_callers_run_on_the_event_loop_under_uvloop(engine: Engine, monkeypatch: pytest.MonkeyPatch) -> None:
    """The server's loop is uvloop, whose clock ticks in whole milliseconds: the batcher's
    "lone caller, idle for inline_idle_us" test must use a finer clock, or callers a fraction of
    a millisecond apart read as concurrent and each takes the worker-thread hop."""
    import threading
    import time

    import uvloop

    where: list[str] = []
    real = engine.gradient

    def spy(points, method=None):  # noqa: ANN001, ANN202
        where.append(threading.current_thread().name)
        return real(points, method)

    monkeypatch.setattr(engine, "gradient", spy)
    x = np.array([[0.2, 0.1, 0.3]], np.float32)

    async def main() -> None:
        b = Batcher(engine, BatchConfig(inline_idle_us=100))
        await b.start(warm_up=False)
        try:
            for _ in range(12):
                time.sleep(0.0004)  # a client's turnaround: 400 us, within one uvloop clock tick
                await b.gradient(x)
        finally:
            await b.stop()

    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        runner.run(main())
    assert where == [threading.main_thread().name] * 12


def test_the_loop_spins_for_spin_us_after_an_answer_then_sleeps(engine: Engine) -> None:
    """Spinner: busy-polling starts with an answer, stops spin_us later, and never runs while a
    worker thread computes (it would hold the GIL the thread needs)."""
    async def main() -> None:
        b = Batcher(engine, BatchConfig(spin_us=300_000, inline_max_points=0))  # every call in the worker
        sp = b.spinner
        await b.start(warm_up=False)
        try:
            await asyncio.sleep(0.05)
            assert sp.rounds == 0  # nothing answered yet: the loop sleeps
            seen: list[tuple[bool, int]] = []
            real = engine.esdf

            def spy(points, method=None):  # noqa: ANN001, ANN202 - runs in the worker thread
                r0 = sp.rounds
                import time
                time.sleep(0.05)  # while the worker computes the loop is idle: no rounds
                seen.append((sp.held, sp.rounds - r0))
                return real(points, method)

            await b.esdf(np.zeros((1, 3), np.float32), "bisection")  # an answer opens the window
            engine.esdf = spy  # type: ignore[method-assign]
            try:
                await b.esdf(np.zeros((1, 3), np.float32), "bisection")  # computed inside it
            finally:
                del engine.esdf
            assert seen == [(True, 0)]
            r0, spun0 = sp.rounds, metrics.SPIN_SECONDS._value.get()
            await asyncio.sleep(0.05)  # inside the window: the loop spins
            assert sp.rounds > r0
            await asyncio.sleep(0.4)  # past the window: it sleeps again
            r1 = sp.rounds
            await asyncio.sleep(0.1)
            assert sp.rounds == r1
            spun = metrics.SPIN_SECONDS._value.get() - spun0  # the empty rounds, counted for /metrics
            assert 0.02 < spun <= 0.3 + 0.05
        finally:
            await b.stop()
        assert sp._task is None

    asyncio.run(main())


def test_no_spinning_when_spin_us_is_zero(engine: Engine) -> None:
    async def main() -> None:
        b = Batcher(engine, BatchConfig(spin_us=0))
        await b.start(warm_up=False)
        try:
            for _ in range(3):
                await b.esdf(np.zeros((1, 3), np.float32), "bisection")
            await asyncio.sleep(0.02)
            assert b.spinner.rounds == 0 and b.spinner._task is None
        finally:
            await b.stop()

    asyncio.run(main())


def test_work_handed_to_a_thread_holds_the_services_spinner(scenes_dir) -> None:  # noqa: ANN001
    """Rollouts and path planning run Python in a worker thread: the loop must not spin meanwhile."""
    from nerfgrad.serving.dataplane import GeometryService

    service = GeometryService.from_dir(scenes_dir, BatchConfig(threads=1))
    assert all(service.batcher(n).spinner is service.spinner for n in service.scene_names)  # one per loop

    async def main() -> None:
        await service.start()
        try:
            assert not service.spinner.held
            assert await service.spinner.in_thread(lambda: service.spinner.held) is True
            assert not service.spinner.held
            with pytest.raises(ZeroDivisionError):  # released on errors too
                await service.spinner.in_thread(lambda: 1 / 0)
            assert not service.spinner.held
        finally:
            await service.stop()

    asyncio.run(main())
