"""Golden cases of ops.group (a gather and its scatter-add backward, fixed order: exact)."""

import numpy as np

from ...ops.group import group_points, group_points_backward
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    out, cache = group_points(ins["in/features"], ins["in/idx"])
    return {"out/out": out, "grad/features": group_points_backward(ins["in/dout"], cache)}


def _inputs(rng, n, c, m, s, dtype):
    features = bell(rng, (n, c)).astype(dtype)
    idx = rng.integers(0, n, size=(m, s)).astype(np.int64)
    return {"in/features": features, "in/idx": idx, "in/dout": bell(rng, (m, s, c)).astype(dtype)}


@register("group", "random_f64", seed=1, params={"n": 12, "c": 3, "m": 5, "s": 4}, compute=_compute)
def _random_f64(rng, n, c, m, s):
    return _inputs(rng, n, c, m, s, np.float64)


@register("group", "random_f32", seed=2, dtype="float32", params={"n": 12, "c": 3, "m": 5, "s": 4},
          compute=_compute)
def _random_f32(rng, n, c, m, s):
    return _inputs(rng, n, c, m, s, np.float32)
