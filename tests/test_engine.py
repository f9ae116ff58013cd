"""The engine on a real trained scene: values, the sign convention, gradients against finite
differences of the served distance, the answer outside the bounds, batch invariance, sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nerfgrad.pipeline.demo import DEMO_TRUTH
from nerfgrad.engine import Engine
from nerfgrad.model.head import logit_distance

METHODS = ("bisection", "logit")


def _near_sphere(n: int, seed: int = 0) -> tuple[torch.Tensor, np.ndarray]:
    """Points 0.05..0.3 outside the demo's first sphere and its outward normals there."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    x = np.array([0.5, 0.0, 0.0]) + (0.4 + rng.uniform(0.05, 0.3, n))[:, None] * u
    return torch.from_numpy(x).float(), u


def _truth_gradient(x: np.ndarray, h: float = 1e-4) -> np.ndarray:
    e = np.eye(3)
    return np.stack([(DEMO_TRUTH.signed_distance(x + h * e[i]) - DEMO_TRUTH.signed_distance(x - h * e[i])) / (2 * h)
                     for i in range(3)], -1)


def _fd_gradient(engine: Engine, x: torch.Tensor, method: str, h: float) -> torch.Tensor:
    e = torch.eye(3)
    return torch.stack([(engine.esdf(x + h * e[i], method) - engine.esdf(x - h * e[i], method)) / (2 * h)
                        for i in range(3)], -1)


def _face_gap(engine: Engine, x: torch.Tensor) -> torch.Tensor:
    """The gap from in-box points to the box's nearest face: the exterior is an obstacle."""
    lo, hi = torch.tensor(engine.scene.bounds.lo), torch.tensor(engine.scene.bounds.hi)
    return torch.minimum((x - lo).min(-1).values, (hi - x).min(-1).values)


def test_occupancy_is_the_heads_probability(engine: Engine) -> None:
    """The head's probability, except within r of the box's faces, where the exterior (an
    obstacle: decision 0017) lies within r: 1 there."""
    x = torch.rand(512, 3) * 2.8 - 1.4
    r = torch.rand(512) * (engine.r_max - engine.r_min) + engine.r_min
    p = engine.occupancy(x, r)
    assert p.dtype == torch.float32 and p.shape == (512,)
    near_face = _face_gap(engine, x) <= r
    assert near_face.any() and (~near_face).sum() > 300
    assert (p[near_face] == 1).all()
    head = torch.sigmoid(engine.net(x, r))
    assert torch.equal(p[~near_face], head[~near_face])  # the engine's (batch-invariant) net
    trained = torch.sigmoid(engine.scene.net(x, r))
    assert torch.allclose(p[~near_face], trained[~near_face], atol=1e-6)  # = the trained net, to rounding
    # one radius for all equals the same radius given per point
    assert torch.equal(engine.occupancy(x, 0.1), engine.occupancy(x, torch.full((512,), 0.1)))
    # monotone in the radius where it matters: a bigger ball holds at least as much obstacle, mostly
    assert (engine.occupancy(x, engine.r_max) >= engine.occupancy(x, engine.r_min) - 0.05).float().mean() > 0.95


def test_occupancy_matches_the_ground_truth(engine: Engine) -> None:
    rng = np.random.default_rng(3)
    x = rng.uniform(-1.5, 1.5, size=(4000, 3))
    r = rng.uniform(engine.r_min, engine.r_max, size=4000)
    pred = engine.occupancy(x, r.astype(np.float32)).numpy() > 0.5
    # the served scene's truth: the demo's shapes and the box's exterior (decision 0017)
    gap = np.minimum((x + 1.5).min(-1), (1.5 - x).min(-1))
    assert (pred == ((DEMO_TRUTH.label(x, r) > 0.5) | (gap <= r))).mean() > 0.9


@pytest.mark.parametrize("method", METHODS)
def test_esdf_values(engine: Engine, method: str) -> None:
    x, _ = _near_sphere(300)
    d = engine.esdf(x, method)
    assert d.dtype == torch.float32 and d.shape == (300,)
    assert torch.equal(d, engine.gradient(x, method)[0])  # esdf and gradient serve one distance
    if method == "bisection":
        assert d.min() >= engine.r_min and d.max() <= engine.r_max
    else:  # the head's logit distance, or the gap to the box's nearest face where that is nearer
        head = logit_distance(engine.scene.net, x, engine.scene.distance.logit_calibration)
        assert torch.allclose(d, torch.minimum(head, _face_gap(engine, x)), atol=1e-6)
    truth = DEMO_TRUTH.signed_distance(x.numpy().astype(np.float64))
    # the demo head is trained for seconds on a random trunk: metric to about a tenth of a unit
    assert np.abs(d.numpy() - truth).mean() < 0.2
    assert np.corrcoef(d.numpy(), truth)[0, 1] > 0.5


def test_default_method_comes_from_the_scene(engine: Engine) -> None:
    x, _ = _near_sphere(10)
    assert engine.scene.distance.method == "bisection"
    assert torch.equal(engine.esdf(x), engine.esdf(x, "bisection"))
    with pytest.raises(ValueError, match="unknown distance method"):
        engine.esdf(x, "magic")


@pytest.mark.parametrize("method", METHODS)
def test_gradient_points_away_from_obstacles(engine: Engine, method: str) -> None:
    x, normal = _near_sphere(400)
    _, g = engine.gradient(x, method)
    truth = _truth_gradient(x.numpy().astype(np.float64))
    assert np.allclose(np.linalg.norm(truth, axis=1), 1, atol=1e-3)
    cos = (g.numpy() * truth).sum(-1) / np.linalg.norm(g.numpy(), axis=-1)
    assert np.median(cos) > 0.5 and (cos > 0).mean() > 0.8


def _outside_points(n: int, seed: int) -> torch.Tensor:
    """Points beyond the demo's [-1.5, 1.5]^3 bounds on one, two or three axes."""
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(rng.uniform(-1, 1, size=(n, 3)) * 1.45).float()
    axes = torch.from_numpy(rng.uniform(size=(n, 3)) < 0.5)
    axes[:, 0] = True
    return torch.where(axes, torch.sign(x) * (1.5 + torch.rand(n, 3) * 0.4), x)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("where", ["inside", "outside"])
def test_gradient_matches_finite_differences_of_the_served_distance(engine: Engine, method: str, where: str) -> None:
    """Central differences (h = 1e-4) of esdf against gradient. The head is a ReLU network, so a
    few percent of points sit within h of a kink, where a difference quotient straddles two
    linear pieces; everywhere else the two agree to float32 precision. Outside the bounds the
    bisection distance is the constant r_min (the exterior is an obstacle) and its gradient the
    documented unit vector back into the box; the logit distance, min(d(p), 0) - |x - p|, has
    its exact derivative."""
    x = _near_sphere(400, seed=1)[0] if where == "inside" else _outside_points(400, seed=2)
    d, g = engine.gradient(x, method)
    if where == "outside" and method == "bisection":
        lo, hi = torch.tensor(engine.scene.bounds.lo), torch.tensor(engine.scene.bounds.hi)
        e = x - torch.minimum(torch.maximum(x, lo), hi)
        assert torch.equal(d, torch.full_like(d, engine.r_min))
        assert torch.allclose(g, -e / e.norm(dim=-1, keepdim=True), atol=1e-6)
        return
    fd = _fd_gradient(engine, x, method, h=1e-4)
    if method == "bisection":
        dp = engine.esdf(x, method)
        # where the network's distance is clamped to the radius range it is constant, and the
        # served gradient is the IFT direction there (documented), not the zero derivative
        resolved = (dp > engine.r_min + 1e-3) & (dp < engine.r_max - 1e-3)
        g, fd = g[resolved], fd[resolved]
        assert len(g) > 250
    rel = (g - fd).norm(dim=-1) / g.norm(dim=-1)
    assert (rel < 5e-2).float().mean() > 0.97 and rel.median() < 5e-3, (rel.median(), (rel < 5e-2).float().mean())


def test_outside_the_bounds_is_never_free_and_never_an_extrapolation(engine: Engine) -> None:
    """Nothing outside the modelled box is served as free (issue 38): the box's exterior is an
    obstacle, so there every method answers no clearance and occupancy 1 at every radius, and
    the network is never evaluated there."""
    lo, hi = torch.tensor(engine.scene.bounds.lo), torch.tensor(engine.scene.bounds.hi)
    seen: list[torch.Tensor] = []
    hook = engine.net.trunk.register_forward_pre_hook(lambda m, a: seen.append(a[0].detach().clone()))
    try:
        rng = np.random.default_rng(4)
        x = torch.from_numpy(rng.uniform(-6, 6, size=(2000, 3))).float()
        outside = ((x < lo) | (x > hi)).any(-1)
        assert 0.9 < outside.float().mean() < 1.0  # some inside too: the mixed batch path
        p = torch.minimum(torch.maximum(x, lo), hi)
        e = x - p
        n = e.norm(dim=-1)
        for method in METHODS:
            d, g = engine.gradient(x, method)
            assert torch.equal(engine.esdf(x, method), d)
            assert torch.isfinite(d).all() and torch.isfinite(g).all()
            if method == "bisection":
                assert torch.equal(d[outside], torch.full((int(outside.sum()),), engine.r_min))
            else:  # signed: at most minus the depth beyond the face
                assert (d[outside] <= -n[outside] + 1e-5).all()
            # the gradient leads back into the box, away from the exterior
            back = (g[outside] * -e[outside]).sum(-1) / n[outside]
            assert (back > 0.99).all()
            # inside the box the answers are the network's, as before
            assert torch.equal(d[~outside], engine.esdf(x[~outside], method))
        for r in (engine.r_min, 0.2, engine.r_max):
            prob = engine.occupancy(x, r)
            assert torch.equal(prob[outside], torch.ones(int(outside.sum())))
        assert all(((s >= lo) & (s <= hi)).all() for s in seen), "the network saw a point outside its box"
    finally:
        hook.remove()


@pytest.mark.parametrize("method", METHODS)
def test_no_clearance_just_beyond_a_face(engine: Engine, method: str) -> None:
    """A hair beyond a face the answer is no clearance, whatever the network says just inside:
    the old rule (sqrt(d(p)^2 + |x - p|^2)) was continuous there because it took the exterior
    to be free."""
    rng = np.random.default_rng(5)
    y = torch.from_numpy(rng.uniform(-1.4, 1.4, size=(200, 2))).float()
    outside = torch.cat((torch.full((200, 1), 1.5 + 1e-4), y), 1)
    d = engine.esdf(outside, method)
    assert (d <= engine.r_min + 1e-6).all()


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("method", METHODS)
def test_a_point_gets_the_same_bits_alone_or_in_any_batch(engine: Engine, method: str, threads: int) -> None:
    """What lets the batcher merge requests without changing answers (plain MKL matmuls fail this).
    Bit for bit within each path: the torch path at every batch size; the compiled kernel (the
    bisection's batches of up to compiled.MAX_ROWS points) at each of its sizes, and within its
    stated bounds of the torch path (tests/test_compiled.py; decision 0018)."""
    from nerfgrad import compiled

    torch.set_num_threads(threads)
    try:
        x = torch.rand(3000, 3) * 3.4 - 1.7
        d, g = engine.gradient(x, method)
        e = engine.esdf(x, method)
        p = engine.occupancy(x, 0.05)
        for n in (1, 2, 7, 33, 100, 1000):
            for i in (0, 17, 1001):
                di, gi = engine.gradient(x[i:i + n], method)
                if engine._few(x[i:i + n], method):  # the kernel: the same bits as each point alone
                    alone = [engine.gradient(x[j:j + 1], method) for j in range(i, i + n)]
                    assert torch.equal(di, torch.cat([a[0] for a in alone])), (n, i)
                    assert torch.equal(gi, torch.cat([a[1] for a in alone])), (n, i)
                    assert torch.equal(engine.esdf(x[i:i + n], method), di), (n, i)
                    bound = compiled.distance_bound(engine.r_min, engine.r_max, engine.scene.distance.bisection_steps)
                    assert (di - d[i:i + n]).abs().max() <= bound, (n, i)
                else:
                    assert torch.equal(di, d[i:i + n]) and torch.equal(gi, g[i:i + n]), (n, i)
                    assert torch.equal(engine.esdf(x[i:i + n], method), e[i:i + n]), (n, i)
                assert torch.equal(engine.occupancy(x[i:i + n], 0.05), p[i:i + n]), (n, i)
    finally:
        torch.set_num_threads(1)


def test_sizes_dtypes_and_shapes(engine: Engine) -> None:
    for n in (1, 64):
        d, g = engine.gradient(torch.zeros(n, 3))
        assert d.shape == (n,) and g.shape == (n, 3) and d.dtype == g.dtype == torch.float32
    big = np.random.default_rng(6).uniform(-2, 2, size=(100_000, 3))  # float64 numpy in, float32 out
    d, g = engine.gradient(big)
    assert d.shape == (100_000,) and g.shape == (100_000, 3) and torch.isfinite(g).all()
    assert engine.occupancy(big, 0.1).shape == (100_000,)
    for bad in (torch.zeros(4, 2), torch.zeros(0, 3), torch.zeros(3)):
        with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
            engine.esdf(bad)
    with pytest.raises(ValueError, match="radii"):
        engine.occupancy(torch.zeros(4, 3), torch.zeros(3))


def test_distance_and_gradient_is_the_policy_callable(engine: Engine) -> None:
    x, _ = _near_sphere(16)
    d, g = engine.distance_and_gradient(x.numpy())
    assert isinstance(d, torch.Tensor) and d.shape == (16,) and g.shape == (16, 3)
    d2, g2 = engine.gradient(x, engine.scene.distance.method)
    assert torch.equal(d, d2) and torch.equal(g, g2)


@pytest.mark.parametrize("n", [1, 64, 2500])
def test_hand_written_derivatives_equal_autograd(engine: Engine, n: int) -> None:
    """The engine backpropagates by hand (no autograd graph); the scene's own net by autograd."""
    x = torch.rand(n, 3) * 2.8 - 1.4
    r = torch.rand(n) * (engine.r_max - engine.r_min) + engine.r_min
    ft, tape = engine.net.feature_term_with_tape(x)
    lam, gx, gr = engine.net.logit_and_grads(tape, r)
    ref_ft, ref_tape = engine.scene.net.feature_term_with_tape(x)
    ref_lam, ref_gx, ref_gr = engine.scene.net.logit_and_grads(ref_tape, r)
    assert torch.allclose(ft, ref_ft, atol=1e-5)
    assert torch.allclose(lam, ref_lam, atol=1e-4)
    assert torch.allclose(gx, ref_gx, atol=1e-4, rtol=1e-4)
    assert torch.allclose(gr, ref_gr, atol=1e-3, rtol=1e-4)
    assert gx.abs().max() > 1e-3 and gr.abs().max() > 1e-3  # not trivially zero


@pytest.mark.parametrize("n", [1, 3, 40, 700])
def test_few_point_bisection_is_the_step_by_step_bisection(engine: Engine, n: int) -> None:
    """Several bisection levels per head pass (few points) give the one-level-per-pass bits."""
    from nerfgrad.model.head import bisection_levels, bisection_radius

    x = torch.rand(n, 3) * 2.8 - 1.4
    with torch.no_grad():
        ft = engine.net.feature_term(engine.net.features(x))
    steps = engine.scene.distance.bisection_steps
    one_level = bisection_radius(engine.net, ft, engine.r_min, engine.r_max, steps, max_rows=1)
    assert bisection_levels(n, steps, 1) == [1] * steps
    for max_rows in (64, 256, 4096):
        assert sum(bisection_levels(n, steps, max_rows)) == steps
        assert torch.equal(bisection_radius(engine.net, ft, engine.r_min, engine.r_max, steps, max_rows), one_level)
    assert max(bisection_levels(1, steps, 64)) > 1  # the few-point path is taken


def test_clamped_distances_get_a_unit_gradient_away_from_the_obstacle(engine: Engine) -> None:
    """Beyond the trained range the bisection distance is flat: the gradient is then the unit
    direction away from the obstacle, not the flat distance's zero derivative. Near a face of the
    box, the face (the exterior is an obstacle) is the nearest obstacle: its gap and normal."""
    far = torch.tensor([[0.5, 0.0, 1.0], [0.5, 1.0, 0.0]])  # > r_max from every demo obstacle and face
    inside = torch.tensor([[0.5, 0.0, 0.05], [0.45, 0.02, 0.0]])  # deep in the first sphere
    for x in (far, inside):
        d, g = engine.gradient(x, "bisection")
        assert ((d == engine.esdf(x, "bisection")) & ((d >= engine.r_max - 1e-4) | (d <= engine.r_min + 1e-4))).all()
        assert torch.allclose(torch.linalg.vector_norm(g, dim=1), torch.ones(2), atol=1e-5)
    near_faces = torch.tensor([[0.5, 0.0, 1.3], [0.5, 1.2, 0.0]])  # 0.2 below the top, 0.3 from the y face
    d, g = engine.gradient(near_faces, "bisection")
    assert torch.allclose(d, torch.tensor([0.2, 0.3]), atol=1e-6)
    assert torch.equal(g, torch.tensor([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0]]))


@pytest.mark.parametrize("k, add_hidden", [(1, (48, 32)), (6, (96,)), (2, (32, 80, 16))])
def test_hand_written_derivatives_for_any_head_and_trunk_widths(k: int, add_hidden: tuple[int, ...]) -> None:
    """Head widths that differ from the trunk's, and skip layers (k=6 reads gamma again at layer 6):
    the hand-written backward must shape every gradient by its own layer, not by a coincidence of
    widths (the served Lego head is 128 wide on a 128-wide trunk)."""
    from nerfgrad.engine import batch_invariant
    from nerfgrad.model.head import GeometryNet, HeadConfig
    from nerfgrad.model.nerf import NerfConfig

    torch.manual_seed(0)
    net = GeometryNet(NerfConfig(depth=8, width=64, pos_freqs=4, dir_freqs=2, skips=(4,)), k,
                      HeadConfig(radius_width=8, add_hidden=add_hidden), radius_scale=2.0).eval()
    fast = batch_invariant(net)
    x = torch.rand(37, 3) * 2 - 1
    r = torch.rand(37) * 0.3 + 0.01
    ft, tape = fast.feature_term_with_tape(x)
    lam, gx, gr = fast.logit_and_grads(tape, r)
    ref_ft, ref_tape = net.feature_term_with_tape(x)
    ref_lam, ref_gx, ref_gr = net.logit_and_grads(ref_tape, r)
    assert torch.allclose(ft, ref_ft, atol=1e-5)
    assert torch.allclose(lam, ref_lam, atol=1e-5)
    assert torch.allclose(gx, ref_gx, atol=1e-5, rtol=1e-4)
    assert torch.allclose(gr, ref_gr, atol=1e-5, rtol=1e-4)
    assert gx.abs().max() > 1e-4 and gr.abs().max() > 1e-4
