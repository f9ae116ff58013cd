"""The served distance and its gradient for a few points, as one compiled per-row kernel (numba).

Why: a control tick asks about one point, or one per robot. The torch path
(:func:`nerfgrad.model.head.bisection_distance_and_gradient` on the engine's batch-invariant net)
then costs its dispatched ops, not its arithmetic: some 60 torch calls of 2-10 us each, against
about 50,000 multiply-adds. Here the trunk, the 16 bisection steps, the head at r* and the
hand-written backward pass run in one call per point, with no allocation per step.

What the engine serves is :func:`answer` (and a Plan tick, :func:`tick`, at the end of this
module): this kernel with its own encoding, within stated bounds of the torch path, not its bits
(docs/decisions/0018-compiled-kernel-within-a-bound.md, which replaced 0011). The kernel below,
fed torch's encoding, still gives the torch path's bits where each product's order is found:

The same bits as the torch path, for any batch size (tests/test_compiled.py): every product of
the torch path is an MKL fixed-shape tile product, which sums each output in order with one fused
multiply-add per term (from zero, then adds the bias with one rounding); this kernel does exactly
that, with the hardware FMA (``llvm.fma.f32``, never contracted or reordered: no fastmath), or,
where MKL sums a product as an in-order chain of a rounded product and a rounded sum, with those
two roundings. Which of the two MKL does depends on the CPU and the product's shape: an AVX-512
Xeon fuses every product of the net; an AMD EPYC (Zen 4, the same MKL) fuses the wide ones and not
those with at most 8 output columns (the head's output and radius columns, and an 8-wide l_ir's
input gradient), and sums 5-7 and 9-11 columns some third way. So the order of each product is
found on the machine (:func:`machine_orders`: each product's shape through torch's bmm against both
chains) and kept in ``Weights.fused``; where a shape follows neither, every product is fused (the
answers then lie within the bounds, not on torch's bits). The
remaining reductions of the torch path are written out in an order both can follow (the engine's
``tree_sum``, a weight column instead of ``.sum()``, the explicit norm of the clamped gradient),
and elementwise steps (ReLU, its derivative, float32 products, sums and quotients) are exactly
rounded in both. The positional encoding (sin, cos) stays in torch: its vectorised sine is not
libm's, so the kernel takes the encoding and its derivative from the caller.

What it covers: the bisection distance of a trunk of k NeRF layers with no skip connection
among them, and a head whose l_add hidden layers share one width (every scene ``nerfgrad build``
writes, k = 1, and the test suite's demo scene, k = 2). :func:`supports` says
whether a net qualifies; the engine keeps the torch path otherwise, and for big batches, where
MKL's tiles are faster than a per-row loop.

Units: world units for points, radii and distances; the gradient points away from obstacles.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import numpy as np

try:  # numba is a dependency; without it (an unusual install) the engine keeps its torch path
    from llvmlite import ir
    from numba import njit, types
    from numba.core import cgutils
    from numba.extending import intrinsic
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit = None

#: The net's products, each summed as this machine's MKL sums it (``Weights.fused``): the forward
#: layers (trunk's first, the trunk's others, l_add's trunk half, its l_ir half, the hidden layers,
#: the 1-wide output), then the backward ones, output to input (the radius column among them).
(P_W0, P_TR, P_WA, P_WB, P_HID, P_OUT,
 P_HID_BACK, P_WB_BACK, P_RADIUS, P_WA_BACK, P_TR_BACK, P_W0_BACK) = range(12)
N_PRODUCTS = 12

#: At most this many points per call go through the kernel; more run in torch (MKL tiles win
#: from about here: bench/engine.py --compiled).
MAX_ROWS = 64

AVAILABLE = njit is not None


def _jit(fn):  # noqa: ANN001, ANN202
    """njit, cached on disk where numba finds a writable place (the package's __pycache__, or
    NUMBA_CACHE_DIR); a read-only install without one compiles once per process instead."""
    try:
        return njit(cache=True, nogil=True, boundscheck=False)(fn)
    except RuntimeError:
        return njit(cache=False, nogil=True, boundscheck=False)(fn)


if AVAILABLE:
    @intrinsic
    def _fma(typingctx, a, b, c):  # noqa: ANN001 - numba's intrinsic signature
        """a * b + c with one rounding: the hardware FMA, as MKL's kernels use it."""
        sig = types.float32(types.float32, types.float32, types.float32)

        def codegen(context, builder, signature, args):  # noqa: ANN001
            f32 = ir.FloatType()
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(f32, [f32, f32, f32]), "llvm.fma.f32")
            return builder.call(fn, args)

        return sig, codegen

    @_jit
    def _chain(x, w, out, fused):  # noqa: ANN001
        """out = x @ w, each output an in-order chain from zero (x (k,), w (k, n)): one FMA per term
        where ``fused``, else the product rounded, then the sum (no fastmath: never contracted). A
        layer's input gradient is the same product with its (out, in) weight: g @ W."""
        n = w.shape[1]
        for j in range(n):
            out[j] = np.float32(0.0)
        if fused:
            for p in range(x.shape[0]):
                a = x[p]
                for j in range(n):
                    out[j] = _fma(a, w[p, j], out[j])
        else:
            for p in range(x.shape[0]):
                a = x[p]
                for j in range(n):
                    out[j] = out[j] + a * w[p, j]

    @_jit
    def _dot(x, w, fused):  # noqa: ANN001
        """x . w as the first column of a (k, 2) product (the torch path's 1-wide layers)."""
        acc = np.float32(0.0)
        if fused:
            for p in range(x.shape[0]):
                acc = _fma(x[p], w[p], acc)
        else:
            for p in range(x.shape[0]):
                acc = acc + x[p] * w[p]
        return acc

    @_jit
    def _probe(x, w, fused, out):  # noqa: ANN001
        """out[i] = x[i] @ w for each row, as _chain computes it (machine_orders)."""
        for i in range(x.shape[0]):
            _chain(x[i], w, out[i], fused)

    @_jit
    def _head(ft, r, rscale, w_ir, b_ir, wb_t, hid_t, hid_b, w_out, b_out, a0, hs, tmp, fu):  # noqa: ANN001
        """lambda(x, r) from the feature term ft; keeps l_ir's output (a0) and the hidden outputs (hs)."""
        zero = np.float32(0.0)
        rs = r * rscale
        for q in range(a0.shape[0]):
            v = rs * w_ir[q] + b_ir[q]  # two roundings, as torch's and numpy's product then sum
            a0[q] = v if v > zero else zero
        _chain(a0, wb_t, tmp, fu[P_WB])
        for j in range(tmp.shape[0]):
            v = tmp[j] + ft[j]
            hs[0, j] = v if v > zero else zero
        for layer in range(hid_t.shape[0]):
            _chain(hs[layer], hid_t[layer], tmp, fu[P_HID])
            for j in range(tmp.shape[0]):
                v = tmp[j] + hid_b[layer, j]
                hs[layer + 1, j] = v if v > zero else zero
        return _dot(hs[hid_t.shape[0]], w_out, fu[P_OUT]) + b_out

    @_jit
    def _rows(enc, d_sc, w0t, b0, w0, tr_t, tr_b, tr_w, wa_t, ba, wa, wb_t, wb, hid_t, hid_b, hid_w, w_ir, b_ir,  # noqa: ANN001
              w_out, b_out, rscale, r_lo, r_hi, steps, clamp_lo, clamp_hi, need_grad, fu, out_r, out_g):
        zero, half = np.float32(0.0), np.float32(0.5)
        width, heads = w0t.shape[1], wa_t.shape[1]
        n_hidden = hid_t.shape[0]
        depth = tr_t.shape[0] + 1
        acts = np.empty((depth, width), np.float32)
        t = np.empty(width, np.float32)
        ft = np.empty(heads, np.float32)
        tmp = np.empty(heads, np.float32)
        a0 = np.empty(w_ir.shape[0], np.float32)
        hs = np.empty((n_hidden + 1, heads), np.float32)
        g = np.empty(heads, np.float32)
        g2 = np.empty(heads, np.float32)
        g_a0 = np.empty(w_ir.shape[0], np.float32)
        g_t = np.empty(width, np.float32)
        g_enc = np.empty(enc.shape[1], np.float32)
        n_j = d_sc.shape[1]
        prod = np.empty(n_j, np.float32)
        for i in range(enc.shape[0]):
            # trunk: the NeRF's first k layers, then l_add's first layer's trunk half (the feature term)
            _chain(enc[i], w0t, t, fu[P_W0])
            for j in range(width):
                v = t[j] + b0[j]
                acts[0, j] = v if v > zero else zero
            for layer in range(1, depth):
                _chain(acts[layer - 1], tr_t[layer - 1], t, fu[P_TR])
                for j in range(width):
                    v = t[j] + tr_b[layer - 1, j]
                    acts[layer, j] = v if v > zero else zero
            _chain(acts[depth - 1], wa_t, ft, fu[P_WA])
            for j in range(heads):
                ft[j] = ft[j] + ba[j]
            # bisection on r: lambda >= 0 at the midpoint -> the obstacle is within it
            lo, hi = r_lo, r_hi
            for _ in range(steps):
                mid = half * (lo + hi)
                if _head(ft, mid, rscale, w_ir, b_ir, wb_t, hid_t, hid_b, w_out, b_out, a0, hs, tmp, fu) >= zero:
                    hi = mid
                else:
                    lo = mid
            r = half * (lo + hi)
            out_r[i] = r
            if not need_grad:
                continue
            # dlambda/dx and dlambda/dr at r*, backwards through the ReLU network
            _head(ft, r, rscale, w_ir, b_ir, wb_t, hid_t, hid_b, w_out, b_out, a0, hs, tmp, fu)
            for j in range(heads):
                g[j] = w_out[j] if hs[n_hidden, j] > zero else zero
            for layer in range(n_hidden - 1, -1, -1):
                _chain(g, hid_w[layer], g2, fu[P_HID_BACK])
                for j in range(heads):
                    g[j] = g2[j] if hs[layer, j] > zero else zero
            _chain(g, wb, g_a0, fu[P_WB_BACK])
            for q in range(g_a0.shape[0]):
                g_a0[q] = g_a0[q] if a0[q] > zero else zero
            g_r = _dot(g_a0, w_ir, fu[P_RADIUS]) * rscale
            _chain(g, wa, g_t, fu[P_WA_BACK])
            for layer in range(depth - 1, 0, -1):
                for j in range(width):
                    t[j] = g_t[j] if acts[layer, j] > zero else zero
                _chain(t, tr_w[layer - 1], g_t, fu[P_TR_BACK])
            for j in range(width):
                g_t[j] = g_t[j] if acts[0, j] > zero else zero
            _chain(g_t, w0, g_enc, fu[P_W0_BACK])
            # the encoding's chain rule, summed over its entries as the engine's tree_sum does
            denom = g_r if g_r > np.float32(1e-6) else np.float32(1e-6)
            for c in range(3):
                for j in range(n_j):
                    prod[j] = g_enc[3 + 3 * j + c] * d_sc[i, j, c]
                m = n_j
                while m % 2 == 0 and m > 1:
                    m //= 2
                    for j in range(m):
                        prod[j] = prod[j] + prod[j + m]
                s = prod[0]
                for j in range(1, m):
                    s = s + prod[j]
                out_g[i, c] = -(g_enc[c] + s) / denom
            if r <= clamp_lo or r >= clamp_hi:  # clamped to the range: the unit direction
                gx, gy, gz = out_g[i, 0], out_g[i, 1], out_g[i, 2]
                norm = np.sqrt((gx * gx + gy * gy) + gz * gz)
                if norm > zero:
                    out_g[i, 0], out_g[i, 1], out_g[i, 2] = gx / norm, gy / norm, gz / norm


@dataclass(frozen=True)
class Weights:
    """A net's parameters laid out for the kernel, float32 and contiguous, made once per scene."""

    w0t: np.ndarray
    b0: np.ndarray
    w0: np.ndarray
    tr_t: np.ndarray  # (k - 1, width, width): trunk layers 2..k, (in, out)
    tr_b: np.ndarray  # (k - 1, width)
    tr_w: np.ndarray  # (k - 1, width, width), (out, in)
    wa_t: np.ndarray
    ba: np.ndarray
    wa: np.ndarray
    wb_t: np.ndarray
    wb: np.ndarray
    hid_t: np.ndarray  # (L, in, out)
    hid_b: np.ndarray  # (L, out)
    hid_w: np.ndarray  # (L, out, in)
    w_ir: np.ndarray
    b_ir: np.ndarray
    w_out: np.ndarray
    b_out: np.float32
    rscale: np.float32
    #: (N_PRODUCTS,) bool: each product one FMA per term (True) or a rounded product then a rounded
    #: sum (False), as this machine's MKL sums it; all fused until :func:`machine_orders` says
    fused: np.ndarray = field(default_factory=lambda: np.ones(N_PRODUCTS, dtype=np.bool_))


def supports(net: object) -> bool:
    """Whether the kernel computes ``net`` (an engine's batch-invariant net): numba present, no
    skip connection among the trunk's k layers, and layers of one width after the first."""
    if not AVAILABLE:
        return False
    layers = getattr(net, "_trunk_layers", None)
    hidden = getattr(net, "_hidden", None)
    if layers is None or hidden is None or not layers:
        return False
    width, heads = layers[0][0].shape[1], net._wa.shape[0]
    return (all((i - 1) not in net._skips for i in range(1, len(layers)))
            and all(tuple(layer[0].shape) == (width, width) for layer in layers[1:])
            and all(tuple(h[0].shape) == (heads, heads) for h in hidden))


def weights_of(net: object) -> Weights:
    """The kernel's copy of an engine net's parameters (see :func:`supports`)."""
    def f(t) -> np.ndarray:  # noqa: ANN001
        return np.ascontiguousarray(t.detach().numpy(), dtype=np.float32)

    def stack(layers: list, i: int, shape: tuple[int, ...]) -> np.ndarray:  # noqa: ANN001
        return np.stack([f(layer[i]) for layer in layers]) if layers else np.zeros((0, *shape), np.float32)

    (w0t, w0, b0, _, _), *rest = net._trunk_layers
    first = net._first
    width, heads = w0t.shape[1], net._wa.shape[0]
    hidden = net._hidden
    hid_t, hid_w, hid_b = (stack(hidden, 0, (heads, heads)), stack(hidden, 1, (heads, heads)),
                           stack(hidden, 2, (heads,)))
    tr_t, tr_w, tr_b = stack(rest, 0, (width, width)), stack(rest, 1, (width, width)), stack(rest, 2, (width,))
    return Weights(w0t=f(w0t), b0=f(b0), w0=f(w0), tr_t=tr_t, tr_b=tr_b, tr_w=tr_w,
                   wa_t=f(first.wa_t), ba=f(first.bias), wa=f(first.wa),
                   wb_t=f(first.wb_t), wb=f(first.wb), hid_t=hid_t, hid_b=hid_b, hid_w=hid_w,
                   w_ir=f(net._w_ir), b_ir=f(net._b_ir), w_out=f(net._w_out),
                   b_out=np.float32(net._b_out.item()), rscale=np.float32(net._rscale.item()))


def bisection_distance_and_gradient(w: Weights, enc: np.ndarray, d_sc: np.ndarray, r_lo: float, r_hi: float,
                                    steps: int, need_grad: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """(r* (m,), its gradient (m, 3) or None) for the encodings ``enc`` (m, 63) and their
    derivatives ``d_sc`` (m, J, 3) of m in-box points, as
    :func:`nerfgrad.model.head.bisection_distance_and_gradient` computes them, bit for bit."""
    m = enc.shape[0]
    out_r = np.empty(m, np.float32)
    out_g = np.empty((m, 3), np.float32)
    last = (r_hi - r_lo) / 2 ** steps
    _rows(enc, d_sc, w.w0t, w.b0, w.w0, w.tr_t, w.tr_b, w.tr_w, w.wa_t, w.ba, w.wa, w.wb_t, w.wb, w.hid_t, w.hid_b, w.hid_w, w.w_ir,
          w.b_ir, w.w_out, w.b_out, w.rscale, np.float32(r_lo), np.float32(r_hi), steps,
          np.float32(r_lo + last), np.float32(r_hi - last), need_grad, w.fused, out_r, out_g)
    return out_r, (out_g if need_grad else None)


def product_shapes(w: Weights) -> list[tuple[int, int]]:
    """The (in, out) shape of each product as the torch path multiplies it, in P_* order (the
    1-wide layers there are (k, 2) products with a zero column)."""
    width, heads, l_ir, enc = w.w0t.shape[1], w.wa_t.shape[1], w.w_ir.shape[0], w.w0t.shape[0]
    return [(enc, width), (width, width), (width, heads), (l_ir, heads), (heads, heads), (heads, 2),
            (heads, heads), (heads, l_ir), (l_ir, 2), (heads, width), (width, width), (width, enc)]


def machine_orders(w: Weights, tile: int) -> Weights | None:
    """``w`` with ``fused`` set to how this machine's MKL sums each product: the torch path's
    fixed-shape product (torch.bmm of (t, tile, k) by (t, k, n)) on seeded values, against both
    chains; None where some product follows neither (the engine then keeps torch). The engine's
    whole-scene comparison still decides whether the kernel serves."""
    import torch

    rng = np.random.default_rng(0)
    fused = np.ones(N_PRODUCTS, dtype=np.bool_)
    known: dict[tuple[int, int], bool] = {}
    for i, (k, n) in enumerate(product_shapes(w)):
        if (k, n) not in known:
            x = rng.standard_normal((2 * tile, k)).astype(np.float32)
            m = rng.standard_normal((k, n)).astype(np.float32)
            want = torch.bmm(torch.from_numpy(x).view(2, tile, k), torch.from_numpy(m).expand(2, k, n)).reshape(-1, n)
            for mode in (True, False):
                got = np.empty((2 * tile, n), np.float32)
                _probe(x, m, mode, got)
                if np.array_equal(got, want.numpy()):
                    known[(k, n)] = mode
                    break
            else:
                return None
        fused[i] = known[(k, n)]
    return replace(w, fused=fused)


# --- the whole few-point answer, and the whole control tick, in one call ----------------------------
#
# Why: the kernel above takes the encoding from torch, and the engine around it (padding, the box
# test, the encoding, the copies) and the policy (rmp_step: some 80 torch ops on 3-vectors and 3x3
# metrics) and the guide (PathFollower.step: some 40 numpy ops) cost 10-15 times the kernel's own
# arithmetic for one robot. Here each of them is written out per row, so that one call answers a
# point (:func:`answer`) or a whole Plan-stream tick (:func:`tick`). The encoding's sine is libm's,
# not torch's vectorised one, and the policy is computed in float64 and rounded once, so these
# answers are not the torch path's bits: they lie within :data:`DISTANCE_BOUND` and
# :data:`GRADIENT_BOUND` of it (docs/decisions/0018-compiled-kernel-within-a-bound.md), which the
# engine checks on its own scene before it serves with them.

#: The most the kernel's distance may differ from the torch path's (world units), as a multiple of
#: the bisection's resolution (r_max - r_min) / 2^steps: a midpoint whose logit is within rounding
#: of 0 may be decided either way, which moves r* by at most about two of the last intervals.
DISTANCE_BOUND_QUANTA = 2.5
#: The most the kernel's gradient may differ from the torch path's, |g_k - g_t| / max(|g_t|, 1).
GRADIENT_BOUND = 1e-3
#: The RMP acceleration's bound, |a_k - a_t| <= ACCEL_BOUND_REL * kappa * |a_t| + ACCEL_BOUND_ABS
#: (units/s^2) for the same distance (d >= 0) and gradient, kappa the summed metric's condition
#: number: the torch path's own float32 rounding (the kernel computes in float64).
ACCEL_BOUND_REL, ACCEL_BOUND_ABS = 1e-4, 1e-5


def distance_bound(r_lo: float, r_hi: float, steps: int) -> float:
    """:data:`DISTANCE_BOUND_QUANTA` bisection quanta of this range, world units."""
    return DISTANCE_BOUND_QUANTA * (r_hi - r_lo) / 2 ** steps


#: RmpParams as the policy kernel reads it (:func:`rmp_vector`), in this order.
RMP_FIELDS = ("goal_alpha", "goal_beta", "goal_c", "goal_weight", "goal_weight_near", "goal_sigma",
              "obstacle_eta_rep", "obstacle_nu_rep", "obstacle_eta_damp", "obstacle_nu_damp", "obstacle_eps_damp",
              "obstacle_c", "obstacle_r")
MAX_REPULSION_EXPONENT = 40.0  # nerfgrad.motion.rmp's (not imported: this module needs no torch)


def rmp_vector(params: object) -> np.ndarray:
    """An RmpParams' policy numbers as float64 (len(RMP_FIELDS),): made once per parameter set
    (RmpParams is frozen), since a Plan stream asks for it every tick. Shared, so never written;
    left writeable all the same, because numba compiles a kernel again for a read-only array
    (the first tick of a stream would pay that compile)."""
    return _rmp_vector(params)


@functools.lru_cache(maxsize=1024)
def _rmp_vector(params: object) -> np.ndarray:
    return np.array([getattr(params, f) for f in RMP_FIELDS], dtype=np.float64)


#: The least goal weight the policy kernel takes: with d >= 0 the summed metric's condition number
#: kappa = 1 + w_r |s|^2 / w is then at most about 1 / MIN_GOAL_WEIGHT, where the torch path's own
#: float32 solve stays within the bound (its error grows with kappa; the kernel's float64 does not).
MIN_GOAL_WEIGHT = 1e-3


def rmp_supported(params: object) -> bool:
    """Whether :func:`rmp` answers for these parameters within its bound: both goal weights at
    least MIN_GOAL_WEIGHT (positive definite, well conditioned); otherwise rmp_step serves."""
    return min(params.goal_weight, params.goal_weight_near) >= MIN_GOAL_WEIGHT  # type: ignore[attr-defined]


if AVAILABLE:
    @_jit
    def _encode(x, freqs, enc, d_sc):  # noqa: ANN001
        """gamma(x) (3 + 6L,) and each entry's derivative by its own coordinate (2L, 3), float32,
        laid out as the engine's encoding and d_encoding (libm's sinf and cosf)."""
        for c in range(3):
            enc[c] = x[c]
        for l in range(freqs.shape[0]):
            f = freqs[l]
            for c in range(3):
                xf = x[c] * f  # a power of two: exact
                s, co = np.sin(xf), np.cos(xf)
                enc[3 + 6 * l + c] = s
                enc[6 + 6 * l + c] = co
                d_sc[2 * l, c] = co * f
                d_sc[2 * l + 1, c] = s * -f

    @_jit
    def _answer_rows(x, lo, hi, freqs, w0t, b0, w0, tr_t, tr_b, tr_w, wa_t, ba, wa, wb_t, wb, hid_t, hid_b, hid_w,  # noqa: ANN001
                     w_ir, b_ir, w_out, b_out, rscale, r_lo, r_hi, steps, clamp_lo, clamp_hi, need_grad, fu,
                     out_r, out_g):
        """The engine's bisection answer for world points x (m, 3) float32: inside the box the
        kernel with its own encoding; outside it r_lo and the unit gradient back into the box
        (the engine's _beyond_bounds, in float64 rounded once)."""
        n_j = 2 * freqs.shape[0]
        enc = np.empty((1, 3 + 3 * n_j), np.float32)
        d_sc = np.empty((1, n_j, 3), np.float32)
        r1 = np.empty(1, np.float32)
        g1 = np.empty((1, 3), np.float32)
        p = np.empty(3, np.float32)
        for i in range(x.shape[0]):
            e2 = 0.0
            for c in range(3):
                v = x[i, c]
                q = lo[c] if v < lo[c] else (hi[c] if v > hi[c] else v)
                p[c] = q
                e2 += np.float64(v - q) ** 2  # e = x - p in float32, as the engine's
            if e2 > 0.0:
                out_r[i] = r_lo
                n = np.sqrt(e2)
                for c in range(3):
                    out_g[i, c] = np.float32(-np.float64(x[i, c] - p[c]) / n)
                continue
            _encode(p, freqs, enc[0], d_sc[0])
            _rows(enc, d_sc, w0t, b0, w0, tr_t, tr_b, tr_w, wa_t, ba, wa, wb_t, wb, hid_t, hid_b, hid_w, w_ir, b_ir,
                  w_out, b_out, rscale, r_lo, r_hi, steps, clamp_lo, clamp_hi, need_grad, fu, r1, g1)
            # the box's faces, an obstacle seen from inside (the engine's _faces): the gap to the
            # nearest, in the order lo_x, hi_x, lo_y, ..., the first at a tie, clamped below at r_lo
            f = np.float32(np.inf)
            ax, sg = 0, np.float32(1.0)
            for c in range(3):
                a = np.float32(p[c] - lo[c])
                if a < f:
                    f, ax, sg = a, c, np.float32(1.0)
                b = np.float32(hi[c] - p[c])
                if b < f:
                    f, ax, sg = b, c, np.float32(-1.0)
            fd = f if f > r_lo else np.float32(r_lo)
            if fd < r1[0]:
                out_r[i] = fd
                for c in range(3):
                    out_g[i, c] = sg if c == ax else np.float32(0.0)
                continue
            out_r[i] = r1[0]
            for c in range(3):
                out_g[i, c] = g1[0, c]

    @_jit
    def _soft_h(z, c):  # noqa: ANN001
        """z + c softplus(-2 c z), as nerfgrad.motion.rmp.soft_h (float64)."""
        y = -2.0 * c * z
        return z + c * (y if y > 20.0 else np.log1p(np.exp(y)))

    @_jit
    def _rmp(x, v, goal, d, g, prm, out_a):  # noqa: ANN001
        """nerfgrad.motion.rmp.rmp_step for one robot and one obstacle term, in float64, rounded
        once into out_a (3,) float32. The summed metric w I + a s s^T (w > 0: rmp_supported) is
        solved exactly by Sherman-Morrison."""
        alpha, beta, gc, gw, gwn, gs = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
        eta_rep, nu_rep, eta_damp, nu_damp, eps_damp, oc, orad = prm[6], prm[7], prm[8], prm[9], prm[10], prm[11], prm[12]
        e0, e1, e2 = np.float64(goal[0]) - x[0], np.float64(goal[1]) - x[1], np.float64(goal[2]) - x[2]
        en2 = e0 * e0 + e1 * e1 + e2 * e2
        he = _soft_h(np.sqrt(en2), gc)
        fg0 = alpha * e0 / he - beta * v[0]
        fg1 = alpha * e1 / he - beta * v[1]
        fg2 = alpha * e2 / he - beta * v[2]
        w = gw + (gwn - gw) * np.exp(-en2 / (2.0 * gs * gs))
        gn = np.sqrt(np.float64(g[0]) ** 2 + np.float64(g[1]) ** 2 + np.float64(g[2]) ** 2)
        if gn > 1e-12:
            n0, n1, n2 = g[0] / gn, g[1] / gn, g[2] / gn
        else:
            n0, n1, n2 = 0.0, 0.0, 0.0
        dd = np.float64(d)
        ex = -dd / nu_rep
        a_rep = eta_rep * np.exp(ex if ex < MAX_REPULSION_EXPONENT else MAX_REPULSION_EXPONENT)
        a_damp = eta_damp / ((dd if dd > 0.0 else 0.0) / nu_damp + eps_damp)
        vn = v[0] * n0 + v[1] * n1 + v[2] * n2
        toward = -vn if vn < 0.0 else 0.0
        k = a_rep - a_damp * toward * vn
        fo0, fo1, fo2 = k * n0, k * n1, k * n2
        hf = _soft_h(np.sqrt(fo0 * fo0 + fo1 * fo1 + fo2 * fo2), oc)
        s0, s1, s2 = fo0 / hf, fo1 / hf, fo2 / hf
        wr = (1.0 - dd / orad) ** 2 if dd <= orad else 0.0
        # b = w f_goal + wr s (s . f_obs); x = (b - wr s (s . b) / (w + wr |s|^2)) / w
        sfo = s0 * fo0 + s1 * fo1 + s2 * fo2
        b0, b1, b2 = w * fg0 + wr * s0 * sfo, w * fg1 + wr * s1 * sfo, w * fg2 + wr * s2 * sfo
        q = wr * (s0 * b0 + s1 * b1 + s2 * b2) / (w + wr * (s0 * s0 + s1 * s1 + s2 * s2))
        out_a[0] = np.float32((b0 - q * s0) / w)
        out_a[1] = np.float32((b1 - q * s1) / w)
        out_a[2] = np.float32((b2 - q * s2) / w)

    @_jit
    def _follow(vertices, seg_len, arc, total, progress, lookahead, x, target):  # noqa: ANN001
        """PathFollower.step for one robot (its row's vertices (K, 3), seg_len (K-1,), arc (K,),
        total, progress (1,) updated in place), float64: writes target (3,), returns remaining."""
        K = vertices.shape[0]
        s_now = progress[0]
        far = s_now + 2.0 * lookahead
        best_off, best_s, has = np.inf, 0.0, False
        for k in range(K - 1):
            L, a0 = seg_len[k], arc[k]
            if not (a0 + L >= s_now - 1e-9 and a0 <= far):
                continue
            safe = L if L > 0.0 else 1.0
            u_lo = min(max((s_now - a0) / safe, 0.0), 1.0)
            u_hi = min(max((far - a0) / safe, 0.0), 1.0)
            dx = vertices[k + 1, 0] - vertices[k, 0]
            dy = vertices[k + 1, 1] - vertices[k, 1]
            dz = vertices[k + 1, 2] - vertices[k, 2]
            L2 = dx * dx + dy * dy + dz * dz
            u = ((x[0] - vertices[k, 0]) * dx + (x[1] - vertices[k, 1]) * dy + (x[2] - vertices[k, 2]) * dz) / L2 \
                if L2 > 0.0 else 0.0
            u = min(max(u, u_lo), u_hi)
            ox = x[0] - (vertices[k, 0] + u * dx)
            oy = x[1] - (vertices[k, 1] + u * dy)
            oz = x[2] - (vertices[k, 2] + u * dz)
            off = np.sqrt(ox * ox + oy * oy + oz * oz)
            if off < best_off:  # the first of equal offsets, as argmin
                best_off, best_s, has = off, a0 + u * L, True
        s_new = max(s_now, best_s) if has else s_now
        progress[0] = s_new
        s = min(s_new + lookahead, total)
        k = 0
        for j in range(K):
            if arc[j] <= s:
                k = j
        k = min(max(k, 0), K - 2)
        L = seg_len[k]
        u = min(max((s - arc[k]) / L, 0.0), 1.0) if L > 0.0 else 0.0
        for c in range(3):
            target[c] = vertices[k, c] + u * (vertices[k + 1, c] - vertices[k, c])
        if has:
            return (total - s_new) + best_off
        tx, ty, tz = x[0] - target[0], x[1] - target[1], x[2] - target[2]
        return (total - s_new) + np.sqrt(tx * tx + ty * ty + tz * tz)

    @_jit
    def _tick(position, velocity, goal, guided, vertices, seg_len, arc, total, progress, lookahead, rmp_prm,  # noqa: ANN001
              lo, hi, freqs, w0t, b0, w0, tr_t, tr_b, tr_w, wa_t, ba, wa, wb_t, wb, hid_t, hid_b, hid_w,
              w_ir, b_ir, w_out, b_out, rscale, r_lo, r_hi, steps, clamp_lo, clamp_hi, fu,
              out_target, out_a, out_r, out_g):
        """One Plan-stream tick: the guide's target (float64), the distance and gradient at the
        position (float32) and the RMP acceleration toward the target (float32)."""
        if guided:
            _follow(vertices, seg_len, arc, total, progress, lookahead, position, out_target)
        else:
            for c in range(3):
                out_target[c] = goal[c]
        x = np.empty((1, 3), np.float32)
        v = np.empty(3, np.float32)
        t = np.empty(3, np.float32)
        for c in range(3):
            x[0, c] = np.float32(position[c])
            v[c] = np.float32(velocity[c])
            t[c] = np.float32(out_target[c])
        _answer_rows(x, lo, hi, freqs, w0t, b0, w0, tr_t, tr_b, tr_w, wa_t, ba, wa, wb_t, wb, hid_t, hid_b, hid_w,
                     w_ir, b_ir, w_out, b_out, rscale, r_lo, r_hi, steps, clamp_lo, clamp_hi, True, fu, out_r, out_g)
        _rmp(x[0], v, t, out_r[0], out_g[0], rmp_prm, out_a)


@dataclass(frozen=True)
class Scope:
    """What the few-point answer needs besides the weights: the box, the encoding's frequencies,
    the bisection range and steps (one per engine)."""

    lo: np.ndarray  # (3,) float32
    hi: np.ndarray
    freqs: np.ndarray  # (L,) float32
    r_lo: float
    r_hi: float
    steps: int

    def clamps(self) -> tuple[np.float32, np.float32]:
        last = (self.r_hi - self.r_lo) / 2 ** self.steps
        return np.float32(self.r_lo + last), np.float32(self.r_hi - last)


def _net_args(w: Weights, s: Scope) -> tuple:
    c_lo, c_hi = s.clamps()
    return (w.w0t, w.b0, w.w0, w.tr_t, w.tr_b, w.tr_w, w.wa_t, w.ba, w.wa, w.wb_t, w.wb, w.hid_t, w.hid_b, w.hid_w,
            w.w_ir, w.b_ir, w.w_out, w.b_out, w.rscale, np.float32(s.r_lo), np.float32(s.r_hi), s.steps, c_lo, c_hi)


def answer(w: Weights, s: Scope, x: np.ndarray, need_grad: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """(distance (m,), gradient (m, 3) or None) float32 at world points x (m, 3): the engine's
    bisection answer, in and out of the box, within the bounds above of its torch path."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    m = x.shape[0]
    out_r = np.empty(m, np.float32)
    out_g = np.empty((m, 3), np.float32)
    _answer_rows(x, s.lo, s.hi, s.freqs, *_net_args(w, s), need_grad, w.fused, out_r, out_g)
    return out_r, (out_g if need_grad else None)


if AVAILABLE:
    @_jit
    def _rmp_rows(x, v, goal, d, g, prm, out):  # noqa: ANN001
        for i in range(x.shape[0]):
            _rmp(x[i], v[i], goal[i], d[i], g[i], prm, out[i])


def rmp(x: np.ndarray, v: np.ndarray, goal: np.ndarray, d: np.ndarray, g: np.ndarray, prm: np.ndarray) -> np.ndarray:
    """rmp_step's acceleration (B, 3) float32 for B robots with one obstacle term each (float32
    inputs; ``prm`` from :func:`rmp_vector` of parameters that :func:`rmp_supported` accepts),
    within ACCEL_BOUND_REL |a| + ACCEL_BOUND_ABS of rmp_step's."""
    def f32(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=np.float32)

    out = np.empty((x.shape[0], 3), np.float32)
    _rmp_rows(f32(x), f32(v), f32(goal), f32(d), f32(g), prm, out)
    return out


_NO_PATH = (np.zeros((2, 3)), np.zeros(1), np.zeros(2), np.zeros(1))


def tick(w: Weights, s: Scope, position: np.ndarray, velocity: np.ndarray, goal: np.ndarray,
         follower: object | None, prm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.float32, np.ndarray]:
    """One Plan-stream tick in one compiled call: (target (3,) float64, acceleration (3,),
    distance, gradient (3,) float32). ``follower``: a one-robot PathFollower (its progress
    advances, as its ``step`` does), or None to pull at ``goal``."""
    target = np.empty(3)
    out_a = np.empty(3, np.float32)
    out_r = np.empty(1, np.float32)
    out_g = np.empty((1, 3), np.float32)
    if follower is not None:
        f = follower
        path = (f.vertices[0], f.seg_len[0], f.arc[0], f.total[0:1], f.progress[0:1], float(f.lookahead))  # type: ignore[attr-defined]
    else:
        path = (*_NO_PATH, np.zeros(1), 1.0)
    verts, seg, arc, total, progress, look = path
    _tick(position, velocity, goal, follower is not None, verts, seg, arc, total[0], progress, look, prm,
          s.lo, s.hi, s.freqs, *_net_args(w, s), w.fused, target, out_a, out_r, out_g)
    return target, out_a, out_r[0], out_g[0]
