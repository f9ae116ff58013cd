"""The accelerated answer path: a table of the head's own distance, interpolated at query time.

Why: the head answers about 100,000 gradient points a second on two cores (a bisection of ~16
passes per point), where a dense ESDF grid answers millions. A planner that asks for the
distance around its robot (a 64 x 64 x 32 box) waits a second on the head. The table is the
head's distance, once, on a regular grid over the scene's bounds; a query interpolates it
trilinearly, and its gradient is the exact gradient of that interpolant, so the two agree as a
policy needs (the same arithmetic as the dense-grid peer of ``bench.peers``).

Never less safe than the head where it claims clearance: the table answers the interpolated
distance minus a **margin**, clamped below at the head's own floor ``r_min`` (the head never
answers less, so the clamp keeps the answer at or under the head's). The margin is the largest
|interpolant - head| measured on held-out points (uniform in the box, and near obstacles, where
interpolation errs most), times a safety factor, as the Lipschitz bound beside it is measured
(nerfgrad.pipeline.lipschitz). On a second, independent held-out set the table's answer is
checked against the head: the share of points where it claims more clearance than the head is
the false-free rate it adds, written with its error figures in scene.json (``distance.table``)
and GET /scenes. Subtracting rather than falling back to the head near obstacles keeps every
query at grid speed; the cost is that the table answers up to twice the margin less than the
head, which is conservative in the only direction that matters.

Frames and units are the scene's: world units, nodes (i, j, k) at lo + (hi - lo) * (i, j, k) /
(R - 1), the values array indexed [i, j, k] (x slowest). Points outside the bounds are the
engine's business (it projects them, as for every method).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

#: The accelerated path's method name: selectable per request where the scene has a table, never
#: a scene's default (the head stays the reference).
TABLE_METHOD = "table"
#: The table's file beside geometry.safetensors (a fixed name: scene.json never names a path).
TABLE_FILE = "table.safetensors"
#: The tensor's key in that file.
TABLE_KEY = "distance"
#: Nodes per axis: the default and the bounds. 128 nodes over Lego's 3-unit box is a 0.024 cell,
#: 8 MiB in memory (float32) and 4 MiB on disk (float16).
DEFAULT_RESOLUTION = 128
MIN_RESOLUTION, MAX_RESOLUTION = 2, 512
#: The margin is this times the largest interpolation error measured on held-out points.
SAFETY_FACTOR = 1.25
HELD_OUT_POINTS = 20_000
CHUNK = 65_536

try:  # numba is a dependency; without it (an unusual install) the table answers through torch
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit = None


def _trilinear(flat, r, lo, inv_step, x, margin, floor, need_grad, d_out, g_out):  # noqa: ANN001
    """The table's answer in one loop per point: the same arithmetic as :meth:`DistanceTable.query`'s
    torch ops (float32 throughout), without its ~40 intermediate arrays."""
    for p in range(x.shape[0]):
        u0 = min(max((x[p, 0] - lo[0]) * inv_step[0], np.float32(0)), np.float32(r - 1))
        u1 = min(max((x[p, 1] - lo[1]) * inv_step[1], np.float32(0)), np.float32(r - 1))
        u2 = min(max((x[p, 2] - lo[2]) * inv_step[2], np.float32(0)), np.float32(r - 1))
        i0, i1, i2 = min(int(u0), r - 2), min(int(u1), r - 2), min(int(u2), r - 2)
        tx, ty, tz = u0 - np.float32(i0), u1 - np.float32(i1), u2 - np.float32(i2)
        base = (i0 * r + i1) * r + i2
        sx, sy = r * r, r
        c000, c100, c010, c001 = flat[base], flat[base + sx], flat[base + sy], flat[base + 1]
        c110, c101 = flat[base + sx + sy], flat[base + sx + 1]
        c011, c111 = flat[base + sy + 1], flat[base + sx + sy + 1]
        d00, d10, d01, d11 = c100 - c000, c110 - c010, c101 - c001, c111 - c011
        c00, c10, c01, c11 = c000 + tx * d00, c010 + tx * d10, c001 + tx * d01, c011 + tx * d11
        c0, c1 = c00 + ty * (c10 - c00), c01 + ty * (c11 - c01)
        served = (c0 + tz * (c1 - c0)) - margin
        low = served < floor
        d_out[p] = floor if low else served
        if need_grad:
            if low:
                g_out[p, 0] = g_out[p, 1] = g_out[p, 2] = np.float32(0)
            else:
                g_out[p, 0] = ((1 - tz) * ((1 - ty) * d00 + ty * d10) + tz * ((1 - ty) * d01 + ty * d11)) * inv_step[0]
                g_out[p, 1] = ((1 - tz) * (c10 - c00) + tz * (c11 - c01)) * inv_step[1]
                g_out[p, 2] = (c1 - c0) * inv_step[2]


if njit is not None:
    try:  # cached on disk where numba finds a writable place, else compiled once per process
        _kernel = njit(cache=True, nogil=True, boundscheck=False)(_trilinear)
    except RuntimeError:  # pragma: no cover
        _kernel = njit(cache=False, nogil=True, boundscheck=False)(_trilinear)
else:  # pragma: no cover
    _kernel = None


#: A distance function: (N, 3) float32 world points -> (N,) distances (the head's default method).
Distance = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True, eq=False)
class DistanceTable:
    """The head's distance on R^3 nodes over [lo, hi], and the margin its answers subtract."""

    values: torch.Tensor  # (R, R, R) float32
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    margin: float
    floor: float  # the head's smallest answer (r_min): the table never answers below it

    def __post_init__(self) -> None:
        r = self.values.shape[0]
        if self.values.shape != (r, r, r) or not MIN_RESOLUTION <= r <= MAX_RESOLUTION:
            raise ValueError(f"a table is R^3 with R in [{MIN_RESOLUTION}, {MAX_RESOLUTION}], got "
                             f"{tuple(self.values.shape)}")
        flat = self.values.reshape(-1).contiguous()
        object.__setattr__(self, "_flat", flat)
        step = (torch.tensor(self.hi, dtype=torch.float64) - torch.tensor(self.lo, dtype=torch.float64)) / (r - 1)
        object.__setattr__(self, "_step", step.float())
        object.__setattr__(self, "_inv_step", (1.0 / step).float().numpy())
        object.__setattr__(self, "_lo_t", torch.tensor(self.lo, dtype=torch.float32))

    @property
    def resolution(self) -> int:
        return int(self.values.shape[0])

    @property
    def nbytes(self) -> int:
        return self.values.numel() * self.values.element_size()

    def interpolate(self, x: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The trilinear interpolant at in-box points x (N, 3) and, with ``need_grad``, its exact
        gradient (N, 3); no margin (see :meth:`query`)."""
        u = (x - self._lo_t) / self._step  # type: ignore[attr-defined]
        d, g = trilinear(self._flat, self.resolution, u, need_grad)  # type: ignore[attr-defined]
        return d, (g / self._step if g is not None else None)  # type: ignore[attr-defined]

    def query(self, x: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The table's answer at in-box points: the interpolant minus the margin, at least the
        head's floor; the gradient is the interpolant's (zero where the floor holds the answer,
        as the head's bisection answers a constant there too)."""
        if _kernel is not None and self.margin >= 0 and math.isfinite(self.floor):
            xn = np.ascontiguousarray(x.detach().numpy(), dtype=np.float32)
            d_out = np.empty(len(xn), np.float32)
            g_out = np.empty((len(xn), 3) if need_grad else (0, 3), np.float32)
            _kernel(self._flat.numpy(), self.resolution, self._lo_t.numpy(), self._inv_step,  # type: ignore[attr-defined]
                    xn, np.float32(self.margin), np.float32(self.floor), need_grad, d_out, g_out)
            return torch.from_numpy(d_out), (torch.from_numpy(g_out) if need_grad else None)
        d, g = self.interpolate(x, need_grad)
        served = d - self.margin
        low = served < self.floor
        served = torch.where(low, torch.full_like(served, self.floor), served)
        if g is not None:
            g = torch.where(low[:, None], torch.zeros_like(g), g)
        return served, g


def trilinear(flat: torch.Tensor, r: int, u: torch.Tensor, need_grad: bool = True
              ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Trilinear interpolation of an r^3 grid of values (``flat``, C order) at grid coordinates u
    (N, 3) (node i at u = i; clamped to the grid), and its exact gradient with respect to u. The
    one torch implementation: the table's reference path and the dense-grid peer of bench.peers."""
    uc = u.clamp(0, r - 1)
    i0 = uc.floor().clamp(max=r - 2)
    t = uc - i0
    i0 = i0.long()
    base = (i0[:, 0] * r + i0[:, 1]) * r + i0[:, 2]
    sx, sy = r * r, r
    c000, c100, c010, c001 = flat[base], flat[base + sx], flat[base + sy], flat[base + 1]
    c110, c101, c011, c111 = flat[base + sx + sy], flat[base + sx + 1], flat[base + sy + 1], flat[base + sx + sy + 1]
    tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
    d00, d10, d01, d11 = c100 - c000, c110 - c010, c101 - c001, c111 - c011  # along x
    c00, c10, c01, c11 = c000 + tx * d00, c010 + tx * d10, c001 + tx * d01, c011 + tx * d11
    c0, c1 = c00 + ty * (c10 - c00), c01 + ty * (c11 - c01)
    d = c0 + tz * (c1 - c0)
    if not need_grad:
        return d, None
    gx = (1 - tz) * ((1 - ty) * d00 + ty * d10) + tz * ((1 - ty) * d01 + ty * d11)
    gy = (1 - tz) * (c10 - c00) + tz * (c11 - c01)
    gz = c1 - c0
    return d, torch.stack((gx, gy, gz), -1)


def nodes(lo: tuple[float, ...], hi: tuple[float, ...], shape: tuple[int, int, int]) -> np.ndarray:
    """The grid's nodes, (nx*ny*nz, 3) float32 in C order (x slowest): lo + (hi - lo) * (i, j, k) /
    (n - 1) per axis, an axis of one node at lo. The box query (REST /esdf/box, gRPC EsdfBox) and
    the table use the same rule."""
    axes = [np.full(1, lo[a], np.float64) if n == 1 else lo[a] + (hi[a] - lo[a]) * np.arange(n) / (n - 1)
            for a, n in enumerate(shape)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return np.ascontiguousarray(grid.reshape(-1, 3), dtype=np.float32)


def _chunked(fn: Distance, x: np.ndarray, progress: Callable[[int], None] | None = None) -> np.ndarray:
    out = np.empty(len(x), np.float32)
    for i in range(0, len(x), CHUNK):
        out[i:i + CHUNK] = fn(torch.from_numpy(x[i:i + CHUNK])).numpy()
        if progress is not None:
            progress(min(CHUNK, len(x) - i))
    return out


def held_out(table_values: np.ndarray, lo: np.ndarray, hi: np.ndarray, near_below: float, n: int,
             rng: np.random.Generator) -> np.ndarray:
    """Points to measure the table on: half uniform in the box, half within a cell of a node whose
    value is under ``near_below`` (near obstacles, where the distance bends and interpolation errs
    most); all uniform when no node is that close."""
    r = table_values.shape[0]
    step = (hi - lo) / (r - 1)
    uniform = rng.uniform(lo, hi, size=(n - n // 2, 3))
    close = np.argwhere(table_values < near_below)
    if len(close) == 0:
        near = rng.uniform(lo, hi, size=(n // 2, 3))
    else:
        pick = close[rng.integers(0, len(close), n // 2)]
        near = np.clip(lo + (pick + rng.uniform(-1, 1, size=(len(pick), 3))) * step, lo, hi)
    return np.concatenate([uniform, near]).astype(np.float32)


def build(distance: Distance, gradient: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
          lo: tuple[float, ...], hi: tuple[float, ...], floor: float, ceiling: float,
          resolution: int = DEFAULT_RESOLUTION, seed: int = 0, points: int = HELD_OUT_POINTS,
          safety: float = SAFETY_FACTOR, progress: Callable[[int], None] | None = None
          ) -> tuple[DistanceTable, dict[str, Any]]:
    """Evaluate ``distance`` (the head's default method) on resolution^3 nodes, round the values
    to float16 as they are stored, measure the interpolation error on held-out points to set the
    margin, and check the result on a second held-out set. Returns the table and its record
    (scene.json's ``distance.table``). ``floor``/``ceiling``: the head's answer range (r_min, r_max)."""
    if not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
        raise ValueError(f"resolution must be in [{MIN_RESOLUTION}, {MAX_RESOLUTION}], got {resolution}")
    t0 = time.perf_counter()
    lo_a, hi_a = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    grid = nodes(lo, hi, (resolution,) * 3)
    values = _chunked(distance, grid, progress).reshape((resolution,) * 3)
    values = values.astype(np.float16).astype(np.float32)  # what the file holds, measured as served
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    near = floor + 0.5 * (ceiling - floor)
    raw = DistanceTable(torch.from_numpy(values), tuple(lo), tuple(hi), margin=0.0, floor=-math.inf)  # type: ignore[arg-type]
    a = held_out(values, lo_a, hi_a, near, points, rng)
    err_a = np.abs(raw.interpolate(torch.from_numpy(a), False)[0].numpy() - _chunked(distance, a))
    margin = float(safety * err_a.max())
    table = DistanceTable(torch.from_numpy(values), tuple(lo), tuple(hi), margin=margin, floor=float(floor))  # type: ignore[arg-type]
    b = torch.from_numpy(held_out(values, lo_a, hi_a, near, points, rng))
    served, g_t = table.query(b, True)
    head_d, head_g = gradient(b)
    diff = (served - head_d).numpy()
    claims_more = diff > 1e-6
    close = (head_d < near).numpy()
    assert g_t is not None
    cos = torch.nn.functional.cosine_similarity(g_t, head_g, dim=-1, eps=1e-12).numpy()
    moving = close & (np.linalg.norm(g_t.numpy(), axis=1) > 0)
    record = {
        "file": TABLE_FILE, "resolution": resolution, "dtype": "float16", "margin": round(margin, 6),
        "memory_bytes": resolution ** 3 * 4,
        "error": {"median": float(np.median(np.abs(diff))), "p99": float(np.percentile(np.abs(diff), 99)),
                  "max": float(np.abs(diff).max())},
        "false_free_vs_head": float(claims_more.mean()),
        "gradient_cosine_median_near": float(np.median(cos[moving])) if moving.any() else None,
        "held_out_points": points, "seed": seed, "safety_factor": safety, "build_s": round(build_s, 1),
        "rule": ("trilinear interpolation of the head's distance on resolution^3 nodes over the bounds (float16), "
                 "minus margin = safety_factor x the largest |interpolant - head| on held-out points (half uniform, "
                 "half near obstacles), at least r_min; error and false_free_vs_head (the share of a second "
                 "held-out set where the table answers more than the head) measured against the head "
                 "(nerfgrad.table)"),
    }
    return table, record


def save(table: DistanceTable, scene_dir: Path) -> Path:
    """Write the table beside the scene's weights as float16 (half the bytes; the rounding is in
    the measured error, which was taken after it)."""
    import os
    import tempfile

    from safetensors.torch import save_file

    path = Path(scene_dir) / TABLE_FILE
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{TABLE_FILE}.")
    os.close(fd)
    try:  # beside and renamed into place: a server loading the scene never reads half a file
        save_file({TABLE_KEY: table.values.to(torch.float16).contiguous()}, tmp,
                  metadata={"format": "nerfgrad-distance-table"})
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def from_values(values: torch.Tensor, record: Mapping[str, Any], lo: tuple[float, ...], hi: tuple[float, ...],
                floor: float) -> DistanceTable:
    """The table as the scene loader hands it over (values already checked)."""
    return DistanceTable(values.to(torch.float32).contiguous(), tuple(lo), tuple(hi),  # type: ignore[arg-type]
                         margin=float(record["margin"]), floor=float(floor))
