"""The REST JSON contract (pydantic v2). Planners depend on these names; keep them stable.

The models decode JSON types only (a list of lists of numbers, optional fields); every rule about
the values (shape (N,3), finiteness, the radius range, batch limits) is in
:mod:`nerfgrad.validation`, shared with gRPC. Units: world (scene) units in and out. Sign: the
gradient points away from obstacles (along -dlambda/dx, the direction in which the distance grows).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

UNITS = "World (scene) units, the frame and scale of the scene's bounds; see GET /scenes/{scene} 'units'."
SIGN = ("The gradient of the distance with respect to the query point: it points AWAY from the nearest obstacle "
        "(the direction in which the distance grows), i.e. along -dlambda/dx for the occupancy logit lambda. "
        "Not normalised: it is the exact derivative of the returned distance.")
POINTS_DOC = ("Query points, shape (N, 3): [[x, y, z], ...], 1 <= N <= the server's max points (100,000 by default). "
              f"{UNITS} Finite numbers only: NaN or Infinity (also as JSON literals) is rejected with 422.")
METHOD_DOC = ("Distance method: 'bisection' (metric: the radius where P(obstacle within r) = 0.5, clamped to the trained "
              "radius range) or 'logit' (the paper's calibrated logit, may be negative inside obstacles). "
              "Default: the scene's distance.method.")
DISTANCE_DOC = ("Distance to the nearest obstacle per point, in world (scene) units. Outside the scene bounds: "
                "sqrt(d(p)^2 + |x-p|^2) for the nearest box point p (a conservative bound; the network is never "
                "evaluated outside its box).")

_EXAMPLE_POINTS = [[0.0, 0.0, 0.6], [0.9, -0.2, 0.1]]


class _Request(BaseModel):
    # strict: "1.5" or true is not a coordinate; extra fields are typos, not options
    model_config = ConfigDict(extra="forbid", strict=True)


class OccupancyRequest(_Request):
    """P(obstacle within radius r of x). Give exactly one of 'radius' or 'radii'."""

    points: list[list[float]] = Field(description=POINTS_DOC, examples=[_EXAMPLE_POINTS])
    radius: float | None = Field(None, description="One radius for all points, world units, inside the scene's "
                                                   "trained radius_range (GET /scenes/{scene}).", examples=[0.05])
    radii: list[float] | None = Field(None, description="One radius per point (N,), world units, each inside the "
                                                        "scene's trained radius_range.", examples=[[0.05, 0.1]])

    model_config = ConfigDict(json_schema_extra={
        "examples": [{"points": _EXAMPLE_POINTS, "radius": 0.05}, {"points": _EXAMPLE_POINTS, "radii": [0.05, 0.1]}]})


class EsdfRequest(_Request):
    """Distance to the nearest obstacle."""

    points: list[list[float]] = Field(description=POINTS_DOC, examples=[_EXAMPLE_POINTS])
    method: str | None = Field(None, description=METHOD_DOC, examples=["bisection"])

    model_config = ConfigDict(json_schema_extra={
        "examples": [{"points": _EXAMPLE_POINTS}, {"points": _EXAMPLE_POINTS, "method": "logit"}]})


class GradientRequest(EsdfRequest):
    """Distance and its gradient (pointing away from obstacles)."""


class OccupancyResponse(BaseModel):
    probability: list[float] = Field(description="P(an obstacle lies within the radius of the point), in [0, 1], "
                                                 "one per point, in request order.", examples=[[0.02, 0.97]])


class EsdfResponse(BaseModel):
    distance: list[float] = Field(description=DISTANCE_DOC, examples=[[0.21, 0.0075]])


class GradientResponse(BaseModel):
    distance: list[float] = Field(description=DISTANCE_DOC, examples=[[0.21, 0.0075]])
    gradient: list[list[float]] = Field(description=f"(N, 3), per point. {SIGN} Units: distance units per world unit "
                                                    "(dimensionless).", examples=[[[0.0, 0.1, 0.99], [0.7, 0.0, -0.7]]])


class BoundsModel(BaseModel):
    lo: list[float] = Field(description="Lower corner [x, y, z], world units.")
    hi: list[float] = Field(description="Upper corner [x, y, z], world units.")


class SceneSummary(BaseModel):
    name: str = Field(description="Scene name, matching ^[a-z0-9][a-z0-9_-]{0,63}$.", examples=["lego"])
    units: str = Field(description="What one world unit is in this scene.")
    bounds: BoundsModel = Field(description="Axis-aligned box holding every obstacle, world units.")
    radius_range: list[float] = Field(description="[min, max] radius the head was trained on, world units: "
                                                  "occupancy radii must lie inside it.", examples=[[0.0075, 0.375]])
    distance_method: str = Field(description="The default distance method ('bisection' or 'logit').")
    k: int = Field(description="NeRF layers in the frozen trunk (attachment depth).")


class SceneMetadata(BaseModel):
    """The scene's scene.json: format_version, name, units, bounds, normalisation, trunk, head, radius_range,
    distance, rmp (default motion-policy parameters), provenance, metrics."""

    model_config = ConfigDict(extra="allow")
    name: str
    units: str
    format_version: int


class Problem(BaseModel):
    """RFC 9457 problem details (media type application/problem+json)."""

    type: str = Field("about:blank", description="Problem type URI; 'about:blank' means: see 'status' and 'code'.")
    title: str = Field(description="Short summary of the problem class.")
    status: int = Field(description="HTTP status code.")
    detail: str = Field(description="What is wrong with this request, in words.")
    instance: str | None = Field(None, description="The request path.")
    code: str = Field(description="Protocol-neutral code, the gRPC status name: INVALID_ARGUMENT, NOT_FOUND, "
                                  "RESOURCE_EXHAUSTED, UNAVAILABLE, INTERNAL.")
    field: str | None = Field(None, description="The request field at fault, where there is one.")
    errors: list[dict[str, Any]] | None = Field(None, description="Per-field decoding errors, where there are several.")
