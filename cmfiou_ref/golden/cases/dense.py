"""Golden cases of ops.dense: linear, Conv2d (3x3 s1 / s2 as the BEV blocks), ConvTranspose2d
(k2 s2 and k1 s1 as the deblocks), ReLU and max pooling over the sample axis, and zero padding, mean
pooling, concatenation and dropout (its mask from a Generator of its own) in one exact case.

The linear / conv cases run through BLAS (numpy matmul; OpenBLAS picks its GEMM kernel by CPU and may
order a dot product differently), so they are exact=False with the 'dot' bound: every output and
gradient is a sum of products of one input and one weight, and the same computation on absolute
values gives sum|terms|. The ReLU / max-pool and pad / pool / dropout cases use no BLAS: exact; their
bounds for a port: ReLU + max pooling select stored values and route dout ('exact', 0); the pad / mean /
concat / dropout chain is a few sums, divisions and products ('envelope')."""

import numpy as np

from ...ops import dense as D
from ..inputs import bell
from ..bound_models import dot_bounds, envelope_bounds, exact_bound
from ..envelope import Env, broadcast, concat
from ..registry import register

_WHY = "BLAS GEMM: each element a sum of n products (bias included), any summation order"


def _compute_linear(ins, **_):
    out, cache = D.linear(ins["in/x"], ins["in/weight"], ins["in/bias"])
    dx, dw, db = D.linear_backward(ins["in/dout"], cache)
    return {"out/out": out, "grad/x": dx, "grad/weight": dw, "grad/bias": db}


def _bounds_linear(ins, outs, n, ci, co, **p):
    return dot_bounds(_compute_linear, ins, p, {"out/out": ci + 1, "grad/x": co, "grad/weight": n, "grad/bias": n},
                      ins["in/x"].dtype, _WHY)


@register("dense", "linear_f64", op="linear", seed=11, exact=False, params={"n": 6, "ci": 5, "co": 4},
          compute=_compute_linear, bounds=_bounds_linear)
def _linear_f64(rng, n, ci, co):
    return {"in/x": bell(rng, (n, ci)), "in/weight": bell(rng, (co, ci)), "in/bias": bell(rng, co),
            "in/dout": bell(rng, (n, co))}


def _compute_conv(ins, transposed, stride, padding, **_):
    op, op_b = (D.conv_transpose2d, D.conv_transpose2d_backward) if transposed else (D.conv2d, D.conv2d_backward)
    out, cache = op(ins["in/x"], ins["in/weight"], ins["in/bias"], stride=stride, padding=padding)
    dx, dw, db = op_b(ins["in/dout"], cache)
    return {"out/out": out, "grad/x": dx, "grad/weight": dw, "grad/bias": db}


def _bounds_conv(ins, outs, transposed, b, ci, co, h, w, k, stride, padding, **_):
    ho, wo = outs["out/out"].shape[2:]
    params = {"transposed": transposed, "stride": stride, "padding": padding}
    n = {"out/out": ci * k * k + 1, "grad/x": co * k * k, "grad/weight": b * (h * w if transposed else ho * wo),
         "grad/bias": b * ho * wo}
    return dot_bounds(_compute_conv, ins, params, n, ins["in/x"].dtype, _WHY)


def _conv_inputs(rng, transposed, b, ci, co, h, w, k, stride, padding, dtype):
    x = bell(rng, (b, ci, h, w)).astype(dtype)
    wt = bell(rng, (ci, co, k, k) if transposed else (co, ci, k, k)).astype(dtype)
    bias = bell(rng, co).astype(dtype)
    if transposed:
        ho, wo = (h - 1) * stride - 2 * padding + k, (w - 1) * stride - 2 * padding + k
    else:
        ho, wo = (h + 2 * padding - k) // stride + 1, (w + 2 * padding - k) // stride + 1
    return {"in/x": x, "in/weight": wt, "in/bias": bias, "in/dout": bell(rng, (b, co, ho, wo)).astype(dtype)}


def _reg_conv(name, seed, op, dtype, **params):
    p = dict(params, transposed=op == "conv_transpose2d")

    def inputs(rng, **kw):
        return _conv_inputs(rng, dtype=np.float32 if dtype == "float32" else np.float64, **kw)

    inputs.__qualname__ = f"dense_{name}"
    register("dense", name, op=op, seed=seed, dtype=dtype, exact=False, params=p, compute=_compute_conv,
             bounds=_bounds_conv)(inputs)


_reg_conv("conv2d_3x3_s1_f64", 12, "conv2d", "float64", b=2, ci=3, co=4, h=7, w=6, k=3, stride=1, padding=1)
_reg_conv("conv2d_3x3_s2_f64", 13, "conv2d", "float64", b=1, ci=3, co=2, h=8, w=7, k=3, stride=2, padding=1)
_reg_conv("conv2d_3x3_s1_f32", 14, "conv2d", "float32", b=1, ci=4, co=3, h=6, w=5, k=3, stride=1, padding=1)
_reg_conv("conv_transpose2d_k2_s2_f64", 15, "conv_transpose2d", "float64", b=2, ci=3, co=2, h=4, w=3, k=2, stride=2,
          padding=0)
_reg_conv("conv_transpose2d_k1_s1_f64", 16, "conv_transpose2d", "float64", b=1, ci=3, co=4, h=3, w=5, k=1, stride=1,
          padding=0)


def _compute_relu_max_pool(ins, **_):
    r, rc = D.relu(ins["in/x"])
    out, pc = D.max_pool(r, 1)
    dx = D.relu_backward(D.max_pool_backward(ins["in/dout"], pc), rc)
    return {"out/out": out, "out/argmax": pc.arg, "grad/x": dx}


def _bounds_relu_max_pool(ins, outs, **_):
    return {"out/out": exact_bound(outs["out/out"], "the max of ReLU'd stored values (a selection)"),
            "grad/x": exact_bound(outs["grad/x"], "dout routed to the arg-max (where positive), 0 elsewhere")}


@register("dense", "relu_max_pool_f64", op="relu+max_pool", seed=17, params={"m": 5, "s": 6, "c": 4},
          compute=_compute_relu_max_pool, bounds=_bounds_relu_max_pool)
def _relu_max_pool(rng, m, s, c):
    # relu then max over the sample axis (the set-abstraction pattern); distinct values, no ties
    x = (rng.permutation(m * s * c).reshape(m, s, c) - m * s * c / 2.0) * 0.1
    return {"in/x": x, "in/dout": bell(rng, (m, c))}


def _compute_pad_pool(ins, p, op_seed, **_):
    # ZeroPad2d(1) (the BEV block head), mean over the channel axis, concatenation with the padded map's
    # column means, inverted dropout with the mask drawn from Generator(op_seed) (rng.random(shape) >= p)
    xp, pc = D.zero_pad2d(ins["in/x"], 1)
    m, mc = D.mean_pool(xp, 1)  # (b, h + 2, w + 2)
    col, cc = D.mean_pool(xp, 2)  # (b, c, w + 2)
    cat, catc = D.concat([m, col], axis=1)  # (b, h + 2 + c, w + 2)
    out, dc = D.dropout(cat, p, np.random.default_rng(op_seed))
    dm, dcol = D.concat_backward(D.dropout_backward(ins["in/dout"], dc), catc)
    dx = D.zero_pad2d_backward(D.mean_pool_backward(dm, mc) + D.mean_pool_backward(dcol, cc), pc)
    return {"out/out": out, "out/keep_scale": dc.scale_mask, "grad/x": dx}


def _bounds_pad_pool(ins, outs, p, **_):
    x, dout = ins["in/x"], ins["in/dout"]
    b, c, h, w = x.shape
    xp = Env(np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1))))  # zero padding: a copy
    m = xp.transpose(0, 2, 3, 1).sum(3) / float(c)  # (b, h + 2, w + 2)
    col = xp.transpose(0, 1, 3, 2).sum(3) / float(h + 2)  # (b, c, w + 2)
    cat = concat([m, col], axis=1)
    keep = outs["out/keep_scale"] != 0
    scale = (1.0 / Env.rounded(1.0 - p, np.float64) if p != 1.0 else Env(0.0))  # 1 / (1 - p), rounded
    scale_mask = broadcast(scale, keep.shape).where(keep)
    out = cat * scale_mask
    dcat = Env(dout) * scale_mask
    dm, dcol = dcat[:, :h + 2], dcat[:, h + 2:]
    dxp = (broadcast((dm / float(c)).reshape(b, 1, h + 2, w + 2), xp.shape)
           + broadcast((dcol / float(h + 2)).reshape(b, c, 1, w + 2), xp.shape))
    why = "zero pad (copy), means over c / h + 2 values (sum model) / n, inverted dropout 1 / (1 - p)"
    return envelope_bounds({"out/out": out, "out/keep_scale": scale_mask, "grad/x": dxp[:, :, 1:-1, 1:-1]}, why)


@register("dense", "pad_mean_pool_concat_dropout_f64", op="zero_pad2d+mean_pool+concat+dropout", seed=18,
          params={"b": 2, "c": 3, "h": 3, "w": 4, "p": 0.25, "op_seed": 19}, compute=_compute_pad_pool,
          bounds=_bounds_pad_pool)
def _pad_pool_concat_dropout(rng, b, c, h, w, p, op_seed):
    return {"in/x": bell(rng, (b, c, h, w)), "in/dout": bell(rng, (b, h + 2 + c, w + 2))}
