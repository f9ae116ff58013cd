"""Live obstacles (issue 42): exact distances for every shape and a point cloud, the merge with the
scene, the rules and their field names, REST end to end, and a Plan stream that steers around a
sphere dropped in its way."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from _problem import problem as _problem
from conftest import SCENE
from fastapi.testclient import TestClient

from nerfgrad.api.rest import create_app
from nerfgrad.obstacles import Obstacles, merge, merge_occupancy, quaternion_matrix
from nerfgrad.scene import Scene
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.serving.motion import Tick, collision_distance
from nerfgrad.validation import InvalidArgument, Limits, TooLarge, check_obstacles

RNG = np.random.default_rng(7)
SPHERE = {"sphere": {"center": [0.2, -0.1, 0.3], "radius": 0.25}}
BOX = {"box": {"center": [-0.4, 0.5, 0.1], "half_extents": [0.3, 0.1, 0.2],
               "rotation": [np.cos(0.4), 0.3 * np.sin(0.4), 0.5 * np.sin(0.4), np.sqrt(0.66) * np.sin(0.4)]}}
CAPSULE = {"capsule": {"a": [0.5, 0.5, -0.5], "b": [0.9, 0.1, -0.2], "radius": 0.15}}


def _obs(*items: dict, limits: Limits = Limits()) -> Obstacles:
    o = check_obstacles(list(items), limits)
    assert o is not None
    return o


def _queries(n: int = 3000) -> np.ndarray:
    return RNG.uniform(-1.5, 1.5, (n, 3))


# --- exact distances ------------------------------------------------------------------------

def test_sphere_distance_is_exact() -> None:
    x = _queries()
    d, g = _obs(SPHERE).distance_and_gradient(x)
    c = np.array(SPHERE["sphere"]["center"])
    np.testing.assert_allclose(d, np.linalg.norm(x - c, axis=1) - 0.25, atol=1e-12)
    np.testing.assert_allclose(g, (x - c) / np.linalg.norm(x - c, axis=1, keepdims=True), atol=1e-12)


def _box_reference(x: np.ndarray, center: np.ndarray, half: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """The signed distance to an oriented box the slow way: outside, the distance to the nearest of
    many surface samples; inside, minus the distance to the nearest face plane."""
    p = (x - center) @ rot  # box axes
    inside = (np.abs(p) <= half).all(1)
    g = np.linspace(-1, 1, 61)
    faces = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        u, v = np.meshgrid(g * half[a], g * half[b], indexing="ij")
        for sgn in (-1, 1):
            f = np.zeros((u.size, 3))
            f[:, axis], f[:, a], f[:, b] = sgn * half[axis], u.ravel(), v.ravel()
            faces.append(f)
    surface = np.concatenate(faces)
    out = np.sqrt(((p[:, None, :] - surface[None]) ** 2).sum(-1)).min(1)
    return np.where(inside, -(half - np.abs(p)).min(1), out)


def test_rotated_box_distance_matches_its_surface() -> None:
    x = _queries(600)
    o = _obs(BOX)
    d = o.distance(x)
    q = np.asarray(BOX["box"]["rotation"])
    ref = _box_reference(x, np.asarray(BOX["box"]["center"]), np.asarray(BOX["box"]["half_extents"]),
                         quaternion_matrix(q / np.linalg.norm(q)))
    # the reference samples each face every 1/30 of its half extent: within that of the exact one
    step = 0.3 / 30
    assert np.abs(d - ref).max() <= step
    assert ((d < 0) == (ref < 0)).all()
    assert (d <= ref + 1e-12).all()  # the exact distance never exceeds a sampled one


def test_capsule_distance_matches_its_segment() -> None:
    x = _queries()
    d = _obs(CAPSULE).distance(x)
    a, b = np.asarray(CAPSULE["capsule"]["a"]), np.asarray(CAPSULE["capsule"]["b"])
    t = np.linspace(0, 1, 20001)
    seg = a + t[:, None] * (b - a)
    ref = np.array([np.linalg.norm(seg - p, axis=1).min() for p in x]) - 0.15
    assert np.abs(d - ref).max() < 1e-4  # the segment sampled every 2.8e-5 units


def test_point_cloud_distance_matches_brute_force() -> None:
    cloud = RNG.uniform(-1, 1, (5000, 3)).astype(np.float32).astype(np.float64)  # the service keeps float32
    x = _queries(2000)
    d, g = _obs({"points": {"points": cloud.tolist(), "radius": 0.02}}).distance_and_gradient(x)
    diff = x[:, None, :] - cloud[None]
    n = np.linalg.norm(diff, axis=-1)
    np.testing.assert_allclose(d, n.min(1) - 0.02, atol=1e-9)
    k = n.argmin(1)
    np.testing.assert_allclose(g, diff[np.arange(len(x)), k] / n.min(1)[:, None], atol=1e-9)


def test_union_takes_the_nearest_shape_and_its_gradient_points_away() -> None:
    o = _obs(SPHERE, BOX, CAPSULE, {"points": {"points": [[1.25, -1.25, 1.25]], "radius": 0.1}})
    x = _queries()
    d, g = o.distance_and_gradient(x)
    each = np.stack([_obs(s).distance(x) for s in (SPHERE, BOX, CAPSULE)]
                    + [np.linalg.norm(x - [1.25, -1.25, 1.25], axis=1) - 0.1])
    np.testing.assert_allclose(d, each.min(0), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)
    # away from the obstacles: a small step along the gradient increases the distance by that step
    # (exactly, away from the medial set where the nearest shape changes)
    h = 1e-4
    grow = o.distance(x + h * g) - d
    assert np.median(grow / h) == pytest.approx(1.0, abs=1e-6)
    assert (grow > 0).mean() > 0.99
    # and it is the distance's derivative (central differences)
    fd = np.stack([(o.distance(x + 1e-6 * e) - o.distance(x - 1e-6 * e)) / 2e-6 for e in np.eye(3)], 1)
    assert np.median(np.linalg.norm(fd - g, axis=1)) < 1e-6


def test_degenerate_directions_are_plus_z() -> None:
    d, g = _obs({"sphere": {"center": [0, 0, 0], "radius": 0.5}}).distance_and_gradient(np.zeros((1, 3)))
    assert d[0] == -0.5 and g[0].tolist() == [0.0, 0.0, 1.0]


def test_occupancy_is_exact_for_the_shapes() -> None:
    o = _obs(SPHERE)
    c = np.array(SPHERE["sphere"]["center"])
    x = c + np.array([[0.3, 0, 0], [0.349, 0, 0], [0.351, 0, 0], [0, 0, 0]])
    assert o.occupancy(x, np.full(4, 0.1)).tolist() == [1.0, 1.0, 0.0, 1.0]


def test_merge_is_the_minimum_with_the_nearer_gradient_and_the_scene_at_ties() -> None:
    d_s, g_s = np.array([0.5, 0.2, 0.3], np.float32), np.array([[1, 0, 0]] * 3, np.float32)
    d_o, g_o = np.array([0.1, 0.9, 0.3]), np.array([[0, 1, 0]] * 3, np.float64)
    d, g = merge(d_s, g_s, d_o, g_o)
    assert d.tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert g.tolist() == [[0, 1, 0], [1, 0, 0], [1, 0, 0]]  # the tie keeps the scene's
    assert merge_occupancy(np.array([0.2, 0.5]), np.array([0.0, 1.0])).tolist() == pytest.approx([0.2, 1.0])


# --- the rules ------------------------------------------------------------------------------

@pytest.mark.parametrize(("raw", "field"), [
    ({"sphere": {"center": [0, 0, 0], "radius": -0.1}}, "obstacles[0].sphere.radius"),
    ({"sphere": {"center": [0, float("nan"), 0], "radius": 0.1}}, "obstacles[0].sphere.center"),
    ({"sphere": {"center": [0, 0], "radius": 0.1}}, "obstacles[0].sphere.center"),
    ({"sphere": {"center": [0, 0, 2e6], "radius": 0.1}}, "obstacles[0].sphere.center"),
    ({"sphere": {"radius": 0.1}}, "obstacles[0].sphere.center"),
    ({"sphere": {"center": [0, 0, 0], "radius": True}}, "obstacles[0].sphere.radius"),
    ({"sphere": {"center": [0, 0, 0], "radius": 0.1, "color": 1}}, "obstacles[0].sphere.color"),
    ({"box": {"center": [0, 0, 0], "half_extents": [1, 1, float("inf")]}}, "obstacles[0].box.half_extents"),
    ({"box": {"center": [0, 0, 0], "half_extents": [1, 1, 1], "rotation": [0, 0, 0, 0]}}, "obstacles[0].box.rotation"),
    ({"box": {"center": [0, 0, 0], "half_extents": [1, 1, 1], "rotation": [1, 0, 0]}}, "obstacles[0].box.rotation"),
    ({"capsule": {"a": [0, 0, 0], "b": [1, 1, 1]}}, "obstacles[0].capsule.radius"),
    ({"points": {"points": [], "radius": 0.1}}, "obstacles[0].points.points"),
    ({"points": {"points": [[0, 0, float("nan")]]}}, "obstacles[0].points.points"),
    ({"cone": {"apex": [0, 0, 0]}}, "obstacles[0]"),
    ({"sphere": {"center": [0, 0, 0], "radius": 1}, "box": {}}, "obstacles[0]"),
    ("sphere", "obstacles[0]"),
])
def test_bad_obstacles_are_refused_naming_the_field(raw: object, field: str) -> None:
    with pytest.raises(InvalidArgument) as e:
        check_obstacles([{"sphere": {"center": [0, 0, 0], "radius": 0.1}}, raw][1:], Limits())
    assert e.value.field == field, e.value.detail


def test_obstacle_counts_are_bounded() -> None:
    limits = Limits(max_obstacles=3, max_obstacle_points=10)
    with pytest.raises(TooLarge) as e:
        check_obstacles([SPHERE] * 4, limits)
    assert e.value.field == "obstacles"
    with pytest.raises(TooLarge) as e:
        check_obstacles([{"points": {"points": [[0, 0, 0]] * 6}}, {"points": {"points": [[0, 0, 0]] * 5}}], limits)
    assert e.value.field == "obstacles[1].points.points"
    assert check_obstacles([], limits) is None and check_obstacles(None, limits) is None
    with pytest.raises(InvalidArgument):
        check_obstacles({"sphere": {}}, limits)  # not a list


# --- REST end to end ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def client(scene: Scene):
    service = GeometryService([scene], BatchConfig(), Limits(max_points=5000, max_obstacles=50,
                                                             max_obstacle_points=20_000))
    with TestClient(create_app(service)) as c:
        yield c


def test_rest_queries_merge_the_obstacles_with_the_scene(client: TestClient) -> None:
    pts = _queries(200).tolist()
    obstacles = [SPHERE, BOX, {"points": {"points": RNG.uniform(-1, 1, (3000, 3)).tolist(), "radius": 0.01}}]
    o = _obs(*obstacles)
    d_o, g_o = o.distance_and_gradient(np.asarray(pts))
    url = f"/scenes/{SCENE}"
    plain = client.post(f"{url}/gradient", json={"points": pts}).json()
    merged = client.post(f"{url}/gradient", json={"points": pts, "obstacles": obstacles})
    assert merged.status_code == 200, merged.text
    m = merged.json()
    d_s = np.asarray(plain["distance"])
    nearer = d_o < d_s
    assert nearer.any() and (~nearer).any()
    np.testing.assert_allclose(m["distance"], np.minimum(d_s, d_o), atol=1e-6)
    np.testing.assert_allclose(np.asarray(m["gradient"])[nearer], g_o[nearer], atol=1e-6)
    np.testing.assert_allclose(np.asarray(m["gradient"])[~nearer], np.asarray(plain["gradient"])[~nearer], atol=1e-6)
    e = client.post(f"{url}/esdf", json={"points": pts, "obstacles": obstacles}).json()
    np.testing.assert_allclose(e["distance"], m["distance"], atol=1e-6)
    occ0 = np.asarray(client.post(f"{url}/occupancy", json={"points": pts, "radius": 0.05}).json()["probability"])
    occ = np.asarray(client.post(f"{url}/occupancy", json={"points": pts, "radius": 0.05,
                                                           "obstacles": obstacles}).json()["probability"])
    within = d_o <= 0.05
    assert within.any()
    assert (occ[within] == 1.0).all()
    np.testing.assert_allclose(occ[~within], occ0[~within], atol=1e-6)
    # an empty list is no obstacles
    again = client.post(f"{url}/gradient", json={"points": pts, "obstacles": []}).json()
    assert again["distance"] == plain["distance"]


def test_rest_box_query_and_rmp_take_obstacles(client: TestClient) -> None:
    url = f"/scenes/{SCENE}"
    body = {"lo": [-1, -1, 0.8], "hi": [1, 1, 1.2], "shape": [9, 9, 3], "method": "bisection"}
    plain = np.asarray(client.post(f"{url}/esdf/box", json=body).json()["distance"])
    r = client.post(f"{url}/esdf/box", json={**body, "obstacles": [{"sphere": {"center": [0, 0, 1], "radius": 0.2}}]})
    assert r.status_code == 200, r.text
    got = np.asarray(r.json()["distance"])
    nodes = np.stack(np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9), np.linspace(0.8, 1.2, 3),
                                 indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(got, np.minimum(plain, np.linalg.norm(nodes - [0, 0, 1], axis=1) - 0.2), atol=1e-6)
    # the RMP pushes away from a sphere placed right beside the robot
    robot = {"position": [0.0, 1.0, 1.0], "velocity": [0, 0, 0], "goal": [0.0, 1.0, 1.0]}
    a0 = client.post(f"{url}/rmp", json=robot).json()
    a = client.post(f"{url}/rmp", json={**robot, "obstacles": [{"sphere": {"center": [0.15, 1.0, 1.0],
                                                                           "radius": 0.05}}]}).json()
    assert a["distance"] == pytest.approx(0.1, abs=1e-6)
    assert a0["distance"] > 0.1
    assert a["gradient"] == pytest.approx([-1.0, 0.0, 0.0], abs=1e-6)
    assert a["acceleration"][0] < a0["acceleration"][0] - 0.1  # pushed toward -x, held by the goal


def test_rest_plan_goes_around_a_sphere_on_its_straight_path(client: TestClient) -> None:
    start, goal, c, r = [-1.2, 1.0, 1.0], [1.2, 1.0, 1.0], np.array([0.0, 1.0, 1.0]), 0.3
    obstacles = [{"sphere": {"center": c.tolist(), "radius": r}}]
    straight = client.post(f"/scenes/{SCENE}/plan", json={"start": start, "goal": goal}).json()
    assert (np.linalg.norm(np.asarray(straight["positions"]) - c, axis=1) < r).any()  # it would go through
    for guide in ("grid", "none"):
        res = client.post(f"/scenes/{SCENE}/plan", json={"start": start, "goal": goal, "obstacles": obstacles,
                                                         "guide": guide})
        assert res.status_code == 200, res.text
        p = res.json()
        pos = np.asarray(p["positions"])
        assert np.linalg.norm(pos - c, axis=1).min() > r, guide
        if guide == "grid":
            assert p["status"] == "reached"


@pytest.mark.parametrize(("path", "body"), [
    ("esdf", {"points": [[0, 0, 0]]}), ("gradient", {"points": [[0, 0, 0]]}),
    ("occupancy", {"points": [[0, 0, 0]], "radius": 0.05}),
    ("esdf/box", {"lo": [0, 0, 0], "hi": [1, 1, 1], "shape": [2, 2, 2]}),
    ("rmp", {"position": [0, 0, 1], "goal": [1, 1, 1]}), ("plan", {"start": [0, 0, 1], "goal": [1, 1, 1]}),
])
def test_rest_bad_obstacles_are_422_naming_the_field(client: TestClient, path: str, body: dict) -> None:
    r = client.post(f"/scenes/{SCENE}/{path}", json={**body, "obstacles": [
        SPHERE, {"capsule": {"a": [0, 0, 0], "b": [1, 1, 1], "radius": -1}}]})
    _problem(r, 422)
    assert r.json()["field"] == "obstacles[1].capsule.radius"
    r = client.post(f"/scenes/{SCENE}/{path}", json={**body, "obstacles": [SPHERE] * 51})
    _problem(r, 413)
    assert r.json()["field"] == "obstacles"


# --- Plan streams ----------------------------------------------------------------------------

def test_a_plan_stream_goes_around_a_sphere_dropped_in_its_way(scene: Scene) -> None:
    """A robot on a Plan stream drives a straight, clear line; a sphere is dropped on that line a
    third of the way in (one message, then nothing: the set is kept); the robot goes around it and
    reaches its goal with no collision with the sphere or the scene."""
    start, goal, c, r = np.array([-1.2, 1.0, 1.0]), np.array([1.2, 1.0, 1.0]), np.array([0.2, 1.0, 1.0]), 0.3
    service = GeometryService([scene], BatchConfig(threads=1))
    dt, floor = 0.02, collision_distance(scene)

    async def run() -> tuple[list, list, bool]:
        await service.start()
        try:
            stream = service.motion.stream()
            x, v = start.copy(), np.zeros(3)
            trace, scene_d, reached = [], [], False
            for i in range(2000):
                tick = Tick(position=x.tolist(), velocity=v.tolist(),
                            goal=goal.tolist() if i == 0 else None, scene=SCENE if i == 0 else None,
                            obstacles=[{"sphere": {"center": c.tolist(), "radius": r}}] if i == 40 else None)
                a = await stream.step(tick)
                scene_d.append(float((await service.esdf(SCENE, [x.tolist()]))[0]))
                v = v + dt * a.acceleration
                x = x + dt * v
                trace.append(x.copy())
                if np.linalg.norm(x - goal) < 0.05 and np.linalg.norm(v) < 0.1:
                    reached = True
                    break
            return trace, scene_d, reached
        finally:
            await service.stop()

    trace, scene_d, reached = asyncio.run(run())
    pos = np.asarray(trace)
    assert pos[39, 0] < c[0] - r - 0.1  # the sphere came while the robot was still before it
    assert reached
    assert np.linalg.norm(pos - c, axis=1).min() > r  # never inside the sphere
    assert min(scene_d) > floor  # never in collision with the scene
    # it went around: off the straight line where the sphere is
    near = np.abs(pos[:, 0] - c[0]) < 0.05
    assert (np.linalg.norm(pos[near][:, 1:] - c[1:], axis=1) > r).all()


def test_a_plan_stream_keeps_its_obstacles_until_a_message_replaces_or_clears_them(scene: Scene) -> None:
    service = GeometryService([scene], BatchConfig(threads=1))
    x = [0.0, 1.0, 1.0]
    sphere = [{"sphere": {"center": [0.1, 1.0, 1.0], "radius": 0.05}}]

    async def run() -> list[float]:
        await service.start()
        try:
            s = service.motion.stream()
            out = [(await s.step(Tick(position=x, goal=[1, 1, 1], scene=SCENE, guide="none"))).distance]
            out.append((await s.step(Tick(position=x, obstacles=sphere))).distance)
            out.append((await s.step(Tick(position=x))).distance)  # absent: kept
            out.append((await s.step(Tick(position=x, obstacles=[]))).distance)  # empty: cleared
            return out
        finally:
            await service.stop()

    d = asyncio.run(run())
    assert d[1] == pytest.approx(0.05, abs=1e-6) and d[2] == d[1]
    assert d[0] == d[3] > 0.1


# --- both clients, both protocols -----------------------------------------------------------

@pytest.fixture(scope="module")
def live(scenes_dir):
    from tools.testing import LiveServer

    with LiveServer(scenes_dir, limits=Limits(max_obstacles=50)) as srv:
        yield srv


def test_both_clients_send_obstacles_and_get_the_same_answers(live) -> None:
    from nerfgrad_client import Box, Client, GrpcClient, PointCloud, Sphere

    pts = _queries(300)
    cloud = RNG.uniform(-1, 1, (2000, 3)).astype(np.float32)
    shapes = [Sphere([0.2, -0.1, 0.3], 0.25), Box([-0.4, 0.5, 0.1], [0.3, 0.1, 0.2], BOX["box"]["rotation"]),
              PointCloud(cloud, 0.01)]
    d_o, g_o = _obs(SPHERE, BOX, {"points": {"points": cloud, "radius": 0.01}}).distance_and_gradient(pts)
    with Client(live.http_url) as http, GrpcClient(live.grpc_target) as rpc:
        plain = rpc.gradient(SCENE, pts)
        answers = [c.gradient(SCENE, pts, obstacles=shapes) for c in (http, rpc)]
        # the JSON form is taken too, and the binary REST path (many points) falls back to JSON
        as_json = http.gradient(SCENE, pts, obstacles=[s.to_json() for s in shapes])
        big = np.repeat(pts, 8, axis=0)
        assert http.esdf(SCENE, big, obstacles=shapes).shape == (len(big),)
        for a in [*answers, as_json]:
            np.testing.assert_array_equal(a.distance, answers[1].distance)
            np.testing.assert_array_equal(a.gradient, answers[1].gradient)
        np.testing.assert_allclose(answers[1].distance, np.minimum(plain.distance, d_o), atol=1e-6)
        nearer = d_o.astype(np.float32) < plain.distance
        np.testing.assert_allclose(answers[1].gradient[nearer], g_o[nearer], atol=1e-6)
        occ = [c.occupancy(SCENE, pts, 0.05, obstacles=shapes) for c in (http, rpc)]
        np.testing.assert_array_equal(occ[0], occ[1])
        assert (occ[1][d_o <= 0.05] == 1.0).all()
        box = [c.esdf_box(SCENE, [-1, -1, 0], [1, 1, 1], (5, 5, 3), method="bisection",
                          obstacles=[Sphere([0, 0, 0.5], 0.3)]) for c in (http, rpc)]
        np.testing.assert_array_equal(box[0].distance, box[1].distance)
        assert box[1].distance[2, 2, 1] == pytest.approx(-0.3, abs=1e-6)  # the node at the sphere's centre
        rmp = [c.rmp_step(SCENE, [0, 1, 1], [0, 0, 0], [0, 1, 1], obstacles=[Sphere([0.15, 1, 1], 0.05)])
               for c in (http, rpc)]
        np.testing.assert_allclose(rmp[0].acceleration, rmp[1].acceleration, atol=1e-6)
        assert rmp[1].distance[0] == pytest.approx(0.1, abs=1e-6)
        roll = rpc.rollout(SCENE, [-1.2, 1.0, 1.0], [1.2, 1.0, 1.0], obstacles=[Sphere([0, 1, 1], 0.3)])
        assert roll.status == "reached"
        assert np.linalg.norm(roll.positions - [0, 1, 1], axis=1).min() > 0.3


def test_grpc_refuses_bad_obstacles_naming_the_field(live) -> None:
    import grpc
    from nerfgrad_client import GrpcClient, InvalidArgumentError, TooLargeError
    from nerfgrad_client.proto import geometry_pb2 as pb
    from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc

    with GrpcClient(live.grpc_target) as rpc:
        with pytest.raises(InvalidArgumentError) as e:
            rpc.esdf(SCENE, [[0, 0, 0]], obstacles=[{"sphere": {"center": [0, 0, 0], "radius": -1.0}}])
        assert e.value.field == "obstacles[0].sphere.radius"
        with pytest.raises(InvalidArgumentError) as e:
            rpc.rmp_step(SCENE, [0, 0, 1], [0, 0, 0], [1, 1, 1],
                         obstacles=[{"box": {"center": [0, 0, 0], "half_extents": [1, float("nan"), 1]}}])
        assert e.value.field == "obstacles[0].box.half_extents"
        with pytest.raises(TooLargeError) as e:
            rpc.gradient(SCENE, [[0, 0, 0]], obstacles=[SPHERE] * 51)
        assert e.value.field == "obstacles"
    # what only a raw message can say: a shape with no kind set, a cloud of a partial float
    with grpc.insecure_channel(live.grpc_target) as ch:
        stub = pb_grpc.GeometryStub(ch)
        for obstacle, field in ((pb.Obstacle(), "obstacles[0]"),
                                (pb.Obstacle(points=pb.PointCloud(points=b"\0" * 10)), "obstacles[0].points.points")):
            req = pb.EsdfRequest(scene=SCENE, points=np.zeros((1, 3), "<f4").tobytes(),
                                 obstacles=pb.ObstacleSet(obstacles=[obstacle]))
            with pytest.raises(grpc.RpcError) as err:
                stub.Esdf(req, timeout=10)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert dict(err.value.trailing_metadata()).get("field") == field


def test_a_grpc_plan_stream_goes_around_a_sphere_added_mid_way(live, scene: Scene) -> None:
    """The issue's judged case over the wire: the robot's straight, clear path is blocked by a
    sphere sent once, mid-way, in one Plan message; it goes around with no collision."""
    from nerfgrad_client import GrpcClient, Sphere

    start, goal, c, r = np.array([-1.2, 1.0, 1.0]), np.array([1.2, 1.0, 1.0]), np.array([0.2, 1.0, 1.0]), 0.3
    dt = 0.02
    trace: list[np.ndarray] = []
    dist: list[float] = []

    def states():
        x, v = start.copy(), np.zeros(3)
        i = 0
        while i < 2000 and not (np.linalg.norm(x - goal) < 0.05 and np.linalg.norm(v) < 0.1):
            yield (x.tolist(), v.tolist(), None, [Sphere(c, r)] if i == 40 else None)
            a = answers[-1].acceleration
            v = v + dt * a
            x = x + dt * v
            trace.append(x.copy())
            i += 1

    answers: list = []
    with GrpcClient(live.grpc_target) as rpc:
        for step in rpc.plan_stream(SCENE, states(), goal.tolist()):
            answers.append(step)
            dist.append(step.distance)
        scene_d = rpc.esdf(SCENE, np.asarray(trace))
    pos = np.asarray(trace)
    assert np.linalg.norm(pos[-1] - goal) < 0.05
    assert pos[39, 0] < c[0] - r - 0.1
    assert np.linalg.norm(pos - c, axis=1).min() > r
    assert scene_d.min() > collision_distance(scene)
    assert min(dist[41:]) < min(dist[:40])  # the answers saw the sphere once it came


def test_a_million_point_cloud_does_not_hold_up_other_callers(scene: Scene) -> None:
    """A request carrying a 10^6-point cloud builds its k-d tree in a worker thread: single-point
    requests sent meanwhile are answered before it, each through the batcher as usual."""
    cloud = np.random.default_rng(3).uniform(-1.5, 1.5, (1_000_000, 3)).astype(np.float32)
    service = GeometryService([scene], BatchConfig(threads=1))

    async def run() -> tuple[list[str], np.ndarray]:
        await service.start()
        try:
            order: list[str] = []

            async def big() -> np.ndarray:
                d, _ = await service.gradient(SCENE, _queries(2000), obstacles=[{"points": {"points": cloud}}])
                order.append("big")
                return d

            async def small(i: int) -> None:
                await service.gradient(SCENE, [[0.0, 1.0, 1.0]])
                order.append(f"small{i}")

            task = asyncio.ensure_future(big())
            await asyncio.sleep(0)  # the big one is admitted first
            for i in range(5):
                await small(i)
            d = await task
            return order, d
        finally:
            await service.stop()

    order, d = asyncio.run(run())
    assert order == [f"small{i}" for i in range(5)] + ["big"]
    assert np.isfinite(d).all() and len(d) == 2000


def test_requests_with_different_obstacles_share_one_engine_call(scene: Scene) -> None:
    """Batching stays: 16 concurrent gradient requests, each with an obstacle set of its own, are
    answered from one or two engine calls for the scene's part, each answer its own merge."""
    service = GeometryService([scene], BatchConfig(threads=1, max_wait_us=50_000))
    pts = _queries(16)

    async def run() -> tuple[list, int]:
        await service.start()
        try:
            calls0 = service.batcher(SCENE).engine_calls
            res = await asyncio.gather(*(service.gradient(SCENE, [p.tolist()], obstacles=[
                {"sphere": {"center": (p + [0.0, 0.0, 0.05 * (i + 1)]).tolist(), "radius": 0.01}}])
                for i, p in enumerate(pts)))
            return res, service.batcher(SCENE).engine_calls - calls0
        finally:
            await service.stop()

    res, calls = asyncio.run(run())
    assert calls <= 2
    for i, (d, g) in enumerate(res):  # each saw its own sphere, 0.05 (i + 1) - 0.01 above it
        assert d[0] <= 0.05 * (i + 1) - 0.01 + 1e-6
