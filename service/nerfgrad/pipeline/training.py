"""Training of the occupancy head (BCE, the paper's method) and of the MSE-regression baseline.

Samples follow the paper: u ~ U(-1,1)^3 in the scene's normalised cube and r_n ~ U(r_min, r_max)
normalised; world = centre + scale * u and r = scale * r_n. An *epoch* here is ``batches_per_epoch``
fresh batches of ``batch_size`` samples: the sample space is continuous, so an epoch is a unit of
work, not a pass over a fixed set.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
import time
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from nerfgrad.groundtruth import GroundTruth
from nerfgrad.model.config import HeadTrainConfig, Normalisation
from nerfgrad.model.head import GeometryNet, Trunk
from nerfgrad.model.nerf import NeRF


def sample_batch(rng: np.random.Generator, n: int, norm: Normalisation, r_min: float, r_max: float,
                 truth: GroundTruth, loss: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    u = rng.uniform(-1.0, 1.0, size=(n, 3))
    x = norm.to_world(u)
    r = norm.scale * rng.uniform(r_min, r_max, size=n)
    y = truth.label(x, r) if loss == "bce" else truth.signed_distance(x)
    return (torch.from_numpy(x).float(), torch.from_numpy(r).float(), torch.from_numpy(np.asarray(y)).float())


def build_net(nerf: NeRF, cfg: HeadTrainConfig, norm: Normalisation) -> GeometryNet:
    net = GeometryNet(nerf.config, cfg.k, cfg.head, radius_scale=1.0 / (norm.scale * cfg.r_max))
    net.trunk.pts_linears.load_state_dict(Trunk.from_nerf(nerf, cfg.k, cfg.encoding_sigma).pts_linears.state_dict())
    net.trunk.requires_grad_(False)
    return net


_INIT_LOCK = threading.Lock()


def _esdf_pool(rng: np.random.Generator, n: int, norm: Normalisation, truth: GroundTruth,
               progress: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """n uniform points of the box and their ESDF, computed once.

    Why: an unbounded nearest-neighbour query costs ~10x the bounded one the BCE labels need
    (a far point has many almost equidistant candidates), so the MSE baseline draws its batches
    from a fixed pool instead of fresh points; the ESDF does not depend on r.
    """
    x = norm.to_world(rng.uniform(-1.0, 1.0, size=(n, 3)))
    y = np.concatenate([truth.signed_distance(x[i:i + 65536])
                        for i in tqdm(range(0, n, 65536), desc="ESDF pool", disable=not progress, mininterval=5, ncols=100)])
    return torch.from_numpy(x).float(), torch.from_numpy(y).float()


def train_head(nerf: NeRF, truth: GroundTruth, norm: Normalisation, cfg: HeadTrainConfig,
               progress: bool = True, desc: str | None = None,
               on_epoch: Callable[[int, GeometryNet], dict | None] | None = None,
               position: int | None = None) -> tuple[GeometryNet, dict]:
    """Fit l_ir and l_add on a frozen trunk. Returns the net and a training summary.

    ``on_epoch(epoch, net)`` runs after every epoch (1-based); a dict it returns is appended to
    the summary's ``history`` with the epoch number (e.g. held-out accuracy for a learning curve).
    Heads may train concurrently in threads (torch and the kd-tree release the GIL); ``position``
    gives each its own progress line.
    """
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    with _INIT_LOCK:  # the head's init draws from torch's global RNG: keep it seeded when heads train in threads
        torch.manual_seed(cfg.seed)
        net = build_net(nerf, cfg, norm)
    opt = torch.optim.Adam(net.head.parameters(), lr=cfg.lr)
    total = cfg.epochs * cfg.batches_per_epoch
    bce = torch.nn.BCEWithLogitsLoss()
    t0 = time.time()
    bar = tqdm(total=total, desc=desc or f"head k={cfg.k} {cfg.loss}", disable=not progress, mininterval=5, ncols=100,
               position=position, leave=position is None)
    pool = _esdf_pool(rng, cfg.pool, norm, truth, progress) if cfg.loss == "mse" and cfg.pool > 0 else None
    # the labels (kd-tree queries) of batch i+1 are drawn in a second thread while batch i trains: the
    # same rng, in the same order, so the batches are the ones a serial loop draws, and a lone head
    # (`nerfgrad build`'s) keeps the second core busy (Lego's served head: 30,000 steps in 290 s)
    ahead = ThreadPoolExecutor(1, thread_name_prefix="head-labels") if pool is None else None
    draw = lambda: sample_batch(rng, cfg.batch_size, norm, cfg.r_min, cfg.r_max, truth, cfg.loss)  # noqa: E731
    nxt = ahead.submit(draw) if ahead is not None and total > 0 else None
    ema, step = None, 0
    history: list[dict] = []
    try:
        for epoch in range(cfg.epochs):
            for _ in range(cfg.batches_per_epoch):
                lr = cfg.lr * (cfg.lr_final / cfg.lr) ** (step / max(total, 1))
                for g in opt.param_groups:
                    g["lr"] = lr
                if ahead is not None:
                    x, r, y = nxt.result()
                    nxt = ahead.submit(draw) if step + 1 < total else None
                else:
                    idx = torch.from_numpy(rng.integers(0, len(pool[1]), size=cfg.batch_size))
                    x, y = pool[0][idx], pool[1][idx]
                    r = torch.from_numpy(norm.scale * rng.uniform(cfg.r_min, cfg.r_max, size=cfg.batch_size)).float()
                with torch.no_grad():
                    feats = net.features(x)
                out = net.logit_from_features(feats, r)
                loss = bce(out, y) if cfg.loss == "bce" else torch.mean((out - y) ** 2)
                if cfg.slope_penalty > 0 and cfg.loss == "bce":
                    loss = loss + cfg.slope_penalty * slope_excess(net, x[: max(1, len(x) // 4)],
                                                                   r[: max(1, len(r) // 4)], cfg.slope_limit)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step += 1
                ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
                bar.set_postfix(loss=f"{ema:.4f}", epoch=epoch + 1, refresh=False)
                bar.update(1)
            if on_epoch is not None:
                rec = on_epoch(epoch + 1, net)
                if rec:
                    history.append({"epoch": epoch + 1, "loss_ema": ema, **rec})
    finally:  # the label thread is shut down however the loop ends
        if ahead is not None:
            ahead.shutdown(wait=True, cancel_futures=True)
    bar.close()
    net.eval()
    out = {"steps": step, "wall_s": round(time.time() - t0, 1), "final_loss_ema": ema, "config": cfg.to_dict()}
    if history:
        out["history"] = history
    return net, out


def slope_excess(net: GeometryNet, x: torch.Tensor, r: torch.Tensor, limit: float) -> torch.Tensor:
    """The slope penalty of HeadTrainConfig.slope_penalty (see there), differentiable in the head."""
    xs = x.detach().clone().requires_grad_(True)
    rs = r.detach().clone().requires_grad_(True)
    lam = net.logit_from_features(net.features(xs), rs)
    gx, gr = torch.autograd.grad(lam.sum(), (xs, rs), create_graph=True)
    gxn = gx.norm(dim=1)
    p = torch.sigmoid(lam).detach()
    scale = (gxn + gr.abs()).detach().clamp_min(1e-6)
    return (4.0 * p * (1.0 - p) * torch.relu(gxn - limit * gr) / scale).mean()


@torch.no_grad()
def accuracy(net: GeometryNet, truth: GroundTruth, norm: Normalisation, cfg: HeadTrainConfig,
             n: int = 100_000, seed: int = 12345) -> float:
    """Held-out accuracy of sigmoid(lambda) > 0.5 on fresh samples from the training distribution."""
    rng = np.random.default_rng(seed)
    x, r, y = sample_batch(rng, n, norm, cfg.r_min, cfg.r_max, truth, "bce")
    pred = torch.cat([net(x[i:i + 65536], r[i:i + 65536]) for i in range(0, n, 65536)]) >= 0
    return float((pred.float() == y).float().mean())
