"""Every handler's last resort, on both protocols: an unexpected exception in the data plane is a
500 problem body (REST) or INTERNAL (gRPC) carrying a request id, logged once under that id, and
the server goes on serving. (No input should ever get here: these tests break the data plane on
purpose.)"""

from __future__ import annotations

import logging

import grpc
import httpx
import numpy as np
import pytest
from _problem import problem
from conftest import SCENE

from nerfgrad.api.grpc import REQUEST_ID_KEY
from tools.testing import LiveServer
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.wire import encode_f32

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def live(scenes_dir):
    with LiveServer(scenes_dir) as srv:
        yield srv


@pytest.fixture()
def broken(live: LiveServer, monkeypatch: pytest.MonkeyPatch):
    """The data plane's esdf (on the scene's version served now) raises what no rule foresaw (the
    gradient still works)."""
    async def esdf(*args, **kwargs):
        raise RuntimeError("the engine fell over")

    for name in live.service.scene_names:
        monkeypatch.setattr(live.service.current(name), "esdf", esdf)
    return live


def _records_with(caplog: pytest.LogCaptureFixture, text: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if text in r.getMessage()]


def test_rest_unexpected_error_is_a_500_problem_with_a_request_id_logged_once(
        broken: LiveServer, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    r = httpx.post(f"{broken.http_url}/scenes/{SCENE}/esdf", json={"points": [[0.0, 0.0, 0.5]]}, timeout=10)
    body = problem(r, 500, "internal error (request id ")
    rid = body["request_id"]
    assert body["code"] == "INTERNAL" and rid in body["detail"] and r.headers["x-request-id"] == rid
    assert body["instance"] == f"/scenes/{SCENE}/esdf" and "fell over" not in r.text  # no internals leak
    (record,) = _records_with(caplog, rid)
    assert record.levelno == logging.ERROR and "the engine fell over" in caplog.text  # its traceback
    assert not [r for r in caplog.records if r.name.startswith("uvicorn") and r.levelno >= logging.ERROR]
    ok = httpx.post(f"{broken.http_url}/scenes/{SCENE}/gradient", json={"points": [[0.0, 0.0, 0.5]]}, timeout=10)
    assert ok.status_code == 200
    metrics = httpx.get(f"{broken.http_url}/metrics", timeout=10).text
    assert 'endpoint="/scenes/{scene}/esdf",protocol="rest",status="500"' in metrics


def test_grpc_unexpected_error_is_internal_with_a_request_id_logged_once(
        broken: LiveServer, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    with grpc.insecure_channel(broken.grpc_target) as channel:
        stub = pb_grpc.GeometryStub(channel)
        with pytest.raises(grpc.RpcError) as info:
            stub.Esdf(pb.EsdfRequest(scene=SCENE, points=encode_f32(np.array([[0.0, 0.0, 0.5]], np.float32))),
                      timeout=10)
        err = info.value
        assert err.code() == grpc.StatusCode.INTERNAL
        rid = dict(err.trailing_metadata())[REQUEST_ID_KEY]
        assert f"request id {rid}" in err.details() and "fell over" not in err.details()
        (record,) = _records_with(caplog, rid)
        assert record.levelno == logging.ERROR and record.exc_info is not None
        ok = stub.Gradient(pb.GradientRequest(scene=SCENE, points=encode_f32(np.zeros((1, 3), np.float32))),
                           timeout=10)
        assert len(ok.distance) == 4
