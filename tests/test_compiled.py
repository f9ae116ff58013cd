"""The compiled few-point kernel (nerfgrad.compiled) against the engine's torch path: the network
part gives torch's bits where this machine's MKL sums as one of its chains; the whole answer (its
own encoding, the box rule) lies within the stated bounds of the torch path on many points, near
obstacles and at both clamps; the compiled policy within its bound of rmp_step, the compiled guide
step as PathFollower's, and a fused Plan tick within those bounds of the path it replaces
(docs/decisions/0018-compiled-kernel-within-a-bound.md)."""

from __future__ import annotations

import contextlib
from typing import Iterator

import numpy as np
import pytest
import torch

from nerfgrad import compiled
from nerfgrad.engine import Engine
from nerfgrad.model.head import bisection_distance_and_gradient
from nerfgrad.scene import default_scenes_dir, load_scene


@contextlib.contextmanager
def torch_path(engine: Engine) -> Iterator[Engine]:
    """The engine with its kernel switched off: every query on the torch path."""
    saved, engine._compiled = engine._compiled, None
    try:
        yield engine
    finally:
        engine._compiled = saved


@pytest.fixture(scope="module", params=["lego", "floor", "room"])
def shipped(request: pytest.FixtureRequest) -> Engine:
    return Engine(load_scene(default_scenes_dir(), request.param))


def _points(engine: Engine, n: int, seed: int) -> torch.Tensor:
    """Points of the box and around it: in range, clamped at either end, and outside the box."""
    lo, hi = np.asarray(engine.scene.bounds.lo), np.asarray(engine.scene.bounds.hi)
    pad = 0.15 * (hi - lo)
    return torch.from_numpy(np.random.default_rng(seed).uniform(lo - pad, hi + pad, (n, 3)).astype(np.float32))


def _weights(e: Engine) -> "compiled.Weights":
    """The kernel's weights: the engine's where its self-check passed, else built again, so that a
    machine whose MKL sums another way (the engine then serves torch) still checks the kernel."""
    return e._compiled if e._compiled is not None else compiled.weights_of(e.net)


def _same_or_within_rounding(e: Engine, got: np.ndarray, want: np.ndarray) -> None:
    """Bit for bit where every product follows one of the kernel's two chains on this machine;
    elsewhere (the kernel then sums every product fused) right to float32 rounding."""
    if compiled.machine_orders(compiled.weights_of(e.net), 32) is not None:
        assert np.array_equal(got, want)
    else:
        assert np.allclose(got, want, rtol=1e-4, atol=1e-5)


def test_the_kernel_covers_the_shipped_scenes_and_the_demo_scene(shipped: Engine, engine: Engine) -> None:
    # the demo's trunk has k = 2; the kernel is on wherever numba compiles (every CPU: its answers lie
    # within the stated bounds whatever order this CPU's MKL sums in)
    assert compiled.supports(shipped.net) and compiled.supports(engine.net)
    assert shipped._compiled is not None and engine._compiled is not None


@pytest.mark.parametrize("n", [1, 7, 32, 33, 4096])
def test_the_kernel_gives_the_torch_paths_bits(shipped: Engine, n: int) -> None:
    """The kernel called directly, on in-box points, against the torch bisection at the same rows."""
    e = shipped
    lo, hi = torch.tensor(e.scene.bounds.lo), torch.tensor(e.scene.bounds.hi)
    p = torch.minimum(torch.maximum(_points(e, n, seed=n), lo), hi)
    steps = e.scene.distance.bisection_steps
    r_t, g_t = bisection_distance_and_gradient(e.net, p, e.r_min, e.r_max, steps, True)
    padded = torch.cat((p, p[-1:].expand(-n % 32, 3)))  # the encoding over whole tiles, as the engine pads
    enc = e.net.encoding(padded)
    d_sc = np.ascontiguousarray(e.net.d_encoding(enc)[:n].numpy())
    r_c, g_c = compiled.bisection_distance_and_gradient(_weights(e), enc[:n].numpy(), d_sc, e.r_min, e.r_max, steps,
                                                        True)
    _same_or_within_rounding(e, r_c, r_t.numpy())
    _same_or_within_rounding(e, g_c, g_t.numpy())
    clamped = (r_c <= e.r_min + 1e-4) | (r_c >= e.r_max - 1e-4)
    if n >= 32:  # both ends and the range between, so the unit-gradient branch is compared too
        assert clamped.any() and (~clamped).any()
    r_only, none = compiled.bisection_distance_and_gradient(_weights(e), enc[:n].numpy(), d_sc, e.r_min, e.r_max,
                                                            steps, False)
    assert none is None and np.array_equal(r_only, r_c)


def _torch(e: Engine, x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    with torch_path(e):
        d, g = e.gradient(x)
    return d.numpy(), g.numpy()


def _within(e: Engine, d_k: np.ndarray, g_k: np.ndarray, d_t: np.ndarray, g_t: np.ndarray) -> None:
    bound = compiled.distance_bound(e.r_min, e.r_max, e.scene.distance.bisection_steps)
    assert np.abs(d_k.astype(np.float64) - d_t).max() <= bound
    rel = np.linalg.norm(g_k.astype(np.float64) - g_t, axis=1) / np.maximum(np.linalg.norm(g_t, axis=1), 1.0)
    assert rel.max() <= compiled.GRADIENT_BOUND


def test_the_distance_bound_is_a_few_bisection_quanta_and_far_below_the_heads_error() -> None:
    # 2.5 of the last interval of 16 steps over the shipped range [0.0075, 0.375]: 1.4e-5 units, a
    # five-hundredth of the distance table's margin against the head (0.0077, decision 0016)
    assert compiled.distance_bound(0.0075, 0.375, 16) == pytest.approx(2.5 * 0.3675 / 65536)
    assert compiled.distance_bound(0.0075, 0.375, 16) < 0.0077 / 500


@pytest.mark.parametrize("threads", [1, 2])
def test_few_points_answer_within_the_bound_of_the_torch_path(shipped: Engine, threads: int) -> None:
    """Through the engine: few points take the kernel, many take torch; on 4,096 points of the box
    and around it, half of them near obstacles, both clamps among them, they agree within the bounds."""
    torch.set_num_threads(threads)
    try:
        e = shipped
        x = np.concatenate([e.check_points(2048, seed=5), _points(e, 2048, seed=7).numpy()])
        d_t, g_t = _torch(e, torch.from_numpy(x))
        lo, hi = e.r_min + 1e-4, e.r_max - 1e-4
        assert (d_t <= lo).sum() > 50 and (d_t >= hi).sum() > 5 and ((d_t > lo) & (d_t < 0.05)).sum() > 200
        n = compiled.MAX_ROWS
        got = [e.gradient(torch.from_numpy(x[i:i + n])) for i in range(0, len(x), n)]
        d_k, g_k = (np.concatenate([t[j].numpy() for t in got]) for j in (0, 1))
        _within(e, d_k, g_k, d_t, g_t)
        esdf = np.concatenate([e.esdf(torch.from_numpy(x[i:i + n])).numpy() for i in range(0, len(x), n)])
        assert np.array_equal(esdf, d_k)  # the distance alone is the gradient query's, bit for bit
        outside = ((x < e._lo_np) | (x > e._hi_np)).any(1)  # the box rule: exactly the torch path's
        assert outside.sum() > 100 and np.array_equal(d_k[outside], d_t[outside])
    finally:
        torch.set_num_threads(1)


def test_the_kernels_answers_do_not_depend_on_the_batch(shipped: Engine) -> None:
    """Within the kernel's batches (up to MAX_ROWS points) a point's answer is the same bits alone,
    in any batch and at any place in it: what lets the batcher merge lone callers."""
    x = _points(shipped, 200, seed=3)
    alone = [shipped.gradient(x[i:i + 1]) for i in range(100)]
    for n, i in ((7, 0), (33, 17), (compiled.MAX_ROWS, 30)):
        d, g = shipped.gradient(x[i:i + n])
        for j in range(n):
            if i + j < 100:
                assert torch.equal(d[j:j + 1], alone[i + j][0]) and torch.equal(g[j:j + 1], alone[i + j][1])


def test_at_the_floor_the_kernel_gives_exactly_the_collision_distance(shipped: Engine) -> None:
    """Inside an obstacle every probe finds it: the kernel's floor is the torch path's, exactly, and
    at most collision_distance, so a rollout's collision test reads the same on either path."""
    from nerfgrad.serving.motion import collision_distance

    x = shipped.check_points(1024, seed=9)
    inside = ~((x < shipped._lo_np) | (x > shipped._hi_np)).any(1)
    d_t, _ = _torch(shipped, torch.from_numpy(x))
    floor = inside & (d_t <= np.float32(collision_distance(shipped.scene)))
    assert floor.sum() > 20
    d_k, _ = shipped.gradient(torch.from_numpy(x[floor][:64]))
    assert np.array_equal(d_k.numpy(), d_t[floor][:64])


def test_the_demo_scene_k2_trunk_is_within_the_bound_too(engine: Engine) -> None:
    x = np.concatenate([engine.check_points(512, seed=3), _points(engine, 512, seed=4).numpy()])
    d_t, g_t = _torch(engine, torch.from_numpy(x))
    got = [engine.gradient(torch.from_numpy(x[i:i + 33])) for i in range(0, len(x), 33)]
    _within(engine, np.concatenate([t[0].numpy() for t in got]), np.concatenate([t[1].numpy() for t in got]), d_t, g_t)


def test_the_kernel_is_thread_safe(shipped: Engine) -> None:
    """The batcher's worker and the event loop may both call it (nogil: they run at once)."""
    from concurrent.futures import ThreadPoolExecutor

    x = _points(shipped, 64, seed=11)
    want = [shipped.gradient(x[i:i + 1]) for i in range(64)]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda i: shipped.gradient(x[i:i + 1]), range(64)))
    assert all(torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) for a, b in zip(want, got))


def test_each_product_is_summed_as_this_machines_torch_path_sums_it(shipped: Engine, engine: Engine) -> None:
    """The orders the engine found (on seed 0) hold on other values of every product's shape: the
    order is the CPU's kernel choice for that shape, not a property of the values."""
    for e in (shipped, engine):
        if compiled.machine_orders(e._compiled, 32) is None:
            pytest.skip("a product follows neither chain on this machine: no order to check")
        rng = np.random.default_rng(1)
        for i, (k, n) in enumerate(compiled.product_shapes(e._compiled)):
            x = rng.standard_normal((64, k)).astype(np.float32)
            m = rng.standard_normal((k, n)).astype(np.float32)
            want = torch.bmm(torch.from_numpy(x).view(2, 32, k), torch.from_numpy(m).expand(2, k, n)).reshape(-1, n)
            got = np.empty((64, n), np.float32)
            compiled._probe(x, m, bool(e._compiled.fused[i]), got)
            assert np.array_equal(got, want.numpy()), (i, k, n)
            other = np.empty_like(got)
            compiled._probe(x, m, not e._compiled.fused[i], other)
            assert not np.array_equal(other, got) and np.allclose(other, got, rtol=1e-5, atol=1e-5), (i, k, n)


def test_a_product_summed_some_third_way_still_serves_within_the_bound(scene, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    """A shape where neither chain gives torch's bits (an AMD EPYC's MKL sums 5-7 output columns
    so) no longer turns the kernel off: every product is then fused, and the whole-scene check
    finds the answers within the bounds."""
    real = compiled._probe

    def neither(x, m, fused, out):  # noqa: ANN001, ANN202
        real(x, m, fused, out)
        if m.shape[1] == 2:
            out[:] = np.nextafter(out, np.float32(np.inf))

    monkeypatch.setattr(compiled, "_probe", neither)
    e = Engine(scene)
    assert e._compiled is not None and e._compiled.fused.all()
    x = e.check_points(256, seed=2)
    d_t, g_t = _torch(e, torch.from_numpy(x))
    d_k, g_k = e.gradient(torch.from_numpy(x[:64]))
    _within(e, d_k.numpy(), g_k.numpy(), d_t[:64], g_t[:64])


def test_a_kernel_beyond_the_bound_or_failing_is_switched_off(scene, monkeypatch: pytest.MonkeyPatch,  # noqa: ANN001
                                                               caplog: pytest.LogCaptureFixture) -> None:
    """The engine compares the kernel with the torch path on its own scene before it serves with
    it: a kernel off by more than the bound, or where numba cannot compile, keeps torch."""
    real = compiled.answer
    quanta = 3 * compiled.distance_bound(0.0075, 0.375, 16)

    def too_far(*a, **k):  # noqa: ANN002, ANN003, ANN202
        r, g = real(*a, **k)
        return r + np.float32(quanta), g

    def tilted(*a, **k):  # noqa: ANN002, ANN003, ANN202
        r, g = real(*a, **k)
        return r, g * np.float32(1 + 2 * compiled.GRADIENT_BOUND)

    def broken(*a, **k):  # noqa: ANN002, ANN003, ANN202
        raise RuntimeError("no compiler today")

    x = torch.tensor([[0.1, -0.2, 0.3]])
    want = Engine(scene, use_kernel=False).gradient(x)
    for fake, said in ((too_far, "bound"), (tilted, "bound"), (broken, "RuntimeError")):
        monkeypatch.setattr(compiled, "answer", fake)
        with caplog.at_level("WARNING", logger="nerfgrad.engine"):
            e = Engine(scene)
        assert e._compiled is None and said in caplog.text
        d, g = e.gradient(x)
        assert torch.equal(d, want[0]) and torch.equal(g, want[1])
        caplog.clear()


# --- the policy, the guide and the whole tick -------------------------------------------------------

def _states(n: int, seed: int) -> tuple[np.ndarray, ...]:
    """Robot states of every kind: at and far from the goal, at rest and fast, near obstacles and
    beyond the influence radius, and zero gradients (no obstacle direction)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
    goal = (x + rng.normal(0, 0.5, (n, 3)) * rng.choice([0, 1e-3, 0.1, 1, 3], (n, 1))).astype(np.float32)
    v = (rng.normal(0, 1, (n, 3)) * rng.choice([0, 0.01, 1, 5], (n, 1))).astype(np.float32)
    d = np.concatenate([rng.uniform(0.0075, 0.5, n // 2), rng.uniform(0.0075, 0.05, n - n // 2)]).astype(np.float32)
    g = rng.normal(0, 1, (n, 3)).astype(np.float32)
    g[::50] = 0
    return x, v, goal, d, g


@pytest.mark.parametrize("overrides", [{}, {"goal_alpha": 4.0, "goal_beta": 8.0},
                                       {"goal_weight": 1e-3, "goal_weight_near": 1e-3, "obstacle_eta_rep": 1e3}])
def test_the_compiled_policy_is_within_its_bound_of_rmp_step(overrides: dict) -> None:
    from nerfgrad.motion.rmp import RmpParams, rmp_step

    p = RmpParams().replace(overrides)
    assert compiled.rmp_supported(p)
    x, v, goal, d, g = _states(50_000, seed=1)
    a_t, info = rmp_step(*(torch.from_numpy(t) for t in (x, v, goal, d, g)), p)
    ev = torch.linalg.eigvalsh((info["A_goal"] + info["A_obstacle"]).double()).numpy()
    kappa = ev[:, -1] / ev[:, 0]
    a_t = a_t.numpy().astype(np.float64)
    a_k = compiled.rmp(x, v, goal, d, g, compiled.rmp_vector(p)).astype(np.float64)
    err = np.linalg.norm(a_k - a_t, axis=1)
    assert np.all(err <= compiled.ACCEL_BOUND_REL * kappa * np.linalg.norm(a_t, axis=1) + compiled.ACCEL_BOUND_ABS)
    assert np.all(a_k[d > p.obstacle_r] == np.float32(a_k[d > p.obstacle_r]))  # finite, float32


def test_ill_conditioned_parameters_keep_rmp_step() -> None:
    from nerfgrad.motion.rmp import RmpParams

    assert not compiled.rmp_supported(RmpParams(goal_weight=1e-6))
    assert not compiled.rmp_supported(RmpParams(goal_weight_near=0.0))


def test_the_compiled_guide_step_is_the_path_followers(scene) -> None:  # noqa: ANN001
    """The tick's guide step gives PathFollower.step's targets and progress (float64, to rounding)."""
    from nerfgrad.motion.guide import PathFollower

    rng = np.random.default_rng(0)
    path = np.cumsum(rng.normal(0, 0.2, (12, 3)), 0)
    path[5] = path[4]  # a zero-length segment
    a, b = PathFollower([path], path[-1:], 0.3), PathFollower([path], path[-1:], 0.3)
    x = path[0].copy()
    e = Engine(scene)
    prm = compiled.rmp_vector(__import__("nerfgrad.motion.rmp", fromlist=["RmpParams"]).RmpParams())
    for k in range(120):
        x = x + rng.normal(0, 0.02, 3) + 0.01 * (path[-1] - x)
        want, _ = a.step(np.zeros(1, np.int64), x[None])
        got, *_ = compiled.tick(e._compiled, e._scope, x, np.zeros(3), path[-1], b, prm)
        assert np.allclose(got, want[0], rtol=0, atol=1e-12) and b.progress[0] == pytest.approx(a.progress[0], abs=1e-12)


def test_a_fused_tick_is_within_the_bounds_of_the_path_it_replaces(scene) -> None:  # noqa: ANN001
    """compiled.tick against its torch reference: the engine's torch path for the distance and
    gradient, rmp_step for the acceleration (on the kernel's distance and gradient, so the policy's
    bound applies alone), the goal itself without a guide."""
    from nerfgrad.motion.rmp import RmpParams, rmp_step

    e = Engine(scene)
    p = RmpParams()
    prm = compiled.rmp_vector(p)
    x = e.check_points(256, seed=4).astype(np.float64)
    rng = np.random.default_rng(4)
    v, goal = rng.normal(0, 1, (256, 3)).astype(np.float32), rng.uniform(-1.5, 1.5, (256, 3))
    d_t, g_t = _torch(e, torch.from_numpy(x.astype(np.float32)))
    ds, gs, accs = [], [], []
    for i in range(256):
        target, acc, d, g = compiled.tick(e._compiled, e._scope, x[i], v[i].astype(np.float64), goal[i], None, prm)
        assert np.array_equal(target, goal[i])
        ds.append(d), gs.append(g), accs.append(acc)
    d_k, g_k, a_k = np.array(ds), np.array(gs), np.array(accs)
    _within(e, d_k, g_k, d_t, g_t)
    a_t, _ = rmp_step(torch.from_numpy(x.astype(np.float32)), torch.from_numpy(v), torch.from_numpy(goal.astype(np.float32)),
                      torch.from_numpy(d_k), torch.from_numpy(g_k), p)
    err = np.linalg.norm(a_k.astype(np.float64) - a_t.numpy(), axis=1)
    # kappa <= 2 with the default weights (w >= 1, w_r |s|^2 < 1)
    assert np.all(err <= 2 * compiled.ACCEL_BOUND_REL * np.linalg.norm(a_t.numpy(), axis=1) + compiled.ACCEL_BOUND_ABS)


def test_the_compiled_tick_and_policy_are_compiled_before_the_service_is_ready(scene) -> None:
    """numba compiles at the first call: a stream's first tick would otherwise compile on the
    event loop (7.7 s on Lego without a numba cache on disk, every stream of the replica held),
    so the service calls both once while preparing each scene, in the guide lane."""
    import asyncio

    from nerfgrad.serving.batching import BatchConfig
    from nerfgrad.serving.dataplane import GeometryService

    if not compiled.AVAILABLE:
        pytest.skip("numba is not installed")
    service = GeometryService([scene], BatchConfig(threads=1))
    if service.batcher(scene.name).engine._compiled is None:
        pytest.skip("the kernel is off for this scene on this machine")
    calls: list[str] = []
    real_tick, real_rmp = compiled.tick, compiled.rmp

    def tick(*a, **k):  # noqa: ANN002, ANN003
        calls.append("tick")
        return real_tick(*a, **k)

    def rmp(*a, **k):  # noqa: ANN002, ANN003
        calls.append("rmp")
        return real_rmp(*a, **k)

    compiled.tick, compiled.rmp = tick, rmp
    try:
        async def run() -> None:
            await service.start()
            try:
                assert service.ready and calls == ["tick", "rmp"]
                assert compiled._tick.signatures and compiled._rmp_rows.signatures  # compiled, not just called
            finally:
                await service.stop()

        asyncio.run(run())
    finally:
        compiled.tick, compiled.rmp = real_tick, real_rmp
