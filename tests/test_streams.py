"""Plan streams' lifecycle (issue 17, items 5 and 9): the guide grid is built before the service is
ready; dropped and cancelled streams leave nothing behind, and 200 abandoned streams give their
memory back; SIGTERM under load ends every stream with the client library's UNAVAILABLE."""

from __future__ import annotations

import asyncio
import gc
import logging
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import grpc.aio
import numpy as np
import pytest
from conftest import SCENE
from nerfgrad_client import AsyncClient, AsyncGrpcClient, GrpcClient, NerfgradError, OverloadedError, TransportError
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc

from tools import drills
from nerfgrad.api.grpc import _Messages
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.motion.guide import FreeSpaceGrid, PathFollower
from nerfgrad.serving.motion import PlanStream, StreamGuide, Tick
from nerfgrad.scene import Scene
from tools.testing import LiveServer, serve_process

START, GOAL = [1.2, 1.2, 1.2], [-1.2, -1.2, 1.2]  # inside the spheres scene's box [-1.5, 1.5]^3


def test_guide_grids_are_built_before_the_service_is_ready(scene: Scene, monkeypatch: pytest.MonkeyPatch,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    """start() builds every scene's guide grid (and logs its cost), so the first guided Plan
    stream or rollout builds none: it used to wait 4.5 s on Lego, after /readyz said 200."""
    builds: list[str] = []
    real = FreeSpaceGrid.build

    def counted(*args, **kwargs) -> FreeSpaceGrid:
        builds.append(threading.current_thread().name)
        return real(*args, **kwargs)

    monkeypatch.setattr(FreeSpaceGrid, "build", staticmethod(counted))
    service = GeometryService([scene], BatchConfig(threads=1))

    async def run() -> None:
        assert not service.ready and not builds
        await service.start()
        try:
            assert service.ready and len(builds) == 1 and builds[0].startswith("nerfgrad-guide")
            answer = await service.motion.stream().step(Tick(position=START, goal=GOAL, scene=SCENE))  # guided
            assert answer.target != GOAL  # the target runs along the grid path, not at the goal
            await service.motion.rollout(SCENE, START, GOAL, max_steps=3)
            assert len(builds) == 1
        finally:
            await service.stop()

    with caplog.at_level(logging.INFO, logger="nerfgrad"):
        asyncio.run(run())
    assert re.search(rf"built the guide grid of scene {SCENE} version {scene.version} \(48\^3 nodes\) in \d+\.\d\d s", caplog.text), caplog.text


def test_a_goal_sent_again_with_every_state_is_planned_once(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    """A client that sends the goal in force with every state (the 3-tuple states of plan_stream)
    costs one guide path, not one per tick: a path takes tens of ms in the guide lane, and 16 such
    streams once ran at 1.5 steps/s each behind a balancer. A new goal is planned at once."""
    from nerfgrad.serving.motion import MotionService

    service = GeometryService([scene], BatchConfig(threads=1))
    plans: list[list[float]] = []
    real = MotionService.plan_path

    async def counted(self, scene_name, start, goal, obstacles=None):  # noqa: ANN001
        plans.append(list(goal))
        return await real(self, scene_name, start, goal, obstacles)

    monkeypatch.setattr(MotionService, "plan_path", counted)

    async def run() -> None:
        await service.start()
        try:
            stream = service.motion.stream()
            x = list(START)
            for i in range(6):
                a = await stream.step(Tick(position=x, goal=list(GOAL), scene=SCENE if i == 0 else None))
                x = [x[0] - 0.01, x[1], x[2]]
            assert plans == [GOAL] and a.seq == 5
            other = [-1.2, 1.2, -1.2]
            await stream.step(Tick(position=x, goal=other))
            await stream.step(Tick(position=x, goal=list(GOAL)))  # back to the first: planned again
            assert plans == [GOAL, other, GOAL]
        finally:
            await service.stop()

    asyncio.run(run())


# --- the client library: a stream the server has ended ------------------------------------------

class _EndsAtOnce(pb_grpc.GeometryServicer):
    """Answers a Plan stream's first state, then ends it with UNAVAILABLE at once, so that the
    client's next write races the end (what the drain used to do)."""

    async def Plan(self, requests, context):  # noqa: N802 - the proto's name
        async for _ in requests:
            yield pb.PlanResponse(seq=0)
            await context.abort(grpc.StatusCode.UNAVAILABLE, "draining")


@pytest.mark.e2e
def test_a_state_sent_to_an_ended_stream_is_unavailable() -> None:
    """Both clients report the server's UNAVAILABLE (a TransportError) for the state after the
    end, whether the write came right after the end (gRPC's own INTERNAL "Internal error from
    Core", the server's status lost) or later (the call ended before the write)."""

    async def run() -> list[BaseException | None]:
        server = grpc.aio.server()
        pb_grpc.add_GeometryServicer_to_server(_EndsAtOnce(), server)
        target = f"127.0.0.1:{server.add_insecure_port('127.0.0.1:0')}"
        await server.start()

        async def robot(c: AsyncGrpcClient, delay: float) -> BaseException | None:
            s = c.open_plan_stream(SCENE, GOAL)
            await s.step(START)
            await asyncio.sleep(delay)
            try:
                await s.step(START)
            except Exception as e:  # noqa: BLE001 - the test looks at what it is
                return e
            return None

        def blocking() -> BaseException | None:
            with GrpcClient(target) as c, c.open_plan_stream(SCENE, GOAL) as s:
                s.step(START)
                try:
                    s.step(START)
                except Exception as e:  # noqa: BLE001
                    return e
            return None

        try:
            async with AsyncGrpcClient(target) as c:
                ends = await asyncio.gather(*(robot(c, d) for d in [0.0] * 40 + [0.002] * 10 + [0.05] * 10))
            ends += await asyncio.gather(*(asyncio.to_thread(blocking) for _ in range(8)))
        finally:
            await server.stop(0)
        return list(ends)

    ends = asyncio.run(run())
    wrong = [repr(e) for e in ends if not (isinstance(e, TransportError) and e.status == "UNAVAILABLE")]
    assert not wrong, wrong


@pytest.mark.e2e
@pytest.mark.parametrize("twin", ["blocking", "asyncio"])
def test_plan_stream_reconnect_resumes_on_another_server_from_the_current_state(scenes_dir: Path, twin: str) -> None:
    """``plan_stream(..., reconnect=True)``: the server the stream is on drains; the stream ends
    with UNAVAILABLE, and the client reopens it (the channel's next address: what a balancer or a
    headless name gives) and resends the state that went unanswered, so every state is answered
    once, in order; ``reconnects`` counts the reopening. Without ``reconnect`` the same drain
    is the caller's TransportError."""
    n, drain_at = 30, 8
    with LiveServer(scenes_dir, http=False) as a, LiveServer(scenes_dir, http=False) as b:
        target = f"ipv4:{a.grpc_target},{b.grpc_target}"  # pick_first: a, then b once a is gone
        sent: list[list[float]] = []

        def states():
            for i in range(n):
                if i == drain_at:
                    threading.Thread(target=a.run, args=(a.grpc.stop(1.0),), daemon=True).start()
                    time.sleep(0.3)  # the drain is under way when the next state is sent
                x = [1.2 - 0.05 * i, 1.2, 1.2]
                sent.append(x)
                yield x, [0.0, 0.0, 0.0]

        if twin == "blocking":
            with GrpcClient(target, retries=5) as c:
                steps = list(c.plan_stream(SCENE, states(), GOAL, guide="none", reconnect=True))
        else:
            async def run() -> list:
                async with AsyncGrpcClient(target, retries=5) as c:
                    return [s async for s in c.plan_stream(SCENE, states(), GOAL, guide="none", reconnect=True)]

            steps = asyncio.run(run())
        assert len(steps) == len(sent) == n  # every state answered once
        assert steps[-1].reconnects == 1 and steps[drain_at - 1].reconnects == 0
        assert [s.seq for s in steps[:drain_at]] == list(range(drain_at))
        assert steps[-1].seq == n - 1 - drain_at  # the new stream numbers from 0 at the resent state
        assert all(np.isfinite(s.acceleration).all() for s in steps)
        with GrpcClient(b.grpc_target) as c, pytest.raises(TransportError):
            list(c.plan_stream(SCENE, _drained_after(b, 3), GOAL, guide="none"))


def _drained_after(srv: LiveServer, k: int):
    """States of a robot at rest whose server drains after ``k`` of them."""
    for i in range(k + 5):
        if i == k:
            threading.Thread(target=srv.run, args=(srv.grpc.stop(1.0),), daemon=True).start()
            time.sleep(0.3)
        yield [0.5, 0.5, 0.5], [0.0, 0.0, 0.0]


# --- dropped, cancelled and abandoned streams --------------------------------------------------

def _alive() -> dict[str, int]:
    gc.collect()
    kinds = (PlanStream, StreamGuide, PathFollower, _Messages)
    counts = {k.__name__: 0 for k in kinds}
    for o in gc.get_objects():
        if type(o) in kinds:  # not isinstance: that would touch every lazy module attribute
            counts[type(o).__name__] += 1
    return counts


@pytest.mark.e2e
@pytest.mark.slow
def test_dropped_and_cancelled_plan_streams_leave_nothing_behind(scenes_dir: Path) -> None:
    """Guided streams, idle, cancelled by their client, or with a tick in flight (its path being
    planned) when the channel closes under them: once they end, no stream state, guide, path
    follower or pending read is left, and no batcher request is pending."""
    rng = np.random.default_rng(1)
    with LiveServer(scenes_dir, http=False) as srv:
        async def drop() -> None:
            c = AsyncGrpcClient(srv.grpc_target)
            streams = [c.open_plan_stream(SCENE, rng.uniform(-1.4, 1.4, 3).tolist()) for _ in range(60)]
            await asyncio.gather(*(s.step(rng.uniform(-1.4, 1.4, 3).tolist()) for s in streams[:40]))
            in_flight = [asyncio.ensure_future(s.step(rng.uniform(-1.4, 1.4, 3).tolist())) for s in streams[40:]]
            await asyncio.sleep(0.05)
            for s in streams[:10]:
                s.cancel()
            await c.close()  # the rest: the channel goes under them
            await asyncio.gather(*in_flight, return_exceptions=True)

        asyncio.run(drop())
        end = time.monotonic() + 30
        motion = srv.service.motion
        # a path being planned when its stream ended is finished in the lane, then dropped: wait for
        # the lane too (planning_paths is read before _alive(), so a follower it has just handed on
        # is still counted there)
        while (srv.grpc.servicer.open_streams or motion.planning_paths or any(_alive().values())) \
                and time.monotonic() < end:
            time.sleep(0.1)
        assert srv.grpc.servicer.open_streams == 0 and motion.planning_paths == 0
        assert _alive() == {"PlanStream": 0, "StreamGuide": 0, "PathFollower": 0, "_Messages": 0}
        assert srv.service.stats()[SCENE]["pending"] == 0


#: A client that opens N Plan streams (one in four guided: a guide path costs ~90 ms of the guide
#: lane here), sends two states on each, says "ready" and waits to be killed.
_ABANDONER = """
import asyncio, sys
import numpy as np
from nerfgrad_client import AsyncGrpcClient

async def main(target, n):
    rng = np.random.default_rng(int(sys.argv[3]))
    c = AsyncGrpcClient(target)
    streams = [c.open_plan_stream("spheres", rng.uniform(-1.4, 1.4, 3).tolist(), guide="none" if i % 4 else "grid")
               for i in range(n)]
    for _ in range(2):
        await asyncio.gather(*(s.step(rng.uniform(-1.4, 1.4, 3).tolist()) for s in streams))
    print("ready", flush=True)
    await asyncio.sleep(600)

asyncio.run(main(sys.argv[1], int(sys.argv[2])))
"""


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def _plan_streams_ended(http_url: str) -> float:
    """How many Plan calls the server has finished, whatever their status (its /metrics)."""
    return drills.requests_served(http_url, "grpc", "Plan")


@pytest.mark.e2e
@pytest.mark.slow
def test_abandoned_plan_streams_give_their_memory_back(scenes_dir: Path) -> None:
    """200 Plan streams (50 guided) whose client is killed (SIGKILL: no cancel, no close): the server
    ends them all and its RSS comes back within 10% of where it was. A first round warms the
    server up (allocator arenas of the guide and gRPC threads, the largest batch shapes), so
    what is measured is what a stream keeps, not what the process grows once."""
    n = 200
    with serve_process(scenes_dir, ["--threads", "1"], capture=True) as srv:
        pid = srv.proc.pid
        rss: list[float] = []
        for round_ in range(2):
            client = subprocess.Popen([sys.executable, "-c", _ABANDONER, srv.grpc_target, str(n), str(round_)],
                                      stdout=subprocess.PIPE, text=True)
            watchdog = threading.Timer(120, client.kill)
            watchdog.start()
            try:
                assert client.stdout is not None and client.stdout.readline().strip() == "ready", srv.output()
            finally:
                watchdog.cancel()
                client.kill()
                client.wait()
            end = time.monotonic() + 60
            while _plan_streams_ended(srv.http_url) < n * (round_ + 1) and time.monotonic() < end:
                time.sleep(0.1)
            assert _plan_streams_ended(srv.http_url) == n * (round_ + 1), srv.output()
            time.sleep(0.5)
            rss.append(_rss_mib(pid))
        before, after = rss
        assert after <= 1.10 * before, f"RSS {before:.0f} MiB after the warm-up round, {after:.0f} MiB after 200 more"


# --- SIGTERM under load ------------------------------------------------------------------------

async def _sigterm_under_load(srv, streams: int, rest: int) -> tuple[int, float, list, list]:
    """``streams`` Plan streams (half of them ticking at 100 Hz, half as fast as they are answered)
    and ``rest`` REST clients, all running when SIGTERM comes; returns (exit status, seconds
    from SIGTERM to exit, how each stream ended, how each REST client ended)."""
    running = asyncio.Semaphore(0)

    async def robot(c: AsyncGrpcClient, i: int) -> BaseException | None:
        period = 0.01 if i % 2 else 0.0

        async def states():
            x = np.array(START) + 0.01 * i
            while True:
                yield x, np.zeros(3)
                await asyncio.sleep(period)

        answered = 0
        try:
            async for _ in c.plan_stream(SCENE, states(), GOAL):
                answered += 1
                if answered == 1:
                    running.release()
        except NerfgradError as e:
            return e
        return None

    async def rest_client(c: AsyncClient) -> BaseException | None:
        points = np.random.default_rng(0).uniform(-1.4, 1.4, (16, 3))
        done = 0
        try:
            while True:
                await c.esdf(SCENE, points)
                done += 1
                if done == 1:
                    running.release()
        except NerfgradError as e:
            return e

    grpc_clients = [AsyncGrpcClient(srv.grpc_target, retries=0) for _ in range(4)]
    rest_clients = [AsyncClient(srv.http_url, retries=0) for _ in range(rest)]
    tasks = [asyncio.ensure_future(robot(grpc_clients[i % 4], i)) for i in range(streams)]
    tasks += [asyncio.ensure_future(rest_client(c)) for c in rest_clients]
    try:
        for _ in range(streams + rest):
            await asyncio.wait_for(running.acquire(), 60)
        await asyncio.sleep(0.3)
        t0 = time.monotonic()
        rc = await asyncio.to_thread(srv.stop)
        took = time.monotonic() - t0
        ends = await asyncio.wait_for(asyncio.gather(*tasks), 30)
    finally:
        for t in tasks:
            t.cancel()
        for g in grpc_clients:
            await g.close()
        for r in rest_clients:
            await r.aclose()
    return rc, took, ends[:streams], ends[streams:]


@pytest.mark.e2e
@pytest.mark.slow
def test_sigterm_ends_every_plan_stream_unavailable(scenes_dir: Path) -> None:
    """SIGTERM to `nerfgrad serve` under 32 Plan streams (the client library's plan_stream) and
    16 REST clients: every stream ends with the client library's UNAVAILABLE (a TransportError:
    reconnect elsewhere), none with INTERNAL, nothing hangs, and the process exits 0 within the
    grace. It used to end 4-5 of 32 streams INTERNAL, the client's next write racing the end."""
    grace = 5.0
    with serve_process(scenes_dir, ["--threads", "1", "--shutdown-grace-s", str(grace)], capture=True) as srv:
        rc, took, streams, rest = asyncio.run(_sigterm_under_load(srv, 32, 16))
        log = srv.output()
    assert rc == 0 and took < grace, (rc, took, log)
    wrong = [repr(e) for e in streams if not (isinstance(e, TransportError) and e.status == "UNAVAILABLE")]
    assert not wrong, wrong
    assert all("shutting down" in str(e) for e in streams), [str(e) for e in streams]  # the drain's own answer
    assert all(isinstance(e, (TransportError, OverloadedError)) for e in rest), [repr(e) for e in rest]


# --- a client that vanishes without closing TCP ---------------------------------------------------

class _BlackHole:
    """A loopback TCP relay that, once frozen, stops forwarding either way but keeps both sockets
    open: what a server sees of a client whose host lost power or whose network partitioned."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.frozen = threading.Event()
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True, name="black-hole")

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while not self.frozen.is_set():
            try:
                data = await asyncio.wait_for(reader.read(65536), 0.05)
            except asyncio.TimeoutError:
                continue
            if not data or self.frozen.is_set():
                break
            writer.write(data)
            await writer.drain()
        await asyncio.sleep(3600)  # frozen: hold the socket open, read and send nothing

    async def _relay(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        up_r, up_w = await asyncio.open_connection("127.0.0.1", self.target_port)
        await asyncio.gather(self._pipe(reader, up_w), self._pipe(up_r, writer), return_exceptions=True)

    def start(self) -> int:
        self._thread.start()
        server = asyncio.run_coroutine_threadsafe(asyncio.start_server(self._relay, "127.0.0.1", 0), self.loop).result(10)
        return server.sockets[0].getsockname()[1]

    def close(self) -> None:
        async def cancel_all() -> None:  # end the relays and wait for them, so none is left pending
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        asyncio.run_coroutine_threadsafe(cancel_all(), self.loop).result(5)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5)


@pytest.mark.e2e
@pytest.mark.slow
def test_a_vanished_clients_plan_stream_ends_by_keepalive(scenes_dir: Path) -> None:
    """A Plan stream whose client goes silent without closing TCP ends once the server's keepalive
    ping goes unanswered (--grpc-keepalive-s 1, --grpc-keepalive-timeout-s 1 here), instead of
    holding its state until gRPC's default 2-hour keepalive."""
    with serve_process(scenes_dir, ["--threads", "1", "--grpc-keepalive-s", "1", "--grpc-keepalive-timeout-s", "1"],
                       capture=True) as srv:
        hole = _BlackHole(int(srv.grpc_target.rsplit(":", 1)[1]))
        client = GrpcClient(f"127.0.0.1:{hole.start()}")
        try:
            stream = client.open_plan_stream(SCENE, GOAL, guide="none")
            stream.step(START)  # answered through the relay: the stream is open on the server
            assert _plan_streams_ended(srv.http_url) == 0
            hole.frozen.set()
            end = time.monotonic() + 30
            while _plan_streams_ended(srv.http_url) < 1 and time.monotonic() < end:
                time.sleep(0.2)
            assert _plan_streams_ended(srv.http_url) == 1, srv.output()
        finally:
            hole.close()
            client.close()
