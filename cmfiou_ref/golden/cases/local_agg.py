"""Golden cases of ops.local_agg: dense 3 x 3 and upstream's 5x5 dilated taps on a 3-RoI raster."""

import numpy as np

from ...ops.local_agg import TAPS_5X5_DILATE, local_aggregate, local_aggregate_backward, taps_dense
from ..registry import register


def _case(rng, n, c, n_rois, h, w, taps, dtype):
    roi = rng.integers(0, n_rois, n)
    cells = np.stack([roi * h + rng.integers(0, h, n), rng.integers(0, w, n)], axis=1).astype(np.int64)
    features = rng.standard_normal((n, c)).astype(dtype)
    out, cache = local_aggregate(features, cells, taps)
    dout = rng.standard_normal(out.shape).astype(dtype)
    return {"in/features": features, "in/cells": cells, "in/taps": np.asarray(taps, np.int64), "in/dout": dout,
            "out/out": out, "out/nbr": cache.nbr, "grad/features": local_aggregate_backward(dout, cache)}


_PARAMS = {"n": 24, "c": 2, "n_rois": 3, "h": 5, "w": 5}


@register("local_agg", "dense3_f64", op="local_aggregate", seed=21, params=_PARAMS)
def _dense3_f64(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, taps_dense(3), np.float64)


@register("local_agg", "dilate5_f64", op="local_aggregate", seed=22, params=_PARAMS)
def _dilate5_f64(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, TAPS_5X5_DILATE, np.float64)


@register("local_agg", "dilate5_f32", op="local_aggregate", seed=23, dtype="float32", params=_PARAMS)
def _dilate5_f32(rng, n, c, n_rois, h, w):
    return _case(rng, n, c, n_rois, h, w, TAPS_5X5_DILATE, np.float32)
