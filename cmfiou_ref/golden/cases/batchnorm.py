"""Golden cases of ops.batchnorm: BatchNorm1d training (with the running-statistics update) and
BatchNorm2d in eval and training mode."""

import numpy as np

from ...ops.batchnorm import batch_norm, batch_norm2d, batch_norm_backward
from ..registry import register


def _case(rng, shape, training, momentum, eps, dtype):
    c = shape[1]
    x = (rng.standard_normal(shape) * 2 + 0.5).astype(dtype)
    w = rng.standard_normal(c).astype(dtype)
    b = rng.standard_normal(c).astype(dtype)
    rm0 = rng.standard_normal(c).astype(dtype)
    rv0 = (rng.random(c) + 0.5).astype(dtype)
    rm, rv = rm0.copy(), rv0.copy()
    op = batch_norm2d if len(shape) == 4 else batch_norm
    out, cache = op(x, w, b, rm, rv, training=training, momentum=momentum, eps=eps)
    dout = rng.standard_normal(shape).astype(dtype)
    dx, dw, db = batch_norm_backward(dout, cache)
    return {"in/x": x, "in/weight": w, "in/bias": b, "in/running_mean": rm0, "in/running_var": rv0, "in/dout": dout,
            "out/out": out, "out/running_mean": rm, "out/running_var": rv,
            "grad/x": dx, "grad/weight": dw, "grad/bias": db}


@register("batchnorm", "bn1d_train_f64", op="batch_norm", seed=21,
          params={"shape": [9, 4], "training": True, "momentum": 0.1, "eps": 1e-5})
def _bn1d_train(rng, shape, training, momentum, eps):
    return _case(rng, tuple(shape), training, momentum, eps, np.float64)


@register("batchnorm", "bn2d_train_f64", op="batch_norm2d", seed=22,
          params={"shape": [2, 3, 4, 5], "training": True, "momentum": 0.01, "eps": 1e-3})
def _bn2d_train(rng, shape, training, momentum, eps):
    return _case(rng, tuple(shape), training, momentum, eps, np.float64)


@register("batchnorm", "bn2d_eval_f64", op="batch_norm2d", seed=23,
          params={"shape": [2, 3, 4, 5], "training": False, "momentum": 0.01, "eps": 1e-3})
def _bn2d_eval(rng, shape, training, momentum, eps):
    return _case(rng, tuple(shape), training, momentum, eps, np.float64)


@register("batchnorm", "bn1d_train_f32", op="batch_norm", seed=24, dtype="float32",
          params={"shape": [12, 3], "training": True, "momentum": 0.01, "eps": 1e-3})
def _bn1d_train_f32(rng, shape, training, momentum, eps):
    return _case(rng, tuple(shape), training, momentum, eps, np.float32)
