"""The viewer's pure geometry: grids, chunking, marching cubes, colour maps, the slice's frame,
the robots' integrator. No browser, no server: each function here is tested on its own.

Units: every position, distance and size is in world (scene) units; times in seconds. A
``gradient`` is the gradient of the obstacle distance and points AWAY from obstacles, so an arrow
drawn along it shows the way out.
"""

from __future__ import annotations

from collections import deque
from typing import Callable, Iterator

import numpy as np

#: Viridis, sampled at 9 stops (matplotlib's table): perceptually even, readable in grey, and with
#: no orange or red in it, so the obstacle surface (drawn orange) never looks like a distance.
_VIRIDIS = np.array([
    [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
    [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], dtype=np.float64)

#: The obstacle surface's colour (RGB). Outside the distance colour map on purpose (see above).
SURFACE_RGB = (235, 110, 40)


def grid_points(lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    """An ``n`` x ``n`` x ``n`` lattice over the box [lo, hi], corners included: (n^3, 3) float64,
    in C order (x slowest), so ``values.reshape(n, n, n)`` is indexed [ix, iy, iz]."""
    if n < 2:
        raise ValueError(f"a grid needs at least 2 points per axis, got {n}")
    axes = [np.linspace(float(a), float(b), n) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def chunks(n: int, size: int) -> Iterator[slice]:
    """Slices of [0, n) of at most ``size`` items: what one request may carry (SceneInfo.max_points)."""
    size = max(1, int(size))
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def query_chunked(fn: Callable[[np.ndarray], np.ndarray], points: np.ndarray, size: int,
                  progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """``fn`` over ``points`` in chunks of ``size`` rows (a server refuses larger requests with
    TooLargeError), concatenated; ``progress(done, total)`` after each chunk, so a GUI can show it."""
    parts = list(chunks(len(points), size))
    out = []
    for i, s in enumerate(parts):
        out.append(np.asarray(fn(points[s])))
        if progress is not None:
            progress(i + 1, len(parts))
    return np.concatenate(out) if out else np.zeros((0,), dtype=np.float32)


def surface_mesh(values: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 level: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The ``level`` iso-surface of a grid of values (n, n, n) laid over [lo, hi]: (V, 3) vertices in
    world units and (F, 3) faces. Occupancy P(obstacle within r) crosses 0.5 about r outside the
    obstacles, so at the smallest trained radius this is the obstacle surface, barely inflated.
    Empty arrays when the field never crosses ``level`` (nothing to draw, not an error)."""
    from skimage.measure import marching_cubes  # the viewer extra; imported late: the rest needs only numpy

    v = np.asarray(values, dtype=np.float32)
    if v.ndim != 3 or min(v.shape) < 2:
        raise ValueError(f"values must be an (n, n, n) grid, got {v.shape}")
    if not (float(v.min()) < level < float(v.max())):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    spacing = tuple((hi - lo) / (np.asarray(v.shape) - 1))
    verts, faces, _normals, _ = marching_cubes(v, level=level, spacing=spacing)
    return (verts + lo).astype(np.float32), faces.astype(np.uint32)


def colormap(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Viridis RGB (uint8, shape values.shape + (3,)) of values scaled from [vmin, vmax] (clipped):
    dark purple at vmin, yellow at vmax. NaN maps to vmin."""
    v = np.asarray(values, dtype=np.float64)
    span = vmax - vmin if vmax > vmin else 1.0
    t = np.clip(np.nan_to_num((v - vmin) / span, nan=0.0), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(t.astype(np.int64), len(_VIRIDIS) - 2)
    f = (t - i)[..., None]
    return np.round(_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)


def colorbar_image(width: int = 256, height: int = 16) -> np.ndarray:
    """A horizontal colour bar (height, width, 3) uint8: vmin on the left, vmax on the right."""
    row = colormap(np.linspace(0.0, 1.0, width), 0.0, 1.0)
    return np.repeat(row[None], height, axis=0)


def quat_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    """The rotation matrix (3, 3) of a unit quaternion (w, x, y, z), as viser gives poses: columns
    are the local frame's axes in world coordinates."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def slice_local_points(size: float, n: int) -> np.ndarray:
    """An ``n`` x ``n`` lattice over the square [-size/2, size/2]^2 of the slice's local plane
    (z = 0): (n*n, 3), row-major, laid out as viser lays an image over its frame (the camera
    convention: columns along local +x, rows along local +y, row 0 at -y), so
    ``distance.reshape(n, n)`` is already the image of the slice."""
    u = np.linspace(-size / 2, size / 2, n)
    vv, uu = np.meshgrid(u, u, indexing="ij")   # rows: -y to +y; columns: -x to +x
    return np.stack([uu, vv, np.zeros_like(uu)], axis=-1).reshape(-1, 3)


def to_world(local: np.ndarray, wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Local points (N, 3) of a frame at pose (wxyz, position) in world coordinates."""
    return np.asarray(local, np.float64) @ quat_to_matrix(wxyz).T + np.asarray(position, np.float64)


def to_local_vectors(vectors: np.ndarray, wxyz: np.ndarray) -> np.ndarray:
    """World vectors (N, 3) (gradients) in a frame rotated by wxyz: what a child node draws."""
    return np.asarray(vectors, np.float64) @ quat_to_matrix(wxyz)


def arrow_segments(origins: np.ndarray, directions: np.ndarray, length: float) -> np.ndarray:
    """Line segments (N, 2, 3) from each origin along its direction, scaled to ``length`` world
    units (zero-length where the direction is zero: no obstacle within the trained radii)."""
    d = np.asarray(directions, np.float64)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    unit = np.divide(d, norm, out=np.zeros_like(d), where=norm > 1e-12)
    o = np.asarray(origins, np.float64)
    return np.stack([o, o + unit * length], axis=1).astype(np.float32)


def polyline_segments(points: np.ndarray, values: np.ndarray, vmin: float,
                      vmax: float) -> tuple[np.ndarray, np.ndarray]:
    """A polyline (S+1, 3) as S segments (S, 2, 3), each end coloured by its value (S, 2, 3) uint8:
    a trajectory drawn by clearance."""
    p = np.asarray(points, np.float32).reshape(-1, 3)
    if len(p) < 2:
        p = np.concatenate([p, p]) if len(p) else np.zeros((2, 3), np.float32)
        values = np.concatenate([values, values]) if len(values) else np.zeros(2)
    seg = np.stack([p[:-1], p[1:]], axis=1)
    c = colormap(np.asarray(values, np.float64).reshape(-1), vmin, vmax)
    return seg, np.stack([c[:-1], c[1:]], axis=1)


def euler_step(x: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Semi-implicit (symplectic) Euler: v' = v + a dt, then x' = x + v' dt. The same integrator as
    the server's rollout and the examples, so a streamed robot moves as a served plan would."""
    v2 = np.asarray(v, np.float64) + np.asarray(a, np.float64) * dt
    return np.asarray(x, np.float64) + v2 * dt, v2


def random_free_points(esdf: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, n: int,
                       margin: float, rng: np.random.Generator, inset: float = 0.1,
                       tries: int = 8) -> np.ndarray:
    """``n`` random points in the box (shrunk by ``inset`` of its size on each side) whose served
    distance exceeds ``margin`` world units: free starts and goals. Fewer rows come back when the
    box is that crowded after ``tries`` batches."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pad = (hi - lo) * inset
    found: list[np.ndarray] = []
    for _ in range(tries):
        cand = rng.uniform(lo + pad, hi - pad, size=(max(4 * n, 16), 3))
        found.extend(cand[np.asarray(esdf(cand)) > margin])
        if len(found) >= n:
            break
    return np.asarray(found[:n], dtype=np.float64).reshape(-1, 3)


class RateMeter:
    """Events per second over a sliding window (``window_s`` seconds): a stream's steps/s."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()

    def tick(self, now: float) -> None:
        self._times.append(now)
        self._drop(now)

    def rate(self, now: float) -> float:
        self._drop(now)
        return len(self._times) / self.window_s

    def _drop(self, now: float) -> None:
        while self._times and self._times[0] < now - self.window_s:
            self._times.popleft()
