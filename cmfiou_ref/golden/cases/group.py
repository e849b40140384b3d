"""Golden cases of ops.group."""

import numpy as np

from ...ops.group import group_points, group_points_backward
from ..registry import register


def _case(rng, n, c, m, s, dtype):
    features = rng.standard_normal((n, c)).astype(dtype)
    idx = rng.integers(0, n, size=(m, s)).astype(np.int64)
    out, cache = group_points(features, idx)
    dout = rng.standard_normal(out.shape).astype(dtype)
    return {"in/features": features, "in/idx": idx, "in/dout": dout, "out/out": out,
            "grad/features": group_points_backward(dout, cache)}


@register("group", "random_f64", seed=1, params={"n": 12, "c": 3, "m": 5, "s": 4})
def _random_f64(rng, n, c, m, s):
    return _case(rng, n, c, m, s, np.float64)


@register("group", "random_f32", seed=2, dtype="float32", params={"n": 12, "c": 3, "m": 5, "s": 4})
def _random_f32(rng, n, c, m, s):
    return _case(rng, n, c, m, s, np.float32)
