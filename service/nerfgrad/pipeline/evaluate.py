"""Offline evaluation of a geometry net against a ground truth: held-out accuracy, distance
error, gradient error. Pure numbers here; figures are in :mod:`.figures`.

The distance methods are the ones the service can serve, built from head.py's functions so
that what is evaluated is what is served:
- ``bisection``: (b) the radius where P(obstacle within r) = 0.5, metric by construction,
  clamped to the trained radius range [r_lo, r_hi]; its gradient comes from the implicit
  function theorem.
- ``logit``: (a) the paper's negated logit at one radius with an affine calibration fitted on
  validation samples; gradient by autograd.
- ``regression``: the MSE baseline's output, the ESDF regressed directly; gradient by autograd.

Distance metrics (world units) compare against the kd-tree ESDF. Because (b) cannot resolve
anything outside [r_lo, r_hi] and the head never saw radii outside it, the headline compares
both fields *clipped to [r_lo, r_hi]*; the "band" numbers use only points whose true ESDF lies
inside that range (no clipping at all), and the "paper protocol" numbers min-max normalise the
raw fields over the evaluated set without any clipping, as the paper's Figure 3 does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from nerfgrad.engine import box_faces
from nerfgrad.groundtruth import GroundTruth
from nerfgrad.pipeline.training import sample_batch
from nerfgrad.model.config import HeadTrainConfig, Normalisation, RadiusRange
from nerfgrad.model.fields import DistanceMethod
from nerfgrad.model.head import (
    GeometryNet,
    LogitCalibration,
    bisection_distance_and_gradient,
    fit_affine,
    logit_distance,
)

# --- accuracy ---------------------------------------------------------------------------------

@dataclass
class ValidationSet:
    """A fixed held-out sample from the training distribution (seed distinct from training)."""

    x: torch.Tensor
    r: torch.Tensor
    y: torch.Tensor

    @staticmethod
    def draw(truth: GroundTruth, norm: Normalisation, cfg: HeadTrainConfig, n: int, seed: int) -> "ValidationSet":
        x, r, y = sample_batch(np.random.default_rng(seed), n, norm, cfg.r_min, cfg.r_max, truth, "bce")
        return ValidationSet(x, r, y)


@torch.no_grad()
def accuracy_on(net: GeometryNet, vs: ValidationSet, chunk: int = 65536) -> float:
    """Fraction of samples where sigmoid(lambda) > 0.5 agrees with the label."""
    pred = torch.cat([net(vs.x[i:i + chunk], vs.r[i:i + chunk]) for i in range(0, len(vs.y), chunk)]) >= 0
    return float((pred.float() == vs.y).float().mean())


# --- distance methods -------------------------------------------------------------------------

def bisection_method(net: GeometryNet, rr: RadiusRange, steps: int) -> DistanceMethod:
    def fn(x: torch.Tensor, need_grad: bool):
        return bisection_distance_and_gradient(net, x, rr.lo, rr.hi, steps, need_grad)
    return fn


def _autograd_method(value: Callable[[torch.Tensor], torch.Tensor]) -> DistanceMethod:
    def fn(x: torch.Tensor, need_grad: bool):
        if not need_grad:
            with torch.no_grad():
                return value(x), None
        xg = x.detach().requires_grad_(True)
        with torch.enable_grad():
            d = value(xg)
            (g,) = torch.autograd.grad(d.sum(), xg)
        return d.detach(), g
    return fn


def logit_method(net: GeometryNet, cal: LogitCalibration) -> DistanceMethod:
    return _autograd_method(lambda x: logit_distance(net, x, cal))


def regression_method(net: GeometryNet, r_query: float) -> DistanceMethod:
    """The MSE head ignores r in its targets; it is queried at one fixed r (the range's middle)."""
    return _autograd_method(lambda x: net(x, torch.full(x.shape[:-1], r_query, dtype=x.dtype)))


def with_box_faces(fn: DistanceMethod, lo: np.ndarray, hi: np.ndarray, r_min: float, kind: str) -> DistanceMethod:
    """``fn`` as the engine serves it inside the box [lo, hi]: the exterior is an obstacle whose
    gap to the nearest face answers where it is nearer (:func:`nerfgrad.engine.box_faces`), so
    that the build's figures are of what is served."""
    lo_t, hi_t = torch.as_tensor(lo, dtype=torch.float32), torch.as_tensor(hi, dtype=torch.float32)

    def faced(x: torch.Tensor, need_grad: bool):
        d, g = fn(x, need_grad)
        p = torch.minimum(torch.maximum(x, lo_t), hi_t)
        return box_faces(p, d, g, lo_t, hi_t, r_min, kind, x - p)
    return faced


def batched(fn: DistanceMethod, x: np.ndarray, need_grad: bool, chunk: int = 32768) -> tuple[np.ndarray, np.ndarray | None]:
    xt = torch.from_numpy(np.asarray(x, dtype=np.float32))
    ds, gs = [], []
    for i in range(0, len(xt), chunk):
        d, g = fn(xt[i:i + chunk], need_grad)
        ds.append(d.detach().numpy())
        if need_grad:
            gs.append(g.detach().numpy())
    return np.concatenate(ds).astype(np.float64), (np.concatenate(gs).astype(np.float64) if need_grad else None)


# --- calibration of (a) -----------------------------------------------------------------------

@torch.no_grad()
def fit_logit_calibration(net: GeometryNet, truth: GroundTruth, norm: Normalisation, rr: RadiusRange,
                          radii: list[float], n: int, seed: int) -> tuple[LogitCalibration, list[dict]]:
    """Fit d = scale * (-lambda(x, R)) + offset for each candidate R; keep the R with the lowest MAE.

    Fitted and selected on validation points whose true ESDF lies in the trained range (the
    only distances the head was taught about), on a seed distinct from training and testing.
    """
    x = norm.to_world(np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)))
    e = truth.signed_distance(x)
    sel = (e >= rr.lo) & (e <= rr.hi)
    xt, et = torch.from_numpy(x[sel]).float(), torch.from_numpy(e[sel])
    table, best = [], None
    for radius in radii:
        lam = torch.cat([net(xt[i:i + 65536], torch.full((len(xt[i:i + 65536]),), radius)) for i in range(0, len(xt), 65536)])
        scale, offset = fit_affine(lam, et)
        mae = float(((scale * (-lam.double()) + offset) - et).abs().mean())
        table.append({"radius": radius, "scale": scale, "offset": offset, "val_mae_band": mae, "n": int(sel.sum())})
        if best is None or mae < best[0]:
            best = (mae, LogitCalibration(radius=radius, scale=scale, offset=offset))
    return best[1], table


# --- distance metrics -------------------------------------------------------------------------

def minmax(v: np.ndarray) -> np.ndarray:
    span = float(v.max() - v.min())
    return (v - v.min()) / span if span > 0 else np.zeros_like(v)


def distance_metrics(pred: np.ndarray, esdf: np.ndarray, rr: RadiusRange) -> dict:
    """MAE of a distance field against the ESDF, three ways (see the module docstring)."""
    pc, ec = np.clip(pred, rr.lo, rr.hi), np.clip(esdf, rr.lo, rr.hi)
    band = (esdf >= rr.lo) & (esdf <= rr.hi)
    return {
        "mae_world_clipped": float(np.abs(pc - ec).mean()),
        "mae_norm_clipped": float(np.abs(minmax(pc) - minmax(ec)).mean()),
        "mae_world_band": float(np.abs(pred[band] - esdf[band]).mean()) if band.any() else float("nan"),
        "band_fraction": float(band.mean()),
        "n": int(len(esdf)),
    }


def paper_protocol_mae(raw: np.ndarray, esdf: np.ndarray) -> float:
    """The paper's Figure 3 number: both raw fields min-max normalised over the set, no clipping."""
    return float(np.abs(minmax(raw) - minmax(esdf)).mean())


def slice_points(n: int, lo: float, hi: float, x0: float = 0.0) -> np.ndarray:
    """(n*n, 3) cell centres of the plane x = x0, indexed [iy, iz] (y rows, z columns)."""
    t = lo + (np.arange(n) + 0.5) * (hi - lo) / n
    yy, zz = np.meshgrid(t, t, indexing="ij")
    return np.stack((np.full_like(yy, x0), yy, zz), axis=-1).reshape(-1, 3)


def uniform_points(norm: Normalisation, n: int, seed: int) -> np.ndarray:
    return norm.to_world(np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)))


# --- gradient ---------------------------------------------------------------------------------

def near_points(truth: GroundTruth, norm: Normalisation, n: int, near: float, seed: int) -> np.ndarray:
    """n uniform points of the box that lie outside obstacles within ``near`` of one (0 < ESDF <= near)."""
    rng = np.random.default_rng(seed)
    got, total = [], 0
    for _ in range(1000):
        x = norm.to_world(rng.uniform(-1, 1, size=(max(4 * n, 10000), 3)))
        e = truth.signed_distance(x)
        keep = x[(e > 0) & (e <= near)]
        got.append(keep)
        total += len(keep)
        if total >= n:
            break
    return np.concatenate(got)[:n]


def cosine_stats(g_pred: np.ndarray, g_true: np.ndarray) -> dict:
    """Cosine similarity between predicted and true gradients: median, percentiles, mean, share >= 0.9."""
    npred = np.linalg.norm(g_pred, axis=-1)
    cos = (g_pred * g_true).sum(-1) / np.maximum(npred * np.linalg.norm(g_true, axis=-1), 1e-12)
    cos = np.where(npred > 0, cos, 0.0)  # a zero gradient points nowhere: counts as cosine 0
    return {"median": float(np.median(cos)), "p10": float(np.percentile(cos, 10)), "p25": float(np.percentile(cos, 25)),
            "p75": float(np.percentile(cos, 75)), "mean": float(cos.mean()), "share_ge_0.9": float((cos >= 0.9).mean()),
            "n": int(len(cos))}
