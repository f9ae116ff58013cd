"""The REST adapter (FastAPI): decode JSON or raw float32, call the data plane, encode the answer.

Nothing here decides what a valid request is: :class:`~nerfgrad.dataplane.GeometryService` runs
:mod:`nerfgrad.validation` for REST and gRPC alike. This module owns only what is HTTP's: content
negotiation, the body size limit (413 before anything is parsed), problem+json rendering
(api/errors.py), health, readiness and Prometheus metrics.

Binary format (``application/octet-stream``), for large batches: the body is a row-major array
of little-endian IEEE-754 float32 and the ``X-Shape: N,C`` header states its shape.

- Requests: C = 3 (x, y, z) for every query; occupancy also takes C = 4 (x, y, z, radius) for
  per-point radii, else the ``radius`` query parameter. ``method`` is a query parameter.
- Responses, when the request's ``Accept`` header prefers ``application/octet-stream`` to JSON: the
  same encoding, with ``X-Shape`` and ``X-Fields`` (column names) headers. occupancy: ``N`` /
  ``probability``; esdf: ``N`` / ``distance``; gradient: ``N,4`` / ``distance,gx,gy,gz``.

Content negotiation (:func:`_negotiate`) follows RFC 9110 §12.5.1: media ranges with q-values,
``application/*`` and ``*/*``; q=0 means "not acceptable". No Accept header, or one that ranks
both equally (``*/*``), gets JSON; one that admits neither gets 406 before any work is done.
"""

from __future__ import annotations

import asyncio
import json
import time
from contextlib import asynccontextmanager
from typing import Any, Awaitable, Callable, TypeVar

import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel
from starlette.exceptions import HTTPException
from starlette.responses import Response

from nerfgrad import __version__, metrics
from nerfgrad.api import errors
from nerfgrad.api.schemas import (
    METHOD_DOC,
    METHOD_NAMES,
    MOTION_SIGN,
    MOTION_UNITS,
    SIGN,
    UNITS,
    EsdfRequest,
    EsdfResponse,
    GradientRequest,
    GradientResponse,
    OccupancyRequest,
    OccupancyResponse,
    PlanRequest,
    PlanResponse,
    Problem,
    RmpRequest,
    RmpResponse,
    SceneMetadata,
    SceneSummary,
)
from nerfgrad.dataplane import GeometryService
from nerfgrad.motion.service import Robot
from nerfgrad.validation import InvalidArgument, motion_box

BINARY = "application/octet-stream"
SHAPE_HEADER = "X-Shape"
FIELDS_HEADER = "X-Fields"
#: On every query answer: the version (GET /scenes "version") of the scene that computed it.
VERSION_HEADER = "X-Scene-Version"

API_DOC = f"""Sampling-free obstacle distance and gradient queries on NeRF scenes.

**Units.** {UNITS}

**Sign.** {SIGN}

**Binary bodies.** Large batches may use `application/octet-stream`: row-major little-endian float32 with
the shape in the `X-Shape: N,C` header (C = 3: x,y,z; occupancy also C = 4: x,y,z,radius). Send
`Accept: application/octet-stream` to get the answer in the same encoding, described by the `X-Shape`
and `X-Fields` response headers (q-values are honoured; equal preference, or no Accept header, gets JSON).
In binary requests `radius` and `method` are query parameters.

**Versions.** Every query answer carries `X-Scene-Version`, the scene's content hash (GET /scenes `version`):
answers with the same version came from the same weights and metadata. GET /scenes also gives `lipschitz`, a
measured bound L with |d(x) - d(y)| <= L |x - y|, which a client cache needs to prove points free from answers
it already holds.

**Motion policies.** `POST /scenes/{{scene}}/rmp` returns the next acceleration of the scene's Riemannian
Motion Policy (goal attractor + obstacle avoidance) for one or many robots, from one batched distance and
gradient evaluation; `POST /scenes/{{scene}}/plan` runs a whole rollout on the server. {MOTION_UNITS}
Parameters default to the scene's `rmp` (GET /scenes/{{scene}}) and may be overridden per request. JSON only.

**Errors** are RFC 9457 `application/problem+json`: 400 a request HTTP cannot parse (e.g. a malformed
Content-Length), 404 unknown scene, 406 an Accept header that admits neither JSON nor octet-stream, 408 headers or
body too slow to arrive, 413 too many points, too large a body or an estimated cost over the server's budget, 415
no or an unsupported content type, 422 wrong shape, NaN/inf (also JSON's literal NaN), a number out of its bounds
(stated in the schemas), a radius outside the scene's trained range, or an answer that would not be finite (never
sent), 431 too large a request
head, 500 a defect (its `request_id` names the server's log line), 503 (with `Retry-After`) when the scene's queue
(or, for /plan, the rollout pool) is full or this client holds too many connections.
"""

_PROBLEM = {"content": {errors.PROBLEM_JSON: {"schema": Problem.model_json_schema()}}}
_ERRORS = {404: {"description": "Unknown scene.", **_PROBLEM},
           413: {"description": "Too many points, too large a body, or an estimated cost over the server's budget.",
                 **_PROBLEM},
           415: {"description": "Unsupported content type.", **_PROBLEM},
           422: {"description": "Wrong shape, NaN/inf, a coordinate beyond +-1e6, radius outside the trained range, "
                                "bad method; an answer that would not be finite.", **_PROBLEM},
           503: {"description": "The scene's queue is full; retry after Retry-After seconds.", **_PROBLEM}}


def _openapi_body(model: type[BaseModel], binary_doc: str) -> dict[str, Any]:
    """A query's two request encodings, and the X-Shape header that the binary one requires.

    OpenAPI cannot make a header required for one media type of a body only, so X-Shape is an
    optional header parameter whose description (and the binary body's) says that binary bodies
    must send it (422 without it). It has no pattern in the schema: with a JSON body the server
    never reads it, so a malformed one there is not an error."""
    shape_doc = (f"Required with {BINARY} bodies (422 without it, or when it does not match the body's length): "
                 f"the body's shape, rows and columns, e.g. '1000,3'. {binary_doc} Not read with JSON bodies.")
    return {"parameters": [{"name": SHAPE_HEADER, "in": "header", "required": False, "description": shape_doc,
                            "schema": {"type": "string", "examples": ["1000,3"]}}],
            "requestBody": {"required": True, "content": {
                "application/json": {"schema": model.model_json_schema()},
                BINARY: {"schema": {"type": "string", "format": "binary",
                                    "description": f"Row-major little-endian float32; requires the {SHAPE_HEADER} "
                                                   f"header: {binary_doc}"}}}}}


def _with_server_bounds(spec: dict[str, Any], service: GeometryService) -> dict[str, Any]:
    """Write the bounds that depend on this server into the OpenAPI document, so that a request
    the document admits is one the server accepts: how many points, radii or robot states one
    request may carry (1 to ``--max-points``), and the bounds that depend on the scene, those
    every scene loaded admits (the intersection). Radii: the trained radius range; motion
    positions, starts and goals: validation's motion_box (one interval for all three axes); the
    RMP influence radius ``obstacle_r``: at most the top of the trained range where the scene's
    distance is the bisection (nerfgrad.motion.service)."""
    def body(kind: str) -> dict[str, Any]:
        return spec["paths"][f"/scenes/{{scene}}/{kind}"]["post"]["requestBody"]["content"]["application/json"]["schema"]

    for kind, names in (("occupancy", ("points", "radii")), ("esdf", ("points",)), ("gradient", ("points",)),
                        ("rmp", ("states",))):
        props = body(kind)["properties"]
        for name in names:
            for alternative in (props[name], *props[name].get("anyOf", ())):
                if alternative.get("type") == "array":
                    alternative.update(minItems=1, maxItems=service.limits.max_points)
    scenes = [service.scene(n) for n in service.scene_names]
    if not scenes:
        return spec
    r_lo = max(s.radius_range.world[0] for s in scenes)
    r_hi = min(s.radius_range.world[1] for s in scenes)
    boxes = [motion_box(s) for s in scenes]
    m_lo, m_hi = max(float(lo.max()) for lo, _ in boxes), min(float(hi.min()) for _, hi in boxes)
    r_max = [s.radius_range.world[1] for s in scenes if s.distance.method == "bisection"]
    _bound_properties(body("occupancy"), ("radius", "radii"), r_lo, r_hi)
    for param in spec["paths"]["/scenes/{scene}/occupancy"]["post"]["parameters"]:
        if param["name"] == "radius":  # the query parameter of binary bodies
            _bound_numbers(param["schema"], r_lo, r_hi)
    for kind in ("rmp", "plan"):  # the top level's and each of 'states'
        _bound_properties(body(kind), ("position", "goal", "start"), m_lo, m_hi)
        if r_max:
            _bound_properties(body(kind), ("obstacle_r",), None, min(r_max))
    return spec


def _bound_properties(node: Any, names: tuple[str, ...], lo: float | None, hi: float | None) -> None:
    """:func:`_bound_numbers` on every property called one of ``names``, at any depth of ``node``."""
    if isinstance(node, list):
        for v in node:
            _bound_properties(v, names, lo, hi)
    elif isinstance(node, dict):
        for key, v in node.items():
            if key == "properties" and isinstance(v, dict):
                for name in names:
                    if name in v:
                        _bound_numbers(v[name], lo, hi)
            _bound_properties(v, names, lo, hi)


def _bound_numbers(node: Any, lo: float | None, hi: float | None) -> None:
    """Tighten the bounds of every number schema within ``node`` to [lo, hi] (None: keep that side)."""
    if isinstance(node, list):
        for v in node:
            _bound_numbers(v, lo, hi)
        return
    if not isinstance(node, dict):
        return
    if node.get("type") == "number":
        if lo is not None:
            node["minimum"] = max(lo, node.get("minimum", lo))
        if hi is not None:
            node["maximum"] = min(hi, node.get("maximum", hi))
    for v in node.values():
        _bound_numbers(v, lo, hi)


def _inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """A pydantic JSON schema with its ``$defs`` substituted in place, so that it can sit inside an
    OpenAPI operation (``#/$defs/...`` would not resolve there)."""
    defs = schema.pop("$defs", {})

    def sub(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return sub(dict(defs[ref.rsplit("/", 1)[1]]))
            return {k: sub(v) for k, v in node.items()}
        if isinstance(node, list):
            return [sub(v) for v in node]
        return node

    return sub(schema)


def _openapi_json_body(model: type[BaseModel]) -> dict[str, Any]:
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": _inline_refs(model.model_json_schema())}}}}


def _json_object(fields: dict[str, Any]) -> Response:
    """A JSON object of numpy arrays/scalars and strings, float32 values written exactly."""
    body = "{" + ",".join(f'"{k}":{json.dumps(v) if isinstance(v, str) else _dumps(np.asarray(v))}'
                          for k, v in fields.items()) + "}"
    return Response(body, media_type="application/json")


def _responses(model: type[BaseModel], binary_doc: str) -> dict[int | str, Any]:
    return {200: {"model": model, "description": "Per point, in request order.",
                  "headers": {VERSION_HEADER: {"description": "The version of the scene that answered (GET /scenes "
                                                              "'version'): cached answers of another version are "
                                                              "stale.", "schema": {"type": "string"}}},
                  "content": {BINARY: {"schema": {"type": "string", "format": "binary", "description": binary_doc}}}},
            406: {"description": f"The Accept header admits neither application/json nor {BINARY}.", **_PROBLEM},
            **_ERRORS}


# --- ASGI middleware ---------------------------------------------------------------------------

def _content_length(headers: list[tuple[bytes, bytes]]) -> bytes | None:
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
            declared = _content_length(scope["headers"])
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


# --- encoding ----------------------------------------------------------------------------------

def _content_type(request: Request, accepted: str) -> str:
    """The request's media type, lower-cased; 415 when it states none (a body is never guessed to be
    JSON: the README says requests send Content-Type)."""
    ct = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if not ct:
        raise HTTPException(415, f"the request has no Content-Type: send {accepted}")
    return ct


def _is_json(ct: str) -> bool:
    return ct == "application/json" or ct.endswith("+json")


def _is_binary(request: Request) -> bool:
    ct = _content_type(request, f"application/json or {BINARY}")
    if ct == BINARY:
        return True
    if _is_json(ct):
        return False
    raise HTTPException(415, f"unsupported content type {ct!r}: use application/json or {BINARY}")


def _media_ranges(accept: str) -> list[tuple[str, str, float]]:
    """(type, subtype, q) for each media range of an Accept value, lower-cased (RFC 9110 §12.5.1).

    Parameters other than q are ignored (``application/json; charset=utf-8`` is JSON). A range
    that is not ``type/subtype``, or whose q is not a number in [0, 1], is dropped: a preference
    that cannot be read states none, and the rest of the header still counts.
    """
    ranges = []
    for item in accept.split(","):
        media, *params = item.split(";")
        t, slash, sub = media.strip().lower().partition("/")
        if not (slash and t and sub) or (t == "*" and sub != "*"):
            continue
        q = 1.0
        for param in params:
            key, _, value = param.partition("=")
            if key.strip().lower() == "q":
                try:
                    q = float(value.strip())
                except ValueError:
                    q = float("nan")
        if 0.0 <= q <= 1.0:  # False for NaN
            ranges.append((t, sub, q))
    return ranges


def _quality(ranges: list[tuple[str, str, float]], media_type: str) -> tuple[float, int]:
    """(q, specificity) of the most specific range that matches ``media_type``: specificity 2 for
    ``type/subtype``, 1 for ``type/*``, 0 for ``*/*``; (0, -1) when none matches (not acceptable)."""
    t, sub = media_type.split("/")
    best = (0.0, -1)
    for rt, rs, q in ranges:
        spec = 2 if (rt, rs) == (t, sub) else 1 if (rt, rs) == (t, "*") else 0 if (rt, rs) == ("*", "*") else -1
        if spec > best[1]:
            best = (q, spec)
    return best


def _negotiate(request: Request) -> bool:
    """True to answer in raw float32, False for JSON, from the request's Accept header(s).

    The higher q wins, then the more specific range (``application/octet-stream, */*`` is binary);
    a tie, no header or an empty one is JSON, the default. Neither acceptable (q=0 or not named):
    406, raised before the query runs so that no work is done for an answer nobody can read.
    """
    accept = ",".join(request.headers.getlist("accept"))
    if not accept.strip():
        return False
    ranges = _media_ranges(accept)
    as_json, as_binary = _quality(ranges, "application/json"), _quality(ranges, BINARY)
    if as_json[0] <= 0.0 and as_binary[0] <= 0.0:
        shown = accept if len(accept) <= 200 else accept[:200] + "..."
        raise HTTPException(406, f"Accept {shown!r} admits neither application/json nor {BINARY}")
    return as_binary > as_json


def _binary_array(request: Request, body: bytes, cols: tuple[int, ...]) -> np.ndarray:
    shape = request.headers.get(SHAPE_HEADER)
    want = " or ".join(f"'N,{c}'" for c in cols)
    if shape is None:
        raise InvalidArgument(f"binary requests state their shape in the {SHAPE_HEADER} header ({want})",
                              field=SHAPE_HEADER)
    try:
        n, c = (int(v) for v in shape.split(","))
    except ValueError:
        raise InvalidArgument(f"{SHAPE_HEADER} {shape!r} is not {want}", field=SHAPE_HEADER) from None
    if c not in cols or n < 0:
        raise InvalidArgument(f"{SHAPE_HEADER} {shape!r}: expected {want}", field=SHAPE_HEADER)
    if len(body) != 4 * n * c:
        raise InvalidArgument(f"body has {len(body)} bytes but {SHAPE_HEADER} {n},{c} needs {4 * n * c} "
                              "(little-endian float32)", field=SHAPE_HEADER)
    return np.frombuffer(body, dtype="<f4").reshape(n, c)


def _no_query(request: Request, *names: str) -> None:
    for name in names:
        if name in request.query_params:
            raise InvalidArgument(f"query parameter '{name}' is for binary bodies; put it in the JSON body", field=name)


def _dumps(a: np.ndarray) -> str:
    return json.dumps(a.tolist(), allow_nan=False)


def _answer(binary: bool, json_fields: dict[str, np.ndarray], columns: np.ndarray, names: str,
            version: str) -> Response:
    """The answer as raw float32 columns (``binary``, from :func:`_negotiate`) or as JSON; either
    way with the version of the scene that answered (``X-Scene-Version``)."""
    if binary:
        data = np.ascontiguousarray(columns, dtype="<f4")
        return Response(data.tobytes(), media_type=BINARY,
                        headers={SHAPE_HEADER: ",".join(str(s) for s in data.shape), FIELDS_HEADER: names,
                                 VERSION_HEADER: version})
    body = "{" + ",".join(f'"{k}":{_dumps(v)}' for k, v in json_fields.items()) + "}"
    return Response(body, media_type="application/json", headers={VERSION_HEADER: version})


#: The status recorded for a request whose client went away before its answer (nginx's convention).
CLIENT_CLOSED = 499
T = TypeVar("T")


async def _unless_disconnected(request: Request, work: Awaitable[T]) -> T | None:
    """``work``'s result, or None when the client disconnects first: ``work`` is then cancelled
    (a rollout stops at its next control step and frees its place in the pool).

    ASGI tells an app of a disconnect by answering ``receive()`` with ``http.disconnect``; the
    body has been read by now, so nothing else waits for a message (the same watch as
    Starlette's StreamingResponse)."""
    task = asyncio.ensure_future(work)

    async def disconnected() -> None:
        while (await request.receive())["type"] != "http.disconnect":
            pass

    watch = asyncio.ensure_future(disconnected())
    try:
        await asyncio.wait((task, watch), return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        watch.cancel()
    if task.done():
        return task.result()
    task.cancel()
    await asyncio.wait((task,))  # let it see the cancellation (a rollout sets its thread's stop flag)
    if not task.cancelled():
        task.exception()  # it ended on its own meanwhile; nobody is left to tell
    return None


# --- the app -----------------------------------------------------------------------------------

def create_app(service: GeometryService, *, own_lifecycle: bool = True) -> FastAPI:
    """The FastAPI app over ``service``. With ``own_lifecycle`` the app's lifespan starts and stops
    the service (tests, a REST-only process); server.py passes False because it runs the service
    for both protocols."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if own_lifecycle:
            await service.start()
        try:
            yield
        finally:
            if own_lifecycle:
                await service.stop()

    # redirect_slashes off: "/scenes/%2e%2e%2f" (= "/scenes/../") is a 404, not a 307 to "/scenes/.."
    app = FastAPI(title="nerfgrad", version=__version__, description=API_DOC, lifespan=lifespan,
                  redirect_slashes=False)
    app.state.service = service
    errors.install(app)
    app.add_middleware(BodyLimit, max_bytes=service.limits.max_body_bytes)
    app.add_middleware(Observe)  # counts the 413s of BodyLimit and the 500s of the last resort
    app.add_middleware(errors.LastResort)  # outermost: whatever escapes is a 500 problem, logged once
    generate_openapi = app.openapi

    made_at = [-1]  # the service generation the document was made for: scenes that change change its bounds

    def openapi() -> dict[str, Any]:  # FastAPI's document, with this server's limits and scenes' bounds
        if app.openapi_schema is None or made_at[0] != service.generation:
            app.openapi_schema = None
            app.openapi_schema = _with_server_bounds(generate_openapi(), service)
            made_at[0] = service.generation
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.get("/healthz", tags=["health"], summary="Liveness: the process answers.")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"], summary="Readiness: scenes loaded and warmed up.",
             responses={503: {"description": "Not ready.", **_PROBLEM}})
    async def readyz() -> Response:
        if service.ready:
            return JSONResponse({"status": "ready", "scenes": service.scene_names})
        why = "scenes are loading or warming up" if service.scene_names else "no scenes loaded"
        return errors.problem(503, why, instance="/readyz", code="UNAVAILABLE")

    @app.get("/metrics", tags=["health"], summary="Prometheus metrics.",
             responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
    async def prometheus() -> Response:
        return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/scenes", tags=["scenes"], summary="The loaded scenes, each with what a client needs to use it.",
             description="Every field of gRPC's Scene message: a client builds its scene list from this one "
                         "request. With 'name', the list holds that scene alone (404 if there is none), which "
                         "is how a client describes one scene; GET /scenes/{scene} is its scene.json and how it is served.",
             response_model=list[SceneSummary], responses={404: _ERRORS[404]})
    async def list_scenes(name: str | None = Query(None, description="Only this scene.")) -> list[dict]:
        return [service.summary(n) for n in ([name] if name is not None else service.scene_names)]

    @app.get("/scenes/{scene}", tags=["scenes"], summary="A scene's metadata (its scene.json).",
             responses={200: {"model": SceneMetadata}, 404: _ERRORS[404]})
    async def get_scene(scene: str) -> Response:
        return JSONResponse({**service.describe(scene), "serving": service.serving(scene)})

    @app.post("/scenes/{scene}/occupancy", tags=["queries"], summary="P(obstacle within r of x).",
              openapi_extra=_openapi_body(OccupancyRequest, "X-Shape: N,3 (x,y,z; radius query parameter) or "
                                                            "N,4 (x,y,z,radius)."),
              responses=_responses(OccupancyResponse, "X-Shape: N, X-Fields: probability"))
    async def occupancy(scene: str, request: Request,
                        radius: float | None = Query(None, description="Binary bodies only: one radius for all "
                                                                        "points, world units.")) -> Response:
        binary_out = _negotiate(request)
        with service.pin(scene) as served:  # validated, computed and labelled on one version
            body = await request.body()
            if _is_binary(request):
                a = _binary_array(request, body, (3, 4))
                pts, radii = (a, None) if a.shape[1] == 3 else (a[:, :3], a[:, 3])
                if radii is not None and radius is not None:
                    raise InvalidArgument("give per-point radii (X-Shape N,4) or the radius query parameter, "
                                          "not both", field="radius")
                p = await served.occupancy(pts, radius=radius, radii=radii)
            else:
                _no_query(request, "radius")
                req = OccupancyRequest.model_validate_json(body)
                p = await served.occupancy(req.points, radius=req.radius, radii=req.radii)
        return _answer(binary_out, {"probability": p}, p, "probability", served.version)

    async def _distance(scene: str, request: Request, model: type[EsdfRequest], method: str | None,
                        with_gradient: bool) -> Response:
        binary_out = _negotiate(request)
        with service.pin(scene) as served:  # validated, computed and labelled on one version
            body = await request.body()
            if _is_binary(request):
                pts: Any = _binary_array(request, body, (3,))
            else:
                _no_query(request, "method")
                req = model.model_validate_json(body)
                pts, method = req.points, req.method
            if not with_gradient:
                d = await served.esdf(pts, method=method)
                return _answer(binary_out, {"distance": d}, d, "distance", served.version)
            d, g = await served.gradient(pts, method=method)
        return _answer(binary_out, {"distance": d, "gradient": g}, np.column_stack((d, g)), "distance,gx,gy,gz",
                       served.version)

    @app.post("/scenes/{scene}/esdf", tags=["queries"], summary="Distance to the nearest obstacle (world units).",
              openapi_extra=_openapi_body(EsdfRequest, "X-Shape: N,3 (x,y,z)."),
              responses=_responses(EsdfResponse, "X-Shape: N, X-Fields: distance"))
    async def esdf(scene: str, request: Request,
                   method: str | None = Query(None, description="Binary bodies only. " + METHOD_DOC,
                                              json_schema_extra={"enum": METHOD_NAMES})) -> Response:
        return await _distance(scene, request, EsdfRequest, method, with_gradient=False)

    @app.post("/scenes/{scene}/gradient", tags=["queries"],
              summary="Distance and its gradient, which points away from obstacles.",
              openapi_extra=_openapi_body(GradientRequest, "X-Shape: N,3 (x,y,z)."),
              responses=_responses(GradientResponse, "X-Shape: N,4, X-Fields: distance,gx,gy,gz"))
    async def gradient(scene: str, request: Request,
                       method: str | None = Query(None, description="Binary bodies only. " + METHOD_DOC,
                                              json_schema_extra={"enum": METHOD_NAMES})) -> Response:
        return await _distance(scene, request, GradientRequest, method, with_gradient=True)

    # --- motion policies (service.motion: the same rules, batching and rollout pool as gRPC RmpStep/Rollout) ---

    async def _json_only(request: Request) -> bytes:
        ct = _content_type(request, "application/json")
        if not _is_json(ct):
            raise HTTPException(415, f"unsupported content type {ct!r}: the motion endpoints take application/json")
        return await request.body()

    motion_errors = dict(_ERRORS)
    motion_errors[413] = {"description": "Too many states, too large a body, or an estimated cost over the server's "
                                         "budget.", **_PROBLEM}
    motion_errors[415] = {"description": "Not JSON: the motion endpoints take application/json only.", **_PROBLEM}
    motion_errors[422] = {"description": "Wrong shape, NaN/inf, a position or goal outside the scene's bounds plus "
                                         "one box size, an unknown or out-of-range RMP parameter, a dt, tolerance or "
                                         "max_steps out of range, a rollout that diverged.", **_PROBLEM}
    plan_errors = {**motion_errors, 503: {"description": "The scene's queue or the server's rollout pool is full; "
                                                         "retry after Retry-After seconds.", **_PROBLEM}}

    @app.post("/scenes/{scene}/rmp", tags=["motion"],
              summary="The next RMP acceleration for one or many robots (one batched forward + backward pass).",
              description=f"{MOTION_UNITS} {MOTION_SIGN} The distance and gradient are the scene's default "
                          "distance at each position, exactly as POST /scenes/{scene}/gradient answers them.",
              openapi_extra=_openapi_json_body(RmpRequest),
              responses={200: {"model": RmpResponse, "description": "Per robot, in request order."}, **motion_errors})
    async def rmp(scene: str, request: Request) -> Response:
        req = RmpRequest.model_validate_json(await _json_only(request))
        states = None if req.states is None else [Robot(st.position, st.velocity, st.goal) for st in req.states]
        a = await service.motion.rmp(scene, states=states, robot=Robot(req.position, req.velocity, req.goal),
                                     params=req.params)
        if states is None:  # one robot: a vector, a number and a vector
            return _json_object({"acceleration": a.acceleration[0], "distance": a.distance[0], "gradient": a.gradient[0]})
        return _json_object({"acceleration": a.acceleration, "distance": a.distance, "gradient": a.gradient})

    @app.post("/scenes/{scene}/plan", tags=["motion"], summary="A server-side rollout from start to goal.",
              description=f"{MOTION_UNITS} The robot starts at rest and integrates the scene's RMP (semi-implicit "
                          "Euler), one batched distance and gradient per control step, until it reaches the goal, "
                          "collides, stalls or runs out of steps (see 'status'). gRPC Rollout streams the same "
                          "rollout in chunks. Rollouts run in a bounded pool: when it is full the answer is 503 "
                          "with Retry-After. A client that disconnects stops its rollout.",
              openapi_extra=_openapi_json_body(PlanRequest),
              responses={200: {"model": PlanResponse, "description": "The trajectory and its summary."},
                         **plan_errors})
    async def plan(scene: str, request: Request) -> Response:
        req = PlanRequest.model_validate_json(await _json_only(request))
        r = await _unless_disconnected(request, service.motion.rollout(
            scene, req.start, req.goal, dt=req.dt, max_steps=req.max_steps, tolerance=req.tolerance,
            params=req.params, guide=req.guide))
        if r is None:  # nobody to answer; the status is for the request metrics and the access log
            return errors.problem(CLIENT_CLOSED, "the client disconnected before the rollout ended",
                                  instance=request.url.path, title="Client Closed Request", code="CANCELLED")
        tr = r.trajectory(0)
        return _json_object({"status": r.status[0], "positions": tr["positions"], "velocities": tr["velocities"],
                             "accelerations": tr["accelerations"], "distance": tr["distance"],
                             "min_clearance": r.min_clearance[0], "path_length": r.path_length[0],
                             "steps": r.steps[0]})

    return app
