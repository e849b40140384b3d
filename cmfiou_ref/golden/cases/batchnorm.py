"""Golden cases of ops.batchnorm: BatchNorm1d training (with the running-statistics update) and
BatchNorm2d in eval and training mode (numba kernels, fixed-order reductions: exact).

The channels are well spread (standard deviation ~2 around 0.5), so the training-mode statistics are
well conditioned."""

import numpy as np

from ...ops.batchnorm import batch_norm, batch_norm2d, batch_norm_backward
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


def _inputs(rng, shape, dtype):
    c = shape[1]
    return {"in/x": bell(rng, shape, 2.0, 0.5).astype(dtype), "in/weight": bell(rng, c).astype(dtype),
            "in/bias": bell(rng, c).astype(dtype), "in/running_mean": bell(rng, c).astype(dtype),
            "in/running_var": (rng.random(c) + 0.5).astype(dtype), "in/dout": bell(rng, shape).astype(dtype)}


@register("batchnorm", "bn1d_train_f64", op="batch_norm", seed=21, compute=_compute,
          params={"shape": [9, 4], "training": True, "momentum": 0.1, "eps": 1e-5})
def _bn1d_train(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float64)


@register("batchnorm", "bn2d_train_f64", op="batch_norm2d", seed=22, compute=_compute,
          params={"shape": [2, 3, 4, 5], "training": True, "momentum": 0.01, "eps": 1e-3})
def _bn2d_train(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float64)


@register("batchnorm", "bn2d_eval_f64", op="batch_norm2d", seed=23, compute=_compute,
          params={"shape": [2, 3, 4, 5], "training": False, "momentum": 0.01, "eps": 1e-3})
def _bn2d_eval(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float64)


@register("batchnorm", "bn1d_train_f32", op="batch_norm", seed=24, dtype="float32", compute=_compute,
          params={"shape": [12, 3], "training": True, "momentum": 0.01, "eps": 1e-3})
def _bn1d_train_f32(rng, shape, training, momentum, eps):
    return _inputs(rng, tuple(shape), np.float32)
