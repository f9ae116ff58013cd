"""Request validation shared by every protocol, and the typed errors it raises.

REST (api/rest.py) and gRPC (api/grpc.py) decode their wire formats into numpy arrays and plain
values, then call these functions; a rule lives here once and both protocols enforce it
identically. Each error class carries the HTTP status and the gRPC status-code name it maps to,
so an adapter's error mapping is one attribute lookup:

=================  ====  ==================  ==========================================
error              HTTP  gRPC                when
=================  ====  ==================  ==========================================
InvalidArgument    422   INVALID_ARGUMENT    wrong shape, NaN/inf, a number out of range
NonFiniteAnswer    422   INVALID_ARGUMENT    the answer would hold NaN or inf (not sent)
NotFound           404   NOT_FOUND           unknown scene
TooLarge           413   RESOURCE_EXHAUSTED  too many points, body/message too large, a
                                             request whose estimated cost is over budget
Overloaded         503   UNAVAILABLE         the scene's queue is full: retry later
=================  ====  ==================  ==========================================

Overloaded maps to UNAVAILABLE (not RESOURCE_EXHAUSTED) because it is transient and clients
retry UNAVAILABLE and 503 alike. All lengths are world (scene) units.

Every number a request carries has both bounds here (docs/architecture.md, "Bounds", lists
them with their units): query points and velocities within :data:`MAX_COORDINATE`; motion
positions, starts and goals within the scene's box grown by :data:`MOTION_MARGIN` box sizes
(:func:`motion_box`); radii within the scene's trained range; the motion parameters, ``dt``,
``tolerance`` and ``max_steps`` within the ranges of :mod:`nerfgrad.motion.rmp` (the math's own
module, which may import nothing of the service: re-exported here, the one source); and a
request's estimated cost (:func:`query_cost`, :func:`rollout_cost`) within the server's budget
(:class:`Limits`), checked before anything is allocated for it. An answer is checked too
(:func:`check_answer`): nothing non-finite is ever sent.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

import numpy as np

# the motion bounds live with the math (which imports nothing of the service); re-exported here,
# where the REST schema and the docs read every bound
from nerfgrad.motion.rmp import DT_RANGE, MAX_STEPS, PARAM_RANGES, TOLERANCE_RANGE, Range  # noqa: F401
from nerfgrad.obstacles import KINDS as OBSTACLE_KINDS
from nerfgrad.obstacles import Cloud, Obstacles, quaternion_matrix, tree_work
from nerfgrad.scene import METHODS, SCENE_NAME_RE, Scene, SceneError
from nerfgrad.scene import check_scene_name as scene_name_rule
from nerfgrad.settings import check, setting
from nerfgrad.table import TABLE_METHOD

log = logging.getLogger("nerfgrad")

#: The largest |coordinate| of a query point (world units) and |component| of a velocity
#: (units/s). Why a fixed bound, not one relative to the scene: it keeps every answer finite in
#: float32 whatever the scene (a distance outside the box grows like |x - box|, so points near
#: float32's limit, ~3e38, would get an infinite one), and no planner asks about a point a
#: million units away. Scene boxes lie well inside it.
MAX_COORDINATE = 1e6
MAX_SPEED = 1e6
#: Motion requests' positions, starts and goals lie within the scene's box grown on every side by
#: this many box sizes (the box's largest edge): room to start and end outside the scanned
#: region, and no room for a goal so far away that following it means nothing.
MOTION_MARGIN = 1.0


class ServiceError(Exception):
    """Base of the errors a request can cause. ``detail`` is meant for the caller; ``field`` names
    the offending request field where there is one."""

    http_status: ClassVar[int] = 500
    grpc_code: ClassVar[str] = "INTERNAL"
    title: ClassVar[str] = "Internal error"

    def __init__(self, detail: str, *, field: str | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.field = field


class InvalidArgument(ServiceError):
    http_status, grpc_code, title = 422, "INVALID_ARGUMENT", "Invalid argument"


class NonFiniteAnswer(InvalidArgument):
    """The answer would hold NaN or inf: it is not sent. Every input is bounded so that this
    cannot happen; should it all the same, the request (not the server) is where the arithmetic
    broke down, so it is a 4xx naming the answer's field, logged once (:func:`check_answer`)."""

    title = "Answer not finite"


class NotFound(ServiceError):
    http_status, grpc_code, title = 404, "NOT_FOUND", "Not found"


class TooLarge(ServiceError):
    http_status, grpc_code, title = 413, "RESOURCE_EXHAUSTED", "Request too large"


class Overloaded(ServiceError):
    http_status, grpc_code, title = 503, "UNAVAILABLE", "Overloaded"

    def __init__(self, detail: str, *, retry_after_s: int = 1) -> None:
        super().__init__(detail)
        self.retry_after_s = retry_after_s


@dataclass(frozen=True)
class Limits:
    """Per-request limits. ``max_points`` bounds one request's batch (the engine is sized for
    100,000); ``max_body_bytes`` bounds what a transport reads before parsing (16 MiB fits
    100,000 points as JSON). ``max_request_evaluations`` and ``max_request_bytes`` are the budget
    of :func:`check_cost`; their defaults admit every request the other limits admit on a scene
    of up to ~60 bisection steps (a 100,000-step rollout: ~1e8 evaluations, ~400 MB), so they
    bind where an operator lowers them or raises ``max_points``."""

    max_points: int = setting(100_000, min=1, unit="points",
                              help="most points in one request (413 / RESOURCE_EXHAUSTED beyond)")
    max_body_bytes: int = setting(16 * 1024 * 1024, min=1, unit="bytes",
                                  help="largest HTTP request body read before parsing (413 beyond)")
    max_box_nodes: int = setting(2_097_152, min=1, max=1 << 27, unit="nodes",
                                 help="most nodes of one box query answered from a scene's distance table (128^3 by "
                                      "default; a box answered by the head is held to --max-points); 413 / "
                                      "RESOURCE_EXHAUSTED beyond")
    max_obstacles: int = setting(10_000, min=0, max=1_000_000, unit="shapes",
                                 help="most live obstacles (spheres, boxes, capsules and point clouds) one request or "
                                      "Plan-stream message may carry (413 / RESOURCE_EXHAUSTED beyond)")
    max_obstacle_points: int = setting(1_000_000, min=0, max=100_000_000, unit="points",
                                       help="most points of all the 'points' obstacles (point clouds) of one request "
                                            "together (413 / RESOURCE_EXHAUSTED beyond)")
    max_request_evaluations: int = setting(
        200_000_000, min=1, unit="point evaluations",
        help="the most work one request may cost by its estimate (one network pass over one point is one "
             "evaluation; a rollout step also counts its policy overhead): 413 / RESOURCE_EXHAUSTED beyond, "
             "before any work")
    max_request_bytes: int = setting(1024 * 1024 * 1024, min=1, unit="bytes",
                                     help="the most memory one request may hold by its estimate (its arrays, "
                                          "histories and encoded answer): 413 / RESOURCE_EXHAUSTED beyond, before "
                                          "any allocation")

    def __post_init__(self) -> None:
        check(self)


def check_scene_name(name: str) -> str:
    """The scene rule of :func:`nerfgrad.scene.check_scene_name`, as a request error: a name that
    cannot be a scene is simply not found (it never touches a path)."""
    try:
        return scene_name_rule(name)
    except SceneError:
        raise NotFound(f"no scene named {name!r} (scene names match {SCENE_NAME_RE.pattern})", field="scene") from None


def _first_bad(bad: np.ndarray) -> str:
    idx = np.argwhere(bad)[0]
    return "".join(f"[{int(i)}]" for i in idx)


def check_points(points: Any, limits: Limits, field: str = "points", bound: float = MAX_COORDINATE,
                 unit: str = "world units") -> np.ndarray:
    """Return the points as a C-contiguous float32 (N,3) array, 1 <= N <= limits.max_points, all
    finite and within +-``bound`` (``unit``: for the message; velocities pass MAX_SPEED, units/s).

    The bound is checked on the values as sent (a JSON list is read as float64), before the
    float32 rounding that could pull 1000000.01 down to 1e6."""
    if isinstance(points, (list, tuple)) and len(points) <= min(_FEW, limits.max_points) and _few_in_bounds(points, bound):
        return np.array(points, dtype=np.float32)  # a control tick's one point: no float64 pass
    if isinstance(points, (list, tuple)):
        n = len(points)
        if n > limits.max_points:
            raise TooLarge(f"{n} points in '{field}', more than the limit of {limits.max_points}", field=field)
        try:
            arr = np.asarray(points, dtype=np.float64)
        except (ValueError, TypeError) as e:
            raise InvalidArgument(f"'{field}' must be a list of [x, y, z] triples of numbers ({e})", field=field) from e
    elif isinstance(points, np.ndarray):
        arr = points
    else:
        raise InvalidArgument(f"'{field}' must be a list of [x, y, z] triples, got {type(points).__name__}", field=field)
    if arr.ndim >= 1 and arr.shape[0] == 0:
        raise InvalidArgument(f"'{field}' is empty: give at least one point", field=field)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidArgument(f"'{field}' must have shape (N, 3), got {list(arr.shape)}", field=field)
    n = arr.shape[0]
    if n > limits.max_points:
        raise TooLarge(f"{n} points in '{field}', more than the limit of {limits.max_points}", field=field)
    ok = np.abs(arr) <= bound  # False for NaN and inf too: one pass when all is well
    if not ok.all():
        finite = np.isfinite(arr)
        if not finite.all():
            raise InvalidArgument(f"{field}{_first_bad(~finite)} is not finite (NaN or inf)", field=field)
        value = float(arr[np.unravel_index(np.argmax(~ok), arr.shape)])
        raise InvalidArgument(f"{field}{_first_bad(~ok)} = {value:g} is beyond the bound of +-{bound:g} {unit}",
                              field=field)
    # float32 (exact within the bound), contiguous, aligned and writeable: torch takes it without
    # a copy or a read-only warning
    return np.require(arr.astype(np.float32, copy=False), np.float32, ["C_CONTIGUOUS", "ALIGNED", "WRITEABLE"])


#: lists of at most this many points are checked in plain Python first (a control tick sends one
#: position, one velocity and gets one target: six numpy passes each cost more than the check)
_FEW = 4


def _few_in_bounds(points: list | tuple, bound: float) -> bool:
    """Whether every entry is an [x, y, z] of Python ints or floats within +-``bound``; False
    sends the points down the general path, which also words the error (a NaN fails ``<=``)."""
    for p in points:
        if type(p) not in (list, tuple) or len(p) != 3:
            return False
        for v in p:
            if type(v) not in (float, int) or not abs(v) <= bound:
                return False
    return len(points) > 0


def check_radii(scene: Scene, n: int, radius: float | None = None,
                radii: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """Exactly one of ``radius`` (all points) or ``radii`` (one per point); all finite and inside
    the scene's trained radius range (world units). Returns float32 (N,)."""
    lo, hi = scene.radius_range.world
    rng = f"the scene's trained range [{lo:g}, {hi:g}] ({scene.units})"
    if (radius is None) == (radii is None):
        raise InvalidArgument("give exactly one of 'radius' (one for all points) or 'radii' (one per point)",
                              field="radius")
    if radius is not None:
        if isinstance(radius, bool) or not isinstance(radius, (int, float, np.floating)) or not math.isfinite(radius):
            raise InvalidArgument(f"'radius' must be a finite number, got {radius!r}", field="radius")
        if not lo <= float(radius) <= hi:
            raise InvalidArgument(f"radius {float(radius):g} is outside {rng}", field="radius")
        return np.full(n, radius, dtype=np.float32)
    try:
        r = np.asarray(radii, dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise InvalidArgument(f"'radii' must be a list of numbers ({e})", field="radii") from e
    if r.shape != (n,):
        raise InvalidArgument(f"'radii' must have one value per point ({n}), got shape {list(r.shape)}", field="radii")
    finite = np.isfinite(r)
    if not finite.all():
        raise InvalidArgument(f"radii{_first_bad(~finite)} is not finite", field="radii")
    out = (r < lo) | (r > hi)
    if out.any():
        i = int(np.argmax(out))
        raise InvalidArgument(f"radii[{i}] = {r[i]:g} is outside {rng}", field="radii")
    return r.astype(np.float32)


def check_method(scene: Scene, method: str | None) -> str:
    """The distance method to use: the request's, or the scene's default when none is given."""
    if method is None or method == "":
        return scene.distance.method
    if method == TABLE_METHOD:
        if scene.table is None:
            raise InvalidArgument(f"scene {scene.name!r} has no distance table for method 'table' (its owner makes "
                                  f"one with `nerfgrad table {scene.name}`)", field="method")
        return method
    if method not in METHODS:
        raise InvalidArgument(f"unknown distance method {method!r}; expected one of {list(METHODS) + [TABLE_METHOD]}",
                              field="method")
    return method


# --- box queries -----------------------------------------------------------------------------

#: The most nodes along one axis of a box query.
MAX_BOX_AXIS = 4096


def box_method(scene: Scene, method: str | None) -> str:
    """A box query's method: the request's, else the scene's table where it has one (the box is
    what the accelerated path is for), else the scene's default."""
    if method is None or method == "":
        return TABLE_METHOD if scene.table is not None else scene.distance.method
    return check_method(scene, method)


def check_box(lo: Any, hi: Any, shape: Any, limits: Limits, method: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """(lo, hi, shape) of a box query, checked: corners of three finite coordinates within
    +-MAX_COORDINATE with lo <= hi on every axis, three whole node counts in [1, MAX_BOX_AXIS],
    and at most ``limits.max_box_nodes`` nodes with the table (``limits.max_points`` with the
    head, whose cost per point is the point queries')."""
    corners = []
    for name, v in (("lo", lo), ("hi", hi)):
        a = np.asarray(v, dtype=np.float64) if isinstance(v, (list, tuple, np.ndarray)) else None
        if a is None or a.shape != (3,):
            raise InvalidArgument(f"'{name}' must be three numbers [x, y, z] (world units)", field=name)
        if not np.isfinite(a).all() or (np.abs(a) > MAX_COORDINATE).any():
            raise InvalidArgument(f"'{name}' must be finite and within +-{MAX_COORDINATE:g}", field=name)
        corners.append(a)
    if (corners[0] > corners[1]).any():
        axis = "xyz"[int(np.argmax(corners[0] > corners[1]))]
        raise InvalidArgument(f"'lo' must not exceed 'hi' on any axis ({axis} does)", field="lo")
    if (not isinstance(shape, (list, tuple)) or len(shape) != 3
            or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) for n in shape)):
        raise InvalidArgument("'shape' must be three whole node counts [nx, ny, nz]", field="shape")
    dims = tuple(int(n) for n in shape)
    if not all(1 <= n <= MAX_BOX_AXIS for n in dims):
        raise InvalidArgument(f"every node count of 'shape' must be in [1, {MAX_BOX_AXIS}], got {list(dims)}",
                              field="shape")
    n = dims[0] * dims[1] * dims[2]
    cap, flag = ((limits.max_box_nodes, "--max-box-nodes") if method == TABLE_METHOD
                 else (limits.max_points, "--max-points, as the head answers it"))
    if n > cap:
        raise TooLarge(f"a box of {n:,} nodes is more than this server's limit of {cap:,} ({flag})", field="shape")
    return corners[0], corners[1], dims  # type: ignore[return-value]


# --- live obstacles ---------------------------------------------------------------------------

#: The fields of each obstacle kind: (name, "vec3" | "size" | "quaternion" | "points", required).
OBSTACLE_FIELDS: dict[str, tuple[tuple[str, str, bool], ...]] = {
    "sphere": (("center", "vec3", True), ("radius", "size", True)),
    "box": (("center", "vec3", True), ("half_extents", "size3", True), ("rotation", "quaternion", False)),
    "capsule": (("a", "vec3", True), ("b", "vec3", True), ("radius", "size", True)),
    "points": (("points", "points", True), ("radius", "size", False)),
}
#: A quaternion whose length is outside this range is refused rather than normalised: it is more
#: likely a mistake (a zero, a rotation vector, degrees) than a rounding error.
QUATERNION_NORM = (1e-3, 1e3)
_EYE = np.eye(3)


def _fname(at: tuple[str, int, str, str]) -> str:
    """The field name of (list field, index, kind, name), e.g. ``obstacles[2].sphere.radius``: built
    only for an error, since a request may carry thousands of valid fields."""
    field, i, kind, name = at
    return f"{field}[{i}].{kind}.{name}"


def _refuse(at: tuple[str, int, str, str], why: str) -> InvalidArgument:
    f = _fname(at)
    return InvalidArgument(why.replace("FIELD", f), field=f)


def _number(v: Any, at: tuple[str, int, str, str], lo: float, hi: float, what: str) -> float:
    if type(v) is not float and (isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))):
        raise _refuse(at, f"'FIELD' must be a number ({what}), got {type(v).__name__}")
    f = float(v)
    if not lo <= f <= hi:  # False for NaN too
        if not math.isfinite(f):
            raise _refuse(at, "'FIELD' is not finite (NaN or inf)")
        raise _refuse(at, f"'FIELD' = {f:g} is outside [{lo:g}, {hi:g}] ({what})")
    return f


def _vector(v: Any, at: tuple[str, int, str, str], n: int, lo: float, hi: float, what: str) -> list[float]:
    """``n`` numbers within [lo, hi], as floats. Plain Python, not numpy: a request may carry
    thousands of these three-vectors, where numpy's per-call cost would be most of the work."""
    if isinstance(v, np.ndarray):
        v = v.tolist() if v.ndim == 1 else None
    if not isinstance(v, (list, tuple)) or len(v) != n:
        got = f"{len(v)} values" if isinstance(v, (list, tuple)) else type(v).__name__
        raise _refuse(at, f"'FIELD' must be {n} numbers ({what}), got {got}")
    out = []
    for i, e in enumerate(v):
        if type(e) is not float and (isinstance(e, bool) or not isinstance(e, (int, float, np.integer, np.floating))):
            raise _refuse(at, f"'FIELD' must be {n} numbers ({what}), got {type(e).__name__} at [{i}]")
        f = float(e)
        if not lo <= f <= hi:  # False for NaN too
            if not math.isfinite(f):
                raise _refuse(at, f"FIELD[{i}] is not finite (NaN or inf)")
            raise _refuse(at, f"FIELD[{i}] = {f:g} is outside [{lo:g}, {hi:g}] ({what})")
        out.append(f)
    return out


_KNOWN = {kind: frozenset(name for name, _, _ in rules) for kind, rules in OBSTACLE_FIELDS.items()}


def check_obstacles(raw: Any, limits: Limits, field: str = "obstacles") -> Obstacles | None:
    """A request's live obstacles as an :class:`~nerfgrad.obstacles.Obstacles`, or None (none given,
    or an empty list). ``raw`` is a list of one-key mappings, the key the shape's kind
    (:data:`OBSTACLE_FIELDS`), as JSON gives them and the gRPC adapter decodes them (a cloud's
    points may be an (P, 3) array); an Obstacles passes through.

    Bounds: at most ``limits.max_obstacles`` shapes and ``limits.max_obstacle_points`` cloud points
    (TooLarge beyond); coordinates within +-MAX_COORDINATE, radii and half extents in [0,
    MAX_COORDINATE] world units, a rotation a quaternion (w, x, y, z) of length within
    :data:`QUATERNION_NORM` (normalised here). Every error names its field, e.g.
    ``obstacles[2].sphere.radius``."""
    if raw is None or isinstance(raw, Obstacles):
        return None if raw is None or raw.empty else raw
    if not isinstance(raw, (list, tuple)):
        raise InvalidArgument(f"'{field}' must be a list of shapes, got {type(raw).__name__}", field=field)
    if len(raw) > limits.max_obstacles:
        raise TooLarge(f"{len(raw)} obstacles, more than this server's limit of {limits.max_obstacles} "
                       "(--max-obstacles)", field=field)
    if not raw:
        return None
    spheres: list[tuple[list[float], float]] = []
    boxes: list[tuple[list[float], list[float], np.ndarray]] = []
    capsules: list[tuple[list[float], list[float], float]] = []
    clouds: list[Cloud] = []
    cloud_points = 0
    C = MAX_COORDINATE
    for i, item in enumerate(raw):
        if not isinstance(item, dict) or len(item) != 1 or next(iter(item)) not in OBSTACLE_FIELDS:
            here = f"{field}[{i}]"
            got = list(item) if isinstance(item, dict) else type(item).__name__
            raise InvalidArgument(f"'{here}' must be an object with exactly one of the keys {list(OBSTACLE_KINDS)}, "
                                  f"got {got}", field=here)
        kind, body = next(iter(item.items()))
        if not isinstance(body, dict):
            raise InvalidArgument(f"'{field}[{i}].{kind}' must be an object", field=f"{field}[{i}].{kind}")
        extra = body.keys() - _KNOWN[kind]
        if extra:
            first = sorted(extra)[0]
            raise _refuse((field, i, kind, first), f"'{field}[{i}].{kind}' has unknown fields {sorted(extra)}; a "
                                                   f"{kind} takes {sorted(_KNOWN[kind])}")
        vals: dict[str, Any] = {}
        for name, rule, required in OBSTACLE_FIELDS[kind]:
            at, v = (field, i, kind, name), body.get(name)
            if v is None:
                if required:
                    raise _refuse(at, "'FIELD' is required")
                continue
            if rule == "vec3":
                vals[name] = _vector(v, at, 3, -C, C, "world units")
            elif rule == "size":
                vals[name] = _number(v, at, 0.0, C, "world units")
            elif rule == "size3":
                vals[name] = _vector(v, at, 3, 0.0, C, "world units")
            elif rule == "quaternion":
                q = _vector(v, at, 4, -C, C, "a quaternion w, x, y, z")
                n = math.sqrt(sum(c * c for c in q))
                if not QUATERNION_NORM[0] <= n <= QUATERNION_NORM[1]:
                    raise _refuse(at, f"'FIELD' has length {n:g}: a rotation is a unit quaternion [w, x, y, z]")
                vals[name] = [c / n for c in q]
            else:  # points
                f = _fname(at)
                room = limits.max_obstacle_points - cloud_points
                n_given = len(v) if isinstance(v, (list, tuple, np.ndarray)) else 0
                if isinstance(v, (list, tuple)) and n_given <= room and any(
                        type(e) is bool for row in v if isinstance(row, (list, tuple)) for e in row):
                    raise InvalidArgument(f"'{f}' must be a list of [x, y, z] triples of numbers, not booleans",
                                          field=f)
                if n_given > room:
                    raise TooLarge(f"the point-cloud obstacles hold more than this server's limit of "
                                   f"{limits.max_obstacle_points:,} points together (--max-obstacle-points)", field=f)
                vals[name] = check_points(v, Limits(max_points=max(1, room)), f).astype(np.float64)
                cloud_points += len(vals[name])
        if kind == "sphere":
            spheres.append((vals["center"], vals["radius"]))
        elif kind == "box":
            rot = quaternion_matrix(vals["rotation"]) if "rotation" in vals else _EYE
            boxes.append((vals["center"], vals["half_extents"], rot))
        elif kind == "capsule":
            capsules.append((vals["a"], vals["b"], vals["radius"]))
        else:
            clouds.append(Cloud(vals["points"], vals.get("radius", 0.0)))

    def stack(rows: list, k: int, shape: tuple[int, ...]) -> np.ndarray:
        return np.array([r[k] for r in rows], dtype=np.float64).reshape(-1, *shape)

    return Obstacles(sphere_center=stack(spheres, 0, (3,)), sphere_radius=stack(spheres, 1, ()),
                     box_center=stack(boxes, 0, (3,)), box_half=stack(boxes, 1, (3,)),
                     box_rotation=stack(boxes, 2, (3, 3)), capsule_a=stack(capsules, 0, (3,)),
                     capsule_b=stack(capsules, 1, (3,)), capsule_radius=stack(capsules, 2, ()), clouds=tuple(clouds))


# --- motion positions ------------------------------------------------------------------------

def motion_box(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), world units: where motion positions, starts and goals may lie, the scene's box
    grown on every side by MOTION_MARGIN times its largest edge (Lego's [-1.5, 1.5]^3: [-4.5, 4.5]^3).
    Read-only arrays, made once per box (a Plan stream checks two points a tick against it)."""
    return _motion_box(tuple(scene.bounds.lo), tuple(scene.bounds.hi))


@functools.lru_cache(maxsize=256)
def _motion_box(lo3: tuple[float, ...], hi3: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo3, dtype=np.float64), np.asarray(hi3, dtype=np.float64)
    grow = MOTION_MARGIN * float((hi - lo).max())
    lo, hi = lo - grow, hi + grow
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


def check_in_motion_box(scene: Scene, points: np.ndarray, field: str) -> np.ndarray:
    """``points`` (N,3), already through :func:`check_points`, or InvalidArgument naming ``field``
    when one lies outside :func:`motion_box`."""
    lo, hi = motion_box(scene)
    if len(points) <= _FEW:  # a tick's point or two: plain Python over the rows
        lo3, hi3 = lo.tolist(), hi.tolist()
        if all(a <= v <= b for row in points.tolist() for v, a, b in zip(row, lo3, hi3)):
            return points
    out = (points < lo) | (points > hi)
    if out.any():
        i = int(np.argmax(out.any(1)))
        box = f"[{', '.join(f'{v:g}' for v in lo)}] .. [{', '.join(f'{v:g}' for v in hi)}]"
        raise InvalidArgument(f"{field}[{i}] = {[round(float(v), 6) for v in points[i]]} is outside the region motion "
                              f"requests may use: the scene's bounds plus {MOTION_MARGIN:g} box size on every side, "
                              f"{box} ({scene.units})", field=field)
    return points


# --- cost estimates --------------------------------------------------------------------------

#: Estimated bytes one query point holds at its peak: the decoded request (a JSON list of three
#: numbers is ~160 B of Python objects), the float32 arrays in and out, the engine's share of a
#: chunk, and the encoded answer.
QUERY_BYTES_PER_POINT = 512
#: Estimated bytes one rollout step holds: the four per-step history tensors (~1.4-3 KB measured,
#: Python objects included) and the step's share of the encoded trajectory.
ROLLOUT_BYTES_PER_STEP = 4096
#: A rollout step's work besides its one distance and gradient: the policy, the integration and
#: the batcher's round trip (~0.4 ms on the reference 2-vCPU machine, where one point evaluation
#: costs ~0.5 us: docs/benchmarks.md).
ROLLOUT_STEP_EVALUATIONS = 1000
#: Bytes per guide-grid node that a path search holds (Dijkstra's distances and predecessors,
#: the shortcut's samples); its work is one evaluation per node.
GUIDE_BYTES_PER_NODE = 64


@dataclass(frozen=True)
class Cost:
    """What a request is estimated to cost before it runs: ``evaluations`` (network passes over
    one point; the time estimate) and ``bytes`` (the memory it holds at its peak)."""

    evaluations: int
    bytes: int


def passes_per_point(scene: Scene, kind: str, method: str) -> int:
    """Network passes one point of a query costs: occupancy 1; esdf 1 (logit) or the bisection's
    steps; gradient 3 (a forward with its tape, and a backward of about twice its cost) plus, for
    the bisection distance, its steps."""
    if kind == "occupancy":
        return 1
    if method == TABLE_METHOD:
        return 1  # eight table reads per point: far under one network pass, counted as one
    steps = scene.distance.bisection_steps if method == "bisection" else 0
    if kind == "esdf":
        return max(1, steps)
    return 3 + steps


def query_cost(scene: Scene, kind: str, n: int, method: str | None = None) -> Cost:
    """A geometry query's cost: ``n`` points of ``kind`` ("occupancy", "esdf", "gradient"), with
    ``method`` (None: the scene's default)."""
    m = scene.distance.method if method is None else method
    return Cost(n * passes_per_point(scene, kind, m), n * QUERY_BYTES_PER_POINT)


def rollout_cost(scene: Scene, steps: int, guide: str, guide_nodes: int = 0) -> Cost:
    """A rollout's cost: ``steps`` + 1 policy evaluations of one robot on the scene's default
    distance, plus, with ``guide`` "grid", one path search over ``guide_nodes`` grid nodes."""
    per_step = passes_per_point(scene, "gradient", scene.distance.method) + ROLLOUT_STEP_EVALUATIONS
    nodes = guide_nodes if guide == "grid" else 0
    return Cost((steps + 1) * per_step + nodes, (steps + 1) * ROLLOUT_BYTES_PER_STEP + nodes * GUIDE_BYTES_PER_NODE)


#: Point evaluations (one network pass over one point, ~0.4 us here) that one point-shape pair of
#: a dense obstacle (sphere, box, capsule) costs, and that one k-d tree lookup costs per level of
#: a cloud's tree (log2 P levels); bytes a cloud point holds (its float64 copy and its tree).
#: Measured on the reference 2-core machine: a sphere pair 30 ns, a capsule pair 70 ns, a box pair
#: 350-450 ns; a lookup 1.1 us in a 10^4-point tree, 5.3 us in a 10^6-point one; a tree's build
#: 25-40 ns per P log2 P.
OBSTACLE_PAIR_EVALUATIONS = 1.0
CLOUD_LEVEL_EVALUATIONS = 0.5
CLOUD_BYTES_PER_POINT = 64


def obstacle_cost(obstacles: Obstacles | None, n: int) -> Cost:
    """What merging ``obstacles`` into an answer for ``n`` points costs: the dense shapes' pairs,
    one tree lookup per point and cloud, and each cloud's tree built once."""
    if obstacles is None:
        return Cost(0, 0)
    work = n * obstacles.shapes * OBSTACLE_PAIR_EVALUATIONS
    for c in obstacles.clouds:
        work += n * math.log2(len(c.points) + 1) * CLOUD_LEVEL_EVALUATIONS + tree_work(len(c.points))
    return Cost(math.ceil(work), obstacles.cloud_points * CLOUD_BYTES_PER_POINT + n * 64)


def plus(a: Cost, b: Cost) -> Cost:
    return Cost(a.evaluations + b.evaluations, a.bytes + b.bytes)


def check_cost(cost: Cost, limits: Limits, field: str, what: str) -> None:
    """TooLarge (413 / RESOURCE_EXHAUSTED, naming ``field``) when ``cost`` is over either budget."""
    for amount, budget, unit, flag in ((cost.evaluations, limits.max_request_evaluations, "point evaluations",
                                        "--max-request-evaluations"),
                                       (cost.bytes, limits.max_request_bytes, "bytes", "--max-request-bytes")):
        if amount > budget:
            raise TooLarge(f"{what} is estimated to cost {amount:,} {unit}, more than this server's budget of "
                           f"{budget:,} ({flag}): ask for less", field=field)


# --- answers ---------------------------------------------------------------------------------

def check_answer(what: str, **arrays: Any) -> None:
    """NonFiniteAnswer when any of ``arrays`` (named by their answer field) holds NaN or inf, logged
    once here; ``what`` says which request (scene and query) for the log."""
    for name, value in arrays.items():
        a = np.asarray(value)
        finite = np.isfinite(a)
        if not finite.all():
            where = _first_bad(~finite) if a.ndim else ""
            log.warning("refused to send a non-finite answer: %s, %s%s = %s", what, name, where,
                        a[np.unravel_index(np.argmax(~finite), a.shape)] if a.ndim else a)
            raise NonFiniteAnswer(f"the answer's '{name}'{where} is not finite (NaN or inf), so it was not sent: the "
                                  "request's values lie where the service's float32 arithmetic breaks down",
                                  field=name)
