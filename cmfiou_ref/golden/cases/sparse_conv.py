"""Golden cases of ops.rulebook + ops.sparse_conv: one per convolution kind (tiny grids, batch of 2).

The weight gradient always runs through BLAS (numpy matmul per kernel offset), and the features path
too when the reduction has >= 16 channels (the _blas case), so every case is exact=False with the
'dot' bound (bilinear: the same computation on absolute values gives sum|terms|); the rulebook
(integer arrays) compares exactly."""

import numpy as np

from ...ops.rulebook import build_rulebook, inverse_rulebook
from ...ops.sparse_conv import sparse_conv, sparse_conv_backward
from ..inputs import bell
from ..bound_models import dot_bounds
from ..registry import register


def _rulebook(indices, shape, kernel, stride, padding, subm, inverse):
    rb = build_rulebook(indices, tuple(shape), 2, kernel, subm=subm, stride=stride, padding=padding)
    return inverse_rulebook(rb) if inverse else rb


def _compute(ins, shape, kernel, stride, padding, subm, inverse, bias, **_):
    rb = _rulebook(ins["in/indices"], shape, kernel, stride, padding, subm, inverse)
    out, cache = sparse_conv(ins["in/features"], ins["in/weight"], rb, ins["in/bias"] if bias else None)
    dx, dw, db = sparse_conv_backward(ins["in/dout"], cache)
    res = {"out/out": out, "out/out_indices": rb.out_indices, "out/pair_in": rb.pair_in, "out/pair_out": rb.pair_out,
           "out/offset_start": rb.offset_start, "grad/features": dx, "grad/weight": dw}
    if bias:
        res["grad/bias"] = db
    return res


def _bounds(ins, outs, ci, co, bias, **p):
    K = int(np.prod(ins["in/weight"].shape[1:-1]))
    pairs = int(np.diff(outs["out/offset_start"]).max()) if K else 0
    n = {"out/out": K * ci + int(bias), "grad/features": K * co, "grad/weight": max(pairs, 1)}
    if bias:
        n["grad/bias"] = max(outs["out/out"].shape[0], 1)
    return dot_bounds(_compute, ins, dict(p, ci=ci, co=co, bias=bias), n, ins["in/features"].dtype,
                      "sums of products over the rulebook pairs (gather-GEMM-scatter, BLAS for the weight gradient)")


def _inputs(rng, shape, n, ci, co, kernel, stride, padding, subm, inverse, bias, dtype):
    shape = tuple(shape)
    flat = rng.choice(2 * int(np.prod(shape)), size=n, replace=False)
    indices = np.stack(np.unravel_index(flat, (2,) + shape), axis=1).astype(np.int32)
    rb = _rulebook(indices, shape, kernel, stride, padding, subm, inverse)
    ins = {"in/indices": indices, "in/features": bell(rng, (rb.in_indices.shape[0], ci)).astype(dtype)}
    ins["in/weight"] = bell(rng, (co,) + rb.kernel_size + (ci,)).astype(dtype)
    if bias:
        ins["in/bias"] = bell(rng, co).astype(dtype)
    ins["in/dout"] = bell(rng, (rb.out_indices.shape[0], co)).astype(dtype)
    return ins


_COMMON = {"n": 16, "ci": 3, "co": 4, "bias": False, "inverse": False}


def _reg(name, seed, dtype="float64", **params):
    p = dict(_COMMON, **params)

    def inputs(rng, **kw):
        return _inputs(rng, dtype=np.float32 if dtype == "float32" else np.float64, **kw)

    inputs.__qualname__ = f"sparse_conv_{name}"
    register("sparse_conv", name, seed=seed, dtype=dtype, params=p, exact=False, compute=_compute,
             bounds=_bounds)(inputs)


_reg("subm3d", 1, shape=[4, 5, 4], kernel=3, stride=1, padding=1, subm=True, bias=True)
_reg("conv3d_s2_p1", 2, shape=[5, 6, 5], kernel=3, stride=2, padding=1, subm=False)
_reg("conv3d_s2_p011", 3, shape=[5, 6, 5], kernel=3, stride=2, padding=[0, 1, 1], subm=False)
_reg("conv_out_311_211", 4, shape=[5, 3, 3], kernel=[3, 1, 1], stride=[2, 1, 1], padding=0, subm=False)
_reg("inverse3d_s2_p1", 5, shape=[5, 6, 5], kernel=3, stride=2, padding=1, subm=False, inverse=True)
_reg("subm2d", 6, shape=[6, 7], kernel=3, stride=1, padding=1, subm=True)
_reg("conv2d_s2_p1", 7, shape=[6, 7], kernel=3, stride=2, padding=1, subm=False, bias=True)
_reg("subm3d_blas_f32", 8, dtype="float32", shape=[4, 5, 4], n=20, ci=16, co=16, kernel=3, stride=1, padding=1,
     subm=True)
