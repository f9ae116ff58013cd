"""The paper's geometry network: a frozen NeRF trunk (encoding + first k point layers) and a
radius-conditioned occupancy head, plus the two ways of turning it into a distance.

    lambda(x, r) = l_add([trunk_k(gamma(x)), l_ir(r)])      P(obstacle within r of x) = sigmoid(lambda)

The trunk is independent of r, so distance by bisection on r costs one trunk pass and a few
cheap head passes. This module is pure model code: serving imports it, training imports it,
and it imports neither.

Units: x and r are in world (scene) units here; the normalisation to the unit cube that the
head was trained in is a fixed scale stored in the network (``radius_scale``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from ..nerf.model import NeRF, NerfConfig, PositionalEncoding


@dataclass(frozen=True)
class HeadConfig:
    """Head architecture. l_ir: 1 -> radius_width (ReLU). l_add: an MLP over [trunk, l_ir] -> 1 logit."""

    radius_width: int = 16
    add_hidden: tuple[int, ...] = (128, 128)

    def to_dict(self) -> dict:
        return {"radius_width": self.radius_width, "add_hidden": list(self.add_hidden)}

    @staticmethod
    def from_dict(d: dict) -> "HeadConfig":
        return HeadConfig(radius_width=int(d["radius_width"]), add_hidden=tuple(int(h) for h in d["add_hidden"]))


class Trunk(nn.Module):
    """gamma(x) and NeRF point layers 1..k, frozen. Parameter names are the NeRF's own."""

    def __init__(self, nerf_config: NerfConfig, k: int) -> None:
        super().__init__()
        if not 1 <= k <= nerf_config.depth:
            raise ValueError(f"attachment depth k={k} outside 1..{nerf_config.depth}")
        self.nerf_config, self.k = nerf_config, k
        self.embed_pos = PositionalEncoding(nerf_config.pos_freqs)
        cin, w = self.embed_pos.out_dims, nerf_config.width
        self.pts_linears = nn.ModuleList(
            [nn.Linear(cin, w)] + [nn.Linear(w + cin if i in nerf_config.skips else w, w) for i in range(k - 1)])
        self.requires_grad_(False)

    @staticmethod
    def from_nerf(nerf: NeRF, k: int, encoding_sigma: float = 0.0) -> "Trunk":
        """The NeRF's first k point layers; with ``encoding_sigma`` > 0, fed the low-passed encoding.

        ``encoding_sigma`` (world units) replaces gamma(x) by its expectation under isotropic
        Gaussian jitter x + n, n ~ N(0, sigma^2 I) (mip-NeRF's integrated encoding): the
        components of frequency 2^l are scaled by exp(-(2^l sigma)^2 / 2). Why: gamma's top
        frequencies (periods down to ~0.012 units) make the frozen features, and with them
        d lambda / dx, rough at a scale far below any obstacle; a head cannot smooth that away.
        The scaling is linear in gamma, so it is folded exactly into the columns of the layers
        that read gamma (layer 1 and any skip layer): the forward pass and the scene format are
        unchanged, and sigma = 0 is the NeRF's own layers bit for bit.
        """
        t = Trunk(nerf.config, k)
        sd = {name: v.detach().clone() for name, v in nerf.pts_linears[:k].state_dict().items()}
        if encoding_sigma > 0:
            att = encoding_attenuation(nerf.config.pos_freqs, encoding_sigma).to(sd["0.weight"].dtype)
            cin = att.numel()
            sd["0.weight"] = sd["0.weight"] * att[None, :]
            for i in range(1, k):
                if (i - 1) in nerf.config.skips:  # this layer reads cat(gamma, h): gamma comes first
                    w = sd[f"{i}.weight"]
                    sd[f"{i}.weight"] = torch.cat((w[:, :cin] * att[None, :], w[:, cin:]), dim=1)
        t.pts_linears.load_state_dict(sd)
        t.requires_grad_(False)
        return t

    @property
    def out_dims(self) -> int:
        return self.nerf_config.width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        enc = self.embed_pos(x)
        h = enc
        for i, layer in enumerate(self.pts_linears):
            if i > 0 and (i - 1) in self.nerf_config.skips:
                h = torch.cat((enc, h), dim=-1)
            h = torch.relu(layer(h))
        return h


def encoding_attenuation(num_freqs: int, sigma: float, in_dims: int = 3) -> torch.Tensor:
    """Factors (in_dims * (1 + 2 L),) that turn gamma(x) into E[gamma(x + n)], n ~ N(0, sigma^2 I).

    E[sin(w (x + n))] = sin(w x) exp(-w^2 sigma^2 / 2) and likewise for cos; the identity part
    is unchanged. Laid out like :class:`PositionalEncoding` (x, then sin and cos per frequency).
    """
    if sigma < 0:
        raise ValueError(f"encoding sigma must be >= 0, got {sigma}")
    per_freq = [torch.full((2 * in_dims,), float(torch.exp(torch.tensor(-0.5 * (2.0 ** l * sigma) ** 2,
                                                                        dtype=torch.float64))))
                for l in range(num_freqs)]
    return torch.cat([torch.ones(in_dims)] + per_freq)


class OccupancyHead(nn.Module):
    """l_ir and l_add. Takes trunk features and a radius already scaled to about [0, 1]."""

    def __init__(self, in_dims: int, config: HeadConfig = HeadConfig()) -> None:
        super().__init__()
        self.config = config
        self.l_ir = nn.Linear(1, config.radius_width)
        dims = [in_dims + config.radius_width, *config.add_hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], 1))
        self.l_add = nn.Sequential(*layers)

    def forward(self, feats: torch.Tensor, r_scaled: torch.Tensor) -> torch.Tensor:
        zr = torch.relu(self.l_ir(r_scaled[..., None]))
        return self.l_add(torch.cat((feats, zr), dim=-1)).squeeze(-1)


class GeometryNet(nn.Module):
    """lambda(x, r) for world points x (..., 3) and world radii r (...,)."""

    def __init__(self, nerf_config: NerfConfig, k: int, head_config: HeadConfig, radius_scale: float) -> None:
        super().__init__()
        self.trunk = Trunk(nerf_config, k)
        self.head = OccupancyHead(self.trunk.out_dims, head_config)
        # world radius -> the head's radius input; fixed by the trained range, never learned
        self.register_buffer("radius_scale", torch.tensor(float(radius_scale)))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.trunk(x)

    def logit_from_features(self, feats: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return self.head(feats, r * self.radius_scale)

    def forward(self, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return self.logit_from_features(self.features(x), r)


# --- distance ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class LogitCalibration:
    """(a) The paper's distance: d = scale * (-lambda(x, radius)) + offset, in world units."""

    radius: float
    scale: float
    offset: float

    def to_dict(self) -> dict:
        return asdict(self)


def fit_affine(logits: torch.Tensor, distances: torch.Tensor) -> tuple[float, float]:
    """Least-squares (scale, offset) with distance ~ scale * (-logit) + offset."""
    a = torch.stack((-logits.double(), torch.ones_like(logits, dtype=torch.float64)), dim=-1)
    sol = torch.linalg.lstsq(a, distances.double()[:, None]).solution.squeeze(-1)
    return float(sol[0]), float(sol[1])


def logit_distance(net: GeometryNet, x: torch.Tensor, cal: LogitCalibration) -> torch.Tensor:
    r = torch.full(x.shape[:-1], cal.radius, dtype=x.dtype)
    return cal.scale * (-net(x, r)) + cal.offset


def bisection_radius(net: GeometryNet, feats: torch.Tensor, r_lo: float, r_hi: float, steps: int) -> torch.Tensor:
    """(b) The radius r* with lambda(x, r*) = 0, by batched bisection on r, clamped to [r_lo, r_hi].

    P(obstacle within r) grows with r, so lambda < 0 at r means the obstacle is farther than r.
    ``feats`` are computed once: only the head runs per step. No autograd graph is kept.
    """
    with torch.no_grad():
        lo = torch.full(feats.shape[:-1], r_lo, dtype=feats.dtype)
        hi = torch.full_like(lo, r_hi)
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            pos = net.logit_from_features(feats, mid) >= 0
            hi = torch.where(pos, mid, hi)
            lo = torch.where(pos, lo, mid)
        return 0.5 * (lo + hi)


def bisection_distance_and_gradient(net: GeometryNet, x: torch.Tensor, r_lo: float, r_hi: float, steps: int,
                                    need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Distance r*(x) and, by the implicit function theorem, grad r* = -(dlambda/dx) / (dlambda/dr).

    Points closer than r_lo report r_lo and points farther than r_hi report r_hi: the head cannot
    resolve beyond its trained radius range. Their gradient is still the IFT direction at the
    clamped radius, so it keeps pointing away from the nearest obstacle.
    """
    with torch.no_grad():
        feats = net.features(x)
    r = bisection_radius(net, feats, r_lo, r_hi, steps)
    if not need_grad:
        return r, None
    xg = x.detach().requires_grad_(True)
    rg = r.detach().requires_grad_(True)
    with torch.enable_grad():
        lam = net(xg, rg)
        gx, gr = torch.autograd.grad(lam.sum(), (xg, rg))
    # dlambda/dr is positive where the head is monotone in r; keep the sign and bound it away from 0
    gr = torch.where(gr.abs() < 1e-6, torch.full_like(gr, 1e-6), gr).clamp(min=1e-6)
    return r, -gx / gr[..., None]
