import numpy as np
import pytest

from cmfiou_ref.testing.threads import assert_bit_identical_across_threads
from cmfiou_ref.ops import dense as D
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import max_gaps, relu_margins


def _wrap(op, op_backward, names, grads, **kw):
    """forward/backward closures for gradcheck: op(*inputs[names], **kw); grads named `grads`."""

    def fwd(inp):
        return {"out": op(*[inp.get(n) for n in names], **kw)[0]}

    def bwd(inp, d):
        g = op_backward(d["out"], op(*[inp.get(n) for n in names], **kw)[1])
        g = g if isinstance(g, tuple) else (g,)
        return {n: v for n, v in zip(grads, g) if n is not None}

    return fwd, bwd


# ---------------------------------------------------------------------------------------------------
# linear / conv1x1


def test_linear_worked_example():
    x = np.array([[1.0, 2.0], [0.0, -1.0]])
    w = np.array([[1.0, 1.0], [2.0, -1.0], [0.0, 3.0]])
    out, cache = D.linear(x, w, np.array([0.5, 0.0, -1.0]))
    np.testing.assert_array_equal(out, [[3.5, 0.0, 5.0], [-0.5, 1.0, -4.0]])
    dx, dw, db = D.linear_backward(np.ones((2, 3)), cache)
    np.testing.assert_array_equal(dx, [[3.0, 3.0], [3.0, 3.0]])
    np.testing.assert_array_equal(dw, [[1.0, 1.0]] * 3)
    np.testing.assert_array_equal(db, [2.0, 2.0, 2.0])
    _, cache = D.linear(x, w, None)
    assert D.linear_backward(np.ones((2, 3)), cache)[2] is None


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("mode,shape", [("full", (2, 3, 4)), ("projection", (160, 64))])
def test_linear_gradcheck(bias, mode, shape):
    rng = np.random.default_rng(0)
    co = 5 if mode == "full" else 32
    inp = {"x": rng.standard_normal(shape), "weight": rng.standard_normal((co, shape[-1]))}
    if bias:
        inp["bias"] = rng.standard_normal(co)
    fwd, bwd = _wrap(D.linear, D.linear_backward, ["x", "weight", "bias"], ["x", "weight", "bias"])
    gradcheck(fwd, bwd, inp, list(inp), mode=mode)


def test_linear_matches_naive_twin():
    rng = np.random.default_rng(1)
    x, w, b = rng.standard_normal((7, 5)), rng.standard_normal((3, 5)), rng.standard_normal(3)
    ref = np.empty((7, 3))
    D._linear_forward_naive(ref, x, w, b, True)
    np.testing.assert_allclose(D.linear(x, w, b)[0], ref, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("wshape", [(4, 3), (4, 3, 1), (4, 3, 1, 1)])
def test_conv1x1_equals_linear_over_channels(wshape):
    rng = np.random.default_rng(2)
    x = rng.standard_normal((2, 3, 5, 2)) if len(wshape) != 3 else rng.standard_normal((2, 3, 6))
    w = rng.standard_normal(wshape)
    b = rng.standard_normal(4)
    out, cache = D.conv1x1(x, w, b)
    ref, _ = D.linear(np.moveaxis(x, 1, -1), w.reshape(4, 3), b)
    np.testing.assert_allclose(out, np.moveaxis(ref, -1, 1), rtol=1e-13, atol=1e-14)
    fwd, bwd = _wrap(D.conv1x1, D.conv1x1_backward, ["x", "weight", "bias"], ["x", "weight", "bias"])
    gradcheck(fwd, bwd, {"x": x, "weight": w, "bias": b}, ["x", "weight", "bias"], mode="full")
    assert D.conv1x1_backward(np.ones(out.shape), cache)[1].shape == wshape


# ---------------------------------------------------------------------------------------------------
# relu


def test_relu_worked_example_and_kink_rule():
    x = np.array([[-2.0, 0.0, 3.0], [-0.0, 1e-300, -1e-300]])
    out, cache = D.relu(x)
    np.testing.assert_array_equal(out, [[0.0, 0.0, 3.0], [0.0, 1e-300, 0.0]])
    # derivative at exactly 0 (either sign) is 0, positive values pass the gradient
    np.testing.assert_array_equal(D.relu_backward(np.full(x.shape, 5.0), cache), [[0, 0, 5], [0, 5, 0]])


def test_relu_gradcheck():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((4, 6))
    x[np.abs(x) < 0.05] = 0.5  # margin from the kink
    fwd, bwd = _wrap(D.relu, D.relu_backward, ["x"], ["x"])
    gradcheck(fwd, bwd, {"x": x}, ["x"], mode="full", kinks=lambda d: {"relu": relu_margins(d["x"])})


# ---------------------------------------------------------------------------------------------------
# pooling


def test_max_pool_worked_example_ties_to_lowest_index():
    x = np.array([[[1.0, 7.0], [3.0, 7.0], [3.0, -1.0]]])  # (1, 3, 2), pool axis 1
    out, cache = D.max_pool(x, 1)
    np.testing.assert_array_equal(out, [[3.0, 7.0]])
    # column 0: 3 at rows 1 and 2 -> row 1; column 1: 7 at rows 0 and 1 -> row 0
    np.testing.assert_array_equal(D.max_pool_backward(np.array([[10.0, 20.0]]), cache),
                                  [[[0, 20], [10, 0], [0, 0]]])


@pytest.mark.parametrize("axis", [0, 1, -1])
def test_pool_gradcheck(axis):
    rng = np.random.default_rng(4)
    x = rng.permutation(60).reshape(3, 4, 5) * 0.1  # distinct values: margin from max ties
    for op, op_b in ((D.max_pool, D.max_pool_backward), (D.mean_pool, D.mean_pool_backward)):
        fwd, bwd = _wrap(op, op_b, ["x"], ["x"], axis=axis)
        gradcheck(fwd, bwd, {"x": x}, ["x"], mode="full", kinks=lambda d: {"max": max_gaps(d["x"], axis)})
        np.testing.assert_allclose(op(x, axis)[0], (np.max if op is D.max_pool else np.mean)(x, axis=axis),
                                   rtol=1e-14)


def test_mean_pool_worked_example():
    out, cache = D.mean_pool(np.array([[1.0, 2.0], [3.0, 6.0]]), 0)
    np.testing.assert_array_equal(out, [2.0, 4.0])
    np.testing.assert_array_equal(D.mean_pool_backward(np.array([2.0, 4.0]), cache), [[1, 2], [1, 2]])


def test_pool_edges():
    with pytest.raises(ValueError, match="size 0"):
        D.max_pool(np.zeros((3, 0, 2)), 1)
    with pytest.raises(ValueError, match="size 0"):
        D.mean_pool(np.zeros((3, 0)), 1)
    with pytest.raises(ValueError, match="axis"):
        D.max_pool(np.zeros((3, 2)), 2)
    out, cache = D.max_pool(np.zeros((0, 4, 2), np.float32), 1)
    assert out.shape == (0, 2) and out.dtype == np.float32
    assert D.max_pool_backward(np.zeros((0, 2), np.float32), cache).shape == (0, 4, 2)


# ---------------------------------------------------------------------------------------------------
# Conv2d / ConvTranspose2d

GEOMETRIES = [  # (k, stride, padding, dilation)
    (3, 1, 1, 1), (3, 2, 1, 1), (2, 2, 0, 1), (1, 1, 0, 1), (3, 1, 2, 2), (1, 2, 0, 1), ((3, 2), (2, 1), (1, 0), 1),
]


def _kk(k):
    return k if isinstance(k, tuple) else (k, k)


def test_conv2d_worked_example():
    # 1 channel 3x3 image, 2x2 kernel of ones, padding 0: each output is the sum of a 2x2 window
    x = np.arange(9.0).reshape(1, 1, 3, 3)
    out, cache = D.conv2d(x, np.ones((1, 1, 2, 2)), np.array([0.5]))
    np.testing.assert_array_equal(out, [[[[8.5, 12.5], [20.5, 24.5]]]])
    dx, dw, db = D.conv2d_backward(np.ones((1, 1, 2, 2)), cache)
    np.testing.assert_array_equal(dx, [[[[1, 2, 1], [2, 4, 2], [1, 2, 1]]]])  # windows covering each pixel
    np.testing.assert_array_equal(dw, [[[[8, 12], [20, 24]]]])
    np.testing.assert_array_equal(db, [4.0])
    # padding 1: the corner output sees only x[0, 0] (zeros outside)
    out, _ = D.conv2d(x, np.ones((1, 1, 2, 2)), None, padding=1)
    assert out.shape == (1, 1, 4, 4) and out[0, 0, 0, 0] == 0.0 and out[0, 0, 3, 3] == 8.0


def test_conv_transpose2d_worked_example():
    # kernel 2 stride 2 (upstream deblock1): every input pixel paints its own 2x2 block
    x = np.array([[[[1.0, 2.0]]]])
    w = np.array([[[[1.0, 2.0], [3.0, 4.0]]]])
    out, cache = D.conv_transpose2d(x, w, np.array([0.5]), stride=2)
    np.testing.assert_array_equal(out, [[[[1.5, 2.5, 2.5, 4.5], [3.5, 4.5, 6.5, 8.5]]]])
    dx, dw, db = D.conv_transpose2d_backward(np.ones((1, 1, 2, 4)), cache)
    np.testing.assert_array_equal(dx, [[[[10.0, 10.0]]]])
    np.testing.assert_array_equal(dw, [[[[3.0, 3.0], [3.0, 3.0]]]])
    np.testing.assert_array_equal(db, [8.0])


@pytest.mark.parametrize("transposed", [False, True])
@pytest.mark.parametrize("geom", GEOMETRIES)
def test_conv_gradcheck_and_naive_twin(geom, transposed):
    k, s, p, d = geom
    kh, kw = _kk(k)
    rng = np.random.default_rng(10)
    op, op_b = (D.conv_transpose2d, D.conv_transpose2d_backward) if transposed else (D.conv2d, D.conv2d_backward)
    x_shape = (1, 2, 3, 3) if transposed else (1, 2, 5, 4)
    inp = {"x": rng.standard_normal(x_shape), "weight": rng.standard_normal((2, 2, kh, kw)),
           "bias": rng.standard_normal(2)}
    fwd, bwd = _wrap(op, op_b, ["x", "weight", "bias"], ["x", "weight", "bias"], stride=s, padding=p, dilation=d)
    gradcheck(fwd, bwd, inp, ["x", "weight", "bias"], mode="full")
    out, _ = op(inp["x"], inp["weight"], None, stride=s, padding=p, dilation=d)
    ref = np.zeros_like(out)
    g = D._geometry(kh, kw, s, p, d)
    D._conv_forward_naive(ref, inp["x"], inp["weight"], transposed, g.sh, g.sw, g.ph, g.pw, g.dh, g.dw)
    np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-13)


def test_conv_transpose_is_the_adjoint_of_conv():
    # <conv(x), y> = <x, conv_transpose(y)> with the same weight tensor and geometry
    rng = np.random.default_rng(12)
    x = rng.standard_normal((2, 3, 9, 8))
    w = rng.standard_normal((4, 3, 3, 3))
    y, _ = D.conv2d(x, w, None, stride=2, padding=1)
    z = rng.standard_normal(y.shape)
    xt, _ = D.conv_transpose2d(z, w, None, stride=2, padding=1, output_padding=(0, 1))
    np.testing.assert_allclose(np.sum(y * z), np.sum(x * xt), rtol=1e-12)


def test_conv2d_projection_realistic_and_tiling():
    # a map larger than one im2row tile: several tiles, same result as the naive loop
    rng = np.random.default_rng(13)
    x = rng.standard_normal((1, 8, 40, 44))
    w = rng.standard_normal((6, 8, 3, 3))
    old = D.TILE_ELEMENTS
    try:
        D.TILE_ELEMENTS = 72 * 44 * 3  # 3 output rows per tile (balanced: 14 tiles)
        assert len(D._tiles(40, 44, 72)) == 14
        fwd, bwd = _wrap(D.conv2d, D.conv2d_backward, ["x", "weight"], ["x", "weight"], padding=1)
        gradcheck(fwd, bwd, {"x": x, "weight": w}, ["x", "weight"], mode="projection")
        out, _ = D.conv2d(x, w, None, padding=1)
        fwd, bwd = _wrap(D.conv_transpose2d, D.conv_transpose2d_backward, ["x", "weight"], ["x", "weight"],
                         stride=2, padding=1, output_padding=1)
        gradcheck(fwd, bwd, {"x": x, "weight": rng.standard_normal((8, 6, 3, 3))}, ["x", "weight"], mode="projection")
    finally:
        D.TILE_ELEMENTS = old
    ref = np.zeros_like(out)
    D._conv_forward_naive(ref, x, w, False, 1, 1, 1, 1, 1, 1)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)


def test_conv_backward_linear_in_dout():
    rng = np.random.default_rng(14)
    x = rng.standard_normal((2, 3, 6, 5))
    for op, op_b, w in ((D.conv2d, D.conv2d_backward, rng.standard_normal((4, 3, 3, 3))),
                        (D.conv_transpose2d, D.conv_transpose2d_backward, rng.standard_normal((3, 4, 2, 2)))):
        out, cache = op(x, w, np.zeros(4), stride=2)
        d1, d2 = rng.standard_normal(out.shape), rng.standard_normal(out.shape)
        for a, b1, b2 in zip(op_b(d1 - 3 * d2, cache), op_b(d1, cache), op_b(d2, cache)):
            np.testing.assert_allclose(a, b1 - 3 * b2, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_conv_dtype_stable_and_empty(dtype):
    rng = np.random.default_rng(15)
    x = rng.standard_normal((1, 3, 6, 5)).astype(dtype)
    w = rng.standard_normal((2, 3, 3, 3)).astype(dtype)
    out, cache = D.conv2d(x, w, np.zeros(2, dtype), padding=1)
    assert out.dtype == dtype and out.shape == (1, 2, 6, 5)
    assert all(g.dtype == dtype for g in D.conv2d_backward(np.ones_like(out), cache))
    out, cache = D.conv2d(np.zeros((0, 3, 6, 5), dtype), w, None, padding=1)
    assert out.shape == (0, 2, 6, 5)
    dx, dw, db = D.conv2d_backward(np.zeros(out.shape, dtype), cache)
    assert dx.shape == (0, 3, 6, 5) and np.all(dw == 0) and db is None
    out, cache = D.conv_transpose2d(np.zeros((0, 3, 2, 2), dtype), w.transpose(1, 0, 2, 3).copy(), stride=2)
    assert out.shape == (0, 2, 5, 5)
    # float32 agrees with float64 to float32 rounding
    o64, _ = D.conv2d(x.astype(np.float64), w.astype(np.float64), None, padding=1)
    o32, _ = D.conv2d(x.astype(np.float32), w.astype(np.float32), None, padding=1)
    np.testing.assert_allclose(o32, o64, rtol=1e-5, atol=1e-5)


def test_conv_bad_input():
    x = np.zeros((1, 3, 4, 4))
    with pytest.raises(ValueError, match="weight"):
        D.conv2d(x, np.zeros((2, 4, 3, 3)))
    with pytest.raises(ValueError, match="weight"):
        D.conv_transpose2d(x, np.zeros((2, 3, 3, 3)))
    with pytest.raises(ValueError, match="x"):
        D.conv2d(np.full((1, 3, 4, 4), np.nan), np.zeros((2, 3, 3, 3)))
    with pytest.raises(ValueError, match="x"):
        D.conv2d(np.zeros((1, 3, 2, 2)), np.zeros((2, 3, 3, 3)))
    with pytest.raises(ValueError, match="stride"):
        D.conv2d(x, np.zeros((2, 3, 3, 3)), stride=0)
    with pytest.raises(ValueError, match="output_padding"):
        D.conv_transpose2d(x, np.zeros((3, 2, 3, 3)), stride=2, output_padding=2)
    with pytest.raises(ValueError, match="weight"):
        D.conv2d(x, np.zeros((2, 3, 3, 3), np.float32))
    _, cache = D.conv2d(x, np.zeros((2, 3, 3, 3)), padding=1)
    with pytest.raises(ValueError, match="dout"):
        D.conv2d_backward(np.zeros((1, 2, 3, 3)), cache)


# ---------------------------------------------------------------------------------------------------
# zero padding, dropout, concat


def test_zero_pad2d():
    x = np.array([[[1.0, 2.0]]])
    out, cache = D.zero_pad2d(x, (1, 0, 0, 2))  # torch order: left, right, top, bottom
    np.testing.assert_array_equal(out, [[[0, 1, 2], [0, 0, 0], [0, 0, 0]]])
    np.testing.assert_array_equal(D.zero_pad2d_backward(np.arange(9.0).reshape(1, 3, 3), cache), [[[1.0, 2.0]]])
    # ZeroPad2d(1) + conv(padding 0) == conv(padding 1) (upstream's BEV blocks)
    rng = np.random.default_rng(16)
    x, w = rng.standard_normal((1, 2, 5, 6)), rng.standard_normal((3, 2, 3, 3))
    np.testing.assert_allclose(D.conv2d(D.zero_pad2d(x, 1)[0], w)[0], D.conv2d(x, w, padding=1)[0],
                               rtol=1e-13, atol=1e-13)
    fwd, bwd = _wrap(D.zero_pad2d, D.zero_pad2d_backward, ["x"], ["x"], padding=(2, 1, 0, 1))
    gradcheck(fwd, bwd, {"x": x}, ["x"], mode="full")
    with pytest.raises(ValueError, match="padding"):
        D.zero_pad2d(x, (1, 2))


def test_dropout():
    x = np.arange(1.0, 2001.0).reshape(40, 50)
    out, cache = D.dropout(x, 0.25, np.random.default_rng(0))
    kept = out != 0
    np.testing.assert_allclose(out[kept], x[kept] / 0.75, rtol=1e-15)  # inverted-dropout scaling
    assert 0.7 < kept.mean() < 0.8
    np.testing.assert_allclose(D.dropout_backward(np.ones_like(x), cache), kept / 0.75, rtol=1e-15)
    again, _ = D.dropout(x, 0.25, np.random.default_rng(0))
    np.testing.assert_array_equal(again, out)  # the mask comes only from the Generator
    ident, cache = D.dropout(x, 0.25, None, training=False)
    np.testing.assert_array_equal(ident, x)
    np.testing.assert_array_equal(D.dropout_backward(x, cache), x)
    zero, cache = D.dropout(x, 1.0, np.random.default_rng(1))
    assert np.all(zero == 0) and np.all(D.dropout_backward(x, cache) == 0)

    def fwd(inp):
        return {"out": D.dropout(inp["x"], 0.3, np.random.default_rng(5))[0]}

    def bwd(inp, d):
        return {"x": D.dropout_backward(d["out"], D.dropout(inp["x"], 0.3, np.random.default_rng(5))[1])}

    gradcheck(fwd, bwd, {"x": np.random.default_rng(2).standard_normal((4, 5))}, ["x"], mode="full")
    with pytest.raises(ValueError, match="rng"):
        D.dropout(x, 0.5, None)
    with pytest.raises(ValueError, match="p"):
        D.dropout(x, 1.5, np.random.default_rng(0))
    out32, _ = D.dropout(x.astype(np.float32), 0.5, np.random.default_rng(0))
    assert out32.dtype == np.float32


def test_concat():
    a, b = np.ones((2, 1, 3)), np.zeros((2, 2, 3))
    out, cache = D.concat([a, b], axis=1)
    assert out.shape == (2, 3, 3) and np.all(out[:, 0] == 1) and np.all(out[:, 1:] == 0)
    da, db = D.concat_backward(np.arange(18.0).reshape(2, 3, 3), cache)
    np.testing.assert_array_equal(da, np.arange(18.0).reshape(2, 3, 3)[:, :1])
    assert db.shape == (2, 2, 3) and db.flags.c_contiguous
    with pytest.raises(ValueError, match=r"xs\[1\]"):
        D.concat([a, np.zeros((3, 2, 3))], axis=1)
    with pytest.raises(ValueError, match=r"xs\[1\]"):
        D.concat([a, np.zeros((2, 1, 3), np.float32)], axis=1)
    out, cache = D.concat([np.zeros((0, 2)), np.zeros((0, 3))], axis=-1)
    assert out.shape == (0, 5) and [p.shape for p in D.concat_backward(out, cache)] == [(0, 2), (0, 3)]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_elementwise_dtype_stable_and_nan(dtype):
    x = np.array([[-1.0, 2.0]], dtype)
    for op, op_b in ((D.relu, D.relu_backward), (lambda v: D.max_pool(v, 1), D.max_pool_backward),
                     (lambda v: D.linear(v, np.ones((3, 2), dtype)), D.linear_backward)):
        out, cache = op(x)
        assert out.dtype == dtype
        g = op_b(np.ones_like(out), cache)
        assert (g[0] if isinstance(g, tuple) else g).dtype == dtype
    with pytest.raises(ValueError, match="x"):
        D.relu(np.array([np.nan], dtype))
    with pytest.raises(ValueError, match="x"):
        D.linear(np.array([[np.inf, 0.0]], dtype), np.ones((3, 2), dtype))
    with pytest.raises(ValueError, match="weight"):
        D.linear(x, np.ones((3, 3), dtype))
    _, cache = D.relu(x)
    with pytest.raises(ValueError, match="dout"):
        D.relu_backward(np.ones((1, 3), dtype), cache)
    out, cache = D.linear(np.zeros((0, 4, 2), dtype), np.ones((3, 2), dtype), np.ones(3, dtype))
    assert out.shape == (0, 4, 3)
    dx, dw, db = D.linear_backward(np.zeros((0, 4, 3), dtype), cache)
    assert dx.shape == (0, 4, 2) and np.all(dw == 0) and np.all(db == 0)


def test_bit_identical_for_any_thread_count():
    from cmfiou_ref.ops.batchnorm import batch_norm2d, batch_norm_backward

    rng = np.random.default_rng(17)
    x = rng.standard_normal((2, 5, 9, 7)).astype(np.float32)
    w = rng.standard_normal((4, 5, 3, 3)).astype(np.float32)
    d = rng.standard_normal((2, 4, 5, 4)).astype(np.float32)
    p = [rng.standard_normal(4).astype(np.float32) for _ in range(3)] + [np.ones(4, np.float32)]

    def run():
        out, cache = D.conv2d(x, w, None, stride=2, padding=1)
        g = D.conv2d_backward(d, cache)
        bo, bc = batch_norm2d(out, *p[:2], p[2].copy(), p[3].copy(), training=True, momentum=0.1, eps=1e-5)
        return (out, g[0], g[1], bo) + batch_norm_backward(d, bc)

    assert_bit_identical_across_threads(run)


def test_concat_gradcheck():
    # the backward splits dout; checked against central differences for every input (full Jacobian)
    rng = np.random.default_rng(18)
    inp = {"a": rng.standard_normal((2, 1, 3)), "b": rng.standard_normal((2, 2, 3)),
           "c": rng.standard_normal((2, 3, 3))}

    def fwd(d):
        return {"out": D.concat([d["a"], d["b"], d["c"]], axis=1)[0]}

    def bwd(d, g):
        return dict(zip("abc", D.concat_backward(g["out"], D.concat([d["a"], d["b"], d["c"]], axis=1)[1])))

    gradcheck(fwd, bwd, inp, ["a", "b", "c"], mode="full")


def test_projection_gradchecks_on_realistic_sizes():
    # v^T J u on upstream-sized tensors for the ops whose full Jacobian is only checked on tiny inputs
    rng = np.random.default_rng(19)
    grid = rng.standard_normal((1, 16, 20, 18))
    grid[np.abs(grid) < 0.05] = 0.5  # relu: margin from the kink
    fwd, bwd = _wrap(D.relu, D.relu_backward, ["x"], ["x"])
    gradcheck(fwd, bwd, {"x": grid}, ["x"], mode="projection", kinks=lambda d: {"relu": relu_margins(d["x"])})
    fwd, bwd = _wrap(D.zero_pad2d, D.zero_pad2d_backward, ["x"], ["x"], padding=1)
    gradcheck(fwd, bwd, {"x": grid}, ["x"], mode="projection")
    # (grid points x nsample x channels) as the RoI-grid pooling: max / mean over nsample
    pts = rng.permutation(216 * 16 * 8).reshape(216, 16, 8) * 1e-3  # distinct values: no max ties
    for op, op_b in ((D.max_pool, D.max_pool_backward), (D.mean_pool, D.mean_pool_backward)):
        fwd, bwd = _wrap(op, op_b, ["x"], ["x"], axis=1)
        gradcheck(fwd, bwd, {"x": pts}, ["x"], mode="projection", kinks=lambda d: {"max": max_gaps(d["x"], 1)})
    fwd, bwd = _wrap(D.conv1x1, D.conv1x1_backward, ["x", "weight", "bias"], ["x", "weight", "bias"])
    gradcheck(fwd, bwd, {"x": grid, "weight": rng.standard_normal((18, 16)), "bias": rng.standard_normal(18)},
              ["x", "weight", "bias"], mode="projection")
    feats = rng.standard_normal((160, 256))

    def dfwd(d):
        return {"out": D.dropout(d["x"], 0.01, np.random.default_rng(5))[0]}

    def dbwd(d, g):
        return {"x": D.dropout_backward(g["out"], D.dropout(d["x"], 0.01, np.random.default_rng(5))[1])}

    gradcheck(dfwd, dbwd, {"x": feats}, ["x"], mode="projection")

    def cfwd(d):
        return {"out": D.concat([d["a"], d["b"]], axis=1)[0]}

    def cbwd(d, g):
        return dict(zip("ab", D.concat_backward(g["out"], D.concat([d["a"], d["b"]], axis=1)[1])))

    gradcheck(cfwd, cbwd, {"a": feats, "b": rng.standard_normal((160, 256))}, ["a", "b"], mode="projection")


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_zero_size_through_the_gemm_paths(dtype):
    # B = 0 and channels 0 through linear, conv1x1 and the 1x1 Conv2d / ConvTranspose2d (upstream deblock0)
    cases = [(D.conv1x1, D.conv1x1_backward, (0, 3, 4), (2, 3)), (D.conv1x1, D.conv1x1_backward, (2, 0, 4), (2, 0)),
             (D.conv2d, D.conv2d_backward, (0, 3, 4, 4), (2, 3, 1, 1)),
             (D.conv_transpose2d, D.conv_transpose2d_backward, (0, 3, 4, 4), (3, 2, 1, 1)),
             (D.linear, D.linear_backward, (4, 0), (2, 0)), (D.linear, D.linear_backward, (4, 2), (0, 2)),
             (D.linear, D.linear_backward, (0, 3, 0), (2, 0))]
    for op, op_b, xs, ws in cases:
        out, cache = op(np.zeros(xs, dtype), np.ones(ws, dtype), None)
        assert out.dtype == dtype and (out.size == 0 or np.all(out == 0)), (op.__name__, xs)
        dx, dw, db = op_b(np.zeros(out.shape, dtype), cache)
        assert dx.shape == xs and dw.shape == ws and db is None and np.all(dw == 0), (op.__name__, xs)


def test_refusals_added_in_review():
    with pytest.raises(ValueError, match="training"):
        D.dropout(np.ones(3), 0.5, np.random.default_rng(0), training="no")
    # torch allows stride <= output_padding < dilation; refused here, naming output_padding
    with pytest.raises(ValueError, match="output_padding"):
        D.conv_transpose2d(np.ones((1, 3, 4, 4)), np.ones((3, 2, 3, 3)), dilation=2, output_padding=1)


# ---------------------------------------------------------------------------------------------------
# the fused BaseBEVBackbone path (bev_backbone) against the generic ops composed layer by layer


def _bev_case(rng, dtype, c_in=3, filters=(3, 4), layer_nums=(1, 1), up=(2, 3), strides=(1, 2), ups=(1, 2)):
    blocks, deblocks = [], []
    c = c_in
    for f, n, s in zip(filters, layer_nums, strides):
        layers = []
        for j in range(n + 1):
            w = rng.standard_normal((f, c if j == 0 else f, 3, 3)).astype(dtype) * 0.5
            bn = [(rng.random(f) + 0.5).astype(dtype), (rng.standard_normal(f) * 0.1).astype(dtype),
                  (rng.standard_normal(f) * 0.1).astype(dtype), (rng.random(f) + 0.5).astype(dtype)]
            layers.append((w, s if j == 0 else 1, *bn))
        blocks.append(layers)
        c = f
    for f, u, s in zip(filters, up, ups):
        w = rng.standard_normal((f, u, s, s)).astype(dtype) * 0.5
        bn = [(rng.random(u) + 0.5).astype(dtype), (rng.standard_normal(u) * 0.1).astype(dtype),
              (rng.standard_normal(u) * 0.1).astype(dtype), (rng.random(u) + 0.5).astype(dtype)]
        deblocks.append((w, s, *bn))
    return blocks, deblocks


def _bev_naive(x, layers, training, momentum=0.01, eps=1e-3):
    """The twin of bev_backbone: conv2d (padding 1) / conv_transpose2d, batch_norm2d, relu, concat."""
    from cmfiou_ref.ops.batchnorm import batch_norm2d

    blocks, deblocks = layers
    ups = []
    for blk, (wt, s, g, b, rm, rv) in zip(blocks, deblocks):
        for w, stride, g2, b2, rm2, rv2 in blk:
            x = D.relu(batch_norm2d(D.conv2d(x, w, None, stride=stride, padding=1)[0], g2, b2, rm2, rv2,
                                    training=training, momentum=momentum, eps=eps)[0])[0]
        u = D.conv_transpose2d(x, wt, None, stride=s)[0]
        ups.append(D.relu(batch_norm2d(u, g, b, rm, rv, training=training, momentum=momentum, eps=eps)[0])[0])
    return D.concat(ups, axis=1)[0]


def _copy_layers(layers):
    blocks, deblocks = layers
    return ([[tuple(a.copy() if isinstance(a, np.ndarray) else a for a in l) for l in blk] for blk in blocks],
            [tuple(a.copy() if isinstance(a, np.ndarray) else a for a in l) for l in deblocks])


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("tile", [None, 40])
def test_bev_backbone_matches_the_layer_by_layer_twin(training, tile):
    rng = np.random.default_rng(30)
    layers = _bev_case(rng, np.float64)
    x = rng.standard_normal((2, 3, 8, 6))
    old = D.BEV_TILE_ELEMENTS, D.BEV_IM2ROW_ELEMENTS
    try:
        if tile is not None:
            D.BEV_TILE_ELEMENTS = tile  # tap tiles of the 64-row minimum: 3 in the first layer of this 2 x 8 x 6 case
            D.BEV_IM2ROW_ELEMENTS = 9 * 4 * 6 * 3  # im2row tiles of 3 output rows (2 or 3 tiles per image)
        l1, l2 = _copy_layers(layers), _copy_layers(layers)
        out, cache = D.bev_backbone(x, l1, training=training, momentum=0.01, eps=1e-3)
        ref = _bev_naive(x, l2, training)
        np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)
        for la, lb in zip([l for blk in l1[0] for l in blk] + l1[1], [l for blk in l2[0] for l in blk] + l2[1]):
            np.testing.assert_allclose(la[4], lb[4], rtol=1e-12, atol=1e-14)  # running statistics
            np.testing.assert_allclose(la[5], lb[5], rtol=1e-12, atol=1e-14)

        # gradients: v^T J u against central differences, inputs and every weight / BN affine parameter
        def fwd(inp):
            lay = _copy_layers(layers)
            lay = _with(lay, inp)
            return {"out": D.bev_backbone(inp["x"], lay, training=training, momentum=0.01, eps=1e-3)[0]}

        def bwd(inp, d):
            lay = _with(_copy_layers(layers), inp)
            _, c = D.bev_backbone(inp["x"], lay, training=training, momentum=0.01, eps=1e-3)
            dx, (bg, dg) = D.bev_backbone_backward(d["out"], c)
            g = {"x": dx}
            for i, blk in enumerate(bg):
                for j, (dw, dgam, dbet) in enumerate(blk):
                    g[f"b{i}.{j}.w"], g[f"b{i}.{j}.g"], g[f"b{i}.{j}.b"] = dw, dgam, dbet
            for i, (dw, dgam, dbet) in enumerate(dg):
                g[f"d{i}.w"], g[f"d{i}.g"], g[f"d{i}.b"] = dw, dgam, dbet
            return g

        inp = {"x": x}
        for i, blk in enumerate(layers[0]):
            for j, l in enumerate(blk):
                inp[f"b{i}.{j}.w"], inp[f"b{i}.{j}.g"], inp[f"b{i}.{j}.b"] = l[0], l[2], l[3]
        for i, l in enumerate(layers[1]):
            inp[f"d{i}.w"], inp[f"d{i}.g"], inp[f"d{i}.b"] = l[0], l[2], l[3]
        gradcheck(fwd, bwd, inp, list(inp), mode="projection", n_projections=2)
    finally:
        D.BEV_TILE_ELEMENTS, D.BEV_IM2ROW_ELEMENTS = old



@pytest.mark.parametrize("zero_constant", [False, True])
def test_bev_backbone_eval_computes_each_constant_region_once(zero_constant):
    # a mostly empty map (as a LiDAR BEV map), two images with different empty regions: the eval path computes
    # the non-constant pixels and one representative per layer, and must give the full path's values
    rng = np.random.default_rng(32)
    layers = _bev_case(rng, np.float64, c_in=5, filters=(4, 6), layer_nums=(2, 2), up=(3, 5), ups=(1, 2))
    if zero_constant:  # BN shifts so negative that an empty patch's output is ReLU's 0: padding is constant too
        for blk in layers[0]:
            for l in blk:
                l[3][...] = -50.0
    x = np.zeros((2, 5, 20, 18))
    x[0, :, 3:5, 4:7] = rng.standard_normal((5, 2, 3))
    x[1, :, 15:17, 10:12] = rng.standard_normal((5, 2, 2))
    x[1, 2, 0, 0] = 1.0  # a corner pixel: the patches over the border
    out, cache = D.bev_backbone(x, _copy_layers(layers), training=False, momentum=0.01, eps=1e-3)
    full, fcache = D.bev_backbone(x, _copy_layers(layers), training=False, momentum=0.01, eps=1e-3,
                                  constant_regions=False)
    np.testing.assert_allclose(out, full, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out, _bev_naive(x, _copy_layers(layers), False), rtol=1e-12, atol=1e-12)
    computed = [r for r, _ in cache.rows]
    pixels = [p for _, p in cache.rows]
    assert pixels == [720] * 3 + [180] * 3 + [720, 180]  # three layers per block, then the two deblocks
    assert computed[0] < computed[1] < computed[2] < 720  # the constant region shrinks layer by layer
    if zero_constant:  # with a zero constant, the padding takes part: more of the map stays constant
        assert computed[5] < 180
    # the backward recomputes the full path: the gradients of the full path's cache, bit for bit
    d = rng.standard_normal(out.shape)
    dx, grads = D.bev_backbone_backward(d, cache)
    dx_full, grads_full = D.bev_backbone_backward(d, fcache)
    np.testing.assert_array_equal(dx, dx_full)
    for a, b in zip([g for blk in grads[0] for l in blk for g in l] + [g for l in grads[1] for g in l],
                    [g for blk in grads_full[0] for l in blk for g in l] + [g for l in grads_full[1] for g in l]):
        np.testing.assert_array_equal(a, b)


def _with(lay, inp):
    blocks, deblocks = lay
    blocks = [[(inp[f"b{i}.{j}.w"], l[1], inp[f"b{i}.{j}.g"], inp[f"b{i}.{j}.b"], l[4], l[5]) for j, l in enumerate(blk)]
              for i, blk in enumerate(blocks)]
    deblocks = [(inp[f"d{i}.w"], l[1], inp[f"d{i}.g"], inp[f"d{i}.b"], l[4], l[5]) for i, l in enumerate(deblocks)]
    return blocks, deblocks


def test_bev_backbone_float32_within_the_float64_bound_and_bad_input():
    from cmfiou_ref.testing.bounds import gamma

    rng = np.random.default_rng(31)
    layers = _bev_case(rng, np.float64, c_in=16, filters=(8, 8), up=(8, 8))
    x = rng.standard_normal((1, 16, 12, 10))
    xs = x * (rng.random((1, 1, 12, 10)) < 0.1)  # mostly empty: the eval path's constant regions
    l32 = tuple(([[tuple(a.astype(np.float32) if isinstance(a, np.ndarray) else a for a in l) for l in blk]
                  for blk in layers[0]], [tuple(a.astype(np.float32) if isinstance(a, np.ndarray) else a for a in l)
                                          for l in layers[1]]))
    for xi in (x, xs):
        o64, _ = D.bev_backbone(xi, _copy_layers(layers), training=False, momentum=0.01, eps=1e-3)
        # first-order bound (testing/bounds.py): the net run on |x|, |W| and the BN maps' absolute values, times
        # the summed gamma_n along the deepest chain (conv 9 * 16 terms, three convs of 9 * 8, the k2 deconv's 8,
        # three BN roundings per layer), doubled for the float32 rounding of the inputs and weights themselves
        env = _bev_envelope(xi, layers)
        n_sum = 9 * 16 + 3 * 9 * 8 + 8 + 3 * 5
        for cr in (True, False):
            o32, _ = D.bev_backbone(xi.astype(np.float32), _copy_layers(l32), training=False, momentum=0.01,
                                    eps=1e-3, constant_regions=cr)
            assert o32.dtype == np.float32
            np.testing.assert_array_less(np.abs(o32 - o64), 2 * gamma(n_sum, np.float32) * env + 1e-30)
    with pytest.raises(ValueError, match="x"):
        D.bev_backbone(np.zeros((0, 16, 12, 10)), _copy_layers(layers), training=False, momentum=0.01, eps=1e-3)
    with pytest.raises(ValueError, match=r"blocks\[0\]\[0\].weight"):
        D.bev_backbone(x[:, :3], _copy_layers(layers), training=False, momentum=0.01, eps=1e-3)


def _bev_envelope(x, layers):
    blocks, deblocks = layers
    ups = []
    a = np.abs(x)
    for blk, (wt, s, g, b, rm, rv) in zip(blocks, deblocks):
        for w, stride, g2, b2, rm2, rv2 in blk:
            y = D.conv2d(a, np.abs(w), None, stride=stride, padding=1)[0]
            k = np.abs(g2) / np.sqrt(rv2 + 1e-3)
            a = y * k[None, :, None, None] + (np.abs(b2) + np.abs(rm2) * k)[None, :, None, None]
        u = D.conv_transpose2d(a, np.abs(wt), None, stride=s)[0]
        k = np.abs(g) / np.sqrt(rv + 1e-3)
        ups.append(u * k[None, :, None, None] + (np.abs(b) + np.abs(rm) * k)[None, :, None, None])
    return np.concatenate(ups, axis=1)


def test_gemm_acc_blas_and_fallback_agree():
    rng = np.random.default_rng(32)
    for dt in (np.float32, np.float64):
        big = rng.standard_normal((7, 20)).astype(dt)
        a = big[:, 3:8]  # a column slice (lda 20), read in place
        b = rng.standard_normal((9, 5)).astype(dt).T  # a transposed operand
        c0 = rng.standard_normal((7, 9)).astype(dt)
        want = c0.astype(np.float64) + a.astype(np.float64) @ b.astype(np.float64)
        c = c0.copy()
        D._gemm_acc(a, b, c, True)
        bound = 2 * 6 * np.finfo(dt).eps * (np.abs(c0) + np.abs(a) @ np.abs(b))
        assert np.all(np.abs(c - want) <= bound)
        D._gemm_acc(a, b, c, False)
        assert np.all(np.abs(c - a.astype(np.float64) @ b.astype(np.float64)) <= bound)
        saved = list(D._CBLAS)
        try:
            D._CBLAS[:] = [None]  # the matmul + add fallback
            c2 = c0.copy()
            D._gemm_acc(a, b, c2, True)
            assert np.all(np.abs(c2 - want) <= bound)
        finally:
            D._CBLAS[:] = saved
