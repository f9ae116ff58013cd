"""Request validation shared by every protocol, and the typed errors it raises.

REST (api/rest.py) and gRPC (api/grpc.py) decode their wire formats into numpy arrays and plain
values, then call these functions; a rule lives here once and both protocols enforce it
identically. Each error class carries the HTTP status and the gRPC status-code name it maps to,
so an adapter's error mapping is one attribute lookup:

=================  ====  ==================  ==========================================
error              HTTP  gRPC                when
=================  ====  ==================  ==========================================
InvalidArgument    422   INVALID_ARGUMENT    wrong shape, NaN/inf, radius out of range
NotFound           404   NOT_FOUND           unknown scene
TooLarge           413   RESOURCE_EXHAUSTED  too many points, body/message too large
Overloaded         503   UNAVAILABLE         the scene's queue is full: retry later
=================  ====  ==================  ==========================================

Overloaded maps to UNAVAILABLE (not RESOURCE_EXHAUSTED) because it is transient and clients
retry UNAVAILABLE and 503 alike. All lengths are world (scene) units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

import numpy as np

from nerfgrad.scene import METHODS, SCENE_NAME_RE, Scene, SceneError
from nerfgrad.scene import check_scene_name as scene_name_rule
from nerfgrad.settings import check, setting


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
    100,000 points as JSON)."""

    max_points: int = setting(100_000, min=1, unit="points",
                              help="most points in one request (413 / RESOURCE_EXHAUSTED beyond)")
    max_body_bytes: int = setting(16 * 1024 * 1024, min=1, unit="bytes",
                                  help="largest HTTP request body read before parsing (413 beyond)")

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


def check_points(points: Any, limits: Limits, field: str = "points") -> np.ndarray:
    """Return the points as a C-contiguous float32 (N,3) array, 1 <= N <= limits.max_points, all
    finite in float32 (values beyond float32's range count as infinite)."""
    if isinstance(points, (list, tuple)):
        n = len(points)
        if n > limits.max_points:
            raise TooLarge(f"{n} points in '{field}', more than the limit of {limits.max_points}", field=field)
        try:
            with np.errstate(over="ignore"):
                arr = np.asarray(points, dtype=np.float32)
        except (ValueError, TypeError) as e:
            raise InvalidArgument(f"'{field}' must be a list of [x, y, z] triples of numbers ({e})", field=field) from e
    elif isinstance(points, np.ndarray):
        with np.errstate(over="ignore"):
            arr = points.astype(np.float32, copy=False)
    else:
        raise InvalidArgument(f"'{field}' must be a list of [x, y, z] triples, got {type(points).__name__}", field=field)
    if arr.ndim >= 1 and arr.shape[0] == 0:
        raise InvalidArgument(f"'{field}' is empty: give at least one point", field=field)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidArgument(f"'{field}' must have shape (N, 3), got {list(arr.shape)}", field=field)
    n = arr.shape[0]
    if n > limits.max_points:
        raise TooLarge(f"{n} points in '{field}', more than the limit of {limits.max_points}", field=field)
    finite = np.isfinite(arr)
    if not finite.all():
        raise InvalidArgument(f"{field}{_first_bad(~finite)} is not finite (NaN, inf, or beyond float32 range)",
                              field=field)
    # contiguous, aligned and writeable: torch takes it without a copy or a read-only warning
    return np.require(arr, np.float32, ["C_CONTIGUOUS", "ALIGNED", "WRITEABLE"])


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
    if method not in METHODS:
        raise InvalidArgument(f"unknown distance method {method!r}; expected one of {list(METHODS)}", field="method")
    return method
