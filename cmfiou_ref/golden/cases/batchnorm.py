"""Golden cases of ops.batchnorm: BatchNorm1d training (with the running-statistics update) and
BatchNorm2d in eval and training mode (numba kernels, fixed-order reductions: exact).

The channels are well spread (standard deviation ~2 around 0.5), so the training-mode statistics are
well conditioned.

Bounds for a port ('envelope', cmfiou_ref.golden.envelope): mean and biased variance as sums over the
M values of a channel (any order), invstd = 1 / sqrt(var + eps), xhat, the affine map, the running
statistics with the momentum constants rounded to the dtype, and the backward sums and formula of
ops.batchnorm, each operation with its rounding."""

import numpy as np

from ...ops.batchnorm import batch_norm, batch_norm2d, batch_norm_backward
from ..bound_models import envelope_bounds
from ..envelope import Env, broadcast
from ..inputs import bell
from ..registry import register


def _compute(ins, training, momentum, eps, **_):
    x = ins["in/x"]
    rm, rv = ins["in/running_mean"].copy(), ins["in/running_var"].copy()
    op = batch_norm2d if x.ndim == 4 else batch_norm
    out, cache = op(x, ins["in/weight"], ins["in/bias"], rm, rv, training=training, momentum=momentum, eps=eps)
    dx, dw, db = batch_norm_backward(ins["in/dout"], cache)
    return {"out/out": out, "out/running_mean": rm, "out/running_var": rv, "grad/x": dx, "grad/weight": dw,
            "grad/bias": db}


def _bounds(ins, outs, training, momentum, eps, **_):
    x = ins["in/x"]
    dt = x.dtype
    c = x.shape[1]
    # (C, M) views: channel first, the M = N or B * H * W values of a channel along axis 1
    to_cm = (lambda a: a.T) if x.ndim == 2 else (lambda a: a.transpose(1, 0, 2, 3).reshape(c, -1))
    xc, doc = Env(to_cm(x), dtype=dt), Env(to_cm(ins["in/dout"]), dtype=dt)
    m = xc.shape[1]
    w, b = Env(ins["in/weight"], dtype=dt).reshape(c, 1), Env(ins["in/bias"], dtype=dt).reshape(c, 1)
    rm, rv = Env(ins["in/running_mean"], dtype=dt), Env(ins["in/running_var"], dtype=dt)
    mom, one_mom = Env.rounded(momentum, dt), Env.rounded(1.0 - momentum, dt)
    if training:
        mean = xc.sum(1) / float(m)
        d = xc - broadcast(mean.reshape(c, 1), xc.shape)
        var = (d * d).sum(1) / float(m)
        run_mean = mom * mean + one_mom * rm
        run_var = mom * (var * Env.rounded(m / (m - 1), dt)) + one_mom * rv
    else:
        mean, var, run_mean, run_var = rm, rv, rm, rv
        d = xc - broadcast(mean.reshape(c, 1), xc.shape)
    invstd = (1.0 / (var + Env.rounded(eps, dt)).sqrt()).cast(dt).reshape(c, 1)
    xhat = d * broadcast(invstd, d.shape)
    out = broadcast(w, d.shape) * xhat + broadcast(b, d.shape)
    sd, sdh = doc.sum(1), (doc * xhat).sum(1)
    g = broadcast(w * invstd, d.shape)
    if training:
        inner = (doc - broadcast((sd / float(m)).reshape(c, 1), d.shape)
                 - xhat * broadcast((sdh / float(m)).reshape(c, 1), d.shape))
        dx = g * inner
    else:
        dx = g * doc
    back = (lambda a: a.transpose(1, 0)) if x.ndim == 2 else (
        lambda a: a.reshape(c, x.shape[0], *x.shape[2:]).transpose(1, 0, 2, 3))
    why = ("batch statistics as sums over M values (any order), 1 / sqrt(var + eps), xhat, affine, "
           "running statistics with rounded momentum constants; backward sums and formula") if training else \
        "eval: (x - running_mean) * 1 / sqrt(running_var + eps), affine; backward sums and dout * weight * invstd"
    return envelope_bounds({"out/out": back(out), "grad/x": back(dx), "grad/weight": sdh, "grad/bias": sd,
                            "out/running_mean": run_mean, "out/running_var": run_var}, why)


def _inputs(rng, shape, dtype):
    c = shape[1]
    return {"in/x": bell(rng, shape, 2.0, 0.5).astype(dtype), "in/weight": bell(rng, c).astype(dtype),
            "in/bias": bell(rng, c).astype(dtype), "in/running_mean": bell(rng, c).astype(dtype),
            "in/running_var": (rng.random(c) + 0.5).astype(dtype), "in/dout": bell(rng, shape).astype(dtype)}


@register("batchnorm", "bn1d_train_f64", op="batch_norm", seed=21, compute=_compute, bounds=_bounds,
          params={"shape": [9, 4], "training": True, "momentum": 0.1, "eps": 1e-5})
def _bn1d_train(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float64)


@register("batchnorm", "bn2d_train_f64", op="batch_norm2d", seed=22, compute=_compute, bounds=_bounds,
          params={"shape": [2, 3, 4, 5], "training": True, "momentum": 0.01, "eps": 1e-3})
def _bn2d_train(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float64)


@register("batchnorm", "bn2d_eval_f64", op="batch_norm2d", seed=23, compute=_compute, bounds=_bounds,
          params={"shape": [2, 3, 4, 5], "training": False, "momentum": 0.01, "eps": 1e-3})
def _bn2d_eval(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float64)


@register("batchnorm", "bn1d_train_f32", op="batch_norm", seed=24, dtype="float32", compute=_compute,
          bounds=_bounds,
          params={"shape": [12, 3], "training": True, "momentum": 0.01, "eps": 1e-3})
def _bn1d_train_f32(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float32)
