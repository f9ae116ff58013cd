"""The gRPC API end to end over real ports: every RPC, status codes, streams, cancellation,
deadlines, health, reflection, the rollout pool (over REST too: full is 503 / UNAVAILABLE, a
client that goes stops its rollout), and `nerfgrad serve` draining on SIGTERM.

The server is the real one (tools.testing.LiveServer: GeometryService + GrpcServer + uvicorn
on free ports) over the session's trained test scene (conftest.py); the scene is also served as a copy
that uses the logit distance, which is several times cheaper per call, for the long stream.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import shutil
import signal
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from _problem import problem as _problem
from conftest import SCENE
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from prometheus_client import REGISTRY

from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.motion import MAX_ROLLOUT_STEPS, MotionConfig
from nerfgrad.motion.rmp import RmpParams, rmp_step
from tools.testing import LiveServer, http_ready, serve_process, wait_until
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.wire import decode_f32, encode_f32, vec3
from nerfgrad_client.grpc_client import channel_options

FAST = "spheres-logit"

pytestmark = pytest.mark.e2e  # every test here talks to a live server over real ports


@pytest.fixture(scope="module")
def served_dir(scenes_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test scene, plus a copy of it named FAST whose default distance is the logit one."""
    d = tmp_path_factory.mktemp("grpc-scenes")
    shutil.copytree(scenes_dir / SCENE, d / SCENE)
    shutil.copytree(scenes_dir / SCENE, d / FAST)
    meta = json.loads((d / FAST / "scene.json").read_text())
    meta["name"], meta["distance"]["method"] = FAST, "logit"
    (d / FAST / "scene.json").write_text(json.dumps(meta))
    return d


@pytest.fixture(scope="module")
def server(served_dir: Path):
    # max_wait_us=0: these tests mostly send one call at a time, which should not sit out a
    # batching window (requests already queued still merge)
    with LiveServer(served_dir, batch=BatchConfig(threads=1, max_wait_us=0), http=False) as srv:
        yield srv


@pytest.fixture(scope="module")
def stub(server: LiveServer):
    channel = grpc.insecure_channel(server.grpc_target, options=channel_options())
    yield pb_grpc.GeometryStub(channel)
    channel.close()


def _pts(n: int, seed: int = 0, lo: float = -1.4, hi: float = 1.4) -> np.ndarray:
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 3)).astype(np.float32)


def _code(excinfo: pytest.ExceptionInfo) -> grpc.StatusCode:
    return excinfo.value.code()


# --- unary RPCs --------------------------------------------------------------------------------

def test_list_and_get_scene(stub, server):
    names = [s.name for s in stub.ListScenes(pb.ListScenesRequest()).scenes]
    assert names == sorted([SCENE, FAST])
    s = stub.GetScene(pb.GetSceneRequest(scene=SCENE))
    scene = server.service.scene(SCENE)
    assert (s.radius_min, s.radius_max) == pytest.approx(scene.radius_range.world)
    assert [s.bounds_min.x, s.bounds_min.y, s.bounds_min.z] == pytest.approx(scene.bounds.lo)
    assert s.distance_method == "bisection" and s.max_points == server.service.limits.max_points
    assert json.loads(s.metadata_json) == json.loads(json.dumps(server.service.describe(SCENE)))
    # every parameter is set: what a request's overrides start from
    assert {f.name for f, _ in s.default_params.ListFields()} == set(RmpParams.names())


def test_geometry_rpcs_answer_what_the_engine_answers(stub, engine):
    x = _pts(50)
    d_ref, g_ref = engine.gradient(torch.from_numpy(x))
    r = stub.Gradient(pb.GradientRequest(scene=SCENE, points=encode_f32(x)))
    np.testing.assert_allclose(decode_f32(r.distance), d_ref.numpy(), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(decode_f32(r.gradient, 3), g_ref.numpy(), rtol=1e-5, atol=1e-6)

    e = stub.Esdf(pb.EsdfRequest(scene=SCENE, points=encode_f32(x)))
    np.testing.assert_allclose(decode_f32(e.distance), engine.esdf(x).numpy(), rtol=1e-6, atol=1e-7)
    e = stub.Esdf(pb.EsdfRequest(scene=SCENE, points=encode_f32(x), method="logit"))
    np.testing.assert_allclose(decode_f32(e.distance), engine.esdf(x, "logit").numpy(), rtol=1e-6, atol=1e-7)

    radii = np.linspace(0.01, 0.3, 50, dtype=np.float32)
    o = stub.Occupancy(pb.OccupancyRequest(scene=SCENE, points=encode_f32(x), radii=encode_f32(radii)))
    np.testing.assert_allclose(decode_f32(o.probability), engine.occupancy(x, radii).numpy(), rtol=1e-6, atol=1e-7)
    o = stub.Occupancy(pb.OccupancyRequest(scene=SCENE, points=encode_f32(x), radius=0.1))
    np.testing.assert_allclose(decode_f32(o.probability), engine.occupancy(x, 0.1).numpy(), rtol=1e-6, atol=1e-7)


def test_100k_points_fit_one_message(stub, engine):
    x = _pts(100_000, seed=1)
    r = stub.Esdf(pb.EsdfRequest(scene=FAST, points=encode_f32(x)), timeout=120)
    d = decode_f32(r.distance)
    assert d.shape == (100_000,) and np.isfinite(d).all()
    np.testing.assert_allclose(d[:100], engine.esdf(x[:100], "logit").numpy(), rtol=1e-5, atol=1e-6)


def test_rmp_step_is_the_policy_on_the_served_gradient(stub, server, engine):
    x, v, g = _pts(4, 2), _pts(4, 3, -0.5, 0.5), _pts(4, 4)
    states = [pb.RobotState(position=vec3(a), velocity=vec3(b), goal=vec3(c)) for a, b, c in zip(x, v, g)]
    r = stub.RmpStep(pb.RmpStepRequest(scene=SCENE, states=states, params=pb.RmpParams(goal_alpha=3.0)))
    d, grad = engine.gradient(torch.from_numpy(x))
    params = RmpParams.for_scene(server.service.scene(SCENE).rmp, {"goal_alpha": 3.0})
    acc, _ = rmp_step(torch.from_numpy(x), torch.from_numpy(v), torch.from_numpy(g), d, grad, params)
    got = np.array([[m.acceleration.x, m.acceleration.y, m.acceleration.z] for m in r.results])
    np.testing.assert_allclose(got, acc.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose([m.distance for m in r.results], d.numpy(), rtol=1e-6, atol=1e-7)


# --- streams -----------------------------------------------------------------------------------

def test_rollout_streams_rest_plan_in_chunks(stub):
    req = pb.RolloutRequest(scene=FAST, start=vec3([1.2, 1.2, 1.2]), goal=vec3([-1.2, -1.2, 1.2]), max_steps=600)
    msgs = list(stub.Rollout(req, timeout=120))
    chunks, summary = [m.chunk for m in msgs[:-1]], msgs[-1].summary
    assert all(m.HasField("chunk") for m in msgs[:-1]) and msgs[-1].HasField("summary")
    assert summary.status in ("reached", "collided", "max_steps", "stalled")
    pos = np.concatenate([decode_f32(c.positions, 3) for c in chunks])
    acc = np.concatenate([decode_f32(c.accelerations, 3) for c in chunks])
    dist = np.concatenate([decode_f32(c.distance) for c in chunks])
    assert [c.first_step for c in chunks] == list(range(0, len(pos), 256))
    assert pos.shape == (summary.steps + 1, 3) and acc.shape == (summary.steps, 3) and dist.shape == (summary.steps + 1,)
    np.testing.assert_allclose(pos[0], [1.2, 1.2, 1.2], atol=1e-6)
    assert summary.min_clearance == pytest.approx(float(dist.min()))
    assert summary.path_length == pytest.approx(float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()), rel=1e-4)


def test_plan_stream_survives_10000_steps(stub, server):
    """One stream answers 10,000 states, each in order (pipelined: the client does not wait)."""
    n = 10_000
    goal = np.array([-1.2, -1.2, 1.2])

    def requests():
        yield pb.PlanRequest(scene=FAST, position=vec3([1.2, 1.2, 1.2]), goal=vec3(goal))
        for i in range(1, n):  # positions along a circle: the server must answer each, in order
            a = 2 * np.pi * i / n
            yield pb.PlanRequest(position=vec3([1.2 * np.cos(a), 1.2 * np.sin(a), 1.2]),
                                 velocity=vec3([0.1, 0.0, 0.0]))

    seqs, last = 0, None
    for m in stub.Plan(requests(), timeout=300):
        assert m.seq == seqs
        seqs += 1
        last = m
    assert seqs == n and np.isfinite([last.acceleration.x, last.distance]).all()
    wait_until(lambda: server.grpc.servicer.open_streams == 0, 20, "the stream to be released")


def test_plan_stream_goal_and_params_carry_over_and_change(stub, server, engine):
    x = np.array([[1.0, 1.0, 1.0]], np.float32)
    g1, g2 = [-1.0, -1.0, -1.0], [1.3, -1.0, 0.0]
    reqs = [pb.PlanRequest(scene=SCENE, position=vec3(x[0]), goal=vec3(g1), guide="none"),
            pb.PlanRequest(position=vec3(x[0])),                          # goal g1 carries over
            pb.PlanRequest(position=vec3(x[0]), goal=vec3(g2), params=pb.RmpParams(goal_alpha=1.0))]
    out = list(stub.Plan(iter(reqs), timeout=60))
    d, grad = engine.gradient(torch.from_numpy(x))
    base = RmpParams.for_scene(server.service.scene(SCENE).rmp)
    want = [rmp_step(torch.from_numpy(x), torch.zeros(1, 3), torch.tensor([g], dtype=torch.float32), d, grad, p)[0][0]
            for g, p in ((g1, base), (g1, base), (g2, base.replace({"goal_alpha": 1.0})))]
    for m, w in zip(out, want):
        np.testing.assert_allclose([m.acceleration.x, m.acceleration.y, m.acceleration.z], w.numpy(), rtol=1e-4, atol=1e-5)
    assert [m.seq for m in out] == [0, 1, 2]
    assert [[m.target.x, m.target.y, m.target.z] for m in out] == [g1, g1, g2]  # no guide: the goal itself


def test_each_plan_message_is_timed_in_the_handler(stub):
    """nerfgrad_plan_tick_seconds observes every Plan message answered, not every stream: the
    handler's share of a step, which bench.grpc_transport tells apart from the transport's."""
    def ticks() -> tuple[float, float]:
        return (REGISTRY.get_sample_value("nerfgrad_plan_tick_seconds_count") or 0.0,
                REGISTRY.get_sample_value("nerfgrad_plan_tick_seconds_sum") or 0.0)

    n0, s0 = ticks()
    reqs = [pb.PlanRequest(scene=FAST, position=vec3([1.0, 1.0, 1.0]), goal=vec3([-1.0, -1.0, -1.0]), guide="none")]
    reqs += [pb.PlanRequest(position=vec3([1.0, 1.0, 1.0])) for _ in range(4)]
    assert len(list(stub.Plan(iter(reqs), timeout=60))) == 5
    n1, s1 = ticks()
    assert n1 - n0 == 5 and s1 > s0


def _drive(stub, start, goal, guide, steps, dt=0.02):
    """A point robot integrating a Plan stream's answers (semi-implicit Euler) until it is within
    0.05 of the goal or out of steps; returns its positions and the answers' targets."""
    import queue
    q: queue.SimpleQueue = queue.SimpleQueue()
    call = stub.Plan(iter(q.get, None), timeout=120)
    x, v = np.array(start, np.float64), np.zeros(3)
    xs, targets = [x.copy()], []
    for i in range(steps):
        q.put(pb.PlanRequest(position=vec3(x), velocity=vec3(v),
                             **({"scene": SCENE, "goal": vec3(goal), "guide": guide} if i == 0 else {})))
        m = next(call)
        targets.append([m.target.x, m.target.y, m.target.z])
        v = v + dt * np.array([m.acceleration.x, m.acceleration.y, m.acceleration.z])
        x = x + dt * v
        xs.append(x.copy())
        if np.linalg.norm(x - goal) < 0.05:
            break
    q.put(None)
    list(call)
    return np.array(xs), np.array(targets)


def test_plan_stream_guide_goes_around_the_sphere_where_the_pure_rmp_stalls(stub):
    """Head-on at the demo's first sphere (centre [0.5, 0, 0], radius 0.4), streamed tick by tick."""
    start, goal = [1.3, 0.0, 0.0], [-0.3, 0.0, 0.0]
    pure, pure_t = _drive(stub, start, goal, "none", 700)
    assert np.linalg.norm(pure[-1] - goal) > 0.5 and np.allclose(pure_t, goal)  # stuck in front of it
    guided, targets = _drive(stub, start, goal, "grid", 700)
    assert np.linalg.norm(guided[-1] - goal) < 0.05  # reached
    assert np.linalg.norm(guided[:, 1:], axis=1).max() > 0.4  # around the sphere, not through it
    assert not np.allclose(targets[0], goal) and np.allclose(targets[-1], goal, atol=1e-5)  # ahead on the path, then the goal


def test_plan_stream_keeps_its_guide(stub):
    reqs = [pb.PlanRequest(scene=SCENE, position=vec3([1.0, 1.0, 1.0]), goal=vec3([-1.0, -1.0, -1.0]), guide="none"),
            pb.PlanRequest(position=vec3([1.0, 1.0, 1.0]), guide="grid")]
    with pytest.raises(grpc.RpcError) as e:
        list(stub.Plan(iter(reqs), timeout=60))
    assert _code(e) == grpc.StatusCode.INVALID_ARGUMENT and "keeps its guide" in e.value.details()


def test_cancelled_stream_frees_what_it_held(stub, server):
    import queue
    q: queue.SimpleQueue = queue.SimpleQueue()
    call = stub.Plan(iter(q.get, None))
    q.put(pb.PlanRequest(scene=SCENE, position=vec3([1.0, 1.0, 1.0]), goal=vec3([-1.0, -1.0, -1.0])))
    next(call)
    wait_until(lambda: server.grpc.servicer.open_streams == 1, 20, "the stream to be open")
    call.cancel()
    q.put(None)
    wait_until(lambda: server.grpc.servicer.open_streams == 0, 20, "the cancelled stream to be released")
    assert all(s["pending"] == 0 for s in server.service.stats().values())


def test_rollout_deadline_is_honoured_and_stops_the_work(stub, server):
    # dt = 0.1 ms: tens of thousands of steps before it could reach, stall or time out
    req = pb.RolloutRequest(scene=SCENE, start=vec3([1.2, 1.2, 1.2]), goal=vec3([-1.2, -1.2, 1.2]), dt=1e-4,
                            max_steps=MAX_ROLLOUT_STEPS)
    with pytest.raises(grpc.RpcError) as e:
        list(stub.Rollout(req, timeout=0.5))
    assert _code(e) == grpc.StatusCode.DEADLINE_EXCEEDED
    wait_until(lambda: server.service.motion.running_rollouts == 0 and server.grpc.servicer.open_streams == 0, 20,
              "the rollout thread to stop")


# --- the rollout pool, over both protocols -------------------------------------------------------

# dt = 0.1 ms: tens of thousands of steps before it could reach, stall or run out: it runs until stopped
_ENDLESS = {"start": [1.2, 1.2, 1.2], "goal": [-1.2, -1.2, 1.2], "dt": 1e-4, "max_steps": MAX_ROLLOUT_STEPS,
            "guide": "none"}
_SHORT = {"start": [1.2, 1.2, 1.2], "goal": [-1.2, -1.2, 1.2], "max_steps": 5, "guide": "none"}


def _rollout_request(scene: str, body: dict) -> pb.RolloutRequest:
    return pb.RolloutRequest(scene=scene, **{k: vec3(v) if k in ("start", "goal") else v for k, v in body.items()})


@pytest.fixture(scope="module")
def tight(served_dir: Path):
    """A server (REST and gRPC) whose rollout pool runs one rollout and queues none."""
    with LiveServer(served_dir, batch=BatchConfig(threads=1, max_wait_us=0), http=True,
                    motion=MotionConfig(rollout_workers=1, rollout_queue=0)) as srv:
        yield srv


def _rollouts(srv: LiveServer) -> tuple[int, int]:
    """(running, admitted) rollouts of the server's pool."""
    return srv.service.motion.running_rollouts, srv.service.motion.admitted_rollouts


def test_a_full_rollout_pool_refuses_at_once_and_plan_streams_still_plan(tight):
    """While one rollout holds the only worker: REST /plan is 503 with Retry-After and a problem
    body, gRPC Rollout UNAVAILABLE with retry-after-ms (Overloaded, the mapping of every full
    queue here; both clients retry it); a guided Plan stream still gets its path (the guide lane
    is not the rollout pool); once the rollout's client cancels, its slot is free again."""
    import httpx
    from prometheus_client import REGISTRY
    channel = grpc.insecure_channel(tight.grpc_target)
    stub = pb_grpc.GeometryStub(channel)
    holder = stub.Rollout(_rollout_request(FAST, _ENDLESS), timeout=120)
    try:
        wait_until(lambda: _rollouts(tight) == (1, 1), 20, "the first rollout to run")
        r = httpx.post(f"{tight.http_url}/scenes/{FAST}/plan", json=_SHORT, timeout=30)
        p = _problem(r, 503, "1 rollouts are running or queued")
        assert r.headers["retry-after"] == "1" and p["code"] == "UNAVAILABLE"
        with pytest.raises(grpc.RpcError) as e:
            list(stub.Rollout(_rollout_request(FAST, _SHORT), timeout=30))
        assert _code(e) == grpc.StatusCode.UNAVAILABLE and "1 rollouts are running or queued" in e.value.details()
        assert dict(e.value.trailing_metadata())["retry-after-ms"] == "1000"
        start, goal = [1.3, 0.0, 0.0], [-0.3, 0.0, 0.0]  # head-on at a sphere: the path bends round it
        (m,) = stub.Plan(iter([pb.PlanRequest(scene=SCENE, position=vec3(start), goal=vec3(goal), guide="grid")]),
                         timeout=60)
        assert m.seq == 0 and not np.allclose([m.target.x, m.target.y, m.target.z], goal)  # ahead on its path
        assert _rollouts(tight) == (1, 1)  # the rollout held the pool all along
        assert REGISTRY.get_sample_value("nerfgrad_rollouts", {"state": "running"}) == 1.0
        assert REGISTRY.get_sample_value("nerfgrad_rollouts", {"state": "queued"}) == 0.0
    finally:
        holder.cancel()
        channel.close()
    wait_until(lambda: _rollouts(tight) == (0, 0), 20, "the cancelled rollout to free its slot")


def test_a_plan_whose_client_disconnects_stops_its_rollout(tight):
    """The connection closes mid-rollout: the server cancels the request (recorded as 499) and
    the rollout leaves its thread at its next step."""
    import socket
    from urllib.parse import urlsplit

    from prometheus_client import REGISTRY
    url = urlsplit(tight.http_url)
    labels = {"protocol": "rest", "endpoint": "/scenes/{scene}/plan", "status": "499"}
    before = REGISTRY.get_sample_value("nerfgrad_requests_total", labels) or 0.0
    body = json.dumps(_ENDLESS).encode()
    head = (f"POST /scenes/{FAST}/plan HTTP/1.1\r\nHost: {url.netloc}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    with socket.create_connection((url.hostname, url.port), timeout=30) as sock:
        sock.sendall(head + body)
        wait_until(lambda: _rollouts(tight) == (1, 1), 20, "the rollout to run")
    wait_until(lambda: _rollouts(tight) == (0, 0), 20, "the rollout of the client that went to stop")
    wait_until(lambda: (REGISTRY.get_sample_value("nerfgrad_requests_total", labels) or 0.0) == before + 1, 20,
              "the request to be counted as closed by its client")


# --- errors ------------------------------------------------------------------------------------

def _pt(*rows) -> bytes:
    return encode_f32(np.array(rows, dtype=np.float32))


@pytest.mark.parametrize("method,request_,code,words", [
    ("GetScene", pb.GetSceneRequest(scene="nope"), "NOT_FOUND", "no scene named 'nope'"),
    ("GetScene", pb.GetSceneRequest(scene="../etc"), "NOT_FOUND", "scene names match"),
    ("Esdf", pb.EsdfRequest(scene="nope", points=_pt([0, 0, 0])), "NOT_FOUND", "nope"),
    ("Esdf", pb.EsdfRequest(scene=SCENE, points=_pt([0, np.nan, 0])), "INVALID_ARGUMENT", "points[0][1] is not finite"),
    ("Esdf", pb.EsdfRequest(scene=SCENE, points=_pt([0, np.inf, 0])), "INVALID_ARGUMENT", "not finite"),
    ("Esdf", pb.EsdfRequest(scene=SCENE, points=b"\0" * 13), "INVALID_ARGUMENT", "float32"),
    ("Esdf", pb.EsdfRequest(scene=SCENE, points=b"\0" * 16), "INVALID_ARGUMENT", "shape (N, 3)"),
    ("Esdf", pb.EsdfRequest(scene=SCENE, points=b""), "INVALID_ARGUMENT", "empty"),
    ("Gradient", pb.GradientRequest(scene=SCENE, points=_pt([0, 0, 0]), method="magic"), "INVALID_ARGUMENT",
     "unknown distance method"),
    ("Esdf", pb.EsdfRequest(scene=SCENE, points=encode_f32(np.zeros((100_001, 3)))), "RESOURCE_EXHAUSTED",
     "more than the limit of 100000"),
    ("Occupancy", pb.OccupancyRequest(scene=SCENE, points=_pt([0, 0, 0]), radius=5.0), "INVALID_ARGUMENT",
     "outside the scene's trained range"),
    ("Occupancy", pb.OccupancyRequest(scene=SCENE, points=_pt([0, 0, 0])), "INVALID_ARGUMENT", "exactly one of"),
    ("Occupancy", pb.OccupancyRequest(scene=SCENE, points=_pt([0, 0, 0]), radii=encode_f32([0.1, 0.1])),
     "INVALID_ARGUMENT", "one value per point"),
    ("RmpStep", pb.RmpStepRequest(scene=SCENE), "INVALID_ARGUMENT", "'states' is empty"),
    ("RmpStep", pb.RmpStepRequest(scene=SCENE, states=[pb.RobotState(position=vec3([0, 0, 0]))]),
     "INVALID_ARGUMENT", "has no 'goal'"),
    ("RmpStep", pb.RmpStepRequest(scene=SCENE, states=[pb.RobotState(position=vec3([0, 0, 0]), goal=vec3([1, 0, 0]))],
                                  params=pb.RmpParams(goal_c=-1.0)), "INVALID_ARGUMENT", "goal_c"),
    ("RmpStep", pb.RmpStepRequest(scene=SCENE, states=[pb.RobotState(position=vec3([0, np.nan, 0]),
                                                                     goal=vec3([1, 0, 0]))]),
     "INVALID_ARGUMENT", "not finite"),
])
def test_unary_errors_map_to_status_codes(stub, method, request_, code, words):
    with pytest.raises(grpc.RpcError) as e:
        getattr(stub, method)(request_, timeout=30)
    assert _code(e).name == code
    assert words in e.value.details()


@pytest.mark.parametrize("reqs,code,words", [
    ([pb.PlanRequest(position=vec3([0, 0, 0]), goal=vec3([1, 0, 0]))], "INVALID_ARGUMENT", "must name the 'scene'"),
    ([pb.PlanRequest(scene="nope", position=vec3([0, 0, 0]), goal=vec3([1, 0, 0]))], "NOT_FOUND", "nope"),
    ([pb.PlanRequest(scene=SCENE, position=vec3([0, 0, 0]))], "INVALID_ARGUMENT", "must give the 'goal'"),
    ([pb.PlanRequest(scene=SCENE, goal=vec3([1, 0, 0]))], "INVALID_ARGUMENT", "has no 'position'"),
    ([pb.PlanRequest(scene=SCENE, position=vec3([0, 0, 0]), goal=vec3([1, 0, 0])),
      pb.PlanRequest(scene=FAST, position=vec3([0, 0, 0]))], "INVALID_ARGUMENT", "stays on one scene"),
    ([pb.PlanRequest(scene=SCENE, position=vec3([0, 0, 0]), goal=vec3([1, 0, 0]),
                     params=pb.RmpParams(obstacle_r=10.0))], "INVALID_ARGUMENT", "obstacle_r"),
    ([pb.PlanRequest(scene=SCENE, position=vec3([0, 0, 0]), goal=vec3([1, 0, 0]), guide="astar")],
     "INVALID_ARGUMENT", "'guide' must be one of"),
    ([pb.PlanRequest(scene=SCENE, position=vec3([0, 0, 0]), goal=vec3([1, float("nan"), 0]))],
     "INVALID_ARGUMENT", "goal"),
])
def test_plan_stream_errors(stub, reqs, code, words):
    with pytest.raises(grpc.RpcError) as e:
        list(stub.Plan(iter(reqs), timeout=30))
    assert _code(e).name == code and words in e.value.details()


@pytest.mark.parametrize("req,words", [
    (pb.RolloutRequest(scene=SCENE, start=vec3([0, 0, 0]), goal=vec3([1, 0, 0]), max_steps=10**6), "max_steps"),
    (pb.RolloutRequest(scene=SCENE, start=vec3([0, 0, 0]), goal=vec3([1, 0, 0]), dt=-1.0), "dt"),
    (pb.RolloutRequest(scene=SCENE, start=vec3([0, np.nan, 0]), goal=vec3([1, 0, 0])), "not finite"),
])
def test_rollout_errors(stub, req, words):
    with pytest.raises(grpc.RpcError) as e:
        list(stub.Rollout(req, timeout=30))
    assert _code(e) == grpc.StatusCode.INVALID_ARGUMENT and words in e.value.details()


def test_overload_is_unavailable_with_retry_after(served_dir):
    """A queue of one: concurrent calls beyond it get UNAVAILABLE with the retry-after-ms trailer."""
    # inline_max_points=0: computed in the worker thread, so the loop keeps admitting (and refusing) calls
    with LiveServer(served_dir, batch=BatchConfig(threads=1, queue_size=1, max_batch_requests=1, inline_max_points=0),
                    http=False) as srv:
        async def burst():
            channel = grpc.aio.insecure_channel(srv.grpc_target)
            s = pb_grpc.GeometryStub(channel)
            calls = [s.Gradient(pb.GradientRequest(scene=SCENE, points=_pt([0.1 * i, 0, 0]))) for i in range(16)]
            out = []
            for c in calls:
                try:
                    await c
                    out.append(("OK", None))
                except grpc.aio.AioRpcError as e:
                    out.append((e.code().name, dict(e.trailing_metadata() or ())))
            await channel.close()
            return out

        out = asyncio.run(burst())
    codes = [c for c, _ in out]
    assert "OK" in codes and "UNAVAILABLE" in codes
    assert all(md.get("retry-after-ms") == "1000" for c, md in out if c == "UNAVAILABLE")


# --- health, reflection, message limits ----------------------------------------------------------

def test_health_and_reflection(server):
    channel = grpc.insecure_channel(server.grpc_target)
    h = health_pb2_grpc.HealthStub(channel)
    for service in ("", "nerfgrad.v1.Geometry"):
        assert h.Check(health_pb2.HealthCheckRequest(service=service)).status == health_pb2.HealthCheckResponse.SERVING
    r = reflection_pb2_grpc.ServerReflectionStub(channel)
    (resp,) = r.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
    names = {s.name for s in resp.list_services_response.service}
    assert {"nerfgrad.v1.Geometry", "grpc.health.v1.Health"} <= names
    (resp,) = r.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(
        file_containing_symbol="nerfgrad.v1.Geometry")]))
    assert resp.file_descriptor_response.file_descriptor_proto  # a client can build the API from it
    channel.close()


def test_message_limits_are_explicit(server):
    """Beyond 64 MiB the transport refuses: RESOURCE_EXHAUSTED, not a hang or a crash."""
    channel = grpc.insecure_channel(server.grpc_target, options=channel_options(128 * 1024 * 1024))
    huge = pb.EsdfRequest(scene=SCENE, points=b"\0" * (65 * 1024 * 1024))
    with pytest.raises(grpc.RpcError) as e:
        pb_grpc.GeometryStub(channel).Esdf(huge, timeout=60)
    assert _code(e) == grpc.StatusCode.RESOURCE_EXHAUSTED
    channel.close()


# --- the real command: both servers in one process, SIGTERM drains -----------------------------

def test_serve_runs_both_protocols_and_drains_streams_on_sigterm(served_dir):
    with serve_process(served_dir, ["--threads", "1"], capture=True) as srv:
        channel = grpc.insecure_channel(srv.grpc_target)
        grpc.channel_ready_future(channel).result(timeout=30)
        import queue
        q: queue.SimpleQueue = queue.SimpleQueue()
        call = pb_grpc.GeometryStub(channel).Plan(iter(q.get, None), timeout=120)
        q.put(pb.PlanRequest(scene=FAST, position=vec3([1.0, 1.0, 1.0]), goal=vec3([-1.0, -1.0, -1.0])))
        assert next(call).seq == 0
        assert http_ready(srv.port)
        srv.proc.send_signal(signal.SIGTERM)
        # the open stream answers its tick, then ends with UNAVAILABLE: reconnect elsewhere
        statuses = []
        for i in range(1, 1000):
            q.put(pb.PlanRequest(position=vec3([1.0, 1.0, 1.0])))
            try:
                next(call)
            except grpc.RpcError as e:
                statuses.append(e.code())
                break
        q.put(None)
        assert statuses == [grpc.StatusCode.UNAVAILABLE]
        assert srv.proc.wait(timeout=60) == 0, srv.output()
        channel.close()


def test_drain_ends_an_idle_stream_at_once(served_dir):
    """A stream whose robot is not sending when the server stops ends with UNAVAILABLE right away
    (not after the drain grace), so the robot can reconnect elsewhere."""
    import queue
    with LiveServer(served_dir, batch=BatchConfig(threads=1, max_wait_us=0), http=False) as srv:
        srv.grpc.config = dataclasses.replace(srv.grpc.config, drain_grace_s=600.0)  # a hang would show
        channel = grpc.insecure_channel(srv.grpc_target)
        q: queue.SimpleQueue = queue.SimpleQueue()
        call = pb_grpc.GeometryStub(channel).Plan(iter(q.get, None), timeout=120)
        q.put(pb.PlanRequest(scene=FAST, position=vec3([1.0, 1.0, 1.0]), goal=vec3([-1.0, -1.0, -1.0])))
        assert next(call).seq == 0
        srv.loop.call_soon_threadsafe(lambda: asyncio.ensure_future(srv.grpc.stop()))
        with pytest.raises(grpc.RpcError) as e:
            next(call)  # idle: nothing sent, the server ends the stream itself
        assert _code(e) == grpc.StatusCode.UNAVAILABLE and "shutting down" in e.value.details()
        q.put(None)
        channel.close()
