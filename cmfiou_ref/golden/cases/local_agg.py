"""Golden cases of ops.local_agg: dense 3 x 3 and upstream's 5x5 dilated taps on a 3-RoI raster."""

import numpy as np

from ...ops.local_agg import TAPS_5X5_DILATE, local_aggregate, local_aggregate_backward, taps_dense
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    out, cache = local_aggregate(ins["in/features"], ins["in/cells"], ins["in/taps"])
    return {"out/out": out, "out/nbr": cache.nbr, "grad/features": local_aggregate_backward(ins["in/dout"], cache)}


def _case(rng, n, c, n_rois, h, w, taps, dtype):
    roi = rng.integers(0, n_rois, n)
    cells = np.stack([roi * h + rng.integers(0, h, n), rng.integers(0, w, n)], axis=1).astype(np.int64)
    features = bell(rng, (n, c)).astype(dtype)
    taps = np.asarray(taps, np.int64)
    out, _ = local_aggregate(features, cells, taps)  # only for dout's shape
    return {"in/features": features, "in/cells": cells, "in/taps": taps, "in/dout": bell(rng, out.shape).astype(dtype)}


_PARAMS = {"n": 24, "c": 2, "n_rois": 3, "h": 5, "w": 5}


@register("local_agg", "dense3_f64", op="local_aggregate", seed=21, params=_PARAMS, compute=_compute)
def _dense3_f64(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, taps_dense(3), np.float64)


@register("local_agg", "dilate5_f64", op="local_aggregate", seed=22, params=_PARAMS, compute=_compute)
def _dilate5_f64(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, TAPS_5X5_DILATE, np.float64)


@register("local_agg", "dilate5_f32", op="local_aggregate", seed=23, dtype="float32", params=_PARAMS,
          compute=_compute)
def _dilate5_f32(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, TAPS_5X5_DILATE, np.float32)
