"""REST's connection layer (nerfgrad.api.http) over a real uvicorn on 127.0.0.1, with raw sockets
(an HTTP client library would neither trickle bytes nor send malformed requests): slow clients are
cut at their deadline with 408, a connection beyond the per-client cap gets 503 with Retry-After,
oversized heads 431, parser errors 400, all as problem+json; normal requests go on meanwhile.

The deadlines are set small (1 s) so that each case ends in a few seconds.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from conftest import SCENE

from nerfgrad.api.http import HttpConfig
from tools.testing import LiveServer, wait_until

pytestmark = pytest.mark.e2e

LIMITS = HttpConfig(header_timeout_s=1.0, body_timeout_s=1.0, max_header_bytes=4096, max_connections_per_client=6)
#: How late a deadline may fire on a loaded 2-core machine and still pass.
SLACK_S = 3.0


@pytest.fixture(scope="module")
def live(scenes_dir):
    with LiveServer(scenes_dir, http_config=LIMITS) as srv:
        yield srv


def _connect(live: LiveServer) -> socket.socket:
    host, port = live.http_url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def _read_until_closed(s: socket.socket, timeout: float = 10.0) -> bytes:
    """Everything the server writes on ``s`` until it closes the connection (the test fails with a
    timeout if it never does)."""
    s.settimeout(timeout)
    data = b""
    try:
        while chunk := s.recv(65536):
            data += chunk
    except ConnectionResetError:
        pass
    return data


def _problem(raw: bytes, status: int, fragment: str) -> dict:
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    assert lines[0].startswith(f"HTTP/1.1 {status} "), raw[:300]
    headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    assert headers["content-type"] == "application/problem+json" and headers["connection"] == "close"
    p = json.loads(body[:int(headers["content-length"])])
    assert p["status"] == status and p["type"] == "about:blank" and p["code"], p
    assert fragment in p["detail"], p["detail"]
    return {**p, "headers": headers}


def _healthy(live: LiveServer) -> None:
    r = httpx.post(f"{live.http_url}/scenes/{SCENE}/esdf", json={"points": [[0.0, 0.0, 0.5]]}, timeout=10)
    assert r.status_code == 200 and len(r.json()["distance"]) == 1


def test_a_silent_socket_is_closed_after_the_header_deadline(live: LiveServer) -> None:
    with _connect(live) as s:
        t0 = time.monotonic()
        raw = _read_until_closed(s)
        waited = time.monotonic() - t0
    _problem(raw, 408, "line and headers did not arrive within 1 s")
    assert 0.9 <= waited < 1.0 + SLACK_S


def test_slowloris_is_cut_while_normal_requests_go_on(live: LiveServer) -> None:
    """A head sent a byte every 0.1 s (it would take 8 s) is cut at 1 s; meanwhile normal requests
    on other connections are answered."""
    head = f"GET /scenes/{SCENE} HTTP/1.1\r\nHost: t\r\nX-Slow: {'a' * 40}\r\n\r\n".encode()
    out: dict[str, object] = {}

    def trickle() -> None:
        with _connect(live) as s:
            t0 = time.monotonic()
            try:
                for b in head:
                    s.send(bytes([b]))
                    time.sleep(0.1)
            except OSError:  # the server closed the connection under us: what we want
                pass
            out["raw"] = _read_until_closed(s)
            out["waited"] = time.monotonic() - t0

    t = threading.Thread(target=trickle)
    t.start()
    t0 = time.monotonic()
    while t.is_alive() and time.monotonic() - t0 < 0.8:
        _healthy(live)
    t.join(timeout=20)
    _problem(out["raw"], 408, "line and headers did not arrive within 1 s")  # type: ignore[arg-type]
    assert 0.9 <= out["waited"] < 1.0 + SLACK_S  # type: ignore[operator]


def test_a_slow_body_is_cut_at_the_body_deadline(live: LiveServer) -> None:
    body = json.dumps({"points": [[0.0, 0.0, 0.5]] * 5}).encode()
    with _connect(live) as s:
        s.sendall(f"POST /scenes/{SCENE}/esdf HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                  f"Content-Length: {len(body)}\r\n\r\n".encode())
        t0 = time.monotonic()
        try:
            for b in body:
                s.send(bytes([b]))
                time.sleep(0.1)
        except OSError:
            pass
        raw = _read_until_closed(s)
        waited = time.monotonic() - t0
    p = _problem(raw, 408, "body did not arrive within 1 s")
    assert p["instance"] == f"/scenes/{SCENE}/esdf"
    assert 0.9 <= waited < 1.0 + SLACK_S
    _healthy(live)


def test_a_keep_alive_connection_gets_a_deadline_per_request_not_per_connection(live: LiveServer) -> None:
    """Requests on one connection for longer than the header deadline, each head sent at once."""
    with httpx.Client(base_url=live.http_url, timeout=10) as c:
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 2.0:
            assert c.get("/healthz").status_code == 200
            n += 1
            time.sleep(0.3)
    assert n >= 5


def test_connections_beyond_the_per_client_cap_get_503_with_retry_after(live: LiveServer) -> None:
    def request(s: socket.socket) -> None:  # a keep-alive request: the connection stays open after it
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
        assert s.recv(65536).startswith(b"HTTP/1.1 200 ")

    held = [_connect(live) for _ in range(LIMITS.max_connections_per_client)]
    try:
        for s in held:
            request(s)
        with _connect(live) as extra:
            extra.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
            p = _problem(_read_until_closed(extra), 503, "too many connections from this client")
        assert p["code"] == "UNAVAILABLE" and p["headers"]["retry-after"] == "1"
        held.pop().close()

        def admitted() -> bool:
            with _connect(live) as again:
                again.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n")
                return _read_until_closed(again).startswith(b"HTTP/1.1 200 ")

        # the server counts the closed one off as soon as it sees the close
        wait_until(admitted, 5, "a new connection admitted once one of the cap's has closed")
    finally:
        for s in held:
            s.close()


def test_a_head_beyond_the_size_cap_is_431(live: LiveServer) -> None:
    with _connect(live) as s:
        try:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n" + b"X-Big: " + b"b" * 8000 + b"\r\n\r\n")
        except OSError:
            pass
        _problem(_read_until_closed(s), 431, "exceed 4096 bytes")


@pytest.mark.parametrize("head,fragment", [
    (b"GET /healthz HTTP/1.1\r\nHost: t\r\nX-A: a\x00b\r\n\r\n", "Invalid header value char"),
    (b"POST /healthz HTTP/1.1\r\nHost: t\r\nContent-Length: 3\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n",
     "Transfer-Encoding can't be present with Content-Length"),
    (b"POST /healthz HTTP/1.1\r\nHost: t\r\nContent-Length: -5\r\n\r\n", "Content-Length"),
    (b"NOT HTTP AT ALL\r\n\r\n", "malformed HTTP request"),
])
def test_parser_errors_are_problem_bodies(live: LiveServer, head: bytes, fragment: str) -> None:
    with _connect(live) as s:
        s.sendall(head)
        p = _problem(_read_until_closed(s), 400, fragment)
    assert p["code"] == "INVALID_ARGUMENT" and p["detail"].startswith("malformed HTTP request")


def test_garbage_after_a_request_is_answered_after_that_request(live: LiveServer) -> None:
    body = json.dumps({"points": [[0.0, 0.0, 0.5]]}).encode()
    with _connect(live) as s:
        s.sendall(f"POST /scenes/{SCENE}/esdf HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                  f"Content-Length: {len(body)}\r\n\r\n".encode() + body + b"x" * 100)
        raw = _read_until_closed(s)
    first, _, rest = raw.partition(b"HTTP/1.1 400 ")
    assert first.startswith(b"HTTP/1.1 200 ") and b'"distance"' in first
    _problem(b"HTTP/1.1 400 " + rest, 400, "malformed HTTP request")


def test_many_slow_clients_at_once_end_on_time_and_the_server_stays_ready(live: LiveServer) -> None:
    """As many silent sockets as the cap admits, all cut by the deadline; then normal service."""
    def silent() -> bytes:
        with _connect(live) as s:
            return _read_until_closed(s)

    with ThreadPoolExecutor(LIMITS.max_connections_per_client) as pool:
        raws = list(pool.map(lambda _: silent(), range(LIMITS.max_connections_per_client)))
    for raw in raws:
        _problem(raw, 408, "did not arrive within 1 s")
    assert httpx.get(live.http_url + "/readyz", timeout=10).status_code == 200
    _healthy(live)
