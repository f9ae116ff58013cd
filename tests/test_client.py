"""The nerfgrad-client package: committed stubs are fresh, the wire encoding, error mapping and
retries; and the client against a live server on both transports (fixtures in test_grpc.py's
server, shared through conftest)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

import nerfgrad_client
from nerfgrad_client import errors
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client._retry import RetryPolicy
from nerfgrad_client.wire import RMP_PARAM_NAMES, WireError, decode_f32, encode_f32, params_dict, params_message

ROOT = Path(__file__).resolve().parents[1]


def _load_generator():
    spec = importlib.util.spec_from_file_location("_nerfgrad_proto_generate", ROOT / "proto" / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


def test_committed_stubs_match_the_proto(tmp_path):
    """`make proto` output is committed; regenerate into tmp and compare byte for byte."""
    gen = _load_generator()
    gen.generate(tmp_path)
    committed = Path(nerfgrad_client.__file__).parent / "proto"
    assert committed == gen.DEFAULT_OUT
    for name in gen.GENERATED:
        fresh, old = (tmp_path / name).read_text(), (committed / name).read_text()
        assert fresh == old, f"{committed / name} is stale: run `make proto` and commit the result"


def test_stubs_import_relatively_and_not_as_the_server_package():
    text = (Path(nerfgrad_client.__file__).parent / "proto" / "geometry_pb2_grpc.py").read_text()
    assert "from . import geometry_pb2" in text
    assert "from nerfgrad.v1" not in text


def test_client_does_not_import_torch():
    import subprocess
    code = ("import sys, nerfgrad_client, nerfgrad_client.http_client, nerfgrad_client.grpc_client; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_rmp_params_message_matches_the_dataclass():
    from nerfgrad.motion.rmp import RmpParams
    assert set(RMP_PARAM_NAMES) == set(RmpParams.names())


def test_f32_round_trip_and_layout():
    pts = np.arange(12, dtype=np.float64).reshape(4, 3) / 7
    data = encode_f32(pts, 3)
    assert len(data) == 4 * 12
    assert data[:4] == np.float32(pts[0, 0]).astype("<f4").tobytes()  # little-endian, row-major
    back = decode_f32(data, 3)
    assert back.shape == (4, 3) and back.dtype == np.float32
    np.testing.assert_array_equal(back, pts.astype(np.float32))
    assert encode_f32([1.0, 2.0, 3.0], 3) == encode_f32([[1.0, 2.0, 3.0]], 3)


def test_f32_shape_errors():
    with pytest.raises(WireError, match=r"shape \(N, 3\)"):
        encode_f32(np.zeros((4, 2)), 3)
    with pytest.raises(WireError, match="whole number of float32"):
        decode_f32(b"\x00" * 5, 3)
    with pytest.raises(WireError, match="rows of 3"):
        decode_f32(b"\x00" * 8, 3)


def test_params_presence():
    m = params_message({"goal_alpha": 2.0, "dt": 0.01})
    assert params_dict(m) == {"goal_alpha": 2.0, "dt": 0.01}
    assert params_message(None) is None and params_dict(pb.RmpParams()) == {}
    with pytest.raises(WireError, match="unknown RMP parameter"):
        params_message({"nope": 1.0})


class _FakeRpcError(grpc.RpcError):
    def __init__(self, code, details, trailing=()):
        self._c, self._d, self._t = code, details, trailing

    def code(self):
        return self._c

    def details(self):
        return self._d

    def trailing_metadata(self):
        return self._t


@pytest.mark.parametrize("code,cls", [
    (grpc.StatusCode.INVALID_ARGUMENT, errors.InvalidArgumentError),
    (grpc.StatusCode.NOT_FOUND, errors.NotFoundError),
    (grpc.StatusCode.RESOURCE_EXHAUSTED, errors.TooLargeError),
    (grpc.StatusCode.DEADLINE_EXCEEDED, errors.DeadlineExceededError),
    (grpc.StatusCode.UNAVAILABLE, errors.TransportError),
    (grpc.StatusCode.INTERNAL, errors.ServerError),
])
def test_grpc_code_mapping(code, cls):
    from nerfgrad_client.grpc_client import map_rpc_error
    e = map_rpc_error(_FakeRpcError(code, "what went wrong"))
    assert type(e) is cls and "what went wrong" in str(e) and e.status == code.name


def test_grpc_overload_is_unavailable_with_a_hint():
    from nerfgrad_client.grpc_client import map_rpc_error
    e = map_rpc_error(_FakeRpcError(grpc.StatusCode.UNAVAILABLE, "queue full", (("retry-after-ms", "250"),)))
    assert isinstance(e, errors.OverloadedError) and e.retry_after == pytest.approx(0.25)


@pytest.mark.parametrize("status,cls", [(422, errors.InvalidArgumentError), (404, errors.NotFoundError),
                                        (413, errors.TooLargeError), (503, errors.OverloadedError),
                                        (500, errors.ServerError)])
def test_http_status_mapping(status, cls):
    e = errors.http_error(status, {"title": "t", "detail": "the detail"})
    assert type(e) is cls and "the detail" in str(e) and e.status == status


def test_retry_policy_retries_only_transient_errors():
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise errors.OverloadedError("busy", retry_after=0.001)
        return "ok"

    assert RetryPolicy(retries=3, backoff=0.001).call(flaky) == "ok" and len(calls) == 3

    def bad():
        calls.append(1)
        raise errors.InvalidArgumentError("no")

    calls.clear()
    with pytest.raises(errors.InvalidArgumentError):
        RetryPolicy(retries=3, backoff=0.001).call(bad)
    assert len(calls) == 1

    calls.clear()
    with pytest.raises(errors.TransportError):
        RetryPolicy(retries=2, backoff=0.001).call(lambda: (calls.append(1), (_ for _ in ()).throw(
            errors.TransportError("down")))[1])
    assert len(calls) == 3


# ----------------------------------------------------------------------------------------------
# Against a live server (REST and gRPC on real ports, one data plane), both transports.

import asyncio  # noqa: E402

import torch  # noqa: E402
from conftest import SCENE  # noqa: E402

from nerfgrad.serving.batching import BatchConfig  # noqa: E402
from tools.testing import LiveServer, free_port, wait_until  # noqa: E402
from nerfgrad_client import AsyncClient, AsyncGrpcClient, Client, GrpcClient  # noqa: E402


@pytest.fixture(scope="module")
def live(scenes_dir):
    with LiveServer(scenes_dir, batch=BatchConfig(threads=1, max_wait_us=0)) as srv:
        yield srv


@pytest.fixture(params=["http", "http-binary", "grpc"])
def client(request, live):
    """Each transport behind the same methods (http-binary: every batch as raw float32)."""
    if request.param == "grpc":
        c = GrpcClient(live.grpc_target, timeout=60)
    else:
        c = Client(live.http_url, timeout=60, binary_threshold=1 if request.param == "http-binary" else 10**9)
    yield c
    c.close()


def _pts(n, seed=0):
    return np.random.default_rng(seed).uniform(-1.4, 1.4, size=(n, 3))


def _same_scene_info(a, b):
    """Field by field, every field of SceneInfo set, equal values and types (arrays exactly)."""
    import dataclasses
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert type(x) is type(y), f.name
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


@pytest.mark.e2e
def test_scene_info_is_the_same_on_both_transports(live):
    from nerfgrad.motion.rmp import RmpParams
    sent = []
    http = httpx.Client(base_url=live.http_url, event_hooks={"request": [sent.append]})
    with Client(live.http_url, http=http) as h, GrpcClient(live.grpc_target) as g:
        listed = h.list_scenes()
        assert len(sent) == 1  # one request, not one per scene
        a, b = h.scene(SCENE), g.scene(SCENE)
        assert len(sent) == 2
        (la,), (lb,) = listed, g.list_scenes()
        with pytest.raises(errors.NotFoundError, match="nope"):
            h.scene("nope")
        with pytest.raises(errors.NotFoundError, match="nope"):
            g.scene("nope")

    async def twins():
        async with AsyncClient(live.http_url) as ah, AsyncGrpcClient(live.grpc_target) as ag:
            return (await ah.scene(SCENE), await ag.scene(SCENE), await ah.list_scenes(), await ag.list_scenes())

    c, d, (lc,), (ld,) = asyncio.run(twins())
    for other in (b, la, lb, c, d, lc, ld):
        _same_scene_info(a, other)
    s = live.service.scene(SCENE)
    assert a.name == SCENE and a.units == s.units and a.distance_method == s.distance.method
    assert a.radius_range == tuple(s.radius_range.world)
    np.testing.assert_array_equal(a.bounds_min, s.bounds.lo)
    np.testing.assert_array_equal(a.bounds_max, s.bounds.hi)
    assert a.max_points == live.service.limits.max_points
    assert a.default_params == RmpParams.for_scene(s.rmp).to_dict()
    assert a.metadata == s.metadata()


@pytest.mark.e2e
def test_queries_answer_what_the_engine_answers(client, engine):
    x = _pts(40)
    xf = torch.from_numpy(x.astype(np.float32))
    d, g = client.gradient(SCENE, x)
    d_ref, g_ref = engine.gradient(xf)
    assert d.shape == (40,) and g.shape == (40, 3) and d.dtype == np.float32
    np.testing.assert_allclose(d, d_ref.numpy(), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(g, g_ref.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(client.esdf(SCENE, x, method="logit"), engine.esdf(xf, "logit").numpy(),
                               rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(client.occupancy(SCENE, x, 0.05), engine.occupancy(xf, 0.05).numpy(),
                               rtol=1e-6, atol=1e-7)
    radii = np.linspace(0.01, 0.3, 40)
    np.testing.assert_allclose(client.occupancy(SCENE, x, radii=radii),
                               engine.occupancy(xf, torch.tensor(radii, dtype=torch.float32)).numpy(),
                               rtol=1e-6, atol=1e-7)
    d1, g1 = client.gradient(SCENE, x[0])  # one point as (3,)
    assert d1.shape == (1,) and g1.shape == (1, 3)


@pytest.mark.e2e
@pytest.mark.parametrize("call,exc,words", [
    (lambda c: c.esdf("nope", np.zeros((1, 3))), errors.NotFoundError, "nope"),
    (lambda c: c.esdf(SCENE, [[0.0, float("nan"), 0.0]]), errors.InvalidArgumentError, "not finite"),
    (lambda c: c.occupancy(SCENE, np.zeros((2, 3)), 9.0), errors.InvalidArgumentError, "trained range"),
    (lambda c: c.gradient(SCENE, np.zeros((2, 3)), method="magic"), errors.InvalidArgumentError, "magic"),
    (lambda c: c.esdf(SCENE, np.zeros((100_001, 3))), errors.TooLargeError, "100000"),
    (lambda c: c.esdf(SCENE, np.zeros((4, 2))), errors.InvalidArgumentError, "(N, 3)"),
])
def test_typed_errors(client, call, exc, words):
    with pytest.raises(exc) as e:
        call(client)
    assert words in str(e.value)


@pytest.mark.e2e
def test_grpc_policy_calls(live, engine):
    from nerfgrad.motion.rmp import RmpParams, rmp_step, rollout
    params = RmpParams.for_scene(live.service.scene(SCENE).rmp)
    x, v, g = _pts(3, 1), _pts(3, 2) * 0.1, _pts(3, 3)
    with GrpcClient(live.grpc_target, timeout=60) as c:
        r = c.rmp_step(SCENE, x, v, g)
        d, grad = engine.gradient(torch.tensor(x, dtype=torch.float32))
        want, _ = rmp_step(torch.tensor(x, dtype=torch.float32), torch.tensor(v, dtype=torch.float32),
                           torch.tensor(g, dtype=torch.float32), d, grad, params)
        np.testing.assert_allclose(r.acceleration, want.numpy(), rtol=1e-4, atol=1e-5)
        assert c.rmp_step(SCENE, x[0], None, g[0]).acceleration.shape == (1, 3)

        start, goal = [1.2, 1.2, 1.2], [-1.2, -1.2, 1.2]
        got = c.rollout(SCENE, start, goal, max_steps=400, guide="none")
        with pytest.raises(errors.InvalidArgumentError, match="guide"):
            c.rollout(SCENE, start, goal, max_steps=10, guide="astar")
    from nerfgrad.serving.motion import collision_distance
    ref = rollout(engine.distance_and_gradient, start, goal, params, max_steps=400,
                  collision_distance=collision_distance(live.service.scene(SCENE)))
    assert got.status == ref.status[0] and got.steps == int(ref.steps[0])
    np.testing.assert_allclose(got.positions, ref.trajectory(0)["positions"].numpy(), rtol=1e-4, atol=1e-4)
    assert got.accelerations.shape == (got.steps, 3) and got.distance.shape == (got.steps + 1,)


def _robot(goal, n, dt=0.01):
    """States of a point robot integrating the last answer (the generator sees it via ``last``)."""
    x, v = np.array([1.2, 1.2, 1.2]), np.zeros(3)
    last = {}
    def states():
        nonlocal x, v
        for _ in range(n):
            yield x.copy(), v.copy()
            a = last["a"]
            v = v + a * dt
            x = x + v * dt
    return states, last


@pytest.mark.e2e
def test_plan_stream_in_lock_step_sync(live):
    goal = np.array([-1.2, -1.2, 1.2])
    states, last = _robot(goal, 150)
    with GrpcClient(live.grpc_target, timeout=60) as c:
        seqs = []
        for step in c.plan_stream(SCENE, states(), goal=goal):
            last["a"] = step.acceleration  # the next state depends on this answer
            seqs.append(step.seq)
            assert step.acceleration.shape == (3,) and step.gradient.shape == (3,) and np.isfinite(step.distance)
        assert seqs == list(range(150))
        with c.open_plan_stream(SCENE, goal) as s:  # the explicit form, with a goal change
            a0 = s.step([1.0, 1.0, 1.0], [0, 0, 0]).acceleration
            a1 = s.step([1.0, 1.0, 1.0], [0, 0, 0], goal=[1.0, 1.0, -1.0]).acceleration
        assert a0[2] > 0 > a1[2]  # toward each goal's z
    wait_until(lambda: live.grpc.servicer.open_streams == 0, 20, "the plan streams to be released")


@pytest.mark.e2e
def test_async_twins(live, engine):
    async def main():
        x = _pts(10, 5)
        async with AsyncClient(live.http_url, timeout=60) as h, AsyncGrpcClient(live.grpc_target, timeout=60) as g:
            (dh, gh), (dg, gg) = await asyncio.gather(h.gradient(SCENE, x), g.gradient(SCENE, x))
            np.testing.assert_array_equal(dh, dg)
            np.testing.assert_array_equal(gh, gg)
            assert (await h.scene(SCENE)).name == (await g.scene(SCENE)).name == SCENE
            with pytest.raises(errors.NotFoundError):
                await h.esdf("nope", x)
            with pytest.raises(errors.NotFoundError):
                await g.esdf("nope", x)
            goal = [-1.2, -1.2, 1.2]
            states, last = _robot(goal, 50)
            n = 0
            async for step in g.plan_stream(SCENE, states(), goal=goal):
                last["a"] = step.acceleration
                n += 1
            assert n == 50
            r = await g.rollout(SCENE, [1.2, 1.2, 1.2], goal, max_steps=50)
            assert r.steps <= 50 and r.positions.shape == (r.steps + 1, 3)
    asyncio.run(main())


@pytest.mark.e2e
def test_timeouts_raise_deadline_exceeded(live):
    with GrpcClient(live.grpc_target, retries=0) as c:
        with pytest.raises(errors.DeadlineExceededError):
            c.rollout(SCENE, [1.2, 1.2, 1.2], [-1.2, -1.2, 1.2], dt=1e-4, max_steps=100_000, timeout=0.3)
    with Client(live.http_url, retries=0) as h:
        with pytest.raises(errors.DeadlineExceededError):
            h.esdf(SCENE, _pts(100_000), timeout=1e-4)


def test_unreachable_server_is_a_transport_error_after_retries():
    port = free_port()
    with GrpcClient(f"127.0.0.1:{port}", retries=2, backoff=0.001, timeout=2) as g:
        with pytest.raises(errors.TransportError):
            g.esdf(SCENE, np.zeros((1, 3)))
    with Client(f"http://127.0.0.1:{port}", retries=2, backoff=0.001, timeout=2) as h:
        with pytest.raises(errors.TransportError):
            h.esdf(SCENE, np.zeros((1, 3)))


@pytest.mark.e2e
def test_overload_is_retried_until_answered(scenes_dir):
    """A queue of one and 12 concurrent callers: some are refused (503 / UNAVAILABLE) and the
    client's retries get every one of them answered."""
    with LiveServer(scenes_dir, batch=BatchConfig(threads=1, queue_size=1, max_batch_requests=1)) as srv:
        async def main(client):
            client.retry = RetryPolicy(retries=50, backoff=0.002, max_backoff=0.02)
            out = await asyncio.gather(*(client.esdf(SCENE, _pts(1, i)) for i in range(12)))
            return out
        async def both():
            async with AsyncClient(srv.http_url) as h, AsyncGrpcClient(srv.grpc_target) as g:
                return await main(h), await main(g)
        hs, gs = asyncio.run(both())
        refused = srv.run(_rejected())
    assert len(hs) == len(gs) == 12 and all(np.isfinite(a).all() for a in hs + gs)
    assert refused > 0  # the retries were needed, not just allowed


async def _rejected() -> float:
    from nerfgrad.serving import metrics
    return metrics.REJECTED.labels(SCENE)._value.get()
