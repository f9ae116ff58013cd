"""Fault drills behind a real load balancer: a replica drained under load, a scene swapped under load.

Why a module of the package: the tests run each drill small (tests/test_balancer.py), the
benchmark at full size (bench/scale_out.py, which writes reports/scale-out.md), and neither may
copy the other (tests must not import bench/). Like :mod:`tools.testing`, it is
development support: serving never imports it.

Both drills drive the public client library (``nerfgrad_client``) through a
:class:`~tools.testing.Balancer` (nginx) in front of ``nerfgrad serve`` processes, so what
they count is what a user's planner would see:

- :func:`drain`: REST clients call ``esdf`` in a loop and Plan streams run a point robot
  (``plan_stream(..., reconnect=True)``) while one replica gets SIGTERM. A unary call that
  fails after the client's retries, or a stream that ends with an error, is a failure; the
  report counts calls, failures, retries (the client's and nginx's), stream reconnections, and
  the longest gap between two answers a stream saw.
- :func:`swap`: clients call ``esdf`` through the balancer while the scene's files are replaced
  by another version, back and forth; every answer is checked against the reference answer of
  the version it says it came from (X-Scene-Version, gRPC ``scene_version``), computed here
  from the files by the engine. An answer that matches no version's reference, or another
  version's, is a mixed answer.

Every thread is bounded by the drill's duration; every server is on loopback.
"""

from __future__ import annotations

import json
import re
import threading
import time
import urllib.request
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from nerfgrad.engine import Engine
from nerfgrad.scene import load_scene
from tools.testing import Balancer, ServerProcess, scene_variant

#: The REST route template the drills call, as /metrics labels it.
ESDF_ENDPOINT = "/scenes/{scene}/esdf"


def requests_served(http_url: str, protocol: str, endpoint: str) -> float:
    """How many requests the server at ``http_url`` answered, from its /metrics
    (``nerfgrad_requests_total``, every status): how the drills see that the balancer spread the load."""
    with urllib.request.urlopen(f"{http_url}/metrics", timeout=5) as r:
        text = r.read().decode()
    pattern = re.compile(r'^nerfgrad_requests_total\{(.*)\} (\S+)$', re.M)  # an endpoint holds braces
    total = 0.0
    for labels, value in pattern.findall(text):
        got = dict(re.findall(r'(\w+)="([^"]*)"', labels))
        if got.get("protocol") == protocol and got.get("endpoint") == endpoint:
            total += float(value)
    return total


@dataclass
class DrainReport:
    """What :func:`drain` saw. Times in seconds."""

    rest_clients: int
    streams: int
    period_s: float = 0.02
    rest_period_s: float = 0.0
    unary_calls: int = 0
    unary_failed: int = 0
    unary_retried_by_client: int = 0
    retried_by_nginx: int = 0
    stream_steps: int = 0
    streams_failed: int = 0
    streams_reconnected: int = 0
    reconnects: int = 0
    longest_stream_gap_s: float = 0.0
    #: the longest gap that spanned a reconnection (the drain's cost to a robot), and the longest other one
    longest_reconnect_gap_s: float = 0.0
    longest_steady_gap_s: float = 0.0
    longest_unary_s: float = 0.0
    victim_exit: int | None = None
    victim_exit_s: float = 0.0
    #: when SIGTERM was sent, seconds from the start of the load
    drain_at_s: float = 0.0
    #: answers per TIMELINE_BIN_S bin from the start of the load: [unary answers, stream answers]
    timeline: list[list[int]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def count(self, t: float, kind: int) -> None:
        """One answer at ``t`` s from the start (kind 0: unary, 1: stream); call under the drill's lock."""
        b = int(t / TIMELINE_BIN_S)
        while len(self.timeline) <= b:
            self.timeline.append([0, 0])
        self.timeline[b][kind] += 1


#: The width of a DrainReport.timeline bin, seconds.
TIMELINE_BIN_S = 0.25


def _point_robot(start: np.ndarray, goal: np.ndarray, dt: float, stop: threading.Event,
                 answers: Callable[[Any], None]) -> Any:
    """The states of a point robot that follows the accelerations it is sent (semi-implicit
    Euler), going back and forth between ``start`` and ``goal`` (goal changes ride on the
    states), until ``stop``. ``answers`` is called with each answer the loop got."""
    class States:
        def __init__(self) -> None:
            self.x, self.v, self.goal, self.other = start.copy(), np.zeros(3), goal.copy(), start.copy()
            self.last: Any = None

        def __iter__(self) -> Any:
            yield (self.x.tolist(), self.v.tolist(), self.goal.tolist())
            while not stop.is_set():
                a = np.asarray(self.last.acceleration, dtype=float)
                self.v = np.clip(self.v + dt * a, -2.0, 2.0)
                self.x = self.x + dt * self.v
                if np.linalg.norm(self.x - self.goal) < 0.05:
                    self.goal, self.other = self.other, self.goal
                yield (self.x.tolist(), self.v.tolist(), self.goal.tolist())

    states = States()

    def seen(step: Any) -> None:
        states.last = step
        answers(step)

    return states, seen


def drain(balancer: Balancer, victim: ServerProcess, scene: str, points: np.ndarray, start: Sequence[float],
          goal: Sequence[float], *, rest_clients: int = 8, streams: int = 16, before_s: float = 5.0,
          after_s: float = 5.0, period_s: float = 0.02, rest_period_s: float = 0.0, retries: int = 5) -> DrainReport:
    """Load through ``balancer`` (``rest_clients`` threads calling esdf on ``points``, ``streams``
    Plan streams of a point robot from ``start`` to ``goal`` at one step per ``period_s``; a REST
    client waits ``rest_period_s`` between its calls, 0: none, as much load as it can make), SIGTERM
    ``victim`` after ``before_s``, go on for ``after_s`` more, and report (:class:`DrainReport`)."""
    from nerfgrad_client import Client, GrpcClient

    report = DrainReport(rest_clients, streams, period_s, rest_period_s)
    stop = threading.Event()
    lock = threading.Lock()
    t_start = time.perf_counter()

    def rest_loop() -> None:
        with Client(balancer.http_url, retries=retries, backoff=0.02, timeout=30) as client:
            while not stop.is_set():
                t0 = time.perf_counter()
                try:
                    client.esdf(scene, points)
                    ok, why = True, ""
                except Exception as e:  # noqa: BLE001 - whatever a planner would see fails the drill, counted
                    ok, why = False, f"unary: {type(e).__name__}: {e}"
                dt = time.perf_counter() - t0
                with lock:
                    report.unary_calls += 1
                    if ok:
                        report.count(time.perf_counter() - t_start, 0)
                    report.longest_unary_s = max(report.longest_unary_s, dt)
                    if not ok:
                        report.unary_failed += 1
                        report.errors.append(why)
                if rest_period_s:
                    time.sleep(rest_period_s)
            with lock:
                report.unary_retried_by_client += client.retry.retried

    def stream_loop(i: int) -> None:
        rng = np.random.default_rng(i)
        s = np.asarray(start, float) + rng.uniform(-0.02, 0.02, 3)
        last = [time.perf_counter()]
        gap = [0.0, 0.0]  # steady, across a reconnection
        steps, seen_reconnects = [0], [0]

        def answered(step: Any) -> None:
            now = time.perf_counter()
            across = step.reconnects != seen_reconnects[0]
            seen_reconnects[0] = step.reconnects
            if steps[0]:  # the first answer's wait is the stream's opening, not a gap
                gap[across] = max(gap[across], now - last[0])
            last[0] = now
            steps[0] += 1
            with lock:
                report.count(now - t_start, 1)
            time.sleep(period_s)

        states, seen = _point_robot(s, np.asarray(goal, float), period_s, stop, answered)
        reconnects, failed, why = 0, False, ""
        with GrpcClient(balancer.grpc_target, retries=retries, backoff=0.02) as client:
            try:
                for step in client.plan_stream(scene, states, goal, reconnect=True):
                    seen(step)
                    reconnects = step.reconnects
            except Exception as e:  # noqa: BLE001 - counted, as above
                failed, why = True, f"stream {i}: {type(e).__name__}: {e}"
        with lock:
            report.stream_steps += steps[0]
            report.reconnects += reconnects
            report.streams_reconnected += reconnects > 0
            report.longest_stream_gap_s = max(report.longest_stream_gap_s, *gap)
            report.longest_steady_gap_s = max(report.longest_steady_gap_s, gap[0])
            report.longest_reconnect_gap_s = max(report.longest_reconnect_gap_s, gap[1])
            if failed:
                report.streams_failed += 1
                report.errors.append(why)

    threads = [threading.Thread(target=rest_loop, name=f"rest-{i}") for i in range(rest_clients)]
    threads += [threading.Thread(target=stream_loop, args=(i,), name=f"plan-{i}") for i in range(streams)]
    for t in threads:
        t.start()
    time.sleep(before_s)
    t0 = time.perf_counter()
    report.drain_at_s = t0 - t_start
    report.victim_exit = victim.stop()
    report.victim_exit_s = time.perf_counter() - t0
    time.sleep(after_s)
    stop.set()
    for t in threads:
        t.join(timeout=60)
    report.retried_by_nginx = balancer.retried()
    return report


@dataclass
class SwapReport:
    """What :func:`swap` saw."""

    swaps: int = 0
    answers: int = 0
    failed: int = 0
    mixed: int = 0
    by_version: dict[str, int] = field(default_factory=dict)
    readyz_not_200: int = 0
    longest_swap_s: float = 0.0
    errors: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def reference(scenes_dir: Path, name: str, points: np.ndarray) -> tuple[str, np.ndarray]:
    """(version, distances) of the scene's files now, computed here by the engine (one thread, as
    the replicas the drills start)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        s = load_scene(scenes_dir, name)
        return s.version, Engine(s).esdf(torch.from_numpy(points)).numpy()
    finally:
        torch.set_num_threads(threads)


def swap(balancer: Balancer, replicas: Sequence[ServerProcess], scenes_dir: Path, name: str, points: np.ndarray,
         *, clients: int = 4, swaps: int = 4, logit_shift: float = 2.0, swap_timeout_s: float = 60.0) -> SwapReport:
    """Replace scene ``name`` in ``scenes_dir`` by another version ``swaps`` times (its weights
    with the logit offset shifted by ``logit_shift``, then back), each time waiting until every
    replica serves the new version, while ``clients`` threads (half REST, half gRPC) ask the
    balancer for the distances at ``points``; check every answer against its version's reference."""
    from nerfgrad_client import Client, GrpcClient

    original = scene_variant(scenes_dir, name, scenes_dir.parent / f".{scenes_dir.name}-a", logit_shift=0.0)
    shifted = scene_variant(scenes_dir, name, scenes_dir.parent / f".{scenes_dir.name}-b", logit_shift=logit_shift)
    versions = {p: reference(p.parent, name, points) for p in (original, shifted)}  # source -> (version, answers)
    refs = dict(versions.values())
    if len(refs) != 2:
        raise ValueError("the two versions have the same content: no swap to see")
    report = SwapReport()
    stop = threading.Event()
    lock = threading.Lock()

    def check(version: str, d: np.ndarray) -> None:
        ref = refs.get(version)
        with lock:
            report.answers += 1
            report.by_version[version] = report.by_version.get(version, 0) + 1
            if ref is None or d.shape != ref.shape or not np.allclose(d, ref, rtol=0, atol=1e-6):
                report.mixed += 1
                report.errors.append(f"version {version}: an answer that is not that version's")

    def client_loop(i: int) -> None:
        rest = i % 2 == 0
        client: Any = Client(balancer.http_url, retries=5, backoff=0.02) if rest else \
            GrpcClient(balancer.grpc_target, retries=5, backoff=0.02)
        with client:
            while not stop.is_set():
                try:
                    a = client.esdf_versioned(name, points)
                    check(a.scene_version, np.asarray(a.distance))
                except Exception as e:  # noqa: BLE001 - whatever a planner would see fails the drill, counted
                    with lock:
                        report.failed += 1
                        report.errors.append(f"{'REST' if rest else 'gRPC'}: {type(e).__name__}: {e}")

    def ready_loop() -> None:
        while not stop.is_set():
            for r in replicas:
                try:
                    with urllib.request.urlopen(f"{r.http_url}/readyz", timeout=5) as resp:
                        ok = resp.status == 200
                except OSError:
                    ok = False
                if not ok:
                    with lock:
                        report.readyz_not_200 += 1
            time.sleep(0.05)

    def served(r: ServerProcess) -> str:
        with urllib.request.urlopen(f"{r.http_url}/scenes/{name}", timeout=5) as resp:
            return json.loads(resp.read())["serving"]["version"]

    threads = [threading.Thread(target=client_loop, args=(i,)) for i in range(clients)]
    threads.append(threading.Thread(target=ready_loop))
    for t in threads:
        t.start()
    try:
        time.sleep(1.0)
        for k in range(swaps):
            source = shifted if k % 2 == 0 else original
            scene_variant(source.parent, name, scenes_dir, logit_shift=0.0)
            want = versions[source][0]  # the copy's content is the source's, so is its version
            t0 = time.perf_counter()
            while any(served(r) != want for r in replicas):
                if time.perf_counter() - t0 > swap_timeout_s:
                    raise TimeoutError(f"swap {k}: not every replica serves {want} after {swap_timeout_s:g} s")
                time.sleep(0.05)
            report.longest_swap_s = max(report.longest_swap_s, time.perf_counter() - t0)
            report.swaps += 1
            time.sleep(0.5)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=60)
    return report
