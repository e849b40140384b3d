"""Golden cases of ops.set_abstraction: forward and the gradients of sum(out * dout)."""

import numpy as np

from ...ops.set_abstraction import set_abstraction, set_abstraction_backward
from ..registry import register


def _case(rng, n, c, m, nsample, radius, widths, dtype):
    xyz = rng.uniform(-1, 1, size=(n, 3)).astype(dtype)
    features = rng.standard_normal((n, c)).astype(dtype)
    new_xyz = rng.uniform(-0.8, 0.8, size=(m, 3)).astype(dtype)
    new_xyz[-1] = [5, 5, 5]  # an empty ball
    arrays = {"in/xyz": xyz, "in/features": features, "in/new_xyz": new_xyz}
    mlp, ci = [], 3 + c
    for layer, co in enumerate(widths):
        w = (rng.standard_normal((co, ci)) / np.sqrt(ci)).astype(dtype)
        b = (0.1 * rng.standard_normal(co)).astype(dtype)
        arrays[f"in/w{layer}"], arrays[f"in/b{layer}"] = w, b
        mlp.append((w, b))
        ci = co
    out, cache = set_abstraction(xyz, features, new_xyz, radius, nsample, mlp)
    dout = rng.standard_normal(out.shape).astype(dtype)
    g = set_abstraction_backward(dout, cache)
    arrays.update({"in/dout": dout, "out/out": out, "out/idx": cache.idx, "out/count": cache.count,
                   "grad/xyz": g.dxyz, "grad/features": g.dfeatures, "grad/new_xyz": g.dnew_xyz})
    for layer in range(len(widths)):
        arrays[f"grad/w{layer}"], arrays[f"grad/b{layer}"] = g.dweights[layer], g.dbiases[layer]
    return arrays


@register("set_abstraction", "random_f64", seed=31,
          params={"n": 30, "c": 3, "m": 6, "nsample": 5, "radius": 0.8, "widths": [8, 6]})
def _random_f64(rng, n, c, m, nsample, radius, widths):
    return _case(rng, n, c, m, nsample, radius, widths, np.float64)


@register("set_abstraction", "random_f32", seed=32, dtype="float32",
          params={"n": 30, "c": 3, "m": 6, "nsample": 5, "radius": 0.8, "widths": [8, 6]})
def _random_f32(rng, n, c, m, nsample, radius, widths):
    return _case(rng, n, c, m, nsample, radius, widths, np.float32)
