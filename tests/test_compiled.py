"""The compiled few-point kernel (nerfgrad.compiled) against the engine's torch path: the same
bits for every point, whatever the batch, on the shipped scenes and on the suite's demo scene."""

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
    """Bit for bit where the engine serves the kernel; where its self-check turned it off, the
    kernel is still right to float32 rounding, which is what that check found and refused."""
    if e._compiled is not None:
        assert np.array_equal(got, want)
    else:
        assert np.allclose(got, want, rtol=1e-4, atol=1e-5)


def test_the_kernel_covers_the_shipped_scenes_and_the_demo_scene(shipped: Engine, engine: Engine) -> None:
    # the demo's trunk has k = 2; the kernel is on wherever each of the net's products follows one of
    # its two chains through this CPU's MKL (an AVX-512 Xeon and an AMD EPYC both; see nerfgrad.compiled)
    assert compiled.supports(shipped.net) and compiled.supports(engine.net)
    assert (shipped._compiled is None) == (engine._compiled is None)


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


@pytest.mark.parametrize("threads", [1, 2])
def test_a_query_answers_the_same_on_either_path_and_in_any_batch(shipped: Engine, threads: int) -> None:
    """Through the engine: few points take the kernel, many take torch, and no point can tell."""
    torch.set_num_threads(threads)
    try:
        x = _points(shipped, 3000, seed=7)
        with torch_path(shipped):
            d, g = shipped.gradient(x)
            e = shipped.esdf(x)
        for n in (1, 7, 32, 33, compiled.MAX_ROWS):
            for i in (0, 17, 1001):
                di, gi = shipped.gradient(x[i:i + n])
                assert torch.equal(di, d[i:i + n]) and torch.equal(gi, g[i:i + n]), (n, i)
                assert torch.equal(shipped.esdf(x[i:i + n]), e[i:i + n]), (n, i)
    finally:
        torch.set_num_threads(1)


def test_the_demo_scene_k2_trunk_matches_too(engine: Engine) -> None:
    x = _points(engine, 500, seed=3)
    with torch_path(engine):
        d, g = engine.gradient(x)
    for n in (1, 7, 33):
        for i in (0, 250):
            di, gi = engine.gradient(x[i:i + n])
            assert torch.equal(di, d[i:i + n]) and torch.equal(gi, g[i:i + n]), (n, i)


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
        if e._compiled is None:
            pytest.skip("the kernel is off on this machine: no order to check")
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


def test_a_product_summed_some_third_way_keeps_the_kernel_off(scene, monkeypatch: pytest.MonkeyPatch,  # noqa: ANN001
                                                              caplog: pytest.LogCaptureFixture) -> None:
    """A shape where neither chain gives torch's bits (an AMD EPYC's MKL sums 5-7 output columns
    so) turns the kernel off before the whole-scene check, and torch serves the same answers."""
    real = compiled._probe

    def neither(x, m, fused, out):  # noqa: ANN001, ANN202
        real(x, m, fused, out)
        if m.shape[1] == 2:
            out[:] = np.nextafter(out, np.float32(np.inf))

    x = torch.tensor([[0.1, -0.2, 0.3]])
    want = Engine(scene, use_kernel=False).gradient(x)
    monkeypatch.setattr(compiled, "_probe", neither)
    with caplog.at_level("WARNING", logger="nerfgrad.engine"):
        e = Engine(scene)
    assert e._compiled is None and "differ" in caplog.text
    d, g = e.gradient(x)
    assert torch.equal(d, want[0]) and torch.equal(g, want[1])


def test_a_kernel_that_disagrees_or_fails_is_switched_off(scene, monkeypatch: pytest.MonkeyPatch,  # noqa: ANN001
                                                           caplog: pytest.LogCaptureFixture) -> None:
    """The engine compares the kernel with the torch path on its own scene before it serves with
    it: a machine whose MKL sums another way, or where numba cannot compile, keeps torch."""
    real = compiled.bisection_distance_and_gradient

    def off_by_one_ulp(*a, **k):  # noqa: ANN002, ANN003, ANN202
        r, g = real(*a, **k)
        return np.nextafter(r, np.float32(np.inf)), g

    def broken(*a, **k):  # noqa: ANN002, ANN003, ANN202
        raise RuntimeError("no compiler today")

    x = torch.tensor([[0.1, -0.2, 0.3]])
    want = Engine(scene).gradient(x)
    for fake, said in ((off_by_one_ulp, "differ"), (broken, "RuntimeError")):
        monkeypatch.setattr(compiled, "bisection_distance_and_gradient", fake)
        with caplog.at_level("WARNING", logger="nerfgrad.engine"):
            e = Engine(scene)
        assert e._compiled is None and said in caplog.text
        d, g = e.gradient(x)
        assert torch.equal(d, want[0]) and torch.equal(g, want[1])
        caplog.clear()
