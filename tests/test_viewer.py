"""nerfgrad-view (clients/python/nerfgrad_client/viewer): its pure geometry, and the app in a real
browser (Debian's headless Chromium, software GL) against a live server with the demo scene.

The browser test waits for the page's websocket (a viser client), screenshots the page and checks
that the canvas shows something, the obstacle surface's orange included; moves start and goal
through viser's Python API and fires the callbacks a release fires, then compares the drawn
trajectory with a direct ``Client.rollout``; runs two robots on gRPC Plan streams; stops the
server and reads the disconnected message from the GUI. Grids are small (24^3 surface, 32x32
slice) to stay well under 90 s on 2 cores.

``NERFGRAD_WRITE_SCREENSHOT=1`` writes the screenshot to docs/viewer.png (the README's picture);
otherwise it goes to the test's tmp dir.
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer extra is not installed: pip install -e 'clients/python[viewer]'")
pytest.importorskip("skimage", reason="the viewer extra is not installed: pip install -e 'clients/python[viewer]'")

from nerfgrad_client import Client  # noqa: E402
from nerfgrad_client.viewer import geometry as geo  # noqa: E402
from nerfgrad_client.viewer import parse_args  # noqa: E402
from nerfgrad_client.viewer.app import Viewer, ViewerOptions, default_grpc_target  # noqa: E402
from tools.testing import wait_until  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENE, OTHER = "spheres", "spheres-copy"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: Software WebGL: no GPU on the test machines.
CHROMIUM_FLAGS = ["--headless=new", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--hide-scrollbars", "--window-size=1000,700",
                  "--no-first-run", "--no-default-browser-check"]


def _screenshot(url: str, path: Path, connected: Callable[[], bool], user_dir: Path, settle_s: float = 3.0,
                timeout: float = 40.0, drawn: Callable[[bytes], bool] | None = None) -> None:
    """Open ``url`` in headless Chromium and write a 1000x700 PNG of it to ``path``, driven over
    the DevTools protocol: once ``connected()`` (the page's websocket reached viser), ``settle_s``
    of real time to draw, the viewer's notifications closed, then the capture, taken again each
    second until ``drawn(png)`` or ``timeout`` (software GL on a slow CPU draws in more than
    ``settle_s``; the caller's assertions judge the last one). Why not
    ``--screenshot``: it runs on virtual time, in which viser's image textures (the slice) never
    load."""
    import httpx
    from websockets.sync.client import connect

    user_dir.mkdir(parents=True, exist_ok=True)
    log = user_dir / "stderr.log"   # a file, not a pipe: a pipe nobody reads would block Chromium
    with open(log, "wb") as err:
        proc = subprocess.Popen([CHROMIUM, *CHROMIUM_FLAGS, "--remote-debugging-port=0",
                                 f"--user-data-dir={user_dir / 'profile'}", "about:blank"],
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        port = None

        def devtools_port() -> bool:   # Chromium names its DevTools port on stderr first thing
            nonlocal port
            m = re.search(r"DevTools listening on ws://[^:/]+:(\d+)/", log.read_text(errors="replace"))
            port = int(m.group(1)) if m else None
            return port is not None or proc.poll() is not None

        wait_until(devtools_port, timeout, "Chromium's DevTools port")
        assert port is not None, f"chromium exited with {proc.poll()}: {log.read_text(errors='replace')[-2000:]}"
        pages = httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=10).json()
        ws_url = next(p["webSocketDebuggerUrl"] for p in pages if p["type"] == "page")
        ids = itertools.count(1)
        with connect(ws_url, max_size=2**26) as ws:
            def call(method: str, **params: object) -> dict:
                i = next(ids)
                ws.send(json.dumps({"id": i, "method": method, "params": params}))
                while True:
                    m = json.loads(ws.recv(timeout=timeout))
                    if m.get("id") == i:
                        assert "error" not in m, f"{method}: {m['error']}"
                        return m.get("result", {})

            call("Emulation.setDeviceMetricsOverride", width=1000, height=700, deviceScaleFactor=1, mobile=False)
            call("Page.navigate", url=url)
            wait_until(connected, timeout, "the browser to open the viewer's websocket")
            time.sleep(settle_s)
            call("Runtime.evaluate", expression="document.querySelectorAll('.mantine-Notification-closeButton')"
                                                ".forEach(b => b.click())")   # 'software WebGL' info
            time.sleep(0.5)
            deadline = time.monotonic() + timeout
            while True:
                png = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
                if drawn is None or drawn(png) or time.monotonic() > deadline:
                    break
                time.sleep(1.0)
            path.write_bytes(png)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


# ---------------------------------------------------------------------------------- geometry


def test_grid_is_indexed_x_y_z_and_chunks_cover_it() -> None:
    pts = geo.grid_points(np.array([0.0, 0, 0]), np.array([1.0, 2, 3]), 3)
    assert pts.shape == (27, 3)
    g = pts.reshape(3, 3, 3, 3)
    assert np.allclose(g[2, 0, 0], [1, 0, 0]) and np.allclose(g[0, 2, 0], [0, 2, 0]) and np.allclose(g[0, 0, 2], [0, 0, 3])
    assert [(s.start, s.stop) for s in geo.chunks(10, 4)] == [(0, 4), (4, 8), (8, 10)]
    seen: list[tuple[int, int]] = []
    out = geo.query_chunked(lambda p: p[:, 0], pts, 10, lambda d, t: seen.append((d, t)))
    assert np.array_equal(out, pts[:, 0]) and seen == [(1, 3), (2, 3), (3, 3)]


def test_marching_cubes_finds_a_sphere_in_world_units() -> None:
    lo, hi, n = np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]), 33
    pts = geo.grid_points(lo, hi, n)
    occ = (np.linalg.norm(pts - [0.2, 0, 0], axis=1) < 0.5).astype(np.float32)  # P(obstacle): 1 inside
    verts, faces = geo.surface_mesh(occ.reshape(n, n, n), lo, hi)
    assert len(faces) > 100
    r = np.linalg.norm(verts - [0.2, 0, 0], axis=1)
    assert abs(float(np.median(r)) - 0.5) < 2 * (hi - lo)[0] / (n - 1)
    empty_v, empty_f = geo.surface_mesh(np.zeros((4, 4, 4)), lo, hi)
    assert empty_v.shape == (0, 3) and empty_f.shape == (0, 3)


def test_colormap_runs_purple_to_yellow_without_orange() -> None:
    c = geo.colormap(np.array([0.0, 0.5, 1.0, 2.0, np.nan]), 0.0, 1.0)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[2]) == (253, 231, 37) and tuple(c[3]) == tuple(c[2])
    assert tuple(c[4]) == tuple(c[0])
    bar = geo.colorbar_image(64, 4).astype(float)
    assert bar.shape == (4, 64, 3)
    assert not _orange(bar[None]).any(), "the distance colours must not look like the surface"


def test_slice_frame_and_arrows() -> None:
    local = geo.slice_local_points(2.0, 3)
    assert np.allclose(local[0], [-1, -1, 0]) and np.allclose(local[2], [1, -1, 0]) and np.allclose(local[8], [1, 1, 0])
    # a quarter turn about x: local +y goes to world +z
    q = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    assert np.allclose(geo.to_world(np.array([[0.0, 1, 0]]), q, np.array([1.0, 0, 0])), [[1, 0, 1]])
    assert np.allclose(geo.to_local_vectors(np.array([[0.0, 0, 1]]), q), [[0, 1, 0]])
    seg = geo.arrow_segments(np.zeros((2, 3)), np.array([[0.0, 3, 0], [0, 0, 0]]), 0.5)
    assert np.allclose(seg[0], [[0, 0, 0], [0, 0.5, 0]]) and np.allclose(seg[1, 1], 0)
    pts, cols = geo.polyline_segments(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([0.0, 0.5, 1]), 0, 1)
    assert pts.shape == (2, 2, 3) and cols.shape == (2, 2, 3)


def test_semi_implicit_euler_and_rates() -> None:
    x, v = geo.euler_step(np.zeros(3), np.array([1.0, 0, 0]), np.array([0.0, 10, 0]), 0.02)
    assert np.allclose(v, [1, 0.2, 0]) and np.allclose(x, [0.02, 0.004, 0])  # the new velocity moves x
    m = geo.RateMeter(1.0)
    for t in np.arange(0, 2, 0.01):
        m.tick(float(t))
    assert 99 <= m.rate(1.995) <= 101
    rng = np.random.default_rng(0)
    free = geo.random_free_points(lambda p: np.linalg.norm(p, axis=1) - 0.5, -np.ones(3), np.ones(3), 20, 0.1, rng)
    assert free.shape == (20, 3) and (np.linalg.norm(free, axis=1) > 0.6).all()


def test_cli_defaults() -> None:
    a = parse_args([])
    assert (a.target, a.grpc, a.host, a.port, a.surface_resolution, a.slice_resolution) == (
        "http://127.0.0.1:8000", None, "127.0.0.1", 8080, 64, 96)
    assert default_grpc_target("http://geo.example:8000") == "geo.example:50051"


# ---------------------------------------------------------------------------------- the app


def _orange(img: np.ndarray) -> np.ndarray:
    """Pixels in the surface's orange, lit or shaded: red first, green about half of it, little
    blue (the gizmo's pure red and the viridis colours fail one of these)."""
    r, g, b = (img[..., i].astype(float) for i in range(3))
    return (r > 90) & (g > 0.3 * r) & (g < 0.7 * r) & (b < 0.35 * r)


def _free_port() -> int:
    from tools.testing import free_port
    return free_port()


@pytest.mark.e2e
def test_an_unreachable_server_is_shown_and_retried(tmp_path: Path) -> None:
    dead = f"http://127.0.0.1:{_free_port()}"
    v = Viewer(ViewerOptions(target=dead, port=_free_port(), poll_s=0.2, cache_dir=tmp_path)).start()
    try:
        wait_until(lambda: "Disconnected" in v.status_md.content, 10, "the disconnected message")
        assert dead in v.status_md.content and "Retrying" in v.status_md.content
        time.sleep(0.5)
        assert v._threads[0].is_alive(), "the health poll must keep retrying"
    finally:
        v.stop()


@pytest.mark.e2e
def test_viewer_in_a_browser(scenes_dir: Path, tmp_path: Path) -> None:
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed: apt-get install -y --no-install-recommends chromium")
    from tools.testing import LiveServer

    # two scenes, for the picker: the demo scene and a copy of it under another name
    scenes = tmp_path / "scenes"
    shutil.copytree(scenes_dir / SCENE, scenes / SCENE)
    shutil.copytree(scenes_dir / SCENE, scenes / OTHER)
    meta = json.loads((scenes / OTHER / "scene.json").read_text())
    (scenes / OTHER / "scene.json").write_text(json.dumps({**meta, "name": OTHER}))
    srv = LiveServer(scenes).__enter__()
    viewer = None
    try:
        docs = os.environ.get("NERFGRAD_WRITE_SCREENSHOT") == "1"   # the README's picture: finer grids
        viewer = Viewer(ViewerOptions(target=srv.http_url, grpc=srv.grpc_target, port=_free_port(),
                                      surface_resolution=48 if docs else 24, slice_resolution=64 if docs else 32,
                                      arrows=10 if docs else 8,
                                      cache_dir=tmp_path / "cache", poll_s=0.5)).start()
        wait_until(lambda: viewer.scene is not None and viewer.scene.name == SCENE, 30, "the scene list")
        assert "Connected" in viewer.status_md.content
        assert viewer.wait_idle(60), "surface, slice and plan did not finish"
        assert "**surface failed" not in viewer.error_md.content.lower(), viewer.error_md.content
        assert viewer._surface_node is not None, viewer.surface_md.content
        assert len(viewer._surface_node.faces) > 50
        assert viewer._slice_image is not None and "min" in viewer.slice_md.content

        # start and goal: moved through viser's API, then the callbacks a release fires
        import viser

        start, goal = np.array([1.2, 0.1, 0.1]), np.array([-0.2, -0.1, 0.1])  # the big sphere in between
        viewer.start_ctl.position = tuple(start)
        viewer.goal_ctl.position = tuple(goal)
        for cb in list(viewer.goal_ctl._impl_aux.update_cb):
            cb(viser.TransformControlsEvent(client=None, client_id=None, target=viewer.goal_ctl, phase="end"))
        assert viewer.wait_idle(30)
        assert viewer.error_md.content == "", viewer.error_md.content
        assert viewer.last_plan is not None
        got_start, got_goal, ro = viewer.last_plan
        assert np.allclose(got_start, start) and np.allclose(got_goal, goal)
        with Client(srv.http_url) as c:
            direct = c.rollout(SCENE, start, goal)
        assert (ro.status, ro.steps) == (direct.status, direct.steps)
        assert viewer.trajectory is not None and viewer.trajectory.points.shape == (max(ro.steps, 1), 2, 3)
        assert f"**{direct.status}**" in viewer.plan_md.content and f"{direct.steps} steps" in viewer.plan_md.content

        # the page in a real browser: the websocket connects, the canvas shows the surface
        shot = ROOT / "docs" / "viewer.png" if docs else tmp_path / "viewer.png"
        from PIL import Image

        def surface_drawn(png: bytes) -> bool:
            return int(_orange(np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))).sum()) > 300

        _screenshot(viewer.url, shot, lambda: bool(viewer.server.get_clients()), tmp_path / "chromium",
                    drawn=surface_drawn)

        img = np.asarray(Image.open(shot).convert("RGB"))
        assert img.shape[:2] == (700, 1000)
        assert float(img.std()) > 10, "the screenshot is blank"
        assert int(_orange(img).sum()) > 300, "the obstacle surface's colour is not in the screenshot"

        # a request the server refuses: its typed error in the GUI, no traceback
        viewer.goal_ctl.position = (50.0, 50.0, 50.0)
        viewer._on_endpoint_update(viser.TransformControlsEvent(client=None, client_id=None, target=viewer.goal_ctl,
                                                                phase="end"))
        assert viewer.wait_idle(30)
        assert "**plan failed** (InvalidArgumentError)" in viewer.error_md.content, viewer.error_md.content
        assert "Traceback" not in viewer.error_md.content
        viewer.goal_ctl.position = tuple(goal)
        viewer.error_md.content = ""

        # the scene picker: both scenes listed; picking the other draws its own surface
        assert set(viewer.scene_dd.options) == {SCENE, OTHER}
        viewer.scene_dd.value = OTHER
        assert viewer.scene is not None and viewer.scene.name == OTHER
        assert viewer.wait_idle(30)
        assert {k[0] for k in viewer.surface_cache} == {SCENE, OTHER}
        assert viewer.error_md.content == "", viewer.error_md.content
        assert len(list((tmp_path / "cache").glob(f"{OTHER}-*.npz"))) == 1, "the surface is not on disk"
        viewer.scene_dd.value = SCENE
        assert viewer.wait_idle(30) and "memory cache" in viewer.surface_md.content

        # robots: two gRPC Plan streams, integrated here
        viewer.robots_realtime.value = False
        viewer.start_robots(2)
        wait_until(lambda: all(r.steps >= 20 for r in viewer.robots) and len(viewer.robots) == 2, 20, "robot steps")
        assert all(not r.error for r in viewer.robots), [r.error for r in viewer.robots]
        wait_until(lambda: "steps/s" in viewer.robots_md.content, 5, "the steps/s table")
        viewer.stop_robots()
        assert "Stopped 2 robots" in viewer.robots_md.content

        # the server goes away: the GUI says so
        srv.__exit__(None, None, None)
        srv = None
        wait_until(lambda: "Disconnected" in viewer.status_md.content, 15, "the disconnected message")
    finally:
        if viewer is not None:
            viewer.stop()
        if srv is not None:
            srv.__exit__(None, None, None)


@pytest.mark.e2e
@pytest.mark.slow
def test_the_viewer_loads_a_server_that_comes_up_later_and_reconnects(scenes_dir: Path, tmp_path: Path) -> None:
    """Started before its server: it says so and keeps asking; once `nerfgrad serve` answers on
    that address it loads the scene (surface, slice, plan); when the server stops it says so."""
    import sys

    from tools.testing import HOST, ServerProcess, free_port

    http_port, grpc_port = free_port(), free_port()
    v = Viewer(ViewerOptions(target=f"http://{HOST}:{http_port}", grpc=f"{HOST}:{grpc_port}", port=free_port(),
                             surface_resolution=16, slice_resolution=16, arrows=4, cache_dir=None, poll_s=0.3)).start()
    try:
        wait_until(lambda: "Disconnected" in v.status_md.content, 10, "the disconnected message")
        cmd = [sys.executable, "-m", "nerfgrad", "serve", "--host", HOST, "--http-port", str(http_port),
               "--grpc-port", str(grpc_port), "--scenes", str(scenes_dir), "--log-level", "warning",
               "--threads", "1", "--spin-us", "0", "--shutdown-grace-s", "1"]
        with ServerProcess(cmd, http_port, grpc_port=grpc_port, capture=True, stop_timeout=20):
            wait_until(lambda: "Connected" in v.status_md.content and v.scene is not None, 20, "the reconnection")
            wait_until(lambda: v.last_plan is not None and v._surface_node is not None, 30, "the scene to load")
            assert v.wait_idle(30)
        wait_until(lambda: "Disconnected" in v.status_md.content, 15, "the disconnected message after the stop")
    finally:
        v.stop()


@pytest.mark.e2e
def test_a_sphere_dropped_into_the_viewer_reaches_the_slice_the_plan_and_the_robots(scenes_dir: Path) -> None:
    """Issue 42: the viewer drops a live sphere on the plan's straight line; the slice is asked
    with it (its distance drops to the sphere's), the plan goes around it, the robots' streams
    get it; taking it away restores the plain answers."""
    from nerfgrad_client import Sphere
    from tools.testing import LiveServer, free_port

    with LiveServer(scenes_dir) as srv:
        v = Viewer(ViewerOptions(target=srv.http_url, grpc=srv.grpc_target, port=free_port(), surface_resolution=16,
                                 slice_resolution=16, arrows=4, cache_dir=None, poll_s=0.5)).start()
        try:
            wait_until(lambda: v.scene is not None and v.scene.name == SCENE, 30, "the scene list")
            assert v.wait_idle(60)
            start, goal, centre = np.array([-1.2, 1.0, 1.0]), np.array([1.2, 1.0, 1.0]), np.array([0.0, 1.0, 1.0])
            v.start_ctl.position, v.goal_ctl.position = tuple(start), tuple(goal)
            v.slice_ctl.position = tuple(centre)  # the horizontal slice through the sphere's centre
            v.request_plan()
            v.request_slice()
            assert v.wait_idle(30)
            plain_plan = v.last_plan[2]
            assert np.linalg.norm(plain_plan.positions - centre, axis=1).min() < 0.3  # straight through
            plain_min = float(v.slice_md.content.split("min **")[1].split("**")[0])

            v.obstacle_ctl.position = tuple(centre)
            v.obstacle_radius.value = 0.1  # 0.1 of the box: radius 0.3
            v.obstacle_show.value = True
            v._obstacle_changed()
            assert v.wait_idle(30)
            assert v.obstacles() == [Sphere(v.obstacles()[0].center, pytest.approx(0.3))]
            assert v.error_md.content == "", v.error_md.content
            ro = v.last_plan[2]
            assert ro.status == "reached"
            assert np.linalg.norm(ro.positions - centre, axis=1).min() > 0.3
            slice_min = float(v.slice_md.content.split("min **")[1].split("**")[0])
            # the sphere's centre lies on the slice: its grid reaches within a node of it
            assert -0.3 <= slice_min < plain_min and slice_min < -0.1

            v.robots_realtime.value = False
            v.start_robots(1)
            wait_until(lambda: v.robots and v.robots[0].steps >= 10, 20, "robot steps")
            assert not v.robots[0].error, v.robots[0].error
            v.stop_robots()

            v.obstacle_show.value = False
            v._obstacle_changed()
            assert v.wait_idle(30)
            assert v.obstacles() is None
            assert v.last_plan[2].steps == plain_plan.steps
        finally:
            v.stop()


@pytest.mark.e2e
def test_the_viewer_draws_a_captures_evidence_over_its_scene(scenes_dir: Path, tmp_path: Path) -> None:
    """Issue 38: ``--capture capture-NAME.npz`` (eval-capture's overlay) draws the cameras, the
    sparse points, sight lines, the red points where the map claims too much and the magenta
    samples it fills, with the figures; a file that judged another scene is said so, not drawn."""
    from tools.testing import LiveServer, free_port

    rng = np.random.default_rng(0)
    path = tmp_path / f"capture-{SCENE}.npz"
    with LiveServer(scenes_dir) as srv:
        with Client(srv.http_url) as c:
            version = c.scene(SCENE).version
        np.savez_compressed(path, cameras=rng.uniform(-1, 1, (12, 3)).astype(np.float32),
                            points=rng.uniform(-1, 1, (300, 3)).astype(np.float32),
                            flagged=rng.uniform(-1, 1, (7, 3)).astype(np.float32),
                            uncarved=rng.uniform(-1, 1, (5, 3)).astype(np.float32),
                            sight_lines=rng.uniform(-1, 1, (20, 2, 3)).astype(np.float32), scene=np.array(SCENE),
                            version=np.array(version), lower_bound=np.array(0.0125), carved=np.array(0.975))
        other = tmp_path / "capture-other.npz"
        np.savez_compressed(other, **{**dict(np.load(path)), "scene": np.array("other")})
        for capture, drawn in ((path, True), (other, False)):
            v = Viewer(ViewerOptions(target=srv.http_url, grpc=srv.grpc_target, port=free_port(), surface_resolution=16,
                                     slice_resolution=16, arrows=4, cache_dir=None, poll_s=0.5, capture=capture)).start()
            try:
                wait_until(lambda: v.scene is not None and v.scene.name == SCENE, 30, "the scene list")
                assert v.wait_idle(60)
                if drawn:
                    nodes = {h.name: h for h in v._capture_nodes}
                    assert set(nodes) == {f"/capture/{k}" for k in ("cameras", "points", "flagged", "uncarved",
                                                                    "sight_lines")}
                    assert nodes["/capture/flagged"].points.shape == (7, 3)
                    assert nodes["/capture/sight_lines"].points.shape == (20, 2, 3)
                    assert "**1.25%** (7 red points)" in v.capture_md.content and "**97.5%**" in v.capture_md.content
                    assert "judged version" not in v.capture_md.content
                    v.capture_show.value = False
                    v._capture_visibility()
                    assert not any(h.visible for h in v._capture_nodes)
                else:
                    assert v._capture_nodes == [] and "judged scene **other**" in v.capture_md.content
            finally:
                v.stop()
