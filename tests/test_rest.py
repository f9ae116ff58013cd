"""The REST API in-process (TestClient and httpx over ASGI): the JSON and binary contracts, every
error path as RFC 9457 problem+json, health, metrics, OpenAPI, and concurrency through the batcher."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import httpx
import numpy as np
import pytest
from _problem import problem as _problem
from conftest import SCENE
from fastapi.testclient import TestClient

from nerfgrad.api.rest import create_app
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.engine import Engine
from nerfgrad.motion.rmp import RmpParams
from nerfgrad.scene import Scene
from tools.testing import LiveServer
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
    # everything a client's SceneInfo holds, so that listing the scenes is one request
    assert s == {"name": SCENE, "units": scene.units, "bounds": {"lo": [-1.5] * 3, "hi": [1.5] * 3},
                 "radius_range": list(scene.radius_range.world), "distance_method": "bisection", "k": 2,
                 "max_points": 1000, "default_params": RmpParams.for_scene(scene.rmp).to_dict(),
                 "version": scene.version, "lipschitz": scene.distance.lipschitz_bound, "table": None,
                 "metadata": scene.metadata()}
    assert len(s["version"]) == 16 and int(s["version"], 16) >= 0
    assert set(s["default_params"]) == set(RmpParams.names())
    described = client.get(f"/scenes/{SCENE}").json()
    serving = described.pop("serving")
    assert described == scene.metadata()  # scene.json, and how it is served:
    assert serving["version"] == scene.version and serving["last_error"] is None
    assert abs(serving["loaded_at"] - time.time()) < 3600
    assert client.get("/scenes", params={"name": SCENE}).json() == [s]  # one scene, the same entry
    _problem(client.get("/scenes", params={"name": "nowhere"}), 404, "no scene named 'nowhere'")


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


@pytest.mark.parametrize("accept,want", [
    (None, "json"),
    ("", "json"),
    ("*/*", "json"),  # equal preference: JSON, the default
    ("application/*", "json"),
    ("application/json", "json"),
    ("application/json; charset=utf-8", "json"),
    (BIN, "binary"),
    ("Application/Octet-Stream", "binary"),  # media types are case-insensitive
    (f"{BIN}, */*;q=0.1", "binary"),
    (f"{BIN}, */*", "binary"),  # equal q: the more specific range wins
    (f"{BIN}, application/json", "json"),  # an exact tie: JSON
    (f"{BIN};q=0.5, application/json", "json"),
    (f"application/json;q=0.2, {BIN};q=0.9", "binary"),
    (f"{BIN};q=0", 406),  # q=0 is "not acceptable", and JSON is not named
    (f"{BIN};q=0, */*", "json"),
    (f"application/json;q=0, {BIN};q=0.001", "binary"),
    (f"*/*;q=0, {BIN}", "binary"),
    ("application/json;q=0", 406),
    (f"application/json;q=0, {BIN};q=0", 406),
    ("text/html", 406),
    ("image/*", 406),
    ("*/*;q=0", 406),
    (f"{BIN};q=high, application/json;q=0.5", "json"),  # an unreadable range is dropped, not trusted
    (f"{BIN};q=1.5", 406),  # q out of [0, 1]: dropped too
    ("*/json, ,;;, /", 406),  # nothing readable names JSON or binary
])
def test_accept_is_negotiated_by_preference(client: TestClient, accept: str | None, want: str | int) -> None:
    url = f"/scenes/{SCENE}/esdf"
    headers = {} if accept is None else {"accept": accept}
    service = client.app.state.service
    before = service.stats()[SCENE]["requests"]
    r = client.post(url, json={"points": PTS}, headers=headers)
    if want == 406:
        p = _problem(r, 406, "admits neither application/json nor application/octet-stream")
        assert p["code"] == "INVALID_ARGUMENT" and p["instance"] == url
        assert service.stats()[SCENE]["requests"] == before  # refused before the query ran
        return
    assert r.status_code == 200, r.text
    if want == "binary":
        assert r.headers["content-type"] == BIN and r.headers["x-shape"] == "3"
        assert np.frombuffer(r.content, "<f4").shape == (3,)
    else:
        assert r.headers["content-type"] == "application/json" and len(r.json()["distance"]) == 3


def test_accept_applies_to_every_query_and_repeated_headers_combine(client: TestClient) -> None:
    x = np.zeros((2, 3), np.float32)
    h = {"content-type": BIN, "x-shape": "2,3", "accept": f"{BIN};q=0"}
    for path in ("occupancy?radius=0.05", "esdf", "gradient"):
        _problem(client.post(f"/scenes/{SCENE}/{path}", content=_bin(x), headers=h), 406, "admits neither")
    # two Accept fields are one list (RFC 9110 §5.3): the second one's JSON preference counts
    r = client.post(f"/scenes/{SCENE}/esdf", json={"points": PTS},
                    headers=[("accept", f"{BIN};q=0.3"), ("accept", "application/json")])
    assert r.headers["content-type"] == "application/json"


def test_openapi_states_what_the_server_enforces(client: TestClient) -> None:
    """The document agrees with the server (tests/test_contract.py checks it by generated
    requests): X-Shape with binary bodies, three numbers per vector, this server's point limit and
    its scene's ranges, one robot or many, and a null 'params'."""
    spec = client.get("/openapi.json").json()

    def body(kind: str) -> dict:
        return spec["paths"][f"/scenes/{{scene}}/{kind}"]["post"]["requestBody"]["content"]["application/json"]["schema"]

    for kind in ("occupancy", "esdf", "gradient"):
        op = spec["paths"][f"/scenes/{{scene}}/{kind}"]["post"]
        (shape,) = [p for p in op["parameters"] if p["name"] == "X-Shape"]
        assert shape["in"] == "header" and f"Required with {BIN} bodies" in shape["description"]
        assert "X-Shape" in op["requestBody"]["content"][BIN]["schema"]["description"]
        points = body(kind)["properties"]["points"]
        assert (points["minItems"], points["maxItems"]) == (1, 1000)  # this client's Limits(max_points=1000)
        assert (points["items"]["minItems"], points["items"]["maxItems"]) == (3, 3)
    radius = body("occupancy")["properties"]["radius"]["anyOf"][0]
    assert (radius["minimum"], radius["maximum"]) == (0.0075, 0.375)  # the scene's trained range
    assert {tuple(b["required"]) for b in body("occupancy")["oneOf"]} == {("radius",), ("radii",)}
    rmp, plan = body("rmp"), body("plan")
    assert {tuple(b["required"]) for b in rmp["oneOf"]} == {("position", "goal"), ("states",)}
    for schema in (rmp, plan):
        assert "null" in schema["properties"]["params"]["type"]
    start = plan["properties"]["start"]
    assert (start["minItems"], start["maxItems"]) == (3, 3)
    assert (start["items"]["minimum"], start["items"]["maximum"]) == (-4.5, 4.5)  # bounds [-1.5, 1.5] + 1 box


def test_params_null_is_no_overrides(client: TestClient) -> None:
    robot = {"position": [1.2, 1.2, 1.2], "goal": [-1.2, -1.2, 1.2]}
    plain = client.post(f"/scenes/{SCENE}/rmp", json=robot)
    assert plain.status_code == 200
    assert client.post(f"/scenes/{SCENE}/rmp", json={**robot, "params": None}).json() == plain.json()
    r = client.post(f"/scenes/{SCENE}/plan", json={"start": robot["position"], "goal": robot["goal"], "max_steps": 3,
                                                   "params": None})
    assert r.status_code == 200 and r.json()["steps"] <= 3


@pytest.mark.parametrize("path", ["occupancy", "esdf", "gradient", "rmp", "plan"])
def test_a_body_without_content_type_is_415(client: TestClient, path: str) -> None:
    r = client.post(f"/scenes/{SCENE}/{path}", content=json.dumps({"points": PTS, "radius": 0.1}))
    assert "content-type" not in r.request.headers
    _problem(r, 415, "the request has no Content-Type")


def test_openapi_lists_406_for_the_queries(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for kind in ("occupancy", "esdf", "gradient"):
        assert "406" in spec["paths"][f"/scenes/{{scene}}/{kind}"]["post"]["responses"]


async def _asgi(app, headers: list[tuple[bytes, bytes]], chunks: list[bytes]) -> tuple[int, bytes]:
    """One POST straight into the ASGI app with exactly these headers, as an ASGI server that passes
    Content-Length through unparsed would deliver it; (status, body)."""
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": f"/scenes/{SCENE}/esdf", "raw_path": f"/scenes/{SCENE}/esdf".encode(), "query_string": b"",
             "root_path": "", "headers": [(b"content-type", b"application/json"), *headers],
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}
    messages = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]
    out: list[dict] = []

    async def receive() -> dict:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(msg: dict) -> None:
        out.append(msg)

    await app(scope, receive, send)
    return out[0]["status"], b"".join(m.get("body", b"") for m in out[1:])


BODY = json.dumps({"points": PTS}).encode()


@pytest.mark.parametrize("values,status,fragment", [
    ([b"abc"], 400, "'abc' is not a non-negative integer"),
    ([b"-5"], 400, "'-5' is not a non-negative integer"),
    ([b"+5"], 400, "is not a non-negative integer"),
    ([b"0x10"], 400, "is not a non-negative integer"),
    ([b""], 400, "is not a non-negative integer"),
    (["\u0663".encode()], 400, "is not a non-negative integer"),  # a non-ASCII digit (Arabic-Indic three)
    ([b"10", b"20"], 400, "'10, 20' states different lengths"),
    ([b"10, 20"], 400, "states different lengths"),
    ([b"9" * 5000], 413, "(5000 digits) bytes exceeds the limit of 200000 bytes"),  # compared, not converted
    ([b"200001"], 413, "body of 200001 bytes exceeds the limit of 200000 bytes"),
    ([str(len(BODY)).encode()] * 2, 200, ""),  # the same value twice is that value (RFC 9110 §8.6)
    ([f"{len(BODY)}, 0{len(BODY)}".encode()], 200, ""),
])
def test_a_malformed_content_length_is_400_and_a_large_one_413(client: TestClient, values: list[bytes], status: int,
                                                               fragment: str) -> None:
    got, body = client.portal.call(_asgi, client.app, [(b"content-length", v) for v in values], [BODY])
    assert got == status, body
    if status != 200:
        p = json.loads(body)
        assert p["status"] == status and fragment in p["detail"], p
        assert p["code"] == ("INVALID_ARGUMENT" if status == 400 else "RESOURCE_EXHAUSTED")


def test_a_body_longer_than_its_content_length_is_still_bounded(client: TestClient) -> None:
    """The limit counts the bytes that arrive, not the ones the header claims."""
    got, body = client.portal.call(_asgi, client.app, [(b"content-length", b"10")], [b" " * 150_000] * 2)
    assert got == 413 and b"body exceeds the limit of 200000 bytes" in body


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
    # alone, a few points are the compiled kernel's; merged past its 64 rows, the torch path's:
    # the same numbers within the kernel's stated bounds (decision 0018), bit for bit on each path
    from nerfgrad import compiled

    d_bound = compiled.distance_bound(engine.r_min, engine.r_max, scene.distance.bisection_steps)
    for b, r in zip(bodies, responses):
        d, g = engine.gradient(b)
        got_d, got_g = np.array(r.json()["distance"], np.float32), np.array(r.json()["gradient"], np.float32)
        assert np.abs(got_d - d.numpy()).max() <= d_bound
        assert (np.linalg.norm(got_g - g.numpy(), axis=1)
                <= compiled.GRADIENT_BOUND * np.maximum(np.linalg.norm(g.numpy(), axis=1), 1.0)).all()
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
    ('{"points": [[1e39, 0, 0]]}', "points[0][0] = 1e+39 is beyond the bound of +-1e+06 world units"),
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


def test_a_json_body_takes_the_query_parameters_the_schema_offers_it(client: TestClient) -> None:
    """The OpenAPI document offers ?method= and ?radius= on every body (schemathesis sent them
    with JSON and was told 422 "is for binary bodies"): a JSON body may use them in place of its
    own fields; given in both, they must agree."""
    for path in ("esdf", "gradient"):
        url = f"/scenes/{SCENE}/{path}"
        by_body = client.post(url, json={"points": PTS, "method": "logit"})
        by_query = client.post(url + "?method=logit", json={"points": PTS})
        both = client.post(url + "?method=logit", json={"points": PTS, "method": "logit"})
        assert by_body.status_code == by_query.status_code == both.status_code == 200
        assert by_query.json() == both.json() == by_body.json()
        _problem(client.post(url + "?method=logit", json={"points": PTS, "method": "bisection"}), 422,
                 "'method' is 'bisection' in the body and 'logit' in the query")
    occ = f"/scenes/{SCENE}/occupancy"
    by_body = client.post(occ, json={"points": PTS, "radius": 0.05})
    by_query = client.post(occ + "?radius=0.05", json={"points": PTS})
    assert by_body.status_code == by_query.status_code == 200 and by_body.json() == by_query.json()
    _problem(client.post(occ + "?radius=0.1", json={"points": PTS, "radius": 0.05}), 422, "in the query")
    _problem(client.post(occ + "?radius=0.05", json={"points": PTS, "radii": [0.05] * len(PTS)}), 422, "not both")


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


# --- over a real uvicorn server (raw sockets: an HTTP client library would fix the headers) -----

@pytest.fixture(scope="module")
def live(scenes_dir):
    with LiveServer(scenes_dir, limits=Limits(max_points=1000, max_body_bytes=200_000)) as srv:
        yield srv


def _connect(live: LiveServer) -> socket.socket:
    host, port = live.http_url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=20)


def _head(path: str, headers: str) -> bytes:
    return f"POST {path} HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n{headers}\r\n".encode()


def _responses_on(s: socket.socket) -> list[tuple[int, bytes]]:
    """Every (status, body) the server writes on ``s`` until it closes the connection or goes quiet."""
    data = b""
    s.settimeout(5)
    try:
        while chunk := s.recv(65536):
            data += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    out = []
    while data.startswith(b"HTTP/1.1 "):
        head, _, rest = data.partition(b"\r\n\r\n")
        n = int(next(line.split(b":")[1] for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")))
        out.append((int(head[9:12]), rest[:n]))
        data = rest[n:]
    return out


@pytest.mark.e2e
@pytest.mark.parametrize("header", ["Content-Length: abc", "Content-Length: -5", "Content-Length: 3, 4",
                                    "Content-Length: 3\r\nContent-Length: 4"])
def test_live_malformed_content_length_is_400(live: LiveServer, header: str) -> None:
    """uvicorn's parser refuses these before the app; the connection layer (api/http.py) answers a
    problem body, never a 413, plain text or a hang."""
    with _connect(live) as s:
        s.sendall(_head(f"/scenes/{SCENE}/esdf", header + "\r\n") + b"{}")
        ((status, body),) = _responses_on(s)
    assert status == 400
    p = json.loads(body)
    assert p["status"] == 400 and p["code"] == "INVALID_ARGUMENT" and "Content-Length" in p["detail"]


@pytest.mark.e2e
@pytest.mark.parametrize("path", ["/scenes/%2e%2e%2f", "/scenes/%2e%2e", "/scenes/../", f"/scenes/{SCENE}/"])
def test_live_dot_segments_and_trailing_slashes_are_404_problems(live: LiveServer, path: str) -> None:
    """Never a 307 redirect (to "/scenes/..", say): a path either names a route or is not found."""
    with _connect(live) as s:
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n".encode())
        ((status, body),) = _responses_on(s)
    assert status == 404 and json.loads(body)["code"] == "NOT_FOUND"


@pytest.mark.e2e
def test_live_over_limit_content_length_is_413_unread(live: LiveServer) -> None:
    with _connect(live) as s:
        s.sendall(_head(f"/scenes/{SCENE}/esdf", "Content-Length: 900000000\r\n"))  # 900 MB announced, none sent
        ((status, body),) = _responses_on(s)
    assert status == 413 and b"body of 900000000 bytes exceeds the limit of 200000 bytes" in body


@pytest.mark.e2e
def test_live_unending_chunked_body_is_refused_at_the_limit(live: LiveServer) -> None:
    """A chunked body that has not ended (no last chunk, ever): the server answers 413 as soon as
    the bytes passed the limit, instead of waiting for the end with the body buffered."""
    chunk = b"4000\r\n" + b" " * 0x4000 + b"\r\n"  # 16 KiB of data each
    with _connect(live) as s:
        # just past the limit and no further, so that the server reads all we sent and closes cleanly
        s.sendall(_head(f"/scenes/{SCENE}/esdf", "Transfer-Encoding: chunked\r\n") + chunk * (200_000 // 0x4000 + 1))
        ((status, body),) = _responses_on(s)
    assert status == 413 and b"body exceeds the limit of 200000 bytes" in body


@pytest.mark.e2e
def test_live_bytes_beyond_the_content_length_are_not_this_body(live: LiveServer) -> None:
    """The body is what Content-Length says. The bytes after it are the next request: answered as
    such when they are one, 400 (from uvicorn, which then closes) when they are not; never read
    into this body."""
    body = json.dumps({"points": PTS}).encode()
    head = _head(f"/scenes/{SCENE}/esdf", f"Content-Length: {len(body)}\r\n")
    with _connect(live) as s:
        s.sendall(head + body + b"GET /healthz HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n")
        (first, distances), (second, health) = _responses_on(s)
    assert first == 200 and len(json.loads(distances)["distance"]) == 3
    assert second == 200 and json.loads(health) == {"status": "ok"}
    with _connect(live) as s:
        s.sendall(head + body + b"x" * 5000)
        assert [st for st, _ in _responses_on(s)][-1:] == [400]
    assert httpx.get(live.http_url + "/healthz").status_code == 200
