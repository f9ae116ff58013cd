"""HTTP client: `Client` (blocking) and `AsyncClient` (asyncio) twins over httpx, numpy in and out.

Both build the same requests and read the same responses (:class:`_Rest` holds that once); they
differ only in how they send. Errors are RFC 9457 problem documents mapped to the typed errors
of :mod:`nerfgrad_client.errors`; 503 and connection failures are retried with backoff.

Units and signs: world units in and out; ``gradient`` points away from obstacles.
"""

from __future__ import annotations

import json
from typing import Any, Mapping

import httpx
import numpy as np

from . import errors
from ._retry import RetryPolicy
from .obstacles import Obstacles, to_json
from .types import BoxAnswer, Distances, RmpResult, Rollout, SceneInfo, VersionedDistance

DEFAULT_URL = "http://127.0.0.1:8000"
#: The header on every query answer that names the version of the scene that computed it.
VERSION_HEADER = "x-scene-version"


def _array(value: Any, name: str, cols: int | None = None) -> list:
    a = np.asarray(value, dtype=np.float64)
    if cols is not None:
        if a.shape == (cols,):
            a = a.reshape(1, cols)
        if a.ndim != 2 or a.shape[1] != cols:
            raise errors.InvalidArgumentError(f"{name} must have shape (N, {cols}), got {a.shape}", status="client")
    return a.tolist()


def _retry_after(r: httpx.Response) -> float | None:
    v = r.headers.get("retry-after")
    try:
        return float(v) if v is not None else None
    except ValueError:
        return None


def _json_body(kw: dict[str, Any]) -> dict[str, Any]:
    """Encode a ``json=`` body ourselves: NaN/inf go out as JSON's NaN/Infinity literals so that the
    server's validation (the one place that judges values) rejects them with its own message,
    rather than httpx refusing to encode them."""
    body = kw.pop("json", None)
    if body is not None:
        kw["content"] = json.dumps(body, separators=(",", ":")).encode()
        kw["headers"] = {**(kw.get("headers") or {}), "content-type": "application/json"}
    return kw


def _check(r: httpx.Response) -> httpx.Response:
    """The response if it is a 2xx, else the typed error it carries."""
    if r.is_success:
        return r
    try:
        problem = r.json() if "json" in r.headers.get("content-type", "") else {}
    except ValueError:
        problem = {}
    raise errors.http_error(r.status_code, problem if isinstance(problem, dict) else {}, r.text[:200],
                            _retry_after(r))


def _scene_info(d: Mapping[str, Any]) -> SceneInfo:
    """SceneInfo from one entry of GET /scenes: the fields of gRPC's Scene message, so that both
    transports give the same SceneInfo."""
    return SceneInfo(name=d["name"], units=d["units"],
                     bounds_min=np.asarray(d["bounds"]["lo"], dtype=np.float64),
                     bounds_max=np.asarray(d["bounds"]["hi"], dtype=np.float64),
                     radius_range=(float(d["radius_range"][0]), float(d["radius_range"][1])),
                     distance_method=d["distance_method"],
                     default_params={k: float(v) for k, v in d["default_params"].items()},
                     max_points=int(d["max_points"]), metadata=dict(d["metadata"]),
                     version=str(d.get("version", "")),
                     lipschitz=float(d["lipschitz"]) if d.get("lipschitz") is not None else None,
                     table=dict(d["table"]) if d.get("table") else None)


def _box_body(lo: Any, hi: Any, shape: Any, gradient: bool, method: str | None,
              obstacles: Obstacles | None = None) -> dict[str, Any]:
    body = {"lo": _array(lo, "lo"), "hi": _array(hi, "hi"), "shape": [int(n) for n in shape], "gradient": gradient,
            **({"method": method} if method else {})}
    return _with_obstacles(body, obstacles)


def _with_obstacles(body: dict[str, Any], obstacles: Obstacles | None) -> dict[str, Any]:
    shapes = to_json(obstacles)
    if shapes is not None:
        body["obstacles"] = shapes
    return body


def _box_answer(r: httpx.Response, lo: Any, hi: Any, gradient: bool) -> BoxAnswer:
    """A box answer from the binary encoding the client asks for (X-Shape nx,ny,nz[,4])."""
    shape = tuple(int(v) for v in r.headers["x-shape"].split(","))
    a = np.frombuffer(r.content, dtype="<f4").reshape(shape)
    d, g = (a[..., 0], np.ascontiguousarray(a[..., 1:4])) if gradient else (a, None)
    return BoxAnswer(distance=np.ascontiguousarray(d), gradient=g, lo=np.asarray(lo, np.float64),
                     hi=np.asarray(hi, np.float64), method=r.headers.get("x-distance-method", ""),
                     scene_version=r.headers.get("x-scene-version", ""))


class _Rest:
    """The REST contract: paths, request bodies and response parsing, transport-free."""

    @staticmethod
    def rmp(position: Any, velocity: Any, goal: Any, params: Mapping[str, float] | None,
            obstacles: Obstacles | None = None) -> dict:
        p = np.asarray(position, dtype=np.float64)
        v = np.zeros_like(p) if velocity is None else np.asarray(velocity, dtype=np.float64)
        g = np.broadcast_to(np.asarray(goal, dtype=np.float64), p.shape)
        if p.ndim == 1:
            body: dict[str, Any] = {"position": _array(p, "position"), "velocity": _array(v, "velocity"),
                                    "goal": _array(g, "goal")}
        else:
            v = np.broadcast_to(v, p.shape)
            body = {"states": [{"position": a.tolist(), "velocity": b.tolist(), "goal": c.tolist()}
                               for a, b, c in zip(p, v, g)]}
        if params:
            body["params"] = dict(params)
        return _with_obstacles(body, obstacles)

    @staticmethod
    def rmp_result(d: Mapping[str, Any]) -> RmpResult:
        return RmpResult(acceleration=np.asarray(d["acceleration"], dtype=np.float64).reshape(-1, 3),
                         distance=np.asarray(d["distance"], dtype=np.float64).reshape(-1),
                         gradient=np.asarray(d["gradient"], dtype=np.float64).reshape(-1, 3))

    @staticmethod
    def plan(start: Any, goal: Any, dt: float | None, max_steps: int | None, tolerance: float | None,
             params: Mapping[str, float] | None, guide: str | None = None,
             obstacles: Obstacles | None = None) -> dict:
        body: dict[str, Any] = {"start": _array(start, "start"), "goal": _array(goal, "goal")}
        for k, v in (("dt", dt), ("max_steps", max_steps), ("tolerance", tolerance), ("guide", guide)):
            if v is not None:
                body[k] = v
        if params:
            body["params"] = dict(params)
        return _with_obstacles(body, obstacles)

    @staticmethod
    def rollout(d: Mapping[str, Any]) -> Rollout:
        f = lambda k, *s: np.asarray(d[k], dtype=np.float32).reshape(*s)  # noqa: E731
        return Rollout(status=d["status"], positions=f("positions", -1, 3), velocities=f("velocities", -1, 3),
                       accelerations=f("accelerations", -1, 3), distance=f("distance", -1),
                       min_clearance=float(d["min_clearance"]), path_length=float(d["path_length"]),
                       steps=int(d["steps"]))

    #: GET /scenes lists every scene with all a SceneInfo holds; ``?name=`` narrows it to one
    #: (404 when there is none), so either call is one request.
    SCENES = "/scenes"

    @staticmethod
    def versioned(q: _Query, r: httpx.Response) -> VersionedDistance:
        return VersionedDistance(q.parse(r, ("distance",))[0], r.headers.get(VERSION_HEADER, ""))

    @staticmethod
    def scene_params(scene: str) -> dict[str, str]:
        return {"name": scene}

    @staticmethod
    def scenes(d: Any) -> list[SceneInfo]:
        return [_scene_info(s) for s in d]


def _f32(v: Any) -> np.ndarray:
    return np.asarray(v, dtype=np.float32)


BINARY = "application/octet-stream"
#: From this many points on, queries travel as raw float32 (REST's binary format) instead of
#: JSON: several times less to encode and parse on both sides.
BINARY_THRESHOLD = 2048


class _Query:
    """One geometry query as HTTP: JSON for small batches, raw float32 for large ones.

    Binary format (see the server's API docs): a row-major little-endian float32 body with an
    ``X-Shape: N,C`` header; ``radius`` and ``method`` become query parameters; with
    ``Accept: application/octet-stream`` the answer comes back the same way (``X-Shape``). A query
    with live obstacles is JSON whatever its size: a binary body has nowhere to put them.
    """

    def __init__(self, path: str, points: Any, *, method: str | None = None, radius: float | None = None,
                 radii: Any = None, occupancy: bool = False, threshold: int = BINARY_THRESHOLD,
                 obstacles: Obstacles | None = None) -> None:
        self.path = path
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape == (3,):
            pts = pts.reshape(1, 3)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise errors.InvalidArgumentError(f"points must have shape (N, 3), got {pts.shape}", status="client")
        if occupancy and (radius is None) == (radii is None):
            raise errors.InvalidArgumentError("give exactly one of radius and radii", status="client")
        shapes = to_json(obstacles)
        self.binary = pts.shape[0] >= threshold and shapes is None
        self.json: dict[str, Any] | None = None
        self.content: bytes | None = None
        self.params: dict[str, Any] = {}
        self.headers: dict[str, str] = {}
        if not self.binary:
            self.json = {"points": pts.tolist()}
            if method:
                self.json["method"] = method
            if radius is not None:
                self.json["radius"] = float(radius)
            if radii is not None:
                self.json["radii"] = np.asarray(radii, dtype=np.float64).reshape(-1).tolist()
            if shapes is not None:
                self.json["obstacles"] = shapes
            return
        cols = pts
        if radii is not None:
            r = np.asarray(radii, dtype=np.float64).reshape(-1)
            if r.shape != (pts.shape[0],):
                raise errors.InvalidArgumentError(f"radii must have one value per point ({pts.shape[0]}), got "
                                                  f"{np.shape(radii)}", status="client")
            cols = np.column_stack((pts, r))
        self.content = np.ascontiguousarray(cols, dtype="<f4").tobytes()
        self.headers = {"content-type": BINARY, "accept": BINARY, "x-shape": f"{cols.shape[0]},{cols.shape[1]}"}
        if method:
            self.params["method"] = method
        if radius is not None:
            self.params["radius"] = float(radius)

    def parse(self, r: httpx.Response, fields: tuple[str, ...]) -> tuple[np.ndarray, ...]:
        """The named response fields, float32: (N,) for scalars, (N, 3) for the gradient."""
        if r.headers.get("content-type", "").startswith(BINARY):
            shape = tuple(int(v) for v in r.headers["x-shape"].split(","))
            a = np.frombuffer(r.content, dtype="<f4").reshape(shape)
            if a.ndim == 1:
                return (a,)
            return (a[:, 0], np.ascontiguousarray(a[:, 1:4]))  # gradient: distance, gx, gy, gz
        d = r.json()
        return tuple(_f32(d[f]).reshape(-1, 3) if f == "gradient" else _f32(d[f]) for f in fields)


#: A kept-alive connection the server closed as the request went out (a server shutting down
#: gracefully closes its idle connections; so does its keep-alive timeout): the request never
#: reached an answer. Every nerfgrad request is a pure query, so it is sent once more at once, on
#: a fresh connection, whatever the retry policy allows (retries=0 included).
_STALE_CONNECTION = (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)


def _stale(e: httpx.HTTPError) -> bool:
    """The connection closed before any answer byte (httpx's RemoteProtocolError says "without
    sending a response"; a read or write reset on the reused connection is the same race)."""
    if isinstance(e, httpx.RemoteProtocolError):
        return "without sending a response" in str(e)
    return isinstance(e, _STALE_CONNECTION)


def _transport_error(e: httpx.HTTPError) -> errors.NerfgradError:
    if isinstance(e, httpx.TimeoutException):
        return errors.DeadlineExceededError(f"timed out: {e}", status="timeout")
    return errors.TransportError(f"{type(e).__name__}: {e}", status="transport")


class Client:
    """Blocking HTTP client. ``timeout`` (s) applies to each attempt; ``retries`` extra attempts on
    503 or a failed connection, with exponential backoff from ``backoff`` seconds. Batches of
    ``binary_threshold`` points or more travel as raw float32 rather than JSON."""

    def __init__(self, base_url: str = DEFAULT_URL, *, timeout: float | None = 10.0, retries: int = 3,
                 backoff: float = 0.05, binary_threshold: int = BINARY_THRESHOLD,
                 http: httpx.Client | None = None) -> None:
        self._http = http or httpx.Client(base_url=base_url, timeout=timeout)
        self.binary_threshold = binary_threshold
        self.timeout = timeout
        self.retry = RetryPolicy(retries=retries, backoff=backoff)

    def _send(self, method: str, path: str, timeout: float | None, **kw: Any) -> httpx.Response:
        t = self.timeout if timeout is None else timeout

        def once() -> httpx.Response:
            for fresh in (False, True):
                try:
                    r = self._http.request(method, path, timeout=t, **_json_body(dict(kw)))
                    break
                except httpx.HTTPError as e:
                    if fresh or not _stale(e):
                        raise _transport_error(e) from None
            return _check(r)

        return self.retry.call(once)

    def _call(self, method: str, path: str, body: Any = None, timeout: float | None = None) -> Any:
        return self._send(method, path, timeout, json=body).json()

    def _query(self, q: _Query, fields: tuple[str, ...], timeout: float | None) -> tuple[np.ndarray, ...]:
        return q.parse(self._post(q, timeout), fields)

    def _post(self, q: _Query, timeout: float | None) -> httpx.Response:
        return self._send("POST", q.path, timeout, json=q.json, content=q.content, params=q.params or None,
                          headers=q.headers or None)

    def list_scenes(self, *, timeout: float | None = None) -> list[SceneInfo]:
        """Every scene the server has loaded (one request)."""
        return _Rest.scenes(self._send("GET", _Rest.SCENES, timeout).json())

    def scene(self, scene: str, *, timeout: float | None = None) -> SceneInfo:
        """One scene (one request); NotFoundError when the server has none of that name."""
        return _Rest.scenes(self._send("GET", _Rest.SCENES, timeout, params=_Rest.scene_params(scene)).json())[0]

    def occupancy(self, scene: str, points: Any, radius: float | None = None, *, radii: Any = None,
                  obstacles: Obstacles | None = None, timeout: float | None = None) -> np.ndarray:
        """P(an obstacle within radius) at each of N points: (N,) float32."""
        q = _Query(f"/scenes/{scene}/occupancy", points, radius=radius, radii=radii, occupancy=True,
                   threshold=self.binary_threshold, obstacles=obstacles)
        return self._query(q, ("probability",), timeout)[0]

    def esdf(self, scene: str, points: Any, *, method: str | None = None, obstacles: Obstacles | None = None,
             timeout: float | None = None) -> np.ndarray:
        """Obstacle distance at each of N points: (N,) float32, world units."""
        q = _Query(f"/scenes/{scene}/esdf", points, method=method, threshold=self.binary_threshold,
                   obstacles=obstacles)
        return self._query(q, ("distance",), timeout)[0]

    def esdf_versioned(self, scene: str, points: Any, *, timeout: float | None = None) -> VersionedDistance:
        """The bisection distance at N points, with the version of the scene that answered."""
        q = _Query(f"/scenes/{scene}/esdf", points, method="bisection", threshold=self.binary_threshold)
        return _Rest.versioned(q, self._post(q, timeout))

    def gradient(self, scene: str, points: Any, *, method: str | None = None, obstacles: Obstacles | None = None,
                 timeout: float | None = None) -> Distances:
        """Distance (N,) and its gradient (N, 3), pointing away from obstacles."""
        q = _Query(f"/scenes/{scene}/gradient", points, method=method, threshold=self.binary_threshold,
                   obstacles=obstacles)
        return Distances(*self._query(q, ("distance", "gradient"), timeout))

    def esdf_box(self, scene: str, lo: Any, hi: Any, shape: Any, *, gradient: bool = False,
                 method: str | None = None, obstacles: Obstacles | None = None,
                 timeout: float | None = None) -> BoxAnswer:
        """The distance (and with ``gradient`` its gradient) on every node of the box [lo, hi]
        with ``shape`` = (nx, ny, nz) nodes (world units); the scene's distance table answers by
        default (``method`` None), its head with ``method`` "bisection" or "logit". Travels as
        float32."""
        r = self._send("POST", f"/scenes/{scene}/esdf/box", timeout,
                       json=_box_body(lo, hi, shape, gradient, method, obstacles),
                       headers={"accept": BINARY})
        return _box_answer(r, lo, hi, gradient)

    def rmp_step(self, scene: str, position: Any, velocity: Any, goal: Any,
                 params: Mapping[str, float] | None = None, *, obstacles: Obstacles | None = None,
                 timeout: float | None = None) -> RmpResult:
        """The next acceleration for one robot ((3,) inputs) or B robots ((B, 3) inputs)."""
        d = self._call("POST", f"/scenes/{scene}/rmp", _Rest.rmp(position, velocity, goal, params, obstacles),
                       timeout)
        return _Rest.rmp_result(d)

    def rollout(self, scene: str, start: Any, goal: Any, *, dt: float | None = None,
                max_steps: int | None = None, tolerance: float | None = None,
                params: Mapping[str, float] | None = None, guide: str | None = None,
                obstacles: Obstacles | None = None, timeout: float | None = None) -> Rollout:
        """A server-side rollout (POST /scenes/{scene}/plan)."""
        body = _Rest.plan(start, goal, dt, max_steps, tolerance, params, guide, obstacles)
        return _Rest.rollout(self._call("POST", f"/scenes/{scene}/plan", body, timeout))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class AsyncClient:
    """The asyncio twin of :class:`Client` (same methods, awaited)."""

    def __init__(self, base_url: str = DEFAULT_URL, *, timeout: float | None = 10.0, retries: int = 3,
                 backoff: float = 0.05, binary_threshold: int = BINARY_THRESHOLD,
                 http: httpx.AsyncClient | None = None) -> None:
        self._http = http or httpx.AsyncClient(base_url=base_url, timeout=timeout)
        self.binary_threshold = binary_threshold
        self.timeout = timeout
        self.retry = RetryPolicy(retries=retries, backoff=backoff)

    async def _send(self, method: str, path: str, timeout: float | None, **kw: Any) -> httpx.Response:
        t = self.timeout if timeout is None else timeout

        async def once() -> httpx.Response:
            for fresh in (False, True):
                try:
                    r = await self._http.request(method, path, timeout=t, **_json_body(dict(kw)))
                    break
                except httpx.HTTPError as e:
                    if fresh or not _stale(e):
                        raise _transport_error(e) from None
            return _check(r)

        return await self.retry.acall(once)

    async def _call(self, method: str, path: str, body: Any = None, timeout: float | None = None) -> Any:
        return (await self._send(method, path, timeout, json=body)).json()

    async def _query(self, q: _Query, fields: tuple[str, ...], timeout: float | None) -> tuple[np.ndarray, ...]:
        return q.parse(await self._post(q, timeout), fields)

    async def _post(self, q: _Query, timeout: float | None) -> httpx.Response:
        return await self._send("POST", q.path, timeout, json=q.json, content=q.content, params=q.params or None,
                                headers=q.headers or None)

    async def list_scenes(self, *, timeout: float | None = None) -> list[SceneInfo]:
        return _Rest.scenes((await self._send("GET", _Rest.SCENES, timeout)).json())

    async def scene(self, scene: str, *, timeout: float | None = None) -> SceneInfo:
        r = await self._send("GET", _Rest.SCENES, timeout, params=_Rest.scene_params(scene))
        return _Rest.scenes(r.json())[0]

    async def occupancy(self, scene: str, points: Any, radius: float | None = None, *, radii: Any = None,
                        obstacles: Obstacles | None = None, timeout: float | None = None) -> np.ndarray:
        q = _Query(f"/scenes/{scene}/occupancy", points, radius=radius, radii=radii, occupancy=True,
                   threshold=self.binary_threshold, obstacles=obstacles)
        return (await self._query(q, ("probability",), timeout))[0]

    async def esdf(self, scene: str, points: Any, *, method: str | None = None, obstacles: Obstacles | None = None,
                   timeout: float | None = None) -> np.ndarray:
        q = _Query(f"/scenes/{scene}/esdf", points, method=method, threshold=self.binary_threshold,
                   obstacles=obstacles)
        return (await self._query(q, ("distance",), timeout))[0]

    async def esdf_versioned(self, scene: str, points: Any, *, timeout: float | None = None) -> VersionedDistance:
        q = _Query(f"/scenes/{scene}/esdf", points, method="bisection", threshold=self.binary_threshold)
        return _Rest.versioned(q, await self._post(q, timeout))

    async def gradient(self, scene: str, points: Any, *, method: str | None = None,
                       obstacles: Obstacles | None = None, timeout: float | None = None) -> Distances:
        q = _Query(f"/scenes/{scene}/gradient", points, method=method, threshold=self.binary_threshold,
                   obstacles=obstacles)
        return Distances(*(await self._query(q, ("distance", "gradient"), timeout)))

    async def esdf_box(self, scene: str, lo: Any, hi: Any, shape: Any, *, gradient: bool = False,
                       method: str | None = None, obstacles: Obstacles | None = None,
                       timeout: float | None = None) -> BoxAnswer:
        r = await self._send("POST", f"/scenes/{scene}/esdf/box", timeout,
                             json=_box_body(lo, hi, shape, gradient, method, obstacles), headers={"accept": BINARY})
        return _box_answer(r, lo, hi, gradient)

    async def rmp_step(self, scene: str, position: Any, velocity: Any, goal: Any,
                       params: Mapping[str, float] | None = None, *, obstacles: Obstacles | None = None,
                       timeout: float | None = None) -> RmpResult:
        d = await self._call("POST", f"/scenes/{scene}/rmp", _Rest.rmp(position, velocity, goal, params, obstacles),
                       timeout)
        return _Rest.rmp_result(d)

    async def rollout(self, scene: str, start: Any, goal: Any, *, dt: float | None = None,
                      max_steps: int | None = None, tolerance: float | None = None,
                      params: Mapping[str, float] | None = None, guide: str | None = None,
                      obstacles: Obstacles | None = None, timeout: float | None = None) -> Rollout:
        body = _Rest.plan(start, goal, dt, max_steps, tolerance, params, guide, obstacles)
        return _Rest.rollout(await self._call("POST", f"/scenes/{scene}/plan", body, timeout))

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()
