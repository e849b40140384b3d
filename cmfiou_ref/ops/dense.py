"""Dense layers: linear, 1x1 conv, Conv2d, ConvTranspose2d, zero padding, ReLU, dropout, pooling, concat.

Math (torch semantics; every op has a hand-written backward):
    linear:            out[..., o] = sum_i x[..., i] * weight[o, i] + bias[o]
    conv1x1:           out[b, o, *s] = sum_i weight[o, i] * x[b, i, *s] + bias[o]
    conv2d:            out[b, o, y, x] = bias[o] + sum_{i, ky, kx} weight[o, i, ky, kx]
                                         * xin[b, i, y*sh - ph + ky*dh, x*sw - pw + kx*dw]   (0 outside)
    conv_transpose2d:  out[b, o, y*sh - ph + ky*dh, x*sw - pw + kx*dw] += x[b, i, y, x] * weight[i, o, ky, kx]
                       (+ bias[o]); the adjoint of conv2d with the same geometry
    zero_pad2d:        out = x with (top, bottom, left, right) zero rows / columns added
    relu:              out = max(x, 0)
    dropout:           out = x * keep / (1 - p), keep ~ Bernoulli(1 - p) from a Generator (inverted dropout)
    max_pool / mean_pool: max / mean over one axis
    concat:            torch.cat along an axis; the backward splits dout into the pieces

Mirrors torch.nn.Linear, Conv1d/Conv2d (kernel 1), Conv2d, ConvTranspose2d, ZeroPad2d, ReLU, Dropout,
torch.max(dim) / torch.mean(dim) and torch.cat as upstream's BaseBEVBackbone, AnchorHeadSingle and RoI
head MLPs use them. Weight layouts are torch's, so upstream state_dict tensors load as they are:
linear (Co, Ci); conv1x1 (Co, Ci) or (Co, Ci, 1[, 1]); Conv2d (Co, Ci, kh, kw); ConvTranspose2d
(Ci, Co, kh, kw).

Shape letters: B batch, Ci/Co channels, H/W input height and width, Ho/Wo output, K = kh*kw*Ci (the
patch length), S the pooled axis.

Implementation: Conv2d copies the image to channels-last (H, W, Ci) and, tile by tile (a few output
rows, TILE_ELEMENTS), gathers the patches into a (positions, K) block (`_im2row`, serial numba) that one
BLAS GEMM multiplies by the (K, Co) weight matrix while the block is still in cache. The backward uses
the same blocks: dweight += rows^T dout, d(rows) = dout weight, scattered back by `_row2im` (the
adjoint, serial, fixed order). ConvTranspose2d is the adjoint: GEMM into patch rows, then `_row2im`;
its backward gathers with `_im2row`. 1x1 stride-1 unpadded convolutions (both kinds) are `conv1x1`,
one channels-first GEMM. `_conv_forward_naive` is the direct loop (both kinds) the tests compare
with. The kernels are serial on purpose: with numpy's multi-threaded BLAS between them, a numba
parallel region per tile made the two thread pools wait on each other (10x slower on 2 cores).

Edge rules:
    - Zero-size inputs (B = 0, channels 0; for linear / pooling / relu / concat any empty axis) give
      zero-size outputs and gradients. A conv whose output would have a non-positive size (an empty
      image without padding, say) raises ValueError naming `x`.
    - conv_transpose2d: output_padding must be < stride (torch also allows stride <= output_padding <
      dilation; refused here with a ValueError naming `output_padding`).
    - NaN / inf inputs raise ValueError naming the argument (every wrapper validates).
    - relu: the derivative at exactly 0 is 0 (dx = dout where x > 0, else 0), as torch.
    - max_pool: the gradient goes to the arg-max; on ties to the LOWEST index along the axis (torch's
      CPU max(dim) also returns the first index). Pooling over an axis of size 0 raises ValueError.
    - mean_pool over an axis of size 0 raises ValueError (torch gives NaN).
    - dropout: p in [0, 1]; p = 1 zeroes everything (no division); training=False or p = 0 is the
      identity. The mask is `rng.random(x.shape) >= p` (float64 draws), so it does not reproduce
      torch's random stream, only its distribution and scaling.
    - Determinism: no parallel numba loop here; tiles depend on the geometry only and are summed in a
      fixed order; OpenBLAS splits a GEMM over its output, never its reduction, so results do not
      depend on NUMBA_NUM_THREADS (tests compare 1 and 2 threads bit for bit).
"""

from __future__ import annotations

import functools
import threading
from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from .._jit import njit
from ..checks import InputError, check_float, check_generator, check_scalar, same_float_dtype
from .batchnorm import update_running


# ---------------------------------------------------------------------------------------------------
# linear and 1x1 convolution (GEMM in BLAS; a naive twin for the tests)


@njit
def _linear_forward_naive(out, x, weight, bias, has_bias):
    # out: (N, Co), x: (N, Ci), weight: (Co, Ci), bias: (Co,) (ignored unless has_bias)
    N, Ci = x.shape
    Co = weight.shape[0]
    for n in range(N):
        for o in range(Co):
            acc = bias[o] if has_bias else 0.0
            for i in range(Ci):
                acc += x[n, i] * weight[o, i]
            out[n, o] = acc


class LinearCache(NamedTuple):
    x: np.ndarray  # (N, Ci), the input flattened over its leading axes
    weight: np.ndarray  # (Co, Ci)
    lead_shape: tuple  # the leading axes of x
    has_bias: bool


def linear(x: np.ndarray, weight: np.ndarray, bias: Optional[np.ndarray] = None):
    """torch.nn.functional.linear: out = x @ weight.T + bias.

    Args:
        x: (..., Ci) float32/float64.
        weight: (Co, Ci), x's dtype.
        bias: (Co,) or None.

    Returns:
        out (..., Co) and the cache for `linear_backward`.
    """
    x = check_float("x", x)
    if x.ndim < 1:
        raise InputError(f"x: expected shape (..., Ci), got {tuple(x.shape)}")
    weight = check_float("weight", weight, shape=(None, x.shape[-1]), dtype=x.dtype)
    if bias is not None:
        bias = check_float("bias", bias, shape=(weight.shape[0],), dtype=x.dtype)
    lead = x.shape[:-1]
    x2 = x.reshape(int(np.prod(lead, dtype=np.int64)), x.shape[-1])  # explicit sizes: zero-size safe
    out = x2 @ weight.T
    if bias is not None:
        out += bias
    return out.reshape(lead + (weight.shape[0],)), LinearCache(x2, weight, lead, bias is not None)


def linear_backward(dout: np.ndarray, cache: LinearCache):
    """(dx (..., Ci), dweight (Co, Ci), dbias (Co,) or None) for dout (..., Co)."""
    co, ci = cache.weight.shape
    dout = check_float("dout", dout, shape=cache.lead_shape + (co,), dtype=cache.weight.dtype)
    d2 = dout.reshape(cache.x.shape[0], co)
    # forward: out[n, o] = sum_i x[n, i] * weight[o, i] + bias[o]
    dx = (d2 @ cache.weight).reshape(cache.lead_shape + (ci,))
    # (Ci, N) @ (N, Co), transposed: the long reduction over rows with the wider side as the GEMM's M
    # (OpenBLAS ran d2.T @ x, M = Co = 12, N = 3e5 rows, 8x slower on an AVX2 machine; as conv1x1_backward)
    dweight = np.ascontiguousarray((cache.x.T @ d2).T)
    dbias = d2.sum(axis=0) if cache.has_bias else None
    return dx, dweight, dbias


class Conv1x1Cache(NamedTuple):
    x: np.ndarray  # (B, Ci, P), spatial axes flattened
    weight: np.ndarray  # (Co, Ci)
    weight_shape: tuple
    spatial: tuple
    has_bias: bool


def conv1x1(x: np.ndarray, weight: np.ndarray, bias: Optional[np.ndarray] = None):
    """A kernel-1 convolution over channels-first point or grid features (torch Conv1d / Conv2d, k = 1).

    Args:
        x: (B, Ci, *spatial) float32/float64, e.g. (B, Ci, N) or (B, Ci, H, W).
        weight: (Co, Ci), (Co, Ci, 1) or (Co, Ci, 1, 1) (torch's layouts), x's dtype.
        bias: (Co,) or None.

    Returns:
        out (B, Co, *spatial) and the cache for `conv1x1_backward`.
    """
    x = check_float("x", x)
    if x.ndim < 2:
        raise InputError(f"x: expected shape (B, Ci, ...), got {tuple(x.shape)}")
    weight = check_float("weight", weight, dtype=x.dtype)
    if weight.ndim < 2 or weight.shape[1] != x.shape[1] or any(s != 1 for s in weight.shape[2:]):
        raise InputError(f"weight: expected shape (Co, {x.shape[1]}[, 1, 1]), got {tuple(weight.shape)}")
    w2 = weight.reshape(weight.shape[0], weight.shape[1])
    if bias is not None:
        bias = check_float("bias", bias, shape=(w2.shape[0],), dtype=x.dtype)
    B, Ci = x.shape[:2]
    spatial = x.shape[2:]
    x3 = x.reshape(B, Ci, int(np.prod(spatial, dtype=np.int64)))  # explicit sizes: zero-size safe
    out = np.matmul(w2, x3)  # (B, Co, P)
    if bias is not None:
        out += bias[None, :, None]
    return out.reshape((B, w2.shape[0]) + spatial), Conv1x1Cache(x3, w2, weight.shape, spatial, bias is not None)


def conv1x1_backward(dout: np.ndarray, cache: Conv1x1Cache):
    """(dx (B, Ci, *spatial), dweight (weight's shape), dbias or None) for dout (B, Co, *spatial)."""
    B, Ci, P = cache.x.shape
    Co = cache.weight.shape[0]
    dout = check_float("dout", dout, shape=(B, Co) + cache.spatial, dtype=cache.weight.dtype)
    d3 = dout.reshape(B, Co, P)
    # forward: out[b, o, p] = sum_i weight[o, i] * x[b, i, p] + bias[o]
    dx = np.matmul(cache.weight.T, d3).reshape((B, Ci) + cache.spatial)
    dweight_t = np.zeros((Ci, Co), dtype=cache.weight.dtype)
    for b in range(B):  # batch order fixed: deterministic
        # (Ci, P) @ (P, Co): the long reduction with the wider side as the GEMM's M (OpenBLAS's 2-thread
        # split of a (Co = 72, P = 35200) @ (P, 256) product ran 30x slower under load than this orientation)
        dweight_t += cache.x[b] @ d3[b].T
    dweight = np.ascontiguousarray(dweight_t.T)
    dbias = d3.sum(axis=(0, 2)) if cache.has_bias else None
    return dx, dweight.reshape(cache.weight_shape), dbias


# ---------------------------------------------------------------------------------------------------
# ReLU


@njit
def _relu_forward(out, x):
    # out: (T,), x: (T,)  (flattened)
    for t in range(x.shape[0]):
        out[t] = x[t] if x[t] > 0 else 0.0


@njit
def _relu_backward(dx, dout, out):
    # dx: (T,) zeroed, dout: (T,), out: (T,) the forward output
    for t in range(dout.shape[0]):
        # forward: out[t] = x[t] if x[t] > 0 else 0   (x > 0 exactly when out > 0; derivative 0 at 0)
        if out[t] > 0:
            dx[t] += dout[t]


class ReluCache(NamedTuple):
    out: np.ndarray  # the forward output, any shape


def relu(x: np.ndarray):
    """max(x, 0) for any shape; the derivative at exactly 0 is 0 (torch)."""
    x = check_float("x", x)
    out = np.empty(x.shape, dtype=x.dtype)
    _relu_forward(out.reshape(-1), np.ascontiguousarray(x).reshape(-1))
    return out, ReluCache(out)


def relu_backward(dout: np.ndarray, cache: ReluCache) -> np.ndarray:
    """dx (same shape) for dout."""
    dout = check_float("dout", dout, shape=cache.out.shape, dtype=cache.out.dtype)
    dx = np.zeros(dout.shape, dtype=dout.dtype)
    _relu_backward(dx.reshape(-1), np.ascontiguousarray(dout).reshape(-1), cache.out.reshape(-1))
    return dx


# ---------------------------------------------------------------------------------------------------
# max / mean pooling over one axis


@njit
def _max_pool_forward(out, arg, x):
    # out: (A, D), arg: (A, D) int64, x: (A, S, D)  (axis moved to the middle by a reshape)
    A, S, D = x.shape
    for a in range(A):
        for d in range(D):
            best = x[a, 0, d]
            k = 0
            for s in range(1, S):
                if x[a, s, d] > best:  # strict: ties keep the lowest index
                    best = x[a, s, d]
                    k = s
            out[a, d] = best
            arg[a, d] = k


@njit
def _max_pool_backward(dx, dout, arg):
    # dx: (A, S, D) zeroed, dout: (A, D), arg: (A, D)
    A, D = dout.shape
    for a in range(A):
        for d in range(D):
            # forward: out[a, d] = x[a, arg[a, d], d]
            dx[a, arg[a, d], d] += dout[a, d]


@njit
def _mean_pool_forward(out, x):
    # out: (A, D), x: (A, S, D)
    A, S, D = x.shape
    for a in range(A):
        for d in range(D):
            acc = x[a, 0, d]  # S >= 1 (checked); accumulates in x's dtype
            for s in range(1, S):
                acc += x[a, s, d]
            out[a, d] = acc / S


@njit
def _mean_pool_backward(dx, dout):
    # dx: (A, S, D) zeroed, dout: (A, D)
    A, S, D = dx.shape
    for a in range(A):
        for s in range(S):
            for d in range(D):
                # forward: out[a, d] = sum_s x[a, s, d] / S
                dx[a, s, d] += dout[a, d] / S


class PoolCache(NamedTuple):
    shape: tuple  # x's shape
    axis: int
    arg: Optional[np.ndarray]  # (A, D) int64 arg-max (max pooling only)
    dtype: np.dtype


def _pool_view(x, axis, name="x"):
    x = check_float(name, x)
    if x.ndim == 0:
        raise InputError(f"{name}: expected at least one axis, got a scalar")
    axis = check_scalar("axis", axis, low=-x.ndim, high=x.ndim - 1, integer=True) % x.ndim
    if x.shape[axis] == 0:
        raise InputError(f"{name}: cannot pool over axis {axis} of size 0 (shape {tuple(x.shape)})")
    A = int(np.prod(x.shape[:axis], dtype=np.int64))
    D = int(np.prod(x.shape[axis + 1:], dtype=np.int64))
    return np.ascontiguousarray(x).reshape(A, x.shape[axis], D), axis


def max_pool(x: np.ndarray, axis: int):
    """Max over `axis` (torch.max(x, dim)[0]); ties route the gradient to the lowest index.

    Returns:
        out (x's shape without `axis`) and the cache for `max_pool_backward`.
    """
    x3, axis = _pool_view(x, axis)
    out_shape = x.shape[:axis] + x.shape[axis + 1:]
    out = np.empty((x3.shape[0], x3.shape[2]), dtype=x.dtype)
    arg = np.empty((x3.shape[0], x3.shape[2]), dtype=np.int64)
    _max_pool_forward(out, arg, x3)
    return out.reshape(out_shape), PoolCache(x.shape, axis, arg, x.dtype)


def max_pool_backward(dout: np.ndarray, cache: PoolCache) -> np.ndarray:
    """dx (x's shape): dout routed to the arg-max of each pooled line."""
    out_shape = cache.shape[:cache.axis] + cache.shape[cache.axis + 1:]
    dout = check_float("dout", dout, shape=out_shape, dtype=cache.dtype)
    A, D = cache.arg.shape
    dx = np.zeros((A, cache.shape[cache.axis], D), dtype=cache.dtype)
    _max_pool_backward(dx, np.ascontiguousarray(dout).reshape(A, D), cache.arg)
    return dx.reshape(cache.shape)


def mean_pool(x: np.ndarray, axis: int):
    """Mean over `axis` (torch.mean(x, dim)); summed serially in index order."""
    x3, axis = _pool_view(x, axis)
    out = np.empty((x3.shape[0], x3.shape[2]), dtype=x.dtype)
    _mean_pool_forward(out, x3)
    return out.reshape(x.shape[:axis] + x.shape[axis + 1:]), PoolCache(x.shape, axis, None, x.dtype)


def mean_pool_backward(dout: np.ndarray, cache: PoolCache) -> np.ndarray:
    """dx (x's shape) = dout / S broadcast along the pooled axis."""
    out_shape = cache.shape[:cache.axis] + cache.shape[cache.axis + 1:]
    dout = check_float("dout", dout, shape=out_shape, dtype=cache.dtype)
    A = int(np.prod(cache.shape[:cache.axis], dtype=np.int64))
    D = int(np.prod(cache.shape[cache.axis + 1:], dtype=np.int64))
    dx = np.zeros((A, cache.shape[cache.axis], D), dtype=cache.dtype)
    _mean_pool_backward(dx, np.ascontiguousarray(dout).reshape(A, D))
    return dx.reshape(cache.shape)


# ---------------------------------------------------------------------------------------------------
# Conv2d / ConvTranspose2d: im2row on channels-last images + GEMM, row2im


@njit
def _im2row(rows, xh, oy0, oy1, kh, kw, sh, sw, ph, pw, dh, dw):
    # rows: ((oy1-oy0)*Wo, kh*kw*Ci), xh: (H, W, Ci) channels-last; output rows oy0..oy1-1 only.
    # Row q = (oy - oy0)*Wo + ox holds the patch in (ky, kx, ci) order; zero outside the image.
    # Serial on purpose: a parallel region between two multi-threaded BLAS calls makes the two thread
    # pools wait on each other (measured 10x slower on 2 cores); the copy is cheap next to the GEMM.
    H, W, Ci = xh.shape
    Wo = (W + 2 * pw - dw * (kw - 1) - 1) // sw + 1
    for oy in range(oy0, oy1):
        for ox in range(Wo):
            q = (oy - oy0) * Wo + ox
            for ky in range(kh):
                iy = oy * sh - ph + ky * dh
                for kx in range(kw):
                    ix = ox * sw - pw + kx * dw
                    r0 = (ky * kw + kx) * Ci
                    if iy >= 0 and iy < H and ix >= 0 and ix < W:
                        for c in range(Ci):
                            rows[q, r0 + c] = xh[iy, ix, c]
                    else:
                        for c in range(Ci):
                            rows[q, r0 + c] = 0


@njit
def _row2im(xh, rows, oy0, oy1, kh, kw, sh, sw, ph, pw, dh, dw):
    # xh: (H, W, Ci) accumulated into (+=), rows: ((oy1-oy0)*Wo, kh*kw*Ci); the adjoint of _im2row.
    # Serial, positions and taps in a fixed order: deterministic.
    H, W, Ci = xh.shape
    Wo = (W + 2 * pw - dw * (kw - 1) - 1) // sw + 1
    for oy in range(oy0, oy1):
        for ox in range(Wo):
            q = (oy - oy0) * Wo + ox
            for ky in range(kh):
                iy = oy * sh - ph + ky * dh
                if iy < 0 or iy >= H:
                    continue
                for kx in range(kw):
                    ix = ox * sw - pw + kx * dw
                    if ix >= 0 and ix < W:
                        r0 = (ky * kw + kx) * Ci
                        for c in range(Ci):
                            # forward (im2row): rows[q, (ky*kw + kx)*Ci + c] = xh[iy, ix, c]
                            xh[iy, ix, c] += rows[q, r0 + c]


@njit
def _conv_forward_naive(out, x, weight, transposed, sh, sw, ph, pw, dh, dw):
    # Direct loops over (small position, tap) pairs (the test twin of both convolutions), out zeroed:
    #   conv2d (transposed False):  out (B, Co, Ho, Wo) small, x (B, Ci, H, W) big, weight (Co, Ci, kh, kw)
    #   conv_transpose2d (True):     out (B, Co, Ho, Wo) big, x (B, Ci, H, W) small, weight (Ci, Co, kh, kw)
    B, Ci = x.shape[0], x.shape[1]
    Co, kh, kw = out.shape[1], weight.shape[2], weight.shape[3]
    sm = x if transposed else out
    big = out if transposed else x
    Hs, Ws, Hb, Wb = sm.shape[2], sm.shape[3], big.shape[2], big.shape[3]
    for b in range(B):
        for o in range(Co):
            for i in range(Ci):
                for y in range(Hs):
                    for xx in range(Ws):
                        for ky in range(kh):
                            Y = y * sh - ph + ky * dh
                            if Y < 0 or Y >= Hb:
                                continue
                            for kx in range(kw):
                                X = xx * sw - pw + kx * dw
                                if X < 0 or X >= Wb:
                                    continue
                                if transposed:
                                    out[b, o, Y, X] += x[b, i, y, xx] * weight[i, o, ky, kx]
                                else:
                                    out[b, o, y, xx] += weight[o, i, ky, kx] * x[b, i, Y, X]


def _pair(name, v, low):
    if np.isscalar(v):
        v = (v, v)
    if not isinstance(v, (tuple, list)) or len(v) != 2:
        raise InputError(f"{name}: expected an int or a pair of ints, got {v!r}")
    return tuple(check_scalar(name, e, low=low, integer=True) for e in v)


class ConvGeometry(NamedTuple):
    kh: int
    kw: int
    sh: int
    sw: int
    ph: int
    pw: int
    dh: int
    dw: int

    def out_size(self, h, w):
        """Conv2d output size for an (h, w) input."""
        return ((h + 2 * self.ph - self.dh * (self.kh - 1) - 1) // self.sh + 1,
                (w + 2 * self.pw - self.dw * (self.kw - 1) - 1) // self.sw + 1)

    def args(self):
        return (self.kh, self.kw, self.sh, self.sw, self.ph, self.pw, self.dh, self.dw)

    @property
    def plain_1x1(self):
        return self.kh == 1 and self.kw == 1 and self.sh == 1 and self.sw == 1 and self.ph == 0 and self.pw == 0


def _geometry(kh, kw, stride, padding, dilation):
    sh, sw = _pair("stride", stride, 1)
    ph, pw = _pair("padding", padding, 0)
    dh, dw = _pair("dilation", dilation, 1)
    return ConvGeometry(kh, kw, sh, sw, ph, pw, dh, dw)


TILE_ELEMENTS = 1 << 20
"""Size bound of one im2row tile (positions x K; 4 MiB in float32): the tile is written and read by
its GEMM while it is still in cache. Tiles depend on the geometry only (never on the machine or the
thread count), so the summation order, and the bits, are fixed."""

_SCRATCH = threading.local()


def _scratch(slot: str, n: int, dtype) -> np.ndarray:
    """A reused per-thread 1-D work buffer of at least n entries, used only inside one op call."""
    key = f"{slot}_{np.dtype(dtype).name}"
    buf = getattr(_SCRATCH, key, None)
    if buf is None or buf.size < n:
        buf = np.empty(n, dtype=dtype)
        setattr(_SCRATCH, key, buf)
    return buf[:n]


def _tile_rows(k, ho, wo):
    """Output rows per tile: balanced tiles of at most TILE_ELEMENTS / k positions (at least one row)."""
    if ho <= 0:
        return 1
    step = max(1, TILE_ELEMENTS // max(k * wo, 1))
    n_tiles = -(-ho // step)
    return -(-ho // n_tiles)


def _tiles(ho, wo, k):
    """Row ranges (oy0, oy1) covering ho output rows."""
    step = _tile_rows(k, ho, wo)
    return [(r, min(ho, r + step)) for r in range(0, ho, step)]


class _Rows:
    """im2row / row2im of one channels-last image, tile by tile, through a reused scratch buffer."""

    def __init__(self, g, channels, ho, wo, dtype, slot):
        self.g, self.k, self.wo = g, channels * g.kh * g.kw, wo
        self.buf = _scratch(slot, self.k * _tile_rows(self.k, ho, wo) * wo, dtype)

    def block(self, oy0, oy1):
        """A (n, K) block of the scratch buffer for output rows oy0..oy1."""
        n = (oy1 - oy0) * self.wo
        return self.buf[:self.k * n].reshape(n, self.k)

    def rows(self, xh, oy0, oy1):
        """(n, K) patches of output rows oy0..oy1 of xh (H, W, C)."""
        r = self.block(oy0, oy1)
        _im2row(r, xh, oy0, oy1, *self.g.args())
        return r

    def scatter(self, xh, r, oy0, oy1):
        """xh (H, W, C) += row2im(r) for output rows oy0..oy1."""
        _row2im(xh, r, oy0, oy1, *self.g.args())


def _channels_last(img):
    """(C, H, W) -> a C-contiguous (H, W, C) copy."""
    return np.ascontiguousarray(img.transpose(1, 2, 0))


class Conv2dCache(NamedTuple):
    x: np.ndarray  # (B, Ci, H, W); the patches are rebuilt in the backward (no K x Ho*Wo memory kept)
    weight: np.ndarray  # (Co, Ci, kh, kw)
    geometry: ConvGeometry
    out_hw: tuple
    has_bias: bool
    inner: Optional[Conv1x1Cache]  # the conv1x1 cache of a plain 1x1 convolution, else None


def _check_conv_inputs(x, weight, bias, transposed):
    x = check_float("x", x, shape=(None, None, None, None))
    weight = check_float("weight", weight, shape=(None, None, None, None), dtype=x.dtype)
    ci_axis = 0 if transposed else 1
    if weight.shape[ci_axis] != x.shape[1]:
        lay = "(Ci, Co, kh, kw)" if transposed else "(Co, Ci, kh, kw)"
        raise InputError(f"weight: expected layout {lay} with Ci = {x.shape[1]}, got {tuple(weight.shape)}")
    if weight.shape[2] < 1 or weight.shape[3] < 1:
        raise InputError(f"weight: expected a kernel of at least 1 x 1, got {tuple(weight.shape)}")
    co = weight.shape[1] if transposed else weight.shape[0]
    if bias is not None:
        bias = check_float("bias", bias, shape=(co,), dtype=x.dtype)
    return np.ascontiguousarray(x), np.ascontiguousarray(weight), bias


def conv2d(x: np.ndarray, weight: np.ndarray, bias: Optional[np.ndarray] = None, stride=1, padding=0,
           dilation=1):
    """torch.nn.functional.conv2d (groups 1): zero padding, stride, dilation.

    Args:
        x: (B, Ci, H, W) float32/float64.
        weight: (Co, Ci, kh, kw), x's dtype.
        bias: (Co,) or None.
        stride, padding, dilation: int or (h, w) pair.

    Returns:
        out (B, Co, Ho, Wo), Ho = (H + 2 ph - dh (kh - 1) - 1) // sh + 1 (Wo alike), and the cache.
    """
    x, weight, bias = _check_conv_inputs(x, weight, bias, transposed=False)
    Co, Ci, kh, kw = weight.shape
    g = _geometry(kh, kw, stride, padding, dilation)
    ho, wo = g.out_size(x.shape[2], x.shape[3])
    if ho <= 0 or wo <= 0:
        raise InputError(f"x: spatial size {x.shape[2:]} too small for kernel {(kh, kw)} with this padding/dilation")
    B = x.shape[0]
    if g.plain_1x1:  # one channels-first GEMM, no patches
        out, inner = conv1x1(x, weight, bias)
        return out, Conv2dCache(x, weight, g, (ho, wo), bias is not None, inner)
    out = np.empty((B, Co, ho * wo), dtype=x.dtype)
    w2t = np.ascontiguousarray(weight.transpose(2, 3, 1, 0)).reshape(kh * kw * Ci, Co)  # (K, Co), (ky, kx, ci)
    rows = _Rows(g, Ci, ho, wo, x.dtype, "rows")
    tile = _scratch("tile", _tile_rows(rows.k, ho, wo) * wo * Co, x.dtype)
    for b in range(B):
        xh = _channels_last(x[b])
        for oy0, oy1 in _tiles(ho, wo, rows.k):
            n = (oy1 - oy0) * wo
            t = tile[:n * Co].reshape(n, Co)
            # forward: out[b, :, q] = sum_k w2t[k, :] * rows[q, k] + bias
            np.matmul(rows.rows(xh, oy0, oy1), w2t, out=t)
            out[b, :, oy0 * wo:oy1 * wo] = t.T
    if bias is not None:
        out += bias[None, :, None]
    return out.reshape(B, Co, ho, wo), Conv2dCache(x, weight, g, (ho, wo), bias is not None, None)


def conv2d_backward(dout: np.ndarray, cache: Conv2dCache):
    """(dx (B, Ci, H, W), dweight (Co, Ci, kh, kw), dbias (Co,) or None) for dout (B, Co, Ho, Wo)."""
    x, weight, g = cache.x, cache.weight, cache.geometry
    B, Ci, H, W = x.shape
    Co, _, kh, kw = weight.shape
    ho, wo = cache.out_hw
    dout = check_float("dout", dout, shape=(B, Co, ho, wo), dtype=x.dtype)
    if cache.inner is not None:
        return conv1x1_backward(dout, cache.inner)
    d3 = np.ascontiguousarray(dout).reshape(B, Co, ho * wo)
    dbias = d3.sum(axis=(0, 2)) if cache.has_bias else None
    w2t = np.ascontiguousarray(weight.transpose(2, 3, 1, 0)).reshape(kh * kw * Ci, Co)
    dw2t = np.zeros(w2t.shape, dtype=x.dtype)
    dx = np.empty(x.shape, dtype=x.dtype)
    rows = _Rows(g, Ci, ho, wo, x.dtype, "rows")
    drows = _Rows(g, Ci, ho, wo, x.dtype, "drows")
    for b in range(B):  # batch and tile order fixed: deterministic
        xh = _channels_last(x[b])
        dxh = np.zeros((H, W, Ci), dtype=x.dtype)
        for oy0, oy1 in _tiles(ho, wo, rows.k):
            dt = d3[b, :, oy0 * wo:oy1 * wo].T  # (n, Co)
            # forward: out[b, :, q] = sum_k w2t[k, :] * rows[q, k]
            dw2t += rows.rows(xh, oy0, oy1).T @ dt
            dr = drows.block(oy0, oy1)
            np.matmul(dt, w2t.T, out=dr)
            drows.scatter(dxh, dr, oy0, oy1)
        dx[b] = dxh.transpose(2, 0, 1)
    dweight = np.ascontiguousarray(dw2t.reshape(kh, kw, Ci, Co).transpose(3, 2, 0, 1))
    return dx, dweight, dbias


class ConvTranspose2dCache(NamedTuple):
    x: np.ndarray  # (B, Ci, H, W)
    weight: np.ndarray  # (Ci, Co, kh, kw)
    geometry: ConvGeometry  # of the adjoint conv2d (output -> input)
    out_hw: tuple
    has_bias: bool
    inner: Optional[Conv1x1Cache]  # kernel 1, stride 1, no padding: conv1x1 with weight^T, else None


def conv_transpose2d(x: np.ndarray, weight: np.ndarray, bias: Optional[np.ndarray] = None, stride=1, padding=0,
                     output_padding=0, dilation=1):
    """torch.nn.functional.conv_transpose2d (groups 1), the adjoint of conv2d with the same geometry.

    Args:
        x: (B, Ci, H, W) float32/float64.
        weight: (Ci, Co, kh, kw) (torch's ConvTranspose2d layout), x's dtype.
        bias: (Co,) or None.
        stride, padding, output_padding, dilation: int or (h, w) pair; output_padding < stride or dilation.

    Returns:
        out (B, Co, Ho, Wo), Ho = (H - 1) sh - 2 ph + dh (kh - 1) + oph + 1 (Wo alike), and the cache.
    """
    x, weight, bias = _check_conv_inputs(x, weight, bias, transposed=True)
    Ci, Co, kh, kw = weight.shape
    g = _geometry(kh, kw, stride, padding, dilation)
    oph, opw = _pair("output_padding", output_padding, 0)
    if oph >= max(g.sh, g.dh) or opw >= max(g.sw, g.dw):
        raise InputError(f"output_padding: expected < stride or dilation, got {(oph, opw)}")
    if oph >= g.sh or opw >= g.sw:  # torch allows stride <= output_padding < dilation; not supported here
        raise InputError(f"output_padding: {(oph, opw)} >= stride {(g.sh, g.sw)} (allowed by torch when below "
                         f"the dilation) is not supported")
    B, _, H, W = x.shape
    ho = (H - 1) * g.sh - 2 * g.ph + g.dh * (kh - 1) + oph + 1
    wo = (W - 1) * g.sw - 2 * g.pw + g.dw * (kw - 1) + opw + 1
    if ho <= 0 or wo <= 0:
        raise InputError(f"x: output size {(ho, wo)} is not positive for input {(H, W)} and this padding")
    if g.out_size(ho, wo) != (H, W):
        raise InputError(f"padding: geometry does not invert for input {(H, W)} -> output {(ho, wo)}")
    if g.plain_1x1:  # out[b] = weight^T @ x[b]: a conv1x1 with the transposed weight
        out, inner = conv1x1(x, np.ascontiguousarray(weight.reshape(Ci, Co).T), bias)
        return out, ConvTranspose2dCache(x, weight, g, (ho, wo), bias is not None, inner)
    x3 = x.reshape(B, Ci, H * W)
    w2 = np.ascontiguousarray(weight.transpose(0, 2, 3, 1)).reshape(Ci, kh * kw * Co)  # (Ci, K), (ky, kx, co)
    out = np.empty((B, Co, ho, wo), dtype=x.dtype)
    rows = _Rows(g, Co, H, W, x.dtype, "rows")
    for b in range(B):
        outh = np.zeros((ho, wo, Co), dtype=x.dtype)
        for y0, y1 in _tiles(H, W, rows.k):
            # the output image's patches at input positions y0..y1, scattered by row2im
            # (conv2d's dx path): rows[q, k] = sum_ci x[b, ci, q] * w2[ci, k]
            r = rows.block(y0, y1)
            np.matmul(x3[b, :, y0 * W:y1 * W].T, w2, out=r)
            rows.scatter(outh, r, y0, y1)
        out[b] = outh.transpose(2, 0, 1)
    if bias is not None:
        out += bias[None, :, None, None]
    return out, ConvTranspose2dCache(x, weight, g, (ho, wo), bias is not None, None)


def conv_transpose2d_backward(dout: np.ndarray, cache: ConvTranspose2dCache):
    """(dx (B, Ci, H, W), dweight (Ci, Co, kh, kw), dbias (Co,) or None) for dout (B, Co, Ho, Wo)."""
    x, weight, g = cache.x, cache.weight, cache.geometry
    B, Ci, H, W = x.shape
    _, Co, kh, kw = weight.shape
    ho, wo = cache.out_hw
    dout = check_float("dout", dout, shape=(B, Co, ho, wo), dtype=x.dtype)
    if cache.inner is not None:
        # forward: out = conv1x1(x, weight^T)
        dx, dwt, dbias = conv1x1_backward(dout, cache.inner)
        return dx, np.ascontiguousarray(dwt.T).reshape(weight.shape), dbias
    dout = np.ascontiguousarray(dout)
    dbias = dout.sum(axis=(0, 2, 3)) if cache.has_bias else None
    x3 = x.reshape(B, Ci, H * W)
    w2 = np.ascontiguousarray(weight.transpose(0, 2, 3, 1)).reshape(Ci, kh * kw * Co)
    dw2 = np.zeros(w2.shape, dtype=x.dtype)
    dx = np.empty((B, Ci, H * W), dtype=x.dtype)
    drows = _Rows(g, Co, H, W, x.dtype, "drows")
    for b in range(B):  # batch and tile order fixed: deterministic
        douth = _channels_last(dout[b])
        for y0, y1 in _tiles(H, W, drows.k):
            # forward: rows = x[b, :, tile]^T @ w2, out = row2im(rows); so d(rows) = im2row(dout)
            dr = drows.rows(douth, y0, y1)
            dx[b, :, y0 * W:y1 * W] = w2 @ dr.T
            dw2 += x3[b, :, y0 * W:y1 * W] @ dr
    dweight = np.ascontiguousarray(dw2.reshape(Ci, kh, kw, Co).transpose(0, 3, 1, 2))
    return dx.reshape(x.shape), dweight, dbias


# ---------------------------------------------------------------------------------------------------
# zero padding, dropout, concatenation


class ZeroPadCache(NamedTuple):
    shape: tuple  # x's shape
    pad: tuple  # (top, bottom, left, right)
    dtype: np.dtype


def zero_pad2d(x: np.ndarray, padding):
    """torch.nn.ZeroPad2d: zeros around the last two axes of x (..., H, W).

    Args:
        x: (..., H, W) float32/float64.
        padding: int, or (left, right, top, bottom) as torch.nn.ZeroPad2d.

    Returns:
        out (..., H + top + bottom, W + left + right) and the cache.
    """
    x = check_float("x", x)
    if x.ndim < 2:
        raise InputError(f"x: expected shape (..., H, W), got {tuple(x.shape)}")
    if np.isscalar(padding):
        padding = (padding,) * 4
    if not isinstance(padding, (tuple, list)) or len(padding) != 4:
        raise InputError(f"padding: expected an int or (left, right, top, bottom), got {padding!r}")
    left, right, top, bottom = (check_scalar("padding", p, low=0, integer=True) for p in padding)
    H, W = x.shape[-2:]
    out = np.zeros(x.shape[:-2] + (H + top + bottom, W + left + right), dtype=x.dtype)
    out[..., top:top + H, left:left + W] = x
    return out, ZeroPadCache(x.shape, (top, bottom, left, right), x.dtype)


def zero_pad2d_backward(dout: np.ndarray, cache: ZeroPadCache) -> np.ndarray:
    """dx (x's shape): the interior of dout (the padding receives no input)."""
    top, bottom, left, right = cache.pad
    H, W = cache.shape[-2:]
    dout = check_float("dout", dout, shape=cache.shape[:-2] + (H + top + bottom, W + left + right), dtype=cache.dtype)
    # forward: out[..., top + y, left + x] = x[..., y, x]
    return dout[..., top:top + H, left:left + W].copy()


class DropoutCache(NamedTuple):
    scale_mask: Optional[np.ndarray]  # keep / (1 - p) in x's dtype; None for the identity


def dropout(x: np.ndarray, p: float, rng: Optional[np.random.Generator], training: bool = True):
    """torch.nn.functional.dropout (inverted): zero each value with probability p, scale the rest by 1/(1-p).

    Args:
        x: any shape, float32/float64.
        p: drop probability in [0, 1].
        rng: the Generator drawing the mask (`rng.random(x.shape) >= p` keeps); may be None when the
            op is the identity (training False or p = 0).
        training: False gives the identity (eval mode), as torch.

    Returns:
        out (x's shape) and the cache (the scaled mask).
    """
    x = check_float("x", x)
    p = check_scalar("p", p, low=0.0, high=1.0)
    if not isinstance(training, (bool, np.bool_)):
        raise InputError(f"training: expected a bool, got {training!r}")
    if not training or p == 0.0:
        return x.copy(), DropoutCache(None)
    rng = check_generator("rng", rng)
    keep = rng.random(x.shape) >= p
    scale = 0.0 if p == 1.0 else 1.0 / (1.0 - p)
    scale_mask = (keep * scale).astype(x.dtype)
    return x * scale_mask, DropoutCache(scale_mask)


def dropout_backward(dout: np.ndarray, cache: DropoutCache) -> np.ndarray:
    """dx = dout * mask / (1 - p) (or dout for the identity)."""
    dout = check_float("dout", dout)
    if cache.scale_mask is None:
        return dout.copy()
    check_float("dout", dout, shape=cache.scale_mask.shape, dtype=cache.scale_mask.dtype)
    # forward: out = x * keep / (1 - p)
    return dout * cache.scale_mask


class ConcatCache(NamedTuple):
    sizes: tuple  # each input's extent along the axis
    axis: int
    shape: tuple  # the output's shape
    dtype: np.dtype


def concat(xs: Sequence[np.ndarray], axis: int = -1):
    """torch.cat(xs, dim=axis); every input of one float dtype, equal shapes off the axis.

    Returns:
        out and the cache for `concat_backward`.
    """
    if not isinstance(xs, (list, tuple)) or len(xs) == 0:
        raise InputError(f"xs: expected a non-empty list of arrays, got {type(xs).__name__}")
    xs = [check_float(f"xs[{i}]", x) for i, x in enumerate(xs)]
    same_float_dtype(**{f"xs[{i}]": x for i, x in enumerate(xs)})
    nd = xs[0].ndim
    if nd == 0:
        raise InputError("xs[0]: expected at least one axis, got a scalar")
    axis = check_scalar("axis", axis, low=-nd, high=nd - 1, integer=True) % nd
    ref = xs[0].shape[:axis] + xs[0].shape[axis + 1:]
    for i, x in enumerate(xs):
        if x.ndim != nd or x.shape[:axis] + x.shape[axis + 1:] != ref:
            raise InputError(f"xs[{i}]: expected shape {xs[0].shape[:axis]} + (*,) + {xs[0].shape[axis + 1:]}, "
                             f"got {tuple(x.shape)}")
    out = np.concatenate(xs, axis=axis)
    return out, ConcatCache(tuple(x.shape[axis] for x in xs), axis, out.shape, out.dtype)


def concat_backward(dout: np.ndarray, cache: ConcatCache) -> List[np.ndarray]:
    """The pieces of dout along the axis, one per input, as contiguous arrays."""
    dout = check_float("dout", dout, shape=cache.shape, dtype=cache.dtype)
    # forward: out[..., offset_i + j, ...] = xs[i][..., j, ...]
    bounds = np.cumsum((0,) + cache.sizes)
    index = [slice(None)] * dout.ndim
    pieces = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        index[cache.axis] = slice(int(a), int(b))
        pieces.append(np.ascontiguousarray(dout[tuple(index)]))
    return pieces


# ---------------------------------------------------------------------------------------------------
# The fused BaseBEVBackbone (models.backbone2d): channels-last padded buffers, tap GEMMs, BN + ReLU epilogues
#
# The same math as composing conv2d / batch_norm2d / relu / conv_transpose2d / concat above (the tests
# compare the two), arranged so that no layer converts layouts or pads its input:
#   - An activation lives in a "padded buffer" (B (H + 2) Wp + 2, C), Wp = W + 2: the B images stacked as one
#     tall channels-last image with a zero border of one pixel (ZeroPad2d(1) / padding 1), two spare rows at
#     the end. Pixel (b, y, x) is row (b (H + 2) + 1 + y) Wp + 1 + x.
#   - The first layer reads its NCHW input zero-padded per channel (a "chw" buffer (Ci, B (H + 2) Wp + 2))
#     through 9 tap GEMMs with transposed operands (no channels-last copy of the widest map): output row
#     q = (b (H + 2) + y) Wp + x is sum_{ky, kx} X[:, q + ky Wp + kx]^T @ W[:, :, ky, kx]^T, the taps
#     accumulated in order in the GEMM itself (beta = 1, `_gemm_acc`); rows with x >= W or between images
#     are computed but never read.
#   - Every other 3x3 convolution (stride 1 or ZeroPad + stride 2) gathers patches from the padded buffer
#     (_im2row above, no bounds to test) tile by tile (BEV_IM2ROW_ELEMENTS) into one GEMM per tile.
#   - BatchNorm2d + ReLU run as one serial pass (statistics over the valid pixels in (b, y, x) order, the
#     reference order) that writes the next layer's padded buffer, or (deblocks) the NCHW output slice of
#     the concatenation directly: ConvTranspose2d with kernel = stride = s is one channels-first GEMM to
#     s*s*Co rows whose epilogue places pixel (b, s y + ky, s x + kx).
#   - The backward reuses the buffers: the BN + ReLU backward recomputes xhat from the cached conv output,
#     patches are rebuilt and scattered back (_row2im), taps accumulate into the input gradient in order.
#   - Eval mode (BN with stored statistics) computes each constant region of a layer once
#     (`_bev_backbone_eval`, below): the empty part of a LiDAR BEV map and what grows from it.
# Deterministic: serial kernels, tiles fixed by the geometry, BLAS splitting only its output.
# ---------------------------------------------------------------------------------------------------

BEV_TILE_ELEMENTS = 1 << 23
"""Output rows x channels of one tap tile (32 MiB in float32, so the released 200 x 176 layers are one tile):
each tile costs 9 BLAS calls, and every BLAS call is a round trip through OpenBLAS's thread pool, which on a
loaded 2-core machine costs more than the extra memory traffic of a big tile (measured: 45 calls per layer
ran 4x slower than 9 under load, equal when idle). Fixed by the geometry, never by the machine."""


def _find_cblas():
    """numpy's own OpenBLAS cblas_?gemm (the library numpy has loaded, so the same kernels and thread pool), or
    None: then `_gemm_acc` falls back to matmul + add. Linux only (it reads /proc/self/maps);
    CMFIOU_REF_NO_CBLAS=1 switches it off."""
    import ctypes
    import os

    from .._platform import openblas_libraries

    if os.environ.get("CMFIOU_REF_NO_CBLAS") == "1":
        return None
    for lib in openblas_libraries():
        for prefix, suffix, int_t in (("scipy_cblas_", "64_", ctypes.c_int64), ("cblas_", "64_", ctypes.c_int64),
                                      ("scipy_cblas_", "", ctypes.c_int), ("cblas_", "", ctypes.c_int)):
            try:
                fns = {np.dtype(np.float32): (getattr(lib, f"{prefix}sgemm{suffix}"), ctypes.c_float),
                       np.dtype(np.float64): (getattr(lib, f"{prefix}dgemm{suffix}"), ctypes.c_double)}
            except AttributeError:
                continue
            for fn, real in fns.values():
                fn.restype = None
                fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, int_t, int_t, int_t, real, ctypes.c_void_p,
                               int_t, ctypes.c_void_p, int_t, real, ctypes.c_void_p, int_t]
            return fns
    return None


_CBLAS = []  # [fns or None], filled on first use


def _blas_operand(a):
    """(transposed, leading dimension) of a 2-D operand BLAS can read in place, or None."""
    it = a.itemsize
    r, c = a.shape
    if a.strides[1] == it and a.strides[0] % it == 0 and a.strides[0] // it >= max(c, 1):
        return False, a.strides[0] // it
    if a.strides[0] == it and a.strides[1] % it == 0 and a.strides[1] // it >= max(r, 1):
        return True, a.strides[1] // it
    return None


def _gemm_acc(a, b, c, accumulate):
    """c = a @ b (accumulate False) or c += a @ b, into c in place: (M, K) @ (K, N) -> (M, N).

    Through numpy's OpenBLAS with beta = 1 when reachable (no temporary, no separate add pass), else
    matmul + add. Either way the GEMM's own summation order: the result depends on the machine's BLAS
    kernel and OpenBLAS's own thread count (within the dot-product bound), never on the numba thread
    count."""
    if c.shape != (a.shape[0], b.shape[1]) or a.shape[1] != b.shape[0]:
        raise ValueError(f"_gemm_acc: shapes {a.shape} @ {b.shape} -> {c.shape} do not match")
    if not _CBLAS:
        _CBLAS.append(_find_cblas())
    fns = _CBLAS[0]
    oa, ob = _blas_operand(a), _blas_operand(b)
    if (fns is not None and oa is not None and ob is not None and c.strides[1] == c.itemsize and a.dtype == c.dtype
            and b.dtype == c.dtype and c.dtype in fns and a.shape[0] and b.shape[1] and a.shape[1]):
        fn, _ = fns[c.dtype]
        m, k = a.shape
        n = b.shape[1]
        fn(101, 112 if oa[0] else 111, 112 if ob[0] else 111, m, n, k, 1.0, a.ctypes.data, oa[1], b.ctypes.data, ob[1],
           1.0 if accumulate else 0.0, c.ctypes.data, c.strides[0] // c.itemsize)
        return
    if accumulate:
        c += a @ b
    else:
        np.matmul(a, b, out=c)


class _Geo(NamedTuple):
    B: int
    H: int
    W: int
    sb: int  # rows between images
    sy: int  # rows between image rows
    base: int  # row of pixel (0, 0, 0)


def _padded_geo(B, H, W):
    wp = W + 2
    return _Geo(B, H, W, (H + 2) * wp, wp, wp + 1)


def _padded_rows(B, H, W):
    return B * (H + 2) * (W + 2) + 2


def _geo_rows(g, p=None):
    """The rows of the flat pixel indices p (b H W + i W + j; default every pixel) in the layout g."""
    if p is None:
        return _all_geo_rows(g)
    return g.base + (p // (g.H * g.W)) * g.sb + ((p // g.W) % g.H) * g.sy + p % g.W


@functools.lru_cache(maxsize=64)
def _all_geo_rows(g):
    # every pixel's row, once per layout (a training step's full-path epilogues reuse the same few layouts;
    # computing them took ~0.9 ms a layer of the `paper` map); read-only, shared
    rows = _geo_rows(g, np.arange(g.B * g.H * g.W))
    rows.flags.writeable = False
    return rows


def _padded_buffer(B, H, W, C, dt):
    """An (uninitialised) padded buffer with its border and spare rows zeroed (the epilogue fills the rest)."""
    buf = np.empty((_padded_rows(B, H, W), C), dt)
    v = buf[:B * (H + 2) * (W + 2)].reshape(B, H + 2, W + 2, C)
    v[:, 0] = 0
    v[:, H + 1] = 0
    v[:, :, 0] = 0
    v[:, :, W + 1] = 0
    buf[B * (H + 2) * (W + 2):] = 0
    return buf


@njit
def _bev_bn_stats(mean, var, y, B, H, W, sb, sy, base):
    # mean, var: (C,) biased; y: (Q, C) rows of pixel (b, i, j) at base + b*sb + i*sy + j
    C = y.shape[1]
    acc = np.zeros(C, y.dtype)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                q = base + b * sb + i * sy + j
                for c in range(C):
                    acc[c] += y[q, c]
    M = B * H * W
    for c in range(C):
        mean[c] = acc[c] / M
        acc[c] = 0
    for b in range(B):
        for i in range(H):
            for j in range(W):
                q = base + b * sb + i * sy + j
                for c in range(C):
                    d = y[q, c] - mean[c]
                    acc[c] += d * d
    for c in range(C):
        var[c] = acc[c] / M


@njit
def _bev_bn_relu_rows(dst, y, rowof, mean, invstd, weight, bias, H, W, db, dy, dbase):
    # dst: (Q', C) padded buffer, pixel (b, i, j) at dbase + b db + i dy + j; y: (n, C) conv output rows;
    # rowof: (B H W,) the row of pixel (b, i, j) in y (the full path: its layout's; the eval path: the
    # representative's for a constant pixel). BN (given mean, invstd) + ReLU
    C = y.shape[1]
    for p in range(rowof.shape[0]):
        b = p // (H * W)
        i = (p // W) % H
        j = p % W
        q = rowof[p]
        r = dbase + b * db + i * dy + j
        for c in range(C):
            v = weight[c] * ((y[q, c] - mean[c]) * invstd[c]) + bias[c]
            dst[r, c] = v if v > 0 else 0.0


@njit
def _bev_up_rows(out, c0, g, rowof, mean, invstd, weight, bias, H, W, s):
    # out: (B, Ctot, s H, s W) NCHW, channels c0.. written; g: (s s Co, n) the deblock GEMM, channels first,
    # row (ky s + kx) Co + c; rowof: (B H W,) the column of input pixel (b, i, j), which is output pixel
    # (b, s i + ky, s j + kx). One (b, c) plane at a time
    B = out.shape[0]
    Co = mean.shape[0]
    for bc in range(B * Co):
        b = bc // Co
        c = bc - b * Co
        for i in range(H):
            for ky in range(s):
                o = out[b, c0 + c, s * i + ky]
                for j in range(W):
                    q = rowof[(b * H + i) * W + j]
                    for kx in range(s):
                        v = weight[c] * ((g[(ky * s + kx) * Co + c, q] - mean[c]) * invstd[c]) + bias[c]
                        o[s * j + kx] = v if v > 0 else 0.0


@njit
def _bev_bn_relu_backward(dy_out, dweight, dbias, ddst, dst, y, mean, invstd, weight, training,
                          B, H, W, sb, sy, base, db, dy, dbase):
    # dy_out: (Q, C) zeroed; dweight, dbias: (C,) zeroed; ddst, dst: (Q', C) padded (gradient, forward output)
    C = y.shape[1]
    for b in range(B):
        for i in range(H):
            for j in range(W):
                q = base + b * sb + i * sy + j
                r = dbase + b * db + i * dy + j
                for c in range(C):
                    # forward: dst = relu(out), out = weight * xhat + bias (derivative 0 at 0)
                    if dst[r, c] > 0:
                        g = ddst[r, c]
                        dbias[c] += g
                        dweight[c] += g * ((y[q, c] - mean[c]) * invstd[c])
    M = B * H * W
    for b in range(B):
        for i in range(H):
            for j in range(W):
                q = base + b * sb + i * sy + j
                r = dbase + b * db + i * dy + j
                for c in range(C):
                    g = ddst[r, c] if dst[r, c] > 0 else 0.0
                    if training:
                        # forward: xhat = (y - mean(y)) * invstd(y) over the M pixels
                        xh = (y[q, c] - mean[c]) * invstd[c]
                        dy_out[q, c] += weight[c] * invstd[c] * (g - dbias[c] / M - xh * (dweight[c] / M))
                    else:
                        dy_out[q, c] += weight[c] * invstd[c] * g


@njit
def _bev_up_stats(mean, var, g, B, H, W, s, sb, sy, base):
    # mean, var: (Co,); g: (s*s*Co, Q) the deblock GEMM, channels first: row (ky*s + kx)*Co + c, column q of
    # input pixel (b, i, j) = base + b*sb + i*sy + j, is output pixel (b, s*i + ky, s*j + kx); summed per
    # channel in the output's raster order (b, row, column), the reference order
    Co = mean.shape[0]
    for c in range(Co):
        acc = g[0, 0] * 0
        for b in range(B):
            for i in range(H):
                for ky in range(s):
                    for j in range(W):
                        q = base + b * sb + i * sy + j
                        for kx in range(s):
                            acc += g[(ky * s + kx) * Co + c, q]
        mu = acc / (B * H * W * s * s)
        acc = mu * 0
        for b in range(B):
            for i in range(H):
                for ky in range(s):
                    for j in range(W):
                        q = base + b * sb + i * sy + j
                        for kx in range(s):
                            d = g[(ky * s + kx) * Co + c, q] - mu
                            acc += d * d
        mean[c] = mu
        var[c] = acc / (B * H * W * s * s)


@njit
def _bev_up_backward(dg, dweight, dbias, dout, out, c0, g, mean, invstd, weight, training, B, H, W, s, sb, sy, base):
    # dg: (s*s*Co, Q) zeroed; dweight, dbias: (Co,) zeroed; dout, out: (B, Ctot, s*H, s*W)
    Co = mean.shape[0]
    M = B * H * W * s * s
    for c in range(Co):
        sd = weight[c] * 0
        sdh = sd
        for b in range(B):
            for i in range(H):
                for ky in range(s):
                    for j in range(W):
                        q = base + b * sb + i * sy + j
                        for kx in range(s):
                            # forward: out = relu(weight * xhat + bias)
                            if out[b, c0 + c, s * i + ky, s * j + kx] > 0:
                                d = dout[b, c0 + c, s * i + ky, s * j + kx]
                                sd += d
                                sdh += d * ((g[(ky * s + kx) * Co + c, q] - mean[c]) * invstd[c])
        dbias[c] += sd
        dweight[c] += sdh
        k = weight[c] * invstd[c]
        for b in range(B):
            for i in range(H):
                for ky in range(s):
                    for j in range(W):
                        q = base + b * sb + i * sy + j
                        for kx in range(s):
                            r = (ky * s + kx) * Co + c
                            d = dout[b, c0 + c, s * i + ky, s * j + kx] if out[b, c0 + c, s * i + ky, s * j + kx] > 0 else 0.0
                            if training:
                                xh = (g[r, q] - mean[c]) * invstd[c]
                                dg[r, q] += k * (d - sd / M - xh * (sdh / M))
                            else:
                                dg[r, q] += k * d


def _bn_statistics(stats_fn, args, C, dt, weight, running_mean, running_var, training, momentum, eps, M):
    """(mean, invstd) of one BN: batch statistics (and the running update of ops.batchnorm) or running ones."""
    if training:
        if M <= 1:
            raise InputError(f"x: training batch norm needs more than 1 value per channel, got {M}")
        mean = np.empty(C, dt)
        var = np.empty(C, dt)
        stats_fn(mean, var, *args)
        update_running(running_mean, running_var, mean, var * dt.type(M / (M - 1)), momentum)
    else:
        mean, var = running_mean, running_var
    return mean, (1.0 / np.sqrt(var + dt.type(eps))).astype(dt)


BEV_IM2ROW_ELEMENTS = 1 << 21
"""Patch elements of one im2row tile of the fused path (8 MiB in float32, about 20 output rows of the released
64-channel layers): a few BLAS calls per layer, each GEMM's patches still in the outer caches."""


def _im2row_tile_rows(ci, ho, wo):
    """Output rows per im2row tile (balanced, at least one), fixed by the geometry."""
    step = max(1, BEV_IM2ROW_ELEMENTS // max(9 * ci * wo, 1))
    n = -(-ho // step)
    return -(-ho // n)


def _tap_tile(co):
    return max(64, BEV_TILE_ELEMENTS // max(co, 1))


def _taps(k, wp):
    return [ky * wp + kx for ky in range(k) for kx in range(k)]


def _conv_taps(src, chw, wt, q_rows, wp, dt):
    """Stride-1 k x k convolution of a padded buffer by taps: (q_rows, Co) channels-last output.

    src: (L, Ci) padded buffer, or (Ci, L) with chw; wt: (k*k, Ci, Co) per-tap weights."""
    co = wt.shape[2]
    out = np.empty((q_rows, co), dt)
    offs = _taps(int(round(np.sqrt(wt.shape[0]))), wp)
    n = _tap_tile(co)
    for q0 in range(0, q_rows, n):
        q1 = min(q_rows, q0 + n)
        o = out[q0:q1]
        for k, off in enumerate(offs):
            a = src[:, q0 + off:q1 + off].T if chw else src[q0 + off:q1 + off]
            # forward: out[q] += X[q + off] @ W_tap
            _gemm_acc(a, wt[k], o, k > 0)
    return out


def _conv_taps_backward(dy, src, chw, wt, wp, dt):
    """(d src (src's shape), d wt (k*k, Ci, Co)) of _conv_taps for dy (q_rows, Co) (zero on unread rows)."""
    q_rows, co = dy.shape
    ci = wt.shape[1]
    offs = _taps(int(round(np.sqrt(wt.shape[0]))), wp)
    dsrc = np.zeros(src.shape, dt)
    dwt = np.empty(wt.shape, dt)
    for k, off in enumerate(offs):
        a = src[:, off:off + q_rows] if chw else src[off:off + q_rows].T
        # forward: out[q] += X[q + off] @ W_tap  ->  dW_tap = sum_q X[q + off]^T dy[q]
        np.matmul(a, dy, out=dwt[k])
    n = _tap_tile(max(co, ci))
    for q0 in range(0, q_rows, n):
        q1 = min(q_rows, q0 + n)
        for k, off in enumerate(offs):
            # forward: out[q] += X[q + off] @ W_tap  ->  dX[q + off] += dy[q] @ W_tap^T, taps in order
            if chw:
                _gemm_acc(wt[k], dy[q0:q1].T, dsrc[:, q0 + off:q1 + off], True)  # (Ci, n)
            else:
                _gemm_acc(dy[q0:q1], wt[k].T, dsrc[q0 + off:q1 + off], True)
    return dsrc, dwt


class _BEVLayerCache(NamedTuple):
    kind: str  # "taps" (the first layer, stride 1, from the NCHW input), "im2row" (patches + GEMM), "up"
    src: np.ndarray  # the conv input (padded buffer, or chw buffer for the first layer)
    chw: bool
    wt: np.ndarray  # taps: (9, Ci, Co); strided: (9 Ci, Co); up: (s*s*Co, Ci)
    y: np.ndarray  # conv output before BN (channels-last rows; up: channels first (s*s*Co, L))
    geo: _Geo  # where pixel (b, i, j) of y is
    dst: Optional[np.ndarray]  # the BN + ReLU output buffer (padded), None for "up" (the NCHW output)
    mean: np.ndarray
    invstd: np.ndarray
    weight: np.ndarray
    in_hw: tuple  # (H, W) of the input image
    stride: int
    c0: int  # up: first output channel


class BEVCache(NamedTuple):
    blocks: list  # per block, per layer: _BEVLayerCache
    deblocks: list
    out: np.ndarray
    x_shape: tuple
    training: bool
    recompute: Optional[tuple] = None  # eval path: (x, layers, momentum, eps); the backward redoes the full path
    rows: Optional[list] = None  # eval path: per conv (blocks in order, then deblocks), (rows computed, pixels)


def _check_bev_layer(name, layer, dt):
    w, stride, g, b, rm, rv = layer
    check_float(f"{name}.weight", w, shape=(None, None, None, None), dtype=dt)
    c = w.shape[0]
    for k, v in (("weight", g), ("bias", b), ("running_mean", rm), ("running_var", rv)):
        check_float(f"{name}.bn.{k}", v, dtype=dt)
    return c


def _check_block_layer(bi, li, layer, ci, dt):
    """Co of blocks[bi][li] reading ci channels (ValueError naming the layer otherwise)."""
    co = _check_bev_layer(f"blocks[{bi}][{li}]", layer, dt)
    wgt, stride = layer[:2]
    if wgt.shape[2:] != (3, 3) or stride < 1 or wgt.shape[1] != ci:
        raise InputError(f"blocks[{bi}][{li}].weight: expected (Co, {ci}, 3, 3), got {tuple(wgt.shape)}")
    return co


def _check_deblocks(deblocks, ups, dt):
    """[(Co, H', W')] of the deblocks on the blocks' outputs ups [(Ci, h, w)]; the sizes must agree (torch.cat)."""
    outs = []
    for di, (layer, (ci, h, w)) in enumerate(zip(deblocks, ups)):
        _check_bev_layer(f"deblocks[{di}]", layer, dt)
        wgt, s = layer[:2]
        if wgt.shape[2:] != (s, s) or wgt.shape[0] != ci:
            raise InputError(f"deblocks[{di}].weight: expected ({ci}, Co, {s}, {s}), got {tuple(wgt.shape)}")
        outs.append((wgt.shape[1], s * h, s * w))
    if len({o[1:] for o in outs}) != 1:
        raise InputError(f"x: the deblock outputs have different sizes {[o[1:] for o in outs]} (torch.cat fails too)")
    return outs


def bev_backbone(x: np.ndarray, layers, *, training: bool, momentum: float, eps: float,
                 constant_regions: bool = True):
    """The fused BaseBEVBackbone forward (see the section comment above).

    Args:
        x: (B, Ci, H, W) float32/float64, the BEV map (spatial_features).
        layers: (blocks, deblocks): blocks[i] a list of (weight (Co, Ci, 3, 3), stride, bn weight, bn bias,
            running_mean, running_var), the first with stride s_i (ZeroPad2d(1) + Conv2d s_i), the rest
            stride 1; deblocks[i] = (weight (Ci, Co, s, s), s, bn ...), ConvTranspose2d kernel = stride = s.
        training: batch statistics (running statistics updated in place) or running statistics.
        momentum, eps: BatchNorm2d's.
        constant_regions: in eval mode, compute each constant region once (`_bev_backbone_eval`, the same
            values within rounding); False runs every pixel. Training always runs every pixel.

    Returns:
        out (B, sum Co of the deblocks, H', W') and the cache for `bev_backbone_backward`.
    """
    x = check_float("x", x, shape=(None, None, None, None))
    dt = x.dtype
    blocks, deblocks = layers
    if len(blocks) != len(deblocks) or not blocks:
        raise InputError("layers: expected as many deblocks as blocks (at least one)")
    B, C, H, W = x.shape
    if B == 0 or H == 0 or W == 0:
        raise InputError(f"x: expected a non-empty batch of maps, got shape {tuple(x.shape)}")
    if not training and constant_regions:
        return _bev_backbone_eval(x, layers, momentum, eps)
    # the first layer's input: NCHW zero-padded per channel, (Ci, B (H + 2) Wp + 2)
    src = np.zeros((C, _padded_rows(B, H, W)), dt)
    src[:, :B * (H + 2) * (W + 2)].reshape(C, B, H + 2, W + 2)[:, :, 1:H + 1, 1:W + 1] = x.transpose(1, 0, 2, 3)
    chw = True
    bcaches, dcaches, ups = [], [], []
    h, w = H, W
    for bi, blk in enumerate(blocks):
        lcs = []
        for li, layer in enumerate(blk):
            co = _check_block_layer(bi, li, layer, src.shape[0 if chw else 1], dt)
            wgt, stride, g, b, rm, rv = layer
            ci = wgt.shape[1]
            if stride == 1 and chw:
                # the first layer: 9 tap GEMMs straight from the zero-padded NCHW input (no channels-last copy)
                wt = np.ascontiguousarray(wgt.transpose(2, 3, 1, 0)).reshape(9, ci, co)
                y = _conv_taps(src, chw, wt, B * (h + 2) * (w + 2) - 2 * (w + 2), w + 2, dt)
                geo = _Geo(B, h, w, (h + 2) * (w + 2), w + 2, 0)
                ho, wo = h, w
            else:
                if chw:  # a strided first layer: gather from a channels-last copy of the padded input
                    src = np.ascontiguousarray(src.T)
                    chw = False
                ho, wo = (h + 2 - 3) // stride + 1, (w + 2 - 3) // stride + 1
                wt = np.ascontiguousarray(wgt.transpose(2, 3, 1, 0)).reshape(9 * ci, co)
                y = np.empty((B * ho * wo, co), dt)
                step = _im2row_tile_rows(ci, ho, wo)
                rows = _scratch("bev_rows", step * wo * 9 * ci, dt)
                for bb in range(B):
                    img = src[bb * (h + 2) * (w + 2):(bb + 1) * (h + 2) * (w + 2)].reshape(h + 2, w + 2, ci)
                    for y0 in range(0, ho, step):
                        y1 = min(ho, y0 + step)
                        r = rows[:(y1 - y0) * wo * 9 * ci].reshape((y1 - y0) * wo, 9 * ci)
                        _im2row(r, img, y0, y1, 3, 3, stride, stride, 0, 0, 1, 1)
                        # forward: y[q] = rows[q] @ wt, rows in (ky, kx, ci) order
                        np.matmul(r, wt, out=y[(bb * ho + y0) * wo:(bb * ho + y1) * wo])
                geo = _Geo(B, ho, wo, ho * wo, wo, 0)
            mean, invstd = _bn_statistics(_bev_bn_stats, (y, B, ho, wo, geo.sb, geo.sy, geo.base), co, dt, g, rm, rv,
                                          training, momentum, eps, B * ho * wo)
            dst = _padded_buffer(B, ho, wo, co, dt)
            pg = _padded_geo(B, ho, wo)
            _bev_bn_relu_rows(dst, y, _geo_rows(geo), mean, invstd, g, b, ho, wo, pg.sb, pg.sy, pg.base)
            lcs.append(_BEVLayerCache("taps" if chw else "im2row", src, chw, wt, y, geo, dst, mean, invstd, g,
                                      (h, w), stride, 0))
            src, chw, h, w = dst, False, ho, wo
        bcaches.append(lcs)
        ups.append((src, h, w))
    # deblocks: one GEMM each, the epilogue writes its slice of the NCHW concatenation
    outs = _check_deblocks(deblocks, [(u[0].shape[1], u[1], u[2]) for u in ups], dt)
    out = np.empty((B, sum(o[0] for o in outs), outs[0][1], outs[0][2]), dt)
    c0 = 0
    for di, layer in enumerate(deblocks):
        wgt, s, g, b, rm, rv = layer
        src, h, w = ups[di]
        ci, co = wgt.shape[:2]
        wt = np.ascontiguousarray(wgt.transpose(2, 3, 1, 0)).reshape(s * s * co, ci)  # row (ky*s + kx)*Co + c
        y = wt @ src.T  # (s*s*Co, L) on the padded geometry, channels first for the NCHW epilogue
        pg = _padded_geo(B, h, w)
        args = (y, B, h, w, s, pg.sb, pg.sy, pg.base)
        mean, invstd = _bn_statistics(_bev_up_stats, args, co, dt, g, rm, rv, training, momentum, eps, B * h * w * s * s)
        _bev_up_rows(out, c0, y, _geo_rows(pg), mean, invstd, g, b, h, w, s)
        dcaches.append(_BEVLayerCache("up", src, False, wt, y, pg, None, mean, invstd, g, (h, w), s, c0))
        c0 += co
    return out, BEVCache(bcaches, dcaches, out, x.shape, bool(training))


# ---- eval mode: one row per constant region -------------------------------------------------------
# In eval mode BatchNorm uses stored statistics, so every pixel is independent: a pixel whose whole 3 x 3
# input patch holds one constant vector c (zero padding counting when c = 0) gets the same output as any
# other such pixel. A LiDAR BEV map is mostly empty (KITTI 000000: 96 % of the `paper` map's pixels are
# zero), so each layer computes its non-constant pixels plus one representative constant pixel, in one
# GEMM, and writes the representative's row to the whole constant region. The constant region shrinks by
# one pixel per 3 x 3 layer (and maps through the strides); the deblocks (kernel = stride) keep it.
# The computed rows are the full path's rows (the same patches, one GEMM per tile), so the values equal
# the full path's within the GEMM's rounding (the first layer sums its 9 Ci products in one GEMM where
# the full path sums taps: a different order). The backward recomputes the full path (BEVCache.recompute).


@njit
def _bev_nonzero(nz, x):
    # nz: (B, H, W) bool zeroed; x: (B, C, H, W): nz[b, i, j] = any x[b, :, i, j] != 0 (NaN counts)
    B, C, H, W = x.shape
    for b in range(B):
        for c in range(C):
            for i in range(H):
                for j in range(W):
                    if x[b, c, i, j] != 0:
                        nz[b, i, j] = True


@njit
def _bev_constant_out(m_out, m_in, pad_const, s):
    # m_out: (B, Ho, Wo) bool; m_in: (B, H, W) bool, the input pixels equal to the constant vector.
    # Output (b, oy, ox) reads input (s oy - 1 + ky, s ox - 1 + kx), ky, kx < 3 (padding 1): constant when
    # every read is a constant pixel, or padding while the constant is zero (pad_const)
    B, H, W = m_in.shape
    Ho, Wo = m_out.shape[1], m_out.shape[2]
    for b in range(B):
        for oy in range(Ho):
            for ox in range(Wo):
                ok = True
                for ky in range(3):
                    iy = s * oy - 1 + ky
                    for kx in range(3):
                        ix = s * ox - 1 + kx
                        if 0 <= iy < H and 0 <= ix < W:
                            ok = ok and m_in[b, iy, ix]
                        else:
                            ok = ok and pad_const
                m_out[b, oy, ox] = ok


@njit
def _bev_im2row_at(rows, table, index, base, offs):
    # rows: (n, 9 Ci); table: (T, Ci); base: (n,) padded position of each patch's top-left; offs: (9,).
    # rows[i, k Ci:(k + 1) Ci] = table[index[base[i] + offs[k]]], or table[base[i] + offs[k]] when index is
    # empty (table is the padded buffer itself)
    ci = table.shape[1]
    direct = index.shape[0] == 0
    for i in range(rows.shape[0]):
        for k in range(offs.shape[0]):
            p = base[i] + offs[k]
            r = p if direct else index[p]
            for c in range(ci):
                rows[i, k * ci + c] = table[r, c]


def _constant_rows(m):
    """(computed pixels: the non-constant ones in raster order, then the first constant pixel as the
    representative; rowof: each pixel's row among them; whether there is a representative) of a (B, H, W)
    constant mask."""
    flat = m.ravel()
    act = np.flatnonzero(~flat)
    rowof = np.empty(flat.size, np.int64)
    rowof[act] = np.arange(act.size)
    has_rep = act.size < flat.size
    if has_rep:
        rowof[flat] = act.size
        act = np.append(act, np.argmax(flat))
    return act, rowof, has_rep


def _bev_backbone_eval(x, layers, momentum, eps):
    """bev_backbone in eval mode over the non-constant pixels (the comment above); the same arguments."""
    dt = x.dtype
    blocks, deblocks = layers
    B, C, H, W = x.shape
    # the first layer's input: the non-zero pixels as a table (plus a zero row), indexed on the padded grid
    nz = np.zeros((B, H, W), bool)
    _bev_nonzero(nz, x)
    bi_, ii, jj = np.nonzero(nz)
    table = np.zeros((bi_.size + 1, C), dt)
    table[:bi_.size] = x[bi_, :, ii, jj]
    index = np.full(_padded_rows(B, H, W), bi_.size, np.int64)
    index[_geo_rows(_padded_geo(B, H, W), (bi_ * H + ii) * W + jj)] = np.arange(bi_.size)
    m, pad_const = ~nz, True
    ci, h, w = C, H, W
    counts, ups = [], []
    for bi, blk in enumerate(blocks):
        for li, layer in enumerate(blk):
            co = _check_block_layer(bi, li, layer, ci, dt)
            wgt, stride, g, b, rm, rv = layer
            ho, wo = (h + 2 - 3) // stride + 1, (w + 2 - 3) // stride + 1
            m_out = np.empty((B, ho, wo), bool)
            _bev_constant_out(m_out, m, pad_const, stride)
            act, rowof, has_rep = _constant_rows(m_out)
            # padded position of each computed pixel's patch top-left, input pixel (s oy - 1, s ox - 1)
            base = (act // (ho * wo)) * ((h + 2) * (w + 2)) + stride * ((act // wo) % ho) * (w + 2) + stride * (act % wo)
            offs = np.asarray(_taps(3, w + 2), np.int64)
            wt = np.ascontiguousarray(wgt.transpose(2, 3, 1, 0)).reshape(9 * ci, co)
            y = np.empty((act.size, co), dt)
            step = max(1, BEV_IM2ROW_ELEMENTS // (9 * ci))
            rows = _scratch("bev_rows", min(step, act.size) * 9 * ci, dt)
            for r0 in range(0, act.size, step):
                r1 = min(act.size, r0 + step)
                r = rows[:(r1 - r0) * 9 * ci].reshape(r1 - r0, 9 * ci)
                _bev_im2row_at(r, table, index, base[r0:r1], offs)
                # forward: y[q] = patch(q) @ wt, patches in (ky, kx, ci) order
                np.matmul(r, wt, out=y[r0:r1])
            mean, invstd = _bn_statistics(None, (), co, dt, g, rm, rv, False, momentum, eps, 0)
            dst = _padded_buffer(B, ho, wo, co, dt)
            opg = _padded_geo(B, ho, wo)
            _bev_bn_relu_rows(dst, y, rowof, mean, invstd, g, b, ho, wo, opg.sb, opg.sy, opg.base)
            counts.append((int(act.size), B * ho * wo))
            m = m_out
            # the constant is zero when its representative's output is: then padding counts as constant too
            pad_const = has_rep and not np.any(dst[_geo_rows(opg, act[-1:])])
            table, index, ci, h, w = dst, np.empty(0, np.int64), co, ho, wo
        ups.append((table, m, h, w))
    outs = _check_deblocks(deblocks, [(u[0].shape[1], u[2], u[3]) for u in ups], dt)
    out = np.empty((B, sum(o[0] for o in outs), outs[0][1], outs[0][2]), dt)
    c0 = 0
    for (wgt, s, g, b, rm, rv), (src, m, h, w) in zip(deblocks, ups):
        ci, co = wgt.shape[:2]
        act, rowof, _ = _constant_rows(m)
        pos = _geo_rows(_padded_geo(B, h, w), act)
        wt = np.ascontiguousarray(wgt.transpose(2, 3, 1, 0)).reshape(s * s * co, ci)  # row (ky*s + kx)*Co + c
        y = wt @ src[pos].T  # (s*s*Co, n) channels first for the NCHW epilogue
        mean, invstd = _bn_statistics(None, (), co, dt, g, rm, rv, False, momentum, eps, 0)
        _bev_up_rows(out, c0, y, rowof, mean, invstd, g, b, h, w, s)
        counts.append((int(act.size), B * h * w))
        c0 += co
    return out, BEVCache([], [], out, x.shape, False, recompute=(x, layers, momentum, eps), rows=counts)


def bev_backbone_backward(dout: np.ndarray, cache: BEVCache):
    """(dx (B, Ci, H, W), (block grads, deblock grads)) for dout of the output's shape; every grad is
    (d conv weight (its layout), d bn weight, d bn bias), in the order of `layers`."""
    out = cache.out
    dt = out.dtype
    dout = np.ascontiguousarray(check_float("dout", dout, shape=out.shape, dtype=dt))
    if cache.recompute is not None:
        # the eval path keeps one row per constant region: redo the forward over every pixel for the caches the
        # backward reads (the same values within rounding; the layers as they are now)
        x, layers, momentum, eps = cache.recompute
        _, cache = bev_backbone(x, layers, training=False, momentum=momentum, eps=eps, constant_regions=False)
        out = cache.out
    training = cache.training
    B = out.shape[0]
    # deblocks: d of each block's last activation (padded buffers)
    dacts = []
    dgrads = []
    for dc in cache.deblocks:
        h, w = dc.in_hw
        s = dc.stride
        co = dc.mean.shape[0]
        ci = dc.src.shape[1]
        dg = np.zeros(dc.y.shape, dt)
        dw = np.zeros(co, dt)
        db = np.zeros(co, dt)
        _bev_up_backward(dg, dw, db, dout, out, dc.c0, dc.y, dc.mean, dc.invstd, dc.weight, training,
                         B, h, w, s, dc.geo.sb, dc.geo.sy, dc.geo.base)
        # forward: y = wt @ src^T
        dwt = dg @ dc.src  # (s*s*Co, Ci)
        dacts.append(dg.T @ dc.wt)  # (L, Ci)
        dgrads.append((np.ascontiguousarray(dwt.reshape(s, s, co, ci).transpose(3, 2, 0, 1)), dw, db))
    bgrads = [None] * len(cache.blocks)
    carry = None  # d of the previous block's output, from the next block's first layer
    for bi in reversed(range(len(cache.blocks))):
        d = dacts[bi] if carry is None else dacts[bi] + carry
        grads = []
        for lc in reversed(cache.blocks[bi]):
            co = lc.mean.shape[0]
            dy = np.zeros(lc.y.shape, dt)
            dw = np.zeros(co, dt)
            db = np.zeros(co, dt)
            g = lc.geo
            pg = _padded_geo(B, g.H, g.W)
            _bev_bn_relu_backward(dy, dw, db, d, lc.dst, lc.y, lc.mean, lc.invstd, lc.weight, training,
                                  B, g.H, g.W, g.sb, g.sy, g.base, pg.sb, pg.sy, pg.base)
            h, w = lc.in_hw
            if lc.kind == "taps":
                d, dwt = _conv_taps_backward(dy, lc.src, lc.chw, lc.wt, w + 2, dt)
                ci = lc.wt.shape[1]
                dweight = np.ascontiguousarray(dwt.reshape(3, 3, ci, co).transpose(3, 2, 0, 1))
            else:
                ci = lc.wt.shape[0] // 9
                ho, wo = g.H, g.W
                d = np.zeros(lc.src.shape, dt)
                dwt = np.zeros(lc.wt.shape, dt)
                step = _im2row_tile_rows(ci, ho, wo)
                rows = _scratch("bev_rows", step * wo * 9 * ci, dt)
                drows = _scratch("bev_drows", step * wo * 9 * ci, dt)
                for bb in range(B):
                    sl = slice(bb * (h + 2) * (w + 2), (bb + 1) * (h + 2) * (w + 2))
                    img = lc.src[sl].reshape(h + 2, w + 2, ci)
                    dimg = d[sl].reshape(h + 2, w + 2, ci)
                    for y0 in range(0, ho, step):  # tiles in order: deterministic
                        y1 = min(ho, y0 + step)
                        n = (y1 - y0) * wo
                        r = rows[:n * 9 * ci].reshape(n, 9 * ci)
                        dr = drows[:n * 9 * ci].reshape(n, 9 * ci)
                        _im2row(r, img, y0, y1, 3, 3, lc.stride, lc.stride, 0, 0, 1, 1)
                        dyb = dy[(bb * ho + y0) * wo:(bb * ho + y1) * wo]
                        # forward: y = rows @ wt
                        _gemm_acc(r.T, dyb, dwt, True)
                        np.matmul(dyb, lc.wt.T, out=dr)
                        _row2im(dimg, dr, y0, y1, 3, 3, lc.stride, lc.stride, 0, 0, 1, 1)
                dweight = np.ascontiguousarray(dwt.reshape(3, 3, ci, co).transpose(3, 2, 0, 1))
            grads.append((dweight, dw, db))
        bgrads[bi] = grads[::-1]
        carry = d
    # d is the gradient of the first layer's input buffer
    Bx, C, H, W = cache.x_shape
    first = cache.blocks[0][0]
    if first.chw:
        dx = d[:, :Bx * (H + 2) * (W + 2)].reshape(C, Bx, H + 2, W + 2)[:, :, 1:H + 1, 1:W + 1].transpose(1, 0, 2, 3)
    else:
        dx = d[:Bx * (H + 2) * (W + 2)].reshape(Bx, H + 2, W + 2, C)[:, 1:H + 1, 1:W + 1].transpose(0, 3, 1, 2)
    return np.ascontiguousarray(dx), (bgrads, dgrads)
