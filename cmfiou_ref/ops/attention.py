"""Cross-attention over refinement iterations (paper Eq. 4), as upstream's CrossAttention builds it.

Math, for every RoI r independently (seq-first layout as upstream: inputs (L, R, E)):
    pos(p)   = [sin(p * inv_freq), cos(p * inv_freq)],  inv_freq = 1 / 10000^(arange(0, Dp, 2) / Dp)
    xk[l]    = [inputs[l], pos(l + 1)]          (keys / values: the shared group, stages 0..L-1)
    xq       = [query, pos(L)]                  (the query: the current stage, at position L)
    Q = xq Wq^T,  K = xk Wk^T,  V = xk Wv^T     (Q_linear / K_linear / V_linear: (E, E + Dp), no bias)
    nn.MultiheadAttention(E, H), dropout 0:
        q = Q Wi_q^T + bi_q,  k = K Wi_k^T + bi_k,  v = V Wi_v^T + bi_v   (in_proj_weight (3E, E), in_proj_bias)
        per head h (head_dim hd = E / H, columns h*hd .. (h+1)*hd):
            s[l] = (q_h * sqrt(1 / hd)) . k_h[l]          (torch scales q, not the product)
            a = softmax_l(s)  = exp(s - max s) / sum exp(s - max s)
            o_h = sum_l a[l] v_h[l]
        att = o Wo^T + bo                                   (out_proj)
    out = [att, query]                          (E + E; upstream concatenates the current feature)

Mirrors TED / VirConv / CMF-IoU `CrossAttention(hidden_dim=256, pos=True, head=4)` with
`PositionalEmbedding(8)` (upstream_spec.md §4.4); weights are the upstream state_dict tensors
`Q_linear.weight`, `K_linear.weight`, `V_linear.weight`, `att.in_proj_weight`, `att.in_proj_bias`,
`att.out_proj.weight`, `att.out_proj.bias`, `pos_en.inv_freq`.

Shape letters: L keys (stages so far, L = i + 1 at stage i), R RoIs, E features (256), Dp position
features (8), H heads (4). The position embedding and inv_freq are constants (no gradient).

Backward: gradients for `inputs` (all stages), `query` and every weight. Upstream's query is the same
tensor as inputs[L-1]; pass `query=None` to use inputs[L-1] and get its gradient folded into
dinputs[L-1] (the caller does not add anything).

Edge rules: R = 0 gives (0, 2E) outputs and zero weight gradients; L and E must be >= 1; E must divide by H;
NaN / inf raise ValueError naming the argument. The softmax subtracts the per-row max, so large scores
do not overflow. The attention core (O(R L E) work, small beside the O(R E^2) linear maps, which run
in BLAS) is a serial loop over RoIs, so results are bit-identical for any NUMBA_NUM_THREADS.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from .._jit import njit
from ..checks import InputError, check_float, check_scalar
from .dense import linear, linear_backward

POS_DIM = 8
"""Upstream's pos_dim."""


def default_inv_freq(pos_dim: int = POS_DIM, dtype=np.float64) -> np.ndarray:
    """inv_freq = 1 / 10000^(arange(0, pos_dim, 2) / pos_dim) (upstream's `pos_en.inv_freq` buffer).

    Upstream builds the buffer in float32, so a converted checkpoint holds the float32 rounding
    (0.10000000149...); pass the checkpoint's buffer to reproduce it exactly in float64.
    """
    pos_dim = check_scalar("pos_dim", pos_dim, low=2, integer=True)
    return (1.0 / (10000.0 ** (np.arange(0.0, pos_dim, 2.0) / pos_dim))).astype(dtype)


def positional_embedding(positions: np.ndarray, inv_freq: np.ndarray) -> np.ndarray:
    """[sin(p * inv_freq), cos(p * inv_freq)] for each position p: (P,) -> (P, 2 * len(inv_freq)).

    Non-differentiable (constant inputs). The product runs in inv_freq's dtype, as torch.ger does.
    """
    inv_freq = check_float("inv_freq", inv_freq, shape=(None,))
    positions = check_float("positions", np.asarray(positions, dtype=inv_freq.dtype), shape=(None,))
    arg = positions[:, None] * inv_freq[None, :]
    return np.concatenate([np.sin(arg), np.cos(arg)], axis=1)


@njit
def _mha_core_forward(o, a, qs, k, v):
    # o: (R, H, hd), a: (R, H, L) softmax weights, qs: (R, H, hd) scaled queries, k/v: (L, R, H, hd)
    L, R, H, hd = k.shape
    for r in range(R):
        for h in range(H):
            m = qs[r, h, 0] * 0
            for l in range(L):
                s = qs[r, h, 0] * 0
                for d in range(hd):
                    s += qs[r, h, d] * k[l, r, h, d]
                a[r, h, l] = s
                if l == 0 or s > m:
                    m = s
            tot = m * 0
            for l in range(L):
                e = np.exp(a[r, h, l] - m)  # max-subtraction: e <= 1
                a[r, h, l] = e
                tot += e
            for l in range(L):
                a[r, h, l] = a[r, h, l] / tot
            for d in range(hd):
                acc = a[r, h, 0] * 0
                for l in range(L):
                    acc += a[r, h, l] * v[l, r, h, d]
                o[r, h, d] = acc


@njit
def _mha_core_backward(dqs, dk, dv, do, a, qs, k, v):
    # dqs: (R, H, hd), dk/dv: (L, R, H, hd), all zeroed; do: (R, H, hd), a: (R, H, L); qs, k, v as forward
    L, R, H, hd = k.shape
    for r in range(R):
        for h in range(H):
            da = np.empty(L, dtype=a.dtype)
            for l in range(L):
                acc = a[r, h, l] * 0
                for d in range(hd):
                    # forward: o[r, h, d] = sum_l a[r, h, l] * v[l, r, h, d]
                    acc += do[r, h, d] * v[l, r, h, d]
                    dv[l, r, h, d] += a[r, h, l] * do[r, h, d]
                da[l] = acc
            dot = a[r, h, 0] * 0
            for l in range(L):
                dot += a[r, h, l] * da[l]
            for l in range(L):
                # forward: a = softmax_l(s)  ->  ds = a * (da - sum_l a * da)
                ds = a[r, h, l] * (da[l] - dot)
                for d in range(hd):
                    # forward: s[r, h, l] = sum_d qs[r, h, d] * k[l, r, h, d]
                    dqs[r, h, d] += ds * k[l, r, h, d]
                    dk[l, r, h, d] += ds * qs[r, h, d]


class CrossAttentionCache(NamedTuple):
    q_cache: tuple  # linear caches: Q_linear, K_linear, V_linear, in-projection q/k/v, out_proj
    k_cache: tuple
    v_cache: tuple
    iq_cache: tuple
    ik_cache: tuple
    iv_cache: tuple
    out_cache: tuple
    a: np.ndarray  # (R, H, L) attention weights
    qs: np.ndarray  # (R, H, hd) scaled projected queries
    k: np.ndarray  # (L, R, H, hd)
    v: np.ndarray  # (L, R, H, hd)
    scale: float
    E: int
    query_from_inputs: bool


class CrossAttentionGrads(NamedTuple):
    inputs: np.ndarray  # (L, R, E)
    query: Optional[np.ndarray]  # (R, E); None when query was inputs[L-1] (folded into inputs)
    q_weight: np.ndarray
    k_weight: np.ndarray
    v_weight: np.ndarray
    in_proj_weight: np.ndarray
    in_proj_bias: np.ndarray
    out_proj_weight: np.ndarray
    out_proj_bias: np.ndarray


def cross_attention(inputs: np.ndarray, query: Optional[np.ndarray], q_weight: np.ndarray, k_weight: np.ndarray,
                    v_weight: np.ndarray, in_proj_weight: np.ndarray, in_proj_bias: np.ndarray,
                    out_proj_weight: np.ndarray, out_proj_bias: np.ndarray, inv_freq: Optional[np.ndarray] = None,
                    *, num_heads: int = 4):
    """Upstream CrossAttention(inputs, Q_in) followed by the concatenation with the query feature.

    Args:
        inputs: (L, R, E) the shared features of stages 0..L-1 (seq-first), float32/float64.
        query: (R, E) the current stage's feature, or None for inputs[L-1] (upstream's case).
        q_weight, k_weight, v_weight: (E, E + Dp) Q_linear / K_linear / V_linear weights (no bias).
        in_proj_weight: (3E, E), in_proj_bias: (3E,) nn.MultiheadAttention's in-projection (q, k, v rows).
        out_proj_weight: (E, E), out_proj_bias: (E,).
        inv_freq: (Dp / 2,) the position embedding's frequencies; default `default_inv_freq()`.
        num_heads: H (upstream 4).

    Returns:
        out (R, 2E) = [attention output, query] and the cache for `cross_attention_backward`.
    """
    inputs = check_float("inputs", inputs, shape=(None, None, None))
    L, R, E = inputs.shape
    dt = inputs.dtype
    if L < 1:
        raise InputError(f"inputs: expected at least one stage (L >= 1), got shape {tuple(inputs.shape)}")
    if E < 1:
        raise InputError(f"inputs: expected at least one feature (E >= 1), got shape {tuple(inputs.shape)}")
    query_from_inputs = query is None
    query = inputs[L - 1] if query is None else check_float("query", query, shape=(R, E), dtype=dt)
    H = check_scalar("num_heads", num_heads, low=1, integer=True)
    if E % H:
        raise InputError(f"num_heads: expected a divisor of E = {E}, got {H}")
    if inv_freq is None:
        inv_freq = default_inv_freq(dtype=dt)
    inv_freq = check_float("inv_freq", inv_freq, shape=(None,), dtype=dt)
    dp = 2 * inv_freq.shape[0]
    for name, w in (("q_weight", q_weight), ("k_weight", k_weight), ("v_weight", v_weight)):
        check_float(name, w, shape=(E, E + dp), dtype=dt)
    check_float("in_proj_weight", in_proj_weight, shape=(3 * E, E), dtype=dt)
    check_float("in_proj_bias", in_proj_bias, shape=(3 * E,), dtype=dt)
    check_float("out_proj_weight", out_proj_weight, shape=(E, E), dtype=dt)
    check_float("out_proj_bias", out_proj_bias, shape=(E,), dtype=dt)

    try:
        return _cross_attention(inputs, query, q_weight, k_weight, v_weight, in_proj_weight, in_proj_bias,
                                out_proj_weight, out_proj_bias, inv_freq, H, query_from_inputs)
    except InputError as e:  # the inner linear maps validate their (intermediate) inputs
        raise InputError(f"inputs: finite inputs overflow {dt} inside the attention ({e})") from None


def _cross_attention(inputs, query, q_weight, k_weight, v_weight, in_proj_weight, in_proj_bias, out_proj_weight,
                     out_proj_bias, inv_freq, H, query_from_inputs):
    L, R, E = inputs.shape
    dt = inputs.dtype
    dp = 2 * inv_freq.shape[0]
    pos = positional_embedding(np.arange(1, L + 1), inv_freq).astype(dt)  # (L, Dp): positions 1..L
    xk = np.concatenate([inputs, np.broadcast_to(pos[:, None, :], (L, R, dp))], axis=2)  # (L, R, E + Dp)
    xq = np.concatenate([query, np.broadcast_to(pos[L - 1], (R, dp))], axis=1)  # (R, E + Dp), position L
    Qa, q_cache = linear(xq, q_weight)
    Ka, k_cache = linear(xk, k_weight)
    Va, v_cache = linear(xk, v_weight)
    q, iq_cache = linear(Qa, in_proj_weight[:E], in_proj_bias[:E])
    k, ik_cache = linear(Ka, in_proj_weight[E:2 * E], in_proj_bias[E:2 * E])
    v, iv_cache = linear(Va, in_proj_weight[2 * E:], in_proj_bias[2 * E:])
    hd = E // H
    scale = float(np.sqrt(1.0 / hd))
    qs = np.ascontiguousarray((q * dt.type(scale)).reshape(R, H, hd))
    k4 = np.ascontiguousarray(k.reshape(L, R, H, hd))
    v4 = np.ascontiguousarray(v.reshape(L, R, H, hd))
    o = np.empty((R, H, hd), dtype=dt)
    a = np.empty((R, H, L), dtype=dt)
    _mha_core_forward(o, a, qs, k4, v4)
    att, out_cache = linear(o.reshape(R, E), out_proj_weight, out_proj_bias)
    out = np.concatenate([att, query], axis=1)
    return out, CrossAttentionCache(q_cache, k_cache, v_cache, iq_cache, ik_cache, iv_cache, out_cache, a, qs, k4,
                                    v4, scale, E, query_from_inputs)


def attention_weights(cache: CrossAttentionCache) -> np.ndarray:
    """The softmax weights (R, H, L) of a forward pass (torch's per-head attn weights, unaveraged)."""
    return cache.a


def cross_attention_backward(dout: np.ndarray, cache: CrossAttentionCache) -> CrossAttentionGrads:
    """Gradients of sum(out * dout) for dout (R, 2E): inputs, query and every weight (a NamedTuple)."""
    L, R, H, hd = cache.k.shape
    E = cache.E
    dt = cache.a.dtype
    dout = check_float("dout", dout, shape=(R, 2 * E), dtype=dt)
    # forward: out = [att, query]
    datt = np.ascontiguousarray(dout[:, :E])
    dquery = dout[:, E:].copy()
    # forward: att = o Wo^T + bo
    do, dWo, dbo = linear_backward(datt, cache.out_cache)
    dqs = np.zeros((R, H, hd), dtype=dt)
    dk = np.zeros((L, R, H, hd), dtype=dt)
    dv = np.zeros((L, R, H, hd), dtype=dt)
    _mha_core_backward(dqs, dk, dv, np.ascontiguousarray(do.reshape(R, H, hd)), cache.a, cache.qs, cache.k, cache.v)
    # forward: qs = q * scale
    dq = dqs.reshape(R, E) * dt.type(cache.scale)
    dQa, dWiq, dbiq = linear_backward(dq, cache.iq_cache)
    dKa, dWik, dbik = linear_backward(dk.reshape(L, R, E), cache.ik_cache)
    dVa, dWiv, dbiv = linear_backward(dv.reshape(L, R, E), cache.iv_cache)
    # forward: Q = xq Wq^T, K = xk Wk^T, V = xk Wv^T; xq = [query, pos], xk = [inputs, pos]
    dxq, dWq, _ = linear_backward(dQa, cache.q_cache)
    dxk1, dWk, _ = linear_backward(dKa, cache.k_cache)
    dxk2, dWv, _ = linear_backward(dVa, cache.v_cache)
    dinputs = dxk1[..., :E] + dxk2[..., :E]
    dquery += dxq[:, :E]
    if cache.query_from_inputs:
        dinputs[L - 1] += dquery
        dquery = None
    return CrossAttentionGrads(dinputs, dquery, dWq, dWk, dWv, np.concatenate([dWiq, dWik, dWiv], axis=0),
                               np.concatenate([dbiq, dbik, dbiv]), dWo, dbo)
