"""Hand-computed checks of the motion policies in rmp.py (docs/rmp.md), without a server."""

from __future__ import annotations

import math

import pytest
import torch

from nerfgrad.motion.rmp import (
    RmpInputError,
    RmpParams,
    goal_policy,
    obstacle_policy,
    obstacle_weight,
    resolve,
    rmp_step,
    soft_h,
    soft_normalize,
    unit_normal,
)


P = RmpParams()
T = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731


def test_soft_normalisation_by_hand():
    c = 0.2
    assert soft_h(T(0.0), c).item() == pytest.approx(c * math.log(2.0))
    z = 5.0
    assert soft_h(T(z), c).item() == pytest.approx(z + c * math.log(1.0 + math.exp(-2 * c * z)))
    # s(0) = 0 (smooth at 0), s(v) -> v/|v| far away, and never longer than 1
    assert torch.equal(soft_normalize(torch.zeros(3, dtype=torch.float64), c), torch.zeros(3, dtype=torch.float64))
    v = T(300.0, 400.0, 0.0)
    assert torch.allclose(soft_normalize(v, c), T(0.6, 0.8, 0.0), atol=1e-3)
    big = soft_h(T(-1000.0), c)  # softplus form: no overflow for large negative arguments
    assert torch.isfinite(big)


def test_goal_attractor_force_and_metric_by_hand():
    p = P.replace({"goal_alpha": 2.0, "goal_beta": 3.0, "goal_c": 0.5, "goal_weight": 0.7})
    x, xd, goal = T(1.0, 0.0, 0.0), T(0.0, 1.0, 0.0), T(4.0, 4.0, 0.0)  # goal - x = (3,4,0), |.| = 5
    h5 = 5.0 + 0.5 * math.log(1.0 + math.exp(-2 * 0.5 * 5.0))
    f, A = goal_policy(x, xd, goal, p)
    assert torch.allclose(f, T(2.0 * 3 / h5, 2.0 * 4 / h5 - 3.0, 0.0))
    assert torch.allclose(A, 0.7 * torch.eye(3, dtype=torch.float64))


def test_obstacle_metric_is_zero_beyond_r():
    r = P.obstacle_r
    assert obstacle_weight(T(0.0), r).item() == 1.0
    assert obstacle_weight(T(r / 2), r).item() == pytest.approx(0.25)  # d^2/r^2 - 2d/r + 1 = 1/4 - 1 + 1
    assert obstacle_weight(T(r), r).item() == 0.0
    d = T(r + 1e-6, r + 0.1, 10.0)
    grad = T(0.0, 0.0, 1.0).expand(3, 3)
    xd = T(0.0, 0.0, -1.0).expand(3, 3)  # even when rushing at the obstacle
    _, A = obstacle_policy(xd, d, grad, P)
    assert torch.count_nonzero(A) == 0
    _, A_in = obstacle_policy(xd[:1], T(r / 2), grad[:1], P)
    f_in, _ = obstacle_policy(xd[:1], T(r / 2), grad[:1], P)
    s = soft_normalize(f_in, P.obstacle_c)
    assert torch.allclose(A_in, 0.25 * s[..., :, None] * s[..., None, :])


def test_damping_acts_only_toward_obstacles():
    p = P
    d = T(0.1)
    n = T(0.0, 0.0, 1.0)  # the obstacle is below (-z): grad d points up, away from it
    grad = 5.0 * n  # |grad d| need not be 1: only its direction is used
    alpha_rep = p.obstacle_eta_rep * math.exp(-0.1 / p.obstacle_nu_rep)
    alpha_damp = p.obstacle_eta_damp / (0.1 / p.obstacle_nu_damp + p.obstacle_eps_damp)
    # moving away (+z) and sideways: repulsion only, no damping term
    for xd in (T(0.0, 0.0, 0.7), T(0.4, -0.3, 0.0), T(0.4, 0.0, 0.2)):
        f, _ = obstacle_policy(xd, d, grad, p)
        assert torch.allclose(f, alpha_rep * n)
    # moving toward it at 0.7 with a sideways part: f = alpha_rep n + alpha_damp * 0.7 * 0.7 n; sideways untouched
    f, _ = obstacle_policy(T(0.4, 0.0, -0.7), d, grad, p)
    assert torch.allclose(f, (alpha_rep + alpha_damp * 0.49) * n)


def test_unit_normal_zero_gradient_is_silent():
    assert torch.equal(unit_normal(torch.zeros(2, 3)), torch.zeros(2, 3))
    f, A = obstacle_policy(T(0.0, 0.0, -1.0), T(0.05), torch.zeros(3, dtype=torch.float64), P)
    assert torch.count_nonzero(f) == 0 and torch.count_nonzero(A) == 0


def test_resolve_with_one_policy_returns_its_own_f():
    g = torch.Generator().manual_seed(0)
    f = torch.randn(16, 3, generator=g, dtype=torch.float64)
    M = torch.randn(16, 3, 3, generator=g, dtype=torch.float64)
    A = M @ M.transpose(-1, -2) + 0.1 * torch.eye(3, dtype=torch.float64)  # any SPD metric
    assert torch.allclose(resolve([(f, A)]), f)
    assert torch.allclose(resolve([(f, 2.5 * torch.eye(3, dtype=torch.float64).expand(16, 3, 3))]), f)
    # two policies with metrics I and 3I: the metric-weighted mean
    f2 = torch.randn(16, 3, generator=g, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    assert torch.allclose(resolve([(f, eye), (f2, 3 * eye)]), (f + 3 * f2) / 4)


def test_rmp_step_far_from_obstacles_is_the_goal_attractor():
    x, xd, goal = T(0.0, 0.0, 0.0)[None], T(0.1, 0.0, 0.0)[None], T(1.0, 0.0, 0.0)
    xdd, info = rmp_step(x, xd, goal, T(1.0), T(0.0, 0.0, 1.0)[None], P)
    f_goal, _ = goal_policy(x, xd, goal.expand(1, 3), P)
    assert torch.allclose(xdd, f_goal)
    assert torch.count_nonzero(info["A_obstacle"]) == 0


def test_rmp_step_near_a_wall_by_hand():
    # A wall below, robot at rest, goal straight through the wall: the resolved acceleration
    # along n is the metric-weighted mean of the goal pull and the repulsion.
    p = P
    d = 0.1
    x, xd, goal = torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64), T(0.0, 0.0, -2.0)
    xdd, _ = rmp_step(x, xd, goal, T(d), T(0.0, 0.0, 1.0)[None], p)
    pull = -p.goal_alpha * 2.0 / soft_h(T(2.0), p.goal_c).item()
    rep = p.obstacle_eta_rep * math.exp(-d / p.obstacle_nu_rep)
    sn = rep / soft_h(T(rep), p.obstacle_c).item()  # |s(f_obs)| along n
    w = (1 - d / p.obstacle_r) ** 2 * sn * sn
    expected = (p.goal_weight * pull + w * rep) / (p.goal_weight + w)
    assert torch.allclose(xdd, T(0.0, 0.0, expected))


def test_rmp_step_is_batched_and_sums_several_obstacle_terms():
    g = torch.Generator().manual_seed(1)
    B = 64
    x = torch.randn(B, 3, generator=g)
    xd = torch.randn(B, 3, generator=g)
    goal = torch.randn(B, 3, generator=g)
    d = torch.rand(B, generator=g) * 0.4
    grad = torch.randn(B, 3, generator=g)
    xdd, _ = rmp_step(x, xd, goal, d, grad, P)
    for i in (0, 17, 63):  # a batch row equals the single-state evaluation
        one, _ = rmp_step(x[i:i + 1], xd[i:i + 1], goal[i:i + 1], d[i:i + 1], grad[i:i + 1], P)
        assert torch.allclose(xdd[i], one[0], atol=1e-5)
    # K=2 terms per robot: the same as resolving the goal with both obstacle policies
    d2 = torch.stack([d, d.flip(0)], 1)
    grad2 = torch.stack([grad, grad.flip(0)], 1)
    xdd2, _ = rmp_step(x, xd, goal, d2, grad2, P)
    fa, Aa = obstacle_policy(xd, d, grad, P)
    fb, Ab = obstacle_policy(xd, d.flip(0), grad.flip(0), P)
    assert torch.allclose(xdd2, resolve([goal_policy(x, xd, goal, P), (fa, Aa), (fb, Ab)]), atol=1e-5)


def test_params_round_trip_and_overrides():
    d = P.to_dict()
    assert set(d) == set(RmpParams.names()) and "dt" in d and "obstacle_r" in d
    assert RmpParams.from_dict(d) == P
    q = P.replace({"obstacle_r": 0.25, "dt": 1})
    assert q.obstacle_r == 0.25 and q.dt == 1.0 and isinstance(q.dt, float) and q.goal_alpha == P.goal_alpha
    assert P.replace(None) is P
    assert RmpParams.from_dict({"goal_alpha": 3.0}, partial=True).goal_alpha == 3.0


@pytest.mark.parametrize("bad, words", [
    ({"obstacle_radius": 0.3}, "unknown RMP parameter"),
    ({"goal_alpha": float("nan")}, "finite"),
    ({"obstacle_r": float("inf")}, "finite"),
    ({"obstacle_r": 0.0}, r"in \[1e-06, 1e\+06\] world units"),
    ({"goal_beta": -1.0}, r"in \[0, 1e\+06\] 1/s"),
    ({"goal_alpha": 1e39}, r"in \[0, 1e\+06\] units/s\^2, got 1e\+39"),  # issue 17: was NaN after the resolve
    ({"obstacle_eps_damp": 1e-9}, "obstacle_eps_damp"),
    ({"dt": 1e-300}, r"in \[0.0001, 1\] s"),
    ({"dt": 1e9}, r"in \[0.0001, 1\] s"),
    ({"dt": "0.02"}, "number"),
    ({"goal_c": True}, "number"),
])
def test_params_reject_bad_values(bad, words):
    with pytest.raises(RmpInputError, match=words) as e:
        P.replace(bad)
    assert e.value.field == f"params.{next(iter(bad))}" or e.value.field == "params"


def test_input_errors_are_plain_value_errors_that_name_their_field():
    """The math raises its own ValueError, no service error: the data plane maps it to 422 /
    INVALID_ARGUMENT (tests/test_rest_rmp.py, tests/test_grpc.py check what clients see)."""
    from nerfgrad.validation import ServiceError

    with pytest.raises(RmpInputError) as e:
        P.replace({"goal_c": -1.0})
    assert isinstance(e.value, ValueError) and not isinstance(e.value, ServiceError)
    assert e.value.field == "params.goal_c"
    assert str(e.value) == "RMP parameter 'goal_c' must be in [1e-06, 1e+06] world units, got -1.0"
    assert RmpInputError("x").field is None


def test_params_from_dict_requires_every_key_and_an_object():
    d = P.to_dict()
    del d["dt"]
    with pytest.raises(RmpInputError, match="missing"):
        RmpParams.from_dict(d)
    with pytest.raises(RmpInputError, match="JSON object"):
        RmpParams.from_dict([1, 2])  # type: ignore[arg-type]


def test_goal_metric_blends_from_far_weight_to_near_weight():
    p = RmpParams().replace({"goal_weight": 1.0, "goal_weight_near": 20.0, "goal_sigma": 0.1})
    goal = torch.zeros(1, 3)
    for dist, want in ((0.0, 20.0), (0.1, 1.0 + 19.0 * math.exp(-0.5)), (2.0, 1.0)):
        _, A = goal_policy(torch.tensor([[dist, 0.0, 0.0]]), torch.zeros(1, 3), goal, p)
        assert torch.allclose(A[0], want * torch.eye(3), atol=1e-5), (dist, A[0])
    # equal weights: rmp.md's constant metric
    flat = p.replace({"goal_weight_near": 1.0})
    _, A = goal_policy(torch.zeros(1, 3), torch.zeros(1, 3), goal, flat)
    assert torch.allclose(A[0], torch.eye(3))
