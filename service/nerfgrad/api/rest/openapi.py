"""The OpenAPI document: FastAPI's, with the request bodies both encodings take, the problem
responses, and this server's limits and scenes' bounds written into it.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

from nerfgrad.api import errors
from nerfgrad.api.rest.codec import BINARY, SHAPE_HEADER, VERSION_HEADER
from nerfgrad.api.schemas import (
    MOTION_UNITS,
    SIGN,
    UNITS,
    Problem,
)
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.validation import motion_box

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

PROBLEM = {"content": {errors.PROBLEM_JSON: {"schema": Problem.model_json_schema()}}}
ERRORS = {404: {"description": "Unknown scene.", **PROBLEM},
           413: {"description": "Too many points, too large a body, or an estimated cost over the server's budget.",
                 **PROBLEM},
           415: {"description": "Unsupported content type.", **PROBLEM},
           422: {"description": "Wrong shape, NaN/inf, a coordinate beyond +-1e6, radius outside the trained range, "
                                "bad method; an answer that would not be finite.", **PROBLEM},
           503: {"description": "The scene's queue is full; retry after Retry-After seconds.", **PROBLEM}}


def openapi_body(model: type[BaseModel], binary_doc: str) -> dict[str, Any]:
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


def with_server_bounds(spec: dict[str, Any], service: GeometryService) -> dict[str, Any]:
    """Write the bounds that depend on this server into the OpenAPI document, so that a request
    the document admits is one the server accepts: how many points, radii or robot states one
    request may carry (1 to ``--max-points``), and the bounds that depend on the scene, those
    every scene loaded admits (the intersection). Radii: the trained radius range; motion
    positions, starts and goals: validation's motion_box (one interval for all three axes); the
    RMP influence radius ``obstacle_r``: at most the top of the trained range where the scene's
    distance is the bisection (nerfgrad.serving.motion)."""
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
    bound_properties(body("occupancy"), ("radius", "radii"), r_lo, r_hi)
    for param in spec["paths"]["/scenes/{scene}/occupancy"]["post"]["parameters"]:
        if param["name"] == "radius":  # the query parameter of binary bodies
            bound_numbers(param["schema"], r_lo, r_hi)
    for kind in ("rmp", "plan"):  # the top level's and each of 'states'
        bound_properties(body(kind), ("position", "goal", "start"), m_lo, m_hi)
        if r_max:
            bound_properties(body(kind), ("obstacle_r",), None, min(r_max))
    return spec


def bound_properties(node: Any, names: tuple[str, ...], lo: float | None, hi: float | None) -> None:
    """:func:`bound_numbers` on every property called one of ``names``, at any depth of ``node``."""
    if isinstance(node, list):
        for v in node:
            bound_properties(v, names, lo, hi)
    elif isinstance(node, dict):
        for key, v in node.items():
            if key == "properties" and isinstance(v, dict):
                for name in names:
                    if name in v:
                        bound_numbers(v[name], lo, hi)
            bound_properties(v, names, lo, hi)


def bound_numbers(node: Any, lo: float | None, hi: float | None) -> None:
    """Tighten the bounds of every number schema within ``node`` to [lo, hi] (None: keep that side)."""
    if isinstance(node, list):
        for v in node:
            bound_numbers(v, lo, hi)
        return
    if not isinstance(node, dict):
        return
    if node.get("type") == "number":
        if lo is not None:
            node["minimum"] = max(lo, node.get("minimum", lo))
        if hi is not None:
            node["maximum"] = min(hi, node.get("maximum", hi))
    for v in node.values():
        bound_numbers(v, lo, hi)


def inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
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


def openapi_json_body(model: type[BaseModel]) -> dict[str, Any]:
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": inline_refs(model.model_json_schema())}}}}

def responses(model: type[BaseModel], binary_doc: str) -> dict[int | str, Any]:
    return {200: {"model": model, "description": "Per point, in request order.",
                  "headers": {VERSION_HEADER: {"description": "The version of the scene that answered (GET /scenes "
                                                              "'version'): cached answers of another version are "
                                                              "stale.", "schema": {"type": "string"}}},
                  "content": {BINARY: {"schema": {"type": "string", "format": "binary", "description": binary_doc}}}},
            406: {"description": f"The Accept header admits neither application/json nor {BINARY}.", **PROBLEM},
            **ERRORS}

