"""The edge of the wire: a refusal the client can read, silent gRPC connections cut, a stop that
waits for calls and not for connections (issue 43's findings, each reproduced here first).

Live servers on loopback (tools.testing.LiveServer: the real uvicorn with nerfgrad.api.http's
connection layer, and the real grpc.aio server), bounded in count and time.
"""

from __future__ import annotations

import http.client
import json
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from conftest import SCENE
from nerfgrad.api.grpc import GrpcConfig
from nerfgrad.api.http import HttpConfig
from nerfgrad.serving.batching import BatchConfig
from nerfgrad.validation import Limits
from nerfgrad_client.proto import geometry_pb2 as pb
from nerfgrad_client.proto import geometry_pb2_grpc as pb_grpc
from nerfgrad_client.wire import WireError, encode_f32, vec3

from tools.testing import HOST, LiveServer

pytestmark = [pytest.mark.e2e]

TRIES = 50
MiB = 1 << 20


@pytest.fixture(scope="module")
def live(scenes_dir):
    with LiveServer(scenes_dir, batch=BatchConfig(threads=1, max_wait_us=0),
                    limits=Limits(max_body_bytes=1 * MiB)) as srv:
        yield srv


# --- 1. a 413 the client reads ------------------------------------------------------------------

def _slowly(total: int, chunk: int = 64 * 1024, pause_s: float = 0.002):
    """A body sent a chunk at a time with a pause between (chunked transfer: no Content-Length,
    so the server counts bytes as they come and refuses in the middle of the body)."""
    sent = 0
    while sent < total:
        n = min(chunk, total - sent)
        yield b"0" * n
        sent += n
        time.sleep(pause_s)


def _posts(live: LiveServer, make_body, tries: int) -> list[str]:
    """What ``tries`` fresh clients get for an oversized body: 'ok' for a readable 413 problem
    body, else the error. The client is the standard library's: it writes its whole body before it
    reads, as most HTTP/1.1 clients do, so a server that closes with the body unread resets it
    mid-write (BrokenPipeError, ConnectionResetError: 20 of 20 before the lingering close)."""
    host, port = live.http_url.split("//", 1)[1].rsplit(":", 1)
    out = []
    for _ in range(tries):
        conn = http.client.HTTPConnection(host, int(port), timeout=30)
        try:
            conn.request("POST", f"/scenes/{SCENE}/esdf", body=make_body(), headers={"Content-Type": "application/json"})
            r = conn.getresponse()
            p = json.loads(r.read())
            out.append("ok" if r.status == 413 and p["status"] == 413 and "exceeds" in p["detail"]
                       else f"{r.status}: {p}")
        except OSError as e:
            out.append(f"{type(e).__name__}: {e}")
        finally:
            conn.close()
    return out


def test_a_large_body_sent_fast_gets_its_413_not_a_reset(live: LiveServer) -> None:
    """20 times the limit, declared by Content-Length: refused from the headers, before a byte of
    the body is read; the client, still writing, must then read the answer."""
    body = b"0" * (20 * MiB)
    got = _posts(live, lambda: body, TRIES)
    assert got == ["ok"] * TRIES, [g for g in got if g != "ok"][:5]


def test_a_large_body_sent_slowly_gets_its_413_not_a_reset(live: LiveServer) -> None:
    got = _posts(live, lambda: _slowly(2 * MiB), TRIES)
    assert got == ["ok"] * TRIES, [g for g in got if g != "ok"][:5]


def test_the_lingering_read_is_bounded_in_bytes(scenes_dir) -> None:
    """A client that sends forever after its refusal is cut once close_linger_bytes are read,
    well before the linger time (60 s here): a refusal never becomes an unbounded read."""
    cfg = HttpConfig(close_linger_s=60.0, close_linger_bytes=4 * MiB)
    with LiveServer(scenes_dir, limits=Limits(max_body_bytes=1 * MiB), http_config=cfg) as srv:
        port = int(srv.http_url.rsplit(":", 1)[1])
        s = socket.create_connection((HOST, port), timeout=30)
        s.sendall(f"POST /scenes/{SCENE}/esdf HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                  f"Content-Length: {1 << 40}\r\n\r\n".encode())
        sent, cut = 0, False
        chunk = b"0" * (256 * 1024)
        while sent < 256 * MiB:  # 64 times the bound
            try:
                s.sendall(chunk)
            except OSError:  # reset or broken pipe: the server closed
                cut = True
                break
            sent += len(chunk)
        s.close()
        assert cut, f"the server read {sent} bytes past a 4 MiB linger bound without closing"
        assert sent < 64 * MiB


# --- 4. silent gRPC connections ---------------------------------------------------------------------

def _closed_within(sock: socket.socket, seconds: float) -> bool:
    """Whether the peer closes ``sock`` (EOF or reset) within ``seconds``; what it sends first (the
    server's HTTP/2 SETTINGS) is read and dropped."""
    sock.settimeout(0.2)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            if sock.recv(4096) == b"":
                return True
        except socket.timeout:
            continue
        except OSError:
            return True
    return False


def test_a_silent_grpc_connection_is_cut_at_the_handshake_deadline(scenes_dir) -> None:
    """A TCP connection that never sends the HTTP/2 preface used to stay open (40 s and more)."""
    with LiveServer(scenes_dir, http=False, grpc_config=GrpcConfig(port=0, handshake_timeout_s=0.5)) as srv:
        port = int(srv.grpc_target.rsplit(":", 1)[1])
        with socket.create_connection((HOST, port)) as silent:
            assert _closed_within(silent, 30.0)
        # a real client is unaffected: it completes its handshake at once
        with grpc.insecure_channel(srv.grpc_target) as ch:
            scenes = pb_grpc.GeometryStub(ch).ListScenes(pb.ListScenesRequest(), timeout=30)
            assert SCENE in [s.name for s in scenes.scenes]


def test_the_handshake_deadline_defaults_to_restss_header_deadline() -> None:
    from nerfgrad.api.grpc_base import server_options

    assert GrpcConfig().handshake_timeout_s == HttpConfig().header_timeout_s == 10.0
    assert ("grpc.server_handshake_timeout_ms", 10_000) in server_options(GrpcConfig())


def test_a_stop_beside_a_silent_connection_does_not_wait_out_the_grace(scenes_dir) -> None:
    """One silent connection stretched a SIGTERM from 0.3 s to the whole grace: core's stop waits
    for connections, not calls. Here the handshake deadline and the grace are both 600 s, so only
    the stop's own rule can end it: with no call in progress it ends at once (a stop that waits
    out its grace fails the 60 s the test gives it)."""
    cfg = GrpcConfig(port=0, handshake_timeout_s=600.0)
    with LiveServer(scenes_dir, http=False, grpc_config=cfg) as srv:
        port = int(srv.grpc_target.rsplit(":", 1)[1])
        with socket.create_connection((HOST, port)) as silent:
            time.sleep(0.2)  # accepted and handshaking on the server
            srv.run(srv.grpc.stop(600.0), timeout=60)
            assert _closed_within(silent, 30.0)


def test_a_stop_still_lets_a_call_in_progress_finish(scenes_dir) -> None:
    """The other half of the rule: a rollout in flight when the stop begins completes, with its
    summary (OK), not cancelled, although a silent connection sits beside it."""
    with LiveServer(scenes_dir, http=False) as srv:
        port = int(srv.grpc_target.rsplit(":", 1)[1])
        silent = socket.create_connection((HOST, port))
        ch = grpc.insecure_channel(srv.grpc_target)
        stub = pb_grpc.GeometryStub(ch)
        req = pb.RolloutRequest(scene=SCENE, start=vec3([0.9, 0.9, 0.9]), goal=vec3([-0.9, -0.9, -0.9]),
                                max_steps=3000, tolerance=1e-9)
        with ThreadPoolExecutor(1) as pool:
            started = time.monotonic()
            rollout = pool.submit(lambda: list(stub.Rollout(req, timeout=300)))
            while srv.grpc.servicer.calls.count == 0 and time.monotonic() - started < 30:
                time.sleep(0.005)
            assert srv.grpc.servicer.calls.count == 1, "the rollout never started"
            srv.run(srv.grpc.stop(600.0), timeout=630)
            msgs = rollout.result(timeout=60)
        assert msgs[-1].HasField("summary") and msgs[-1].summary.steps > 0
        ch.close()
        silent.close()


# --- the offending field, on both protocols ------------------------------------------------------

def test_a_refusal_names_its_field_on_both_protocols_and_in_both_clients(live: LiveServer) -> None:
    """REST's problem body names the field it refused; gRPC says it in a ``field`` trailer
    (nerfgrad_client.wire.FIELD_KEY), and both clients' errors carry it as ``.field``."""
    from nerfgrad_client import Client, GrpcClient, InvalidArgumentError
    from nerfgrad_client.wire import FIELD_KEY

    with grpc.insecure_channel(live.grpc_target) as ch:
        bad = pb.OccupancyRequest(scene=SCENE, points=encode_f32([[0.0, 0.0, 0.0]], 3), radius=float("nan"))
        with pytest.raises(grpc.RpcError) as e:
            pb_grpc.GeometryStub(ch).Occupancy(bad, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(e.value.trailing_metadata())[FIELD_KEY] == "radius"
    for client in (GrpcClient(live.grpc_target), Client(live.http_url)):
        with client, pytest.raises(InvalidArgumentError) as err:
            client.occupancy(SCENE, [[0.0, 0.0, 0.0]], radius=float("nan"))
        assert err.value.field == "radius", (type(client).__name__, err.value)


# --- 5. keep-alive connections across a SIGTERM ----------------------------------------------------

@pytest.mark.slow  # a `nerfgrad serve` process
def test_keep_alive_clients_get_an_answer_with_connection_close_across_a_sigterm(scenes_dir) -> None:
    """Keep-alive clients that pause 50 ms between requests (their connections are idle nearly
    all the time) across a SIGTERM: each connection ends with an answer that says
    ``Connection: close``, never with a request sent into a connection the server closed (which
    gave ReadError for 9-12 of 16 clients before the last call at shutdown)."""
    import signal
    import threading

    from tools.testing import serve_process

    clients = 8
    with serve_process(scenes_dir, ["--threads", "1", "--shutdown-grace-s", "10"]) as srv:
        ends: list[str] = [""] * clients
        answered = [0] * clients
        started = threading.Barrier(clients + 1)

        def client(i: int) -> None:
            conn = http.client.HTTPConnection(HOST, srv.port, timeout=30)
            body = json.dumps({"points": [[0.0, 0.0, 0.5]]})
            try:
                while True:
                    conn.request("POST", f"/scenes/{SCENE}/esdf", body=body, headers={"Content-Type": "application/json"})
                    r = conn.getresponse()
                    r.read()
                    answered[i] += 1
                    if answered[i] == 2:
                        started.wait(timeout=60)
                    if r.getheader("connection", "").lower() == "close":
                        ends[i] = f"closed after an answer ({r.status})"
                        return
                    time.sleep(0.05)
            except OSError as e:
                ends[i] = f"{type(e).__name__} after {answered[i]} answers: {e}"
            finally:
                conn.close()

        threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
        for t in threads:
            t.start()
        started.wait(timeout=60)  # every client has a kept-alive connection with answers on it
        srv.proc.send_signal(signal.SIGTERM)
        for t in threads:
            t.join(timeout=60)
        assert srv.proc.wait(timeout=60) == 0
    assert ends == ["closed after an answer (200)"] * clients, ends


class _ClosesAKeptConnection:
    """A loopback HTTP/1.1 server that answers a connection's first request with a keep-alive
    esdf answer and then closes that connection when its next request arrives, unanswered, as a
    server shutting down (or timing out an idle connection) does at the wrong moment. Every
    connection after the first is answered normally. ``requests`` counts requests answered."""

    BODY = b'{"distance":[0.5]}'
    ANSWER = b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: %d\r\n\r\n%s" % (len(BODY), BODY)

    def __init__(self) -> None:
        import threading

        self.sock = socket.create_server((HOST, 0))
        self.port = self.sock.getsockname()[1]
        self.requests, self.connections = 0, 0
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _read_request(self, c: socket.socket) -> bool:
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = c.recv(65536)
            if not chunk:
                return False
            data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        length = next((int(v) for k, _, v in (ln.partition(b":") for ln in head.split(b"\r\n"))
                       if k.strip().lower() == b"content-length"), 0)
        while len(body) < length:
            body += c.recv(65536)
        return True

    def _serve(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            first = self.connections == 1
            with c:
                while self._read_request(c):
                    if first and self.requests >= 1:
                        break  # the kept connection's second request: closed, unanswered
                    c.sendall(self.ANSWER)
                    self.requests += 1

    def close(self) -> None:
        self.sock.close()


def test_both_http_clients_resend_a_query_once_on_a_connection_closed_before_its_answer() -> None:
    """With retries=0: the retry policy allows nothing, yet a pure query sent into a kept-alive
    connection that the server closed before answering is sent once more, on a new connection."""
    from nerfgrad_client import AsyncClient, Client

    srv = _ClosesAKeptConnection()
    try:
        with Client(f"http://{HOST}:{srv.port}", retries=0) as c:
            assert c.esdf(SCENE, [[0.0, 0.0, 0.0]]).tolist() == [0.5]  # opens the kept connection
            assert c.esdf(SCENE, [[0.0, 0.0, 0.0]]).tolist() == [0.5]  # closed under it: resent
        assert (srv.requests, srv.connections) == (2, 2)
    finally:
        srv.close()

    async def twin() -> None:
        async with AsyncClient(f"http://{HOST}:{asrv.port}", retries=0) as c:
            assert (await c.esdf(SCENE, [[0.0, 0.0, 0.0]])).tolist() == [0.5]
            assert (await c.esdf(SCENE, [[0.0, 0.0, 0.0]])).tolist() == [0.5]

    import asyncio

    asrv = _ClosesAKeptConnection()
    try:
        asyncio.run(twin())
        assert (asrv.requests, asrv.connections) == (2, 2)
    finally:
        asrv.close()


@pytest.mark.slow  # two `nerfgrad serve` processes and nginx
def test_clients_without_retries_see_no_connection_error_across_a_replicas_sigterm_behind_nginx(scenes_dir) -> None:
    """16 keep-alive clients (both HTTP clients, retries=0: the retry policy can hide nothing)
    through nginx while one of two replicas is stopped with SIGTERM: none sees an error."""
    import asyncio
    import threading

    from nerfgrad_client import AsyncClient, Client

    from tools.testing import cluster, find_nginx

    if find_nginx() is None:
        pytest.skip("nginx is not installed (Debian: apt-get install nginx; .ci/run installs it)")
    errors: list[str] = []
    calls = [0]
    stop = threading.Event()
    with cluster(scenes_dir, replicas=2, grace_s=5) as (replicas, lb):

        def sync_client() -> None:
            with Client(lb.http_url, retries=0, timeout=30) as c:
                while not stop.is_set():
                    try:
                        c.esdf(SCENE, [[0.0, 0.0, 0.5]])
                        calls[0] += 1
                    except Exception as e:  # noqa: BLE001 - whatever a planner would see fails the test
                        errors.append(f"{type(e).__name__}: {e}")
                    time.sleep(0.01)

        async def async_clients(n: int) -> None:
            async def one() -> None:
                async with AsyncClient(lb.http_url, retries=0, timeout=30) as c:
                    while not stop.is_set():
                        try:
                            await c.esdf(SCENE, [[0.0, 0.0, 0.5]])
                            calls[0] += 1
                        except Exception as e:  # noqa: BLE001
                            errors.append(f"async {type(e).__name__}: {e}")
                        await asyncio.sleep(0.01)

            await asyncio.gather(*(one() for _ in range(n)))

        threads = [threading.Thread(target=sync_client) for _ in range(8)]
        threads.append(threading.Thread(target=lambda: asyncio.run(async_clients(8))))
        for t in threads:
            t.start()
        time.sleep(2.0)
        assert replicas[1].stop() == 0  # SIGTERM, drained, exit 0
        time.sleep(2.0)
        stop.set()
        for t in threads:
            t.join(timeout=60)
    assert calls[0] > 100
    assert errors == [], errors[:5]


def test_vec3_short_paths_write_the_same_message() -> None:
    """A tick's flat triples skip numpy; every other form takes the general path, same fields."""
    for v in (np.float32([0.1, -0.2, 1e-30]), np.float64([1 / 3, 2.0, -4.5]), [0.1, 0.2, 0.3], (1.5, -2.5, 3.0),
              [1, 2, 3], [[1.0, 2.0, 3.0]], np.float32([[0.5], [0.25], [0.125]]), np.int64([1, 2, 3])):
        general = np.asarray(v, dtype=np.float64).reshape(-1)
        m = vec3(v)
        assert (m.x, m.y, m.z) == tuple(float(c) for c in general)
    for bad in ([1.0, 2.0], np.zeros(4), [[1.0, 2.0, 3.0, 4.0]]):
        with pytest.raises(WireError, match="expected 3 numbers"):
            vec3(bad)

