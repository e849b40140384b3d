import numpy as np
import pytest

from cmfiou_ref.ops.batchnorm import batch_norm, batch_norm2d, batch_norm2d_backward, batch_norm_backward
from cmfiou_ref.testing import gradcheck


def _params(rng, c):
    return {"weight": rng.standard_normal(c), "bias": rng.standard_normal(c),
            "running_mean": rng.standard_normal(c), "running_var": rng.random(c) + 0.5}


def _fns(two_d, training, momentum=0.1, eps=1e-5):
    f = batch_norm2d if two_d else batch_norm

    def run(inp):
        # fresh copies: the running statistics are updated in place
        return f(inp["x"], inp["weight"], inp["bias"], inp["running_mean"].copy(), inp["running_var"].copy(),
                 training=training, momentum=momentum, eps=eps)

    def fwd(inp):
        return {"out": run(inp)[0]}

    def bwd(inp, d):
        dx, dw, db = batch_norm_backward(d["out"], run(inp)[1])
        return {"x": dx, "weight": dw, "bias": db}

    return fwd, bwd


def test_worked_example_training_and_running_update():
    # one channel, values 1, 2, 3, 6: mean 3, biased var 3.5, unbiased 14/3
    x = np.array([[1.0], [2.0], [3.0], [6.0]])
    rm, rv = np.array([1.0]), np.array([2.0])
    out, cache = batch_norm(x, np.array([2.0]), np.array([0.5]), rm, rv, training=True, momentum=0.25, eps=0.5)
    np.testing.assert_allclose(out[:, 0], 2.0 * (x[:, 0] - 3.0) / 2.0 + 0.5, rtol=1e-15)  # sqrt(3.5 + 0.5) = 2
    np.testing.assert_allclose(rm, [0.75 * 1.0 + 0.25 * 3.0], rtol=1e-15)
    np.testing.assert_allclose(rv, [0.75 * 2.0 + 0.25 * 14.0 / 3.0], rtol=1e-15)
    # the gradient of sum(out) w.r.t. x vanishes in training (the mean removes a constant shift)
    dx, dw, db = batch_norm_backward(np.ones_like(out), cache)
    np.testing.assert_allclose(dx, 0.0, atol=1e-15)
    np.testing.assert_allclose(db, [4.0])
    np.testing.assert_allclose(dw, [0.0], atol=1e-15)


def test_worked_example_eval():
    x = np.array([[1.0, 4.0], [3.0, 0.0]])
    rm, rv = np.array([1.0, 2.0]), np.array([3.0, 15.0])
    out, cache = batch_norm(x, np.array([1.0, 2.0]), np.array([0.0, 1.0]), rm, rv, training=False, momentum=0.1,
                            eps=1.0)
    np.testing.assert_allclose(out, [[0.0, 2.0 * 2.0 / 4.0 + 1.0], [1.0, 2.0 * -2.0 / 4.0 + 1.0]], rtol=1e-15)
    np.testing.assert_array_equal(rm, [1.0, 2.0])  # eval leaves the running statistics alone
    dx, _, _ = batch_norm_backward(np.ones_like(out), cache)
    np.testing.assert_allclose(dx, [[0.5, 0.5], [0.5, 0.5]], rtol=1e-15)


@pytest.mark.parametrize("two_d", [False, True])
@pytest.mark.parametrize("training", [True, False])
def test_gradcheck_full(two_d, training):
    rng = np.random.default_rng(3)
    shape = (2, 3, 2, 3) if two_d else (6, 3)
    inp = {"x": rng.standard_normal(shape), **_params(rng, 3)}
    fwd, bwd = _fns(two_d, training)
    gradcheck(fwd, bwd, inp, ["x", "weight", "bias"], mode="full")


@pytest.mark.parametrize("two_d", [False, True])
@pytest.mark.parametrize("training", [True, False])
def test_gradcheck_projection_realistic(two_d, training):
    rng = np.random.default_rng(4)
    shape = (2, 16, 10, 9) if two_d else (160, 64)
    inp = {"x": rng.standard_normal(shape), **_params(rng, 16 if two_d else 64)}
    fwd, bwd = _fns(two_d, training, momentum=0.01, eps=1e-3)
    gradcheck(fwd, bwd, inp, ["x", "weight", "bias"], mode="projection")


def test_rows_and_images_share_the_kernels_bitwise():
    # BatchNorm2d on (B, C, H, W) equals BatchNorm1d on the (B*H*W, C) rows, bit for bit
    rng = np.random.default_rng(5)
    x = rng.standard_normal((2, 4, 3, 5))
    p = _params(rng, 4)
    rm1, rv1 = p["running_mean"].copy(), p["running_var"].copy()
    rm2, rv2 = p["running_mean"].copy(), p["running_var"].copy()
    o2, c2 = batch_norm2d(x, p["weight"], p["bias"], rm2, rv2, training=True, momentum=0.1, eps=1e-5)
    rows = x.transpose(0, 2, 3, 1).reshape(-1, 4)
    o1, c1 = batch_norm(rows, p["weight"], p["bias"], rm1, rv1, training=True, momentum=0.1, eps=1e-5)
    np.testing.assert_array_equal(o1, o2.transpose(0, 2, 3, 1).reshape(-1, 4))
    np.testing.assert_array_equal(rm1, rm2)
    np.testing.assert_array_equal(rv1, rv2)
    d = rng.standard_normal(x.shape)
    g2 = batch_norm2d_backward(d, c2)
    g1 = batch_norm_backward(d.transpose(0, 2, 3, 1).reshape(-1, 4), c1)
    np.testing.assert_allclose(g1[0], g2[0].transpose(0, 2, 3, 1).reshape(-1, 4), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(g1[1], g2[1], rtol=1e-13)


@pytest.mark.parametrize("training", [True, False])
def test_backward_linear_in_dout(training):
    rng = np.random.default_rng(6)
    x = rng.standard_normal((9, 5))
    p = _params(rng, 5)
    _, cache = batch_norm(x, p["weight"], p["bias"], p["running_mean"], p["running_var"], training=training,
                          momentum=0.1, eps=1e-5)
    d1, d2 = rng.standard_normal(x.shape), rng.standard_normal(x.shape)
    g1, g2, g12 = (batch_norm_backward(d, cache) for d in (d1, d2, 2 * d1 - d2))
    for a, b1, b2 in zip(g12, g1, g2):
        np.testing.assert_allclose(a, 2 * b1 - b2, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dtype_stable_and_empty(dtype):
    rng = np.random.default_rng(7)
    p = {k: v.astype(dtype) for k, v in _params(rng, 3).items()}
    x = rng.standard_normal((5, 3, 2, 2)).astype(dtype)
    out, cache = batch_norm2d(x, p["weight"], p["bias"], p["running_mean"], p["running_var"], training=True,
                              momentum=0.01, eps=1e-3)
    assert out.dtype == dtype and out.shape == x.shape and p["running_var"].dtype == dtype
    assert all(g.dtype == dtype for g in batch_norm_backward(np.ones_like(out), cache))
    # eval on zero rows, and zero channels in training
    out, cache = batch_norm(np.zeros((0, 3), dtype), p["weight"], p["bias"], p["running_mean"], p["running_var"],
                            training=False, momentum=0.1, eps=1e-5)
    assert out.shape == (0, 3)
    dx, dw, db = batch_norm_backward(np.zeros((0, 3), dtype), cache)
    assert dx.shape == (0, 3) and np.all(dw == 0) and np.all(db == 0)
    e = np.zeros(0, dtype)
    out, _ = batch_norm(np.zeros((4, 0), dtype), e, e, e.copy(), e.copy(), training=True, momentum=0.1, eps=1e-5)
    assert out.shape == (4, 0)


def test_float32_close_to_float64():
    rng = np.random.default_rng(8)
    x = rng.standard_normal((50, 4)) * 3 + 1
    p = _params(rng, 4)
    o64, _ = batch_norm(x, p["weight"], p["bias"], p["running_mean"].copy(), p["running_var"].copy(), training=True,
                        momentum=0.1, eps=1e-5)
    p32 = {k: v.astype(np.float32) for k, v in p.items()}
    o32, _ = batch_norm(x.astype(np.float32), p32["weight"], p32["bias"], p32["running_mean"], p32["running_var"],
                        training=True, momentum=0.1, eps=1e-5)
    np.testing.assert_allclose(o32, o64, rtol=1e-5, atol=1e-5)


def test_bad_input():
    rng = np.random.default_rng(9)
    p = _params(rng, 2)
    kw = dict(training=True, momentum=0.1, eps=1e-5)
    with pytest.raises(ValueError, match="x"):
        batch_norm(np.array([[np.nan, 1.0], [1.0, 2.0]]), p["weight"], p["bias"], p["running_mean"], p["running_var"],
                   **kw)
    with pytest.raises(ValueError, match="more than 1 value"):
        batch_norm(np.ones((1, 2)), p["weight"], p["bias"], p["running_mean"], p["running_var"], **kw)
    with pytest.raises(ValueError, match="weight"):
        batch_norm(np.ones((3, 2)), np.ones(3), p["bias"], p["running_mean"], p["running_var"], **kw)
    with pytest.raises(ValueError, match="running_var"):
        batch_norm(np.ones((3, 2)), p["weight"], p["bias"], p["running_mean"], np.ones(2, np.float32), **kw)
    ro = np.ones(2)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="running_mean"):
        batch_norm(np.ones((3, 2)), p["weight"], p["bias"], ro, p["running_var"], **kw)
    with pytest.raises(ValueError, match="momentum"):
        batch_norm(np.ones((3, 2)), p["weight"], p["bias"], p["running_mean"], p["running_var"], training=True,
                   momentum=1.5, eps=1e-5)
    _, cache = batch_norm(np.arange(6.0).reshape(3, 2), p["weight"], p["bias"], p["running_mean"], p["running_var"],
                          **kw)
    with pytest.raises(ValueError, match="dout"):
        batch_norm_backward(np.ones((3, 2), np.float32), cache)
    with pytest.raises(ValueError, match="dout"):
        batch_norm_backward(np.array([[np.inf, 0], [0, 0], [0, 0]]), cache)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("training", [True, False])
def test_native_row_kernels_are_bit_identical_to_the_view_layout(monkeypatch, training, dtype):
    from cmfiou_ref.ops import batchnorm as bn_module

    rng = np.random.default_rng(10)
    x = (rng.standard_normal((300, 5)) * 3 + 1).astype(dtype)
    p = {k: v.astype(dtype) for k, v in _params(rng, 5).items()}
    d = rng.standard_normal(x.shape).astype(dtype)
    results = []
    for as_view in (True, False):  # the (N, C, 1) view through the image kernels, then the native (N, C) kernels
        monkeypatch.setattr(bn_module, "_ROWS_AS_VIEW", as_view)
        rm, rv = p["running_mean"].copy(), p["running_var"].copy()
        out, cache = batch_norm(x, p["weight"], p["bias"], rm, rv, training=training, momentum=0.1, eps=1e-5)
        assert cache.rows == (not as_view)
        results.append((out, rm, rv) + batch_norm_backward(d, cache))
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)
        assert a.flags.c_contiguous


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_variance_overflow_is_refused_before_the_running_update(dtype):
    big = np.finfo(dtype).max / 2
    x = np.array([[big], [-big], [big]], dtype)
    rm, rv = np.zeros(1, dtype), np.ones(1, dtype)
    with pytest.raises(ValueError, match="x: the batch variance of channel 0 overflows"):
        batch_norm(x, np.ones(1, dtype), np.zeros(1, dtype), rm, rv, training=True, momentum=0.1, eps=1e-5)
    assert rm[0] == 0 and rv[0] == 1  # untouched
