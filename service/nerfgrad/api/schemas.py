"""The REST JSON contract (pydantic v2). Planners depend on these names; keep them stable.

The models decode JSON types only (a list of lists of numbers, optional fields); every rule about
the values (shape (N,3), finiteness, the radius range, batch limits, every number's bounds) is in
:mod:`nerfgrad.validation`, shared with gRPC. The static bounds are also written into the JSON
schema (minimum / maximum, minItems / maxItems), from validation's own constants, so that the
OpenAPI document states what the server enforces; pydantic does not enforce them a second time,
so that both protocols answer a bad value with the same message and field. Units: world (scene) units in and out. Sign: the
gradient points away from obstacles (along -dlambda/dx, the direction in which the distance grows).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema

from nerfgrad.scene import METHODS
from nerfgrad.table import TABLE_METHOD
from nerfgrad.validation import (
    DT_RANGE,
    MAX_COORDINATE,
    QUATERNION_NORM,
    MAX_SPEED,
    MAX_STEPS,
    MOTION_MARGIN,
    PARAM_RANGES,
    TOLERANCE_RANGE,
    Range,
)

UNITS = "World (scene) units, the frame and scale of the scene's bounds; see GET /scenes/{scene} 'units'."
SIGN = ("The gradient of the distance with respect to the query point: it points AWAY from the nearest obstacle "
        "(the direction in which the distance grows), i.e. along -dlambda/dx for the occupancy logit lambda. "
        "Not normalised: it is the exact derivative of the returned distance (length about 1 where that "
        "distance is metric), except where the bisection distance is clamped to the trained radius range: "
        "there the distance is flat and the gradient is the unit direction away from the nearest obstacle.")
POINTS_DOC = ("Query points, shape (N, 3): [[x, y, z], ...], 1 <= N <= the server's max points (100,000 by default). "
              f"{UNITS} Finite numbers only: NaN or Infinity (also as JSON literals) is rejected with 422, and so is "
              f"a coordinate beyond +-{MAX_COORDINATE:g}.")
METHOD_DOC = ("Distance method: 'bisection' (metric: the radius where P(obstacle within r) = 0.5, clamped to the trained "
              "radius range), 'logit' (the paper's calibrated logit, may be negative inside obstacles) or 'table' "
              "(the accelerated path: the head's distance interpolated from a table, minus its measured margin, "
              "so never more than the head's; only where GET /scenes lists a table). "
              "Default: the scene's distance.method.")
DISTANCE_DOC = ("Distance to the nearest obstacle per point, in world (scene) units. Outside the scene bounds (the "
                "box the scene was modelled in) nothing is served as free: 'bisection' and 'table' answer the "
                "smallest trained radius, 'logit' min(d(p), 0) - |x - p| for the nearest box point p; the network is "
                "never evaluated outside its box. With 'obstacles', the minimum of the scene's and theirs.")

_EXAMPLE_POINTS = [[0.0, 0.0, 0.6], [0.9, -0.2, 0.1]]


def _bounded(lo: float, hi: float, *, exclusive_lo: bool = False) -> dict[str, Any]:
    """JSON-schema bounds of a number (the server's, from nerfgrad.validation). No "type": beside an
    optional field's anyOf [number, null] it would refuse the null the server accepts."""
    return {"exclusiveMinimum" if exclusive_lo else "minimum": lo, "maximum": hi}


def _range_schema(r: Range) -> dict[str, Any]:
    return _bounded(r.lo, r.hi, exclusive_lo=r.open_lo)


#: A coordinate (world units) and a velocity component (units/s), as the schema states them.
Coordinate = Annotated[float, WithJsonSchema({"type": "number", **_bounded(-MAX_COORDINATE, MAX_COORDINATE)})]
Speed = Annotated[float, WithJsonSchema({"type": "number", **_bounded(-MAX_SPEED, MAX_SPEED)})]
_TRIPLE = {"minItems": 3, "maxItems": 3}
#: [x, y, z]: exactly three numbers (the service checks the count, with the same message over gRPC).
Vec3 = Annotated[list[Coordinate], Field(json_schema_extra=_TRIPLE)]
Vel3 = Annotated[list[Speed], Field(json_schema_extra=_TRIPLE)]


def _whole(value: Any) -> Any:
    """1.0 as 1: JSON Schema's "integer" admits a number with a zero fraction, so the server does too
    (strict decoding still refuses 1.5, "1" and true)."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


#: An integer as JSON Schema counts them (2, 2.0).
WholeNumber = Annotated[int, BeforeValidator(_whole)]

#: A distance method's name: decoded as a string, judged by nerfgrad.validation.check_method; the
#: schema lists what it admits ('' and null: the scene's default, as gRPC's unset field).
METHOD_NAMES = [*METHODS, TABLE_METHOD, ""]
MethodName = Annotated[str | None, WithJsonSchema({"anyOf": [{"type": "string", "enum": METHOD_NAMES},
                                                             {"type": "null"}]})]


_VEC3_SCHEMA = {"type": "array", "items": {"type": "number", **_bounded(-MAX_COORDINATE, MAX_COORDINATE)}, **_TRIPLE}
_SIZE_SCHEMA = {"type": "number", **_bounded(0, MAX_COORDINATE)}


def _shape(kind: str, doc: str, props: dict[str, Any], required: list[str]) -> dict[str, Any]:
    return {"type": "object", "title": kind, "description": doc, "additionalProperties": False, "required": [kind],
            "properties": {kind: {"type": "object", "additionalProperties": False, "required": required,
                                  "properties": props}}}


OBSTACLES_DOC = (
    "Live obstacles that no capture holds (people, carts, other robots: what the robot's own sensors track), merged "
    "with the scene for this request only (the service keeps no state): distance = min(scene, obstacles), the "
    "gradient of the nearer one (the scene's at a tie), occupancy within r = 1 - (1 - P_scene)(1 - P_obstacles) with "
    "P_obstacles exactly 1 within r of a shape, else 0. Each item is an object with exactly one key, the shape's kind. "
    "World units, the scene's frame. At most the server's --max-obstacles shapes (10,000 by default) and "
    "--max-obstacle-points cloud points in all (1,000,000); 413 beyond, 422 naming the field (e.g. "
    "'obstacles[2].sphere.radius') for a bad value. JSON bodies only. Obstacle distances are exact and signed "
    "(negative inside a shape).")
ObstacleList = Annotated[list[Any] | None, WithJsonSchema({
    "type": ["array", "null"], "description": OBSTACLES_DOC,
    "items": {"oneOf": [
        _shape("sphere", "A ball.", {"center": _VEC3_SCHEMA, "radius": _SIZE_SCHEMA}, ["center", "radius"]),
        _shape("box", "An oriented box: its centre, half extents along its own axes, and the unit quaternion "
                      "[w, x, y, z] that takes its axes to world axes (default: axis-aligned; normalised, a length "
                      f"outside [{QUATERNION_NORM[0]:g}, {QUATERNION_NORM[1]:g}] is refused).",
               {"center": _VEC3_SCHEMA, "half_extents": {**_VEC3_SCHEMA, "items": _SIZE_SCHEMA},
                "rotation": {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 4, "maxItems": 4}},
               ["center", "half_extents"]),
        _shape("capsule", "Every point within 'radius' of the segment a-b.",
               {"a": _VEC3_SCHEMA, "b": _VEC3_SCHEMA, "radius": _SIZE_SCHEMA}, ["a", "b", "radius"]),
        _shape("points", "A point cloud (a depth camera's points), each point grown by 'radius' (default 0).",
               {"points": {"type": "array", "items": _VEC3_SCHEMA, "minItems": 1},
                "radius": {"anyOf": [_SIZE_SCHEMA, {"type": "null"}]}}, ["points"]),
    ]},
    "examples": [[{"sphere": {"center": [0.3, 0.0, 0.5], "radius": 0.1}},
                  {"box": {"center": [0.0, 0.6, 0.3], "half_extents": [0.2, 0.1, 0.3], "rotation": [1, 0, 0, 0]}}]]})]


class _Request(BaseModel):
    # strict: "1.5" or true is not a coordinate; extra fields are typos, not options
    model_config = ConfigDict(extra="forbid", strict=True)


class OccupancyRequest(_Request):
    """P(obstacle within radius r of x). Give exactly one of 'radius' or 'radii'."""

    points: list[Vec3] = Field(description=POINTS_DOC, examples=[_EXAMPLE_POINTS])
    radius: float | None = Field(None, description="One radius for all points, world units, inside the scene's "
                                                   "trained radius_range (GET /scenes/{scene}).", examples=[0.05])
    radii: list[float] | None = Field(None, description="One radius per point (N,), world units, each inside the "
                                                        "scene's trained radius_range.", examples=[[0.05, 0.1]])
    obstacles: ObstacleList = Field(None)

    # exactly one of the two, as the service rules (a null counts as absent); that radii has one value
    # per point is the service's rule alone: JSON Schema cannot compare two arrays' lengths
    model_config = ConfigDict(json_schema_extra={
        "oneOf": [{"title": "one radius for all points", "required": ["radius"],
                   "properties": {"radius": {"type": "number"}, "radii": {"type": "null"}}},
                  {"title": "one radius per point", "required": ["radii"],
                   "properties": {"radii": {"type": "array"}, "radius": {"type": "null"}}}],
        "examples": [{"points": _EXAMPLE_POINTS, "radius": 0.05}, {"points": _EXAMPLE_POINTS, "radii": [0.05, 0.1]}]})


class EsdfRequest(_Request):
    """Distance to the nearest obstacle."""

    points: list[Vec3] = Field(description=POINTS_DOC, examples=[_EXAMPLE_POINTS])
    method: MethodName = Field(None, description=METHOD_DOC, examples=["bisection"])
    obstacles: ObstacleList = Field(None)

    model_config = ConfigDict(json_schema_extra={
        "examples": [{"points": _EXAMPLE_POINTS}, {"points": _EXAMPLE_POINTS, "method": "logit"},
                     {"points": _EXAMPLE_POINTS, "obstacles": [{"sphere": {"center": [0.3, 0.0, 0.5], "radius": 0.1}}]}]})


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


BOX_DOC = ("The distance (and with 'gradient' its gradient) on every node of a box: node (i, j, k) is lo + (hi - lo) "
           "* (i/(nx-1), j/(ny-1), k/(nz-1)) (an axis of one node: lo), world units, answered flat in C order (x "
           "slowest: index (i*ny + j)*nz + k). By default the scene's distance table answers (method 'table', where "
           "GET /scenes lists one: at grid speed, never more than the head's distance), else the scene's default "
           "method. With Accept: application/octet-stream: little-endian float32 with X-Shape: nx,ny,nz (with "
           "'gradient': nx,ny,nz,4, distance first), X-Distance-Method naming the method.")
BoxNodes = Annotated[list[WholeNumber], WithJsonSchema({"type": "array", "items": {"type": "integer", "minimum": 1,
                                                                                   "maximum": 4096},
                                                        "minItems": 3, "maxItems": 3})]


class BoxRequest(_Request):
    """A box query: the distance on a regular grid of nodes, as a planner asks for the space around its robot."""

    lo: Vec3 = Field(description="The box's lower corner [x, y, z], world units.", examples=[[-0.5, -0.5, 0.0]])
    hi: Vec3 = Field(description="The box's upper corner [x, y, z], world units; hi >= lo on every axis.",
                     examples=[[0.5, 0.5, 0.5]])
    shape: BoxNodes = Field(description="Nodes along x, y, z [nx, ny, nz], each 1 to 4096; at most the server's "
                                        "--max-box-nodes in all with the table (2,097,152 by default), its --max-points "
                                        "with the head.", examples=[[64, 64, 32]])
    gradient: bool = Field(False, description="Also answer the gradient at every node.")
    method: MethodName = Field(None, description=METHOD_DOC + " A box's default is 'table' where the scene has one.",
                               examples=["table"])
    obstacles: ObstacleList = Field(None)


class BoxResponse(BaseModel):
    distance: list[float] = Field(description="nx*ny*nz distances, C order (x slowest). " + DISTANCE_DOC)
    shape: list[int] = Field(description="[nx, ny, nz], as asked.")
    method: str = Field(description="The method that answered.")
    gradient: list[float] | None = Field(None, description=f"With 'gradient': nx*ny*nz*3 values, C order, [gx, gy, gz] "
                                                           f"per node. {SIGN}")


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
    # Added after 'k' (older clients ignore them): everything a client's SceneInfo holds, so that
    # listing the scenes is one request. gRPC's Scene message carries the same values.
    max_points: int = Field(description="The most points (or robot states) one request may carry on this server.",
                            examples=[100_000])
    default_params: dict[str, float] = Field(
        description="Every RMP parameter a motion request starts from (the scene's 'rmp', else the built-in "
                    "defaults), before its own 'params' overrides; units as in the /rmp 'params' schema.",
        examples=[{"goal_alpha": 1.5, "obstacle_r": 0.3, "dt": 0.02}])
    version: str = Field(description="The scene's version: a hash of its scene.json and weights. Every query answer "
                                     "carries it in the X-Scene-Version header, so a client cache can tell that its "
                                     "answers belong to another version.", examples=["3f2a9c0d41b7e6a5"])
    lipschitz: float | None = Field(description="A measured bound L on the distance's slope: |d(x) - d(y)| <= L |x - y| "
                                                "(scene.json distance.lipschitz; null where never measured).",
                                    examples=[3.7])
    table: dict[str, Any] | None = Field(None, description=(
        "The scene's distance table, the accelerated path of method 'table' and the box query (null: none): its "
        "resolution (nodes per axis), margin (world units, subtracted from the interpolated distance so that it never "
        "claims more clearance than the head), memory_bytes, its error against the head on held-out points (median, "
        "p99, max; world units), false_free_vs_head (the share of held-out points where it answers more than the "
        "head) and gradient_cosine_median_near. scene.json's distance.table has its rule."))
    metadata: dict[str, Any] = Field(description="The scene's scene.json, as GET /scenes/{scene} answers it (less "
                                                 "'serving').")


class LoadError(BaseModel):
    message: str = Field(description="Why the scene's files failed to load: the file and the field at fault.")
    at: float = Field(description="When the load failed, Unix time in seconds.")


class SceneServing(BaseModel):
    """How this server serves the scene now: the scenes directory is watched, and a scene whose files change
    is swapped without a restart (or kept, when the new files fail to load)."""

    version: str = Field(description="The version served (as GET /scenes 'version' and X-Scene-Version).")
    loaded_at: float = Field(description="When this version began to be served, Unix time in seconds.")
    last_error: LoadError | None = Field(description="The last load of the scene's files since then that failed "
                                                     "(the version above stays served); null when the files on "
                                                     "disk are what is served.")


class SceneMetadata(BaseModel):
    """The scene's scene.json: format_version, name, units, bounds, normalisation, trunk, head, radius_range,
    distance, rmp (default motion-policy parameters), provenance, metrics; and 'serving', which is not in
    scene.json: how this server serves it."""

    model_config = ConfigDict(extra="allow")
    name: str
    units: str
    format_version: int
    serving: SceneServing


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
    request_id: str | None = Field(None, description="On a 500 (a defect, never an answer to input): the id under which "
                                                     "the server logged the error; quote it in a report.")


# --- motion policies (POST /scenes/{scene}/rmp and /plan) ---------------------------------------

MOTION_UNITS = ("Positions and goals in world (scene) units, velocities in units/s, accelerations in units/s^2, "
                "dt in seconds.")
MOTION_SIGN = ("'gradient' is the gradient of the obstacle distance at the robot's position: it points AWAY from the "
               "nearest obstacle; the obstacle policy pushes along it. A zero gradient means no obstacle direction "
               "(the obstacle policy is then silent).")

_RMP_PARAM_ROLES: dict[str, str] = {
    "goal_alpha": "the goal attractor's acceleration far from the goal "
                  "(f_goal = goal_alpha s(goal - x) - goal_beta xd).",
    "goal_beta": "velocity damping of the attractor; cruise speed is goal_alpha/goal_beta.",
    "goal_c": "soft-normalisation scale of the attractor; its pull fades within ~goal_c ln2 of the goal.",
    "goal_weight": "the attractor's metric A_goal = w I (its say in resolve), w far from the goal.",
    "goal_weight_near": "w at the goal itself; w = goal_weight + (goal_weight_near - "
                        "goal_weight) exp(-|goal - x|^2 / (2 goal_sigma^2)).",
    "goal_sigma": "the width of that blend.",
    "obstacle_eta_rep": "repulsion at contact, alpha_rep(d) = eta_rep exp(-d/nu_rep).",
    "obstacle_nu_rep": "decay length of the repulsion.",
    "obstacle_eta_damp": "damping gain, alpha_damp(d) = eta_damp / (d/nu_damp + eps_damp); it brakes "
                         "only the velocity component toward the obstacle.",
    "obstacle_nu_damp": "length scale of the damping.",
    "obstacle_eps_damp": "caps the damping gain at eta_damp/eps_damp at contact.",
    "obstacle_c": "soft-normalisation scale of the obstacle force inside its metric.",
    "obstacle_r": "influence radius; the obstacle metric is exactly 0 for d > r. With the bisection "
                  "distance it may not exceed the top of the scene's trained radius range.",
    "dt": "control period of rollouts (/plan; ignored by /rmp, which returns an acceleration).",
}
#: Every RMP parameter with its range, unit and role (the fields of nerfgrad.motion.rmp.RmpParams, the
#: ranges its PARAM_RANGES; a test keeps the names equal).
RMP_PARAM_DOCS: dict[str, str] = {k: f"{PARAM_RANGES[k].describe()}: {role}" for k, role in _RMP_PARAM_ROLES.items()}

PARAMS_DOC = ("Overrides of the scene's default RMP parameters (GET /scenes/{scene} 'rmp'); omitted keys keep the "
              "scene's values. Unknown keys, non-numbers, NaN/inf and out-of-range values are rejected with 422 "
              "(field 'params' or 'params.<name>').")

#: Decoded as a plain JSON object so that nerfgrad.motion.rmp.RmpParams judges it (the rules gRPC applies too);
#: documented in OpenAPI with every key.
RmpParamsOverrides = Annotated[dict[str, Any] | None, WithJsonSchema({
    # null: no overrides, as the server reads it
    "type": ["object", "null"], "additionalProperties": False, "description": PARAMS_DOC,
    "properties": {k: {"type": "number", **_range_schema(PARAM_RANGES[k]), "description": v}
                   for k, v in RMP_PARAM_DOCS.items()},
    "examples": [{"obstacle_r": 0.25, "goal_alpha": 3.0}]})]

_VEC_DOC = "[x, y, z], "
_WHERE_DOC = (f" Within the scene's bounds grown by {MOTION_MARGIN:g} box size (its largest edge) on every side "
              "(GET /scenes/{scene} 'bounds'); 422 beyond, naming the field.")
_SPEED_DOC = f" Each component within +-{MAX_SPEED:g}."
_EX_POS, _EX_VEL, _EX_GOAL = [1.2, 1.2, 1.2], [0.0, -0.1, 0.0], [-1.2, -1.2, 1.2]


class RobotState(_Request):
    """One point robot: where it is, how fast it moves and where it goes."""

    position: Vec3 = Field(description=_VEC_DOC + "world units." + _WHERE_DOC, examples=[_EX_POS])
    velocity: Vel3 | None = Field(None, description=_VEC_DOC + "units/s. Default: at rest [0, 0, 0]." + _SPEED_DOC,
                                  examples=[_EX_VEL])
    goal: Vec3 = Field(description=_VEC_DOC + "world units." + _WHERE_DOC, examples=[_EX_GOAL])


class RmpRequest(_Request):
    """One robot (position, velocity, goal) or many ('states'), never both; optional parameter overrides."""

    position: Vec3 | None = Field(None, description=_VEC_DOC + "world units (one robot)." + _WHERE_DOC,
                                  examples=[_EX_POS])
    velocity: Vel3 | None = Field(None, description=_VEC_DOC + "units/s (one robot). Default: at rest." + _SPEED_DOC,
                                  examples=[_EX_VEL])
    goal: Vec3 | None = Field(None, description=_VEC_DOC + "world units (one robot)." + _WHERE_DOC, examples=[_EX_GOAL])
    states: list[RobotState] | None = Field(None, description="Many robots, evaluated in one batched call (at most "
                                                              "the server's max points).")
    params: RmpParamsOverrides = Field(None)
    obstacles: ObstacleList = Field(None)

    # one robot or many, never both, as the service rules (a null counts as absent)
    model_config = ConfigDict(json_schema_extra={"oneOf": [
        {"title": "one robot", "required": ["position", "goal"],
         "properties": {"position": {"type": "array"}, "goal": {"type": "array"}, "states": {"type": "null"}}},
        {"title": "many robots", "required": ["states"],
         "properties": {"states": {"type": "array", "minItems": 1}, "position": {"type": "null"},
                        "velocity": {"type": "null"}, "goal": {"type": "null"}}}], "examples": [
        {"position": _EX_POS, "velocity": _EX_VEL, "goal": _EX_GOAL},
        {"states": [{"position": _EX_POS, "goal": _EX_GOAL}, {"position": [0.0, 1.0, 0.8], "velocity": [0.2, 0.0, 0.0],
                                                             "goal": [0.0, -1.0, 0.8]}],
         "params": {"obstacle_r": 0.25}}]})


class RmpResponse(BaseModel):
    """For one robot: a vector, a number and a vector. For 'states': one row per state, in request order."""

    acceleration: list[float] | list[list[float]] = Field(
        description="The resolved RMP's acceleration, units/s^2: apply it for one control period.",
        examples=[[-0.8, -0.9, 0.4]])
    distance: float | list[float] = Field(description="The obstacle distance the policy used, world units.",
                                          examples=[0.21])
    gradient: list[float] | list[list[float]] = Field(description="The distance gradient the policy used. " + MOTION_SIGN,
                                                      examples=[[0.1, 0.2, 0.97]])


STATUS_DOC = ("'reached': within 'tolerance' of the goal and slower than 0.1 units/s; 'collided': the distance reached "
              "the scene's collision threshold (0 for the logit distance; for the bisection distance its floor, "
              "just above the smallest trained radius: the robot is within that radius of an obstacle); 'stalled': "
              "no progress of 0.01 units toward the goal in 5 s; 'max_steps': out of steps.")


class PlanRequest(_Request):
    """A server-side rollout: semi-implicit Euler (v += a dt; x += v dt) from rest at 'start'."""

    start: Vec3 = Field(description=_VEC_DOC + "world units." + _WHERE_DOC, examples=[_EX_POS])
    goal: Vec3 = Field(description=_VEC_DOC + "world units." + _WHERE_DOC, examples=[_EX_GOAL])
    dt: float | None = Field(None, description=f"Control period, {DT_RANGE.describe()}. Default: the parameters' "
                                               "'dt'.", examples=[0.02], json_schema_extra=_range_schema(DT_RANGE))
    max_steps: WholeNumber | None = Field(None, description=f"Most control steps, 0..{MAX_STEPS}. Default 2000. The "
                                                    "rollout's estimated cost must also fit the server's budget "
                                                    "(413 beyond).", examples=[2000],
                                  json_schema_extra=_bounded(0, MAX_STEPS))
    tolerance: float | None = Field(None, description=f"Goal tolerance, {TOLERANCE_RANGE.describe()}. Default 0.05.",
                                    examples=[0.05], json_schema_extra=_range_schema(TOLERANCE_RANGE))
    params: RmpParamsOverrides = Field(None)
    guide: Literal["grid", "none"] | None = Field(
        None, description="'grid' (default): the goal attractor follows a shortest clear path on a grid of the "
                          "scene's own distance, around faces where the pure RMP would stall; the obstacle policy "
                          "still reacts to the distance and gradient at every step. 'none': the pure reactive RMP.",
        examples=["grid"])
    obstacles: ObstacleList = Field(None, description=OBSTACLES_DOC + " They stay where they are for the whole "
                                                                      "rollout; the guide's path goes around them.")

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"start": _EX_POS, "goal": _EX_GOAL},
        {"start": _EX_POS, "goal": _EX_GOAL, "dt": 0.02, "max_steps": 1500, "tolerance": 0.05,
         "params": {"goal_alpha": 3.0}}]})


class PlanResponse(BaseModel):
    """The rollout's states t = 0..steps, the accelerations applied between them, and a summary."""

    status: str = Field(description=STATUS_DOC, examples=["reached"])
    positions: list[list[float]] = Field(description="(steps+1, 3) world units, the state at each control step.")
    velocities: list[list[float]] = Field(description="(steps+1, 3) units/s.")
    accelerations: list[list[float]] = Field(description="(steps, 3) units/s^2, applied from state t to t+1.")
    distance: list[float] = Field(description="(steps+1,) the obstacle distance at each position, world units.")
    min_clearance: float = Field(description="The smallest of 'distance', world units.", examples=[0.12])
    path_length: float = Field(description="Length of the path, world units.", examples=[3.9])
    steps: int = Field(description="Control steps taken.", examples=[412])
