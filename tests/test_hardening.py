"""Issue 17, reproductions 1-4: bounds on every input, a cost estimate, nothing non-finite sent.

Each reproduction is a regression test on both protocols against one live server (REST and gRPC
over real ports: tools.testing.LiveServer over the session's trained scene), answered with a
4xx / non-OK status that names the field, and the server is alive and ready after each. The far
goal also runs against a `nerfgrad serve` subprocess whose address space is capped (4 GiB,
RLIMIT_AS): the old code asked for 14.7 GiB there, so a regression fails this test, not the
machine. The roots are tested directly too: the guide's path shortcut allocates by the grid's
size, never by a start's or goal's distance; the engine's distance outside the box cannot
overflow; the policy stays finite at the ends of every parameter's range.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import sys
import tracemalloc
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import torch
from _problem import problem
from conftest import SCENE

from nerfgrad.serving.batching import BatchConfig
from nerfgrad.engine import Engine
from nerfgrad.motion.guide import FreeSpaceGrid, GuideConfig, PathFollower
from nerfgrad.motion.rmp import PARAM_RANGES, RmpInputError, RmpParams, check_rollout_settings, rmp_step, rollout
from nerfgrad.scene import Scene
from tools.testing import LiveServer, ServerProcess, serve_process
from nerfgrad.validation import (
    MAX_COORDINATE,
    InvalidArgument,
    Limits,
    NonFiniteAnswer,
    TooLarge,
    check_answer,
    check_cost,
    check_in_motion_box,
    motion_box,
    query_cost,
    rollout_cost,
)
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.wire import encode_f32, vec3
from nerfgrad_client.grpc_client import channel_options

START, GOAL = [1.2, 1.2, 1.2], [0.2, 1.2, 1.2]  # free space in the demo scene (bounds [-1.5, 1.5]^3)
PLAN, RMP = f"/scenes/{SCENE}/plan", f"/scenes/{SCENE}/rmp"
BIN = "application/octet-stream"


# --- the roots, in process ---------------------------------------------------------------------

def _sphere_grid() -> FreeSpaceGrid:
    """A 16^3 grid over [-1, 1]^3 around one sphere of radius 0.4 at the origin."""
    cfg = GuideConfig(resolution=16)
    axes = [np.linspace(-1, 1, cfg.resolution)] * 3
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return FreeSpaceGrid([-1, -1, -1], [1, 1, 1], (np.linalg.norm(pts, axis=-1) - 0.4).astype(np.float32), cfg)


@pytest.mark.parametrize("far", [[1e6, 0.0, 0.0], [1e30, 0.0, 0.0], [-3e38, 2e38, 1e38]])
def test_a_far_start_or_goal_costs_the_guide_no_memory(far: list[float]) -> None:
    """Reproduction 1's root: the shortcut sampled every segment whole, so a goal at 1e6 asked for
    14.7 GiB and one at 1e30 broke np.linspace. Now it samples only what lies near the grid."""
    grid = _sphere_grid()
    tracemalloc.start()
    try:
        to_far, from_far = grid.path([0.0, 0.0, 0.9], far), grid.path(far, [0.0, 0.0, -0.9])
        follow = PathFollower([to_far], np.array([far]), grid.config.lookahead)
        target, remaining = follow.step(np.zeros(1, np.int64), np.array([[0.0, 0.0, 0.9]]))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 32 * 2**20, f"{peak / 2**20:.0f} MiB"
    assert np.array_equal(to_far[-1], far) and np.array_equal(from_far[0], far)
    assert np.isfinite(target).all() and np.isfinite(remaining).all()


def test_the_shortcut_still_goes_around_the_obstacle() -> None:
    """Clipping the sampled segments to the box changes nothing inside it: a path through the
    sphere is bent around it, one in its clear sight is straight."""
    grid = _sphere_grid()
    around = grid.path([-0.9, 0.0, 0.0], [0.9, 0.0, 0.0])
    assert len(around) > 2 and (grid.interpolate(around) >= grid.config.clearance).all()
    assert len(grid.path([-0.9, 0.9, 0.9], [0.9, 0.9, 0.9])) == 2
    # a start beyond the box whose straight line misses the sphere: one segment, no detour
    assert len(grid.path([-50.0, 0.9, 0.9], [0.9, 0.9, 0.9])) == 2


def test_the_grid_distance_outside_its_box_is_the_served_bound() -> None:
    grid = _sphere_grid()
    inside = grid.interpolate(np.array([[1.0, 0.0, 0.0]]))[0]
    far = grid.interpolate(np.array([[4.0, 0.0, 0.0], [1e30, 0.0, 0.0]]))
    assert far[0] == pytest.approx(math.hypot(inside, 3.0), rel=1e-6) and far[1] == pytest.approx(1e30)


@pytest.mark.parametrize("x", [1e19, 3e19, 1e20, 3e38])
def test_the_distance_outside_the_box_does_not_overflow(engine: Engine, x: float) -> None:
    """Reproduction 2's root: |x - p|^2 overflowed float32 from ~1.8e19 (distance inf, and a 500
    over JSON). Computed in float64 and rounded once, it is finite up to float32's range. Outside
    the box is an obstacle (decision 0017): the bisection distance is r_min there, its gradient
    straight back into the box, and the signed logit distance about -|x - p|."""
    pts = np.array([[x, 0.0, 0.0], [0.0, -x, 0.0]], np.float32)
    d, g = engine.gradient(pts)
    assert torch.isfinite(d).all() and torch.isfinite(g).all()
    assert torch.allclose(d, torch.tensor(engine.r_min, dtype=torch.float32).expand(2))
    assert torch.allclose(g, torch.tensor([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), atol=1e-6)
    assert torch.isfinite(engine.esdf(pts)).all()
    logit = engine.esdf(pts, "logit")
    assert torch.isfinite(logit).all()
    assert torch.allclose(logit, -torch.tensor(np.float32(x) - 1.5).expand(2), rtol=1e-5)


def test_the_policy_is_finite_at_the_ends_of_every_parameter_range() -> None:
    """Reproduction 3's root: the ranges are tight enough that the float32 policy stays finite at
    their ends, with positions in the motion region, speeds up to 1e6 units/s and distances
    from deep inside an obstacle (a signed distance) to far away."""
    rng = np.random.default_rng(0)
    names = RmpParams.names()
    for _ in range(300):
        kw = {}
        for n in names:
            r = PARAM_RANGES[n]
            kw[n] = [r.hi, getattr(RmpParams(), n), r.hi if r.open_lo else r.lo][rng.integers(3)]
        p = RmpParams(**kw)
        x = torch.tensor(rng.uniform(-4.5, 4.5, (32, 3)), dtype=torch.float32)
        goal = x + torch.tensor(rng.normal(0, 1, (32, 3)) * 10 ** rng.uniform(-8, 0.5, (32, 1)), dtype=torch.float32)
        v = torch.tensor(rng.choice([-1e6, 0.0, 1e-3, 1e6], (32, 3)), dtype=torch.float32)
        d = torch.tensor(rng.choice([-50.0, -1.0, 0.0, 1e-6, 0.0075, 0.3, 5.0], 32), dtype=torch.float32)
        grad = torch.nn.functional.normalize(torch.randn(32, 3), dim=-1)
        grad[:4] = 0
        a, _ = rmp_step(x, v, goal, d, grad, p)
        assert torch.isfinite(a).all(), kw


@pytest.mark.parametrize("kw,field", [
    (dict(dt=1e-300), "dt"), (dict(dt=1e9), "dt"), (dict(dt=0.0), "dt"), (dict(dt=math.nan), "dt"),
    (dict(tolerance=0.0), "tolerance"), (dict(tolerance=1e7), "tolerance"),
    (dict(max_steps=100_001), "max_steps"), (dict(max_steps=-1), "max_steps"),
])
def test_rollout_settings_have_both_bounds(kw: dict, field: str) -> None:
    with pytest.raises(RmpInputError) as e:
        check_rollout_settings(**{"dt": 0.02, **kw})
    assert e.value.field == field


def test_a_stall_window_beyond_every_step_does_not_overflow() -> None:
    """Reproduction 4's root: ceil(stall_time/dt) was compared as a tensor, an OverflowError for
    a 301-digit window; it is capped at the steps there are."""
    far = lambda x: (torch.full((x.shape[0],), 10.0), torch.zeros(x.shape[0], 3))  # noqa: E731
    res = rollout(far, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], RmpParams(), dt=1e-4, stall_time=1e300, max_steps=3)
    assert res.status == ["max_steps"]


def test_motion_box_and_cost_estimates(scene: Scene) -> None:
    lo, hi = motion_box(scene)
    assert np.allclose(lo, -4.5) and np.allclose(hi, 4.5)
    # a tick's few points take plain Python, many take numpy: the same points pass, the same fail
    for n in (1, 2, 4, 5, 64):
        inside = np.full((n, 3), 4.5, np.float32)
        assert check_in_motion_box(scene, inside, "position") is inside
        for i, j, v in ((0, 0, -4.51), (n - 1, 2, 4.51)):
            bad = inside.copy()
            bad[i, j] = v
            with pytest.raises(InvalidArgument, match=rf"position\[{i}\] = .* outside the region motion"):
                check_in_motion_box(scene, bad, "position")
    steps = scene.distance.bisection_steps
    assert query_cost(scene, "occupancy", 10).evaluations == 10
    assert query_cost(scene, "esdf", 10).evaluations == 10 * steps
    assert query_cost(scene, "esdf", 10, "logit").evaluations == 10
    assert query_cost(scene, "gradient", 10).evaluations == 10 * (steps + 3)
    guided, pure = rollout_cost(scene, 99, "grid", 1000), rollout_cost(scene, 99, "none", 1000)
    assert guided.evaluations == pure.evaluations + 1000 and guided.bytes > pure.bytes > 100 * 1000
    # the defaults admit everything the other limits admit: 100,000 points, 100,000 steps
    check_cost(query_cost(scene, "gradient", Limits().max_points), Limits(), "points", "q")
    check_cost(rollout_cost(scene, 100_000, "grid", 48 ** 3), Limits(), "max_steps", "r")
    with pytest.raises(TooLarge, match="estimated to cost 2,300 point evaluations") as e:
        check_cost(query_cost(scene, "gradient", 100), Limits(max_request_evaluations=1000), "points", "a query")
    assert e.value.field == "points" and (e.value.http_status, e.value.grpc_code) == (413, "RESOURCE_EXHAUSTED")
    with pytest.raises(TooLarge, match="--max-request-bytes"):
        check_cost(query_cost(scene, "esdf", 100), Limits(max_request_bytes=1000), "points", "a query")


def test_a_non_finite_answer_is_an_error_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    check_answer("esdf on x", distance=np.ones(3, np.float32), gradient=np.zeros((3, 3)))
    with caplog.at_level(logging.WARNING, logger="nerfgrad"), pytest.raises(NonFiniteAnswer) as e:
        check_answer("gradient on x", distance=np.ones(3), gradient=np.array([[0, 0, 0], [0, np.nan, 0], [0, 0, 0]]))
    assert e.value.field == "gradient" and "'gradient'[1][1] is not finite" in e.value.detail
    assert (e.value.http_status, e.value.grpc_code) == (422, "INVALID_ARGUMENT")
    assert [r.message for r in caplog.records].count(caplog.records[-1].message) == 1
    assert "gradient on x" in caplog.records[-1].message


# --- both protocols, one live server -------------------------------------------------------------

@pytest.fixture(scope="module")
def server(scenes_dir: Path):
    with LiveServer(scenes_dir, batch=BatchConfig(threads=1, max_wait_us=0)) as srv:
        yield srv


@pytest.fixture(scope="module")
def rest(server: LiveServer):
    with httpx.Client(base_url=server.http_url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def stub(server: LiveServer):
    channel = grpc.insecure_channel(server.grpc_target, options=channel_options())
    yield pb_grpc.GeometryStub(channel)
    channel.close()


def _alive(rest: httpx.Client, stub: pb_grpc.GeometryStub) -> None:
    """The server still serves both protocols, and says it is ready."""
    assert rest.get("/readyz").status_code == 200
    assert rest.post(f"/scenes/{SCENE}/esdf", json={"points": [[0.0, 0.0, 0.0]]}).status_code == 200
    assert len(stub.Esdf(pb.EsdfRequest(scene=SCENE, points=encode_f32(np.zeros((1, 3)))), timeout=30).distance) == 4


def _rpc_error(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        out = call()
        if not isinstance(out, (pb.EsdfResponse, pb.GradientResponse, pb.OccupancyResponse, pb.RmpStepResponse)):
            list(out)  # a stream: the error comes with its messages
    return e.value


def _plan_stream(stub: pb_grpc.GeometryStub, *messages: pb.PlanRequest):
    q: queue.SimpleQueue = queue.SimpleQueue()
    for m in messages:
        q.put(m)
    q.put(None)
    return stub.Plan(iter(q.get, None), timeout=60)


def _states(position, goal, velocity=(0.0, 0.0, 0.0)) -> list[pb.RobotState]:
    return [pb.RobotState(position=vec3(position), velocity=vec3(velocity), goal=vec3(goal))]


@pytest.mark.e2e
@pytest.mark.parametrize("far", [[1e4, 0.0, 0.0], [1e6, 0.0, 0.0], [1e30, 0.0, 0.0], [0.0, 0.0, -4.6]])
def test_a_far_goal_is_refused_naming_it(rest, stub, far: list[float]) -> None:
    """Reproduction 1: /plan with goal [1e6, 0, 0] grew the server to 23 GB; [1e30, 0, 0] was a 500.
    Goals lie within the scene's box plus one box size ([-4.5, 4.5]^3 here) on every route."""
    for path, body in ((PLAN, {"start": START, "goal": far, "max_steps": 20}),
                       (RMP, {"position": START, "goal": far})):
        # beyond +-1e6 a coordinate is out of any query's bound; nearer, the region's is named
        words = ("beyond the bound",) if far[0] > MAX_COORDINATE else ("outside the region motion requests may use",
                                                                        "[-4.5, -4.5, -4.5] .. [4.5, 4.5, 4.5]")
        p = problem(rest.post(path, json=body), 422, "goal[0]", *words)
        assert p["field"] == "goal" and p["code"] == "INVALID_ARGUMENT"
    for call in (lambda: stub.Rollout(pb.RolloutRequest(scene=SCENE, start=vec3(START), goal=vec3(far), max_steps=20),
                                      timeout=60),
                 lambda: stub.RmpStep(pb.RmpStepRequest(scene=SCENE, states=_states(START, far)), timeout=30),
                 lambda: _plan_stream(stub, pb.PlanRequest(scene=SCENE, position=vec3(START), goal=vec3(far)))):
        e = _rpc_error(call)
        assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "goal[0]" in e.details(), e.details()
    _alive(rest, stub)


@pytest.mark.e2e
def test_far_starts_and_positions_are_refused_naming_them(rest, stub) -> None:
    p = problem(rest.post(PLAN, json={"start": [0.0, 5.0, 0.0], "goal": GOAL}), 422, "outside the region")
    assert p["field"] == "start"
    p = problem(rest.post(RMP, json={"states": [{"position": START, "goal": GOAL},
                                                {"position": [0.0, 0.0, 1e5], "goal": GOAL}]}), 422, "[1]")
    assert p["field"] == "states.position"
    p = problem(rest.post(RMP, json={"position": START, "velocity": [2e6, 0, 0], "goal": GOAL}), 422,
                "beyond the bound of +-1e+06 units/s")
    assert p["field"] == "velocity"
    e = _rpc_error(lambda: stub.Rollout(pb.RolloutRequest(scene=SCENE, start=vec3([9.0, 0, 0]), goal=vec3(GOAL)),
                                        timeout=60))
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "start[0]" in e.details()
    # a later tick of a Plan stream that leaves the region: answered up to there, then refused
    call = _plan_stream(stub, pb.PlanRequest(scene=SCENE, position=vec3(START), goal=vec3(GOAL), guide="none"),
                        pb.PlanRequest(position=vec3([0.0, 0.0, 1e9])))
    assert next(call).seq == 0
    with pytest.raises(grpc.RpcError) as e:
        next(call)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "position[0]" in e.value.details()
    _alive(rest, stub)


@pytest.mark.e2e
def test_a_goal_beyond_the_scanned_box_but_within_the_margin_is_planned(rest, stub) -> None:
    """Start or goal outside the scene's bounds (the guide grid's box), inside the margin: answered,
    not refused. The box's exterior is an obstacle (decision 0017), so a start out there is in
    collision at once, and a robot sent toward a goal out there never gets past the box's face."""
    body = {"start": [1.2, 1.2, 3.5], "goal": [-4.0, 1.2, 1.2], "max_steps": 50}
    r = rest.post(PLAN, json=body)
    assert r.status_code == 200, r.text
    assert (r.json()["status"], r.json()["steps"]) == ("collided", 0) and np.isfinite(r.json()["positions"]).all()
    out = list(stub.Rollout(pb.RolloutRequest(scene=SCENE, start=vec3(body["start"]), goal=vec3(body["goal"]),
                                              max_steps=50), timeout=60))
    assert (out[-1].summary.status, out[-1].summary.steps) == ("collided", 0)
    inside = {"start": [1.2, 1.2, 1.2], "goal": [-4.0, 1.2, 1.2], "max_steps": 200}
    r = rest.post(PLAN, json=inside)
    assert r.status_code == 200, r.text
    pos = np.asarray(r.json()["positions"])
    assert np.isfinite(pos).all() and pos[:, 0].min() > -1.5 - 0.05  # at most one step's overshoot past the face


@pytest.mark.e2e
@pytest.mark.parametrize("x", [1e7, 1e19, 3e19, 1e20])
def test_far_query_points_are_refused_on_every_encoding(rest, stub, x: float) -> None:
    """Reproduction 2: [[1e20, 0, 0]] was a 500 over JSON (json.dumps of inf) and answered OK with
    distance inf over binary REST and gRPC. Query points lie within +-1e6 world units."""
    pts = np.array([[0.0, 0.0, 0.0], [x, 0.0, 0.0]], np.float32)
    for kind in ("esdf", "gradient", "occupancy"):
        body = {"points": pts.tolist(), **({"radius": 0.05} if kind == "occupancy" else {})}
        p = problem(rest.post(f"/scenes/{SCENE}/{kind}", json=body), 422, "points[1][0]", "beyond the bound of +-1e+06")
        assert p["field"] == "points"
        r = rest.post(f"/scenes/{SCENE}/{kind}" + ("?radius=0.05" if kind == "occupancy" else ""),
                      content=pts.astype("<f4").tobytes(), headers={"content-type": BIN, "x-shape": "2,3", "accept": BIN})
        assert problem(r, 422, "points[1][0]")["field"] == "points"
    for call in (lambda: stub.Esdf(pb.EsdfRequest(scene=SCENE, points=encode_f32(pts)), timeout=30),
                 lambda: stub.Gradient(pb.GradientRequest(scene=SCENE, points=encode_f32(pts)), timeout=30),
                 lambda: stub.Occupancy(pb.OccupancyRequest(scene=SCENE, points=encode_f32(pts), radius=0.05),
                                        timeout=30)):
        e = _rpc_error(call)
        assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "points[1][0]" in e.details()
    _alive(rest, stub)


@pytest.mark.e2e
def test_a_point_on_the_bound_gets_a_finite_answer(rest, stub) -> None:
    pts = [[MAX_COORDINATE, 0.0, 0.0], [0.0, -MAX_COORDINATE, MAX_COORDINATE]]
    r = rest.post(f"/scenes/{SCENE}/gradient", json={"points": pts})
    assert r.status_code == 200, r.text
    assert r.json()["distance"][0] == pytest.approx(0.0075)  # r_min: the box's exterior is an obstacle
    g = stub.Gradient(pb.GradientRequest(scene=SCENE, points=encode_f32(np.array(pts))), timeout=30)
    assert np.isfinite(np.frombuffer(g.distance, "<f4")).all() and np.isfinite(np.frombuffer(g.gradient, "<f4")).all()


@pytest.mark.e2e
@pytest.mark.parametrize("name,value", [("goal_alpha", 1e39), ("goal_alpha", 1e7), ("obstacle_eta_damp", 1e300),
                                        ("goal_sigma", 1e-300), ("obstacle_eps_damp", 0.0)])
def test_out_of_range_parameters_are_refused(rest, stub, name: str, value: float) -> None:
    """Reproduction 3: "params": {"goal_alpha": 1e39} on /rmp was a 500 over REST, NaN over gRPC."""
    field = f"params.{name}"
    for path, body in ((RMP, {"position": START, "goal": GOAL, "params": {name: value}}),
                       (PLAN, {"start": START, "goal": GOAL, "max_steps": 5, "params": {name: value}})):
        p = problem(rest.post(path, json=body), 422, f"RMP parameter '{name}' must be in [")
        assert p["field"] == field
    params = pb.RmpParams(**{name: value})
    for call in (lambda: stub.RmpStep(pb.RmpStepRequest(scene=SCENE, states=_states(START, GOAL), params=params),
                                      timeout=30),
                 lambda: stub.Rollout(pb.RolloutRequest(scene=SCENE, start=vec3(START), goal=vec3(GOAL), max_steps=5,
                                                        params=params), timeout=60),
                 lambda: _plan_stream(stub, pb.PlanRequest(scene=SCENE, position=vec3(START), goal=vec3(GOAL),
                                                           params=params))):
        e = _rpc_error(call)
        assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and f"'{name}' must be in [" in e.details()
    _alive(rest, stub)


@pytest.mark.e2e
def test_parameters_at_their_upper_bounds_get_finite_answers(rest, stub) -> None:
    top = {n: PARAM_RANGES[n].hi for n in ("goal_alpha", "goal_beta", "obstacle_eta_rep", "obstacle_eta_damp")}
    r = rest.post(RMP, json={"position": START, "velocity": [1e6, -1e6, 1e6], "goal": GOAL, "params": top})
    assert r.status_code == 200, r.text
    assert np.isfinite(r.json()["acceleration"]).all()
    out = stub.RmpStep(pb.RmpStepRequest(scene=SCENE, states=_states(START, GOAL, [1e6, -1e6, 1e6]),
                                         params=pb.RmpParams(**top)), timeout=30)
    a = out.results[0].acceleration
    assert all(math.isfinite(v) for v in (a.x, a.y, a.z))


@pytest.mark.e2e
@pytest.mark.parametrize("extra,field", [({"dt": 1e-300}, "dt"), ({"dt": 1e9}, "dt"), ({"dt": 2.0}, "dt"),
                                         ({"tolerance": 1e7}, "tolerance"), ({"tolerance": 1e-320}, None),
                                         ({"max_steps": 100_001}, "max_steps"),
                                         ({"params": {"dt": 1e-300}}, "params.dt")])
def test_dt_tolerance_and_max_steps_have_both_bounds(rest, stub, extra: dict, field: str | None) -> None:
    """Reproduction 4: "dt": 1e-300 was an OverflowError (500 / INTERNAL); "dt": 1e9 was answered
    with positions around -7e17. (A tolerance of 1e-320 is positive, so allowed: never reached.)"""
    body = {"start": START, "goal": GOAL, "max_steps": 5, "guide": "none", **extra}
    r = rest.post(PLAN, json=body)
    if field is None:
        assert r.status_code == 200 and r.json()["status"] == "max_steps"
        return
    assert problem(r, 422, "must be")["field"] == field
    kw = {k: v for k, v in extra.items() if k != "params"}
    req = pb.RolloutRequest(scene=SCENE, start=vec3(START), goal=vec3(GOAL), guide="none",
                            params=pb.RmpParams(**extra.get("params", {})), **{"max_steps": 5, **kw})
    e = _rpc_error(lambda: stub.Rollout(req, timeout=60))
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and field.split(".")[-1] in e.details()
    _alive(rest, stub)


@pytest.mark.e2e
def test_a_diverging_rollout_ends_with_a_clear_error(rest, stub) -> None:
    """A damping gain that the explicit integrator cannot follow at this dt (beta dt = 20000)
    blows the robot away within a few steps: it leaves the box, whose exterior is an obstacle
    (decision 0017), so the rollout ends "collided" there with finite states, before the
    integration can reach the coordinate bound. (The guard that refuses a rollout beyond that
    bound as diverged stays, as defence in depth: since the exterior rule, the first step out of
    the box ends a rollout, and one step cannot cross the bound within the parameters' ranges.)"""
    body = {"start": START, "goal": GOAL, "max_steps": 200, "guide": "none", "params": {"goal_beta": 1e6}}
    r = rest.post(PLAN, json=body)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "collided" and r.json()["steps"] < 10
    assert np.isfinite(r.json()["positions"]).all() and np.isfinite(r.json()["velocities"]).all()
    out = list(stub.Rollout(pb.RolloutRequest(scene=SCENE, start=vec3(START), goal=vec3(GOAL), max_steps=200,
                                              guide="none", params=pb.RmpParams(goal_beta=1e6)), timeout=60))
    assert out[-1].summary.status == "collided"
    _alive(rest, stub)


@pytest.mark.e2e
def test_a_request_over_the_cost_budget_is_refused_before_any_work(server, rest, stub, monkeypatch) -> None:
    service = server.service
    monkeypatch.setattr(service, "limits", Limits(max_points=1000, max_request_evaluations=5000))
    calls = service.stats()[SCENE]["engine_calls"]
    pts = np.zeros((300, 3), np.float32)  # 300 bisection gradients: ~7,000 evaluations
    p = problem(rest.post(f"/scenes/{SCENE}/gradient", json={"points": pts.tolist()}), 413, "estimated to cost",
                "--max-request-evaluations")
    assert p["field"] == "points" and p["code"] == "RESOURCE_EXHAUSTED"
    p = problem(rest.post(PLAN, json={"start": START, "goal": GOAL, "max_steps": 10}), 413, "a rollout of 10 steps")
    assert p["field"] == "max_steps"
    p = problem(rest.post(RMP, json={"states": [{"position": START, "goal": GOAL}] * 300}), 413, "300 robots")
    assert p["field"] == "states"
    for call in (lambda: stub.Gradient(pb.GradientRequest(scene=SCENE, points=encode_f32(pts)), timeout=30),
                 lambda: stub.Rollout(pb.RolloutRequest(scene=SCENE, start=vec3(START), goal=vec3(GOAL), max_steps=10),
                                      timeout=60)):
        assert _rpc_error(call).code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert service.stats()[SCENE]["engine_calls"] == calls and service.motion.admitted_rollouts == 0
    monkeypatch.undo()
    _alive(rest, stub)


@pytest.mark.e2e
def test_a_non_finite_answer_is_never_sent(server, rest, stub, monkeypatch, caplog) -> None:
    """Should the arithmetic break down all the same, the answer is a 422 naming its field, not
    NaN over binary or gRPC, nor a 500 over JSON."""
    engine = server.service.batcher(SCENE).engine
    real = engine.esdf
    monkeypatch.setattr(engine, "esdf", lambda pts, method=None: real(pts, method) * float("inf"))
    with caplog.at_level(logging.WARNING, logger="nerfgrad"):
        p = problem(rest.post(f"/scenes/{SCENE}/esdf", json={"points": [[0.5, 0.5, 0.5]]}), 422, "is not finite")
        assert p["field"] == "distance" and p["title"] == "Answer not finite"
        r = rest.post(f"/scenes/{SCENE}/esdf", content=np.zeros((1, 3), "<f4").tobytes(),
                      headers={"content-type": BIN, "x-shape": "1,3", "accept": BIN})
        problem(r, 422, "is not finite")
        e = _rpc_error(lambda: stub.Esdf(pb.EsdfRequest(scene=SCENE, points=encode_f32(np.zeros((1, 3)))), timeout=30))
        assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "not finite" in e.details()
    assert sum("non-finite answer" in r.message for r in caplog.records) == 3  # once per request
    monkeypatch.undo()
    _alive(rest, stub)


# --- the far goal under a memory cap, in a real `nerfgrad serve` ---------------------------------

def test_a_capped_process_sets_its_own_cap_and_no_python_runs_in_a_fork(tmp_path: Path) -> None:
    """ServerProcess's memory cap is the command's own RLIMIT_AS, set by the process that then
    becomes the command (the same pid, so stop()'s signals reach it), and no Python of this process
    runs in a fork of it: a preexec_fn did, and grpc's at-fork handlers once aborted a capped
    server before it started (CI, exit -6)."""
    marker, armed = tmp_path / "forked", [True]

    def in_child() -> None:  # at-fork hooks cannot be removed: disarmed after the test
        if armed[0]:
            marker.write_text("Python ran in a fork of the test process")

    os.register_at_fork(after_in_child=in_child)
    cap = 3 * 2**30
    try:
        p = ServerProcess([sys.executable, "-c", "import os, resource; print(os.getpid(), *resource.getrlimit("
                           "resource.RLIMIT_AS))"], port=1, capture=True, memory_cap_bytes=cap).start()
        assert p.proc.wait(timeout=60) == 0, p.output()
    finally:
        armed[0] = False
    pid, soft, hard = map(int, p.output().split())
    assert pid == p.proc.pid and soft == hard == cap
    assert not marker.exists()


@pytest.mark.e2e
@pytest.mark.slow
def test_a_far_goal_under_a_memory_cap(scenes_dir: Path) -> None:
    """Reproduction 1 as it was found: a subprocess capped at 4 GiB of address space (the server
    needs ~1.7 GiB), so the 14.7 GiB the old shortcut asked for would be a MemoryError there."""
    with serve_process(scenes_dir, memory_cap_bytes=4 * 2**30, capture=True) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=120) as rest:
        channel = grpc.insecure_channel(srv.grpc_target, options=channel_options())
        stub = pb_grpc.GeometryStub(channel)
        try:
            for far in ([1e6, 0.0, 0.0], [1e30, 0.0, 0.0]):
                p = problem(rest.post(PLAN, json={"start": START, "goal": far, "max_steps": 20}), 422, "goal[0]")
                assert p["field"] == "goal"
                e = _rpc_error(lambda: stub.Rollout(pb.RolloutRequest(scene=SCENE, start=vec3(START), goal=vec3(far),
                                                                      max_steps=20), timeout=120))
                assert e.code() == grpc.StatusCode.INVALID_ARGUMENT
            # the farthest goal allowed, guided (the grid is built here, under the cap)
            r = rest.post(PLAN, json={"start": START, "goal": [-4.5, -4.5, -4.5], "max_steps": 20})
            assert r.status_code == 200, r.text
            _alive(rest, stub)
        finally:
            channel.close()
        assert srv.proc.poll() is None, srv.output()
