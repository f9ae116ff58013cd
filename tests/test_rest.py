"""The REST API in-process (TestClient and httpx over ASGI): the JSON and binary contracts, every
error path as RFC 9457 problem+json, health, metrics, OpenAPI, and concurrency through the batcher."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
import pytest
from _problem import problem as _problem
from conftest import SCENE
from fastapi.testclient import TestClient

from nerfgrad.api.rest import create_app
from nerfgrad.batching import BatchConfig
from nerfgrad.dataplane import GeometryService
from nerfgrad.engine import Engine
from nerfgrad.scene import Scene
from nerfgrad.validation import Limits

BIN = "application/octet-stream"
PTS = [[0.0, 0.0, 0.6], [0.9, -0.2, 0.1], [2.0, 0.1, -0.3]]  # the last one outside the bounds


@pytest.fixture(scope="module")
def client(scene: Scene):
    service = GeometryService([scene], BatchConfig(), Limits(max_points=1000, max_body_bytes=200_000))
    with TestClient(create_app(service)) as c:
        yield c


def _bin(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


# --- health, scenes, docs ----------------------------------------------------------------------

def test_health_ready_and_scenes(client: TestClient, scene: Scene) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready", "scenes": [SCENE]}
    (s,) = client.get("/scenes").json()
    assert s == {"name": SCENE, "units": scene.units, "bounds": {"lo": [-1.5] * 3, "hi": [1.5] * 3},
                 "radius_range": list(scene.radius_range.world), "distance_method": "bisection", "k": 2}
    assert client.get(f"/scenes/{SCENE}").json() == scene.metadata()


def test_not_ready_without_scenes() -> None:
    with TestClient(create_app(GeometryService([]))) as c:
        _problem(c.get("/readyz"), 503, "no scenes loaded")
        assert c.get("/scenes").json() == []
        assert c.get("/healthz").status_code == 200


def test_metrics(client: TestClient) -> None:
    client.post(f"/scenes/{SCENE}/gradient", json={"points": PTS})
    text = client.get("/metrics").text
    for series in ('nerfgrad_requests_total{endpoint="/scenes/{scene}/gradient",protocol="rest",status="200"}',
                   "nerfgrad_request_duration_seconds_bucket", 'nerfgrad_batch_points_count{kind="gradient"',
                   "nerfgrad_batch_requests_bucket", "nerfgrad_queue_delay_seconds_bucket"):
        assert series in text, series


def test_openapi_states_units_sign_formats_and_examples(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert "AWAY" in spec["info"]["description"] and "World (scene) units" in spec["info"]["description"]
    for kind in ("occupancy", "esdf", "gradient"):
        op = spec["paths"][f"/scenes/{{scene}}/{kind}"]["post"]
        content = op["requestBody"]["content"]
        assert set(content) == {"application/json", BIN}
        assert content["application/json"]["schema"]["examples"]
        assert {"200", "404", "413", "422", "503"} <= set(op["responses"])
        assert BIN in op["responses"]["200"]["content"]
    grad = json.dumps(spec["components"]["schemas"]["GradientResponse"])
    assert "AWAY from the nearest obstacle" in grad and "world (scene) units" in grad


# --- the JSON and binary contracts -------------------------------------------------------------

def test_gradient_esdf_occupancy_json(client: TestClient, engine: Engine) -> None:
    x = np.array(PTS, np.float32)
    r = client.post(f"/scenes/{SCENE}/gradient", json={"points": PTS})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    d, g = engine.gradient(x)
    # the JSON floats are the float32 answers, exactly
    assert np.array_equal(np.array(r.json()["distance"], np.float32), d.numpy())
    assert np.array_equal(np.array(r.json()["gradient"], np.float32), g.numpy())
    r = client.post(f"/scenes/{SCENE}/esdf", json={"points": PTS, "method": "logit"})
    assert np.array_equal(np.array(r.json()["distance"], np.float32), engine.esdf(x, "logit").numpy())
    r = client.post(f"/scenes/{SCENE}/occupancy", json={"points": PTS, "radius": 0.05})
    assert np.array_equal(np.array(r.json()["probability"], np.float32), engine.occupancy(x, 0.05).numpy())
    radii = [0.01, 0.2, 0.3]
    r = client.post(f"/scenes/{SCENE}/occupancy", json={"points": PTS, "radii": radii})
    assert np.array_equal(np.array(r.json()["probability"], np.float32),
                          engine.occupancy(x, np.array(radii, np.float32)).numpy())


def test_binary_in_and_out(client: TestClient, engine: Engine) -> None:
    x = np.random.default_rng(0).uniform(-1.6, 1.6, size=(500, 3)).astype(np.float32)
    h = {"content-type": BIN, "accept": BIN, "x-shape": "500,3"}
    r = client.post(f"/scenes/{SCENE}/gradient", content=_bin(x), headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == BIN
    assert r.headers["x-shape"] == "500,4" and r.headers["x-fields"] == "distance,gx,gy,gz"
    out = np.frombuffer(r.content, dtype="<f4").reshape(500, 4)
    d, g = engine.gradient(x)
    assert np.array_equal(out[:, 0], d.numpy()) and np.array_equal(out[:, 1:], g.numpy())
    # binary in, JSON out, and the logit method as a query parameter
    r = client.post(f"/scenes/{SCENE}/esdf?method=logit", content=_bin(x), headers={**h, "accept": "application/json"})
    assert np.array_equal(np.array(r.json()["distance"], np.float32), engine.esdf(x, "logit").numpy())
    # JSON in, binary out
    r = client.post(f"/scenes/{SCENE}/esdf", json={"points": x.tolist()}, headers={"accept": BIN})
    assert r.headers["x-shape"] == "500" and r.headers["x-fields"] == "distance"
    assert np.array_equal(np.frombuffer(r.content, "<f4"), engine.esdf(x).numpy())
    # occupancy: one radius as a query parameter, or per point as a 4th column
    r = client.post(f"/scenes/{SCENE}/occupancy?radius=0.05", content=_bin(x), headers=h)
    assert np.array_equal(np.frombuffer(r.content, "<f4"), engine.occupancy(x, 0.05).numpy())
    rr = np.linspace(0.01, 0.3, 500, dtype=np.float32)
    r = client.post(f"/scenes/{SCENE}/occupancy", content=_bin(np.column_stack((x, rr))), headers={**h, "x-shape": "500,4"})
    assert r.headers["x-fields"] == "probability"
    assert np.array_equal(np.frombuffer(r.content, "<f4"), engine.occupancy(x, rr).numpy())


def test_concurrent_http_requests_get_exactly_the_numbers_of_separate_calls(scene: Scene, engine: Engine) -> None:
    rng = np.random.default_rng(1)
    bodies = [rng.uniform(-1.6, 1.6, size=(int(rng.integers(1, 20)), 3)).astype(np.float32) for _ in range(40)]

    async def go() -> tuple[list[httpx.Response], int]:
        service = GeometryService([scene], BatchConfig(max_wait_us=20_000))
        await service.start()
        try:
            app = create_app(service, own_lifecycle=False)
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
                rs = await asyncio.gather(*(c.post(f"/scenes/{SCENE}/gradient", json={"points": b.tolist()})
                                            for b in bodies))
            return rs, service.stats()[SCENE]["engine_calls"]
        finally:
            await service.stop()

    responses, calls = asyncio.run(go())
    for b, r in zip(bodies, responses):
        d, g = engine.gradient(b)
        assert np.array_equal(np.array(r.json()["distance"], np.float32), d.numpy())
        assert np.array_equal(np.array(r.json()["gradient"], np.float32), g.numpy())
    assert calls < 40  # merged


# --- errors ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["occupancy", "esdf", "gradient"])
def test_unknown_scene_is_404(client: TestClient, kind: str) -> None:
    body = {"points": PTS, **({"radius": 0.05} if kind == "occupancy" else {})}
    p = _problem(client.post(f"/scenes/nowhere/{kind}", json=body), 404, "no scene named 'nowhere'")
    assert p["code"] == "NOT_FOUND" and p["instance"] == f"/scenes/nowhere/{kind}"
    _problem(client.post(f"/scenes/Not_A_Name/{kind}", json=body), 404, "no scene named")
    _problem(client.get("/scenes/nowhere"), 404, "no scene named")


@pytest.mark.parametrize("body,fragment", [
    ('{"points": [[NaN, 0, 0]]}', "points[0][0] is not finite"),
    ('{"points": [[0, Infinity, 0]]}', "points[0][1] is not finite"),
    ('{"points": [[0, 0, 0], [0, 0, -Infinity]]}', "points[1][2] is not finite"),
    ('{"points": [[1e39, 0, 0]]}', "beyond float32 range"),
    ('{"points": [[0, 0]]}', "shape (N, 3)"),
    ('{"points": [[0, 0, 0], [1, 1]]}', "[x, y, z] triples"),
    ('{"points": []}', "empty"),
    ('{"points": [["0.5", 0, 0]]}', "points.0.0"),
    ('{"points": "all of them"}', "points"),
    ('{"pts": [[0, 0, 0]]}', "points"),
    ('{"points": [[0, 0, 0]], "method": "exact"}', "unknown distance method 'exact'"),
    ('{"points": [[0, 0, 0]], "radius": 0.1}', "radius: Extra inputs are not permitted"),
    ('{"points": [[0, 0, 0]', "Invalid JSON"),
])
def test_bad_json_is_422(client: TestClient, body: str, fragment: str) -> None:
    r = client.post(f"/scenes/{SCENE}/gradient", content=body, headers={"content-type": "application/json"})
    p = _problem(r, 422, fragment)
    assert p["code"] == "INVALID_ARGUMENT"


@pytest.mark.parametrize("extra,fragment", [
    ({"radius": 0.001}, "radius 0.001 is outside the scene's trained range [0.0075, 0.375]"),
    ({"radius": 0.5}, "outside the scene's trained range"),
    ({"radii": [0.1, 0.1, 0.9]}, "radii[2] = 0.9 is outside"),
    ({"radii": [0.1]}, "one value per point (3)"),
    ({}, "exactly one of 'radius'"),
    ({"radius": 0.1, "radii": [0.1, 0.1, 0.1]}, "exactly one of 'radius'"),
])
def test_bad_radius_is_422(client: TestClient, extra: dict, fragment: str) -> None:
    p = _problem(client.post(f"/scenes/{SCENE}/occupancy", json={"points": PTS, **extra}), 422, fragment)
    assert p["field"] in ("radius", "radii")
    literal = client.post(f"/scenes/{SCENE}/occupancy", content='{"points": [[0, 0, 0]], "radius": NaN}',
                          headers={"content-type": "application/json"})
    _problem(literal, 422, "'radius' must be a finite number")


def test_binary_errors(client: TestClient) -> None:
    x = np.zeros((4, 3), np.float32)
    h = {"content-type": BIN}
    url = f"/scenes/{SCENE}/gradient"
    _problem(client.post(url, content=_bin(x), headers=h), 422, "X-Shape header")
    _problem(client.post(url, content=_bin(x), headers={**h, "x-shape": "four"}), 422, "is not 'N,3'")
    _problem(client.post(url, content=_bin(x), headers={**h, "x-shape": "4,2"}), 422, "expected 'N,3'")
    _problem(client.post(url, content=_bin(x), headers={**h, "x-shape": "5,3"}), 422, "48 bytes but X-Shape 5,3 needs 60")
    x[2, 1] = np.nan
    _problem(client.post(url, content=_bin(x), headers={**h, "x-shape": "4,3"}), 422, "points[2][1] is not finite")
    occ = f"/scenes/{SCENE}/occupancy"
    _problem(client.post(occ, content=_bin(np.zeros((4, 3))), headers={**h, "x-shape": "4,3"}), 422, "exactly one")
    _problem(client.post(occ + "?radius=0.1", content=_bin(np.full((4, 4), 0.1)), headers={**h, "x-shape": "4,4"}),
             422, "not both")
    _problem(client.post(occ + "?radius=nan", content=_bin(np.zeros((4, 3))), headers={**h, "x-shape": "4,3"}),
             422, "finite number")
    # a query parameter on a JSON body is a mistake, not a second way
    _problem(client.post(url + "?method=logit", json={"points": PTS}), 422, "put it in the JSON body")


def test_too_many_points_is_413(client: TestClient) -> None:
    many = [[0.0, 0.0, 0.0]] * 1001
    p = _problem(client.post(f"/scenes/{SCENE}/esdf", json={"points": many}), 413, "1001 points", "limit of 1000")
    assert p["code"] == "RESOURCE_EXHAUSTED"
    r = client.post(f"/scenes/{SCENE}/esdf", content=_bin(np.zeros((1001, 3))),
                    headers={"content-type": BIN, "x-shape": "1001,3"})
    _problem(r, 413, "1001 points")


def test_too_large_a_body_is_413_before_parsing(client: TestClient) -> None:
    big = b'{"points": [' + b"[0.0, 0.0, 0.0]," * 20_000 + b"[0, 0, 0]]}"  # > 200,000 bytes
    r = client.post(f"/scenes/{SCENE}/gradient", content=big, headers={"content-type": "application/json"})
    _problem(r, 413, "exceeds the limit of 200000 bytes")

    def chunks():  # no Content-Length: counted while it streams in
        for _ in range(20):
            yield b" " * 20_000

    r = client.post(f"/scenes/{SCENE}/gradient", content=chunks(), headers={"content-type": "application/json"})
    _problem(r, 413, "body exceeds the limit")


def test_other_http_errors_are_problems_too(client: TestClient) -> None:
    _problem(client.post(f"/scenes/{SCENE}/gradient", content="points", headers={"content-type": "text/plain"}),
             415, "unsupported content type 'text/plain'")
    _problem(client.get(f"/scenes/{SCENE}/gradient"), 405, "Method Not Allowed")
    _problem(client.get("/nothing/here"), 404, "Not Found")


def test_a_full_queue_is_503_with_retry_after(scene: Scene) -> None:
    async def go() -> list[httpx.Response]:
        service = GeometryService([scene], BatchConfig(queue_size=2, max_wait_us=300_000, retry_after_s=3))
        await service.start()
        try:
            app = create_app(service, own_lifecycle=False)
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
                return await asyncio.gather(*(c.post(f"/scenes/{SCENE}/esdf", json={"points": PTS}) for _ in range(6)))
        finally:
            await service.stop()

    rs = asyncio.run(go())
    ok = [r for r in rs if r.status_code == 200]
    busy = [r for r in rs if r.status_code == 503]
    assert len(ok) == 2 and len(busy) == 4  # two admitted; the rest refused at once, not queued
    for r in busy:
        assert r.headers["retry-after"] == "3"
        assert _problem(r, 503, "queued")["code"] == "UNAVAILABLE"
