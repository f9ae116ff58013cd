"""Scenes that appear, change, break or go while the server runs (nerfgrad.serving.repository).

The rules, on a temporary scenes directory: a new scene is loaded, a changed one swapped (and
requests that hold the old version finish on it), a broken one reported while the old version
stays served, a removed one unloaded; then the same through a live server's REST and gRPC.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import shutil
import threading
import weakref
from pathlib import Path
from typing import Any, Awaitable, Callable

import grpc
import httpx
from grpc_health.v1 import health_pb2, health_pb2_grpc
import numpy as np
import pytest
from conftest import SCENE
from prometheus_client import REGISTRY

from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.serving.repository import SceneRepository
from nerfgrad.scene import SCENE_JSON, load_scene
from tools.testing import LiveServer, scene_variant, wait_until
from nerfgrad.validation import NotFound
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.wire import decode_f32, encode_f32

SERVING = health_pb2.HealthCheckResponse.SERVING
POINTS = np.array([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [-0.9, 0.3, 0.2]], np.float32)


def _run(scenes: Path, body: Callable[[GeometryService, SceneRepository], Awaitable[Any]]) -> Any:
    """``body(service, repository)`` over the scenes in ``scenes``, started and stopped around it."""
    async def main() -> Any:
        service = GeometryService.from_dir(scenes, BatchConfig(threads=1))
        await service.start()
        repo = SceneRepository(service, scenes, poll_s=0, settle_s=0)
        await repo.start()
        try:
            return await body(service, repo)
        finally:
            await repo.stop()
            await service.stop()

    return asyncio.run(main())


def _loads(result: str) -> float:
    return REGISTRY.get_sample_value("nerfgrad_scene_loads_total", {"result": result}) or 0.0


def test_a_scene_that_appears_is_loaded_and_one_that_goes_is_unloaded(scenes_dir: Path, tmp_path: Path) -> None:
    async def body(service: GeometryService, repo: SceneRepository) -> None:
        assert not service.ready and service.scene_names == []
        assert not await repo.sync()  # nothing there, nothing done
        shutil.copytree(scenes_dir / SCENE, tmp_path / SCENE)
        loaded = _loads("loaded")
        assert (await repo.sync()).changes == {SCENE: "loaded"}
        assert service.ready and service.scene_names == [SCENE] and _loads("loaded") == loaded + 1
        d = await service.esdf(SCENE, POINTS)
        assert d.shape == (3,) and np.isfinite(d).all()
        assert service.current(SCENE).version == load_scene(scenes_dir, SCENE).version
        assert (await repo.sync()).changes == {}  # files unchanged: not even read
        served = service.current(SCENE)
        shutil.rmtree(tmp_path / SCENE)
        assert (await repo.sync()).changes == {SCENE: "unloaded"}
        assert not service.ready and service.scene_names == []
        with pytest.raises(NotFound, match="no scene named 'spheres'"):
            await service.esdf(SCENE, POINTS)
        await asyncio.sleep(0)  # the retired version's batcher stops once nobody holds it
        await asyncio.gather(*service._retiring)
        assert served.retired and served.batcher._task is None

    _run(tmp_path, body)


def test_a_changed_scene_is_swapped_and_a_pinned_request_finishes_on_its_version(scene_copy: Path) -> None:
    async def body(service: GeometryService, repo: SceneRepository) -> None:
        before = await service.esdf(SCENE, POINTS)
        old = service.current(SCENE)
        with service.pin(SCENE) as pinned:  # a request in flight across the swap
            scene_variant(scene_copy, SCENE, scene_copy, logit_shift=2.0)
            assert (await repo.sync()).changes == {SCENE: "swapped"}
            new = service.current(SCENE)
            assert pinned is old and new is not old and new.version != old.version
            assert service.ready  # the scene never stopped being served
            # the pinned request still computes on its own version, whose batcher still answers
            np.testing.assert_array_equal(await pinned.esdf(POINTS), before)
            assert not old.batcher._closing
        after = await service.esdf(SCENE, POINTS)
        assert (after < before).all()  # a higher occupancy logit: obstacles nearer everywhere
        await asyncio.gather(*service._retiring)
        assert old.batcher._task is None  # stopped once its last holder let go
        # a rewrite with the same content (new mtime and inode) is read, and no swap follows
        scene_variant(scene_copy, SCENE, scene_copy, logit_shift=0.0)
        assert (await repo.sync()).changes == {SCENE: "unchanged"}
        assert service.current(SCENE) is new

    _run(scene_copy, body)


def test_swaps_leave_nothing_behind(scene_copy: Path) -> None:
    """Every swap makes a new engine, batcher thread and guide grid; the retired ones must go, or
    a scene that changes every few minutes grows the server without bound."""
    async def body(service: GeometryService, repo: SceneRepository) -> None:
        retired: list[weakref.ref] = []
        threads: set[str] = set()
        for k in range(6):
            if k == 2:  # after two swaps: asyncio's own worker threads (the loads run there) have started
                threads = {t.name for t in threading.enumerate()}
            retired.append(weakref.ref(service.current(SCENE)))
            scene_variant(scene_copy, SCENE, scene_copy, logit_shift=2.0 if k % 2 == 0 else -2.0)
            assert (await repo.sync()).changes == {SCENE: "swapped"}
            await service.esdf(SCENE, POINTS)
            await asyncio.gather(*service._retiring)
        gc.collect()
        assert [r() for r in retired] == [None] * 6  # no version held by anything
        # asyncio's default executor (the loads run there) is a bounded pool that adds a worker
        # whenever two loads overlap, not one per swap: its threads are bounded, ours must not grow
        def ours(names: set[str]) -> set[str]:
            return {n for n in names if not n.startswith("asyncio_")}

        now = {t.name for t in threading.enumerate()}
        assert ours(now) <= ours(threads)
        assert len(now - ours(now)) <= min(32, (os.cpu_count() or 1) + 4)
        engines = [t for t in threading.enumerate() if t.name.startswith(f"engine-{SCENE}")]
        assert len(engines) == 1, engines  # the retired batchers' threads are gone: one, the version served
        assert len(service.motion._grids) == 1  # one guide grid: the version served

    _run(scene_copy, body)


def test_a_broken_scene_is_reported_and_its_old_version_stays_served(scene_copy: Path) -> None:
    async def body(service: GeometryService, repo: SceneRepository) -> None:
        served = service.current(SCENE)
        before = await service.esdf(SCENE, POINTS)
        path = scene_copy / SCENE / SCENE_JSON
        good = path.read_text()
        failed = _loads("failed")
        path.write_text(good.replace('"units"', '"unit"', 1))
        assert (await repo.sync()).changes == {SCENE: "failed"}
        assert _loads("failed") == failed + 1
        assert REGISTRY.get_sample_value("nerfgrad_scenes_failing") == 1
        assert service.current(SCENE) is served and service.ready
        np.testing.assert_array_equal(await service.esdf(SCENE, POINTS), before)
        status = service.serving(SCENE)
        assert status["version"] == served.version
        assert "scene.json" in status["last_error"]["message"] and "units" in status["last_error"]["message"]
        assert (await repo.sync()).changes == {}  # tried once per change of the files, not every poll
        path.write_text(good)  # put back: the same version, nothing swapped, the error cleared
        assert (await repo.sync()).changes == {SCENE: "unchanged"}
        assert service.current(SCENE) is served and service.serving(SCENE)["last_error"] is None
        assert REGISTRY.get_sample_value("nerfgrad_scenes_failing") == 0

    _run(scene_copy, body)


def test_a_new_scene_that_fails_to_load_is_not_served_and_says_why(scenes_dir: Path, tmp_path: Path) -> None:
    async def body(service: GeometryService, repo: SceneRepository) -> None:
        d = tmp_path / "broken"
        d.mkdir()
        meta = json.loads((scenes_dir / SCENE / SCENE_JSON).read_text())
        meta["name"] = "broken"
        (d / SCENE_JSON).write_text(json.dumps(meta))
        (d / "geometry.safetensors").write_bytes(b"\x00" * 64)  # a truncated copy
        assert (await repo.sync()).changes == {"broken": "failed"}
        assert service.scene_names == [] and not service.ready
        with pytest.raises(NotFound, match="failed to load: .*geometry.safetensors"):
            service.current("broken")
        shutil.copy(scenes_dir / SCENE / "geometry.safetensors", d / "geometry.safetensors")  # the copy completes
        assert (await repo.sync()).changes == {"broken": "loaded"}
        assert service.ready and np.isfinite(await service.esdf("broken", POINTS)).all()
        shutil.rmtree(d)
        assert (await repo.sync()).changes == {"broken": "unloaded"} and not service.failures

    _run(tmp_path, body)


def test_a_change_is_read_only_once_its_files_have_settled(scene_copy: Path) -> None:
    """A sync tool that replaces a scene's files one by one must not get its half-done state
    served: a change is read once its files have stayed the same for settle_s."""
    async def body(service: GeometryService, repo: SceneRepository) -> None:
        repo.settle_s = 0.3
        old = service.current(SCENE)
        scene_variant(scene_copy, SCENE, scene_copy, logit_shift=2.0)
        assert (await repo.sync()).changes == {}  # seen, not read yet
        await asyncio.sleep(0.2)
        scene_variant(scene_copy, SCENE, scene_copy, logit_shift=3.0)  # changed again meanwhile
        assert (await repo.sync()).changes == {}
        await asyncio.sleep(0.2)
        assert (await repo.sync()).changes == {}  # 0.2 s since the last change: not settled
        await asyncio.sleep(0.15)
        assert (await repo.sync()).changes == {SCENE: "swapped"}
        assert service.current(SCENE).version == load_scene(scene_copy, SCENE).version != old.version

    _run(scene_copy, body)


def test_a_live_server_swaps_a_scene_its_answers_naming_the_version(scene_copy: Path) -> None:
    """End to end: the server polls the directory itself; REST's X-Scene-Version, gRPC's
    scene_version field and its scene-version trailer name the version each answer came from;
    /readyz stays 200 throughout; GET /scenes/{scene} shows a failed load; once the last scene
    goes, /readyz and gRPC health say not ready."""
    with LiveServer(scene_copy, scenes_poll_s=0.1) as srv, httpx.Client(base_url=srv.http_url) as http, \
            grpc.insecure_channel(srv.grpc_target) as ch:
        stub = pb_grpc.GeometryStub(ch)

        def both() -> tuple[str, np.ndarray, str, str]:
            r = http.post(f"/scenes/{SCENE}/esdf", json={"points": POINTS.tolist()})
            assert r.status_code == 200, r.text
            answer, call = stub.Esdf.with_call(pb.EsdfRequest(scene=SCENE, points=encode_f32(POINTS)), timeout=10)
            trailer = dict(call.trailing_metadata())["scene-version"]
            assert answer.scene_version == trailer
            np.testing.assert_array_equal(decode_f32(answer.distance, None, "distance"), r.json()["distance"])
            return r.headers["X-Scene-Version"], np.array(r.json()["distance"]), answer.scene_version, trailer

        v0, d0, g0, _ = both()
        assert v0 == g0 == http.get(f"/scenes/{SCENE}").json()["serving"]["version"]
        scene_variant(scene_copy, SCENE, scene_copy, logit_shift=2.0)
        def serving() -> dict:
            assert http.get("/readyz").status_code == 200  # throughout
            return http.get(f"/scenes/{SCENE}").json()["serving"]

        wait_until(lambda: serving()["version"] != v0, 30, "a swap")
        v1, d1, g1, _ = both()
        assert v1 == g1 != v0 and (d1 < d0).all()
        (scene_copy / SCENE / SCENE_JSON).write_text("{")
        os.utime(scene_copy / SCENE / SCENE_JSON)
        wait_until(lambda: serving()["last_error"] is not None, 30, "the failed load reported")
        assert serving()["version"] == v1 and "not valid JSON" in serving()["last_error"]["message"]
        assert both()[0] == v1 and http.get("/readyz").status_code == 200
        health = health_pb2_grpc.HealthStub(ch)
        assert health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status == SERVING
        shutil.rmtree(scene_copy / SCENE)  # the last scene goes: not ready, over both protocols
        wait_until(lambda: http.get("/readyz").status_code == 503, 30, "503 from /readyz")
        wait_until(lambda: health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status != SERVING, 30,
                    "gRPC health NOT_SERVING")
