"""Golden cases of ops.local_agg: dense 3 x 3 and upstream's 5x5 dilated taps on a 3-RoI raster.

Bounds for a port: the forward copies feature rows (or 0) into tap slots ('exact', 0); the gradient
is a scatter-add of dout slots into feature rows, the sum model per row (any order)."""

import numpy as np

from ...ops.local_agg import TAPS_5X5_DILATE, local_aggregate, local_aggregate_backward, taps_dense
from ..bound_models import envelope_bounds, exact_bound
from ..envelope import Env, scatter_add
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    out, cache = local_aggregate(ins["in/features"], ins["in/cells"], ins["in/taps"])
    return {"out/out": out, "out/nbr": cache.nbr, "grad/features": local_aggregate_backward(ins["in/dout"], cache)}


def _bounds(ins, outs, **_):
    f, dout, nbr = ins["in/features"], ins["in/dout"], outs["out/nbr"]
    n, c = f.shape
    d = dout.reshape(nbr.shape + (c,))  # out[n, t * C + c]
    valid = nbr >= 0
    g = scatter_add(Env(d[valid], dtype=dout.dtype), nbr[valid], n)
    res = envelope_bounds({"grad/features": g}, "scatter-add of dout tap slots (sum model per row, any order)")
    res["out/out"] = exact_bound(outs["out/out"], "a gather of feature rows into tap slots (0 where empty)")
    return res


def _case(rng, n, c, n_rois, h, w, taps, dtype):
    roi = rng.integers(0, n_rois, n)
    cells = np.stack([roi * h + rng.integers(0, h, n), rng.integers(0, w, n)], axis=1).astype(np.int64)
    features = bell(rng, (n, c)).astype(dtype)
    taps = np.asarray(taps, np.int64)
    out, _ = local_aggregate(features, cells, taps)  # only for dout's shape
    return {"in/features": features, "in/cells": cells, "in/taps": taps, "in/dout": bell(rng, out.shape).astype(dtype)}


_PARAMS = {"n": 24, "c": 2, "n_rois": 3, "h": 5, "w": 5}


@register("local_agg", "dense3_f64", op="local_aggregate", seed=21, params=_PARAMS, compute=_compute,
          bounds=_bounds)
def _dense3_f64(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, taps_dense(3), np.float64)


@register("local_agg", "dilate5_f64", op="local_aggregate", seed=22, params=_PARAMS, compute=_compute,
          bounds=_bounds)
def _dilate5_f64(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, TAPS_5X5_DILATE, np.float64)


@register("local_agg", "dilate5_f32", op="local_aggregate", seed=23, dtype="float32", params=_PARAMS,
          compute=_compute, bounds=_bounds)
def _dilate5_f32(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, TAPS_5X5_DILATE, np.float32)
