"""Golden cases of ops.attention: the cross-attention of the third refinement stage (L = 3).

The linear maps run through BLAS and the position embedding through numpy's sin / cos (CPU-dispatched
SIMD), so both cases are exact=False with the 'envelope' bound: the whole forward and backward
(linear maps, position embedding with a 4-ulp allowance for sin / cos, scores, softmax with a 4-ulp
allowance for exp, the weighted sum, the out-projection) modelled as in golden.envelope. inv_freq is a
stored input (1 / 10000^(k / Dp), computed with Python's scalar power, the same on every CPU)."""

import numpy as np

from ...ops.attention import POS_DIM, cross_attention, cross_attention_backward
from ..envelope import Env, broadcast, concat, linear, linear_backward
from ..inputs import bell
from ..bound_models import env_inputs, envelope_bounds
from ..registry import register

_NAMES = ["q_weight", "k_weight", "v_weight", "in_proj_weight", "in_proj_bias", "out_proj_weight", "out_proj_bias"]
_TRIG_ULPS = 4.0  # numpy's SIMD sin / cos / exp and libm are within 4 ulp (numpy documents <= 4 ulp)


def _compute(ins, heads, **_):
    ws = [ins["in/" + n] for n in _NAMES]
    out, cache = cross_attention(ins["in/inputs"], None, *ws, ins["in/inv_freq"], num_heads=heads)
    g = cross_attention_backward(ins["in/dout"], cache)
    res = {"out/out": out, "out/attention_weights": cache.a, "grad/inputs": g.inputs}
    for n in _NAMES:
        res["grad/" + n] = getattr(g, n)
    return res


def _bounds(ins, outs, L, r, e, heads, **_):
    dt = ins["in/inputs"].dtype
    X = env_inputs(ins, dt)
    x, E, R, H = X["in/inputs"], e, r, heads
    hd = E // H
    Wq, Wk, Wv, Wi, bi, Wo, bo = (X["in/" + n] for n in _NAMES)
    # pos(p) = [sin(p inv_freq), cos(p inv_freq)], p = 1..L, in the inputs' dtype
    arg = Env(np.arange(1, L + 1, dtype=np.float64)[:, None], dtype=dt) * X["in/inv_freq"][None, :]
    pos = concat([arg.sin(_TRIG_ULPS), arg.cos(_TRIG_ULPS)], axis=1)  # (L, Dp)
    dp = pos.shape[1]
    xk = concat([x, broadcast(pos[:, None, :], (L, R, dp))], axis=2)
    xq = concat([x[L - 1], broadcast(pos[L - 1][None, :], (R, dp))], axis=1)
    Qa, Ka, Va = linear(xq, Wq), linear(xk, Wk), linear(xk, Wv)
    Wiq, Wik, Wiv = Wi[:E], Wi[E:2 * E], Wi[2 * E:]
    q, k, v = linear(Qa, Wiq, bi[:E]), linear(Ka, Wik, bi[E:2 * E]), linear(Va, Wiv, bi[2 * E:])
    scale = Env.rounded(np.sqrt(1.0 / hd), dt)
    qs = (q * scale).reshape(R, H, hd)
    k4, v4 = k.reshape(L, R, H, hd), v.reshape(L, R, H, hd)
    s = (qs[None] * k4).sum(3)  # (L, R, H)
    top = np.argmax(s.v, axis=0)
    m = s[top, np.arange(R)[:, None], np.arange(H)[None, :]]
    ex = (s - m[None]).exp(_TRIG_ULPS)
    a = ex / ex.sum(0)[None]  # (L, R, H)
    o = (a[..., None] * v4).sum(0)  # (R, H, hd)
    att = linear(o.reshape(R, E), Wo, bo)
    res = {"out/out": concat([att, x[L - 1]], axis=1), "out/attention_weights": a.transpose(1, 2, 0)}
    dout = X["in/dout"]
    do, dWo, dbo = linear_backward(dout[:, :E], o.reshape(R, E), Wo)
    do4 = do.reshape(R, H, hd)
    da = (do4[None] * v4).sum(3)  # (L, R, H)
    dv = a[..., None] * do4[None]
    dot = (a * da).sum(0)
    ds = a * (da - dot[None])
    dqs = (ds[..., None] * k4).sum(0)
    dk = ds[..., None] * qs[None]
    dq = dqs.reshape(R, E) * scale
    dQa, dWiq, dbiq = linear_backward(dq, Qa, Wiq)
    dKa, dWik, dbik = linear_backward(dk.reshape(L, R, E), Ka, Wik)
    dVa, dWiv, dbiv = linear_backward(dv.reshape(L, R, E), Va, Wiv)
    dxq, dWq, _ = linear_backward(dQa, xq, Wq)
    dxk1, dWk, _ = linear_backward(dKa, xk, Wk)
    dxk2, dWv, _ = linear_backward(dVa, xk, Wv)
    dinp = dxk1[..., :E] + dxk2[..., :E]
    last = (dinp[L - 1] + (dout[:, E:] + dxq[:, :E]))[None]
    res["grad/inputs"] = concat([dinp[:L - 1], last], axis=0) if L > 1 else last
    res.update({"grad/q_weight": dWq, "grad/k_weight": dWk, "grad/v_weight": dWv,
                "grad/in_proj_weight": concat([dWiq, dWik, dWiv], axis=0),
                "grad/in_proj_bias": concat([dbiq, dbik, dbiv], axis=0),
                "grad/out_proj_weight": dWo, "grad/out_proj_bias": dbo})
    return envelope_bounds(res, "BLAS linear maps, sin / cos position embedding and softmax exp (4 ulp each), "
                                "score and weighted sums in any order")


def _inputs(rng, L, r, e, dtype):
    shapes = [(e, e + POS_DIM)] * 3 + [(3 * e, e), (3 * e,), (e, e), (e,)]
    ins = {"in/" + n: bell(rng, s, 0.3).astype(dtype) for n, s in zip(_NAMES, shapes)}
    ins["in/inputs"] = bell(rng, (L, r, e)).astype(dtype)
    ins["in/inv_freq"] = np.array([1.0 / (10000.0 ** (k / POS_DIM)) for k in range(0, POS_DIM, 2)]).astype(dtype)
    ins["in/dout"] = bell(rng, (r, 2 * e)).astype(dtype)
    return ins


@register("attention", "stage3_f64", op="cross_attention", seed=31, exact=False, compute=_compute, bounds=_bounds,
          params={"L": 3, "r": 4, "e": 16, "heads": 4})
def _stage3_f64(rng, L, r, e, heads):
    return _inputs(rng, L, r, e, np.float64)


@register("attention", "stage2_f32", op="cross_attention", seed=32, dtype="float32", exact=False,
          compute=_compute, bounds=_bounds, params={"L": 2, "r": 3, "e": 8, "heads": 4})
def _stage2_f32(rng, L, r, e, heads):
    return _inputs(rng, L, r, e, np.float32)
