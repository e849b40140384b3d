"""Golden cases of ops.interp: bilinear sampling (map and position gradients) and scatter-mean / gather.

Bounds for a port ('envelope'): the bilinear weights are products of the fractions (x - floor x
rounds for negative x), an output a sum of up to 4 weighted taps (any order), the map gradient a
scatter-add of weighted dout, the position gradient a sum over channels of dout times tap differences;
scatter-mean is a per-site sum (any order) / count, the gather a copy of the site row, their gradients
dsite / count and a scatter-add."""

import numpy as np

from ...ops.interp import (bilinear_sample, bilinear_sample_backward, gather_2d, gather_2d_backward,
                           scatter_mean_2d, scatter_mean_2d_backward)
from ..bound_models import envelope_bounds
from ..envelope import Env, broadcast, esum, scatter_add, stack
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


def _bounds_bilinear(ins, outs, **_):
    fmap, xy, dout = ins["in/feature_map"], ins["in/xy"], ins["in/dout"]
    c, h, w = fmap.shape
    m = xy.shape[0]
    x, y = xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)
    inside = ~((x < -1) | (x >= w) | (y < -1) | (y >= h))
    fx, fy = np.floor(x), np.floor(y)
    ax, ay = Env(xy[:, 0], dtype=xy.dtype) - fx, Env(xy[:, 1], dtype=xy.dtype) - fy
    x0, y0 = fx.astype(np.int64), fy.astype(np.int64)
    wts, taps, pos = [], [], []
    for dy, dx, wt in ((0, 0, (1.0 - ay) * (1.0 - ax)), (0, 1, (1.0 - ay) * ax), (1, 0, ay * (1.0 - ax)),
                       (1, 1, ay * ax)):
        xi, yi = x0 + dx, y0 + dy
        ok = inside & (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        f = np.where(ok[:, None], fmap[:, np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)].T, 0.0)  # (M, C)
        wts.append(wt.where(ok))
        taps.append(Env(f, dtype=fmap.dtype))
        pos.append((np.clip(yi, 0, h - 1) * w + np.clip(xi, 0, w - 1), ok))
    out = stack([broadcast(wt.reshape(m, 1), (m, c)) * f for wt, f in zip(wts, taps)], 0).sum(0)
    g = Env(dout, dtype=dout.dtype)
    parts = []
    for wt, (p, ok) in zip(wts, pos):
        src = broadcast(wt.reshape(m, 1), (m, c)) * g
        parts.append(scatter_add(src[ok], p[ok], h * w))
    dmap = esum(parts) if len(parts) > 1 else parts[0]
    dmap = dmap.transpose(1, 0).reshape(c, h, w)
    f00, f01, f10, f11 = taps
    one_ax, one_ay = broadcast((1.0 - ax).reshape(m, 1), (m, c)), broadcast((1.0 - ay).reshape(m, 1), (m, c))
    axb, ayb = broadcast(ax.reshape(m, 1), (m, c)), broadcast(ay.reshape(m, 1), (m, c))
    gx = (g * (one_ay * (f01 - f00) + ayb * (f11 - f10))).where(inside[:, None]).sum(1)
    gy = (g * (one_ax * (f10 - f00) + axb * (f11 - f01))).where(inside[:, None]).sum(1)
    dxy = stack([gx, gy], 1)
    why = "bilinear weights (products of fractions), sums of up to 4 taps / C channels, scatter-add (any order)"
    return envelope_bounds({"out/out": out, "grad/feature_map": dmap, "grad/xy": dxy}, why)


@register("interp", "bilinear_f64", op="bilinear_sample", seed=11, params={"c": 3, "h": 5, "w": 6, "m": 16},
          compute=_compute_bilinear, bounds=_bounds_bilinear)
def _bilinear_f64(rng, c, h, w, m):
    return _bilinear(rng, c, h, w, m, np.float64)


@register("interp", "bilinear_f32", op="bilinear_sample", seed=12, dtype="float32",
          params={"c": 3, "h": 5, "w": 6, "m": 16}, compute=_compute_bilinear, bounds=_bounds_bilinear)
def _bilinear_f32(rng, c, h, w, m):
    return _bilinear(rng, c, h, w, m, np.float32)


def _compute_scatter(ins, n_i, n_j, **_):
    site, upix, inverse, cache = scatter_mean_2d(ins["in/features"], ins["in/pix"], (n_i, n_j))
    back, gcache = gather_2d(site, inverse)
    return {"out/site_features": site, "out/unique_pix": upix, "out/inverse": inverse, "out/gathered": back,
            "grad/features": scatter_mean_2d_backward(ins["in/dsite"], cache),
            "grad/site_features": gather_2d_backward(ins["in/dgathered"], gcache)}


def _bounds_scatter(ins, outs, **_):
    f, inv = ins["in/features"], outs["out/inverse"].reshape(-1)
    u = outs["out/site_features"].shape[0]
    cnt = np.bincount(inv, minlength=u).astype(np.float64)[:, None]
    site = scatter_add(Env(f), inv, u) / cnt
    dfeat = Env(ins["in/dsite"][inv]) / cnt[inv]
    dsite = scatter_add(Env(ins["in/dgathered"]), inv, u)
    why = "per-site sum (any order) / count, a gather of site rows, dsite / count, a scatter-add"
    return envelope_bounds({"out/site_features": site, "out/gathered": site[inv], "grad/features": dfeat,
                            "grad/site_features": dsite}, why)


@register("interp", "scatter_mean_gather_f64", op="scatter_mean_2d", seed=13, compute=_compute_scatter,
          bounds=_bounds_scatter, params={"v": 24, "c": 3, "n_i": 4, "n_j": 3})
def _scatter_mean_f64(rng, v, c, n_i, n_j):
    features = bell(rng, (v, c))
    pix = np.stack([rng.integers(0, 2, v), rng.integers(0, n_i, v), rng.integers(0, n_j, v)], axis=1).astype(np.int32)
    n_sites = len(np.unique(pix, axis=0))
    return {"in/features": features, "in/pix": pix, "in/dsite": bell(rng, (n_sites, c)),
            "in/dgathered": bell(rng, (v, c))}
