"""The ASGI middlewares: the body size limit (413 before anything is parsed) and the request
metrics (which count the 413s and the last resort's 500s too).
"""

from __future__ import annotations

import time
from typing import Callable

from nerfgrad.api import errors
from nerfgrad.api.rest.codec import CLIENT_CLOSED
from nerfgrad.serving import metrics

# --- ASGI middleware ---------------------------------------------------------------------------

def content_length(headers: list[tuple[bytes, bytes]]) -> bytes | None:
    """The declared Content-Length as its digits without leading zeros, None when there is none.

    RFC 9110 §8.6: the value is 1*DIGIT; repeated values (several fields, or a list in one) are
    acceptable only when they are all the same number. Anything else is malformed (ValueError):
    the body's framing is unknown, so that is the client's error (400), not a size (413). The
    digits stay bytes so that a 5000-digit value is compared, not converted (``int`` refuses
    more than 4300 digits).
    """
    values = [v.strip() for k, field in headers if k == b"content-length" for v in field.split(b",")]
    if not values:
        return None
    if not all(v.isdigit() for v in values):  # bytes.isdigit: ASCII 0-9 only; no sign, no space
        raise ValueError("is not a non-negative integer")
    digits = {v.lstrip(b"0") or b"0" for v in values}
    if len(digits) > 1:
        raise ValueError("states different lengths")
    return digits.pop()


class BodyLimit:
    """Read at most ``max_bytes`` of a request body, else answer 413 before the app parses anything.

    The body is buffered (bounded) and replayed to the app, which covers both a declared
    Content-Length and chunked uploads: the count is of the bytes that arrive, whatever the
    header claims. A malformed Content-Length is 400. (uvicorn's parser refuses one itself before
    the app sees it, answered as a problem by nerfgrad.api.http; this covers ASGI servers and test
    transports that pass it through.)
    """

    def __init__(self, app: Callable, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def _reject(self, scope: dict, send: Callable, status: int, detail: str) -> None:
        await errors.send_problem(send, status, errors.problem_body(status, detail, instance=scope.get("path")),
                                  [(b"connection", b"close")])

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = f"the limit of {self.max_bytes} bytes"
        try:
            declared = content_length(scope["headers"])
        except ValueError as e:
            shown = b", ".join(v for k, v in scope["headers"] if k == b"content-length")[:100]
            return await self._reject(scope, send, 400, f"Content-Length {shown.decode(errors='replace')!r} {e}")
        if declared is not None and (len(declared) > len(str(self.max_bytes)) or int(declared) > self.max_bytes):
            shown = declared.decode() if len(declared) <= 30 else f"{declared[:30].decode()}... ({len(declared)} digits)"
            return await self._reject(scope, send, 413, f"body of {shown} bytes exceeds {limit}")
        chunks, size = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            part = msg.get("body", b"")
            size += len(part)
            if size > self.max_bytes:
                return await self._reject(scope, send, 413, f"body exceeds {limit}")
            chunks.append(part)
            if not msg.get("more_body", False):
                break
        body, replayed = b"".join(chunks), False

        async def replay() -> dict:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class Observe:
    """Prometheus request count and latency per route template (never the raw path) and status."""

    def __init__(self, app: Callable) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        # unanswered: 500 when the app raised (the last resort answers it), CLIENT_CLOSED when it
        # returned (the client went away, or the connection layer cut a slow body)
        t0, status = time.perf_counter(), [CLIENT_CLOSED]

        async def send_status(msg: dict) -> None:
            if msg["type"] == "http.response.start":
                status[0] = msg["status"]
            await send(msg)

        try:
            await self.app(scope, receive, send_status)
        except Exception:
            if status[0] == CLIENT_CLOSED:
                status[0] = 500
            raise
        finally:
            endpoint = getattr(scope.get("route"), "path", "unmatched")
            metrics.REQUESTS.labels("rest", endpoint, str(status[0])).inc()
            metrics.LATENCY.labels("rest", endpoint).observe(time.perf_counter() - t0)

