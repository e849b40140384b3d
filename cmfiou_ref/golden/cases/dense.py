"""Golden cases of ops.dense: linear, Conv2d (3x3 s1 / s2 as the BEV blocks), ConvTranspose2d
(k2 s2 and k1 s1 as the deblocks), ReLU and max pooling over the sample axis, and zero padding, mean
pooling, concatenation and dropout (its mask from the case's Generator) in one exact case.

The linear / conv cases run through BLAS (numpy matmul); OpenBLAS picks its GEMM kernel by CPU, and
kernels may order a dot product differently, so those float64 cases are compared within the float64
tolerance (exact=False) instead of bit for bit; on one machine they are bit-identical for any thread
count. The ReLU / max-pool case has no BLAS and stays exact."""

import numpy as np

from ...ops import dense as D
from ..registry import register


def _linear(rng, n, ci, co, dtype):
    x = rng.standard_normal((n, ci)).astype(dtype)
    w = rng.standard_normal((co, ci)).astype(dtype)
    b = rng.standard_normal(co).astype(dtype)
    out, cache = D.linear(x, w, b)
    dout = rng.standard_normal(out.shape).astype(dtype)
    dx, dw, db = D.linear_backward(dout, cache)
    return {"in/x": x, "in/weight": w, "in/bias": b, "in/dout": dout, "out/out": out,
            "grad/x": dx, "grad/weight": dw, "grad/bias": db}


def _conv(rng, transposed, b, ci, co, h, w, k, stride, padding, dtype):
    x = rng.standard_normal((b, ci, h, w)).astype(dtype)
    wt = rng.standard_normal((ci, co, k, k) if transposed else (co, ci, k, k)).astype(dtype)
    bias = rng.standard_normal(co).astype(dtype)
    op, op_b = (D.conv_transpose2d, D.conv_transpose2d_backward) if transposed else (D.conv2d, D.conv2d_backward)
    out, cache = op(x, wt, bias, stride=stride, padding=padding)
    dout = rng.standard_normal(out.shape).astype(dtype)
    dx, dw, db = op_b(dout, cache)
    return {"in/x": x, "in/weight": wt, "in/bias": bias, "in/dout": dout, "out/out": out,
            "grad/x": dx, "grad/weight": dw, "grad/bias": db}


@register("dense", "linear_f64", op="linear", seed=11, exact=False, params={"n": 6, "ci": 5, "co": 4})
def _linear_f64(rng, n, ci, co):
    return _linear(rng, n, ci, co, np.float64)


@register("dense", "conv2d_3x3_s1_f64", op="conv2d", seed=12, exact=False,
          params={"b": 2, "ci": 3, "co": 4, "h": 7, "w": 6, "k": 3, "stride": 1, "padding": 1})
def _conv_s1(rng, **p):
    return _conv(rng, False, dtype=np.float64, **p)


@register("dense", "conv2d_3x3_s2_f64", op="conv2d", seed=13, exact=False,
          params={"b": 1, "ci": 3, "co": 2, "h": 8, "w": 7, "k": 3, "stride": 2, "padding": 1})
def _conv_s2(rng, **p):
    return _conv(rng, False, dtype=np.float64, **p)


@register("dense", "conv2d_3x3_s1_f32", op="conv2d", seed=14, dtype="float32",
          params={"b": 1, "ci": 4, "co": 3, "h": 6, "w": 5, "k": 3, "stride": 1, "padding": 1})
def _conv_f32(rng, **p):
    return _conv(rng, False, dtype=np.float32, **p)


@register("dense", "conv_transpose2d_k2_s2_f64", op="conv_transpose2d", seed=15, exact=False,
          params={"b": 2, "ci": 3, "co": 2, "h": 4, "w": 3, "k": 2, "stride": 2, "padding": 0})
def _deconv_k2(rng, **p):
    return _conv(rng, True, dtype=np.float64, **p)


@register("dense", "conv_transpose2d_k1_s1_f64", op="conv_transpose2d", seed=16, exact=False,
          params={"b": 1, "ci": 3, "co": 4, "h": 3, "w": 5, "k": 1, "stride": 1, "padding": 0})
def _deconv_k1(rng, **p):
    return _conv(rng, True, dtype=np.float64, **p)


@register("dense", "relu_max_pool_f64", op="relu+max_pool", seed=17, params={"m": 5, "s": 6, "c": 4})
def _relu_max_pool(rng, m, s, c):
    # relu then max over the sample axis (the set-abstraction pattern); distinct values, no ties
    x = (rng.permutation(m * s * c).reshape(m, s, c) - m * s * c / 2.0) * 0.1
    r, rc = D.relu(x)
    out, pc = D.max_pool(r, 1)
    dout = rng.standard_normal(out.shape)
    dx = D.relu_backward(D.max_pool_backward(dout, pc), rc)
    return {"in/x": x, "in/dout": dout, "out/out": out, "out/argmax": pc.arg, "grad/x": dx}


@register("dense", "pad_mean_pool_concat_dropout_f64", op="zero_pad2d+mean_pool+concat+dropout", seed=18,
          params={"b": 2, "c": 3, "h": 3, "w": 4, "p": 0.25})
def _pad_pool_concat_dropout(rng, b, c, h, w, p):
    # ZeroPad2d(1) (the BEV block head), mean over the channel axis, concatenation with the padded map's
    # column means, inverted dropout with the mask drawn from the case's Generator (rng.random(shape) >= p)
    x = rng.standard_normal((b, c, h, w))
    xp, pc = D.zero_pad2d(x, 1)
    m, mc = D.mean_pool(xp, 1)  # (b, h + 2, w + 2)
    col, cc = D.mean_pool(xp, 2)  # (b, c, w + 2)
    cat, catc = D.concat([m, col], axis=1)  # (b, h + 2 + c, w + 2)
    out, dc = D.dropout(cat, p, rng)
    dout = rng.standard_normal(out.shape)
    dm, dcol = D.concat_backward(D.dropout_backward(dout, dc), catc)
    dx = D.zero_pad2d_backward(D.mean_pool_backward(dm, mc) + D.mean_pool_backward(dcol, cc), pc)
    return {"in/x": x, "in/dout": dout, "out/out": out, "out/keep_scale": dc.scale_mask, "grad/x": dx}
