"""Content negotiation and the binary codec: what REST's bodies and answers look like on the wire.

Binary format (``application/octet-stream``), for large batches: the body is a row-major array
of little-endian IEEE-754 float32 and the ``X-Shape: N,C`` header states its shape. Content
negotiation (:func:`negotiate`) follows RFC 9110 §12.5.1: media ranges with q-values,
``application/*`` and ``*/*``; q=0 means "not acceptable".
"""

from __future__ import annotations

import asyncio
import json
from typing import Any, Awaitable, TypeVar

import numpy as np
from fastapi import Request
from starlette.exceptions import HTTPException
from starlette.responses import Response

from nerfgrad.validation import InvalidArgument

BINARY = "application/octet-stream"
SHAPE_HEADER = "X-Shape"
FIELDS_HEADER = "X-Fields"
#: On every query answer: the version (GET /scenes "version") of the scene that computed it.
VERSION_HEADER = "X-Scene-Version"


# --- encoding ----------------------------------------------------------------------------------

def content_type(request: Request, accepted: str) -> str:
    """The request's media type, lower-cased; 415 when it states none (a body is never guessed to be
    JSON: the README says requests send Content-Type)."""
    ct = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if not ct:
        raise HTTPException(415, f"the request has no Content-Type: send {accepted}")
    return ct


def is_json(ct: str) -> bool:
    return ct == "application/json" or ct.endswith("+json")


def is_binary(request: Request) -> bool:
    ct = content_type(request, f"application/json or {BINARY}")
    if ct == BINARY:
        return True
    if is_json(ct):
        return False
    raise HTTPException(415, f"unsupported content type {ct!r}: use application/json or {BINARY}")


def media_ranges(accept: str) -> list[tuple[str, str, float]]:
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


def quality(ranges: list[tuple[str, str, float]], media_type: str) -> tuple[float, int]:
    """(q, specificity) of the most specific range that matches ``media_type``: specificity 2 for
    ``type/subtype``, 1 for ``type/*``, 0 for ``*/*``; (0, -1) when none matches (not acceptable)."""
    t, sub = media_type.split("/")
    best = (0.0, -1)
    for rt, rs, q in ranges:
        spec = 2 if (rt, rs) == (t, sub) else 1 if (rt, rs) == (t, "*") else 0 if (rt, rs) == ("*", "*") else -1
        if spec > best[1]:
            best = (q, spec)
    return best


def negotiate(request: Request) -> bool:
    """True to answer in raw float32, False for JSON, from the request's Accept header(s).

    The higher q wins, then the more specific range (``application/octet-stream, */*`` is binary);
    a tie, no header or an empty one is JSON, the default. Neither acceptable (q=0 or not named):
    406, raised before the query runs so that no work is done for an answer nobody can read.
    """
    accept = ",".join(request.headers.getlist("accept"))
    if not accept.strip():
        return False
    ranges = media_ranges(accept)
    as_json, as_binary = quality(ranges, "application/json"), quality(ranges, BINARY)
    if as_json[0] <= 0.0 and as_binary[0] <= 0.0:
        shown = accept if len(accept) <= 200 else accept[:200] + "..."
        raise HTTPException(406, f"Accept {shown!r} admits neither application/json nor {BINARY}")
    return as_binary > as_json


def binary_array(request: Request, body: bytes, cols: tuple[int, ...]) -> np.ndarray:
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


def body_or_query(body_value: T | None, query_value: T | None, name: str) -> T | None:
    """A value a JSON body may give in its own field or in the query parameter of the same name
    (the one a binary body uses, advertised for every body): either place, or both when they
    agree; two different values are refused, naming the field, rather than one silently winning."""
    if query_value is None:
        return body_value
    if body_value is None or body_value == query_value:
        return query_value
    raise InvalidArgument(f"'{name}' is {body_value!r} in the body and {query_value!r} in the query: "
                          "give it once, or the same in both", field=name)


def dumps(a: np.ndarray) -> str:
    return json.dumps(a.tolist(), allow_nan=False)


def answer(binary: bool, json_fields: dict[str, np.ndarray], columns: np.ndarray, names: str,
            version: str) -> Response:
    """The answer as raw float32 columns (``binary``, from :func:`negotiate`) or as JSON; either
    way with the version of the scene that answered (``X-Scene-Version``)."""
    if binary:
        data = np.ascontiguousarray(columns, dtype="<f4")
        return Response(data.tobytes(), media_type=BINARY,
                        headers={SHAPE_HEADER: ",".join(str(s) for s in data.shape), FIELDS_HEADER: names,
                                 VERSION_HEADER: version})
    body = "{" + ",".join(f'"{k}":{dumps(v)}' for k, v in json_fields.items()) + "}"
    return Response(body, media_type="application/json", headers={VERSION_HEADER: version})


#: A box answer's method (binary answers carry no JSON to say it in).
METHOD_HEADER = "X-Distance-Method"


def box_answer(binary: bool, d: np.ndarray, g: np.ndarray | None, shape: tuple[int, int, int], method: str,
               version: str) -> Response:
    """A box query's answer: flat C-order JSON arrays with the shape and method, or float32 with
    X-Shape nx,ny,nz (gradient: nx,ny,nz,4, distance first)."""
    headers = {VERSION_HEADER: version, METHOD_HEADER: method}
    if binary:
        cols = d.reshape(*shape) if g is None else np.column_stack((d, g)).reshape(*shape, 4)
        data = np.ascontiguousarray(cols, dtype="<f4")
        return Response(data.tobytes(), media_type=BINARY, headers={
            **headers, SHAPE_HEADER: ",".join(str(s) for s in data.shape),
            FIELDS_HEADER: "distance" if g is None else "distance,gx,gy,gz"})
    parts = [f'"distance":{dumps(d)}', f'"shape":{json.dumps(list(shape))}', f'"method":{json.dumps(method)}']
    if g is not None:
        parts.append(f'"gradient":{dumps(g.reshape(-1))}')
    return Response("{" + ",".join(parts) + "}", media_type="application/json", headers=headers)


#: The status recorded for a request whose client went away before its answer (nginx's convention).
CLIENT_CLOSED = 499
T = TypeVar("T")


async def unless_disconnected(request: Request, work: Awaitable[T]) -> T | None:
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



def json_object(fields: dict[str, Any]) -> Response:
    """A JSON object of numpy arrays/scalars and strings, float32 values written exactly."""
    body = "{" + ",".join(f'"{k}":{json.dumps(v) if isinstance(v, str) else dumps(np.asarray(v))}'
                          for k, v in fields.items()) + "}"
    return Response(body, media_type="application/json")

