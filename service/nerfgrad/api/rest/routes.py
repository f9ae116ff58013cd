"""The REST routes, one function per group; each adds its routes to the app over ``service``.

Every route is thin: decode (codec), call the data plane (which validates, for REST and gRPC
alike), encode. The groups are the OpenAPI document's tags.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException
from starlette.responses import Response

from nerfgrad.api import errors
from nerfgrad.api.rest.codec import (
    CLIENT_CLOSED,
    answer,
    box_answer,
    binary_array,
    content_type,
    is_binary,
    is_json,
    json_object,
    negotiate,
    body_or_query,
    unless_disconnected,
)
from nerfgrad.api.rest.openapi import ERRORS, PROBLEM, openapi_body, openapi_json_body, responses
from nerfgrad.api.schemas import (
    BOX_DOC,
    METHOD_DOC,
    METHOD_NAMES,
    MOTION_SIGN,
    MOTION_UNITS,
    BoxRequest,
    BoxResponse,
    EsdfRequest,
    EsdfResponse,
    GradientRequest,
    GradientResponse,
    OccupancyRequest,
    OccupancyResponse,
    PlanRequest,
    PlanResponse,
    RmpRequest,
    RmpResponse,
    SceneMetadata,
    SceneSummary,
)
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.serving.motion import Robot
from nerfgrad.validation import InvalidArgument


#: The query parameters a binary body needs (it has nowhere else to put them); a JSON body may
#: use them too, in place of its own field of the same name.
RADIUS_QUERY_DOC = ("One radius for all points, world units. For a binary body of x,y,z rows; a JSON body may give "
                    "it here instead of in its 'radius' field (given in both, the two must agree), never beside "
                    "per-point radii.")
METHOD_QUERY_DOC = ("For a binary body; a JSON body may give it here instead of in its 'method' field (given in "
                    "both, the two must agree). " + METHOD_DOC)
#: Why a schema-valid motion request can still be 422 (the schema cannot know the dynamics).
UNCOMPUTABLE_DOC = ("A request within every bound can still be refused with 422 when its policy cannot be computed: "
                    "gains, dt and distances that make the integration diverge (the robot leaves the coordinate "
                    "bound: 'the rollout diverged') or an answer that would not be finite.")


async def json_only(request: Request, who: str) -> bytes:
    """The body of a route that takes JSON alone (no binary encoding): 415 for any other type,
    saying ``who`` ("the motion endpoints take", "a box query takes") application/json."""
    ct = content_type(request, "application/json")
    if not is_json(ct):
        raise HTTPException(415, f"unsupported content type {ct!r}: {who} application/json")
    return await request.body()

def add_health_routes(app: FastAPI, service: GeometryService) -> None:
    """Liveness, readiness and Prometheus metrics."""

    @app.get("/healthz", tags=["health"], summary="Liveness: the process answers.")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"], summary="Readiness: scenes loaded and warmed up.",
             responses={503: {"description": "Not ready.", **PROBLEM}})
    async def readyz() -> Response:
        if service.ready:
            return JSONResponse({"status": "ready", "scenes": service.scene_names})
        why = "scenes are loading or warming up" if service.scene_names else "no scenes loaded"
        return errors.problem(503, why, instance="/readyz", code="UNAVAILABLE")

    @app.get("/metrics", tags=["health"], summary="Prometheus metrics.",
             responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
    async def prometheus() -> Response:
        return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)


def add_scene_routes(app: FastAPI, service: GeometryService) -> None:
    """The scene list and each scene's scene.json."""

    @app.get("/scenes", tags=["scenes"], summary="The loaded scenes, each with what a client needs to use it.",
             description="Every field of gRPC's Scene message: a client builds its scene list from this one "
                         "request. With 'name', the list holds that scene alone (404 if there is none), which "
                         "is how a client describes one scene; GET /scenes/{scene} is its scene.json and how it is served.",
             response_model=list[SceneSummary], responses={404: ERRORS[404]})
    async def list_scenes(name: str | None = Query(None, description="Only this scene.")) -> list[dict]:
        return [service.summary(n) for n in ([name] if name is not None else service.scene_names)]

    @app.get("/scenes/{scene}", tags=["scenes"], summary="A scene's metadata (its scene.json).",
             responses={200: {"model": SceneMetadata}, 404: ERRORS[404]})
    async def get_scene(scene: str) -> Response:
        return JSONResponse({**service.describe(scene), "serving": service.serving(scene)})


def add_query_routes(app: FastAPI, service: GeometryService) -> None:
    """The point queries: occupancy within a radius, distance, distance and gradient."""

    @app.post("/scenes/{scene}/occupancy", tags=["queries"], summary="P(obstacle within r of x).",
              openapi_extra=openapi_body(OccupancyRequest, "X-Shape: N,3 (x,y,z; radius query parameter) or "
                                                            "N,4 (x,y,z,radius)."),
              responses=responses(OccupancyResponse, "X-Shape: N, X-Fields: probability"))
    async def occupancy(scene: str, request: Request,
                        radius: float | None = Query(None, description=RADIUS_QUERY_DOC)) -> Response:
        binary_out = negotiate(request)
        with service.pin(scene) as served:  # validated, computed and labelled on one version
            body = await request.body()
            if is_binary(request):
                a = binary_array(request, body, (3, 4))
                pts, radii = (a, None) if a.shape[1] == 3 else (a[:, :3], a[:, 3])
                if radii is not None and radius is not None:
                    raise InvalidArgument("give per-point radii (X-Shape N,4) or the radius query parameter, "
                                          "not both", field="radius")
                p = await served.occupancy(pts, radius=radius, radii=radii)
            else:
                req = OccupancyRequest.model_validate_json(body)
                if radius is not None and req.radii is not None:
                    raise InvalidArgument("give per-point radii (the body's 'radii') or one radius, not both",
                                          field="radius")
                p = await served.occupancy(req.points, radius=body_or_query(req.radius, radius, "radius"),
                                           radii=req.radii, obstacles=req.obstacles)
        return answer(binary_out, {"probability": p}, p, "probability", served.version)

    async def _distance(scene: str, request: Request, model: type[EsdfRequest], method: str | None,
                        with_gradient: bool) -> Response:
        binary_out = negotiate(request)
        with service.pin(scene) as served:  # validated, computed and labelled on one version
            body = await request.body()
            obstacles = None
            if is_binary(request):
                pts: Any = binary_array(request, body, (3,))
            else:
                req = model.model_validate_json(body)
                pts, method, obstacles = req.points, body_or_query(req.method, method, "method"), req.obstacles
            if not with_gradient:
                d = await served.esdf(pts, method=method, obstacles=obstacles)
                return answer(binary_out, {"distance": d}, d, "distance", served.version)
            d, g = await served.gradient(pts, method=method, obstacles=obstacles)
        return answer(binary_out, {"distance": d, "gradient": g}, np.column_stack((d, g)), "distance,gx,gy,gz",
                       served.version)

    @app.post("/scenes/{scene}/esdf", tags=["queries"], summary="Distance to the nearest obstacle (world units).",
              openapi_extra=openapi_body(EsdfRequest, "X-Shape: N,3 (x,y,z)."),
              responses=responses(EsdfResponse, "X-Shape: N, X-Fields: distance"))
    async def esdf(scene: str, request: Request,
                   method: str | None = Query(None, description=METHOD_QUERY_DOC,
                                              json_schema_extra={"enum": METHOD_NAMES})) -> Response:
        return await _distance(scene, request, EsdfRequest, method, with_gradient=False)

    @app.post("/scenes/{scene}/gradient", tags=["queries"],
              summary="Distance and its gradient, which points away from obstacles.",
              openapi_extra=openapi_body(GradientRequest, "X-Shape: N,3 (x,y,z)."),
              responses=responses(GradientResponse, "X-Shape: N,4, X-Fields: distance,gx,gy,gz"))
    async def gradient(scene: str, request: Request,
                       method: str | None = Query(None, description=METHOD_QUERY_DOC,
                                              json_schema_extra={"enum": METHOD_NAMES})) -> Response:
        return await _distance(scene, request, GradientRequest, method, with_gradient=True)

    @app.post("/scenes/{scene}/esdf/box", tags=["queries"],
              summary="Distance (and gradient) on every node of a box, at grid speed.", description=BOX_DOC,
              openapi_extra=openapi_json_body(BoxRequest),
              responses=responses(BoxResponse, "X-Shape: nx,ny,nz (with 'gradient': nx,ny,nz,4, distance first)"))
    async def esdf_box(scene: str, request: Request) -> Response:
        binary_out = negotiate(request)
        with service.pin(scene) as served:
            req = BoxRequest.model_validate_json(await json_only(request, "a box query takes"))
            d, g, method = await served.esdf_box(req.lo, req.hi, req.shape, gradient=req.gradient, method=req.method,
                                                 obstacles=req.obstacles)
        return box_answer(binary_out, d, g, tuple(req.shape), method, served.version)


def add_motion_routes(app: FastAPI, service: GeometryService) -> None:
    """The motion policies (service.motion: the same rules, batching and rollout pool as gRPC
    RmpStep and Rollout)."""

    motion_errors = dict(ERRORS)
    motion_errors[413] = {"description": "Too many states, too large a body, or an estimated cost over the server's "
                                         "budget.", **PROBLEM}
    motion_errors[415] = {"description": "Not JSON: the motion endpoints take application/json only.", **PROBLEM}
    motion_errors[422] = {"description": "Wrong shape, NaN/inf, a position or goal outside the scene's bounds plus "
                                         "one box size, an unknown or out-of-range RMP parameter, a dt, tolerance or "
                                         "max_steps out of range, a rollout that diverged.", **PROBLEM}
    plan_errors = {**motion_errors, 503: {"description": "The scene's queue or the server's rollout pool is full; "
                                                         "retry after Retry-After seconds.", **PROBLEM}}

    @app.post("/scenes/{scene}/rmp", tags=["motion"],
              summary="The next RMP acceleration for one or many robots (one batched forward + backward pass).",
              description=f"{MOTION_UNITS} {MOTION_SIGN} The distance and gradient are the scene's default "
                          "distance at each position, exactly as POST /scenes/{scene}/gradient answers them. "
                          + UNCOMPUTABLE_DOC,
              openapi_extra=openapi_json_body(RmpRequest),
              responses={200: {"model": RmpResponse, "description": "Per robot, in request order."}, **motion_errors})
    async def rmp(scene: str, request: Request) -> Response:
        req = RmpRequest.model_validate_json(await json_only(request, "the motion endpoints take"))
        states = None if req.states is None else [Robot(st.position, st.velocity, st.goal) for st in req.states]
        a = await service.motion.rmp(scene, states=states, robot=Robot(req.position, req.velocity, req.goal),
                                     params=req.params, obstacles=req.obstacles)
        if states is None:  # one robot: a vector, a number and a vector
            return json_object({"acceleration": a.acceleration[0], "distance": a.distance[0], "gradient": a.gradient[0]})
        return json_object({"acceleration": a.acceleration, "distance": a.distance, "gradient": a.gradient})

    @app.post("/scenes/{scene}/plan", tags=["motion"], summary="A server-side rollout from start to goal.",
              description=f"{MOTION_UNITS} The robot starts at rest and integrates the scene's RMP (semi-implicit "
                          "Euler), one batched distance and gradient per control step, until it reaches the goal, "
                          "collides, stalls or runs out of steps (see 'status'). gRPC Rollout streams the same "
                          "rollout in chunks. Rollouts run in a bounded pool: when it is full the answer is 503 "
                          "with Retry-After. A client that disconnects stops its rollout. " + UNCOMPUTABLE_DOC,
              openapi_extra=openapi_json_body(PlanRequest),
              responses={200: {"model": PlanResponse, "description": "The trajectory and its summary."},
                         **plan_errors})
    async def plan(scene: str, request: Request) -> Response:
        req = PlanRequest.model_validate_json(await json_only(request, "the motion endpoints take"))
        r = await unless_disconnected(request, service.motion.rollout(
            scene, req.start, req.goal, dt=req.dt, max_steps=req.max_steps, tolerance=req.tolerance,
            params=req.params, guide=req.guide, obstacles=req.obstacles))
        if r is None:  # nobody to answer; the status is for the request metrics and the access log
            return errors.problem(CLIENT_CLOSED, "the client disconnected before the rollout ended",
                                  instance=request.url.path, title="Client Closed Request", code="CANCELLED")
        tr = r.trajectory(0)
        return json_object({"status": r.status[0], "positions": tr["positions"], "velocities": tr["velocities"],
                             "accelerations": tr["accelerations"], "distance": tr["distance"],
                             "min_clearance": r.min_clearance[0], "path_length": r.path_length[0],
                             "steps": r.steps[0]})
