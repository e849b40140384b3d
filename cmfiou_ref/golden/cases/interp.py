"""Golden cases of ops.interp: bilinear sampling (map and position gradients) and scatter-mean / gather."""

import numpy as np

from ...ops.interp import (bilinear_sample, bilinear_sample_backward, gather_2d, gather_2d_backward,
                           scatter_mean_2d, scatter_mean_2d_backward)
from ..inputs import bell
from ..registry import register


def _compute_bilinear(ins, **_):
    out, cache = bilinear_sample(ins["in/feature_map"], ins["in/xy"])
    dmap, dxy = bilinear_sample_backward(ins["in/dout"], cache)
    return {"out/out": out, "grad/feature_map": dmap, "grad/xy": dxy}


def _bilinear(rng, c, h, w, m, dtype):
    fmap = bell(rng, (c, h, w)).astype(dtype)
    # integer part in [-1, W] x [-1, H] (border taps outside), fraction kept off the kinks
    xy = np.stack([rng.integers(-1, w + 1, m) + rng.uniform(0.1, 0.9, m),
                   rng.integers(-1, h + 1, m) + rng.uniform(0.1, 0.9, m)], axis=1).astype(dtype)
    return {"in/feature_map": fmap, "in/xy": xy, "in/dout": bell(rng, (m, c)).astype(dtype)}


@register("interp", "bilinear_f64", op="bilinear_sample", seed=11, params={"c": 3, "h": 5, "w": 6, "m": 16},
          compute=_compute_bilinear)
def _bilinear_f64(rng, c, h, w, m):
    return _bilinear(rng, c, h, w, m, np.float64)


@register("interp", "bilinear_f32", op="bilinear_sample", seed=12, dtype="float32",
          params={"c": 3, "h": 5, "w": 6, "m": 16}, compute=_compute_bilinear)
def _bilinear_f32(rng, c, h, w, m):
    return _bilinear(rng, c, h, w, m, np.float32)


def _compute_scatter(ins, n_i, n_j, **_):
    site, upix, inverse, cache = scatter_mean_2d(ins["in/features"], ins["in/pix"], (n_i, n_j))
    back, gcache = gather_2d(site, inverse)
    return {"out/site_features": site, "out/unique_pix": upix, "out/inverse": inverse, "out/gathered": back,
            "grad/features": scatter_mean_2d_backward(ins["in/dsite"], cache),
            "grad/site_features": gather_2d_backward(ins["in/dgathered"], gcache)}


@register("interp", "scatter_mean_gather_f64", op="scatter_mean_2d", seed=13, compute=_compute_scatter,
          params={"v": 24, "c": 3, "n_i": 4, "n_j": 3})
def _scatter_mean_f64(rng, v, c, n_i, n_j):
    features = bell(rng, (v, c))
    pix = np.stack([rng.integers(0, 2, v), rng.integers(0, n_i, v), rng.integers(0, n_j, v)], axis=1).astype(np.int32)
    n_sites = len(np.unique(pix, axis=0))
    return {"in/features": features, "in/pix": pix, "in/dsite": bell(rng, (n_sites, c)),
            "in/dgathered": bell(rng, (v, c))}
