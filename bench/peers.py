"""Peers benchmark (issue 8): nerfgrad's served head against what a planner would use instead,
side by side in one run, on one seeded query set, with the command that reproduces it.

    .venv/bin/python bench/peers.py                 # scenes/lego + runs/bake-lego -> reports/peers.md
    .venv/bin/python bench/peers.py --quick         # smoke run: small sets, coarse grids, short service run
    .venv/bin/python bench/peers.py --scenes DIR --scene NAME --nerf DIR --work DIR --out DIR

Needs a finished `nerfgrad bake` (the scene and its work dir: the baked densities, the chosen
threshold, the kd-tree ground truth) and the NeRF artifact the scene was baked from.

The methods, every one answering "distance (or cost) and its gradient at these points":

1. ``nerfgrad``: the scene's Engine (what the service runs), ``Engine.gradient``. The ``logit``
   method is the paper's one forward + one backward pass at the scene's depth k; ``bisection``
   is one trunk pass, ``steps`` head-only passes, one forward and one backward. Both are run;
   the one scene.json serves is marked.
2. ``NeRF sampling S=...``: as NeRF-Navigation does it, the full NeRF density sigma at S points
   x + o_s around each query x (sigma = relu(nerf.density) inside the NeRF's occupancy grid and 0
   outside it, the definition the bake and the renderer use), the obstacle *cost*
   c(x) = mean_s sigma(x + o_s), and the gradient of the linear least-squares fit of sigma over the
   stencil, grad sigma ~ (sum_s o_s o_s^T)^-1 sum_s (sigma_s - mean sigma) o_s; the distance
   gradient is -grad sigma (cost grows towards obstacles). For S=6 this is exactly central
   differences with step rho. Stencils (rho the stencil radius, world units):
   6 = +-rho on each axis; 26 = rho * {-1,0,1}^3 minus the centre; 125 = rho * {-1,-1/2,0,1/2,1}^3
   (centre included); 500 = uniform in the ball of radius rho (seeded, the same offsets for every
   query). The cost is a density, not a length: there is no map from it to a metric distance
   (sigma is 0 in all free space beyond rho), so distance MAE is *not applicable* and is reported
   as such.
3. ``kd-tree``: exact Euclidean nearest neighbour over the baked occupied cell centres
   (scipy cKDTree), gradient = direction from the nearest point to the query. Unsigned. Two
   variants: all occupied cells (what the paper stores), and only surface cells (exactly the same
   distances outside obstacles, see groundtruth.PointCloudTruth). The ground truth *is* such a
   tree, so outside obstacles this method is exact by construction: it is here for its cost.
4. ``ESDF grid R^3``: a dense signed distance grid over the scene box, as voxblox/nvblox keep one.
   A voxel is occupied when a baked occupied cell centre falls in it (R below the bake's
   resolution) or when the bake cell under its centre is occupied (R at or above it); values at
   voxel centres are scipy.ndimage.distance_transform_edt of the free voxels minus that of the
   occupied ones (signed: negative inside), float32. Queried by trilinear interpolation of the
   voxel-centre values; the gradient is the exact derivative of that trilinear interpolant (not
   central differences), zero along an axis beyond the outermost voxel centres. 128, 256 and
   500 as the issue asks; 32 and 64 as extra rows to find the grid that matches nerfgrad.

Metrics (world units; the scene's trained radius range [r_lo, r_hi] is what nerfgrad resolves):

- throughput: distance + gradient, points/s, from the best wall time of repeated calls (as
  bench/engine.py times; the median is in peers.json) on the first B points of the shuffled
  query set (B = 4096 and 65536 in the table, more in the figure); the representation is built
  before timing. torch methods (nerfgrad, NeRF sampling, the grid's trilinear lookup) use
  ``--threads`` threads; cKDTree.query as many workers. A (method, B) whose single call is
  estimated (from its rate at the next smaller B) above a cap (60 s; 5 s with --quick) is not
  run, and the table says so with the estimate.
- memory of the representation, bytes: nerfgrad = the tensors of geometry.safetensors; NeRF
  sampling = the density path's parameters (point layers + alpha layer, float32) + the packed
  occupancy grid bits (colour layers not counted); kd-tree = points (float64) + index
  permutation (int64) + 72 bytes per tree node (scipy's ckdtreenode; matches pickle within 0.1%);
  ESDF grid = R^3 float32 distances (no weights, colours or block hashing counted).
- distance MAE against the ground-truth ESDF (PointCloudTruth.signed_distance) on all queries:
  *clipped* = both clipped to [r_lo, r_hi] (occupancy/evaluate.distance_metrics, the headline,
  comparable across methods), *band* = only points whose true ESDF lies in [r_lo, r_hi], no
  clipping, and *unclipped* = all points, raw values.
- gradient: median cosine between the method's gradient and the true unit ESDF gradient on the
  near queries (0 < ESDF <= near); a zero gradient counts as cosine 0 (evaluate.cosine_stats).

The service part reuses bench/rest.py's `Server` (`nerfgrad serve` in a subprocess, REST and
gRPC in one process) and bench/rest.py's REST load generator, and drives gRPC with the asyncio
client: C closed-loop clients, each sending one gradient request of ``--service-points`` points
at a time, batching on and off. Client and server share the machine's cores.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy import ndimage  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402
from tqdm import tqdm  # noqa: E402

from nerfgrad.build.evaluate import cosine_stats, distance_metrics, near_points, uniform_points  # noqa: E402
from nerfgrad.build.groundtruth import GroundTruth  # noqa: E402
from nerfgrad.build.nerf.render import OccupancyGrid  # noqa: E402
from nerfgrad.engine import Engine  # noqa: E402
from nerfgrad.model.config import (
    Normalisation,  # noqa: E402
    RadiusRange,  # noqa: E402
)
from nerfgrad.model.nerf import NeRF  # noqa: E402

#: ``points (N,3) float32 -> (distance or cost (N,), gradient (N,3))``, numpy float32 out.
Query = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

STENCILS = (6, 26, 125, 500)
KDTREE_NODE_BYTES = 72  # sizeof(ckdtreenode): 9 x 8-byte fields


@dataclass
class Method:
    """One peer: a query function, whether its first output is a metric distance, its memory."""

    name: str
    family: str  # nerfgrad | sampling | kdtree | grid
    query: Query
    memory_bytes: int
    memory_note: str
    has_distance: bool = True
    build_s: float = 0.0
    note: str = ""
    extra: dict = field(default_factory=dict)


# --- 1. nerfgrad ------------------------------------------------------------------------------

def nerfgrad_method(engine: Engine, method: str, served: bool) -> Method:
    from safetensors.torch import load_file

    from nerfgrad.scene import WEIGHTS

    tensors = load_file(str(engine.scene.path / WEIGHTS))
    mem = sum(t.numel() * t.element_size() for t in tensors.values())

    def q(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, g = engine.gradient(x, method)
        return d.numpy(), g.numpy()

    s = engine.scene
    how = ("1 forward + 1 backward" if method == "logit"
           else f"trunk + {s.distance.bisection_steps} head passes + 1 forward + 1 backward")
    return Method(f"nerfgrad {method}" + (" (served)" if served else ""), "nerfgrad", q, mem,
                  f"{len(tensors)} tensors of {WEIGHTS} (float32)", note=f"k={s.k}, {how}",
                  extra={"method": method, "served": served})


# --- 2. NeRF sampling -------------------------------------------------------------------------

def nerf_density(model: NeRF, grid: OccupancyGrid) -> Callable[[torch.Tensor], torch.Tensor]:
    """sigma(x) = relu(model.density(x)) inside the occupancy grid, 0 outside (the NeRF's definition)."""

    @torch.no_grad()
    def sigma(p: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(p.shape[0], dtype=torch.float32)
        live = grid.lookup(p).nonzero().squeeze(-1)
        sigma.asked += p.shape[0]  # type: ignore[attr-defined]
        sigma.live += live.numel()  # type: ignore[attr-defined]
        if live.numel():
            out[live] = torch.relu(model.density(p[live]))
        return out
    sigma.asked = sigma.live = 0  # type: ignore[attr-defined]  # how many stencil points reach the MLP
    return sigma


def nerf_density_bytes(model: NeRF, grid: OccupancyGrid) -> int:
    params = [p for n, p in model.named_parameters() if n.startswith(("pts_linears.", "alpha_linear."))]
    return sum(p.numel() * p.element_size() for p in params) + (grid.res ** 3 + 7) // 8


def stencil(s: int, radius: float, seed: int = 0) -> np.ndarray:
    """(S,3) offsets, world units: 6 = +-axes, 26 = 3^3 minus centre, 125 = 5^3, 500 = random ball."""
    if s == 6:
        o = np.concatenate((np.eye(3), -np.eye(3)))
    elif s in (26, 125):
        t = np.linspace(-1.0, 1.0, 3 if s == 26 else 5)
        o = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
        if s == 26:
            o = o[np.abs(o).sum(-1) > 0]
    elif s == 500:
        rng = np.random.default_rng(seed)
        v = rng.normal(size=(s, 3))
        o = v / np.linalg.norm(v, axis=-1, keepdims=True) * rng.uniform(0, 1, (s, 1)) ** (1 / 3)
    else:
        raise ValueError(f"no stencil with {s} points (have {STENCILS})")
    assert len(o) == s
    return radius * o


def sampling_query(density: Callable[[torch.Tensor], torch.Tensor], offsets: np.ndarray,
                   chunk_points: int = 65536) -> Query:
    """Cost mean_s sigma(x + o_s) and the least-squares distance gradient -grad sigma (see the module doc)."""
    o = torch.as_tensor(offsets, dtype=torch.float32)
    s = o.shape[0]
    solve = torch.linalg.inv(o.T @ o)  # (3,3); the stencils are full rank
    per = max(1, chunk_points // s)

    def q(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xt = torch.as_tensor(x, dtype=torch.float32)
        cost = torch.empty(xt.shape[0])
        grad = torch.empty(xt.shape[0], 3)
        for i in range(0, xt.shape[0], per):
            xc = xt[i:i + per]
            sig = density((xc[:, None, :] + o).reshape(-1, 3)).view(-1, s)
            cost[i:i + per] = sig.mean(1)
            grad[i:i + per] = -((sig - sig.mean(1, keepdim=True)) @ o) @ solve
        return cost.numpy(), grad.numpy()
    return q


def sampling_method(density, model_bytes: int, s: int, radius: float, seed: int) -> Method:
    return Method(f"NeRF sampling S={s}", "sampling", sampling_query(density, stencil(s, radius, seed)), model_bytes,
                  "NeRF density layers (float32) + occupancy grid bits", has_distance=False,
                  note=f"rho={radius:g}; cost, not a distance", extra={"S": s, "rho": radius})


# --- 3. kd-tree -------------------------------------------------------------------------------

def kdtree_bytes(tree: cKDTree) -> int:
    return int(tree.data.nbytes + tree.indices.nbytes + tree.size * KDTREE_NODE_BYTES)


def kdtree_method(points: np.ndarray, name: str, workers: int) -> Method:
    t = time.perf_counter()
    tree = cKDTree(np.asarray(points, dtype=np.float64))
    build = time.perf_counter() - t

    def q(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, i = tree.query(np.asarray(x, dtype=np.float64), workers=workers)
        g = (x - tree.data[i]) / np.maximum(d, 1e-12)[:, None]
        return d.astype(np.float32), g.astype(np.float32)

    return Method(name, "kdtree", q, kdtree_bytes(tree), f"{len(points)} points float64 + index int64 + "
                  f"{tree.size} nodes x {KDTREE_NODE_BYTES} B", build_s=build, note="unsigned",
                  extra={"points": int(len(points))})


# --- 4. dense ESDF grid -----------------------------------------------------------------------

def occupancy_at(index: np.ndarray, src_res: int, res: int) -> np.ndarray:
    """A (res,)^3 boolean grid from occupied cells ``index`` (M,3) of a src_res^3 grid over the same box.

    res < src_res: a voxel is occupied if an occupied source cell centre falls in it (how a
    voxel map integrates points). res >= src_res: if the source cell under its centre is occupied.
    """
    occ = np.zeros((res,) * 3, dtype=bool)
    if res < src_res:
        j = ((2 * index.astype(np.int64) + 1) * res) // (2 * src_res)
        occ[j[:, 0], j[:, 1], j[:, 2]] = True
        return occ
    src = np.zeros((src_res,) * 3, dtype=bool)
    src[index[:, 0], index[:, 1], index[:, 2]] = True
    m = ((2 * np.arange(res) + 1) * src_res) // (2 * res)
    return src[np.ix_(m, m, m)]


def signed_edt(occ: np.ndarray, voxel: float) -> np.ndarray:
    """Signed Euclidean distance at voxel centres, float32: + to the nearest occupied centre outside,
    - to the nearest free centre inside (the ground truth's convention)."""
    if not occ.any() or occ.all():
        raise ValueError("the grid needs both occupied and free voxels")
    out = ndimage.distance_transform_edt(~occ, sampling=voxel).astype(np.float32)
    # inside distances only exist within the occupied bounding box (+1 voxel of free border)
    sl = []
    for ax in range(3):
        hit = np.flatnonzero(occ.any(axis=tuple(a for a in range(3) if a != ax)))
        sl.append(slice(max(hit[0] - 1, 0), min(hit[-1] + 2, occ.shape[ax])))
    sub = tuple(sl)
    out[sub] -= ndimage.distance_transform_edt(occ[sub], sampling=voxel).astype(np.float32)
    return out


class VoxelEsdf:
    """Trilinear interpolation of voxel-centre values over [lo, hi]^3 and its exact gradient (torch)."""

    def __init__(self, values: np.ndarray, lo: float, hi: float) -> None:
        self.res = int(values.shape[0])
        if values.shape != (self.res,) * 3 or self.res < 2:
            raise ValueError(f"need a cubic grid of at least 2^3, got {values.shape}")
        self.lo, self.voxel = float(lo), (float(hi) - float(lo)) / self.res
        self.flat = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32).reshape(-1))

    @property
    def nbytes(self) -> int:
        return self.flat.numel() * self.flat.element_size()

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.res
        u = torch.as_tensor(x, dtype=torch.float32) / self.voxel - (self.lo / self.voxel + 0.5)
        uc = u.clamp(0, r - 1)
        i0 = uc.floor().clamp(max=r - 2)
        t = uc - i0
        i0 = i0.long()
        base = (i0[:, 0] * r + i0[:, 1]) * r + i0[:, 2]
        sx, sy = r * r, r
        f = self.flat
        c000, c100, c010, c001 = f[base], f[base + sx], f[base + sy], f[base + 1]
        c110, c101, c011, c111 = f[base + sx + sy], f[base + sx + 1], f[base + sy + 1], f[base + sx + sy + 1]
        tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
        d00, d10, d01, d11 = c100 - c000, c110 - c010, c101 - c001, c111 - c011  # along x
        c00, c10, c01, c11 = c000 + tx * d00, c010 + tx * d10, c001 + tx * d01, c011 + tx * d11
        c0, c1 = c00 + ty * (c10 - c00), c01 + ty * (c11 - c01)
        d = c0 + tz * (c1 - c0)
        gx = (1 - tz) * ((1 - ty) * d00 + ty * d10) + tz * ((1 - ty) * d01 + ty * d11)
        gy = (1 - tz) * (c10 - c00) + tz * (c11 - c01)
        gz = c1 - c0
        g = torch.stack((gx, gy, gz), -1) / self.voxel
        g = torch.where(u == uc, g, torch.zeros_like(g))  # held constant beyond the outer centres
        return d.numpy(), g.numpy()


def grid_method(index: np.ndarray, src_res: int, lo: float, hi: float, res: int, extra_row: bool) -> Method:
    t = time.perf_counter()
    field_ = VoxelEsdf(signed_edt(occupancy_at(index, src_res, res), (hi - lo) / res), lo, hi)
    build = time.perf_counter() - t
    return Method(f"ESDF grid {res}^3", "grid", field_, field_.nbytes, f"{res}^3 float32", build_s=build,
                  note=f"voxel {field_.voxel:.4f}; trilinear" + ("; extra row" if extra_row else ""),
                  extra={"res": res})


# --- measurement ------------------------------------------------------------------------------

@dataclass(frozen=True)
class QuerySet:
    """The seeded queries: ``uniform`` in the box, then ``near`` (0 < ESDF <= near), with their truth."""

    x: np.ndarray  # (U + N, 3) float32
    esdf: np.ndarray  # (U + N,)
    n_uniform: int
    near_grad: np.ndarray  # (N, 3) unit ESDF gradient at the near points
    order: np.ndarray  # a fixed shuffle of all points: batches for timing are x[order[:B]]

    @property
    def near_x(self) -> np.ndarray:
        return self.x[self.n_uniform:]

    @staticmethod
    def draw(truth: GroundTruth, norm: Normalisation, n_uniform: int, n_near: int, near: float, seed: int) -> "QuerySet":
        xu = uniform_points(norm, n_uniform, seed=seed)
        xn = near_points(truth, norm, n_near, near, seed=seed + 1)
        x = np.concatenate((xu, xn)).astype(np.float32)
        x64 = x.astype(np.float64)  # the truth of exactly the float32 points the methods see
        return QuerySet(x=x, esdf=truth.signed_distance(x64), n_uniform=n_uniform,
                        near_grad=truth.signed_distance_gradient(x64[n_uniform:]),
                        order=np.random.default_rng(seed + 2).permutation(len(x)))

    def batch(self, b: int) -> np.ndarray:
        return np.ascontiguousarray(self.x[self.order[:b]])


def chunked(q: Query, x: np.ndarray, chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    ds, gs = zip(*(q(x[i:i + chunk]) for i in range(0, len(x), chunk)))
    return np.concatenate(ds).astype(np.float64), np.concatenate(gs).astype(np.float64)


def accuracy(m: Method, qs: QuerySet, rr: RadiusRange, grad_n: int | None) -> dict:
    """Distance MAE (clipped / band / unclipped, all queries) and gradient cosine (near queries)."""
    out: dict = {}
    if m.has_distance:
        d, _ = chunked(m.query, qs.x)
        dm = distance_metrics(d, qs.esdf, rr)
        out["mae_clipped"], out["mae_band"], out["band_fraction"] = dm["mae_world_clipped"], dm["mae_world_band"], dm["band_fraction"]
        out["mae_unclipped"] = float(np.abs(d - qs.esdf).mean())
        u = qs.n_uniform
        out["mae_clipped_uniform"] = distance_metrics(d[:u], qs.esdf[:u], rr)["mae_world_clipped"]
        out["mae_clipped_near"] = distance_metrics(d[u:], qs.esdf[u:], rr)["mae_world_clipped"]
    n = len(qs.near_x) if grad_n is None else min(grad_n, len(qs.near_x))
    _, g = chunked(m.query, qs.near_x[:n])
    out["cosine"] = cosine_stats(g, qs.near_grad[:n])
    out["zero_gradient_fraction"] = float((np.abs(g).sum(-1) == 0).mean())
    return out


def time_calls(q: Query, x: np.ndarray, min_time: float, max_calls: int) -> list[float]:
    ts: list[float] = []
    while not ts or (sum(ts) < min_time and len(ts) < max_calls):
        t = time.perf_counter()
        q(x)
        ts.append(time.perf_counter() - t)
    return ts


def throughput(m: Method, qs: QuerySet, batches: list[int], min_time: float, max_calls: int, cap_s: float,
               bar: tqdm) -> dict[int, dict]:
    """points/s per batch size (ascending); a batch whose estimated call exceeds cap_s is skipped."""
    m.query(qs.batch(min(256, batches[0] if batches else 256)))  # first-call costs
    out: dict[int, dict] = {}
    rate = None
    for b in sorted(batches):
        x = qs.batch(b)
        est = b / rate if rate else 0.0
        if est > cap_s:
            out[b] = {"skipped": True, "est_call_s": est}
            bar.update()
            continue
        if est < 2.0:
            m.query(x)  # warm at this size (allocator growth); too dear for the slow ones
        ts = time_calls(m.query, x, min_time, max_calls)
        rate = b / min(ts)  # best of the calls: other jobs on a shared machine only ever add time
        out[b] = {"points_per_s": rate, "best_call_s": min(ts), "median_call_s": float(np.median(ts)), "calls": len(ts)}
        bar.update()
    return out


# --- service ----------------------------------------------------------------------------------

async def closed_loop(call: Callable[[int], object], clients: int, seconds: float) -> dict:
    """``clients`` tasks, each awaiting ``call(i)`` back to back for ``seconds``; the same record as
    bench/rest.py's ``_load`` (which drives REST here: raw HTTP/1.1, cheaper than any client library)."""
    lat: list[float] = []
    t_end = time.perf_counter() + seconds

    async def worker(i: int) -> None:
        await call(i)  # warm the channel
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            await call(i)
            lat.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    await asyncio.gather(*(worker(i) for i in range(clients)))
    wall = time.perf_counter() - t0
    a = np.sort(np.array(lat))
    return {"clients": clients, "requests": len(a), "errors": 0, "rps": len(a) / wall,
            "p50_ms": 1e3 * float(a[len(a) // 2]), "p99_ms": 1e3 * float(a[min(len(a) - 1, int(0.99 * len(a)))])}


def service_bench(scenes: Path, scene: str, qs: QuerySet, levels: list[int], seconds: float, points: int,
                  threads: int) -> dict:
    """points/s against concurrent clients: REST (bench/rest.py's load generator) and gRPC (unary
    Gradient through nerfgrad_client.AsyncGrpcClient), batching on and off, one server each
    (bench/rest.py's Server, which serves both protocols)."""
    import rest  # bench/rest.py: this folder is sys.path[0] when peers.py runs as a script

    from nerfgrad_client import AsyncGrpcClient

    pts = qs.near_x[np.random.default_rng(99).integers(0, len(qs.near_x), points)].astype(np.float64)
    req = rest._request("POST", f"/scenes/{scene}/gradient", json.dumps({"points": pts.tolist()}).encode(),
                        {"Content-Type": "application/json"})

    async def grpc_levels(target: str, bar: tqdm) -> dict:
        out = {}
        async with AsyncGrpcClient(target, timeout=120, retries=0) as client:
            for c in levels:
                out[c] = await closed_loop(lambda i: client.gradient(scene, pts), c, seconds)
                bar.update()
        return out

    res: dict = {"points_per_request": points, "duration_s": seconds, "server_threads": threads}
    with tqdm(total=4 * len(levels), desc="service (REST + gRPC, batching on/off)") as bar:
        for label, extra in (("batching on", []), ("batching off", ["--no-batching"])):
            with rest.Server(scenes, ["--threads", str(threads), *extra]) as srv:
                res[label] = {"REST": {}, "gRPC": asyncio.run(grpc_levels(f"127.0.0.1:{srv.grpc}", bar))}
                for c in levels:
                    res[label]["REST"][c] = asyncio.run(rest._load(srv.port, req, c, seconds))
                    bar.update()
                for proto in ("REST", "gRPC"):
                    for r in res[label][proto].values():
                        r["points_per_s"] = r["rps"] * points
    return res


# --- report -----------------------------------------------------------------------------------

def _fmt_rate(v: dict | None) -> str:
    if v is None:
        return "–"
    if v.get("skipped"):
        return f"not run (est. {v['est_call_s']:.0f} s/call)"
    return f"{v['points_per_s']:,.0f}"


def _fmt_bytes(b: int) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= k:
            return f"{b / k:.3g} {unit}"
    return f"{b} B"


def _best_rate(r: dict) -> float:
    return max((v["points_per_s"] for v in r["throughput"].values() if not v.get("skipped")), default=float("nan"))


def _rate_at(r: dict, b: int) -> float:
    v = r["throughput"].get(b)
    return float("nan") if v is None or v.get("skipped") else v["points_per_s"]


def findings(res: dict) -> list[str]:
    """Plain sentences: the targets, and where a classical method wins and by how much."""
    out = []

    # target 1: >= 10x the sampling throughput at equal or better gradient accuracy
    rho_best = res.get("stencil_radius_sweep", {})
    ng = [r for r in res["methods"] if r["family"] == "nerfgrad"]
    for r in (x for x in res["methods"] if x["family"] == "sampling"):
        s = r["extra"]["S"]
        bs = [b for b in res["table_batches"]
              if _rate_at(r, b) == _rate_at(r, b) and all(_rate_at(n, b) == _rate_at(n, b) for n in ng)]
        if not bs:
            out.append(f"Target 1, S={s}: not timed at a table batch size together with nerfgrad.")
            continue
        cos_s = max([r["accuracy"]["cosine"]["median"]] + [v["cosine_median"] for v in rho_best.get(str(s), {}).values()])
        parts = []
        for n in ng:
            cos_n = n["accuracy"]["cosine"]["median"]
            speeds = {b: _rate_at(n, b) / _rate_at(r, b) for b in bs}
            met = [b for b, v in speeds.items() if v >= 10 and cos_n >= cos_s]
            verdict = ("met at every batch" if len(met) == len(bs) else
                       f"met at batch {', '.join(map(str, met))} only" if met else
                       "not met (" + " and ".join(w for w, bad in (("under 10x", max(speeds.values()) < 10),
                                                                    ("a lower cosine", cos_n < cos_s)) if bad) + ")")
            parts.append(f"{n['name']}: " + ", ".join(f"{v:,.1f}x the points/s at batch {b}" for b, v in speeds.items())
                         + f", median cosine {cos_n:.3f}, {verdict}")
        out.append(f"Target 1, S={s} (sampling's median cosine {cos_s:.3f}, its best over the table and the stencil "
                   "radii tried): " + "; ".join(parts) + ".")
    # target 2: at most 1/100 the memory of the dense grid that matches its accuracy
    grids = sorted((r for r in res["methods"] if r["family"] == "grid"), key=lambda r: r["extra"]["res"])
    for n in ng:
        nm = n["name"]
        mae_n, cos_n = n["accuracy"]["mae_clipped"], n["accuracy"]["cosine"]["median"]
        match = next((g for g in grids if g["accuracy"]["mae_clipped"] <= mae_n), None)
        if match is None:
            out.append(f"Target 2 ({nm}): no grid up to {grids[-1]['extra']['res']}^3 matches its clipped MAE "
                       f"{mae_n:.4f}; its memory is {n['memory_bytes'] / grids[-1]['memory_bytes']:.2e} of the finest.")
            continue
        ratio = n["memory_bytes"] / match["memory_bytes"]
        coarser = " (the coarsest grid tried: a coarser one might match too)" if match is grids[0] else ""
        out.append(f"Target 2 ({nm}, clipped MAE {mae_n:.4f}, cosine {cos_n:.3f}): the coarsest grid at least as accurate "
                   f"is {match['name']}{coarser}, MAE {match['accuracy']['mae_clipped']:.4f}, cosine "
                   f"{match['accuracy']['cosine']['median']:.3f}, {_fmt_bytes(match['memory_bytes'])}; nerfgrad needs "
                   f"{f'1/{1 / ratio:,.0f}' if ratio < 1 else f'{ratio:.3g}x'} of its memory "
                   f"({_fmt_bytes(n['memory_bytes'])}; the target is 1/100 or less). {'Met' if ratio <= 0.01 else 'Not met'}.")
    fr = [r["extra"]["mlp_fraction"] for r in res["methods"] if "mlp_fraction" in r["extra"]]
    if fr:
        out.append(f"NeRF sampling is as fast as it is because the NeRF's occupancy grid lets only "
                   f"{min(fr):.0%}-{max(fr):.0%} of its stencil points (on the 4096-point timing batch) reach the MLP: "
                   f"density is 0 outside the grid by definition. A NeRF without such a grid would run about "
                   f"{1 / max(float(np.mean(fr)), 1e-9):.0f}x as many MLP evaluations per query.")
    # where classical methods win: against the best nerfgrad variant on each axis
    peak = {r["name"]: max((_rate_at(r, b), b) for b in res["table_batches"] if _rate_at(r, b) == _rate_at(r, b))
            for r in res["methods"] if any(_rate_at(r, b) == _rate_at(r, b) for b in res["table_batches"])}
    fast = max(ng, key=lambda n: peak[n["name"]][0])
    exact = min(ng, key=lambda n: n["accuracy"]["mae_clipped"])
    aligned = max(ng, key=lambda n: n["accuracy"]["cosine"]["median"])
    small = min(n["memory_bytes"] for n in ng)
    for r in (x for x in res["methods"] if x["family"] in ("kdtree", "grid")):
        a, (cr, cb), (fr_, fb) = r["accuracy"], peak[r["name"]], peak[fast["name"]]
        wins = []
        if cr > fr_:
            wins.append(f"{cr / fr_:,.1f}x the peak throughput of {fast['name']} ({cr:,.0f} points/s at batch {cb} "
                        f"against {fr_:,.0f} at batch {fb})")
        ea, en = a["mae_clipped"], exact["accuracy"]["mae_clipped"]
        if ea < en:
            wins.append(f"a clipped MAE of {ea:.2g} against {en:.4f} ({exact['name']})" if ea < 1e-4
                        else f"{en / ea:.1f}x lower clipped MAE than {exact['name']} ({ea:.4f} vs {en:.4f})")
        ca, cn = a["cosine"]["median"], aligned["accuracy"]["cosine"]["median"]
        if ca > cn:
            wins.append(f"a higher median cosine than {aligned['name']} ({ca:.3f} vs {cn:.3f})")
        mem = f"{r['memory_bytes'] / small:,.3g}x nerfgrad's memory ({_fmt_bytes(r['memory_bytes'])} against {_fmt_bytes(small)})"
        out.append(f"{r['name']} beats every nerfgrad variant on " + "; ".join(wins) + f", with {mem}."
                   if wins else f"{r['name']} does not beat nerfgrad on throughput, MAE or cosine; {mem}.")
    return out


def write_figures(res: dict, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"nerfgrad": "tab:red", "sampling": "tab:blue", "kdtree": "tab:green", "grid": "tab:purple"}
    names = []

    def size(b: int) -> float:
        return 12.0 * max(np.log10(b) - 3.0, 0.3) ** 2

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    for ax, what in zip(axes, ("cosine", "mae")):
        for r in res["methods"]:
            if what == "mae" and not r["has_distance"]:
                continue
            y = r["accuracy"]["cosine"]["median"] if what == "cosine" else r["accuracy"]["mae_clipped"]
            x = _best_rate(r)
            ax.scatter(x, y, s=size(r["memory_bytes"]), c=colours[r["family"]], alpha=0.55, edgecolors="k")
            label = (r["name"].replace(" (served)", "*").replace("ESDF grid ", "grid ").replace("NeRF sampling ", "")
                     .replace("kd-tree, all occupied cells", "kd all").replace("kd-tree, surface cells", "kd surface"))
            k = sum(1 for q in res["methods"][:res["methods"].index(r)] if q["family"] == r["family"])
            ax.annotate(label, (x, y), fontsize=7, textcoords="offset points",
                        xytext=(5, 5 if k % 2 == 0 else -10))
        ax.set_xscale("log")
        ax.set_xlabel("distance + gradient throughput, points/s (best of the table's batch sizes)")
        ax.set_ylabel("median gradient cosine, near obstacles" if what == "cosine"
                      else "distance MAE, world units (clipped to the trained range)")
        ax.grid(alpha=0.3, which="both")
    for b in (1e4, 1e6, 1e8):
        axes[0].scatter([], [], s=size(int(b)), c="w", edgecolors="k", label=_fmt_bytes(int(b)))
    axes[0].legend(title="memory", loc="lower left", labelspacing=1.6, borderpad=1.0, fontsize=8)
    axes[1].set_yscale("log")
    fig.suptitle("Accuracy against throughput; marker area grows with log(memory); * = served; S=... = NeRF sampling")
    fig.tight_layout()
    fig.savefig(out / "peers_accuracy.png", dpi=120)
    plt.close(fig)
    names.append("peers_accuracy.png")

    fig, ax = plt.subplots(figsize=(9, 5.8))
    maps = {"nerfgrad": "Reds", "sampling": "Blues", "kdtree": "Greens", "grid": "Purples"}
    styles = {"nerfgrad": "-", "sampling": "--", "kdtree": ":", "grid": "-."}
    for fam, cmap in maps.items():
        members = [r for r in res["methods"] if r["family"] == fam]
        shades = plt.get_cmap(cmap)(np.linspace(0.45, 0.95, max(len(members), 1)))
        for r, c, mk in zip(members, shades, "osD^vP*X"):
            pts = sorted((int(b), v["points_per_s"]) for b, v in r["throughput"].items() if not v.get("skipped"))
            if pts:
                ax.plot(*zip(*pts), marker=mk, ms=4, label=r["name"], c=c, ls=styles[fam])
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch size (points per call)")
    ax.set_ylabel("distance + gradient, points/s")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("In-process throughput against batch size")
    fig.tight_layout()
    fig.savefig(out / "peers_batch.png", dpi=120)
    plt.close(fig)
    names.append("peers_batch.png")

    svc = res.get("service")
    if svc:
        fig, ax = plt.subplots(figsize=(8, 5.2))
        for label in ("batching on", "batching off"):
            for proto, mk in (("REST", "o"), ("gRPC", "s")):
                lv = svc[label][proto]
                xs = sorted(int(c) for c in lv)
                ax.plot(xs, [lv[c]["points_per_s"] if c in lv else lv[str(c)]["points_per_s"] for c in xs], marker=mk,
                        ls="-" if label == "batching on" else "--", label=f"{proto}, {label}")
        inproc = next(r for r in res["methods"] if r["family"] == "nerfgrad" and r["extra"]["served"])
        one = inproc["throughput"].get(1)
        if one and not one.get("skipped"):
            ax.axhline(one["points_per_s"], c="grey", ls=":", label=f"{inproc['name']}, in process, batch 1, {res['threads']} threads")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("concurrent clients (closed loop)")
        ax.set_ylabel(f"points/s ({svc['points_per_request']} point(s) per gradient request)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        ax.set_title("Through the service: nerfgrad serve, scene default method")
        fig.tight_layout()
        fig.savefig(out / "peers_service.png", dpi=120)
        plt.close(fig)
        names.append("peers_service.png")
    return names


def write_report(res: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    figs = write_figures(res, out)
    b_lo, b_hi = sorted(res["table_batches"])[:2] if len(res["table_batches"]) > 1 else (res["table_batches"][0],) * 2
    rr = res["radius_range_world"]
    lines = [
        f"# Peers: nerfgrad against what a planner would use instead ({res['scene']})",
        "",
        "Reproduce (from the repository root, after `nerfgrad bake " + res["scene"] + "`):",
        "",
        "```",
        res["command"],
        "```",
        "",
        f"`--work` is the work dir of the bake that wrote the scene (`nerfgrad bake {res['scene']}` uses "
        f"runs/bake-{res['scene']} unless told otherwise); here {res.get('work', '?')}.",
        "",
        f"Machine: {res['machine']}. {res['threads']} torch threads / kd-tree workers. Wall time of the run: "
        f"{res['wall_s']:.0f} s. Timings depend on the machine and on what else ran on it: 1-minute load average "
        f"{res['load']['start']['loadavg_1m']} at the start and {res['load']['end']['loadavg_1m']} at the end; other "
        f"processes busy at the start: {'; '.join(res['load']['start']['busy']) or 'none above 10% CPU'}.",
        "",
        f"Queries (seed {res['seed']}): {res['n_uniform']:,} uniform in the scene box and {res['n_near']:,} with "
        f"0 < true ESDF <= {res['near']} (outside obstacles, within {res['near']} of one). The trained radius range, "
        f"what nerfgrad resolves, is [{rr[0]:.4g}, {rr[1]:.4g}] world units; {res['band_fraction']:.1%} of the queries "
        f"have a true ESDF inside it. Ground truth: the bake's kd-tree ESDF at density threshold "
        f"{res['threshold']:g} ({res['truth_points']:,} surface cells of a {res['bake_res']}^3 bake).",
        "",
        f"| method | points/s @{b_lo} | points/s @{b_hi} | memory | MAE clipped | MAE band | MAE unclipped | "
        f"median cos (near) | build s | notes |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in res["methods"]:
        a = r["accuracy"]
        mae = (f"{a['mae_clipped']:.4f} | {a['mae_band']:.4f} | {a['mae_unclipped']:.4f}" if r["has_distance"]
               else "n/a | n/a | n/a")
        n_cos = a["cosine"]["n"]
        cos = f"{a['cosine']['median']:.3f}" + ("" if n_cos == res["n_near"] else f" (n={n_cos:,})")
        note = r["note"] + (f"; {r['extra']['mlp_fraction']:.0%} of its stencil points reach the MLP"
                            if "mlp_fraction" in r["extra"] else "")
        lines.append(f"| {r['name']} | {_fmt_rate(r['throughput'].get(b_lo))} | {_fmt_rate(r['throughput'].get(b_hi))} | "
                     f"{_fmt_bytes(r['memory_bytes'])} | {mae} | {cos} | {r['build_s']:.1f} | {note} |")
    lines += [
        "",
        "MAE in world units against the ground-truth ESDF over all queries: *clipped* clips both fields to the "
        "trained radius range (the headline; nerfgrad's bisection cannot say more than that range), *band* uses only "
        "queries whose true ESDF is in the range, unclipped; *unclipped* is every query, raw. NeRF sampling gives a "
        "density cost, not a distance: MAE is not applicable. Median cosine: on the near queries (or the first n of "
        "them where shown), zero gradients count as 0. kd-tree rows are exact outside obstacles by construction (the "
        "ground truth is such a tree); their error is inside obstacles, where they are unsigned.",
        "",
    ]
    sweep = res.get("stencil_radius_sweep")
    if sweep:
        radii = sorted({float(k) for v in sweep.values() for k in v})
        lines += ["NeRF sampling: median gradient cosine (and share of exactly-zero gradients) against the stencil "
                  f"radius rho, on the first {res['sweep_n']:,} near queries (the table uses rho = {res['stencil_radius']:g}):",
                  "", "| S | " + " | ".join(f"rho={x:g}" for x in radii) + " |",
                  "|---|" + "---:|" * len(radii)]
        for s, v in sweep.items():
            lines.append(f"| {s} | " + " | ".join(f"{v[f'{x:g}']['cosine_median']:.3f} ({v[f'{x:g}']['zero_fraction']:.0%} zero)"
                                                  for x in radii) + " |")
        lines.append("")
    lines += ["## Findings", ""] + [f"- {s}" for s in findings(res)] + [""]
    lines += ["## Figures", "", "![accuracy against throughput](peers_accuracy.png)", "",
              "![throughput against batch size](peers_batch.png)", ""]
    svc = res.get("service")
    if svc:
        lines += ["![throughput against concurrent clients](peers_service.png)", "",
                  f"Through the service: `nerfgrad serve` (REST and gRPC in one process, {svc['server_threads']} torch "
                  f"thread(s)), C closed-loop clients in this process, each sending one `gradient` request of "
                  f"{svc['points_per_request']} point(s) at a time for {svc['duration_s']:g} s per level, the scene's "
                  "default method. REST: bench/rest.py's raw HTTP/1.1 load generator (JSON bodies); gRPC: unary "
                  "Gradient through nerfgrad_client.AsyncGrpcClient on one channel. Client and server share the "
                  "machine's cores.", "",
                  "| protocol | batching | " + " | ".join(f"C={c}" for c in svc["levels"]) + " |",
                  "|---|---|" + "---:|" * len(svc["levels"])]
        for label in ("batching on", "batching off"):
            for proto in ("REST", "gRPC"):
                lv = svc[label][proto]
                lines.append(f"| {proto} | {label.split()[1]} | " + " | ".join(
                    f"{lv[str(c)]['points_per_s']:,.0f} pts/s, p50 {lv[str(c)]['p50_ms']:.1f} ms" for c in svc["levels"]) + " |")
        lines.append("")
    how = "The methods," + (__doc__ or "").split("The methods,", 1)[-1]
    lines += ["## How each number is made", "", "(bench/peers.py's docstring.)", "", how.strip(), "",
              "## Left out", ""] + [f"- {s}" for s in res["left_out"]] + [""]
    path = out / "peers.md"
    path.write_text("\n".join(lines))
    (out / "peers.json").write_text(json.dumps(res, indent=2) + "\n")
    return path


# --- the run ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Config:
    n_uniform: int = 100_000
    n_near: int = 100_000
    near: float = 0.3
    seed: int = 8
    grad_n_sampling: int = 5_000  # near queries the sampling methods' cosine is measured on
    sweep_n: int = 2_000  # near queries of the stencil-radius sweep
    sweep_radii: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3)
    stencil_radius: float = 0.3
    grids: tuple[int, ...] = (32, 64, 128, 256, 500)
    issue_grids: tuple[int, ...] = (128, 256, 500)
    batches: tuple[int, ...] = (1, 16, 256, 4096, 65536)
    table_batches: tuple[int, ...] = (4096, 65536)
    min_time: float = 1.0
    max_calls: int = 30
    cap_s: float = 60.0
    service_levels: tuple[int, ...] = (1, 4, 16, 64)
    service_duration: float = 3.0

    @staticmethod
    def quick() -> "Config":
        return Config(n_uniform=5_000, n_near=5_000, grad_n_sampling=500, sweep_n=300, sweep_radii=(0.1, 0.3),
                      grids=(32, 64, 128), batches=(1, 256, 4096, 65536), min_time=0.1, max_calls=5, cap_s=5.0,
                      service_levels=(1, 4), service_duration=1.0)


def run(cfg: Config, engine: Engine, density: Callable[[torch.Tensor], torch.Tensor], density_bytes: int,
        truth, qs: QuerySet, occ_index: np.ndarray, bake_res: int, lo: float, hi: float, threads: int,
        service: tuple[Path, str, int, int] | None, info: dict) -> dict:
    """Build every method, measure it, and return the results (what peers.json holds).

    ``truth`` is a PointCloudTruth (its surface points are the second kd-tree), ``occ_index`` the
    occupied cells (M,3) of the bake's ``bake_res``^3 grid over [lo, hi]^3, ``density`` the NeRF's
    sigma (world points in), ``service`` (scenes dir, scene, points per request, server threads) or None.
    """
    before = _others()
    rr = engine.scene.radius_range
    served = engine.scene.distance.method
    methods = [nerfgrad_method(engine, m, m == served) for m in ("logit", "bisection")]
    methods += [sampling_method(density, density_bytes, s, cfg.stencil_radius, cfg.seed) for s in STENCILS]
    centres = lo + (occ_index + 0.5) * ((hi - lo) / bake_res)
    methods += [kdtree_method(centres, "kd-tree, all occupied cells", threads),
                kdtree_method(truth.points, "kd-tree, surface cells", threads)]
    for res_ in tqdm(cfg.grids, desc="ESDF grids (distance_transform_edt)"):
        methods.append(grid_method(occ_index, bake_res, lo, hi, res_, res_ not in cfg.issue_grids))

    rows = []
    with tqdm(total=len(methods), desc="accuracy") as bar:
        for m in methods:
            rows.append({"name": m.name, "family": m.family, "has_distance": m.has_distance,
                         "memory_bytes": int(m.memory_bytes), "memory_note": m.memory_note, "build_s": m.build_s,
                         "note": m.note, "extra": m.extra,
                         "accuracy": accuracy(m, qs, rr, cfg.grad_n_sampling if m.family == "sampling" else None)})
            if m.family == "sampling" and hasattr(density, "asked"):
                # on the timing batch: the share of stencil points inside the NeRF's occupancy grid
                density.asked = density.live = 0  # type: ignore[attr-defined]
                m.query(qs.batch(min(4096, len(qs.x))))
                m.extra["mlp_fraction"] = density.live / max(density.asked, 1)  # type: ignore[attr-defined]
            bar.update()
    sweep: dict = {}
    n_sw = min(cfg.sweep_n, len(qs.near_x))
    with tqdm(total=len(STENCILS) * len(cfg.sweep_radii), desc="stencil radius sweep") as bar:
        for s in STENCILS:
            sweep[str(s)] = {}
            for rho in cfg.sweep_radii:
                _, g = chunked(sampling_query(density, stencil(s, rho, cfg.seed)), qs.near_x[:n_sw])
                sweep[str(s)][f"{rho:g}"] = {"cosine_median": cosine_stats(g, qs.near_grad[:n_sw])["median"],
                                             "zero_fraction": float((np.abs(g).sum(-1) == 0).mean())}
                bar.update()
    batches = sorted(set(cfg.batches) | set(cfg.table_batches))
    with tqdm(total=len(methods) * len(batches), desc="throughput") as bar:
        for m, row in zip(methods, rows):
            row["throughput"] = throughput(m, qs, batches, cfg.min_time, cfg.max_calls, cfg.cap_s, bar)

    svc = None
    if service is not None:
        svc = service_bench(service[0], service[1], qs, list(cfg.service_levels), cfg.service_duration,
                            service[2], service[3])
        svc["levels"] = list(cfg.service_levels)

    left_out = [
        "GPU timings: the service and this benchmark run on the CPU (the machine the product targets here).",
        "voxblox/nvblox themselves: the dense grid is built offline from the bake with an exact EDT, not "
        "integrated incrementally from depth images, and has no block hashing (its memory is the full box).",
        "NeRF sampling's gradient by autograd through the density (NeRF-Navigation differentiates its cost "
        "through the network); the issue asks for finite differences, which is what is measured.",
        "A distance for NeRF sampling: its cost is a density with no metric meaning (MAE n/a).",
    ]
    if any(v.get("skipped") for r in rows for v in r["throughput"].values()):
        left_out.append(f"(method, batch) pairs whose single call was estimated above {cfg.cap_s:g} s "
                        "(from the method's rate at the next smaller batch) were not timed; the table says so.")
    res = {
        "machine": _machine(), "threads": threads, "seed": cfg.seed, "load": {"start": before, "end": _others()},
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.__dict__.items()},
        "n_uniform": qs.n_uniform, "n_near": len(qs.near_x), "near": cfg.near,
        "radius_range_world": [rr.lo, rr.hi], "band_fraction": float(((qs.esdf >= rr.lo) & (qs.esdf <= rr.hi)).mean()),
        "truth_points": int(len(truth.points)), "stencil_radius": cfg.stencil_radius,
        "stencil_radius_sweep": sweep, "sweep_n": n_sw, "table_batches": list(cfg.table_batches),
        "methods": rows, "service": svc, "left_out": left_out, "wall_s": 0.0,
        "git_commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip(),
        **info,
    }
    res = json.loads(json.dumps(res))  # exactly what peers.json holds (int keys become strings)
    for r in res["methods"]:  # batch sizes back to int for the report helpers
        r["throughput"] = {int(b): v for b, v in r["throughput"].items()}
    return res


def _others() -> dict:
    """Load average and the other processes using CPU right now: timings on a shared machine need them."""
    busy = []
    try:
        ps = subprocess.run(["ps", "-eo", "pid=,pcpu=,args=", "--sort=-pcpu"], capture_output=True, text=True,
                            timeout=5).stdout.splitlines()
        for line in ps[:12]:
            pid, cpu, cmd = line.split(None, 2)
            if int(pid) != os.getpid() and float(cpu) >= 10:
                busy.append(f"{' '.join(cmd.split()[:6])[:90]} ({float(cpu):.0f}% CPU)")
    except (OSError, ValueError, subprocess.SubprocessError):
        pass
    return {"loadavg_1m": round(os.getloadavg()[0], 2), "busy": busy[:4]}


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()}, {cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}, torch {torch.__version__}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, default=ROOT / "scenes")
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--nerf", type=Path, default=None, help="NeRF artifact (default <scenes>/<scene>/nerf)")
    ap.add_argument("--work", type=Path, default=None, help="the bake's work dir (default runs/bake-<scene>)")
    ap.add_argument("--out", type=Path, default=None, help="report dir (default reports/; --quick: a temp dir)")
    ap.add_argument("--quick", action="store_true", help="smoke run: small sets, coarse grids, short service run")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stencil-radius", type=float, default=None, help="rho of the sampling stencils, world units")
    ap.add_argument("--service-points", type=int, default=1, help="points per gradient request through the service")
    ap.add_argument("--service-threads", type=int, default=1,
                    help="server torch threads (default 1, as bench/rest.py: the clients need the other core)")
    ap.add_argument("--no-service", action="store_true", help="skip the REST/gRPC part")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="only rewrite the report and figures from a previous run's peers.json")
    args = ap.parse_args(argv)
    if args.from_json:
        res = json.loads(args.from_json.read_text())
        for r in res["methods"]:
            r["throughput"] = {int(b): v for b, v in r["throughput"].items()}
        print(f"[peers] wrote {write_report(res, args.out or args.from_json.parent)}")
        return 0
    t_all = time.time()
    cfg = Config.quick() if args.quick else Config()
    if args.stencil_radius is not None:
        cfg = replace(cfg, stencil_radius=args.stencil_radius)
    torch.set_num_threads(args.threads)

    from nerfgrad.build.bake import BAKE_FILE, BakedDensity
    from nerfgrad.build.nerf.artifact import WEIGHTS as NERF_WEIGHTS
    from nerfgrad.build.nerf.artifact import load_nerf
    from nerfgrad.build.pipeline import load_truth, sha256
    from nerfgrad.scene import load_scene

    scene = load_scene(args.scenes, args.scene)
    nerf_dir = args.nerf or args.scenes / args.scene / "nerf"
    work = args.work or ROOT / "runs" / f"bake-{args.scene}"
    out = args.out or (Path(tempfile.gettempdir()) / "nerfgrad-peers-quick" if args.quick else ROOT / "reports")
    if not (work / BAKE_FILE).is_file():
        raise SystemExit(f"{work}: no finished bake here ({BAKE_FILE} missing); pass --work, the work dir of the bake "
                         f"that wrote the scene (its provenance says: {scene.provenance.get('command', '?')})")
    print(f"[peers] scene {scene.path}, NeRF {nerf_dir}, bake {work}, report -> {out}", flush=True)

    truth, th = load_truth(work, workers=args.threads)
    baked = BakedDensity.load(work / BAKE_FILE)
    occ_index = baked.index(float(th["chosen"]))
    qs = QuerySet.draw(truth, scene.normalisation, cfg.n_uniform, cfg.n_near, cfg.near, cfg.seed)
    print(f"[peers] ground truth: {len(truth.points):,} surface cells, {len(occ_index):,} occupied cells; "
          f"{len(qs.x):,} queries", flush=True)

    want = scene.provenance.get("nerf", {}).get("sha256")
    if want and sha256(nerf_dir / NERF_WEIGHTS) != want:
        raise SystemExit(f"{nerf_dir}: not the NeRF {scene.path} was baked from (sha256 differs from its "
                         "provenance); pass --nerf with that artifact")
    engine = Engine(scene)
    engine.warm_up()
    model, grid, _, _ = load_nerf(nerf_dir)
    cmd = ".venv/bin/python bench/peers.py" + ("" if not (argv or sys.argv[1:]) else " " + shlex.join(argv or sys.argv[1:]))
    res = run(cfg, engine, nerf_density(model, grid), nerf_density_bytes(model, grid), truth, qs, occ_index,
              baked.res, baked.lo, baked.hi, args.threads,
              service=None if args.no_service else (args.scenes, args.scene, args.service_points, args.service_threads),
              info={"scene": args.scene, "command": cmd, "quick": args.quick, "work": str(work), "threshold": float(th["chosen"]), "bake_res": baked.res})
    res["wall_s"] = time.time() - t_all
    path = write_report(res, out)
    print(f"[peers] wrote {path} ({res['wall_s']:.0f} s)")
    print("\n".join(line for line in path.read_text().splitlines() if line.startswith(("| ", "- Target"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
