"""RFC 9457 problem details for every REST error.

The status comes from the error class (:mod:`nerfgrad.validation` gives each one its HTTP status
and gRPC code), so this module only renders. Every error, including FastAPI's own decoding
errors, unknown routes and unexpected failures, leaves as ``application/problem+json`` with
``type``, ``title``, ``status``, ``detail``, ``instance`` and the protocol-neutral ``code``.

The last resort (:class:`LastResort`, the outermost middleware) turns any exception that nothing
else handled into a 500 problem carrying a ``request_id`` (also the ``X-Request-Id`` header), and
logs it once, traceback and that id together, so that a caller's report finds its log line. A
500 is a defect, never an answer to bad input. (Starlette's own handler for ``Exception`` would
re-raise after answering, and uvicorn would log the traceback a second time.)
"""

from __future__ import annotations

import json
import logging
import uuid
from http import HTTPStatus
from typing import Any, Awaitable, Callable, Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from nerfgrad.validation import Overloaded, ServiceError

PROBLEM_JSON = "application/problem+json"
log = logging.getLogger("nerfgrad")

_CODES = {400: "INVALID_ARGUMENT", 404: "NOT_FOUND", 405: "UNIMPLEMENTED", 406: "INVALID_ARGUMENT",
          408: "DEADLINE_EXCEEDED", 413: "RESOURCE_EXHAUSTED", 415: "INVALID_ARGUMENT", 422: "INVALID_ARGUMENT",
          431: "RESOURCE_EXHAUSTED", 503: "UNAVAILABLE"}
REQUEST_ID_HEADER = "X-Request-Id"


def new_request_id() -> str:
    """An id for one failed request, shown to its caller and written to the log line (both protocols)."""
    return uuid.uuid4().hex


def problem_body(status: int, detail: str, *, instance: str | None = None, code: str | None = None,
                 title: str | None = None, field: str | None = None, errors: list[dict[str, Any]] | None = None,
                 request_id: str | None = None) -> bytes:
    body: dict[str, Any] = {"type": "about:blank", "title": title or HTTPStatus(status).phrase, "status": status,
                            "detail": detail, "instance": instance, "code": code or _CODES.get(status, "INTERNAL")}
    if field is not None:
        body["field"] = field
    if errors:
        body["errors"] = errors
    if request_id is not None:
        body["request_id"] = request_id
    return json.dumps(body).encode()


async def send_problem(send: Callable[[dict], Awaitable[None]], status: int, body: bytes,
                       headers: Sequence[tuple[bytes, bytes]] = ()) -> None:
    """Answer with a :func:`problem_body` through ASGI ``send``: for what runs below FastAPI (the
    middleware, the connection layer's refusals), where no Response object is sent for it."""
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(body)).encode()),
                            *headers]})
    await send({"type": "http.response.body", "body": body})


def problem(status: int, detail: str, *, instance: str | None = None, headers: dict[str, str] | None = None,
            **kw: Any) -> Response:
    return Response(problem_body(status, detail, instance=instance, **kw), status_code=status,
                    media_type=PROBLEM_JSON, headers=headers)


def from_service_error(exc: ServiceError, instance: str | None) -> Response:
    headers = {"Retry-After": str(exc.retry_after_s)} if isinstance(exc, Overloaded) else None
    return problem(exc.http_status, exc.detail, instance=instance, code=exc.grpc_code, title=exc.title,
                   field=exc.field, headers=headers)


def _pydantic_errors(errs: list[dict[str, Any]]) -> tuple[str, list[dict[str, Any]]]:
    out = [{"loc": [str(p) for p in e.get("loc", ())], "msg": e.get("msg", ""), "type": e.get("type", "")}
           for e in errs[:20]]
    first = out[0] if out else {"loc": [], "msg": "invalid request"}
    where = ".".join(p for p in first["loc"] if p not in ("body",)) or "body"
    more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
    return f"{where}: {first['msg']}{more}", out


def install(app: FastAPI) -> None:
    """Register the handlers that turn every error into problem+json."""

    @app.exception_handler(ServiceError)
    async def _service(request: Request, exc: ServiceError) -> Response:
        return from_service_error(exc, request.url.path)

    @app.exception_handler(ValidationError)
    async def _validation(request: Request, exc: ValidationError) -> Response:
        detail, errs = _pydantic_errors(exc.errors(include_url=False, include_input=False))
        return problem(422, detail, instance=request.url.path, errors=errs)

    @app.exception_handler(RequestValidationError)
    async def _request_validation(request: Request, exc: RequestValidationError) -> Response:
        detail, errs = _pydantic_errors(list(exc.errors()))
        return problem(422, detail, instance=request.url.path, errors=errs)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        return problem(exc.status_code, str(exc.detail), instance=request.url.path, headers=exc.headers)


class LastResort:
    """ASGI middleware, the outermost: an exception that nothing inside handled becomes a 500
    problem body with a fresh request id, logged once (with its traceback) under that id.

    When the answer had already started, the exception is logged and the app returns: the
    server then closes the connection, since a half-sent answer cannot be taken back."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def watch(message: dict) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, watch)
        except Exception:  # noqa: BLE001 - the last resort: answered and logged here, once
            rid = new_request_id()
            log.exception("internal error on %s %s (request id %s)", scope.get("method"), scope.get("path"), rid)
            if started:
                return
            body = problem_body(500, f"internal error (request id {rid}); see the server log",
                                instance=scope.get("path"), code="INTERNAL", request_id=rid)
            await send_problem(send, 500, body, [(REQUEST_ID_HEADER.lower().encode(), rid.encode())])
