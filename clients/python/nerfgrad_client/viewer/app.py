"""The viewer: a viser app that draws what a nerfgrad server serves, through its public API only.

Why through the API: the viewer then works against any server, local or remote, a replica behind a
balancer included, and shows exactly what a planner would get (the served occupancy, distance,
gradient, plans and streams), not a re-computation from the scene's files.

Threads: viser runs GUI callbacks in its own pool; every request here runs in this viewer's worker
pool (:attr:`Viewer.executor`) or its own thread (the health poll, one per robot), so a slow server
never freezes the page. Each kind of job (surface, slice, plan) carries a generation number and
a finished job draws only if no newer one of its kind was asked for since.

Units: world (scene) units for positions, distances and sizes; seconds; the gradient points AWAY
from obstacles.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable
from urllib.parse import urlparse

import numpy as np
import viser

from ..errors import NerfgradError
from ..grpc_client import GrpcClient
from ..http_client import DEFAULT_URL, Client
from ..obstacles import Sphere
from ..types import Rollout, SceneInfo
from . import geometry as geo

log = logging.getLogger("nerfgrad_client.viewer")

GRPC_PORT = 50051
#: Colours (RGB): start and goal handles, robots, gradient arrows.
START_RGB, GOAL_RGB, ROBOT_RGB, ARROW_RGB = (40, 120, 255), (230, 30, 200), (255, 255, 255), (250, 250, 250)
OBSTACLE_RGB = (220, 40, 40)
#: the capture overlay: cameras, sparse points, sight lines, where the map claims too much, what it fills
CAMERA_RGB, POINT_RGB, LINE_RGB, FLAGGED_RGB, UNCARVED_RGB = (80, 200, 255), (20, 20, 20), (230, 230, 230), \
    (255, 0, 0), (255, 0, 255)


def default_grpc_target(http_target: str) -> str:
    """The gRPC target of a server given by its REST URL: the same host, port 50051 (the server's
    default), since a deployment serves both from one host."""
    host = urlparse(http_target).hostname or "127.0.0.1"
    return f"[{host}]:{GRPC_PORT}" if ":" in host else f"{host}:{GRPC_PORT}"


@dataclass
class ViewerOptions:
    """What ``nerfgrad-view`` takes on its command line, and the tests set directly."""

    target: str = DEFAULT_URL                 # the server's REST base URL
    grpc: str | None = None                   # its gRPC host:port (None: the target's host, port 50051)
    host: str = "127.0.0.1"                   # where the viser page is served
    port: int = 8080
    surface_resolution: int = 64              # grid points per axis of the marching-cubes grid
    slice_resolution: int = 96                # points per side of the slice
    arrows: int = 12                          # gradient arrows per side of the slice
    chunk_points: int = 32768                 # at most this many points per request (and the server's max_points)
    poll_s: float = 1.0                       # health poll period, seconds
    timeout_s: float = 30.0                   # each request's deadline, seconds
    cache_dir: Path | None = None             # surfaces on disk too (None: in memory only)
    robot_margin: float = 0.05                # robots start and aim at least this far from obstacles (world units)
    dt: float = 0.02                          # robots' integration step, seconds
    max_robots: int = 16
    seed: int = 0
    capture: Path | None = None               # eval-capture's capture-NAME.npz: the capture's evidence drawn over its scene


@dataclass
class _Robot:
    """One robot on its own Plan stream: state (world units, units/s), goal, rate, thread."""

    x: np.ndarray
    v: np.ndarray
    goal: np.ndarray
    meter: geo.RateMeter = field(default_factory=geo.RateMeter)
    steps: int = 0
    error: str = ""
    thread: threading.Thread | None = None


class Viewer:
    """The viewer app: ``Viewer(ViewerOptions(...)).start()``, then a browser on :attr:`url`."""

    def __init__(self, options: ViewerOptions) -> None:
        self.options = o = options
        self.grpc_target = o.grpc or default_grpc_target(o.target)
        self.client = Client(o.target, timeout=o.timeout_s, retries=1)
        self._health = Client(o.target, timeout=min(2.0, o.poll_s * 2), retries=0)
        self.executor = ThreadPoolExecutor(max_workers=3, thread_name_prefix="nerfgrad-view")
        self.server = viser.ViserServer(host=o.host, port=o.port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.connected: bool | None = None    # None: not asked yet
        self.scenes: dict[str, SceneInfo] = {}
        self.scene: SceneInfo | None = None
        self.surface_cache: dict[tuple[str, str, int, float], tuple[np.ndarray, np.ndarray]] = {}
        self.last_plan: tuple[np.ndarray, np.ndarray, Rollout] | None = None
        self.trajectory: Any = None            # the trajectory's scene node, once a plan came back
        self._surface_node: Any = None
        self._gen: dict[str, int] = {"surface": 0, "slice": 0, "plan": 0}
        self._pending: set[Future] = set()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._robots: list[_Robot] = []
        self._robots_stop = threading.Event()
        self._threads: list[threading.Thread] = []
        #: the live obstacle dropped into the scene (None: none), and a count bumped at each change
        #: so that the robots' streams send the new set once
        self._obstacle: Sphere | None = None
        self._obstacle_gen = 0
        self._build_gui()

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.status_md = gui.add_markdown(f"Connecting to `{self.options.target}` ...")
        self.scene_dd = gui.add_dropdown("Scene", ("(none)",), initial_value="(none)")
        self.scene_dd.on_update(lambda _e: self._pick_scene(self.scene_dd.value))
        with gui.add_folder("Surface"):
            self.surface_bar = gui.add_progress_bar(0.0)
            self.surface_md = gui.add_markdown("No scene yet.")
        with gui.add_folder("Slice"):
            self.slice_show = gui.add_checkbox("Show slice", True)
            self.slice_show.on_update(lambda _e: self._slice_visibility())
            self.arrows_show = gui.add_checkbox("Gradient arrows", True)
            self.arrows_show.on_update(lambda _e: self._slice_visibility())
            reset = gui.add_button("Reset slice (horizontal)")
            reset.on_click(lambda _e: self._reset_slice())
            gui.add_image(geo.colorbar_image(), label="distance", format="png")
            self.slice_md = gui.add_markdown("Drag or turn the slice's gizmo; it recolours on release.")
        with gui.add_folder("Plan"):
            self.plan_bar = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.plan_md = gui.add_markdown("Move the blue start or the pink goal; it plans on release.")
            replan = gui.add_button("Plan again")
            replan.on_click(lambda _e: self.request_plan())
        with gui.add_folder("Live obstacle"):
            self.obstacle_show = gui.add_checkbox("Drop a sphere", False)
            self.obstacle_show.on_update(lambda _: self._obstacle_changed())
            self.obstacle_radius = gui.add_slider("Radius (fraction of the box)", 0.02, 0.3, 0.01, 0.1)
            self.obstacle_radius.on_update(lambda _: self._obstacle_changed())
            self.obstacle_md = gui.add_markdown("Drop a sphere into the scene (a person, a cart): the slice, the "
                                                "plan and the robots see it merged with the scene.")
        if self.options.capture is not None:
            with gui.add_folder("Capture"):
                self.capture_show = gui.add_checkbox("Show the capture's evidence", True)
                self.capture_show.on_update(lambda _: self._capture_visibility())
                self.capture_md = gui.add_markdown("Loading the capture ...")
        with gui.add_folder("Robots"):
            self.robots_n = gui.add_slider("Robots", 1, self.options.max_robots, 1, 4)
            self.robots_realtime = gui.add_checkbox("Real time (dt 0.02 s)", True)
            go = gui.add_button("Start robots")
            go.on_click(lambda _e: self._submit("robots", lambda: self.start_robots(int(self.robots_n.value))))
            halt = gui.add_button("Stop robots")
            halt.on_click(lambda _e: self._submit("robots", self.stop_robots))
            self.robots_md = gui.add_markdown("No robots.")
        self.error_md = gui.add_markdown("")

    def _set_status(self, text: str) -> None:
        if self.status_md.content != text:
            self.status_md.content = text

    def _report(self, what: str, e: BaseException) -> None:
        """Show a failure in the GUI, never a traceback: the typed client errors carry the server's
        own message (a bad radius, a scene that went away); anything else shows its type too."""
        msg = e.message if isinstance(e, NerfgradError) else str(e)
        self.error_md.content = f"**{what} failed** ({type(e).__name__}): {msg}"
        log.debug("%s failed", what, exc_info=e)

    def _submit(self, kind: str, fn: Callable[[], None]) -> Future:
        """Run ``fn`` in the worker pool; its errors go to the GUI."""
        def run() -> None:
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - shown in the GUI, the pool goes on
                self._report(kind, e)

        fut = self.executor.submit(run)
        with self._lock:
            self._pending.add(fut)
        fut.add_done_callback(lambda f: self._pending.discard(f))
        return fut

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Wait until no job (surface, slice, plan) is running or queued; False on timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if not self._pending:
                    return True
            time.sleep(0.02)
        return False

    @property
    def url(self) -> str:
        return f"http://{self.options.host}:{self.server.get_port()}"

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Viewer":
        """Start the health poll (which loads the scenes once the server answers)."""
        t = threading.Thread(target=self._poll, name="nerfgrad-view-health", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        self.stop_robots()
        for t in self._threads:
            t.join(timeout=5)
        self.executor.shutdown(wait=True, cancel_futures=True)
        self.client.close()
        self._health.close()
        self.server.stop()

    def _poll(self) -> None:
        """Every ``poll_s``: list the scenes. No answer: say so and keep asking. An answer after
        none, or a scene whose version changed: reload."""
        while not self._stop.is_set():
            try:
                scenes = self._health.list_scenes()
            except NerfgradError as e:
                if self.connected is not False:
                    self.stop_robots(wait=False)   # their streams fail anyway; the poll must not wait
                self.connected = False
                self._set_status(f"**Disconnected**: cannot reach `{self.options.target}` ({e.message}). "
                                 f"Retrying every {self.options.poll_s:g} s ...")
            except Exception as e:  # noqa: BLE001 - whatever it is, the poll goes on
                self.connected = False
                self._set_status(f"**Disconnected**: {type(e).__name__}: {e}. Retrying ...")
            else:
                was = self.connected
                self.connected = True
                changed = {s.name: s.version for s in scenes} != {n: s.version for n, s in self.scenes.items()}
                self._set_status(f"**Connected** to `{self.options.target}`: {len(scenes)} scene(s).")
                if was is not True or changed:
                    try:
                        self._reload(scenes, reconnected=was is False)
                    except Exception as e:  # noqa: BLE001 - shown; the next change tries again
                        self._report("loading the scenes", e)
            self._stop.wait(self.options.poll_s)

    def _reload(self, scenes: list[SceneInfo], reconnected: bool) -> None:
        old = self.scene
        self.scenes = {s.name: s for s in scenes}
        if not scenes:
            self.surface_md.content = "The server has no scenes."
            return
        names = tuple(self.scenes)
        name = old.name if old is not None and old.name in self.scenes else names[0]
        keep = old is not None and old.name == name
        if reconnected:
            self.error_md.content = ""
        self.show_scene(name, keep_handles=keep, redo=reconnected or keep)
        # then the picker: its callbacks run synchronously and find the scene already shown
        self.scene_dd.options = names
        if self.scene_dd.value != name:
            self.scene_dd.value = name

    def _pick_scene(self, name: str) -> None:
        if name in self.scenes and (self.scene is None or self.scene.name != name):
            self.show_scene(name, keep_handles=False)

    # ------------------------------------------------------------------ scene
    def show_scene(self, name: str, keep_handles: bool = False, redo: bool = False) -> None:
        """Draw scene ``name``: the camera and handles fitted to its box, then the surface, slice
        and plan in the workers. ``keep_handles``: the user's slice, start and goal stay."""
        with self._lock:   # the poll thread and viser's callbacks both come here
            self._show_scene(name, keep_handles, redo)

    def _show_scene(self, name: str, keep_handles: bool, redo: bool) -> None:
        info = self.scenes[name]
        same = self.scene is not None and self.scene.name == name and self.scene.version == info.version
        self.scene = info
        if same and not redo:
            return
        lo, hi = info.bounds_min, info.bounds_max
        c, ext = (lo + hi) / 2, float(np.max(hi - lo))
        # from the front right, above, the box's centre a little left of the page's centre (the
        # GUI panel covers the right side)
        view = np.array([0.55, -0.75, 0.55])
        right = np.cross(-view, [0.0, 0.0, 1.0])
        look = c + 0.22 * ext * right / np.linalg.norm(right)
        cam_pos = look + ext * view
        self.server.initial_camera.position = tuple(cam_pos)
        self.server.initial_camera.look_at = tuple(look)
        if not keep_handles:   # a new scene: fit the open pages' cameras (a reload leaves them be)
            for client in self.server.get_clients().values():
                client.camera.position, client.camera.look_at = tuple(cam_pos), tuple(look)
        limits = tuple((float(a), float(b)) for a, b in zip(lo, hi))
        if not keep_handles or not hasattr(self, "slice_ctl"):
            self.stop_robots(wait=False)   # they fly in the old scene
            self.slice_ctl = self.server.scene.add_transform_controls(
                "/slice", scale=0.3 * ext, position=tuple(c), translation_limits=limits)  # type: ignore[arg-type]
            self.slice_ctl.on_update(self._on_slice_update)
            self.start_ctl = self._endpoint("/start", c + (lo - c) * np.array([0.7, 0.7, 0.0]), ext, limits, START_RGB)
            self.goal_ctl = self._endpoint("/goal", c + (hi - c) * np.array([0.7, 0.7, 0.0]), ext, limits, GOAL_RGB)
            self.obstacle_ctl = self.server.scene.add_transform_controls(
                "/obstacle", scale=0.15 * ext, position=tuple(c + np.array([0.0, 0.0, 0.25]) * (hi - c)),
                disable_rotations=True, translation_limits=limits, visible=bool(self.obstacle_show.value))
            self.obstacle_ctl.on_update(lambda e: self._obstacle_changed() if e.phase == "end" else None)
            self._obstacle = None
            if self.trajectory is not None:
                self.trajectory.remove()
                self.trajectory = None
        self.request_surface()
        self.request_slice()
        self.request_plan()
        self._show_capture(info)

    # ------------------------------------------------------------------ capture overlay
    def _show_capture(self, info: SceneInfo) -> None:
        """eval-capture's evidence over its scene (``--capture``): the cameras (cyan), the sparse
        points (black), some sight lines (white), the points where the map claims clearance the
        capture rules out (red) and the sight-line samples it fills (magenta). World units, the
        served frame (eval-capture wrote them in it)."""
        path = self.options.capture
        if path is None:
            return
        self._capture_nodes: list[Any] = []
        try:
            ov = np.load(path)
            judged, version = str(ov["scene"]), str(ov["version"])
        except (OSError, KeyError, ValueError) as e:
            self.capture_md.content = f"**Cannot read** `{path}`: {type(e).__name__}: {e}"
            return
        if judged != info.name:
            self.capture_md.content = f"`{path.name}` judged scene **{judged}**; this is **{info.name}**."
            return
        ext = float(np.max(info.bounds_max - info.bounds_min))
        add = self.server.scene
        for name, key, rgb, size in (("cameras", "cameras", CAMERA_RGB, 0.02), ("points", "points", POINT_RGB, 0.006),
                                     ("flagged", "flagged", FLAGGED_RGB, 0.012),
                                     ("uncarved", "uncarved", UNCARVED_RGB, 0.01)):
            pts = np.asarray(ov[key], dtype=np.float32).reshape(-1, 3)
            if len(pts):
                self._capture_nodes.append(add.add_point_cloud(f"/capture/{name}", pts, rgb, point_size=size * ext,
                                                               point_shape="circle"))
        lines = np.asarray(ov["sight_lines"], dtype=np.float32).reshape(-1, 2, 3)
        if len(lines):
            self._capture_nodes.append(add.add_line_segments("/capture/sight_lines", lines, LINE_RGB,
                                                             thickness=0.002 * ext))
        lb, cv = float(ov["lower_bound"]), float(ov["carved"])
        stale = "" if version == info.version else (f" It judged version `{version}`; the server serves "
                                                    f"`{info.version}`.")
        self.capture_md.content = (f"Lower bound on false-free **{lb:.2%}** ({len(ov['flagged'])} red points), carved "
                                   f"**{cv:.1%}** (magenta: sight-line samples the map fills); "
                                   f"{len(ov['cameras'])} cameras, {len(ov['points'])} sparse points.{stale}")
        self._capture_visibility()

    def _capture_visibility(self) -> None:
        for h in getattr(self, "_capture_nodes", []):
            h.visible = bool(self.capture_show.value)

    # ------------------------------------------------------------------ live obstacle
    def _obstacle_changed(self) -> None:
        """The sphere was dropped, moved, resized or taken away: draw it, then ask the slice and
        the plan again with it (the robots' streams get it at their next step)."""
        info = self.scene
        if info is None or not hasattr(self, "obstacle_ctl"):
            return
        ext = float(np.max(info.bounds_max - info.bounds_min))
        on = bool(self.obstacle_show.value)
        self.obstacle_ctl.visible = on
        with self._lock:
            if on:
                r = float(self.obstacle_radius.value) * ext
                self._obstacle = Sphere(np.array(self.obstacle_ctl.position, dtype=np.float64), r)
                self.server.scene.add_icosphere("/obstacle/ball", radius=r, color=OBSTACLE_RGB, opacity=0.6)
                where = ", ".join(f"{v:.2f}" for v in self._obstacle.center)
                self.obstacle_md.content = f"A sphere of radius **{r:.3f}** at ({where}), world units."
            else:
                self._obstacle = None
                self.server.scene.remove_by_name("/obstacle/ball")
                self.obstacle_md.content = "No live obstacle."
            self._obstacle_gen += 1
        self.request_slice()
        self.request_plan()

    def obstacles(self) -> list[Sphere] | None:
        """What every request carries now: the dropped sphere, or None."""
        o = self._obstacle
        return None if o is None else [o]

    def _endpoint(self, name: str, pos: np.ndarray, ext: float, limits: Any, rgb: tuple[int, int, int]) -> Any:
        ctl = self.server.scene.add_transform_controls(name, scale=0.12 * ext, position=tuple(pos),
                                                       disable_rotations=True, translation_limits=limits)
        self.server.scene.add_icosphere(f"{name}/ball", radius=0.025 * ext, color=rgb)
        ctl.on_update(self._on_endpoint_update)
        return ctl

    def _on_endpoint_update(self, event: Any) -> None:
        """Start or goal released: plan (in a worker; viser's callback returns at once)."""
        if event.phase == "end":
            self.request_plan()

    def _on_slice_update(self, event: Any) -> None:
        if event.phase == "end":
            self.request_slice()

    def _bump(self, kind: str) -> int:
        with self._lock:
            self._gen[kind] += 1
            return self._gen[kind]

    def _current(self, kind: str, gen: int) -> bool:
        return self._gen[kind] == gen and not self._stop.is_set()

    def _chunk(self, info: SceneInfo) -> int:
        return max(1, min(self.options.chunk_points, info.max_points or self.options.chunk_points))

    # ------------------------------------------------------------------ surface
    def request_surface(self) -> Future | None:
        info = self.scene
        if info is None:
            return None
        gen = self._bump("surface")
        return self._submit("surface", lambda: self._surface(info, gen))

    def _cache_file(self, key: tuple[str, str, int, float]) -> Path | None:
        if self.options.cache_dir is None or not key[1]:
            return None   # a server without versions: a stored surface could be stale
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{key[0]}-{key[1]}-{key[2]}-{key[3]:.6g}")
        return Path(self.options.cache_dir) / f"{safe}.npz"

    def surface_of(self, info: SceneInfo, progress: Callable[[int, int], None] | None = None,
                   ) -> tuple[np.ndarray, np.ndarray, str]:
        """The obstacle surface of a scene: marching cubes of the served occupancy at the smallest
        trained radius, on an n^3 grid over the box, asked in chunks of at most max_points. Cached
        per scene version (memory, and the cache dir if set). Returns (vertices, faces, source)."""
        n, r = self.options.surface_resolution, float(info.radius_range[0])
        key = (info.name, info.version, n, r)
        if key in self.surface_cache:
            return (*self.surface_cache[key], "memory cache")
        path = self._cache_file(key)
        if path is not None and path.exists():
            try:
                with np.load(path) as z:
                    mesh = (z["vertices"], z["faces"])
                self.surface_cache[key] = mesh
                return (*mesh, f"disk cache {path}")
            except (OSError, KeyError, ValueError):
                pass   # a broken file: compute it again
        pts = geo.grid_points(info.bounds_min, info.bounds_max, n)
        occ = geo.query_chunked(lambda p: self.client.occupancy(info.name, p, radius=r), pts, self._chunk(info),
                                progress)
        mesh = geo.surface_mesh(occ.reshape(n, n, n), info.bounds_min, info.bounds_max)
        self.surface_cache[key] = mesh
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp.npz")
                np.savez_compressed(tmp, vertices=mesh[0], faces=mesh[1])
                os.replace(tmp, path)
            except OSError as e:
                log.info("surface cache not written: %s", e)
        return (*mesh, "server")

    def _surface(self, info: SceneInfo, gen: int) -> None:
        n = self.options.surface_resolution
        self.surface_bar.value = 0.0
        self.surface_md.content = f"Asking occupancy on a {n}^3 grid ..."

        def progress(done: int, total: int) -> None:
            if self._current("surface", gen):
                self.surface_bar.value = 100.0 * done / total
                self.surface_md.content = f"Occupancy on a {n}^3 grid: {done}/{total} requests"

        t0 = time.perf_counter()
        verts, faces, source = self.surface_of(info, progress)
        if not self._current("surface", gen):
            return
        self.surface_bar.value = 100.0
        r = info.radius_range[0]
        if len(faces) == 0:
            if self._surface_node is not None:
                self._surface_node.remove()
                self._surface_node = None
            self.surface_md.content = f"No surface: the occupancy at r = {r:g} never crosses 0.5 on this grid."
            return
        self._surface_node = self.server.scene.add_mesh_simple("/surface", verts, faces, color=geo.SURFACE_RGB,
                                                               side="double")
        self.surface_md.content = (f"P(obstacle within {r:g}) = 0.5, {n}^3 grid: {len(verts)} vertices, "
                                   f"{len(faces)} faces ({source}, {time.perf_counter() - t0:.1f} s). "
                                   f"Scene version `{info.version[:12] or '-'}`.")

    # ------------------------------------------------------------------ slice
    def request_slice(self) -> Future | None:
        info = self.scene
        if info is None:
            return None
        gen = self._bump("slice")
        wxyz, pos = np.array(self.slice_ctl.wxyz), np.array(self.slice_ctl.position)
        obstacles = self.obstacles()
        return self._submit("slice", lambda: self._slice(info, gen, wxyz, pos, obstacles))

    def _reset_slice(self) -> None:
        if self.scene is not None:
            self.slice_ctl.wxyz = (1.0, 0.0, 0.0, 0.0)
            self.slice_ctl.position = tuple((self.scene.bounds_min + self.scene.bounds_max) / 2)
            self.request_slice()

    def _slice_visibility(self) -> None:
        for name, on in (("image", self.slice_show.value), ("arrows", self.slice_show.value and self.arrows_show.value)):
            h = getattr(self, f"_slice_{name}", None)
            if h is not None:
                h.visible = bool(on)

    def _slice(self, info: SceneInfo, gen: int, wxyz: np.ndarray, pos: np.ndarray,
               obstacles: list[Sphere] | None = None) -> None:
        """Distance and gradient on an n x n grid of the slice's plane (world units), drawn as an
        image in the gizmo's frame, with arrows along the gradient (away from obstacles)."""
        n = self.options.slice_resolution
        size = float(np.max(info.bounds_max - info.bounds_min))
        local = geo.slice_local_points(size, n)
        world = geo.to_world(local, wxyz, pos)
        self.slice_md.content = f"Asking distance and gradient at {n}x{n} points ..."
        out = geo.query_chunked(lambda p: np.column_stack(self.client.gradient(info.name, p, obstacles=obstacles)),
                                world, self._chunk(info))
        if not self._current("slice", gen):
            return
        d, g = out[:, 0], out[:, 1:4]
        lo, hi = float(np.min(d)), float(np.max(d))
        img = geo.colormap(d.reshape(n, n), lo, hi)
        self._slice_image = self.server.scene.add_image("/slice/image", img, size, size, format="png",
                                                        visible=bool(self.slice_show.value))
        k = max(1, n // max(1, self.options.arrows))
        idx = np.arange(n * n).reshape(n, n)[k // 2::k, k // 2::k].reshape(-1)
        seg = geo.arrow_segments(local[idx], geo.to_local_vectors(g[idx], wxyz), 0.6 * size * k / n)
        seg[:, :, 2] += 0.002 * size   # just above the image, so it does not hide them
        self._slice_arrows = self.server.scene.add_line_segments(
            "/slice/arrows", seg, ARROW_RGB, thickness=0.004 * size,
            visible=bool(self.slice_show.value and self.arrows_show.value))
        self.slice_md.content = (f"Distance on the slice (world units): min **{lo:.3f}** (purple) to "
                                 f"max **{hi:.3f}** (yellow); arrows point away from obstacles. "
                                 f"Centre ({', '.join(f'{v:.2f}' for v in pos)}).")

    # ------------------------------------------------------------------ plan
    def request_plan(self) -> Future | None:
        info = self.scene
        if info is None:
            return None
        gen = self._bump("plan")
        start, goal = np.array(self.start_ctl.position), np.array(self.goal_ctl.position)
        obstacles = self.obstacles()
        return self._submit("plan", lambda: self._plan(info, gen, start, goal, obstacles))

    def _plan(self, info: SceneInfo, gen: int, start: np.ndarray, goal: np.ndarray,
              obstacles: list[Sphere] | None = None) -> None:
        """The server's rollout (POST /plan) from start to goal, drawn coloured by clearance."""
        self.plan_bar.visible = True
        self.plan_md.content = "Planning ..."
        t0 = time.perf_counter()
        try:
            ro = self.client.rollout(info.name, start, goal, obstacles=obstacles)
        finally:
            if self._current("plan", gen):
                self.plan_bar.visible = False
        if not self._current("plan", gen):
            return
        hi = max(float(np.max(ro.distance)) if len(ro.distance) else 0.0, 1e-6)
        seg, colors = geo.polyline_segments(ro.positions, ro.distance, 0.0, hi)
        ext = float(np.max(info.bounds_max - info.bounds_min))
        self.trajectory = self.server.scene.add_line_segments("/plan", seg, colors, thickness=0.008 * ext)
        self.last_plan = (start, goal, ro)
        self.plan_md.content = (f"Status **{ro.status}**, {ro.steps} steps, minimum clearance "
                                f"**{ro.min_clearance:.4f}** world units, length {ro.path_length:.3f} "
                                f"({time.perf_counter() - t0:.2f} s). Colour: clearance 0 (purple) to "
                                f"{hi:.3f} (yellow).")

    # ------------------------------------------------------------------ robots
    def start_robots(self, n: int) -> None:
        """N robots, each on its own gRPC Plan stream, from random free starts toward random free
        goals (a new one on arrival); states integrated here (semi-implicit Euler, dt)."""
        self.stop_robots()
        info = self.scene
        if info is None:
            return
        n = max(1, min(int(n), self.options.max_robots))
        rng = np.random.default_rng(self.options.seed)
        esdf = lambda p: self.client.esdf(info.name, p)  # noqa: E731
        pool = geo.random_free_points(esdf, info.bounds_min, info.bounds_max, 9 * n, self.options.robot_margin, rng)
        if len(pool) < 2 * n:
            self.robots_md.content = f"Too few free points (margin {self.options.robot_margin:g}) for {n} robots."
            return
        self._robots_stop = threading.Event()
        self._robots = [_Robot(x=pool[i].copy(), v=np.zeros(3), goal=pool[n + i].copy()) for i in range(n)]
        goals = pool[2 * n:] if len(pool) > 2 * n else pool
        ext = float(np.max(info.bounds_max - info.bounds_min))
        self._robot_cloud = self.server.scene.add_point_cloud(
            "/robots", np.array([r.x for r in self._robots], np.float32), ROBOT_RGB, point_size=0.04 * ext,
            point_shape="circle")
        grpc = GrpcClient(self.grpc_target, timeout=None)
        stop = self._robots_stop
        for i, r in enumerate(self._robots):
            r.thread = threading.Thread(target=self._robot, args=(info, r, grpc, stop, goals, i), daemon=True,
                                        name=f"nerfgrad-view-robot-{i}")
            r.thread.start()
        t = threading.Thread(target=self._animate, args=(stop, grpc), daemon=True, name="nerfgrad-view-animate")
        t.start()

    def _robot(self, info: SceneInfo, r: _Robot, grpc: GrpcClient, stop: threading.Event, goals: np.ndarray,
               i: int) -> None:
        dt, tol = self.options.dt, 0.05 * float(np.max(info.bounds_max - info.bounds_min))
        new_goal: list[np.ndarray | None] = [None]
        sent = [self._obstacle_gen]

        def states() -> Any:
            nxt = time.perf_counter()
            while not stop.is_set():
                g, new_goal[0] = new_goal[0], None
                obs = None
                if sent[0] != self._obstacle_gen:  # changed since the stream last heard: send the new set once
                    sent[0] = self._obstacle_gen
                    obs = self.obstacles() or []
                yield (r.x.copy(), r.v.copy(), g, obs)
                if self.robots_realtime.value:
                    nxt += dt
                    time.sleep(max(0.0, nxt - time.perf_counter()))
                else:
                    nxt = time.perf_counter()

        try:
            for step in grpc.plan_stream(info.name, states(), goal=r.goal, reconnect=True,  # a replica that drains
                                         obstacles=self.obstacles()):
                r.x, r.v = geo.euler_step(r.x, r.v, step.acceleration, dt)
                r.steps += 1
                r.meter.tick(time.monotonic())
                if np.linalg.norm(r.x - r.goal) < tol and np.linalg.norm(r.v) < 0.5:
                    r.goal = goals[(r.steps + i) % len(goals)].copy()
                    new_goal[0] = r.goal
        except NerfgradError as e:
            if not stop.is_set():
                r.error = f"{type(e).__name__}: {e.message}"
        except Exception as e:  # noqa: BLE001 - shown in the GUI
            r.error = f"{type(e).__name__}: {e}"

    def _animate(self, stop: threading.Event, grpc: GrpcClient) -> None:
        """Move the robots' points and show each stream's steps/s, 20 times a second."""
        while not stop.wait(0.05):
            robots = list(self._robots)
            self._robot_cloud.points = np.array([r.x for r in robots], np.float32)
            now = time.monotonic()
            lines = ["| robot | steps/s | steps | |", "|---:|---:|---:|---|"]
            lines += [f"| {i} | {r.meter.rate(now):.0f} | {r.steps} | {r.error} |" for i, r in enumerate(robots)]
            self.robots_md.content = "\n".join(lines)
        grpc.close()

    def stop_robots(self, wait: bool = True) -> None:
        self._robots_stop.set()
        for r in self._robots:
            if r.thread is not None and wait:
                r.thread.join(timeout=5)
        if self._robots:
            self.robots_md.content = f"Stopped {len(self._robots)} robots."
        self._robots = []

    @property
    def robots(self) -> list[_Robot]:
        return list(self._robots)
