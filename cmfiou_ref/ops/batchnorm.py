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

Shape letters: N rows, B batch, C channels, H, W spatial. Images run on a (B, C, S = H*W) view with
channels spread over threads (each written by one iteration). Rows run natively on (N, C) (no transposed
copies): the statistics and the backward sums are serial loops over the rows in index order that keep C
running sums (so every channel's sum has the same order as over the (N, C, 1) view, `_ROWS_AS_VIEW`,
which the tests compare bit for bit), and the element-wise passes are spread over rows (each row written
by one iteration; per element the same operations in the same types). So results are bit-identical for
any NUMBA_NUM_THREADS.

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

from .._jit import njit, pjit, prange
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


@njit
def _bn_stats_rows(mean, var, x):
    # mean: (C,), var: (C,) biased, x: (N, C); per channel the order and types of `_bn_stats` on (N, C, 1)
    N, C = x.shape
    acc = np.zeros(C, np.float64)  # `x[0, c, 0] * 0` in _bn_stats: a float64 zero for either dtype
    for n in range(N):
        for c in range(C):
            acc[c] += x[n, c]
    mu = np.empty(C, np.float64)  # `acc / (B * S)` in _bn_stats is float64 for either dtype (x / int64)
    for c in range(C):
        mu[c] = acc[c] / N
    acc2 = np.zeros(C, np.float64)
    for n in range(N):
        for c in range(C):
            d = x[n, c] - mu[c]
            acc2[c] += d * d
    for c in range(C):
        mean[c] = mu[c]
        var[c] = acc2[c] / N


@njit
def _bn_forward_rows(out, xhat, x, mean, invstd, weight, bias):
    # out: (N, C), xhat: (N, C), x: (N, C), mean/invstd/weight/bias: (C,)
    N, C = x.shape
    for n in range(N):
        for c in range(C):
            h = (x[n, c] - mean[c]) * invstd[c]
            xhat[n, c] = h
            out[n, c] = weight[c] * h + bias[c]


@njit
def _bn_sums_rows(sd, sdh, dout, xhat):
    # sd/sdh: (C,) float64 zeroed (`weight[c] * 0` in _bn_backward is a float64 zero for either dtype);
    # dout/xhat: (N, C); the sums of `_bn_backward` in the same order and types
    N, C = dout.shape
    for n in range(N):
        for c in range(C):
            # forward: out = weight * xhat + bias
            sd[c] += dout[n, c]
            sdh[c] += dout[n, c] * xhat[n, c]


@njit
def _bn_dx_rows(dx, dout, xhat, sd, sdh, invstd, weight, training):
    # dx: (N, C) zeroed; dout/xhat: (N, C); sd/sdh: (C,) the float64 sums; invstd/weight: (C,)
    N, C = dout.shape
    M = N
    for n in range(N):
        for c in range(C):
            g = weight[c] * invstd[c]
            if training:
                # forward: xhat = (x - mean(x)) * invstd(x), mean and biased var over the M values
                dx[n, c] += g * (dout[n, c] - sd[c] / M - xhat[n, c] * (sdh[c] / M))
            else:
                # forward: xhat = (x - running_mean) * invstd(running_var)
                dx[n, c] += g * dout[n, c]


class BatchNormCache(NamedTuple):
    xhat: np.ndarray  # (N, C) for native rows, else the (B, C, S) view-shaped normalised input
    invstd: np.ndarray  # (C,)
    weight: np.ndarray  # (C,)
    shape: tuple  # x's shape
    training: bool
    rows: bool  # rows (N, C) run natively by the `_rows` kernels


def _to_view(a, shape, rows):
    """x-shaped a -> the kernels' layout: (N, C) for native rows, else the (B, C, S) view."""
    a = np.ascontiguousarray(a)
    if rows:
        return a
    if len(shape) == 2:
        return a.reshape(shape[0], shape[1], 1)
    return a.reshape(shape[0], shape[1], shape[2] * shape[3])


def _check_running(name, r, c, dtype, writable):
    r = check_float(name, r, shape=(c,), dtype=dtype)
    if writable and (not r.flags.writeable or not r.flags.c_contiguous):
        raise InputError(f"{name}: expected a writable C-contiguous array (updated in place)")
    return r


_CUMULATIVE = None
"""While `cumulative_statistics()` is active: {id(running_mean): (running_mean, n)}, the batches each BN
has averaged so far (None otherwise: the momentum update)."""


def update_running(running_mean, running_var, mean, unbiased, momentum) -> None:
    """The running statistics' update of one training BN, in place (every BN of the package calls this):
        running <- (1 - momentum) running + momentum batch      (torch's update), or, inside
        `cumulative_statistics()`, the n-th batch of this BN since it began (n = 1, 2, ...):
        running <- running (n - 1) / n + batch / n              (the plain mean of the n batches' statistics).
    """
    if _CUMULATIVE is not None:
        _, n = _CUMULATIVE.get(id(running_mean), (running_mean, 0))
        _CUMULATIVE[id(running_mean)] = (running_mean, n + 1)  # the array is kept: its id stays unique meanwhile
        momentum = 1.0 / (n + 1)
    running_mean[...] = momentum * mean + (1.0 - momentum) * running_mean
    running_var[...] = momentum * unbiased + (1.0 - momentum) * running_var


class cumulative_statistics:
    """Context manager: every training-mode BN's running statistics become the plain mean of the batch
    statistics it sees inside the block, the first batch replacing what was there ("precise BN": the
    population statistics of fixed weights, without the lag of a small momentum; train.precise_bn).
    Not re-entrant; the momentum update is back on exit."""

    def __enter__(self):
        global _CUMULATIVE
        if _CUMULATIVE is not None:
            raise InputError("cumulative_statistics: already active (not re-entrant)")
        _CUMULATIVE = {}
        return self

    def __exit__(self, *exc):
        global _CUMULATIVE
        self.counts = {k: n for k, (_, n) in _CUMULATIVE.items()}
        _CUMULATIVE = None
        return False


_ROWS_AS_VIEW = False
"""Tests only: run rows (N, C) through the image kernels as the (N, C, 1) view (the reference layout
that the native row kernels must reproduce bit for bit)."""


def _batch_norm_view(x, weight, bias, running_mean, running_var, training, momentum, eps):
    shape = x.shape
    rows = len(shape) == 2 and not _ROWS_AS_VIEW
    x3 = _to_view(x, shape, rows)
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
    M = x3.shape[0] if rows else x3.shape[0] * x3.shape[2]
    if training:
        if M <= 1:
            raise InputError(f"x: training batch norm needs more than 1 value per channel, got shape {shape}")
        mean = np.empty(C, dtype=dt)
        var = np.empty(C, dtype=dt)
        (_bn_stats_rows if rows else _bn_stats)(mean, var, x3)
        if not np.isfinite(var).all():  # finite x whose squared deviations overflow x's dtype
            c = int(np.argmin(np.isfinite(var)))
            raise InputError(f"x: the batch variance of channel {c} overflows {dt} (values too large)")
        update_running(running_mean, running_var, mean, var * dt.type(M / (M - 1)), momentum)
    else:
        if np.any(running_var + eps <= 0):
            raise InputError("running_var: expected running_var + eps > 0")
        mean = running_mean
        var = running_var
    invstd = (1.0 / np.sqrt(var + dt.type(eps))).astype(dt)
    out = np.empty(x3.shape, dtype=dt)
    xhat = np.empty(x3.shape, dtype=dt)
    (_bn_forward_rows if rows else _bn_forward)(out, xhat, x3, mean, invstd, weight, bias)
    return out.reshape(shape), BatchNormCache(xhat, invstd, weight, shape, bool(training), rows)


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
    d3 = _to_view(dout, cache.shape, cache.rows)
    C = cache.xhat.shape[1]
    dx = np.zeros(cache.xhat.shape, dtype=dout.dtype)
    dweight = np.zeros(C, dtype=dout.dtype)
    dbias = np.zeros(C, dtype=dout.dtype)
    if cache.rows:
        sd = np.zeros(C, np.float64)
        sdh = np.zeros(C, np.float64)
        _bn_sums_rows(sd, sdh, d3, cache.xhat)
        dbias += sd  # rounded once, as `dbias[c] += sd` in _bn_backward
        dweight += sdh
        _bn_dx_rows(dx, d3, cache.xhat, sd, sdh, cache.invstd, cache.weight, cache.training)
    else:
        _bn_backward(dx, dweight, dbias, d3, cache.xhat, cache.invstd, cache.weight, cache.training)
    return dx.reshape(cache.shape), dweight, dbias


batch_norm2d_backward = batch_norm_backward
