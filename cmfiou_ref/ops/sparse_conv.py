"""Sparse convolution by gather-GEMM-scatter over a rulebook (spconv 2.x `SubMConv3d`, `SparseConv3d`,
`SparseInverseConv3d` and their 2D versions, native algorithm).

Math (pairs (i, o) of kernel offset t from `ops.rulebook`, W reshaped (Co, K, Ci)):

    out[o, co] = bias[co] + sum_t sum_{(i, o) in pairs_t} sum_ci W[co, t, ci] * x[i, ci]
    dx[i, ci]  = sum_t sum_{(i, o) in pairs_t} sum_co W[co, t, ci] * dout[o, co]
    dW[co, t, ci] = sum_{(i, o) in pairs_t} dout[o, co] * x[i, ci]
    dbias[co]  = sum_o dout[o, co]

For an "inverse" rulebook this is spconv's inverse convolution: the same weight index t, pairs swapped,
which equals torch `conv_transpose{2,3}d` with weight W.permute(4, 0, 1, 2, 3) at the active sites.

Shapes: features (V_in, Ci), weight (Co, kz, ky, kx, Ci) (2D: (Co, ky, kx, Ci)), the spconv 2.x layout
that upstream checkpoints use; bias (Co,) or None (upstream convs are bias-free); out (V_out, Co).

Algorithm and determinism: for each kernel offset t in ascending order, gather the input rows of its
pairs into a contiguous block, GEMM the whole block with W[:, t, :]^T in one BLAS call (numpy's own
OpenBLAS through `ops.dense._gemm_acc`; an earlier version ran fixed 128-row chunks, which kept
OpenBLAS on one thread but reached ~9 GFLOP/s against its ~185), and scatter-add the block into the
output rows. Gather and scatter are serial numba kernels (memory-bound; parallel launches between BLAS
calls cost more than they saved on the shared 2-core machine). OpenBLAS splits a GEMM over its output
rows / columns only, never over the reduction, so every output element receives its terms in the fixed
order t = 0, 1, ..., K - 1, each term one dot product over ci, and results do not depend on
NUMBA_NUM_THREADS. OpenBLAS's own thread count can still change them within the dot-product bound (the
kernel a thread runs on its share of the output may sum in another order: `detect`'s KITTI files differ in
the last printed digit between OPENBLAS_NUM_THREADS=1 and 2, measured). The "subm" centre offset is the identity pairing, so its
GEMM reads the input itself and accumulates straight into the output (beta = 1: the same two roundings
as a product block added afterwards while Ci is within one OpenBLAS reduction block). A reduction
axis shorter than 16 (e.g. the 4 raw voxel channels of conv_input) runs one fused
gather-multiply-scatter numba loop instead, where BLAS is slow. The backward runs the same loop with
the transposed weights for dx, and computes dW[:, t, :] as one GEMM over all pairs of offset t.
`_naive` twins loop directly over output sites and kernel offsets, find the
input site by linear search (no rulebook, no BLAS) and are compared with both fast paths in the tests.

Edge rules: V_in = 0 or no pairs gives out = bias broadcast (zeros without bias); Ci or Co = 0 work;
NaN / inf in features, weight or bias are rejected (ValueError naming the argument).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from .._jit import njit
from ..checks import InputError, check_float
from .dense import _gemm_acc
from .rulebook import Rulebook, _kernel_offset


@njit
def _gather_rows(block, x, rows):
    # block: (P, C), x: (N, C), rows: (P,) int64
    C = x.shape[1]
    for p in range(rows.shape[0]):
        r = rows[p]
        for c in range(C):
            block[p, c] = x[r, c]


@njit
def _scatter_add_rows(out, block, rows):
    # out: (N, C), block: (P, C), rows: (P,) int64 distinct (one kernel offset)
    C = out.shape[1]
    for p in range(rows.shape[0]):
        r = rows[p]
        for c in range(C):
            out[r, c] += block[p, c]


@njit
def _gather_gemm_scatter(out, x, w_t, pair_x, pair_out, offset_start):
    """out[pair_out] += x[pair_x] @ w_t[t] for each offset t, fused (for a short reduction axis).

    Like the GEMM path, each pair's dot product over ci is summed first (in the features' dtype) and
    then added to the output row once: adding every product straight into the output row rounds at the
    output's magnitude Ci times per pair, which in float32 was ~1.7x further from the float64 result
    than spconv (up to 2.3e-5 on outputs ~30).
    """
    # out: (N_out, Co), x: (N_x, Ci), w_t: (K, Ci, Co), pair_x / pair_out: (P,) int64, offset_start: (K + 1,)
    K, Ci, Co = w_t.shape
    acc = np.empty(Co, out.dtype)
    for t in range(K):
        for p in range(offset_start[t], offset_start[t + 1]):
            i = pair_x[p]
            o = pair_out[p]
            acc[:] = 0
            for ci in range(Ci):
                v = x[i, ci]
                for co in range(Co):
                    acc[co] += v * w_t[t, ci, co]
            for co in range(Co):
                out[o, co] += acc[co]


# Below this reduction length OpenBLAS sgemm on (P_t, Ci) @ (Ci, Co) blocks is slower than the fused loop
# (measured on this project's 2-core CI machine: Ci = 4 took ~30x longer through BLAS).
_BLAS_MIN_REDUCTION = 16


def _offset_loop(out, x, w_t, pair_x, pair_out, offset_start, identity_offset):
    """out[pair_out] += x[pair_x] @ w_t[t] for each offset t in order (the shared forward / dx loop)."""
    # out: (N_out, Co), x: (N_x, Ci), w_t: (K, Ci, Co), pair_x / pair_out: (P,), offset_start: (K + 1,)
    K = w_t.shape[0]
    if x.shape[1] < _BLAS_MIN_REDUCTION:
        _gather_gemm_scatter(out, x, w_t, pair_x, pair_out, offset_start)
        return
    counts = np.diff(offset_start)
    cap = int(counts.max()) if K else 0
    gathered = np.empty((cap, x.shape[1]), x.dtype)
    product = np.empty((cap, w_t.shape[2]), x.dtype)
    for t in range(K):
        s, e = int(offset_start[t]), int(offset_start[t + 1])
        n = e - s
        if n == 0:
            continue
        if t == identity_offset:  # every row pairs with itself: no gather, no scatter
            _gemm_acc(x, w_t[t], out, True)
            continue
        g = gathered[:n]
        _gather_rows(g, x, pair_x[s:e])
        _gemm_acc(g, w_t[t], product[:n], False)
        _scatter_add_rows(out, product[:n], pair_out[s:e])


@njit
def _find_site(indices, b, site):
    # indices: (V, 1 + D) int64, site: (D,) int64; the row of (b, site) by linear search, or -1
    D = site.shape[0]
    for v in range(indices.shape[0]):
        if indices[v, 0] != b:
            continue
        same = True
        for a in range(D):
            if indices[v, 1 + a] != site[a]:
                same = False
                break
        if same:
            return v
    return -1


@njit
def _naive_partner(site, out_indices, o, t, ksize, stride, padding, dilation, transposed):
    """The partner site of output row o at offset t; False when it is off the stride lattice."""
    # site: (D,) int64 written; out_indices: (V_out, 1 + D) int64
    for a in range(site.shape[0]):
        k = _kernel_offset(t, ksize, a)
        if transposed:
            # inverse: this output o is an input site of the paired conv; i = q * s - p + t * d
            q = out_indices[o, 1 + a] + padding[a] - k * dilation[a]
            if q < 0 or q % stride[a] != 0:
                return False
            site[a] = q // stride[a]
        else:
            # conv / subm: i = o * s - p + t * d
            site[a] = out_indices[o, 1 + a] * stride[a] - padding[a] + k * dilation[a]
    return True


@njit
def _sparse_conv_forward_naive(out, x, w, in_indices, out_indices, ksize, stride, padding, dilation, transposed):
    """Twin of the fast forward: direct loops over output sites, kernel offsets and channels."""
    # out: (V_out, Co) holding the bias (or zeros), x: (V_in, Ci), w: (Co, K, Ci)
    # in_indices: (V_in, 1 + D), out_indices: (V_out, 1 + D) int64; ksize..dilation: (D,) int64
    Co, K, Ci = w.shape
    site = np.empty(ksize.shape[0], np.int64)
    for o in range(out_indices.shape[0]):
        for t in range(K):
            if not _naive_partner(site, out_indices, o, t, ksize, stride, padding, dilation, transposed):
                continue
            i = _find_site(in_indices, out_indices[o, 0], site)
            if i < 0:
                continue
            for co in range(Co):
                acc = 0.0
                for ci in range(Ci):
                    acc += w[co, t, ci] * x[i, ci]
                out[o, co] += acc


@njit
def _sparse_conv_backward_naive(dx, dw, dout, x, w, in_indices, out_indices, ksize, stride, padding, dilation,
                                transposed):
    """Twin of the fast backward (same loops as `_sparse_conv_forward_naive`)."""
    # dx: (V_in, Ci), dw: (Co, K, Ci) zeroed by the caller; dout: (V_out, Co)
    Co, K, Ci = w.shape
    site = np.empty(ksize.shape[0], np.int64)
    for o in range(out_indices.shape[0]):
        for t in range(K):
            if not _naive_partner(site, out_indices, o, t, ksize, stride, padding, dilation, transposed):
                continue
            i = _find_site(in_indices, out_indices[o, 0], site)
            if i < 0:
                continue
            for co in range(Co):
                for ci in range(Ci):
                    # forward: out[o, co] += w[co, t, ci] * x[i, ci]
                    dx[i, ci] += w[co, t, ci] * dout[o, co]
                    dw[co, t, ci] += dout[o, co] * x[i, ci]


class SparseConvCache(NamedTuple):
    features: np.ndarray   # (V_in, Ci)
    weight: np.ndarray     # (Co, K, Ci) contiguous
    weight_shape: tuple    # the caller's (Co, *k, Ci)
    rulebook: Rulebook
    has_bias: bool


def _check_weight(weight, rulebook: Rulebook, ci: int, dtype):
    D = len(rulebook.kernel_size)
    weight = check_float("weight", weight, dtype=dtype)
    want = (None,) + tuple(rulebook.kernel_size) + (ci,)
    if weight.ndim != D + 2 or weight.shape[1:] != want[1:]:
        raise InputError(f"weight: expected shape (Co, {', '.join(str(k) for k in rulebook.kernel_size)}, {ci}) "
                         f"(spconv 2.x layout (Co, *kernel, Ci)), got {tuple(weight.shape)}")
    return weight


def sparse_conv(features: np.ndarray, weight: np.ndarray, rulebook: Rulebook, bias: Optional[np.ndarray] = None,
                naive: bool = False):
    """Apply a sparse convolution given its rulebook ("subm", "conv" or "inverse").

    Args:
        features: (V_in, Ci) float32/float64, rows in the order of rulebook.in_indices.
        weight: (Co, *kernel_size, Ci) of the features' dtype (spconv 2.x layout).
        rulebook: from ops.rulebook.build_rulebook / inverse_rulebook.
        bias: (Co,) or None.
        naive: use the direct-loop twin (tests only).

    Returns:
        out (V_out, Co) in the order of rulebook.out_indices, and the cache for `sparse_conv_backward`.
    """
    if not isinstance(rulebook, Rulebook):
        raise InputError(f"rulebook: expected a Rulebook, got {type(rulebook).__name__}")
    V_in = rulebook.in_indices.shape[0]
    features = check_float("features", features, shape=(V_in, None))
    dtype = features.dtype
    weight = _check_weight(weight, rulebook, features.shape[1], dtype)
    Co, Ci = weight.shape[0], weight.shape[-1]
    K = rulebook.n_offsets
    w = np.ascontiguousarray(weight.reshape(Co, K, Ci))
    x = np.ascontiguousarray(features)
    V_out = rulebook.out_indices.shape[0]
    if bias is not None:
        bias = check_float("bias", bias, shape=(Co,), dtype=dtype)
        out = np.repeat(bias[None, :], V_out, axis=0)
    else:
        out = np.zeros((V_out, Co), dtype)
    if naive:
        _sparse_conv_forward_naive(out, x, w, rulebook.in_indices.astype(np.int64),
                                   rulebook.out_indices.astype(np.int64), *_geometry(rulebook))
    else:
        w_t = np.ascontiguousarray(w.transpose(1, 2, 0))  # (K, Ci, Co)
        _offset_loop(out, x, w_t, rulebook.pair_in, rulebook.pair_out, rulebook.offset_start,
                     K // 2 if rulebook.kind == "subm" else -1)
    return out, SparseConvCache(x, w, tuple(weight.shape), rulebook, bias is not None)


def _geometry(rb: Rulebook):
    i64 = lambda t: np.asarray(t, np.int64)  # noqa: E731
    return (i64(rb.kernel_size), i64(rb.stride), i64(rb.padding), i64(rb.dilation), rb.kind == "inverse")


def sparse_conv_backward(dout: np.ndarray, cache: SparseConvCache, naive: bool = False):
    """Gradients of sum(out * dout): (dfeatures (V_in, Ci), dweight (Co, *k, Ci), dbias (Co,) or None)."""
    rb = cache.rulebook
    x, w = cache.features, cache.weight
    Co, K, Ci = w.shape
    dout = check_float("dout", dout, shape=(rb.out_indices.shape[0], Co), dtype=x.dtype)
    dout = np.ascontiguousarray(dout)
    dx = np.zeros_like(x)
    dw = np.zeros_like(w)
    if naive:
        _sparse_conv_backward_naive(dx, dw, dout, x, w, rb.in_indices.astype(np.int64),
                                    rb.out_indices.astype(np.int64), *_geometry(rb))
    else:
        identity = K // 2 if rb.kind == "subm" else -1
        # forward: out[o] += x[i] @ W[:, t, :]^T  =>  dx[i] += dout[o] @ W[:, t, :]
        _offset_loop(dx, dout, np.ascontiguousarray(w.transpose(1, 0, 2)), rb.pair_out, rb.pair_in, rb.offset_start, identity)
        _weight_grad(dw, dout, x, rb, identity)
    dbias = dout.sum(axis=0) if cache.has_bias else None
    return dx, dw.reshape(cache.weight_shape), dbias


def _weight_grad(dw, dout, x, rb: Rulebook, identity_offset):
    # dw: (Co, K, Ci) zeroed; dout: (V_out, Co); x: (V_in, Ci)
    Co, K, Ci = dw.shape
    counts = rb.pairs_per_offset()
    cap = int(counts.max()) if K else 0
    gx = np.empty((cap, Ci), x.dtype)
    gd = np.empty((cap, Co), x.dtype)
    for t in range(K):
        s, e = int(rb.offset_start[t]), int(rb.offset_start[t + 1])
        n = e - s
        if n == 0:
            continue
        if t == identity_offset:
            xs, ds = x, dout
        else:
            _gather_rows(gx[:n], x, rb.pair_in[s:e])
            _gather_rows(gd[:n], dout, rb.pair_out[s:e])
            xs, ds = gx[:n], gd[:n]
        # forward: out[o, co] += W[co, t, ci] * x[i, ci]  =>  dW[co, t, ci] += dout[o, co] * x[i, ci]
        # (one GEMM over all pairs of t, written straight into dw's zeroed (Co, Ci) slice)
        _gemm_acc(ds.T, xs, dw[:, t, :], False)
