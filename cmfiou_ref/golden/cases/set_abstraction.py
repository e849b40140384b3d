"""Golden cases of ops.set_abstraction: forward and the gradients of sum(out * dout).

The shared MLP runs through BLAS (ops.dense.linear), so both cases are exact=False with the
'envelope' bound: grouping (a subtraction), linear layers, ReLU (1-Lipschitz) and the max over the
samples, forward and backward, modelled as in golden.envelope with the ReLU masks and arg-max of the
computed run. The bound generation asserts that every ReLU pre-activation on a gradient path, and the
gap between the arg-max and the next sample from another point, exceed the bound, so every conforming
implementation takes the same branches (the inputs are chosen so)."""

import math

import numpy as np

from ...ops.set_abstraction import set_abstraction, set_abstraction_backward
from ..envelope import Env, concat, linear, linear_backward, margin_ok, scatter_add
from ..inputs import bell
from ..bound_models import env_inputs, envelope_bounds
from ..registry import register


def _mlp(ins, n_layers):
    return [(ins[f"in/w{layer}"], ins[f"in/b{layer}"]) for layer in range(n_layers)]


def _compute(ins, nsample, radius, widths, **_):
    out, cache = set_abstraction(ins["in/xyz"], ins["in/features"], ins["in/new_xyz"], radius, nsample,
                                 _mlp(ins, len(widths)))
    g = set_abstraction_backward(ins["in/dout"], cache)
    res = {"out/out": out, "out/idx": cache.idx, "out/count": cache.count, "grad/xyz": g.dxyz,
           "grad/features": g.dfeatures, "grad/new_xyz": g.dnew_xyz}
    for layer in range(len(widths)):
        res[f"grad/w{layer}"], res[f"grad/b{layer}"] = g.dweights[layer], g.dbiases[layer]
    return res


def _bounds(ins, outs, widths, **_):
    dt = ins["in/xyz"].dtype
    X = env_inputs(ins, dt)
    idx, count = outs["out/idx"], outs["out/count"]
    n_points = ins["in/xyz"].shape[0]
    M, S = idx.shape
    empty = count == 0
    h = concat([X["in/xyz"][idx] - X["in/new_xyz"][:, None, :], X["in/features"][idx]], axis=2)
    h = h.where(~empty[:, None, None])
    layers = []
    for layer in range(len(widths)):
        z = linear(h, X[f"in/w{layer}"], X[f"in/b{layer}"])
        layers.append((h, z))
        h = z.where(z.v > 0)
    arg = np.argmax(h.v, axis=1)  # (M, C): ties to the lowest sample, as ops.dense.max_pool
    mm, cc = np.meshgrid(np.arange(M), np.arange(h.shape[2]), indexing="ij")
    out = h[mm, arg, cc]
    # the branches on the gradient paths must not flip: max gaps to samples of other points, ReLU margins
    for m in range(M):
        if empty[m]:
            continue
        for c in range(h.shape[2]):
            other = idx[m] != idx[m, arg[m, c]]
            if h.v[m, arg[m, c], c] == 0:  # every sample off: each must stay off in any implementation
                z_last = layers[-1][1]
                margin_ok(z_last.v[m, :, c], z_last.e[m, :, c], f"ReLU of centre {m} channel {c} (all samples off)")
            elif other.any():
                gap = h.v[m, arg[m, c], c] - h.v[m, other, c].max()
                s2 = np.flatnonzero(other)[np.argmax(h.v[m, other, c])]
                margin_ok(gap, h.e[m, arg[m, c], c] + h.e[m, s2, c], f"max-pool gap at centre {m} channel {c}")
    routed = np.zeros((M, S), bool)
    routed[mm, arg] = True
    for _h_in, z in layers:
        margin_ok(z.v[routed], z.e[routed], "ReLU pre-activation on a gradient path")
    dh = Env(np.zeros(h.shape), dtype=dt)
    dh.v[mm, arg, cc] = X["in/dout"].v
    res = {"out/out": out}
    for layer in reversed(range(len(widths))):
        h_in, z = layers[layer]
        dh = dh.where(z.v > 0)
        dh, dw, db = linear_backward(dh, h_in, X[f"in/w{layer}"])
        res[f"grad/w{layer}"], res[f"grad/b{layer}"] = dw, db
    dh = dh.where(~empty[:, None, None])
    drel, dfeat = dh[..., :3], dh[..., 3:]
    res["grad/xyz"] = scatter_add(drel.reshape(M * S, 3), idx.reshape(-1), n_points)
    res["grad/features"] = scatter_add(dfeat.reshape(M * S, dfeat.shape[2]), idx.reshape(-1), n_points)
    res["grad/new_xyz"] = -(drel.sum(1))
    return envelope_bounds(res, "grouping, BLAS linear layers, ReLU and max over the samples (fixed branches)")


def _inputs(rng, n, c, m, widths, dtype):
    xyz = rng.uniform(-1, 1, size=(n, 3)).astype(dtype)
    features = bell(rng, (n, c)).astype(dtype)
    new_xyz = rng.uniform(-0.8, 0.8, size=(m, 3)).astype(dtype)
    new_xyz[-1] = [5, 5, 5]  # an empty ball
    ins = {"in/xyz": xyz, "in/features": features, "in/new_xyz": new_xyz}
    ci = 3 + c
    for layer, co in enumerate(widths):
        ins[f"in/w{layer}"] = (bell(rng, (co, ci)) / math.sqrt(ci)).astype(dtype)
        ins[f"in/b{layer}"] = bell(rng, co, 0.1).astype(dtype)
        ci = co
    ins["in/dout"] = bell(rng, (m, ci)).astype(dtype)
    return ins


@register("set_abstraction", "random_f64", seed=31, exact=False, compute=_compute, bounds=_bounds,
          params={"n": 30, "c": 3, "m": 6, "nsample": 5, "radius": 0.8, "widths": [8, 6]})
def _random_f64(rng, n, c, m, nsample, radius, widths):
    return _inputs(rng, n, c, m, widths, np.float64)


@register("set_abstraction", "random_f32", seed=32, dtype="float32", exact=False, compute=_compute,
          bounds=_bounds, params={"n": 30, "c": 3, "m": 6, "nsample": 5, "radius": 0.8, "widths": [8, 6]})
def _random_f32(rng, n, c, m, nsample, radius, widths):
    return _inputs(rng, n, c, m, widths, np.float32)
