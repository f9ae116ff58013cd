"""REST motion policies end to end: POST /scenes/{scene}/rmp and /plan on the trained test scene.

The answers must be exactly the policy (rmp.rmp_step / rmp.rollout) on the engine's own distance
and gradient, through one batched engine call per /rmp request; /plan must stop where the
bisection distance bottoms out (collision_distance) and reach goals in free space; every
bad input is RFC 9457 problem+json; a full rollout pool is 503 with Retry-After, and a /plan whose
client disconnects stops its rollout. The HTTP client's rmp_step/rollout run against a live server,
and ``nerfgrad eval-planning`` runs on the served test scene with a small voxel ground truth.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
import torch
from _problem import problem as _problem
from conftest import SCENE
from fastapi.testclient import TestClient

from nerfgrad.api.rest import create_app
from nerfgrad.api.schemas import RMP_PARAM_DOCS
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.pipeline.demo import DEMO_TRUTH
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.engine import Engine
from nerfgrad.motion.guide import FreeSpaceGrid, GuideConfig, follower
from nerfgrad.motion.rmp import RmpParams, rmp_step, rollout
from nerfgrad.serving.motion import MAX_ROLLOUT_STEPS, MotionConfig, collision_distance
from nerfgrad.scene import Scene
from nerfgrad.validation import Limits

RMP, PLAN = f"/scenes/{SCENE}/rmp", f"/scenes/{SCENE}/plan"
FREE_START, FREE_GOAL = [1.2, 1.2, 1.2], [0.2, 1.2, 1.2]  # > 0.8 units from every demo obstacle
THROUGH_START, THROUGH_GOAL = [1.2, 0.0, 0.0], [-1.2, 0.0, 0.0]  # straight through the sphere at x = 0.5
BLIND = {"obstacle_eta_rep": 0.0, "obstacle_eta_damp": 0.0}  # the goal attractor alone


@pytest.fixture(scope="module")
def service(scene: Scene) -> GeometryService:
    return GeometryService([scene], BatchConfig(threads=1), Limits(max_points=1000, max_body_bytes=200_000))


@pytest.fixture(scope="module")
def client(service: GeometryService):
    with TestClient(create_app(service)) as c:
        yield c


def _f32(v) -> torch.Tensor:
    return torch.tensor(np.asarray(v, dtype=np.float32))


def _expected(engine: Engine, scene: Scene, x, v, g, overrides=None) -> tuple[torch.Tensor, ...]:
    """The policy computed here, from the engine's own distance and gradient."""
    x, v, g = _f32(x), _f32(v), _f32(g)
    d, grad = engine.gradient(x)
    a, _ = rmp_step(x, v, g, d, grad, RmpParams.for_scene(scene.rmp, overrides))
    return a, d, grad


# --- /rmp ----------------------------------------------------------------------------------------

def test_rmp_one_robot_is_rmp_step_on_the_engine_gradient(client: TestClient, engine: Engine, scene: Scene) -> None:
    x, v, g = [0.2, 0.9, 0.5], [0.1, -0.3, 0.0], [-1.0, -1.0, 0.8]
    r = client.post(RMP, json={"position": x, "velocity": v, "goal": g})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    body = r.json()
    a, d, grad = _expected(engine, scene, [x], [v], [g])
    assert len(body["acceleration"]) == 3 and isinstance(body["distance"], float) and len(body["gradient"]) == 3
    # the distance and gradient are the engine's float32 answers, exactly
    assert np.float32(body["distance"]) == d.numpy()[0]
    assert np.array_equal(np.array(body["gradient"], np.float32), grad.numpy()[0])
    np.testing.assert_allclose(body["acceleration"], a.numpy()[0], rtol=1e-6, atol=1e-6)
    # velocity omitted: a robot at rest
    rest = client.post(RMP, json={"position": x, "goal": g}).json()
    np.testing.assert_allclose(rest["acceleration"], _expected(engine, scene, [x], [[0, 0, 0]], [g])[0].numpy()[0],
                               rtol=1e-6, atol=1e-6)


def test_rmp_many_states_is_one_engine_call(client: TestClient, service: GeometryService, engine: Engine,
                                            scene: Scene) -> None:
    rng = np.random.default_rng(0)
    x, v, g = rng.uniform(-1.4, 1.4, (64, 3)), rng.uniform(-0.5, 0.5, (64, 3)), rng.uniform(-1.4, 1.4, (64, 3))
    v[3] = 0.0
    states = [{"position": a.tolist(), "velocity": b.tolist(), "goal": c.tolist()} for a, b, c in zip(x, v, g)]
    del states[3]["velocity"]  # optional per state: at rest
    overrides = {"goal_alpha": 3.0, "obstacle_r": 0.25}
    before = service.stats()[SCENE]["engine_calls"]
    r = client.post(RMP, json={"states": states, "params": overrides})
    assert r.status_code == 200, r.text
    assert service.stats()[SCENE]["engine_calls"] - before == 1  # one forward + backward pass for 64 robots
    body = r.json()
    a, d, grad = _expected(engine, scene, x, v, g, overrides)
    assert np.array_equal(np.array(body["distance"], np.float32), d.numpy())
    assert np.array_equal(np.array(body["gradient"], np.float32), grad.numpy())
    np.testing.assert_allclose(body["acceleration"], a.numpy(), rtol=1e-5, atol=1e-5)
    # the overrides matter: the scene's defaults give another answer
    a_default = _expected(engine, scene, x, v, g)[0]
    assert not np.allclose(body["acceleration"], a_default.numpy(), atol=1e-3)


# --- /plan ---------------------------------------------------------------------------------------

def test_collision_distance_is_the_bisection_floor(engine: Engine, scene: Scene) -> None:
    floor = collision_distance(scene)
    lo, hi = scene.radius_range.world
    assert floor == pytest.approx(lo + (hi - lo) / 2 ** (scene.distance.bisection_steps + 1), rel=1e-5)
    assert floor > lo  # so a threshold of r_min itself would never fire
    d = engine.esdf(torch.tensor([[0.5, 0.0, 0.0]]))  # the centre of a demo sphere of radius 0.4
    assert float(d[0]) == floor


@pytest.mark.slow
def test_plan_reaches_in_free_space_and_is_the_rollout(client: TestClient, engine: Engine, scene: Scene) -> None:
    r = client.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 1500, "tolerance": 0.05})
    assert r.status_code == 200, r.text
    p = r.json()
    assert p["status"] == "reached"
    pos, vel, acc, dist = (np.array(p[k], np.float64) for k in ("positions", "velocities", "accelerations", "distance"))
    n = p["steps"]
    assert pos.shape == (n + 1, 3) and vel.shape == (n + 1, 3) and acc.shape == (n, 3) and dist.shape == (n + 1,)
    np.testing.assert_allclose(pos[0], FREE_START, atol=1e-6)
    assert np.linalg.norm(pos[-1] - FREE_GOAL) < 0.05 and np.linalg.norm(vel[-1]) < 0.1
    assert p["min_clearance"] == pytest.approx(dist.min(), rel=1e-6)
    assert p["path_length"] == pytest.approx(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum(), rel=1e-4)
    assert np.all(DEMO_TRUTH.signed_distance(pos) > 0.3)  # really in free space all the way
    # the default guide: the rollout follows the scene's grid path, as in process
    grid = FreeSpaceGrid.build(lambda q: engine.esdf(q).numpy(), scene.bounds.lo, scene.bounds.hi, GuideConfig())
    ref = rollout(engine.distance_and_gradient, FREE_START, FREE_GOAL, RmpParams.for_scene(scene.rmp),
                  max_steps=1500, tolerance=0.05, collision_distance=collision_distance(scene),
                  guide=follower(grid, [FREE_START], [FREE_GOAL]))
    assert ref.status == ["reached"] and int(ref.steps[0]) == n
    np.testing.assert_allclose(pos, ref.trajectory(0)["positions"].numpy(), rtol=1e-5, atol=1e-5)
    # "guide": "none" is the pure RMP
    r = client.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 1500, "tolerance": 0.05,
                                "guide": "none"})
    pure = rollout(engine.distance_and_gradient, FREE_START, FREE_GOAL, RmpParams.for_scene(scene.rmp),
                   max_steps=1500, tolerance=0.05, collision_distance=collision_distance(scene))
    assert r.json()["steps"] == int(pure.steps[0])
    np.testing.assert_allclose(r.json()["positions"], pure.trajectory(0)["positions"].numpy(), rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_plan_guide_goes_around_the_sphere_where_the_pure_rmp_stalls(client: TestClient) -> None:
    """Head-on at the demo's first sphere (centre [0.5, 0, 0], radius 0.4): a local minimum."""
    body = {"start": [1.3, 0.0, 0.0], "goal": [-0.3, 0.0, 0.0], "max_steps": 3000}
    pure = client.post(PLAN, json={**body, "guide": "none"}).json()
    guided = client.post(PLAN, json=body).json()
    assert pure["status"] == "stalled", pure["status"]
    assert guided["status"] == "reached", guided["status"]  # so never at the distance's floor
    pos = np.array(guided["positions"])
    assert np.linalg.norm(pos[:, 1:], axis=1).max() > 0.4  # it went around the sphere, not through
    # the demo head is coarse (a tenth of a unit), so judge the path by the truth with that slack
    assert DEMO_TRUTH.signed_distance(pos).min() > -0.1


def test_plan_stops_at_the_collision(client: TestClient, scene: Scene) -> None:
    """The goal attractor alone drives straight into the sphere; the rollout ends where the
    bisection distance reaches its floor, and that point is inside the true obstacle."""
    r = client.post(PLAN, json={"start": THROUGH_START, "goal": THROUGH_GOAL, "max_steps": 1000, "params": BLIND,
                                "guide": "none"})
    p = r.json()
    assert r.status_code == 200 and p["status"] == "collided", p["status"]
    dist, pos = np.array(p["distance"], np.float32), np.array(p["positions"])
    floor = np.float32(collision_distance(scene))
    assert dist[-1] == floor and np.all(dist[:-1] > floor)  # stopped at the first state on the floor
    assert p["steps"] < 1000 and p["min_clearance"] == pytest.approx(float(floor))
    assert DEMO_TRUTH.signed_distance(pos[-1:])[0] <= 0.0  # a real collision by the ground truth
    assert pos[-1, 0] > 0.1  # it never got past the sphere


def test_plan_dt_and_params_dt(client: TestClient) -> None:
    """'dt' sets the control period; without it the parameters' dt is used."""
    a = client.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 10, "dt": 0.04}).json()
    b = client.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 10,
                                "params": {"dt": 0.04}}).json()
    c = client.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 10}).json()
    assert a["status"] == b["status"] == c["status"] == "max_steps" and a["steps"] == 10
    np.testing.assert_array_equal(a["positions"], b["positions"])
    assert a["path_length"] > 1.5 * c["path_length"]  # twice the period, about twice as far from rest
    zero = client.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 0}).json()
    assert zero["steps"] == 0 and zero["accelerations"] == [] and len(zero["positions"]) == 1


# --- errors --------------------------------------------------------------------------------------

@pytest.mark.parametrize("path,body", [
    (f"/scenes/nowhere/rmp", {"position": [0, 0, 0], "goal": [1, 1, 1]}),
    (f"/scenes/nowhere/plan", {"start": [0, 0, 0], "goal": [1, 1, 1]}),
    (f"/scenes/Bad..Name/rmp", {"position": [0, 0, 0], "goal": [1, 1, 1]}),
])
def test_unknown_scene_is_404(client: TestClient, path: str, body: dict) -> None:
    p = _problem(client.post(path, json=body), 404, "no scene named")
    assert p["code"] == "NOT_FOUND"


@pytest.mark.parametrize("body,fragment,field", [
    ('{"position": [NaN, 0, 0], "goal": [0, 0, 0]}', "position[0][0] is not finite", "position"),
    ('{"position": [0, 0, 0], "velocity": [0, Infinity, 0], "goal": [0, 0, 0]}', "velocity[0][1] is not finite",
     "velocity"),
    ('{"position": [0, 0, 0], "goal": [0, 0, 1e39]}', "goal[0][2] = 1e+39 is beyond the bound", "goal"),
    ('{"position": [0, 0], "goal": [0, 0, 0]}', "shape (N, 3)", "position"),
    ('{"position": [0, 0, 0]}', "give 'goal'", "goal"),
    ('{"goal": [0, 0, 0]}', "give 'position'", "position"),
    ('{}', "give 'position'", "position"),
    ('{"states": []}', "'states' is empty", "states"),
    ('{"states": [{"position": [0, 0, 0], "goal": [1, 0]}]}', "'states.goal' must have shape (N, 3)", "states.goal"),
    ('{"states": [{"position": [0, 0, 0], "goal": [1, 1, 1]}, {"position": [0, 0], "goal": [1, 1, 1]}]}',
     "'states.position' must be a list of [x, y, z] triples", "states.position"),
    ('{"states": [{"position": [0, 0, NaN], "goal": [1, 1, 1]}]}', "states.position[0][2] is not finite",
     "states.position"),
    ('{"states": [{"position": [0, 0, 0], "goal": [1, 1, 1]}], "goal": [1, 1, 1]}', "not both", "states"),
    ('{"states": [{"position": [0, 0, 0]}]}', "states.0.goal", None),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "params": {"speed": 1}}', "unknown RMP parameter(s) ['speed']",
     "params"),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "params": {"goal_c": -1}}', "'goal_c' must be in [1e-06, 1e+06] world units", "params.goal_c"),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "params": {"goal_alpha": NaN}}', "must be finite",
     "params.goal_alpha"),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "params": {"goal_alpha": true}}', "must be a number",
     "params.goal_alpha"),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "params": {"goal_alpha": "4"}}', "must be a number",
     "params.goal_alpha"),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "params": {"obstacle_r": 0.5}}',
     "exceeds the largest distance the scene resolves", "params.obstacle_r"),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "params": [1, 2]}', "params", None),
    ('{"position": ["0", 0, 0], "goal": [0, 0, 0]}', "position.0", None),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0], "speed": 1}', "speed: Extra inputs are not permitted", None),
    ('{"position": [0, 0, 0], "goal": [0, 0, 0]', "Invalid JSON", None),
])
def test_bad_rmp_requests_are_422(client: TestClient, body: str, fragment: str, field: str | None) -> None:
    r = client.post(RMP, content=body, headers={"content-type": "application/json"})
    p = _problem(r, 422, fragment)
    assert p["code"] == "INVALID_ARGUMENT"
    if field is not None:
        assert p["field"] == field


@pytest.mark.parametrize("extra,fragment,field", [
    ({"max_steps": MAX_ROLLOUT_STEPS + 1}, f"'max_steps' must be an integer in 0..{MAX_ROLLOUT_STEPS}", "max_steps"),
    ({"max_steps": -1}, "'max_steps' must be an integer", "max_steps"),
    ({"max_steps": 2.5}, "max_steps", None),
    ({"dt": 0.0}, "dt must be in [0.0001, 1] s", "dt"),
    ({"dt": -0.01}, "dt must be in [0.0001, 1] s", "dt"),
    ({"tolerance": 0.0}, "tolerance must be in (0, 1e+06] world units", "tolerance"),
    ({"params": {"dt": -1.0}}, "'dt' must be in [0.0001, 1] s", "params.dt"),
    ({"params": {"obstacle_r": 0.4}}, "exceeds the largest distance", "params.obstacle_r"),
    ({"start": [[0.0, 0.0, 0.0]]}, "start.0", None),
    ({"start": [0.0, 0.0]}, "shape (N, 3)", "start"),
    ({"goal": None}, "goal", None),
    ({"velocity": [0, 0, 0]}, "velocity: Extra inputs are not permitted", None),
])
def test_bad_plan_requests_are_422(client: TestClient, extra: dict, fragment: str, field: str | None) -> None:
    body = {"start": FREE_START, "goal": FREE_GOAL, "max_steps": 5, **extra}
    p = _problem(client.post(PLAN, json=body), 422, fragment)
    assert p["code"] == "INVALID_ARGUMENT"
    if field is not None:
        assert p["field"] == field


def test_plan_nan_literals_are_422(client: TestClient) -> None:
    for body, fragment in (('{"start": [NaN, 0, 0], "goal": [0, 0, 0]}', "start[0][0] is not finite"),
                           ('{"start": [1, 1, 1], "goal": [0, 0, 0], "dt": NaN}', "dt must be finite"),
                           ('{"start": [1, 1, 1], "goal": [0, 0, 0], "tolerance": Infinity}', "tolerance must be finite")):
        _problem(client.post(PLAN, content=body, headers={"content-type": "application/json"}), 422, fragment)


def test_too_many_states_is_413_and_json_only_is_415(client: TestClient) -> None:
    states = [{"position": [0.0, 0.0, 0.0], "goal": [1.0, 1.0, 1.0]}] * 1001
    p = _problem(client.post(RMP, json={"states": states}), 413, "1001 points in 'states.position'", "limit of 1000")
    assert p["code"] == "RESOURCE_EXHAUSTED"
    big = b'{"states": [' + b'{"position": [0.0, 0.0, 0.0], "goal": [1.0, 1.0, 1.0]},' * 4000 + b"]}"
    _problem(client.post(RMP, content=big, headers={"content-type": "application/json"}), 413,
             "exceeds the limit of 200000 bytes")
    for path in (RMP, PLAN):
        _problem(client.post(path, content=b"\x00" * 12, headers={"content-type": "application/octet-stream"}), 415,
                 "the motion endpoints take application/json")
    _problem(client.get(RMP), 405, "Method Not Allowed")


@pytest.mark.parametrize("field,value", [("rollout_workers", 0), ("rollout_queue", -1), ("guide_workers", 0),
                                         ("retry_after_s", -1), ("rollout_workers", 1.5), ("rollout_queue", True)])
def test_motion_config_names_the_field_it_rejects(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"^{field} must be an integer >= "):
        MotionConfig(**{field: value})


def test_rules_come_before_the_rollout_pool(scene: Scene) -> None:
    """A pool with no room still tells a bad request what is wrong with it (422, not 503), and a
    good one gets 503 with Retry-After at once; /rmp never uses the pool."""
    service = GeometryService([scene], BatchConfig(threads=1, max_wait_us=0),
                              motion=MotionConfig(rollout_workers=1, rollout_queue=0, retry_after_s=3))
    with TestClient(create_app(service)) as c:
        endless = c.portal.start_task_soon(lambda: service.motion.rollout(
            SCENE, FREE_START, FREE_GOAL, dt=1e-4, max_steps=MAX_ROLLOUT_STEPS, guide="none"))
        try:
            c.portal.call(_until, lambda: service.motion.running_rollouts == 1)
            p = _problem(c.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "dt": -1.0}), 422, "dt must be")
            assert p["field"] == "dt"
            r = c.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 5})
            p = _problem(r, 503, "1 rollouts are running or queued", "1 workers + a queue of 0")
            assert r.headers["retry-after"] == "3" and p["code"] == "UNAVAILABLE"
            assert c.post(RMP, json={"position": FREE_START, "goal": FREE_GOAL}).status_code == 200
        finally:
            endless.cancel()  # its caller goes: the rollout stops at its next step and frees the slot
        c.portal.call(_until, lambda: service.motion.admitted_rollouts == 0 and service.motion.running_rollouts == 0)
        r = c.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 5, "guide": "none"})
        assert r.status_code == 200 and r.json()["steps"] == 5


def test_stopping_the_service_stops_its_rollouts(scene: Scene) -> None:
    """A rollout running when the service stops ends at its next step; its caller is told to
    retry elsewhere (Overloaded: 503 / UNAVAILABLE), and the pool's threads are free."""
    from nerfgrad.validation import Overloaded

    service = GeometryService([scene], BatchConfig(threads=1, max_wait_us=0),
                              motion=MotionConfig(rollout_workers=1, rollout_queue=0))
    with TestClient(create_app(service)) as c:
        endless = c.portal.start_task_soon(lambda: service.motion.rollout(
            SCENE, FREE_START, FREE_GOAL, dt=1e-4, max_steps=MAX_ROLLOUT_STEPS, guide="none"))
        c.portal.call(_until, lambda: service.motion.running_rollouts == 1)
        c.portal.call(service.motion.stop)
        with pytest.raises(Overloaded, match="shutting down"):
            endless.result(timeout=30)
        assert (service.motion.running_rollouts, service.motion.admitted_rollouts) == (0, 0)
        p = _problem(c.post(PLAN, json={"start": FREE_START, "goal": FREE_GOAL, "max_steps": 5}), 503,
                     "not accepted now")
        assert p["code"] == "UNAVAILABLE"


async def _until(cond, limit_s: float = 20.0) -> None:
    """Poll ``cond()`` on the app's loop; the limit only bounds a hang, nothing asserts a duration."""
    for _ in range(int(limit_s / 0.01)):
        if cond():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("the condition never held")


# --- documentation ---------------------------------------------------------------------------------

def test_openapi_documents_units_signs_params_and_examples(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert set(RMP_PARAM_DOCS) == set(RmpParams.names())
    for path in (RMP, PLAN):
        op = spec["paths"][path.replace(SCENE, "{scene}")]["post"]
        assert "world (scene) units" in op["description"] and "seconds" in op["description"]
        schema = op["requestBody"]["content"]["application/json"]["schema"]
        assert schema["examples"] and schema["additionalProperties"] is False
        params = schema["properties"]["params"]
        assert set(params["properties"]) == set(RmpParams.names()) and params["additionalProperties"] is False
        assert "units/s^2" in params["properties"]["goal_alpha"]["description"]
        assert {"200", "404", "413", "415", "422", "503"} <= set(op["responses"])
    assert "AWAY from the nearest obstacle" in spec["paths"]["/scenes/{scene}/rmp"]["post"]["description"]
    assert "'states'" in json.dumps(spec["paths"]["/scenes/{scene}/rmp"])
    plan = json.dumps(spec["components"]["schemas"]["PlanResponse"])
    assert "collided" in plan and "floor" in plan
    # every reference resolves inside the document
    text = json.dumps(spec)
    assert "#/$defs/" not in text
    for ref in {r.split('"')[0] for r in text.split('"$ref": "')[1:]}:
        assert ref.startswith("#/components/schemas/") and ref.rsplit("/", 1)[1] in spec["components"]["schemas"]


# --- the HTTP client against a live server ---------------------------------------------------------

@pytest.mark.e2e
def test_http_client_rmp_step_and_rollout_live(scenes_dir, engine: Engine, scene: Scene) -> None:
    from tools.testing import LiveServer

    from nerfgrad_client import Client, errors

    rng = np.random.default_rng(3)
    x, v, g = rng.uniform(-1.4, 1.4, (5, 3)), rng.uniform(-0.3, 0.3, (5, 3)), rng.uniform(-1.4, 1.4, (5, 3))
    with LiveServer(scenes_dir, batch=BatchConfig(threads=1, max_wait_us=0), http=True) as live, \
            Client(live.http_url, timeout=60) as c:
        r = c.rmp_step(SCENE, x, v, g, params={"goal_beta": 6.0})
        a, d, grad = _expected(engine, scene, x, v, g, {"goal_beta": 6.0})
        assert r.acceleration.shape == (5, 3) and r.distance.shape == (5,) and r.gradient.shape == (5, 3)
        np.testing.assert_allclose(r.acceleration, a.numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(r.distance.astype(np.float32), d.numpy())
        one = c.rmp_step(SCENE, x[0], None, g[0])  # one robot as (3,), at rest
        assert one.acceleration.shape == (1, 3)
        np.testing.assert_allclose(one.acceleration[0], _expected(engine, scene, x[:1], [[0, 0, 0]], g[:1])[0][0],
                                   rtol=1e-5, atol=1e-5)

        got = c.rollout(SCENE, FREE_START, FREE_GOAL, max_steps=1500, tolerance=0.05, guide="none")
        ref = rollout(engine.distance_and_gradient, FREE_START, FREE_GOAL, RmpParams.for_scene(scene.rmp),
                      max_steps=1500, tolerance=0.05, collision_distance=collision_distance(scene))
        assert got.status == ref.status[0] == "reached" and got.steps == int(ref.steps[0])
        np.testing.assert_allclose(got.positions, ref.trajectory(0)["positions"].numpy(), rtol=1e-5, atol=1e-5)
        assert got.accelerations.shape == (got.steps, 3) and got.distance.shape == (got.steps + 1,)
        blind = c.rollout(SCENE, THROUGH_START, THROUGH_GOAL, max_steps=1000, params=BLIND, guide="none")
        assert blind.status == "collided" and blind.min_clearance == pytest.approx(collision_distance(scene))

        with pytest.raises(errors.NotFoundError):
            c.rmp_step("nope", x, v, g)
        with pytest.raises(errors.InvalidArgumentError, match="unknown RMP parameter"):
            c.rmp_step(SCENE, x, v, g, params={"speed": 1.0})
        with pytest.raises(errors.InvalidArgumentError, match="max_steps"):
            c.rollout(SCENE, FREE_START, FREE_GOAL, max_steps=MAX_ROLLOUT_STEPS + 1)
        with pytest.raises(errors.InvalidArgumentError, match="guide"):
            c.rollout(SCENE, FREE_START, FREE_GOAL, guide="astar")


# --- nerfgrad eval-planning on a served scene --------------------------------------------------------

def _voxel_bake(work, res: int = 64) -> None:
    """A bake work dir (baked.npz + threshold.json) whose kd-tree truth is the demo obstacles."""
    from nerfgrad.pipeline.bake import BakedDensity

    c = -1.5 + (np.arange(res) + 0.5) * 3.0 / res
    cells = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)
    inside = np.flatnonzero(DEMO_TRUTH.signed_distance(cells) <= 0).astype(np.uint32)
    BakedDensity(res=res, lo=-1.5, hi=1.5, floor=0.5, cells=inside, sigma=np.ones(len(inside), np.float32),
                 evaluated=res ** 3).save(work / "baked.npz")
    (work / "threshold.json").write_text(json.dumps({"chosen": 1.0}))


@pytest.mark.slow
def test_eval_planning_command_on_the_served_scene(tmp_path, scenes_dir, scene: Scene, capsys) -> None:
    from nerfgrad.cli import COMMANDS, main

    assert COMMANDS["eval-planning"][0] == "nerfgrad.commands.evaluate:main_eval_planning"
    work, out = tmp_path / "work", tmp_path / "reports"
    work.mkdir()
    _voxel_bake(work)
    rc = main(["eval-planning", SCENE, "--scenes", str(scenes_dir), "--work", str(work), "--pairs", "6",
               "--max-steps", "300", "--bench-steps", "2", "--plots", "1", "--out", str(out), "--threads", "1",
               "--no-progress", "--params", '{"goal_alpha": 3.0}'])
    assert rc == 0 and "success" in capsys.readouterr().out
    rep = json.loads((out / f"planning-{SCENE}.json").read_text())
    s = rep["summary"]
    assert s["pairs"] == 6 and sum(s["status"].values()) == 6 and s["crossing_pairs"] == 4
    assert rep["params"] == RmpParams.for_scene(scene.rmp, {"goal_alpha": 3.0}).to_dict()
    # the same "collided" rule as /plan, and the box the pairs are drawn in is inside the scene bounds
    assert rep["config"]["policy_collision_distance"] == collision_distance(scene)
    assert rep["config"]["lo"] == pytest.approx([-1.4] * 3) and rep["config"]["hi"] == pytest.approx([1.4] * 3)
    assert [b["robots"] for b in s["control_rate"]] == [1, 1024]
    for pair in rep["per_pair"]:  # judged by the voxel truth: a success never came within the margin
        if pair["success"]:
            assert pair["min_clearance_ground_truth"] > rep["config"]["collision_margin"]
    assert s["collisions"] == sum(p["min_clearance_ground_truth"] <= rep["config"]["collision_margin"]
                                  for p in rep["per_pair"])
    assert len(rep["images"]) == 1 and (out / rep["images"][0]).stat().st_size > 1000
    md = (out / f"planning-{SCENE}.md").read_text()
    assert f"planning-{SCENE}-0.png" in md and f"Command: `nerfgrad eval-planning {SCENE} --scenes" in md
