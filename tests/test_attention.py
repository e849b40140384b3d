import numpy as np
import pytest

from cmfiou_ref.ops.attention import (attention_weights, cross_attention, cross_attention_backward,
                                      default_inv_freq, positional_embedding)
from cmfiou_ref.testing import gradcheck

WEIGHTS = ["q_weight", "k_weight", "v_weight", "in_proj_weight", "in_proj_bias", "out_proj_weight", "out_proj_bias"]


def _weights(rng, e, dp=8, scale=0.5):
    return {"q_weight": rng.standard_normal((e, e + dp)) * scale, "k_weight": rng.standard_normal((e, e + dp)) * scale,
            "v_weight": rng.standard_normal((e, e + dp)) * scale,
            "in_proj_weight": rng.standard_normal((3 * e, e)) * scale,
            "in_proj_bias": rng.standard_normal(3 * e), "out_proj_weight": rng.standard_normal((e, e)) * scale,
            "out_proj_bias": rng.standard_normal(e)}


def _fns(heads, with_query):
    def run(inp):
        return cross_attention(inp["inputs"], inp.get("query") if with_query else None,
                               *[inp[n] for n in WEIGHTS], num_heads=heads)

    def fwd(inp):
        return {"out": run(inp)[0]}

    def bwd(inp, d):
        g = cross_attention_backward(d["out"], run(inp)[1])._asdict()
        return {k: v for k, v in g.items() if v is not None}

    return fwd, bwd


def test_position_embedding_worked_example():
    inv = default_inv_freq()
    np.testing.assert_allclose(inv, [1.0, 0.1, 0.01, 0.001], rtol=1e-15)
    pe = positional_embedding(np.array([1.0, 2.0]), inv)
    np.testing.assert_allclose(pe[0], np.r_[np.sin([1, 0.1, 0.01, 0.001]), np.cos([1, 0.1, 0.01, 0.001])], rtol=1e-15)
    np.testing.assert_allclose(pe[1, 0], np.sin(2.0), rtol=1e-15)


def test_single_stage_worked_example():
    # L = 1: the softmax weight is 1 for every head, so att = out_proj(in_proj_v(V_linear([x, pos(1)])))
    rng = np.random.default_rng(0)
    e = 8
    w = _weights(rng, e)
    x = rng.standard_normal((1, 3, e))
    out, cache = cross_attention(x, None, *[w[n] for n in WEIGHTS], num_heads=4)
    xk = np.concatenate([x[0], np.tile(positional_embedding(np.array([1.0]), default_inv_freq()), (3, 1))], axis=1)
    v = xk @ w["v_weight"].T @ w["in_proj_weight"][2 * e:].T + w["in_proj_bias"][2 * e:]
    np.testing.assert_allclose(out[:, :e], v @ w["out_proj_weight"].T + w["out_proj_bias"], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(out[:, e:], x[0])  # the current feature is concatenated
    np.testing.assert_array_equal(attention_weights(cache), np.ones((3, 4, 1)))


def test_attention_weights_by_hand():
    # two keys, one head, identity-like maps: weights are softmax of the hand-computed scaled scores
    rng = np.random.default_rng(1)
    e = 4
    w = _weights(rng, e)
    x = rng.standard_normal((2, 1, e))
    out, cache = cross_attention(x, None, *[w[n] for n in WEIGHTS], num_heads=1)
    pos = positional_embedding(np.array([1.0, 2.0]), default_inv_freq())
    xk = np.concatenate([x[:, 0], pos], axis=1)
    q = (xk[1] @ w["q_weight"].T) @ w["in_proj_weight"][:e].T + w["in_proj_bias"][:e]
    k = (xk @ w["k_weight"].T) @ w["in_proj_weight"][e:2 * e].T + w["in_proj_bias"][e:2 * e]
    s = k @ q / np.sqrt(e)
    a = np.exp(s - s.max()) / np.exp(s - s.max()).sum()
    np.testing.assert_allclose(attention_weights(cache)[0, 0], a, rtol=1e-13)


@pytest.mark.parametrize("with_query", [False, True])
def test_gradcheck_full_tiny(with_query):
    rng = np.random.default_rng(2)
    inp = {"inputs": rng.standard_normal((2, 2, 4)), **_weights(rng, 4)}
    if with_query:
        inp["query"] = rng.standard_normal((2, 4))
    fwd, bwd = _fns(2, with_query)
    gradcheck(fwd, bwd, inp, list(inp), mode="full")


def test_gradcheck_projection_realistic():
    # upstream width (E 256, 4 heads), the third stage (L = 3), a few RoIs
    rng = np.random.default_rng(3)
    inp = {"inputs": rng.standard_normal((3, 6, 256)), **_weights(rng, 256, scale=0.06)}
    fwd, bwd = _fns(4, False)
    gradcheck(fwd, bwd, inp, list(inp), mode="projection")


def test_query_none_equals_explicit_query_with_folded_gradient():
    rng = np.random.default_rng(4)
    w = _weights(rng, 8)
    x = rng.standard_normal((3, 5, 8))
    o1, c1 = cross_attention(x, None, *[w[n] for n in WEIGHTS])
    o2, c2 = cross_attention(x, x[2].copy(), *[w[n] for n in WEIGHTS])
    np.testing.assert_array_equal(o1, o2)
    d = rng.standard_normal(o1.shape)
    g1, g2 = cross_attention_backward(d, c1), cross_attention_backward(d, c2)
    assert g1.query is None
    folded = g2.inputs.copy()
    folded[2] += g2.query
    np.testing.assert_allclose(g1.inputs, folded, rtol=1e-14, atol=1e-14)


def test_rois_are_independent_and_softmax_is_stable():
    rng = np.random.default_rng(5)
    w = _weights(rng, 8)
    x = rng.standard_normal((3, 6, 8))
    out, cache = cross_attention(x, None, *[w[n] for n in WEIGHTS])
    perm = rng.permutation(6)
    outp, _ = cross_attention(x[:, perm], None, *[w[n] for n in WEIGHTS])
    np.testing.assert_allclose(outp, out[perm], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(attention_weights(cache).sum(axis=2), 1.0, rtol=1e-14)
    # huge scores: exp would overflow without the max-subtraction
    big = {k: v * (40.0 if k in ("q_weight", "k_weight") else 1.0) for k, v in w.items()}
    out, cache = cross_attention(x * 50, None, *[big[n] for n in WEIGHTS])
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(attention_weights(cache)))


def test_backward_linear_in_dout():
    rng = np.random.default_rng(6)
    w = _weights(rng, 8)
    _, cache = cross_attention(rng.standard_normal((2, 4, 8)), None, *[w[n] for n in WEIGHTS])
    d1, d2 = rng.standard_normal((4, 16)), rng.standard_normal((4, 16))
    ga, g1, g2 = (cross_attention_backward(d, cache) for d in (d1 + 2 * d2, d1, d2))
    for a, b1, b2 in zip(ga, g1, g2):
        if a is not None:
            np.testing.assert_allclose(a, b1 + 2 * b2, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dtype_stable_and_empty(dtype):
    rng = np.random.default_rng(7)
    w = {k: v.astype(dtype) for k, v in _weights(rng, 8).items()}
    x = rng.standard_normal((2, 3, 8)).astype(dtype)
    out, cache = cross_attention(x, None, *[w[n] for n in WEIGHTS])
    assert out.dtype == dtype and out.shape == (3, 16)
    assert all(g.dtype == dtype for g in cross_attention_backward(np.ones_like(out), cache) if g is not None)
    out, cache = cross_attention(np.zeros((2, 0, 8), dtype), None, *[w[n] for n in WEIGHTS])
    assert out.shape == (0, 16)
    g = cross_attention_backward(np.zeros((0, 16), dtype), cache)
    assert g.inputs.shape == (2, 0, 8) and np.all(g.in_proj_weight == 0)


def test_float32_close_to_float64():
    rng = np.random.default_rng(8)
    w = _weights(rng, 16)
    x = rng.standard_normal((3, 4, 16))
    o64, _ = cross_attention(x, None, *[w[n] for n in WEIGHTS])
    o32, _ = cross_attention(x.astype(np.float32), None, *[w[n].astype(np.float32) for n in WEIGHTS])
    np.testing.assert_allclose(o32, o64, rtol=1e-4, atol=1e-4)


def test_bad_input():
    rng = np.random.default_rng(9)
    w = _weights(rng, 8)
    ws = [w[n] for n in WEIGHTS]
    x = rng.standard_normal((2, 3, 8))
    with pytest.raises(ValueError, match="inputs"):
        cross_attention(np.full((2, 3, 8), np.nan), None, *ws)
    with pytest.raises(ValueError, match="inputs"):
        cross_attention(np.zeros((0, 3, 8)), None, *ws)
    with pytest.raises(ValueError, match="num_heads"):
        cross_attention(x, None, *ws, num_heads=3)
    with pytest.raises(ValueError, match="q_weight"):
        cross_attention(x, None, np.zeros((8, 8)), *ws[1:])
    with pytest.raises(ValueError, match="query"):
        cross_attention(x, np.zeros((2, 8)), *ws)
    with pytest.raises(ValueError, match="in_proj_bias"):
        cross_attention(x, None, *ws[:4], np.zeros(24, np.float32), *ws[5:])
    _, cache = cross_attention(x, None, *ws)
    with pytest.raises(ValueError, match="dout"):
        cross_attention_backward(np.zeros((3, 8)), cache)


def test_overflow_and_empty_features_are_named():
    rng = np.random.default_rng(10)
    ws = [w for w in _weights(rng, 8).values()]
    with pytest.raises(ValueError, match="inputs: finite inputs overflow float64"):
        cross_attention(np.full((2, 3, 8), 1e300), None, *ws)
    e0 = [np.zeros((0, 8)), np.zeros((0, 8)), np.zeros((0, 8)), np.zeros((0, 0)), np.zeros(0), np.zeros((0, 0)),
          np.zeros(0)]
    with pytest.raises(ValueError, match="E >= 1"):
        cross_attention(np.zeros((2, 3, 0)), None, *e0)
