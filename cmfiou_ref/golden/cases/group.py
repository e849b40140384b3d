"""Golden cases of ops.group (a gather and its scatter-add backward, fixed order: exact).

Bounds for a port: the gather copies input rows ('exact', 0); the gradient is a scatter-add of dout
rows, the sum model per destination row (any order)."""

import numpy as np

from ...ops.group import group_points, group_points_backward
from ..bound_models import envelope_bounds, exact_bound
from ..envelope import Env, scatter_add
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    out, cache = group_points(ins["in/features"], ins["in/idx"])
    return {"out/out": out, "grad/features": group_points_backward(ins["in/dout"], cache)}


def _bounds(ins, outs, **_):
    dout, idx = ins["in/dout"], ins["in/idx"]
    d = Env(dout.reshape(-1, dout.shape[2]), dtype=dout.dtype)
    g = scatter_add(d, idx.reshape(-1), ins["in/features"].shape[0])
    res = envelope_bounds({"grad/features": g}, "scatter-add of dout rows (sum model per row, any order)")
    res["out/out"] = exact_bound(outs["out/out"], "a gather of input rows")
    return res


def _inputs(rng, n, c, m, s, dtype):
    features = bell(rng, (n, c)).astype(dtype)
    idx = rng.integers(0, n, size=(m, s)).astype(np.int64)
    return {"in/features": features, "in/idx": idx, "in/dout": bell(rng, (m, s, c)).astype(dtype)}


@register("group", "random_f64", seed=1, params={"n": 12, "c": 3, "m": 5, "s": 4}, compute=_compute,
          bounds=_bounds)
def _random_f64(rng, n, c, m, s):
    return _inputs(rng, n, c, m, s, np.float64)


@register("group", "random_f32", seed=2, dtype="float32", params={"n": 12, "c": 3, "m": 5, "s": 4},
          compute=_compute, bounds=_bounds)
def _random_f32(rng, n, c, m, s):
    return _inputs(rng, n, c, m, s, np.float32)
