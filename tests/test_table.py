"""The accelerated path (nerfgrad.table) and the box query over REST and gRPC.

The table is built here from the session's small trained scene at a coarse resolution (24^3
nodes, a second), through the real command (`nerfgrad table`), loaded by the real loader and
served by the real server. What is checked is what a planner relies on: the table never answers
more clearance than the head, its gradient is its own distance's, a box's answers are the point
queries' at the same nodes, and every bound of a box request is refused with its field named.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import torch
from conftest import SCENE
from nerfgrad_client import Client, GrpcClient, InvalidArgumentError, TooLargeError
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.wire import vec3

from nerfgrad.commands.table import main_table
from nerfgrad.engine import Engine
from nerfgrad.scene import SCENE_JSON, SceneError, load_scene
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.table import TABLE_FILE, nodes
from nerfgrad.validation import Limits
from tools.testing import LiveServer

RES = 24


@pytest.fixture(scope="module")
def tabled(scenes_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the scenes dir whose scene has a 24^3 table, made by `nerfgrad table`."""
    d = tmp_path_factory.mktemp("tabled")
    shutil.copytree(scenes_dir / SCENE, d / SCENE)
    assert main_table([SCENE, "--scenes", str(d), "--resolution", str(RES), "--points", "4000"]) == 0
    return d


@pytest.fixture(scope="module")
def engine_t(tabled: Path) -> Engine:
    return Engine(load_scene(tabled, SCENE))


# --- the table ----------------------------------------------------------------------------------

def test_the_command_records_the_table_and_the_loader_serves_it(tabled: Path, scenes_dir: Path) -> None:
    meta = json.loads((tabled / SCENE / SCENE_JSON).read_text())
    rec = meta["distance"]["table"]
    assert rec["file"] == TABLE_FILE and rec["resolution"] == RES and rec["dtype"] == "float16"
    assert rec["margin"] > 0 and rec["false_free_vs_head"] == 0.0
    assert rec["error"]["median"] <= rec["error"]["p99"] <= rec["error"]["max"]
    scene = load_scene(tabled, SCENE)
    assert scene.table is not None and scene.table.resolution == RES
    assert scene.version != load_scene(scenes_dir, SCENE).version  # the table is part of the version


def test_the_table_never_answers_more_than_the_head(engine_t: Engine) -> None:
    """On fresh points (not the build's held-out sets), in the box and beyond it."""
    rng = np.random.default_rng(123)
    lo, hi = np.array(engine_t.scene.bounds.lo), np.array(engine_t.scene.bounds.hi)
    x = torch.from_numpy(np.concatenate([rng.uniform(lo, hi, (20_000, 3)),
                                         rng.uniform(lo - 1, hi + 1, (2_000, 3))]).astype(np.float32))
    d_table, g_table = engine_t.gradient(x, "table")
    d_head = engine_t.esdf(x, engine_t.scene.distance.method)
    assert bool(torch.isfinite(d_table).all()) and bool(torch.isfinite(g_table).all())
    assert float((d_table - d_head).max()) <= 1e-5
    margin = engine_t.scene.table.margin
    assert float((d_head - d_table).median()) <= 2 * margin + 1e-6  # conservative, by about the margin


def test_the_tables_gradient_is_its_own_distances(engine_t: Engine) -> None:
    """Central differences of the table's distance, inside cells (off the cell faces, where the
    interpolant's gradient jumps) and above the floor."""
    table = engine_t.scene.table
    rng = np.random.default_rng(7)
    step = (np.array(table.hi) - np.array(table.lo)) / (RES - 1)
    cells = rng.integers(1, RES - 2, (500, 3))
    x = (np.array(table.lo) + (cells + rng.uniform(0.2, 0.8, (500, 3))) * step).astype(np.float64)
    d, g = table.query(torch.from_numpy(x.astype(np.float32)), True)
    keep = (d > table.floor + 1e-4).numpy()
    h = 1e-3 * float(step.min())
    fd = np.stack([(table.query(torch.from_numpy((x + h * e).astype(np.float32)), False)[0].double().numpy()
                    - table.query(torch.from_numpy((x - h * e).astype(np.float32)), False)[0].double().numpy()) / (2 * h)
                   for e in np.eye(3)], -1)
    assert keep.sum() > 100
    np.testing.assert_allclose(g.numpy()[keep], fd[keep], atol=2e-2 * float(np.abs(fd[keep]).max()))


def test_the_compiled_loop_and_the_torch_ops_give_the_same_answer(engine_t: Engine) -> None:
    table = engine_t.scene.table
    x = torch.rand(4096, 3) * 2.9 - 1.45
    d, g = table.query(x, True)
    d0, g0 = table.interpolate(x, True)
    d0 = d0 - table.margin
    low = d0 < table.floor
    d0 = torch.where(low, torch.full_like(d0, table.floor), d0)
    g0 = torch.where(low[:, None], torch.zeros_like(g0), g0)
    np.testing.assert_allclose(d.numpy(), d0.numpy(), atol=1e-6)
    np.testing.assert_allclose(g.numpy(), g0.numpy(), atol=1e-4)


@pytest.mark.parametrize("break_it, fragment", [
    (lambda d: (d / TABLE_FILE).unlink(), "table.safetensors: missing"),
    (lambda d: (d / TABLE_FILE).write_bytes(b"not a table"), "not a readable safetensors"),
    (lambda d: _rewrite(d, lambda m: m["distance"]["table"].update(file="../elsewhere")), "table's fixed name"),
    (lambda d: _rewrite(d, lambda m: m["distance"]["table"].update(resolution=RES + 1)), "expected F16"),
    (lambda d: _rewrite(d, lambda m: m["distance"]["table"].update(margin=-0.01)), "negative"),
])
def test_a_damaged_table_is_refused_with_the_file_and_field(tabled: Path, tmp_path: Path, break_it,
                                                           fragment: str) -> None:
    shutil.copytree(tabled / SCENE, tmp_path / SCENE)
    break_it(tmp_path / SCENE)
    with pytest.raises(SceneError, match=fragment.replace(".", r"\.").replace("(", r"\(")):
        load_scene(tmp_path, SCENE)


def _rewrite(d: Path, change) -> None:  # noqa: ANN001
    meta = json.loads((d / SCENE_JSON).read_text())
    change(meta)
    (d / SCENE_JSON).write_text(json.dumps(meta))


def test_box_nodes_are_in_c_order_with_x_slowest() -> None:
    n = nodes((0.0, 10.0, 100.0), (1.0, 12.0, 100.0), (2, 3, 1))
    assert n.shape == (6, 3)
    np.testing.assert_array_equal(n[:, 0], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(n[:, 1], [10, 11, 12, 10, 11, 12])
    np.testing.assert_array_equal(n[:, 2], [100] * 6)  # one node: at lo


# --- the box query over the wire ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def live(tabled: Path, scenes_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    """The tabled scene and, beside it, the same scene without a table ("plain")."""
    d = tmp_path_factory.mktemp("both")
    shutil.copytree(tabled / SCENE, d / SCENE)
    shutil.copytree(scenes_dir / SCENE, d / "plain")
    _rewrite(d / "plain", lambda m: m.update(name="plain"))
    with LiveServer(d, batch=BatchConfig(threads=1, max_wait_us=0), limits=Limits(max_points=2000, max_box_nodes=50_000)) as srv:
        yield srv


LO, HI, SHAPE = [-1.0, -0.5, 0.0], [1.0, 0.5, 0.6], (9, 5, 4)


@pytest.mark.e2e
def test_a_box_is_the_point_queries_at_its_nodes_on_both_protocols(live: LiveServer) -> None:
    pts = nodes(tuple(LO), tuple(HI), SHAPE)
    with Client(live.http_url) as rest, GrpcClient(live.grpc_target) as g:
        for client in (rest, g):
            box = client.esdf_box(SCENE, LO, HI, SHAPE, gradient=True)
            assert box.method == "table" and box.distance.shape == SHAPE and box.gradient.shape == (*SHAPE, 3)
            d, grad = client.gradient(SCENE, pts, method="table")
            np.testing.assert_array_equal(box.distance.reshape(-1), d)  # the same code path: exactly
            np.testing.assert_array_equal(box.gradient.reshape(-1, 3), grad)
            np.testing.assert_allclose(box.nodes().reshape(-1, 3), pts, atol=1e-6)
            head = client.esdf_box(SCENE, LO, HI, SHAPE, method="bisection")
            np.testing.assert_array_equal(head.distance.reshape(-1), client.esdf(SCENE, pts, method="bisection"))
            assert head.gradient is None and head.scene_version == box.scene_version != ""
            assert (box.distance <= head.distance + 1e-5).all()
        plain = rest.esdf_box("plain", LO, HI, SHAPE)  # no table: the scene's default answers
        assert plain.method == "bisection"


@pytest.mark.e2e
def test_the_box_answers_json_and_binary_as_documented(live: LiveServer) -> None:
    url = f"{live.http_url}/scenes/{SCENE}/esdf/box"
    body = {"lo": LO, "hi": HI, "shape": list(SHAPE), "gradient": True}
    j = httpx.post(url, json=body, timeout=30)
    b = httpx.post(url, json=body, headers={"accept": "application/octet-stream"}, timeout=30)
    assert j.status_code == b.status_code == 200
    n = int(np.prod(SHAPE))
    doc = j.json()
    assert doc["shape"] == list(SHAPE) and doc["method"] == "table" and len(doc["distance"]) == n
    assert len(doc["gradient"]) == 3 * n
    assert b.headers["x-shape"] == "9,5,4,4" and b.headers["x-distance-method"] == "table"
    a = np.frombuffer(b.content, "<f4").reshape(*SHAPE, 4)
    np.testing.assert_array_equal(a[..., 0].reshape(-1), np.float32(doc["distance"]))
    np.testing.assert_array_equal(a[..., 1:].reshape(-1), np.float32(doc["gradient"]))
    assert j.headers["x-scene-version"] == b.headers["x-scene-version"]


@pytest.mark.e2e
@pytest.mark.parametrize("body, status, field", [
    ({"lo": [1, 0, 0], "hi": [0, 1, 1], "shape": [2, 2, 2]}, 422, "lo"),
    ({"lo": [0, 0, 0], "hi": [1, 1, 1], "shape": [2, 2]}, 422, "shape"),
    ({"lo": [0, 0, 0], "hi": [1, 1, 1], "shape": [2, 0, 2]}, 422, "shape"),
    ({"lo": [0, 0, 0], "hi": [1, 1, 1], "shape": [100, 100, 100]}, 413, "shape"),  # over max_box_nodes (50,000)
    ({"lo": [0, 0, 0], "hi": [1, 1, 1], "shape": [20, 20, 20], "method": "bisection"}, 413, "shape"),  # max_points
    ({"lo": [0, 0, 0], "hi": [1, 1, 1], "shape": [2, 2, 2], "method": "nope"}, 422, "method"),
])
def test_bad_boxes_are_refused_naming_the_field_on_both_protocols(live: LiveServer, body: dict, status: int,
                                                                  field: str) -> None:
    r = httpx.post(f"{live.http_url}/scenes/{SCENE}/esdf/box", json=body, timeout=30)
    assert r.status_code == status, r.text
    if status == 413 or field != "shape" or len(body["shape"]) == 3:  # a 2-long shape is the schema's refusal
        assert r.json().get("field") == field, r.json()
    if len(body["shape"]) != 3:
        return
    with grpc.insecure_channel(live.grpc_target) as ch:
        req = pb.EsdfBoxRequest(scene=SCENE, lo=vec3(body["lo"]), hi=vec3(body["hi"]), nx=body["shape"][0],
                                ny=body["shape"][1], nz=body["shape"][2], method=body.get("method", ""))
        with pytest.raises(grpc.RpcError) as e:
            pb_grpc.GeometryStub(ch).EsdfBox(req, timeout=30)
    want = grpc.StatusCode.RESOURCE_EXHAUSTED if status == 413 else grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.code() == want and dict(e.value.trailing_metadata()).get("field") == field


@pytest.mark.e2e
def test_method_table_is_refused_where_a_scene_has_none_and_listed_where_it_has_one(live: LiveServer) -> None:
    with Client(live.http_url) as c:
        with pytest.raises(InvalidArgumentError) as e:
            c.esdf("plain", [[0.0, 0.0, 0.0]], method="table")
        assert e.value.field == "method" and "nerfgrad table plain" in str(e.value)
        info = {s.name: s for s in c.list_scenes()}
        assert info["plain"].table is None
        t = info[SCENE].table
        assert t["resolution"] == RES and t["false_free_vs_head"] == 0.0 and t["memory_bytes"] == 4 * RES ** 3
    with GrpcClient(live.grpc_target) as g:
        assert {s.name: s for s in g.list_scenes()}[SCENE].table == t
        with pytest.raises(TooLargeError):
            g.esdf_box(SCENE, [0, 0, 0], [1, 1, 1], (100, 100, 100))
