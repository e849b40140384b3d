"""Batch normalisation over rows (BatchNorm1d, sparse-conv BN) and over images (BatchNorm2d).

Math (torch semantics), per channel c over the M = N (rows) or M = B*H*W (images) values x_m:
    training:  mean = sum_m x_m / M,  var = sum_m (x_m - mean)^2 / M   (biased, for normalising)
               running_mean <- (1 - momentum) * running_mean + momentum * mean
               running_var  <- (1 - momentum) * running_var  + momentum * var * M / (M - 1)  (unbiased)
    eval:      mean = running_mean, var = running_var (no update)
    both:      xhat = (x - mean) / sqrt(var + eps),  out = weight * xhat + bias
Backward (training, the statistics depend on x):
    dbias = sum dout, dweight = sum dout * xhat,
    dx = weight * invstd * (dout - dbias / M - xhat * dweight / M)
Backward (eval, constant statistics): dx = dout * weight * invstd; dweight, dbias as above.

Mirrors torch.nn.BatchNorm1d on (N, C) and torch.nn.BatchNorm2d on (B, C, H, W) (upstream: eps 1e-3,
momentum 0.01 in the BEV backbone and spconv blocks; eps 1e-5, momentum 0.1 in the RoI head MLPs).
`num_batches_tracked` is the parameter container's business, not this op's.

Shape letters: N rows, B batch, C channels, H, W spatial. Both forms run the same kernels on a
(B, C, S) view: rows are (N, C, 1) (or, from ROWS_TRANSPOSE_MIN rows on, a (1, C, N) transposed copy,
same summation order), images are (B, C, H*W); every sum runs serially over (b, s) in index order
inside one channel, and channels are spread over threads (each written by one iteration), so results
are bit-identical for any NUMBA_NUM_THREADS.

Edge rules:
    - training needs M > 1 values per channel (torch raises too); ValueError naming `x` otherwise.
    - eval accepts M = 0 (empty output); C = 0 is allowed in both modes.
    - running_mean / running_var are updated IN PLACE in training: they must be writable, C-contiguous
      arrays of x's dtype (ValueError naming them otherwise).
    - NaN / inf anywhere in the inputs raises ValueError naming the argument; so does a training batch
      whose variance overflows the dtype (finite values near the dtype's max), before the running
      statistics are touched.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._jit import pjit, prange
from ..checks import InputError, check_float, check_scalar


@pjit
def _bn_stats(mean, var, x):
    # mean: (C,), var: (C,) biased, x: (B, C, S)
    B, C, S = x.shape
    for c in prange(C):
        acc = x[0, c, 0] * 0
        for b in range(B):
            for s in range(S):
                acc += x[b, c, s]
        mu = acc / (B * S)
        acc2 = mu * 0
        for b in range(B):
            for s in range(S):
                d = x[b, c, s] - mu
                acc2 += d * d
        mean[c] = mu
        var[c] = acc2 / (B * S)


@pjit
def _bn_forward(out, xhat, x, mean, invstd, weight, bias):
    # out: (B, C, S), xhat: (B, C, S), x: (B, C, S), mean/invstd/weight/bias: (C,)
    B, C, S = x.shape
    for c in prange(C):
        for b in range(B):
            for s in range(S):
                h = (x[b, c, s] - mean[c]) * invstd[c]
                xhat[b, c, s] = h
                out[b, c, s] = weight[c] * h + bias[c]


@pjit
def _bn_backward(dx, dweight, dbias, dout, xhat, invstd, weight, training):
    # dx: (B, C, S), dweight/dbias: (C,) all zeroed; dout/xhat: (B, C, S); invstd/weight: (C,)
    B, C, S = dout.shape
    M = B * S
    for c in prange(C):
        sd = weight[c] * 0  # a zero of the data dtype
        sdh = sd
        for b in range(B):
            for s in range(S):
                # forward: out = weight * xhat + bias
                sd += dout[b, c, s]
                sdh += dout[b, c, s] * xhat[b, c, s]
        dbias[c] += sd
        dweight[c] += sdh
        g = weight[c] * invstd[c]
        if training:
            # forward: xhat = (x - mean(x)) * invstd(x), mean and biased var over the M values
            for b in range(B):
                for s in range(S):
                    dx[b, c, s] += g * (dout[b, c, s] - sd / M - xhat[b, c, s] * (sdh / M))
        else:
            # forward: xhat = (x - running_mean) * invstd(running_var)
            for b in range(B):
                for s in range(S):
                    dx[b, c, s] += g * dout[b, c, s]


class BatchNormCache(NamedTuple):
    xhat: np.ndarray  # (B, C, S) view-shaped normalised input
    invstd: np.ndarray  # (C,)
    weight: np.ndarray  # (C,)
    shape: tuple  # x's shape
    training: bool
    rows_transposed: bool  # rows (N, C) were run as the (1, C, N) transposed copy


def _to_view(a, shape, rows_transposed):
    """x-shaped a -> the (B, C, S) kernel view (a copy for transposed rows)."""
    if rows_transposed:
        return np.ascontiguousarray(a.T)[None]
    if len(shape) == 2:
        return np.ascontiguousarray(a).reshape(shape[0], shape[1], 1)
    return np.ascontiguousarray(a).reshape(shape[0], shape[1], shape[2] * shape[3])


def _from_view(a3, shape, rows_transposed):
    """The (B, C, S) kernel view -> an x-shaped C-contiguous array."""
    if rows_transposed:
        return np.ascontiguousarray(a3[0].T)
    return a3.reshape(shape)


def _check_running(name, r, c, dtype, writable):
    r = check_float(name, r, shape=(c,), dtype=dtype)
    if writable and (not r.flags.writeable or not r.flags.c_contiguous):
        raise InputError(f"{name}: expected a writable C-contiguous array (updated in place)")
    return r


ROWS_TRANSPOSE_MIN = 4096
"""Row batches of at least this many rows run as a transposed (1, C, N) copy: each channel's values
are then contiguous (the per-channel loops stream memory instead of striding by C). The summation
order over the rows is the same either way, so the results are bit-identical."""


def _batch_norm_view(x, weight, bias, running_mean, running_var, training, momentum, eps):
    shape = x.shape
    rows_transposed = len(shape) == 2 and shape[0] >= ROWS_TRANSPOSE_MIN
    x3 = _to_view(x, shape, rows_transposed)
    C = x3.shape[1]
    dt = x3.dtype
    weight = check_float("weight", weight, shape=(C,), dtype=dt)
    bias = check_float("bias", bias, shape=(C,), dtype=dt)
    running_mean = _check_running("running_mean", running_mean, C, dt, training)
    running_var = _check_running("running_var", running_var, C, dt, training)
    momentum = check_scalar("momentum", momentum, low=0.0, high=1.0)
    eps = check_scalar("eps", eps, low=0.0, low_inclusive=False)
    if not isinstance(training, (bool, np.bool_)):
        raise InputError(f"training: expected a bool, got {training!r}")
    M = x3.shape[0] * x3.shape[2]
    if training:
        if M <= 1:
            raise InputError(f"x: training batch norm needs more than 1 value per channel, got shape {shape}")
        mean = np.empty(C, dtype=dt)
        var = np.empty(C, dtype=dt)
        _bn_stats(mean, var, x3)
        if not np.isfinite(var).all():  # finite x whose squared deviations overflow x's dtype
            c = int(np.argmin(np.isfinite(var)))
            raise InputError(f"x: the batch variance of channel {c} overflows {dt} (values too large)")
        unbiased = var * dt.type(M / (M - 1))
        running_mean[...] = momentum * mean + (1.0 - momentum) * running_mean
        running_var[...] = momentum * unbiased + (1.0 - momentum) * running_var
    else:
        if np.any(running_var + eps <= 0):
            raise InputError("running_var: expected running_var + eps > 0")
        mean = running_mean
        var = running_var
    invstd = (1.0 / np.sqrt(var + dt.type(eps))).astype(dt)
    out = np.empty(x3.shape, dtype=dt)
    xhat = np.empty(x3.shape, dtype=dt)
    _bn_forward(out, xhat, x3, mean, invstd, weight, bias)
    return _from_view(out, shape, rows_transposed), BatchNormCache(xhat, invstd, weight, shape, bool(training),
                                                                  rows_transposed)


def batch_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, running_mean: np.ndarray,
               running_var: np.ndarray, *, training: bool, momentum: float, eps: float):
    """BatchNorm1d over rows (torch.nn.BatchNorm1d on (N, C); also the sparse-conv BN over voxels).

    Args:
        x: (N, C) float32/float64.
        weight, bias: (C,) the affine parameters, x's dtype.
        running_mean, running_var: (C,) running statistics; updated in place when training.
        training: batch statistics (and running update) if True, running statistics if False.
        momentum: torch's momentum (running = (1 - momentum) * running + momentum * batch).
        eps: added to the variance.

    Returns:
        out (N, C) and the cache for `batch_norm_backward`.
    """
    x = check_float("x", x, shape=(None, None))
    return _batch_norm_view(x, weight, bias, running_mean, running_var, training, momentum, eps)


def batch_norm2d(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, running_mean: np.ndarray,
                 running_var: np.ndarray, *, training: bool, momentum: float, eps: float):
    """BatchNorm2d (torch.nn.BatchNorm2d): statistics over B, H, W per channel; as `batch_norm`.

    Args:
        x: (B, C, H, W) float32/float64; the other arguments as in `batch_norm`.

    Returns:
        out (B, C, H, W) and the cache for `batch_norm_backward` (or its alias `batch_norm2d_backward`).
    """
    x = check_float("x", x, shape=(None, None, None, None))
    return _batch_norm_view(x, weight, bias, running_mean, running_var, training, momentum, eps)


def batch_norm_backward(dout: np.ndarray, cache: BatchNormCache):
    """(dx (x's shape), dweight (C,), dbias (C,)) for dout of x's shape; either mode, either form."""
    dout = check_float("dout", dout, shape=cache.shape, dtype=cache.xhat.dtype)
    d3 = _to_view(dout, cache.shape, cache.rows_transposed)
    C = cache.xhat.shape[1]
    dx = np.zeros(cache.xhat.shape, dtype=dout.dtype)
    dweight = np.zeros(C, dtype=dout.dtype)
    dbias = np.zeros(C, dtype=dout.dtype)
    _bn_backward(dx, dweight, dbias, d3, cache.xhat, cache.invstd, cache.weight, cache.training)
    return _from_view(dx, cache.shape, cache.rows_transposed), dweight, dbias


batch_norm2d_backward = batch_norm_backward
