"""A minimal HTTP/1.1 client over asyncio streams, for load generation: pre-encoded requests on
keep-alive connections, no HTTP library, so that the client costs the server's cores as little
as possible. Enough for nerfgrad's JSON and binary answers (Content-Length bodies), no more."""

from __future__ import annotations

import asyncio

from bench.harness import closed_loop
from tools.testing import HOST

Connection = tuple[asyncio.StreamReader, asyncio.StreamWriter]


def request(method: str, path: str, body: bytes = b"", headers: dict[str, str] | None = None) -> bytes:
    """One request, encoded once and sent as often as wanted."""
    head = [f"{method} {path} HTTP/1.1", f"Host: {HOST}", f"Content-Length: {len(body)}"]
    head += [f"{k}: {v}" for k, v in (headers or {}).items()]
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


async def roundtrip(conn: Connection, req: bytes) -> tuple[int, dict[str, str], bytes]:
    """Send ``req`` on ``conn`` and read the answer: (status, lower-cased headers, body)."""
    reader, writer = conn
    writer.write(req)
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
    body = await reader.readexactly(int(headers.get("content-length", 0)))
    return status, headers, body


async def connect(port: int) -> Connection:
    return await asyncio.open_connection(HOST, port)


async def once(port: int, req: bytes) -> tuple[int, dict[str, str], bytes]:
    """One request on a fresh connection."""
    conn = await connect(port)
    try:
        return await roundtrip(conn, req)
    finally:
        conn[1].close()


async def load(port: int, req: bytes, clients: int, seconds: float, warmup: float = 1.0) -> dict:
    """``clients`` keep-alive connections, each sending ``req`` back to back (harness.closed_loop:
    ``warmup`` seconds unmeasured, then ``seconds`` measured); an answer other than 200 is an error."""
    conns = [await connect(port) for _ in range(clients)]
    try:
        return await closed_loop(lambda i: roundtrip(conns[i], req), clients, seconds, warmup,
                                 ok=lambda r: r[0] == 200)
    finally:
        for _, writer in conns:
            writer.close()
