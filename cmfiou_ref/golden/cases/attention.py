"""Golden cases of ops.attention: the cross-attention of the third refinement stage (L = 3).

The linear maps run through BLAS (OpenBLAS picks its GEMM kernel by CPU) and the softmax through exp,
so the float64 case is compared within the float64 tolerance (exact=False), not bit for bit across
machines; on one machine it is bit-identical for any thread count."""

import numpy as np

from ...ops.attention import cross_attention, cross_attention_backward, default_inv_freq
from ..registry import register

_NAMES = ["q_weight", "k_weight", "v_weight", "in_proj_weight", "in_proj_bias", "out_proj_weight", "out_proj_bias"]


def _case(rng, L, r, e, heads, dtype):
    shapes = [(e, e + 8)] * 3 + [(3 * e, e), (3 * e,), (e, e), (e,)]
    ws = {n: (rng.standard_normal(s) * 0.3).astype(dtype) for n, s in zip(_NAMES, shapes)}
    x = rng.standard_normal((L, r, e)).astype(dtype)
    out, cache = cross_attention(x, None, *[ws[n] for n in _NAMES], default_inv_freq(dtype=dtype), num_heads=heads)
    dout = rng.standard_normal(out.shape).astype(dtype)
    g = cross_attention_backward(dout, cache)
    arrays = {"in/inputs": x, "in/dout": dout, "out/out": out, "out/attention_weights": cache.a,
              "grad/inputs": g.inputs}
    for n in _NAMES:
        arrays["in/" + n] = ws[n]
        arrays["grad/" + n] = getattr(g, n)
    return arrays


@register("attention", "stage3_f64", op="cross_attention", seed=31, exact=False,
          params={"L": 3, "r": 4, "e": 16, "heads": 4})
def _stage3_f64(rng, L, r, e, heads):
    return _case(rng, L, r, e, heads, np.float64)


@register("attention", "stage2_f32", op="cross_attention", seed=32, dtype="float32",
          params={"L": 2, "r": 3, "e": 8, "heads": 4})
def _stage2_f32(rng, L, r, e, heads):
    return _case(rng, L, r, e, heads, np.float32)
