"""Batched geometry queries on one loaded scene: occupancy, distance (esdf) and its gradient.

One :class:`Engine` per :class:`~nerfgrad.scene.Scene`. Each call evaluates all its points as
one batch, float32, with no Python loop over points, for batches of 1 to 100,000 points:
occupancy is one forward pass; the logit distance one forward pass (plus one backward pass for
the gradient); the bisection distance one trunk pass and ``steps`` head-only passes, plus one
forward and one backward pass for the gradient (both as
:func:`~nerfgrad.model.head.bisection_distance_and_gradient` does them). Input validation
(finiteness, radius range, batch size) is :mod:`nerfgrad.validation`'s job and happens before
the engine; the engine only checks shapes, which are programming errors here.

A point's answer does not depend on the batch it is computed in, bit for bit (see
:func:`batch_invariant` and :meth:`Engine._pad`): that is what lets the batcher merge requests.

Conventions, the contract every API repeats:

- Points, radii and distances are world (scene) units.
- ``gradient`` is the gradient of the served distance with respect to the query point. It points
  *away* from the nearest obstacle (the distance grows along it), i.e. along ``-dlambda/dx``
  where ``lambda`` is the occupancy logit. It is not normalised: it is the derivative of exactly
  the distance this engine returns, so central finite differences of ``esdf`` reproduce it, and
  its length is about 1 where that distance is metric (median 0.96 on Lego). The exception:
  where the bisection distance is clamped to its trained range (see below) it is a unit vector.

Distance methods (``method=None`` takes the scene's default from scene.json):

- ``"bisection"``: the radius r* with P(obstacle within r*) = 0.5, by batched bisection on r, and
  its gradient by the implicit function theorem. Metric by construction, but only resolvable
  inside the trained radius range: values are clamped to ``radius_range.world`` (a point inside
  an obstacle reports the minimum radius, a point farther than the maximum reports the maximum;
  their gradient is the IFT direction at the clamped radius as a unit vector, not the flat
  distance's zero derivative).
- ``"logit"``: the paper's calibrated ``scale * (-lambda(x, radius)) + offset``; may be negative
  inside obstacles. Its gradient is ``-scale * dlambda/dx`` by autograd.

Points outside the scene bounds never reach the network, and are never served as free. The
bounds are the box the scene was modelled in (a build's data box, from transforms.json or
``--box``): nothing outside it was ever seen by the model, so a wall, a person or a stair may
stand there and the service cannot know. The exterior of the box is therefore an obstacle, for
every scene (docs/decisions/0017-outside-the-box-is-occupied.md). With p the nearest box point to
x and e = x - p (|e| > 0 outside):

- bisection and table: ``r_min``, the value these methods give inside an obstacle (in contact:
  a rollout counts it as a collision), with the unit gradient ``-e/|e|`` straight back into the
  box (away from the exterior, as a gradient points away from obstacles);
- logit (signed, negative inside obstacles): ``min(d(p), 0) - |e|``, and its exact derivative
  (the network gradient on the axes where x is inside the box's slab where d(p) < 0, minus e/|e|);
- occupancy: 1 for every radius.

Inside the box the exterior is an obstacle like any other, whose distance is known exactly: the
gap f to the nearest face. Where it is nearer than the network's answer it is the answer (f for
logit; clamped below at r_min for bisection and table), with the unit normal into the box as its
gradient, and occupancy is 1 within r of a face (:meth:`Engine._faces`). So a robot is warned
as it nears a face, as it is near any obstacle, instead of meeting a jump from the network's
answer to r_min at the face. A scene built since the rule also learnt the exterior (its ground
truth is the bake's kept cells and the exterior: :meth:`PointCloudTruth.with_exterior`); for one
baked before it (the shipped ones), the faces come from this rule alone.
Why not the old rule (sqrt(d(p)^2 + |e|^2), free growing away from the box): it assumed every
obstacle lies in the box, which a real capture's walls and rooms beyond the box break; a built
hallway's margin between its box and the cube was 44% false-free (issue 38).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn

from nerfgrad.model.head import (
    ConcatLinear,
    GeometryNet,
    Tape,
    bisection_distance_and_gradient,
    logit_distance,
    repeat_last_row,
)
from nerfgrad import compiled
from nerfgrad.scene import METHODS, Scene
from nerfgrad.table import TABLE_METHOD


_log = logging.getLogger("nerfgrad.engine")

#: Rows per tile of the batch-invariant layers (see :func:`batch_invariant`).
TILE = 32
#: Seeded in-box points the compiled kernel must answer with the torch path's bits before it serves.
KERNEL_CHECK_POINTS = 256
#: Elementwise steps of at most this many rows run in numpy, more in torch (see
#: :meth:`_InvariantNet._radius_features`).
NUMPY_ROWS = 256
#: Batches are padded to a multiple of this many rows per torch thread (see :meth:`Engine._pad`).
PAD_ROWS = 32
#: Rows per engine pass: a bigger query runs as consecutive chunks of this many rows (the same
#: bits: every row's answer is batch-invariant). Why: a chunk's activations (1 MiB per 128-wide
#: layer) then stay in the core's L2 cache across the 16 passes of a bisection, where a whole
#: 4096-row batch streams every elementwise step through memory; about 1.6x faster at 4096 rows
#: here (bench/engine.py). A multiple of PAD_ROWS times any power-of-two thread count up to 64.
CHUNK_ROWS = 2048


class _Stack:
    """A (k, n) matrix as the (t, k, n) batch operand of a tiled product, one expanded view per
    tile count t, made on first use. Why: ``expand`` is a dispatched op, and a bisection asks
    for the same few shapes dozens of times per query. Views only (no copies); read-only."""

    __slots__ = ("w", "_views")

    def __init__(self, w: torch.Tensor) -> None:
        self.w, self._views = w, {}

    def __call__(self, t: int) -> torch.Tensor:
        v = self._views.get(t)
        if v is None:
            v = self._views[t] = self.w.expand(t, *self.w.shape)
        return v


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


def _tiled(x: torch.Tensor, wt: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None,
           stack: _Stack | None = None) -> torch.Tensor:
    """bias + x @ wt for a 2-D batch x, as fixed-shape TILE-row products (any row count: a
    ragged batch is padded here, each row's result is the same either way). ``wt`` is the
    contiguous (in, out) weight and ``w`` its (out, in) transpose for the backward pass; ``bias``
    is (out,) or a full (rows, out) term added inside the product."""
    m, k = x.shape
    n_out = wt.shape[1]
    if m % TILE:
        x = _zero_pad_rows(x)
        if bias is not None and bias.dim() == 2:
            bias = _zero_pad_rows(bias)
        return _tiled(x, wt, w, bias, stack)[:m]
    x3 = x.view(m // TILE, TILE, k)
    b3 = bias.view(m // TILE, TILE, n_out) if bias is not None and bias.dim() == 2 else bias
    if torch.is_grad_enabled() and x.requires_grad:
        if b3 is not None and b3.dim() == 3:  # a full term that carries a gradient: add it outside
            return _TiledProduct.apply(x3, None, wt, w).view(m, n_out) + bias
        return _TiledProduct.apply(x3, b3, wt, w).view(m, n_out)
    # the same forward product, without autograd.Function's per-call cost (bisection steps)
    wb = wt.expand(x3.shape[0], k, n_out) if stack is None else stack(x3.shape[0])
    y = torch.bmm(x3, wb) if b3 is None else torch.baddbmm(b3, x3, wb)
    return y.view(m, n_out)


def _rows(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(-1, x.shape[-1])


class _TiledLinear(nn.Linear):
    """nn.Linear computed as a batch of fixed-shape (TILE x in) @ (in x out) products."""

    def freeze(self) -> "_TiledLinear":
        # the weight transposed once and kept contiguous (see _TiledProduct)
        self.register_buffer("weight_t", self.weight.detach().t().contiguous(), persistent=False)
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _tiled(_rows(x), self.weight_t, self.weight, self.bias).view(*x.shape[:-1], self.out_features)


class _TiledConcatLinear(ConcatLinear):
    """:class:`~nerfgrad.model.head.ConcatLinear` with both halves as tiled products; the
    half that reads b adds ``left`` inside its product (baddbmm) when no gradient is tracked."""

    def freeze(self) -> "_TiledConcatLinear":
        a = self.a_features
        w = self.weight.detach()
        self.register_buffer("wa", w[:, :a].contiguous(), persistent=False)
        self.register_buffer("wb", w[:, a:].contiguous(), persistent=False)
        self.register_buffer("wa_t", self.wa.t().contiguous(), persistent=False)
        self.register_buffer("wb_t", self.wb.t().contiguous(), persistent=False)
        return self

    def left(self, a: torch.Tensor) -> torch.Tensor:
        return _tiled(_rows(a), self.wa_t, self.wa, self.bias).view(*a.shape[:-1], self.out_features)

    def right(self, b: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        shape = (*b.shape[:-1], self.out_features)
        full = _rows(left.expand(shape))
        return _tiled(_rows(b), self.wb_t, self.wb, full).view(shape)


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


@dataclass(frozen=True, slots=True)
class ManualTape(Tape):
    """The hand-written backward pass's tape: what one trunk pass keeps for it."""

    encoding: torch.Tensor          # (m, enc_dim): gamma(x)
    activations: list[torch.Tensor]  # the trunk layers' outputs, tiled
    feature_term: torch.Tensor      # (m, width): l_add's first layer, trunk half
    d_encoding: torch.Tensor        # (m, n_freq * 2, 3): each encoding entry's derivative by its coordinate


class _InvariantNet(GeometryNet):
    """:func:`batch_invariant`'s network: the same parameters, batch-invariant layers, and direct
    paths for everything the engine runs without autograd.

    Why direct paths: a bisection runs the head up to 16 times per query, mostly on few rows,
    where each torch op's fixed cost (2-10 us here) and autograd's per-node cost outweigh the
    arithmetic. So without autograd the trunk and head run as direct torch calls on weights
    prepared once (rows padded to whole tiles once, l_add's first layer taking the feature term
    inside its product), and :meth:`logit_and_grads` backpropagates by hand through the ReLU
    network: the same tiled products and elementwise steps autograd would run, without its graph.
    Values equal the module path's to float32 rounding (the same products, with the hidden
    layers' bias added after their product); derivatives equal
    :meth:`GeometryNet.logit_and_grads`'s (autograd) to float32 rounding, which
    tests/test_engine.py checks. With autograd enabled on inputs that require it, the module
    path runs instead (tiled, differentiable by autograd).
    """

    def __init__(self, net: GeometryNet) -> None:
        super().__init__(net.trunk.nerf_config, net.trunk.k, net.head.config, float(net.radius_scale))
        self.load_state_dict(net.state_dict())
        for module in list(self.modules()):
            for name, child in list(module.named_children()):
                if type(child) is ConcatLinear:
                    new = _TiledConcatLinear(child.a_features, child.in_features - child.a_features, child.out_features)
                    new.load_state_dict(child.state_dict())
                    setattr(module, name, new.freeze())
                elif type(child) is nn.Linear:
                    cls = (_RowLinear if child.out_features == 1 else _ColLinear if child.in_features == 1
                           else _TiledLinear)
                    new = cls(child.in_features, child.out_features, bias=child.bias is not None)
                    new.load_state_dict(child.state_dict())
                    setattr(module, name, new.freeze() if isinstance(new, _TiledLinear) else new)
        self.eval().requires_grad_(False)
        t = self.trunk
        # (weight_t, weight, bias, forward stack of weight_t, backward stack of weight) per layer
        self._trunk_layers = [(m.weight_t, m.weight, m.bias, _Stack(m.weight_t), _Stack(m.weight))
                              for m in t.pts_linears]
        self._skips, self._cin, self._freqs = set(t.nerf_config.skips), t.embed_pos.out_dims, t.embed_pos.freqs
        self._freqs_col = self._freqs[:, None].contiguous()
        # d gamma / dx from gamma itself, per frequency l: d sin(f x) = f cos(f x), d cos(f x) = -f sin(f x):
        # the (sin, cos) pair swapped, times (f, -f)
        self._d_sc = torch.stack((self._freqs, -self._freqs), 1)[:, :, None].contiguous()  # (L, 2, 1)
        first, *rest = [m for m in self.head.l_add if isinstance(m, nn.Linear)]
        assert isinstance(first, _TiledConcatLinear) and isinstance(rest[-1], _RowLinear)
        # plain attributes, not module lookups: every access to a submodule or a buffer goes
        # through nn.Module.__getattr__, which a bisection would pay dozens of times per query
        self.__dict__["_first"] = first
        self._wa = first.wa
        self._s_wa_t, self._s_wb_t, self._s_wa, self._s_wb = (_Stack(first.wa_t), _Stack(first.wb_t), _Stack(first.wa),
                                                              _Stack(first.wb))
        self._rscale = self.radius_scale.clone()
        self._w_ir, self._b_ir = self.head.l_ir.weight[:, 0].contiguous(), self.head.l_ir.bias
        # the same three parameters as numpy float32, for :meth:`_radius_features`
        self._rscale_np = np.float32(self._rscale)
        self._w_ir_np, self._b_ir_np = self._w_ir.numpy(), self._b_ir.numpy()
        self._hidden = [(m.weight_t, m.weight, m.bias, _Stack(m.weight_t), _Stack(m.weight)) for m in rest[:-1]]
        self._w_out, self._b_out = rest[-1].weight[0].contiguous(), rest[-1].bias
        # the 1-wide reductions as tiled products with a weight column, not as .sum(): MKL's
        # fixed-shape product sums each row in order (one fused multiply-add per term), which a
        # compiled per-row kernel can repeat bit for bit (nerfgrad.compiled); torch's sum
        # reduction interleaves its own partial sums. The column has a zero twin: a 1-column
        # product of a single tile goes to a matrix-vector kernel that sums in another order
        self._s_w_out_col = _Stack(_with_zero_column(self._w_out))
        self._s_w_ir_col = _Stack(_with_zero_column(self._w_ir))

    @staticmethod
    def _tracked(*ts: torch.Tensor) -> bool:
        return torch.is_grad_enabled() and any(t.requires_grad for t in ts)

    # --- forward ---------------------------------------------------------------------------

    def encoding(self, x: torch.Tensor) -> torch.Tensor:
        """gamma(x) (m, 3 + 6 L), as PositionalEncoding.forward computes it, without the module call."""
        xf = x[..., None, :] * self._freqs_col
        return torch.cat((x, torch.stack((torch.sin(xf), torch.cos(xf)), dim=-2).flatten(-3)), dim=-1)

    def d_encoding(self, enc: torch.Tensor) -> torch.Tensor:
        """(m, 2 L, 3): each entry of gamma(x) differentiated by its own coordinate (see __init__):
        2 ops here instead of a dozen in the backward pass."""
        m = enc.shape[0]
        return enc[:, 3:].reshape(m, -1, 2, 3).flip(2).mul_(self._d_sc).view(m, -1, 3)

    def _trunk(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """(gamma(x), the k layers' outputs), as :class:`~nerfgrad.model.head.Trunk` computes them."""
        enc = self.encoding(x)
        h, acts = enc, []
        for i, (wt, w, b, s_wt, _) in enumerate(self._trunk_layers):
            if i > 0 and (i - 1) in self._skips:
                h = torch.cat((enc, h), dim=-1)
            h = torch.relu(_tiled(h, wt, w, b, s_wt))
            acts.append(h)
        return enc, acts

    def _radius_features(self, r: torch.Tensor) -> torch.Tensor:
        """l_ir's output relu(w_ir (r s) + b_ir) for world radii r (m,), s the radius scale, as an
        (M, width) tensor with M = m padded to whole tiles (padding rows are r s = 0).

        Few rows are computed in numpy: it is three exactly rounded float32 steps per element (a
        product, a product and a sum, a max), so the bits are torch's; but a head pass of a few
        rows pays per dispatched op, and this is 7 torch ops (scale, pad, product, sum, ReLU)
        against a few microseconds of numpy. Many rows in torch: numpy's broadcast over 16-wide
        rows is 3x slower than torch at 2048 rows. The bisection tests compare the two paths bit
        for bit (few-point tree passes against step-by-step passes over a big batch)."""
        m = r.shape[0]
        if m > NUMPY_ROWS:
            rs = _zero_pad_rows(r * self._rscale)
            return torch.relu(rs[:, None] * self._w_ir + self._b_ir)
        rn = r.numpy()
        rs = np.zeros(m + (-m % TILE), dtype=np.float32)
        np.multiply(rn, self._rscale_np, out=rs[:m])
        return torch.from_numpy(np.maximum(rs[:, None] * self._w_ir_np + self._b_ir_np, np.float32(0)))

    def _head(self, ft: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """(lambda (m,), l_ir's output (M, width), l_add's hidden outputs as (M/TILE, TILE, width)
        tiles) for feature terms (m, H) and world radii (m,); M is m padded to whole tiles."""
        m = r.shape[0]
        one = ft.shape[0] == 1 and m > 1  # one point's feature term, broadcast over m radii
        if m % TILE and not one:
            ft = _zero_pad_rows(ft)
        a0 = self._radius_features(r)
        t = a0.shape[0] // TILE
        h = torch.baddbmm(ft.view(1, 1, -1) if one else ft.view(t, TILE, -1), a0.view(t, TILE, -1),
                          self._s_wb_t(t)).relu_()
        hs = [h]
        for _, _, b, s_wt, _ in self._hidden:  # bmm, then the bias in place: baddbmm would first copy it out
            h = torch.bmm(h, s_wt(t)).add_(b).relu_()
            hs.append(h)
        return (torch.bmm(h, self._s_w_out_col(t))[..., 0].reshape(-1) + self._b_out)[:m], a0, hs

    def features(self, x: torch.Tensor) -> torch.Tensor:
        if self._tracked(x) or x.dim() != 2:
            return super().features(x)
        return self._trunk(x)[1][-1]

    def logit_from_features(self, feats: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return self.logit_from_feature_term(self.feature_term(feats), r)

    def logit_from_feature_term(self, ft: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        if self._tracked(ft, r) or ft.dim() != 2 or r.dim() != 1 or ft.shape[0] not in (1, r.shape[0]):
            return super().logit_from_feature_term(ft, r)
        return self._head(ft, r)[0]

    # --- derivatives -----------------------------------------------------------------------

    def feature_term_with_tape(self, x: torch.Tensor) -> tuple[torch.Tensor, Tape]:
        if x.dim() != 2:
            return super().feature_term_with_tape(x)
        with torch.no_grad():
            enc, acts = self._trunk(x)
            ft = _tiled(acts[-1], self._first.wa_t, self._wa, self._first.bias, self._s_wa_t)  # _first.left
            d_sc = self.d_encoding(enc)
        return ft, ManualTape(enc, acts, ft, d_sc)

    def logit_and_grads(self, tape: Tape, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if not isinstance(tape, ManualTape):  # a tape from the autograd path (inputs that are not (N, 3))
            return super().logit_and_grads(tape, r)
        enc, acts, ft, d_sc = tape.encoding, tape.activations, tape.feature_term, tape.d_encoding
        relu_back = torch.ops.aten.threshold_backward  # g where the ReLU's output > 0, else 0: one op
        with torch.no_grad():
            m = enc.shape[0]
            lam, a0, hs = self._head(ft, r)
            t = hs[0].shape[0]

            def back(g: torch.Tensor, w: _Stack) -> torch.Tensor:  # g @ W per tile: input gradient
                return torch.bmm(g, w(t))

            g = relu_back(self._w_out.expand_as(hs[-1]), hs[-1], 0.0)  # dlambda / d(pre-activation), downwards
            for (_, _, _, _, s_w), a in zip(reversed(self._hidden), reversed(hs[:-1])):
                g = relu_back(back(g, s_w), a, 0.0)
            g_a0 = relu_back(back(g, self._s_wb).view(-1, a0.shape[1]), a0, 0.0)
            g_r = torch.bmm(g_a0.view(t, TILE, -1), self._s_w_ir_col(t))[..., 0].reshape(-1)[:m]
            g_h = back(g, self._s_wa).view(-1, self._wa.shape[1])[:m]  # trunk width
            g_enc = None
            for i in reversed(range(len(acts))):
                g_in = back(_tile_rows(relu_back(g_h, acts[i], 0.0)), self._trunk_layers[i][4])
                g_in = g_in.view(-1, g_in.shape[-1])[:m]
                if i == 0:
                    g_enc = g_in if g_enc is None else g_enc + g_in
                elif (i - 1) in self._skips:
                    g_enc = g_in[:, :self._cin] if g_enc is None else g_enc + g_in[:, :self._cin]
                    g_h = g_in[:, self._cin:]
                else:
                    g_h = g_in
            # gamma(x) = [x, sin(f_l x), cos(f_l x) per frequency f_l]: each entry's derivative by
            # its own coordinate is in the tape (d_sc), so the chain rule is one product and a sum
            g_x = g_enc[:, :3] + tree_sum(g_enc[:, 3:].reshape(m, -1, 3) * d_sc)
        return lam, g_x, g_r * self._rscale


def _with_zero_column(w: torch.Tensor) -> torch.Tensor:
    """(k,) -> (k, 2): w and a zero column (see _InvariantNet.__init__)."""
    return torch.stack((w, torch.zeros_like(w)), 1).contiguous()


def tree_sum(x: torch.Tensor) -> torch.Tensor:
    """x (m, J, c) summed over J in a fixed order: halves added while J is even, then the rest
    left to right. Why not ``x.sum(1)``: its order is torch's, which a compiled per-row kernel
    cannot repeat; this one is elementwise adds, each exactly rounded (nerfgrad.compiled repeats
    it)."""
    while x.shape[1] % 2 == 0 and x.shape[1] > 1:
        half = x.shape[1] // 2
        x = x[:, :half] + x[:, half:]
    out = x[:, 0]
    for j in range(1, x.shape[1]):
        out = out + x[:, j]
    return out


def _zero_pad_rows(x: torch.Tensor) -> torch.Tensor:
    """x (m, ...) with zero rows appended up to a whole number of TILE-row tiles."""
    pad = -x.shape[0] % TILE
    return torch.cat((x, x.new_zeros(pad, *x.shape[1:])), 0) if pad else x


def _tile_rows(x: torch.Tensor) -> torch.Tensor:
    """(m, w) -> (ceil(m / TILE), TILE, w), zero-padded."""
    return _zero_pad_rows(x).view(-1, TILE, x.shape[1])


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
    1 and 2 threads. See :class:`_InvariantNet` for its autograd-free paths.
    """
    return _InvariantNet(net)


def box_faces(x: torch.Tensor, d: torch.Tensor, g: torch.Tensor | None, lo: torch.Tensor, hi: torch.Tensor,
              r_min: float, method: str, e: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The box's exterior seen from inside it (see the module doc): an obstacle whose distance is
    known exactly, the gap f to the nearest face. Where it is nearer than the answer ``d`` it is
    the answer: f for logit (and any unclamped distance), clamped below at ``r_min`` for bisection
    and table, as any obstacle's; its gradient the unit normal into the box. Rows outside the box
    (``e`` nonzero) are left alone (the engine's :meth:`Engine._beyond_bounds` answers them). Faces
    in the order lo_x, hi_x, lo_y, ... and the first nearest at a tie, as the compiled kernel takes
    them. The one rule for the served answers and the build's offline evaluation of them."""
    gaps = torch.stack((x - lo, hi - x), -1).reshape(-1, 6)
    k = gaps.argmin(-1)
    f = gaps.gather(1, k[:, None])[:, 0]
    fd = f if method not in ("bisection", TABLE_METHOD) else f.clamp(min=r_min)
    nearer = fd < d
    if e is not None:
        nearer &= (e == 0).all(-1)
    if not bool(nearer.any()):
        return d, g
    d = torch.where(nearer, fd.to(d.dtype), d)
    if g is None:
        return d, None
    normal = torch.zeros_like(g)
    normal[torch.arange(len(k)), k // 2] = torch.where(k % 2 == 0, 1.0, -1.0).to(g.dtype)
    return d, torch.where(nearer[:, None], normal, g)


def _as_points(points: torch.Tensor | np.ndarray) -> torch.Tensor:
    x = torch.as_tensor(points, dtype=torch.float32)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 1:
        raise ValueError(f"points must have shape (N, 3) with N >= 1, got {tuple(x.shape)}")
    return x.contiguous()


class Engine:
    """Queries on one scene. Thread-compatible: calls do not mutate the engine or the scene."""

    def __init__(self, scene: Scene, use_kernel: bool = True) -> None:
        """``use_kernel``: answer batches of up to :data:`nerfgrad.compiled.MAX_ROWS` points with the
        compiled kernel where it computes this scene (within its stated bounds of the torch path; False: torch for all)."""
        self.scene = scene
        self.net = batch_invariant(scene.net)  # the scene's net, made batch-invariant
        self._lo = torch.tensor(scene.bounds.lo, dtype=torch.float32)
        self._hi = torch.tensor(scene.bounds.hi, dtype=torch.float32)
        self._lo_np, self._hi_np = self._lo.numpy(), self._hi.numpy()
        self.r_min, self.r_max = scene.radius_range.world
        self._scope = compiled.Scope(self._lo_np, self._hi_np, self.net._freqs.numpy().astype(np.float32),
                                     self.r_min, self.r_max, scene.distance.bisection_steps)
        # the few-point kernel's copy of the weights, where it computes this net within the bounds
        self._compiled = self._kernel() if use_kernel and compiled.supports(self.net) else None

    # --- helpers ---------------------------------------------------------------------------

    def _kernel(self) -> "compiled.Weights | None":
        """The compiled kernel's weights, with each product summed as this machine's MKL sums it
        where one of its two chains matches (:func:`nerfgrad.compiled.machine_orders`; else every
        product fused), once its answers lie within the stated bounds of the torch path on
        seeded points of this scene (:meth:`kernel_deviation`); None, with a warning, where they
        do not or numba cannot compile: the torch path then serves."""
        try:
            base = compiled.weights_of(self.net)
            w = compiled.machine_orders(base, TILE) or base
            dev = self.kernel_deviation(w, self.check_points())
        except Exception as e:  # noqa: BLE001 - any failure to compile leaves the torch path serving
            _log.warning("scene %s: the compiled few-point kernel is off (%s: %s)", self.scene.name, type(e).__name__, e)
            return None
        if not dev["within"]:
            _log.warning("scene %s: the compiled few-point kernel is off: its answers differ from the torch path's by "
                         "more than the stated bound on this machine (%s)", self.scene.name, dev)
            return None
        return w

    def check_points(self, n: int = KERNEL_CHECK_POINTS, seed: int = 0) -> np.ndarray:
        """Seeded points on which the kernel is compared with the torch path (n, 3) float32: half
        uniform over the box and a margin around it (in range, clamped at both ends, outside), half
        near obstacles (uniform points moved along the torch gradient to within a random fraction
        of 0.1 r_max of their nearest obstacle, twice, so that the range just above the bisection's
        lower clamp is covered densely)."""
        lo, hi = self._lo_np.astype(np.float64), self._hi_np.astype(np.float64)
        rng = np.random.default_rng(seed)
        pad = 0.1 * (hi - lo)
        a = rng.uniform(lo - pad, hi + pad, (n - n // 2, 3)).astype(np.float32)
        b = rng.uniform(lo, hi, (n // 2, 3)).astype(np.float32)
        keep = rng.uniform(0.0, 0.1 * self.r_max, (2, len(b)))
        saved, self._compiled = getattr(self, "_compiled", None), None
        try:
            for k in range(2):
                d, g = (t.numpy().astype(np.float64) for t in self._gradient(torch.from_numpy(b), "bisection"))
                unit = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
                b = np.clip(b - np.maximum(d - keep[k], 0.0)[:, None] * unit, lo, hi).astype(np.float32)
        finally:
            self._compiled = saved
        return np.concatenate([a, b])

    def kernel_deviation(self, w: "compiled.Weights", x: np.ndarray) -> dict:
        """The kernel's largest differences from the torch path at points x (n, 3): distance
        (world units) and gradient (relative, |dg| / max(|g|, 1)), each with its bound
        (:data:`nerfgrad.compiled.GRADIENT_BOUND`, :func:`nerfgrad.compiled.distance_bound`),
        and whether both are within."""
        r_k, g_k = compiled.answer(w, self._scope, x, True)
        saved, self._compiled = getattr(self, "_compiled", None), None
        try:
            r_t, g_t = (t.numpy() for t in self._gradient(torch.from_numpy(np.ascontiguousarray(x)), "bisection"))
        finally:
            self._compiled = saved
        dd = float(np.abs(r_k.astype(np.float64) - r_t).max())
        dg = float((np.linalg.norm(g_k.astype(np.float64) - g_t, axis=1)
                    / np.maximum(np.linalg.norm(g_t.astype(np.float64), axis=1), 1.0)).max())
        bd = compiled.distance_bound(self.r_min, self.r_max, self.scene.distance.bisection_steps)
        return {"distance": dd, "distance_bound": bd, "gradient": dg, "gradient_bound": compiled.GRADIENT_BOUND,
                "within": dd <= bd and dg <= compiled.GRADIENT_BOUND}

    def method(self, method: str | None) -> str:
        m = self.scene.distance.method if method is None else method
        if m == TABLE_METHOD:
            if self.scene.table is None:
                raise ValueError(f"scene {self.scene.name!r} has no distance table (nerfgrad table {self.scene.name})")
            return m
        if m not in METHODS:
            raise ValueError(f"unknown distance method {m!r}; expected one of {list(METHODS) + [TABLE_METHOD]}")
        return m

    def _project(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, bool]:
        """(p, e = x - p, free-axis mask, any outside) with p the nearest point of the bounds box;
        (x, None, None, False) when every point is inside (no projection to compute; the test runs
        in numpy: four calls of a microsecond, where the same four torch ops cost a few each)."""
        xn = x.numpy()
        if not ((xn < self._lo_np) | (xn > self._hi_np)).any():
            return x, None, None, False
        p = torch.minimum(torch.maximum(x, self._lo), self._hi)
        e = x - p
        return p, e, e == 0, True

    @staticmethod
    def _pad(x: torch.Tensor, *more: torch.Tensor) -> tuple[int, tuple[torch.Tensor, ...]]:
        """Pad the batch (repeating its last row) to a multiple of PAD_ROWS rows per torch thread.

        Why: besides matmuls (see :func:`batch_invariant`), torch's elementwise kernels (e.g.
        sigmoid) run 2 SIMD vectors at a time plus a remainder path, over each thread's share
        of the tensor; with every tensor a whole number of 32-row blocks per thread, no element
        of a real row falls into a remainder, whatever the batch size. Costs little: a call of
        a few points is bound by per-op overhead, not by rows. Returns the real row count and
        the padded tensors (the copies made in numpy, which costs less than torch's three ops).
        """
        n = x.shape[0]
        q = PAD_ROWS * torch.get_num_threads()
        m = -(-n // q) * q
        if m == n:
            return n, (x, *more)
        return n, tuple(repeat_last_row(t, m - n) for t in (x, *more))

    def _distance_at(self, p: torch.Tensor, method: str, need_grad: bool,
                     rows: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Distance (and gradient) at in-box points p; rows past ``rows`` are :meth:`_pad`'s copies."""
        if method == TABLE_METHOD:
            assert self.scene.table is not None  # method() admits "table" only with a table
            with torch.no_grad():
                return self.scene.table.query(p, need_grad)
        if method == "bisection":
            s = self.scene.distance
            return bisection_distance_and_gradient(self.net, p, self.r_min, self.r_max, s.bisection_steps, need_grad,
                                                   rows=rows)
        cal = self.scene.distance.logit_calibration
        if not need_grad:
            with torch.no_grad():
                return logit_distance(self.net, p, cal), None
        _, tape = self.net.feature_term_with_tape(p)
        lam, gx, _ = self.net.logit_and_grads(tape, torch.full(p.shape[:-1], cal.radius, dtype=p.dtype))
        return cal.scale * (-lam) + cal.offset, -cal.scale * gx

    def _beyond_bounds(self, d: torch.Tensor, g: torch.Tensor | None, e: torch.Tensor, free: torch.Tensor,
                       method: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The answer outside the box (see the module doc): the exterior is an obstacle.

        Computed in float64 and rounded once to float32 (|e| stays finite for every coordinate
        within :data:`nerfgrad.validation.MAX_COORDINATE`)."""
        e64, d64 = e.double(), d.double()
        n = torch.sqrt((e64 * e64).sum(-1))
        out = n > 0
        n_safe = torch.where(out, n, torch.ones_like(n))
        back = -e64 / n_safe[:, None]  # unit, from x straight back into the box
        if method == "logit":
            dist64 = d64.clamp(max=0) - n
            grad64 = None if g is None else torch.where(
                (d64 < 0)[:, None] & free, g.double(), torch.zeros_like(e64)) + back
        else:  # bisection and table: the clamped contact value, as inside an obstacle
            dist64 = torch.full_like(d64, self.r_min)
            grad64 = back
        dist = torch.where(out, dist64.float(), d)
        if g is None:
            return dist, None
        assert grad64 is not None
        return dist, torch.where(out[:, None], grad64.float(), g)

    def _faces(self, x: torch.Tensor, d: torch.Tensor, g: torch.Tensor | None, method: str,
               e: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:func:`box_faces` over this scene's bounds."""
        return box_faces(x, d, g, self._lo, self._hi, self.r_min, method, e)

    # --- queries ---------------------------------------------------------------------------

    def _in_chunks(self, fn: Callable, *tensors: torch.Tensor):
        """fn over consecutive CHUNK_ROWS-row slices of ``tensors``, results concatenated: the
        same bits as one call (every row's answer is batch-invariant), faster (see CHUNK_ROWS)."""
        n = tensors[0].shape[0]
        if n <= CHUNK_ROWS:
            return fn(*tensors)
        outs = [fn(*(t[i:i + CHUNK_ROWS] for t in tensors)) for i in range(0, n, CHUNK_ROWS)]
        if isinstance(outs[0], tuple):
            return tuple(torch.cat(o) for o in zip(*outs))
        return torch.cat(outs)

    def occupancy(self, points: torch.Tensor | np.ndarray, radii: float | torch.Tensor | np.ndarray) -> torch.Tensor:
        """P(an obstacle lies within radius r of x), shape (N,), for world points (N,3) and one
        radius or one per point (world units, inside the scene's trained radius range)."""
        x = _as_points(points)
        r = torch.as_tensor(radii, dtype=torch.float32)
        r = r.expand(x.shape[0]).contiguous() if r.ndim == 0 else r
        if r.shape != (x.shape[0],):
            raise ValueError(f"radii must be a scalar or shape ({x.shape[0]},), got {tuple(r.shape)}")
        return self._in_chunks(self._occupancy, x, r)

    def _occupancy(self, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        n, (x, r) = self._pad(x, r)
        p, e, _, outside = self._project(x)
        with torch.no_grad():
            prob = torch.sigmoid(self.net(p, r))
            # the box's faces: an obstacle within r where the gap to the nearest is at most r
            gap = torch.minimum((p - self._lo).min(-1).values, (self._hi - p).min(-1).values)
            prob = torch.where(gap <= r, torch.ones_like(prob), prob)
            if not outside:
                return prob[:n]
            # outside the modelled box: the exterior is an obstacle, within every radius
            return torch.where((e != 0).any(-1), torch.ones_like(prob), prob)[:n]

    def esdf(self, points: torch.Tensor | np.ndarray, method: str | None = None) -> torch.Tensor:
        """Distance to the nearest obstacle (N,), world units (see the module doc for the methods)."""
        x = _as_points(points)
        m = self.method(method)
        if m == TABLE_METHOD:
            return self._table(x, need_grad=False)[0]
        if self._few(x, m):
            return torch.from_numpy(compiled.answer(self._compiled, self._scope, x.numpy(), False)[0])
        return self._in_chunks(lambda xc: self._esdf(xc, m), x)

    def _esdf(self, x: torch.Tensor, m: str) -> torch.Tensor:
        n, (x,) = self._pad(x)
        p, e, free, outside = self._project(x)
        d, _ = self._distance_at(p, m, need_grad=False, rows=n)
        d, _ = self._faces(p, d, None, m, e)
        if outside:
            d, _ = self._beyond_bounds(d, None, e, free, m)
        return d[:n]

    def gradient(self, points: torch.Tensor | np.ndarray, method: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(distance (N,), gradient (N,3)): the gradient points away from obstacles, world units."""
        x = _as_points(points)
        m = self.method(method)
        if m == TABLE_METHOD:
            d, g = self._table(x, need_grad=True)
            assert g is not None
            return d, g
        if self._few(x, m):
            d_np, g_np = compiled.answer(self._compiled, self._scope, x.numpy(), True)
            return torch.from_numpy(d_np), torch.from_numpy(g_np)
        return self._in_chunks(lambda xc: self._gradient(xc, m), x)

    def _few(self, x: torch.Tensor, method: str) -> bool:
        """Whether the compiled kernel answers this query: the bisection distance, at most
        :data:`nerfgrad.compiled.MAX_ROWS` points, the kernel on (its answers within the stated
        bounds of the torch path: docs/decisions/0018-compiled-kernel-within-a-bound.md)."""
        return self._compiled is not None and method == "bisection" and x.shape[0] <= compiled.MAX_ROWS

    def _table(self, x: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The accelerated path over the whole batch at once: one compiled loop needs neither the
        padding (each point's answer is its own loop iteration) nor the chunks of the network."""
        p, e, free, outside = self._project(x)
        d, g = self._distance_at(p, TABLE_METHOD, need_grad, rows=p.shape[0])
        d, g = self._faces(p, d, g, TABLE_METHOD, e)
        if outside:
            d, g = self._beyond_bounds(d, g, e, free, TABLE_METHOD)
        return d, g

    def _gradient(self, x: torch.Tensor, m: str) -> tuple[torch.Tensor, torch.Tensor]:
        n, (x,) = self._pad(x)
        p, e, free, outside = self._project(x)
        d, g = self._distance_at(p, m, need_grad=True, rows=n)
        assert g is not None
        d, g = self._faces(p, d, g, m, e)
        assert g is not None
        if outside:
            d, g = self._beyond_bounds(d, g, e, free, m)
            assert g is not None
        return d[:n], g[:n]

    def distance_and_gradient(self, points: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The scene's default distance and its gradient: the :data:`~nerfgrad.model.fields.DistanceAndGradient` callable
        that motion policies take (torch float32 tensors out; numpy or torch in)."""
        return self.gradient(points)

    def warm_up(self) -> None:
        """Run every query once at a few batch sizes so the first real request pays no first-call
        costs (allocator growth, kernel selection)."""
        for n in (1, 2, 64):
            x = torch.zeros(n, 3)
            self.occupancy(x, self.r_min)
            for m in METHODS + ((TABLE_METHOD,) if self.scene.table is not None else ()):
                self.esdf(x, m)
                self.gradient(x, m)
