"""The C++ client (clients/cpp) against the live server: built with CMake, run as GoogleTest.

Why: robot stacks call the service from C++, and that client must answer exactly as the Python
one does (same bytes in, same bytes out), map the same errors, and survive what a control loop
meets: a deadline, a server restart under an open Plan stream. So this builds clients/cpp into
clients/cpp/build (ignored), starts `nerfgrad serve` on free loopback ports through the CLI, and:

- runs the GoogleTest binary, which calls ListScenes, GetScene, Occupancy, Esdf, Gradient,
  RmpStep and Rollout and writes its answers; the Python client asks the same server the same
  questions here and every answer must match bit for bit. The binary itself checks bad input
  (status, class, field), a Plan stream across Lego that reaches its goal, and deadlines;
- does the same with live obstacles (issue 42: a sphere, two boxes, a capsule and a point cloud)
  on every query and motion call; the binary checks bad obstacles (the field named, e.g.
  obstacles[0].sphere.radius) and a Plan stream that keeps a set given once until a step replaces it;
- restarts the server while the binary's reconnecting Plan stream runs, which must carry on,
  with the live obstacle it was given once before the restart;
- runs the C++ point-robot example, which must reach its goal and print the Python example's
  summary line (wall-clock figures aside);
- installs the package and builds a tiny consumer project with find_package(nerfgrad_client).

Skips only where cmake, a C++ compiler or the gRPC C++ / protobuf / GoogleTest dev packages are
missing (Debian: cmake g++ libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev libgtest-dev
pkg-config; .ci/run installs them). Uses only nerfgrad_client's public API on the Python side.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from nerfgrad_client import Box, Capsule, GrpcClient, PointCloud, Sphere

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
CPP = ROOT / "clients" / "cpp"
BUILD = CPP / "build"
HOST = "127.0.0.1"
#: The GoogleTest binary's tests that need the server restarted under them (run on their own).
RESTART = "Restart.*"
#: Its live-obstacle tests (run on their own, against the Python client's answers with obstacles).
OBSTACLES = "Obstacles.*"


def _missing() -> str | None:
    """Why the C++ client cannot be built here, or None."""
    tools = [t for t in ("cmake", "c++", "protoc", "grpc_cpp_plugin", "pkg-config") if shutil.which(t) is None]
    if tools:
        return f"{', '.join(tools)} not found"
    dev = [p for p in ("grpc++", "protobuf", "gtest")
           if subprocess.run(["pkg-config", "--exists", p], capture_output=True).returncode]
    if dev:
        return f"pkg-config finds no {', '.join(dev)}"
    return None


def _run(cmd: list[str], timeout: float, **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    assert p.returncode == 0, f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-4000:]}\n{p.stderr[-4000:]}"
    return p


@pytest.fixture(scope="module")
def build() -> Path:
    """clients/cpp configured and built (library, example, GoogleTest binary) into BUILD."""
    why = _missing()
    if why:
        pytest.skip(f"the C++ client needs cmake, a C++ compiler and Debian's libgrpc++-dev, protobuf-compiler-grpc, "
                    f"libprotobuf-dev, libgtest-dev and pkg-config: {why}")
    _run(["cmake", "-S", str(CPP), "-B", str(BUILD), "-DCMAKE_BUILD_TYPE=Release"], 300)
    _run(["cmake", "--build", str(BUILD), "-j2"], 1200)
    return BUILD


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _nerfgrad() -> str:
    """The CLI of the interpreter running the tests (the checkout's .venv/bin/nerfgrad)."""
    exe = Path(sys.executable).with_name("nerfgrad")
    return str(exe) if exe.exists() else (shutil.which("nerfgrad") or "nerfgrad")


class Server:
    """`nerfgrad serve` on fixed loopback ports, restartable on the same ports."""

    def __init__(self, log: Path) -> None:
        self.http, self.grpc = _free_port(), _free_port()
        self.target = f"{HOST}:{self.grpc}"
        self.log = log
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 180.0) -> None:
        cmd = [_nerfgrad(), "serve", "--scenes", str(ROOT / "scenes"), "--host", HOST, "--http-port", str(self.http),
               "--grpc-port", str(self.grpc), "--scenes-poll-s", "0"]
        with self.log.open("a") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"nerfgrad serve exited {self.proc.returncode}:\n{self.log.read_text()[-4000:]}"
            try:
                with urllib.request.urlopen(f"http://{HOST}:{self.http}/readyz", timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:
                pass
            time.sleep(0.25)
        raise AssertionError(f"nerfgrad serve not ready within {timeout} s:\n{self.log.read_text()[-4000:]}")

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)  # the server drains: open Plan streams end with UNAVAILABLE
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def server(build: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("cpp-server") / "serve.log")
    s.start()
    try:
        yield s
    finally:
        s.stop()


def _gtest(build: Path, server: Server, out: Path, extra_env: dict[str, str],
           gtest_filter: str) -> tuple[list[str], dict[str, str]]:
    """The GoogleTest command line and environment: the server's address, the inputs and answers in ``out``."""
    env = {**os.environ, "NERFGRAD_TEST_TARGET": server.target, "NERFGRAD_TEST_INPUT": str(out),
           "NERFGRAD_TEST_OUT": str(out), **extra_env}
    return [str(build / "nerfgrad_client_test"), f"--gtest_filter={gtest_filter}"], env


def _f32(path: Path) -> bytes:
    return path.read_bytes()


def _bytes(a: np.ndarray, dtype: str) -> bytes:
    return np.ascontiguousarray(a, dtype=dtype).tobytes()


def _blocks(text: str) -> list[dict[str, str]]:
    """The scene descriptions the binary wrote: key=value lines, blocks separated by ---."""
    out = []
    for block in text.split("---\n"):
        if block.strip():
            out.append(dict(line.split("=", 1) for line in block.splitlines() if "=" in line))
    return out


def _same_scene(cpp: dict[str, str], info) -> None:
    assert cpp["name"] == info.name and cpp["units"] == info.units
    for k in range(3):
        assert float(cpp[f"bounds_min{k}"]) == info.bounds_min[k] and float(cpp[f"bounds_max{k}"]) == info.bounds_max[k]
    assert (float(cpp["radius_min"]), float(cpp["radius_max"])) == info.radius_range
    assert cpp["distance_method"] == info.distance_method
    assert int(cpp["max_points"]) == (info.max_points or 0)
    assert cpp["version"] == info.version
    assert float(cpp["lipschitz"]) == (info.lipschitz or 0.0)
    assert {k[len("param."):]: float(v) for k, v in cpp.items() if k.startswith("param.")} == info.default_params
    assert json.loads(cpp["metadata_json"] or "{}") == info.metadata


def test_every_call_answers_as_the_python_client_and_the_suite_passes(build: Path, server: Server,
                                                                      tmp_path: Path) -> None:
    rng = np.random.default_rng(41)
    with GrpcClient(server.target) as py:
        lego = py.scene("lego")
        lo, hi = lego.bounds_min, lego.bounds_max
        points = rng.uniform(lo, hi, (257, 3)).astype("<f4")
        points[0] = (0.0, 0.0, 0.0)
        points[1] = (0.3, 0.0, 0.5)  # the centre of _obstacles()'s sphere
        points.tofile(tmp_path / "points.f32")
        starts = rng.uniform(lo * 0.9, hi * 0.9, (5, 3))
        states = np.concatenate([starts, rng.uniform(-0.5, 0.5, (5, 3)), -starts], axis=1).astype("<f8")
        states.tofile(tmp_path / "states.f64")

        cmd, env = _gtest(build, server, tmp_path, {}, f"-{RESTART}:{OBSTACLES}")
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, f"GoogleTest failed:\n{p.stdout[-6000:]}\n{p.stderr[-3000:]}"
        assert "[  PASSED  ] 7 tests" in p.stdout, p.stdout[-3000:]  # 3 offline + 4 server tests, none skipped

        # the same questions from the Python client: the same bytes back
        scenes = _blocks((tmp_path / "list_scenes.txt").read_text())
        infos = py.list_scenes()
        assert [s["name"] for s in scenes] == [i.name for i in infos]
        for cpp, info in zip(scenes, infos):
            _same_scene(cpp, info)
        _same_scene(_blocks((tmp_path / "scene.txt").read_text())[0], lego)

        out = tmp_path
        assert _f32(out / "occupancy.f32") == _bytes(py.occupancy("lego", points, 0.05), "<f4")
        radii = np.fromfile(out / "radii.f32", dtype="<f4")
        assert _f32(out / "occupancy_radii.f32") == _bytes(py.occupancy("lego", points, radii=radii), "<f4")
        assert _f32(out / "esdf.f32") == _bytes(py.esdf("lego", points), "<f4")
        assert _f32(out / "esdf_logit.f32") == _bytes(py.esdf("lego", points, method="logit"), "<f4")
        box = py.esdf_box("lego", [-0.5, -0.5, 0.0], [0.5, 0.5, 0.5], (8, 6, 4), gradient=True)
        assert _f32(out / "box.distance.f32") == _bytes(box.distance.reshape(-1), "<f4")
        assert _f32(out / "box.gradient.f32") == _bytes(box.gradient.reshape(-1, 3), "<f4")
        assert (out / "box.txt").read_text() == f"method={box.method}\n"
        d = py.gradient("lego", points)
        assert _f32(out / "gradient.distance.f32") == _bytes(d.distance, "<f4")
        assert _f32(out / "gradient.gradient.f32") == _bytes(d.gradient, "<f4")

        pos, vel, goal = states[:, :3], states[:, 3:6], states[:, 6:]
        r = py.rmp_step("lego", pos, vel, goal)
        assert _f32(out / "rmp.acceleration.f64") == _bytes(r.acceleration, "<f8")
        assert _f32(out / "rmp.distance.f64") == _bytes(r.distance, "<f8")
        assert _f32(out / "rmp.gradient.f64") == _bytes(r.gradient, "<f8")
        rp = py.rmp_step("lego", pos, vel, goal, {"obstacle_r": 0.25, "goal_alpha": 2.0})
        assert _f32(out / "rmp_params.acceleration.f64") == _bytes(rp.acceleration, "<f8")

        ro = py.rollout("lego", [1.4, 0.0, 0.6], [-1.4, 0.0, 0.6])
        summary = dict(line.split("=", 1) for line in (out / "rollout.txt").read_text().splitlines())
        assert summary["status"] == ro.status == "reached" and int(summary["steps"]) == ro.steps
        assert float(summary["min_clearance"]) == ro.min_clearance
        assert float(summary["path_length"]) == ro.path_length
        for name in ("positions", "velocities", "accelerations", "distance"):
            assert _f32(out / f"rollout.{name}.f32") == _bytes(getattr(ro, name), "<f4"), name
        ro2 = py.rollout("lego", [1.4, 0.0, 0.6], [-1.4, 0.0, 0.6], guide="none", max_steps=50, dt=0.01)
        assert _f32(out / "rollout_none.positions.f32") == _bytes(ro2.positions, "<f4")
        assert (out / "rollout_none.txt").read_text() == f"status={ro2.status}\nsteps={ro2.steps}\n"


def _obstacles(cloud: np.ndarray) -> list:
    """clients/cpp/tests/client_test.cpp's comparison_obstacles(): the same values, the same cloud."""
    return [Sphere([0.3, 0.0, 0.5], 0.2),
            Box([-0.4, 0.3, 0.3], [0.2, 0.1, 0.15], [0.9238795325112867, 0.0, 0.0, 0.3826834323650898]),
            Box([0.5, 0.5, 0.2], [0.1, 0.1, 0.1]),
            Capsule([-0.6, -0.6, 0.2], [0.6, -0.6, 0.8], 0.1),
            PointCloud(cloud, 0.05)]


def test_every_call_with_live_obstacles_answers_as_the_python_client(build: Path, server: Server,
                                                                     tmp_path: Path) -> None:
    rng = np.random.default_rng(42)
    with GrpcClient(server.target) as py:
        lego = py.scene("lego")
        lo, hi = lego.bounds_min, lego.bounds_max
        points = rng.uniform(lo, hi, (257, 3)).astype("<f4")
        points[0] = (0.0, 0.0, 0.0)
        points[1] = (0.3, 0.0, 0.5)  # the sphere's centre: the binary checks the distance -radius there
        points.tofile(tmp_path / "points.f32")
        # a depth camera's points on a patch, some of the query points near it
        cloud = (np.array([0.0, 0.6, 0.4]) + rng.uniform(-0.15, 0.15, (300, 3))).astype("<f4")
        cloud.tofile(tmp_path / "cloud.f32")
        starts = rng.uniform(lo * 0.9, hi * 0.9, (5, 3))
        states = np.concatenate([starts, rng.uniform(-0.5, 0.5, (5, 3)), -starts], axis=1).astype("<f8")
        states.tofile(tmp_path / "states.f64")

        cmd, env = _gtest(build, server, tmp_path, {}, OBSTACLES)
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, f"GoogleTest failed:\n{p.stdout[-6000:]}\n{p.stderr[-3000:]}"
        assert "[  PASSED  ] 4 tests" in p.stdout, p.stdout[-3000:]  # 1 offline + 3 server tests, none skipped

        obs, out = _obstacles(cloud), tmp_path
        assert _f32(out / "obst.occupancy.f32") == _bytes(py.occupancy("lego", points, 0.05, obstacles=obs), "<f4")
        radii = np.fromfile(out / "obst.radii.f32", dtype="<f4")
        assert _f32(out / "obst.occupancy_radii.f32") == _bytes(py.occupancy("lego", points, radii=radii,
                                                                             obstacles=obs), "<f4")
        assert _f32(out / "obst.esdf.f32") == _bytes(py.esdf("lego", points, obstacles=obs), "<f4")
        assert _f32(out / "obst.esdf_logit.f32") == _bytes(py.esdf("lego", points, method="logit", obstacles=obs),
                                                           "<f4")
        d = py.gradient("lego", points, obstacles=obs)
        assert _f32(out / "obst.gradient.distance.f32") == _bytes(d.distance, "<f4")
        assert _f32(out / "obst.gradient.gradient.f32") == _bytes(d.gradient, "<f4")
        # the obstacles changed the answers (else the comparison would prove nothing about them)
        assert np.count_nonzero(d.distance < py.esdf("lego", points)) >= 10
        box = py.esdf_box("lego", [-0.5, -0.5, 0.0], [0.5, 0.5, 0.5], (8, 6, 4), gradient=True, obstacles=obs)
        assert _f32(out / "obst.box.distance.f32") == _bytes(box.distance.reshape(-1), "<f4")
        assert _f32(out / "obst.box.gradient.f32") == _bytes(box.gradient.reshape(-1, 3), "<f4")

        pos, vel, goal = states[:, :3], states[:, 3:6], states[:, 6:]
        r = py.rmp_step("lego", pos, vel, goal, obstacles=obs)
        assert _f32(out / "obst.rmp.acceleration.f64") == _bytes(r.acceleration, "<f8")
        assert _f32(out / "obst.rmp.distance.f64") == _bytes(r.distance, "<f8")
        assert _f32(out / "obst.rmp.gradient.f64") == _bytes(r.gradient, "<f8")
        rp = py.rmp_step("lego", pos, vel, goal, {"obstacle_r": 0.25}, obstacles=obs)
        assert _f32(out / "obst.rmp_params.acceleration.f64") == _bytes(rp.acceleration, "<f8")

        ro = py.rollout("lego", [1.4, 0.0, 0.6], [-1.4, 0.0, 0.6], obstacles=obs)
        summary = dict(line.split("=", 1) for line in (out / "obst.rollout.txt").read_text().splitlines())
        assert summary["status"] == ro.status and int(summary["steps"]) == ro.steps
        assert float(summary["min_clearance"]) == ro.min_clearance
        assert _f32(out / "obst.rollout.positions.f32") == _bytes(ro.positions, "<f4")
        assert _f32(out / "obst.rollout.distance.f32") == _bytes(ro.distance, "<f4")
        # ... and the rollout went around them: not the path of the scene alone
        assert not np.array_equal(ro.positions, py.rollout("lego", [1.4, 0.0, 0.6], [-1.4, 0.0, 0.6]).positions)


def test_a_plan_stream_reconnects_across_a_server_restart(build: Path, server: Server, tmp_path: Path) -> None:
    marker = tmp_path / "streaming"
    cmd, env = _gtest(build, server, tmp_path, {"NERFGRAD_TEST_RESTART_MARKER": str(marker)}, RESTART)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert proc.poll() is None, f"the stream ended before the restart:\n{proc.stdout.read()}"  # type: ignore[union-attr]
            assert time.monotonic() < deadline, "the C++ stream never started"
            time.sleep(0.05)
        server.stop()   # the open stream ends with UNAVAILABLE; new ones are refused while it is down
        server.start()  # the same ports: the client's reconnect reaches the new process
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-6000:]
    assert "[  PASSED  ] 1 test" in out and "SKIPPED" not in out, out[-3000:]


_WALL = re.compile(r", [0-9.]+ s wall, [0-9]+ ticks/s\)")


def test_the_cpp_point_robot_reaches_its_goal_as_the_python_one(build: Path, server: Server) -> None:
    cpp = _run([str(build / "nerfgrad-point-robot"), "--target", server.target], 120).stdout.splitlines()
    py = _run([sys.executable, str(ROOT / "clients" / "python" / "examples" / "point_robot.py"), "--target",
               server.target], 120).stdout.splitlines()
    assert cpp[-1].startswith("reached the goal after"), cpp[-1]
    assert _WALL.search(cpp[-1]), cpp[-1]
    # the same lines: the header, the trajectory and the summary (its wall-clock figures aside)
    assert cpp[:-1] == py[:-1]
    assert _WALL.sub(")", cpp[-1]) == _WALL.sub(")", py[-1])


def test_the_installed_package_is_found_and_linked_by_a_consumer(build: Path, server: Server, tmp_path: Path) -> None:
    prefix, consumer = tmp_path / "prefix", tmp_path / "consumer"
    _run(["cmake", "--install", str(build), "--prefix", str(prefix)], 120)
    assert (prefix / "include" / "nerfgrad" / "client.hpp").is_file()
    configs = list(prefix.glob("lib*/cmake/nerfgrad_client/nerfgrad_clientConfig.cmake"))
    assert configs, sorted(str(p.relative_to(prefix)) for p in prefix.rglob("*"))
    _run(["cmake", "-S", str(CPP / "tests" / "consumer"), "-B", str(consumer), f"-DCMAKE_PREFIX_PATH={prefix}",
          "-DCMAKE_BUILD_TYPE=Release"], 300)
    _run(["cmake", "--build", str(consumer), "-j2"], 600)
    names = _run([str(consumer / "consumer"), server.target], 60).stdout.split()
    assert "lego" in names
    # the SONAME carries the minor version while it is 0.x (each 0.x may break the ABI)
    major, minor = re.search(r"project\(nerfgrad_client VERSION (\d+)\.(\d+)",
                             (CPP / "CMakeLists.txt").read_text(encoding="utf-8")).groups()
    want = f"libnerfgrad_client.so.{major}.{minor}" if major == "0" else f"libnerfgrad_client.so.{major}"
    libs = list(prefix.glob("lib*/libnerfgrad_client.so.*.*.*"))  # shared by default (BUILD_SHARED_LIBS)
    assert len(libs) == 1, sorted(str(p.relative_to(prefix)) for p in prefix.rglob("*"))
    dyn = _run(["readelf", "-d", str(libs[0])], 60).stdout  # binutils, which g++ brings
    assert f"[{want}]" in dyn, [ln for ln in dyn.splitlines() if "SONAME" in ln]
    assert want in _run(["readelf", "-d", str(consumer / "consumer")], 60).stdout  # what the consumer asks for


def _planner_cpp_runtime_packages() -> list[str]:
    """The Debian packages the Dockerfile's planner-cpp stage installs (its one apt-get line)."""
    text = (ROOT / "Dockerfile").read_text(encoding="utf-8")
    stage = text.split("AS planner-cpp\n", 1)[1].split("\nFROM ", 1)[0]
    line = next(ln for ln in stage.replace("\\\n", " ").splitlines() if "apt-get install" in ln)
    return [w for w in line.split("--no-install-recommends", 1)[1].split(";")[0].split() if not w.startswith("-")]


def test_the_planner_cpp_image_stage_holds_every_library_the_example_links(build: Path, tmp_path: Path) -> None:
    """What the planner-cpp image's runtime stage would hold, checked without Docker: the example
    installed as that stage installs it (cmake --install into a prefix) links only its own library
    (found in the prefix) and libraries of the stage's Debian packages or of what they depend on
    (and the base image's C and C++ runtimes)."""
    for tool in ("ldd", "dpkg", "apt-cache"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not on this machine: the check reads Debian's package database")
    prefix = tmp_path / "opt"
    _run(["cmake", "--install", str(build), "--prefix", str(prefix)], 120)
    exe = prefix / "bin" / "nerfgrad-point-robot"
    assert exe.is_file()
    packages = _planner_cpp_runtime_packages()
    assert "libgrpc++1.51" in packages and "libprotobuf32" in packages, packages
    deps = _run(["apt-cache", "depends", "--recurse", "--no-recommends", "--no-suggests", "--no-conflicts",
                 "--no-breaks", "--no-replaces", "--no-enhances", *packages], 120).stdout
    closure = {ln.strip().split(":")[0] for ln in deps.splitlines() if ln.strip() and not ln.startswith(" ")}
    closure |= {"libc6", "libstdc++6", "libgcc-s1"}  # the base image's own (python:3.11-slim, Debian bookworm)
    libs = [ln.split("=>")[1].split("(")[0].strip() for ln in _run(["ldd", str(exe)], 60).stdout.splitlines()
            if "=>" in ln and "/" in ln.split("=>")[1]]
    assert libs and not [ln for ln in _run(["ldd", str(exe)], 60).stdout.splitlines() if "not found" in ln]
    missing = []
    for lib in libs:
        path = Path(lib)
        if prefix in path.resolve().parents:
            continue  # libnerfgrad_client, found through the installed RUNPATH
        owner = subprocess.run(["dpkg", "-S", str(path.resolve())], capture_output=True, text=True)
        if owner.returncode != 0:
            owner = subprocess.run(["dpkg", "-S", str(path)], capture_output=True, text=True)
        pkg = owner.stdout.split(":")[0].strip() if owner.returncode == 0 else None
        if pkg not in closure:
            missing.append(f"{lib} ({pkg or 'no package'})")
    assert not missing, f"libraries the planner-cpp stage would lack: {missing}"
    assert any(prefix in Path(lib).resolve().parents for lib in libs), "the client library is not found in the prefix"
