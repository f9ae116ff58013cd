"""The served distance and its gradient for a few points, as one compiled per-row kernel (numba).

Why: a control tick asks about one point, or one per robot. The torch path
(:func:`nerfgrad.model.head.bisection_distance_and_gradient` on the engine's batch-invariant net)
then costs its dispatched ops, not its arithmetic: some 60 torch calls of 2-10 us each, against
about 50,000 multiply-adds. Here the trunk, the 16 bisection steps, the head at r* and the
hand-written backward pass run in one call per point, with no allocation per step.

The same bits as the torch path, for any batch size (tests/test_compiled.py): every product of
the torch path is an MKL fixed-shape tile product, which sums each output in order with one fused
multiply-add per term (from zero, then adds the bias with one rounding); this kernel does exactly
that, with the hardware FMA (``llvm.fma.f32``, never contracted or reordered: no fastmath). The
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

from dataclasses import dataclass

import numpy as np

try:  # numba is a dependency; without it (an unusual install) the engine keeps its torch path
    from llvmlite import ir
    from numba import njit, types
    from numba.core import cgutils
    from numba.extending import intrinsic
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit = None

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
    def _chain(x, w, out):  # noqa: ANN001
        """out = x @ w, each output an in-order FMA chain from zero (x (k,), w (k, n)). A layer's
        input gradient is the same product with its (out, in) weight: g @ W."""
        n = w.shape[1]
        for j in range(n):
            out[j] = np.float32(0.0)
        for p in range(x.shape[0]):
            a = x[p]
            for j in range(n):
                out[j] = _fma(a, w[p, j], out[j])

    @_jit
    def _head(ft, r, rscale, w_ir, b_ir, wb_t, hid_t, hid_b, w_out, b_out, a0, hs, tmp):  # noqa: ANN001
        """lambda(x, r) from the feature term ft; keeps l_ir's output (a0) and the hidden outputs (hs)."""
        zero = np.float32(0.0)
        rs = r * rscale
        for q in range(a0.shape[0]):
            v = rs * w_ir[q] + b_ir[q]  # two roundings, as torch's and numpy's product then sum
            a0[q] = v if v > zero else zero
        _chain(a0, wb_t, tmp)
        for j in range(tmp.shape[0]):
            v = tmp[j] + ft[j]
            hs[0, j] = v if v > zero else zero
        for layer in range(hid_t.shape[0]):
            _chain(hs[layer], hid_t[layer], tmp)
            for j in range(tmp.shape[0]):
                v = tmp[j] + hid_b[layer, j]
                hs[layer + 1, j] = v if v > zero else zero
        lam = zero
        last = hs[hid_t.shape[0]]
        for j in range(last.shape[0]):
            lam = _fma(last[j], w_out[j], lam)
        return lam + b_out

    @_jit
    def _rows(enc, d_sc, w0t, b0, w0, tr_t, tr_b, tr_w, wa_t, ba, wa, wb_t, wb, hid_t, hid_b, hid_w, w_ir, b_ir,  # noqa: ANN001
              w_out, b_out, rscale, r_lo, r_hi, steps, clamp_lo, clamp_hi, need_grad, out_r, out_g):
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
            _chain(enc[i], w0t, t)
            for j in range(width):
                v = t[j] + b0[j]
                acts[0, j] = v if v > zero else zero
            for layer in range(1, depth):
                _chain(acts[layer - 1], tr_t[layer - 1], t)
                for j in range(width):
                    v = t[j] + tr_b[layer - 1, j]
                    acts[layer, j] = v if v > zero else zero
            _chain(acts[depth - 1], wa_t, ft)
            for j in range(heads):
                ft[j] = ft[j] + ba[j]
            # bisection on r: lambda >= 0 at the midpoint -> the obstacle is within it
            lo, hi = r_lo, r_hi
            for _ in range(steps):
                mid = half * (lo + hi)
                if _head(ft, mid, rscale, w_ir, b_ir, wb_t, hid_t, hid_b, w_out, b_out, a0, hs, tmp) >= zero:
                    hi = mid
                else:
                    lo = mid
            r = half * (lo + hi)
            out_r[i] = r
            if not need_grad:
                continue
            # dlambda/dx and dlambda/dr at r*, backwards through the ReLU network
            _head(ft, r, rscale, w_ir, b_ir, wb_t, hid_t, hid_b, w_out, b_out, a0, hs, tmp)
            for j in range(heads):
                g[j] = w_out[j] if hs[n_hidden, j] > zero else zero
            for layer in range(n_hidden - 1, -1, -1):
                _chain(g, hid_w[layer], g2)
                for j in range(heads):
                    g[j] = g2[j] if hs[layer, j] > zero else zero
            _chain(g, wb, g_a0)
            g_r = zero
            for q in range(g_a0.shape[0]):
                v = g_a0[q] if a0[q] > zero else zero
                g_r = _fma(v, w_ir[q], g_r)
            g_r = g_r * rscale
            _chain(g, wa, g_t)
            for layer in range(depth - 1, 0, -1):
                for j in range(width):
                    t[j] = g_t[j] if acts[layer, j] > zero else zero
                _chain(t, tr_w[layer - 1], g_t)
            for j in range(width):
                g_t[j] = g_t[j] if acts[0, j] > zero else zero
            _chain(g_t, w0, g_enc)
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
          np.float32(r_lo + last), np.float32(r_hi - last), need_grad, out_r, out_g)
    return out_r, (out_g if need_grad else None)
