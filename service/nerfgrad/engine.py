"""Batched geometry queries on one loaded scene: occupancy, distance (esdf) and its gradient.

One :class:`Engine` per :class:`~nerfgrad.scene.Scene`. Each call evaluates all its points as
one batch, float32, with no Python loop over points, for batches of 1 to 100,000 points:
occupancy is one forward pass; the logit distance one forward pass (plus one backward pass for
the gradient); the bisection distance one trunk pass and ``steps`` head-only passes, plus one
forward and one backward pass for the gradient (both as
:func:`~nerfgrad.occupancy.head.bisection_distance_and_gradient` does them). Input validation
(finiteness, radius range, batch size) is :mod:`nerfgrad.validation`'s job and happens before
the engine; the engine only checks shapes, which are programming errors here.

A point's answer does not depend on the batch it is computed in, bit for bit (see
:func:`batch_invariant` and :meth:`Engine._pad`): that is what lets the batcher merge requests.

Conventions, the contract every API repeats:

- Points, radii and distances are world (scene) units.
- ``gradient`` is the gradient of the served distance with respect to the query point. It points
  *away* from the nearest obstacle (the distance grows along it), i.e. along ``-dlambda/dx``
  where ``lambda`` is the occupancy logit. It is not normalised: it is the derivative of exactly
  the distance this engine returns, so central finite differences of ``esdf`` reproduce it.

Distance methods (``method=None`` takes the scene's default from scene.json):

- ``"bisection"``: the radius r* with P(obstacle within r*) = 0.5, by batched bisection on r, and
  its gradient by the implicit function theorem. Metric by construction, but only resolvable
  inside the trained radius range: values are clamped to ``radius_range.world`` (a point inside
  an obstacle reports the minimum radius, a point farther than the maximum reports the maximum;
  their gradient is still the IFT direction at the clamped radius, not zero).
- ``"logit"``: the paper's calibrated ``scale * (-lambda(x, radius)) + offset``; may be negative
  inside obstacles. Its gradient is ``-scale * dlambda/dx`` by autograd.

Points outside the scene bounds never reach the network (it was trained only inside the box,
so anything it says outside is an extrapolation). All obstacles lie inside the box, so with
p the nearest box point to x and e = x - p (p is x's projection on a convex box, so
(x - p).(o - p) <= 0 for every obstacle point o):

    |x - o|^2 >= |e|^2 + |p - o|^2     =>     d(x) >= sqrt(d(p)^2 + |e|^2) >= |e|

The engine serves ``D(x) = sqrt(max(d(p), 0)^2 + |e|^2) + min(d(p), 0)`` with d(p) from the
network at p. Why this: whenever d(p) is right it is a lower bound of the true distance, so it
never claims more clearance than there is (safe for a planner; d(p) + |e| is the upper bound and
is not), it equals d(p) on the box surface (continuous, no cliff that a
planner would fall off), it grows like |e| far away, and it is differentiable, so the returned
gradient is its exact derivative: on the axes where x is inside the box's slab it is the
network gradient scaled by d(p)/D, on the clamped axes it is e/D (straight back towards the box).
Occupancy outside follows the same bound: an obstacle within r of x must lie within
sqrt(r^2 - |e|^2) of p, so P(x, r) = P(p, max(sqrt(r^2 - |e|^2), r_min)), and 0 exactly when
|e| > r. Clamping to r_min over-estimates the probability (conservative).
"""

from __future__ import annotations

import copy
from typing import Callable

import numpy as np
import torch
from torch import nn

from .occupancy.head import GeometryNet, bisection_distance_and_gradient, logit_distance
from .scene import METHODS, Scene

#: ``points (N,3) -> (distance (N,), gradient (N,3))``, torch float32 in and out (numpy accepted in).
DistanceAndGradient = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


#: Rows per tile of the batch-invariant layers (see :func:`batch_invariant`).
TILE = 32
#: Batches are padded to a multiple of this many rows per torch thread (see :meth:`Engine._pad`).
PAD_ROWS = 32


class _TiledProduct(torch.autograd.Function):
    """bias + x @ W per fixed-shape tile, and its input gradient g @ W^T the same way.

    Written out so that both directions multiply by a contiguous matrix: autograd's own backward
    of baddbmm would take the transposed view, which MKL runs up to 6x slower as a batched operand.
    """

    @staticmethod
    def forward(ctx, x3: torch.Tensor, bias: torch.Tensor | None, wt: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(w)
        b, (k, n) = x3.shape[0], wt.shape
        wt_b = wt.expand(b, k, n)
        return torch.bmm(x3, wt_b) if bias is None else torch.baddbmm(bias, x3, wt_b)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        (w,) = ctx.saved_tensors
        n, k = w.shape
        return torch.bmm(g.contiguous(), w.expand(g.shape[0], n, k)), None, None, None


class _TiledLinear(nn.Linear):
    """nn.Linear computed as a batch of fixed-shape (TILE x in) @ (in x out) products."""

    def freeze(self) -> "_TiledLinear":
        # the weight transposed once and kept contiguous (see _TiledProduct)
        self.register_buffer("weight_t", self.weight.detach().t().contiguous(), persistent=False)
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m, k = x.shape if x.dim() == 2 else (-1, -1)
        if m < 0 or m % TILE:  # not the engine's padded 2-D batch: pad here (same result per row)
            x2 = x.reshape(-1, x.shape[-1])
            n = x2.shape[0]
            x2 = torch.cat((x2, x2.new_zeros(-n % TILE, x2.shape[1])), 0)
            return self.forward(x2)[:n].reshape(*x.shape[:-1], self.out_features)
        x3 = x.reshape(m // TILE, TILE, k)
        if torch.is_grad_enabled() and x.requires_grad:
            y = _TiledProduct.apply(x3, self.bias, self.weight_t, self.weight)
        else:  # the same forward product, without autograd.Function's per-call cost (bisection steps)
            w = self.weight_t.expand(x3.shape[0], k, self.out_features)
            y = torch.bmm(x3, w) if self.bias is None else torch.baddbmm(self.bias, x3, w)
        return y.view(m, self.out_features)


class _RowLinear(nn.Linear):
    """nn.Linear with one output, computed as a per-row dot product (elementwise product, then a
    sum over the contiguous last dimension, whose order depends only on the input width)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = (x * self.weight[0]).sum(-1, keepdim=True)
        return y if self.bias is None else y + self.bias


class _ColLinear(nn.Linear):
    """nn.Linear with one input, computed elementwise (its input gradient is then a per-row sum)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x * self.weight[:, 0]
        return y if self.bias is None else y + self.bias


def batch_invariant(net: GeometryNet) -> GeometryNet:
    """A copy of ``net`` whose answer for a point does not depend on the batch it is in.

    Why: the batcher merges concurrent requests into one call and promises each caller exactly
    the bits it would have got alone. torch's CPU matmul (MKL) does not give that: it picks its
    kernel, blocking and thread split by matrix shape, and each sums in its own order, so a
    point's answer changes in the last bits with the size of its batch and its position in it.
    Here every Linear runs as a batch of fixed-shape TILE-row products (one kernel, whatever the
    batch size; each row's result independent of its place in the tile), the 1-wide output layer
    as a per-row dot product and the 1-wide input layer (the radius) elementwise. Same parameters
    and state_dict keys; the result differs from ``net``'s only by float32 rounding, and the tiled
    products run about as fast as one large matmul. tests/test_engine.py checks the invariance at
    1 and 2 threads.
    """
    inv = copy.deepcopy(net)
    for module in list(inv.modules()):
        for name, child in list(module.named_children()):
            if type(child) is nn.Linear:
                cls = (_RowLinear if child.out_features == 1 else _ColLinear if child.in_features == 1
                       else _TiledLinear)
                new = cls(child.in_features, child.out_features, bias=child.bias is not None)
                new.load_state_dict(child.state_dict())
                setattr(module, name, new.freeze() if isinstance(new, _TiledLinear) else new)
    return inv.eval().requires_grad_(False)


def _as_points(points: torch.Tensor | np.ndarray) -> torch.Tensor:
    x = torch.as_tensor(points, dtype=torch.float32)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 1:
        raise ValueError(f"points must have shape (N, 3) with N >= 1, got {tuple(x.shape)}")
    return x.contiguous()


class Engine:
    """Queries on one scene. Thread-compatible: calls do not mutate the engine or the scene."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.net = batch_invariant(scene.net)  # the scene's net, made batch-invariant
        self._lo = torch.tensor(scene.bounds.lo, dtype=torch.float32)
        self._hi = torch.tensor(scene.bounds.hi, dtype=torch.float32)
        self.r_min, self.r_max = scene.radius_range.world

    # --- helpers ---------------------------------------------------------------------------

    def method(self, method: str | None) -> str:
        m = self.scene.distance.method if method is None else method
        if m not in METHODS:
            raise ValueError(f"unknown distance method {m!r}; expected one of {list(METHODS)}")
        return m

    def _project(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool]:
        """(p, e = x - p, free-axis mask, any outside) with p the nearest point of the bounds box."""
        p = torch.minimum(torch.maximum(x, self._lo), self._hi)
        e = x - p
        free = e == 0
        return p, e, free, bool((~free).any())

    @staticmethod
    def _pad(x: torch.Tensor, *more: torch.Tensor) -> tuple[int, tuple[torch.Tensor, ...]]:
        """Pad the batch (repeating its last row) to a multiple of PAD_ROWS rows per torch thread.

        Why: besides matmuls (see :func:`batch_invariant`), torch's elementwise kernels (e.g.
        sigmoid) run 2 SIMD vectors at a time plus a remainder path, over each thread's share
        of the tensor; with every tensor a whole number of 32-row blocks per thread, no element
        of a real row falls into a remainder, whatever the batch size. Costs little: a call of
        a few points is bound by per-op overhead, not by rows. Returns the real row count and
        the padded tensors.
        """
        n = x.shape[0]
        q = PAD_ROWS * torch.get_num_threads()
        m = -(-n // q) * q
        if m == n:
            return n, (x, *more)
        return n, tuple(torch.cat((t, t[-1:].expand(m - n, *t.shape[1:])), 0) for t in (x, *more))

    def _distance_at(self, p: torch.Tensor, method: str, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        if method == "bisection":
            s = self.scene.distance
            return bisection_distance_and_gradient(self.net, p, self.r_min, self.r_max, s.bisection_steps, need_grad)
        cal = self.scene.distance.logit_calibration
        if not need_grad:
            with torch.no_grad():
                return logit_distance(self.net, p, cal), None
        pg = p.detach().requires_grad_(True)
        with torch.enable_grad():
            d = logit_distance(self.net, pg, cal)
            (g,) = torch.autograd.grad(d.sum(), pg)
        return d.detach(), g

    @staticmethod
    def _beyond_bounds(d: torch.Tensor, g: torch.Tensor | None, e: torch.Tensor,
                       free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """D = sqrt(max(d,0)^2 + |e|^2) + min(d,0) and its exact gradient (see the module doc)."""
        e2 = (e * e).sum(-1)
        out = e2 > 0
        dpos, dneg = d.clamp(min=0), d.clamp(max=0)
        s = torch.sqrt(dpos * dpos + e2)
        dist = torch.where(out, s + dneg, d)
        if g is None:
            return dist, None
        s_safe = torch.where(s > 0, s, torch.ones_like(s))
        a = torch.where(d > 0, dpos / s_safe, torch.ones_like(d))
        grad = a[:, None] * torch.where(free, g, torch.zeros_like(g)) + e / s_safe[:, None]
        return dist, torch.where(out[:, None], grad, g)

    # --- queries ---------------------------------------------------------------------------

    def occupancy(self, points: torch.Tensor | np.ndarray, radii: float | torch.Tensor | np.ndarray) -> torch.Tensor:
        """P(an obstacle lies within radius r of x), shape (N,), for world points (N,3) and one
        radius or one per point (world units, inside the scene's trained radius range)."""
        x = _as_points(points)
        r = torch.as_tensor(radii, dtype=torch.float32)
        r = r.expand(x.shape[0]).contiguous() if r.ndim == 0 else r
        if r.shape != (x.shape[0],):
            raise ValueError(f"radii must be a scalar or shape ({x.shape[0]},), got {tuple(r.shape)}")
        n, (x, r) = self._pad(x, r)
        p, e, _, outside = self._project(x)
        with torch.no_grad():
            if not outside:
                return torch.sigmoid(self.net(x, r))[:n]
            e2 = (e * e).sum(-1)
            r_eff = torch.where(e2 > 0, torch.sqrt((r * r - e2).clamp(min=0)).clamp(min=self.r_min), r)
            prob = torch.sigmoid(self.net(p, r_eff))
            return torch.where(e2 > r * r, torch.zeros_like(prob), prob)[:n]

    def esdf(self, points: torch.Tensor | np.ndarray, method: str | None = None) -> torch.Tensor:
        """Distance to the nearest obstacle (N,), world units (see the module doc for the methods)."""
        x = _as_points(points)
        m = self.method(method)
        n, (x,) = self._pad(x)
        p, e, free, outside = self._project(x)
        d, _ = self._distance_at(p if outside else x, m, need_grad=False)
        if outside:
            d, _ = self._beyond_bounds(d, None, e, free)
        return d[:n]

    def gradient(self, points: torch.Tensor | np.ndarray, method: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(distance (N,), gradient (N,3)): the gradient points away from obstacles, world units."""
        x = _as_points(points)
        m = self.method(method)
        n, (x,) = self._pad(x)
        p, e, free, outside = self._project(x)
        d, g = self._distance_at(p if outside else x, m, need_grad=True)
        assert g is not None
        if outside:
            d, g = self._beyond_bounds(d, g, e, free)
            assert g is not None
        return d[:n], g[:n]

    def distance_and_gradient(self, points: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The scene's default distance and its gradient: the :data:`DistanceAndGradient` callable
        that motion policies take (torch float32 tensors out; numpy or torch in)."""
        return self.gradient(points)

    def warm_up(self) -> None:
        """Run every query once at a few batch sizes so the first real request pays no first-call
        costs (allocator growth, kernel selection)."""
        for n in (1, 2, 64):
            x = torch.zeros(n, 3)
            self.occupancy(x, self.r_min)
            for m in METHODS:
                self.esdf(x, m)
                self.gradient(x, m)
