"""The peer baselines (issue 8): what a planner would use instead of nerfgrad's served head, each
answering the same query, on one seeded query set, measured by the same accuracy metrics.

Why in the package: the peers benchmark (bench.peers, which times them and writes
reports/peers.md), the head-size study (bench.head_size) and the tests (tests/test_peers.py, on
analytic scenes with known answers) use the same methods, query set and metrics; a library
module is what all three can import. Serving never imports it.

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

- throughput (measured by bench.peers): distance + gradient, points/s, from the best wall time of
  repeated calls (as bench.engine times; the median is in peers.json) on the first B points of the
  shuffled query set (B = 4096 and 65536 in the table, more in the figure); the representation is built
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
  *clipped* = both clipped to [r_lo, r_hi] (build/evaluate.distance_metrics, the headline,
  comparable across methods), *band* = only points whose true ESDF lies in [r_lo, r_hi], no
  clipping, and *unclipped* = all points, raw values.
- gradient: median cosine between the method's gradient and the true unit ESDF gradient on the
  near queries (0 < ESDF <= near); a zero gradient counts as cosine 0 (evaluate.cosine_stats).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from nerfgrad.pipeline.evaluate import cosine_stats, distance_metrics, near_points, uniform_points
from nerfgrad.groundtruth import GroundTruth
from nerfgrad.pipeline.nerf.render import OccupancyGrid
from nerfgrad.engine import Engine
from nerfgrad.model.config import Normalisation, RadiusRange
from nerfgrad.model.nerf import NeRF
from nerfgrad.table import trilinear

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
        u = torch.as_tensor(x, dtype=torch.float32) / self.voxel - (self.lo / self.voxel + 0.5)
        d, g = trilinear(self.flat, self.res, u)
        assert g is not None
        g = g / self.voxel
        g = torch.where(u == u.clamp(0, self.res - 1), g, torch.zeros_like(g))  # held constant beyond the outer centres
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
