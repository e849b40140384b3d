"""Golden cases of ops.rulebook + ops.sparse_conv: one per convolution kind (tiny grids, batch of 2)."""

import numpy as np

from ...ops.rulebook import build_rulebook, inverse_rulebook
from ...ops.sparse_conv import sparse_conv, sparse_conv_backward
from ..registry import register


def _case(rng, shape, n, ci, co, kernel, stride, padding, subm, inverse, bias, dtype):
    shape = tuple(shape)
    flat = rng.choice(2 * int(np.prod(shape)), size=n, replace=False)
    indices = np.stack(np.unravel_index(flat, (2,) + shape), axis=1).astype(np.int32)
    rb = build_rulebook(indices, shape, 2, kernel, subm=subm, stride=stride, padding=padding)
    if inverse:
        rb = inverse_rulebook(rb)
    features = rng.standard_normal((rb.in_indices.shape[0], ci)).astype(dtype)
    weight = rng.standard_normal((co,) + rb.kernel_size + (ci,)).astype(dtype)
    b = rng.standard_normal(co).astype(dtype) if bias else None
    out, cache = sparse_conv(features, weight, rb, b)
    dout = rng.standard_normal(out.shape).astype(dtype)
    dx, dw, db = sparse_conv_backward(dout, cache)
    arrays = {"in/indices": indices, "in/features": features, "in/weight": weight, "in/dout": dout,
              "out/out": out, "out/out_indices": rb.out_indices, "out/pair_in": rb.pair_in,
              "out/pair_out": rb.pair_out, "out/offset_start": rb.offset_start,
              "grad/features": dx, "grad/weight": dw}
    if bias:
        arrays["in/bias"] = b
        arrays["grad/bias"] = db
    return arrays


_COMMON = {"n": 16, "ci": 3, "co": 4, "bias": False, "inverse": False}


def _reg(name, seed, dtype="float64", **params):
    p = dict(_COMMON, **params)

    def make(rng, **kw):
        return _case(rng, dtype=np.float32 if dtype == "float32" else np.float64, **kw)

    make.__qualname__ = f"sparse_conv_{name}"
    register("sparse_conv", name, seed=seed, dtype=dtype, params=p)(make)


_reg("subm3d", 1, shape=[4, 5, 4], kernel=3, stride=1, padding=1, subm=True, bias=True)
_reg("conv3d_s2_p1", 2, shape=[5, 6, 5], kernel=3, stride=2, padding=1, subm=False)
_reg("conv3d_s2_p011", 3, shape=[5, 6, 5], kernel=3, stride=2, padding=[0, 1, 1], subm=False)
_reg("conv_out_311_211", 4, shape=[5, 3, 3], kernel=[3, 1, 1], stride=[2, 1, 1], padding=0, subm=False)
_reg("inverse3d_s2_p1", 5, shape=[5, 6, 5], kernel=3, stride=2, padding=1, subm=False, inverse=True)
_reg("subm2d", 6, shape=[6, 7], kernel=3, stride=1, padding=1, subm=True)
_reg("conv2d_s2_p1", 7, shape=[6, 7], kernel=3, stride=2, padding=1, subm=False, bias=True)
_reg("subm3d_blas_f32", 8, dtype="float32", shape=[4, 5, 4], n=20, ci=16, co=16, kernel=3, stride=1, padding=1,
     subm=True)
