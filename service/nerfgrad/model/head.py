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

import functools
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from nerfgrad.model.nerf import NeRF, NerfConfig, PositionalEncoding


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


class ConcatLinear(nn.Linear):
    """nn.Linear over cat(a, b) (the same parameters and state_dict keys), evaluable by halves:

        W [a; b] + c = (W_a a + c) + W_b b = right(b, left(a))

    Why: l_add's first layer reads [trunk features, l_ir(r)], and a bisection on r evaluates it
    at one x and many r. ``left`` (the trunk half, 128 of its 144 inputs) is then computed once
    per query instead of once per radius, and nothing is concatenated per radius.
    """

    def __init__(self, a_features: int, b_features: int, out_features: int) -> None:
        super().__init__(a_features + b_features, out_features)
        self.a_features = a_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # the whole layer on cat(a, b)
        return self.right(x[..., self.a_features:], self.left(x[..., :self.a_features]))

    def left(self, a: torch.Tensor) -> torch.Tensor:
        """W_a a + c: the part that does not depend on b."""
        return F.linear(a, self.weight[:, :self.a_features], self.bias)

    def right(self, b: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        """left + W_b b, with ``left`` from :meth:`left` (broadcastable to the output)."""
        return left + F.linear(b, self.weight[:, self.a_features:])


class OccupancyHead(nn.Module):
    """l_ir and l_add. Takes trunk features and a radius already scaled to about [0, 1].

    Evaluated in two stages, ``logit_from_feature_term(feature_term(feats), r)``, so that the part
    of l_add's first layer that reads the trunk is shared by every radius (see :class:`ConcatLinear`).
    Training and serving run this same path.
    """

    def __init__(self, in_dims: int, config: HeadConfig = HeadConfig()) -> None:
        super().__init__()
        self.config = config
        self.l_ir = nn.Linear(1, config.radius_width)
        dims = [*config.add_hidden]
        layers: list[nn.Module] = [ConcatLinear(in_dims, config.radius_width, dims[0]), nn.ReLU()]
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], 1))
        self.l_add = nn.Sequential(*layers)

    def feature_term(self, feats: torch.Tensor) -> torch.Tensor:
        """The radius-independent part of l_add's first layer, (..., add_hidden[0])."""
        return self.l_add[0].left(feats)

    def logit_from_feature_term(self, ft: torch.Tensor, r_scaled: torch.Tensor) -> torch.Tensor:
        zr = torch.relu(self.l_ir(r_scaled[..., None]))
        layers = iter(self.l_add)  # not l_add[1:]: slicing a Sequential builds a new module per call
        h = next(layers).right(zr, ft)
        for layer in layers:
            h = layer(h)
        return h.squeeze(-1)

    def forward(self, feats: torch.Tensor, r_scaled: torch.Tensor) -> torch.Tensor:
        return self.logit_from_feature_term(self.feature_term(feats), r_scaled)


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

    def feature_term(self, feats: torch.Tensor) -> torch.Tensor:
        """What every radius shares at these points (see :meth:`OccupancyHead.feature_term`)."""
        return self.head.feature_term(feats)

    def logit_from_feature_term(self, ft: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return self.head.logit_from_feature_term(ft, r * self.radius_scale)

    def forward(self, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return self.logit_from_features(self.features(x), r)

    def feature_term_with_tape(self, x: torch.Tensor) -> tuple[torch.Tensor, "Tape"]:
        """(feature term at x, detached; a tape for :meth:`logit_and_grads`): one trunk pass that
        serves both a bisection on r and the derivatives at its result."""
        xg = x.detach().requires_grad_(True)
        with torch.enable_grad():
            ft = self.feature_term(self.features(xg))
        return ft.detach(), AutogradTape(xg, ft)

    def logit_and_grads(self, tape: "Tape", r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(lambda, dlambda/dx (N, 3), dlambda/dr (N,)) at the tape's points and world radii r,
        by autograd. This is the reference; the engine's batch-invariant net computes the same
        derivatives by hand (tests/test_engine.py compares them)."""
        if not isinstance(tape, AutogradTape):
            raise TypeError(f"GeometryNet.logit_and_grads takes an AutogradTape, got {type(tape).__name__}")
        rg = r.detach().requires_grad_(True)
        with torch.enable_grad():
            lam = self.logit_from_feature_term(tape.feature_term, rg)
            gx, gr = torch.autograd.grad(lam.sum(), (tape.points, rg))
        return lam.detach(), gx, gr


class Tape:
    """What one trunk pass keeps for the derivatives at the radius a bisection then finds.

    Two kinds, because there are two ways of taking the derivatives: :class:`AutogradTape` (the
    reference, by autograd) and the engine's hand-written backward pass, whose tape holds the
    activations it needs (nerfgrad.engine.ManualTape). Each net's ``logit_and_grads`` dispatches
    on the kind, never on the tape's length.
    """

    __slots__ = ()


@dataclass(frozen=True, slots=True)
class AutogradTape(Tape):
    """The autograd path's tape: the points, tracked, and the feature term built from them."""

    points: torch.Tensor        # (N, 3), requires_grad
    feature_term: torch.Tensor  # (N, width): l_add's first layer, trunk half, on the graph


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


#: Rows one head pass of :func:`bisection_radius` may use when it runs several bisection levels at once.
BISECTION_ROWS = 64


def bisection_levels(n: int, steps: int, max_rows: int = BISECTION_ROWS) -> list[int]:
    """How many bisection levels each head pass evaluates for ``n`` points, in order (sums to
    ``steps``): as few passes as n (2^b - 1) <= max_rows allows, levels spread evenly over them;
    plain bisection (all 1s) when even b = 2 does not fit."""
    b = 1
    while b < steps and n * ((1 << (b + 1)) - 1) <= max_rows:
        b += 1
    passes = -(-steps // b)
    return [steps // passes + (1 if i < steps % passes else 0) for i in range(passes)]


def bisection_radius(net: GeometryNet, ft: torch.Tensor, r_lo: float, r_hi: float, steps: int,
                     max_rows: int = BISECTION_ROWS) -> torch.Tensor:
    """(b) The radius r* with lambda(x, r*) = 0, by batched bisection on r, clamped to [r_lo, r_hi].

    P(obstacle within r) grows with r, so lambda < 0 at r means the obstacle is farther than r.
    ``ft`` is the feature term (:meth:`GeometryNet.feature_term`) of the points, computed once:
    only the radius half of the head runs per radius. No autograd graph is kept.

    Few points: a call of a few points costs per torch op, not per row, so b levels of the
    bisection tree run in one head pass (all 2^b - 1 midpoints the next b steps could visit,
    :func:`bisection_levels` picks b), and the path is then walked through their signs. The
    midpoints come from :func:`_dyadic_tree`, computed once per (r_lo, r_hi, steps) exactly as
    the step-by-step bisection computes them (0.5 (lo + hi) of the same two floats), and each
    row's logit does not depend on its batch, so the result is the step-by-step bisection's, bit
    for bit, whatever b is: a point gets the same answer alone (b = 5 or 6) as in a batch of
    4096 (b = 1), which is what lets the batcher merge requests.
    """
    levels = bisection_levels(ft.shape[0], steps, max_rows)
    with torch.no_grad():
        if max(levels) > 1:
            return _bisection_by_tree(net, ft, _dyadic_tree(float(r_lo), float(r_hi), steps), levels)
        lo = torch.full((ft.shape[0],), r_lo, dtype=ft.dtype)
        hi = torch.full_like(lo, r_hi)
        for _ in levels:
            mid = 0.5 * (lo + hi)
            pos = net.logit_from_feature_term(ft, mid) >= 0
            hi = torch.where(pos, mid, hi)
            lo = torch.where(pos, lo, mid)
        return 0.5 * (lo + hi)


@functools.lru_cache(maxsize=16)
def _dyadic_tree(r_lo: float, r_hi: float, steps: int) -> tuple[np.ndarray, ...]:
    """Every interval end a bisection of [r_lo, r_hi] can reach: level l holds the 2^l + 1 sorted
    float32 ends after l steps, each new one 0.5 (a + b) of its neighbours one level up, which is
    the step-by-step bisection's own arithmetic (IEEE float32 halving and sums are the same in
    numpy and torch). Level l's interval j is [T[l][j], T[l][j + 1]], its midpoint T[l+1][2j+1].
    For 16 steps: 0.5 MB, built once per scene (a few ms). Read-only, shared by threads."""
    half = np.float32(0.5)
    tree = [np.array([r_lo, r_hi], dtype=np.float32)]
    for _ in range(steps):
        b = tree[-1]
        nxt = np.empty(2 * b.size - 1, dtype=np.float32)
        nxt[0::2], nxt[1::2] = b, half * (b[:-1] + b[1:])
        nxt.setflags(write=False)
        tree.append(nxt)
    return tuple(tree)


def _bisection_by_tree(net: GeometryNet, ft: torch.Tensor, tree: tuple[np.ndarray, ...],
                       levels: list[int]) -> torch.Tensor:
    """The bisection with b levels per head pass: each pass evaluates the 2^b - 1 midpoints of
    the subtree below each point's current interval (level by level) and walks it by their signs.
    The bookkeeping is index arithmetic on the precomputed tree (Python ints for one point, numpy
    for a few): it runs only for a few points, where each torch op's fixed cost would dominate."""
    n = ft.shape[0]
    level = 0
    if n == 1:  # slices of the tree, and the feature term broadcasts over the radii (no copies)
        j = 0  # the interval: tree[level][j .. j + 1]
        for b in levels:
            # sublevel s (1..b): the midpoints of the 2^(s-1) intervals below j at level + s - 1,
            # i.e. tree[level + s][j 2^s + 1 + 2i] for i < 2^(s-1)
            nodes = np.concatenate([tree[level + s][(j << s) + 1:(j + 1) << s:2] for s in range(1, b + 1)])
            pos = (net.logit_from_feature_term(ft, torch.from_numpy(nodes)) >= 0).tolist()
            sub = 0  # the interval's index within the subtree's level
            for s in range(b):
                # obstacle within the midpoint: keep [lo, mid] (index 2 sub one level down), else [mid, hi]
                sub = 2 * sub + (0 if pos[(1 << s) - 1 + sub] else 1)
            j, level = (j << b) + sub, level + b
        last = tree[level]
        return torch.from_numpy(np.float32(0.5) * (last[j:j + 1] + last[j + 1:j + 2]))
    jv = np.zeros(n, dtype=np.int64)
    rows = np.arange(n)
    for b in levels:
        k = (1 << b) - 1
        nodes = np.concatenate([tree[level + s][(jv[:, None] << s) + 1 + 2 * np.arange(1 << (s - 1))]
                                for s in range(1, b + 1)], 1)
        pos = (net.logit_from_feature_term(ft.repeat_interleave(k, 0), torch.from_numpy(nodes.reshape(-1)))
               >= 0).view(n, k).numpy()
        sub = np.zeros(n, dtype=np.int64)
        for s in range(b):
            sub = 2 * sub + (~pos[rows, (1 << s) - 1 + sub])
        jv, level = (jv << b) + sub, level + b
    last = tree[level]
    return torch.from_numpy(np.float32(0.5) * (last[jv] + last[jv + 1]))


def repeat_last_row(x: torch.Tensor, k: int) -> torch.Tensor:
    """x (m, ...) with k copies of its last row appended. A copy made in numpy (one call, not
    torch's slice, expand and cat: a few-point query pays per dispatched op). No autograd."""
    a = x.numpy()
    return torch.from_numpy(np.concatenate((a, np.repeat(a[-1:], k, 0))))


def bisection_distance_and_gradient(net: GeometryNet, x: torch.Tensor, r_lo: float, r_hi: float, steps: int,
                                    need_grad: bool, rows: int | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Distance r*(x) and, by the implicit function theorem, grad r* = -(dlambda/dx) / (dlambda/dr).

    Points closer than r_lo report r_lo and points farther than r_hi report r_hi: the head cannot
    resolve beyond its trained radius range. There the served distance is flat, so its own
    derivative (zero) says nothing; they get the IFT direction at the clamped radius scaled to
    unit length instead, which points away from the nearest obstacle as an ESDF's gradient does
    (|grad| = 1). Inside the range the gradient is the served distance's exact derivative.

    One trunk pass serves both: the bisection runs on its (detached) feature term, and the
    gradient differentiates the head at r* through the same graph.

    ``rows``: when x's rows past the first ``rows`` are copies of row ``rows - 1`` (a caller's
    padding, see :meth:`nerfgrad.engine.Engine._pad`), the bisection runs on the first ``rows``
    only and the copies get its last answer: the same bits, without bisecting the padding.
    """
    def radius(ft: torch.Tensor) -> torch.Tensor:
        if rows is None or rows >= ft.shape[0]:
            return bisection_radius(net, ft, r_lo, r_hi, steps)
        return repeat_last_row(bisection_radius(net, ft[:rows], r_lo, r_hi, steps), ft.shape[0] - rows)

    if not need_grad:
        with torch.no_grad():
            ft = net.feature_term(net.features(x))
        return radius(ft), None
    ft, tape = net.feature_term_with_tape(x)
    r = radius(ft)
    _, gx, gr = net.logit_and_grads(tape, r)
    # dlambda/dr is positive where the head is monotone in r: bound it below by 1e-6 (a non-positive
    # or tiny dlambda/dr, where the head is not monotone, would flip or blow up the gradient).
    # In numpy: exactly rounded float32 steps (torch's bits), without 9 dispatched ops per query.
    gr_n, r_n = gr.numpy(), r.numpy()
    g = torch.from_numpy(-gx.numpy() / np.maximum(gr_n, np.float32(1e-6))[..., None])
    # clamped: every step went the same way, so r* is the midpoint of the first or last interval
    last = (r_hi - r_lo) / 2 ** steps
    clamped = (r_n <= np.float32(r_lo + last)) | (r_n >= np.float32(r_hi - last))
    if not clamped.any():  # the common case for a few points: nothing to normalise
        return r, g
    # |g| as sqrt((gx^2 + gy^2) + gz^2), each step an exactly rounded float32 operation, in
    # that order (torch's vector_norm has its own), so that nerfgrad.compiled repeats it bit for bit
    gn = g.numpy()
    sq = gn * gn
    norm = np.sqrt((sq[..., 0] + sq[..., 1]) + sq[..., 2])[..., None]
    unit = np.where(norm > 0, gn / np.where(norm > 0, norm, np.float32(1)), gn)
    return r, torch.from_numpy(np.where(clamped[..., None], unit, gn))
