"""The head's distance math: calibration, the encoding low-pass folded into the trunk, and the
bisection distance and its IFT gradient on a head trained here (seconds) on an analytic sphere."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nerfgrad.pipeline.evaluate import fit_logit_calibration, logit_method
from nerfgrad.groundtruth import AnalyticTruth, Sphere
from nerfgrad.pipeline.training import train_head
from nerfgrad.model.config import HeadTrainConfig, Normalisation, RadiusRange
from nerfgrad.model.head import HeadConfig, Trunk, bisection_distance_and_gradient, encoding_attenuation, fit_affine
from nerfgrad.model.nerf import NeRF, NerfConfig

SPHERE_R = 0.6


def test_fit_affine_recovers_a_known_map() -> None:
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(500, generator=g) * 4
    scale, offset = fit_affine(logits, 0.037 * (-logits) + 0.21)
    assert scale == pytest.approx(0.037, abs=1e-6) and offset == pytest.approx(0.21, abs=1e-6)  # float32 inputs
    noisy = 0.05 * (-logits) - 0.1 + 0.001 * torch.randn(500, generator=g)
    scale, offset = fit_affine(logits, noisy)
    assert scale == pytest.approx(0.05, abs=2e-4) and offset == pytest.approx(-0.1, abs=2e-4)


def test_encoding_attenuation_values() -> None:
    a = encoding_attenuation(4, 0.1)
    assert a.shape == (3 * (1 + 2 * 4),)
    np.testing.assert_allclose(a[:3], 1.0)
    for l in range(4):
        np.testing.assert_allclose(a[3 + 6 * l: 9 + 6 * l], np.exp(-0.5 * (2.0 ** l * 0.1) ** 2), rtol=1e-6)
    np.testing.assert_allclose(encoding_attenuation(10, 0.0), 1.0)
    with pytest.raises(ValueError):
        encoding_attenuation(4, -0.1)


@pytest.mark.parametrize("k", [2, 6, 8])
def test_trunk_folds_the_low_pass_exactly(k: int) -> None:
    torch.manual_seed(0)
    nerf = NeRF(NerfConfig(width=32))
    x = torch.rand(64, 3) * 3 - 1.5
    assert torch.equal(Trunk.from_nerf(nerf, k)(x), nerf.trunk_features(x, k))  # sigma 0: the NeRF's layers
    sigma = 0.05
    enc = nerf.embed_pos(x) * encoding_attenuation(nerf.config.pos_freqs, sigma)
    h = enc
    for i in range(k):  # the NeRF's layers reading the attenuated encoding (skip included for k > 5)
        if i > 0 and (i - 1) in nerf.config.skips:
            h = torch.cat((enc, h), dim=-1)
        h = torch.relu(nerf.pts_linears[i](h))
    torch.testing.assert_close(Trunk.from_nerf(nerf, k, sigma)(x), h, rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def sphere_head():
    """A random width-64 NeRF trunk (k=2, encoding low-passed) and a head trained ~1500 steps on a sphere."""
    torch.manual_seed(0)
    nerf = NeRF(NerfConfig(width=64))
    truth = AnalyticTruth([Sphere((0.0, 0.0, 0.0), SPHERE_R)])
    norm = Normalisation(centre=(0.0, 0.0, 0.0), scale=1.5)
    cfg = HeadTrainConfig(k=2, head=HeadConfig(16, (64, 64)), epochs=15, batches_per_epoch=100, lr=1e-2,
                          lr_final=1e-4, encoding_sigma=0.4, seed=0, threads=1)
    net, _ = train_head(nerf, truth, norm, cfg, progress=False)
    return net, truth, norm, cfg


def _shell_points(n: int, seed: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Points at a known distance 0.05..0.3 outside the sphere, and their outward directions."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    d = rng.uniform(0.05, 0.3, n)
    return torch.from_numpy(u * (SPHERE_R + d[:, None])).float(), d, u


@pytest.mark.slow
def test_bisection_recovers_the_analytic_distance_and_its_gradient(sphere_head) -> None:
    net, _, norm, cfg = sphere_head
    rr = RadiusRange.of(norm, cfg)
    x, true_d, outward = _shell_points(2000, seed=1)
    d, g = bisection_distance_and_gradient(net, x, rr.lo, rr.hi, 16, need_grad=True)
    err = np.abs(d.numpy() - true_d)
    # a working head + bisection lands within ~0.03; a flipped comparison or a wrong radius scale
    # clamps to the range ends or doubles distances (errors >= 0.15)
    assert err.mean() < 0.06 and np.median(err) < 0.05, (err.mean(), np.median(err))
    cos = (g.numpy() * outward).sum(-1) / np.linalg.norm(g.numpy(), axis=-1)
    assert np.median(cos) > 0.85  # the IFT gradient points away from the sphere


@pytest.mark.slow
def test_bisection_clamps_to_the_trained_range(sphere_head) -> None:
    net, _, norm, cfg = sphere_head
    rr = RadiusRange.of(norm, cfg)
    x = torch.tensor([[0.0, 0.0, 0.0], [1.45, 1.45, 1.45]])  # deep inside; ~1.9 from the surface
    d, _ = bisection_distance_and_gradient(net, x, rr.lo, rr.hi, 16, need_grad=False)
    assert d[0] == pytest.approx(rr.lo, abs=1e-5) and d[1] == pytest.approx(rr.hi, abs=1e-5)


@pytest.mark.slow
def test_logit_calibration_is_positive_and_metric_on_the_sphere(sphere_head) -> None:
    net, truth, norm, cfg = sphere_head
    rr = RadiusRange.of(norm, cfg)
    cal, table = fit_logit_calibration(net, truth, norm, rr, [0.0375, 0.15, 0.3], n=20000, seed=2)
    assert cal.scale > 0 and len(table) == 3 and cal.radius in (0.0375, 0.15, 0.3)
    assert min(row["val_mae_band"] for row in table) == pytest.approx(
        next(row["val_mae_band"] for row in table if row["radius"] == cal.radius))
    x, true_d, _ = _shell_points(2000, seed=3)
    d, g = logit_method(net, cal)(x, True)
    assert np.abs(d.numpy() - true_d).mean() < 0.08  # affine in the logit: coarser than bisection
    assert g.shape == (2000, 3)


def test_a_slope_penalty_flattens_the_served_distance_where_it_is_too_steep() -> None:
    """HeadTrainConfig.slope_penalty: the same demo head trained with it has a much smaller
    steepest slope of its bisection distance near the obstacles (what a client cache's Lipschitz
    bound is made from), at nearly the same held-out accuracy; off, the record is the old one."""
    from dataclasses import replace

    from nerfgrad.pipeline.demo import DEMO_TRUTH
    from nerfgrad.pipeline.training import accuracy

    torch.manual_seed(0)
    nerf, norm = NeRF(NerfConfig(width=64, pos_freqs=4)), Normalisation()
    base = HeadTrainConfig(k=2, head=HeadConfig(radius_width=8, add_hidden=(64, 64)), batches_per_epoch=100,
                           epochs=6, lr=3e-3, lr_final=3e-4, seed=0, threads=1)
    assert "slope_penalty" not in base.to_dict() and replace(base, slope_penalty=1.0).to_dict()["slope_limit"] == 1.0
    x = norm.to_world(np.random.default_rng(3).uniform(-1, 1, (40000, 3)))
    d = DEMO_TRUTH.signed_distance(x)
    x = torch.from_numpy(x[(d > 0.02) & (d < 0.3)]).float()
    r_lo, r_hi = base.r_min * norm.scale, base.r_max * norm.scale
    steepest, acc = {}, {}
    for w in (0.0, 1.0):
        net, _ = train_head(nerf, DEMO_TRUTH, norm, replace(base, slope_penalty=w), progress=False)
        dist, g = bisection_distance_and_gradient(net, x, r_lo, r_hi, 16, True)
        n = g.norm(dim=1)[dist < 0.9 * r_hi]
        steepest[w], acc[w] = float(torch.quantile(n, 0.99)), accuracy(net, DEMO_TRUTH, norm, base, n=20000)
    assert steepest[1.0] < 0.7 * steepest[0.0]
    assert acc[1.0] > acc[0.0] - 0.02
