import numba
import numpy as np
import pytest

from cmfiou_ref.ops.rulebook import build_rulebook, inverse_rulebook
from cmfiou_ref.ops.sparse_conv import sparse_conv, sparse_conv_backward
from cmfiou_ref.testing import gradcheck


def _sites(rng, shape, n, batch_size=2):
    flat = rng.choice(batch_size * int(np.prod(shape)), size=n, replace=False)
    return np.stack(np.unravel_index(flat, (batch_size,) + tuple(shape)), axis=1).astype(np.int32)


# (name, spatial shape, subm, kernel, stride, padding, inverse)
KINDS = [
    ("subm3d", (4, 5, 4), True, 3, 1, 0, False),
    ("conv3d_s2_p1", (4, 5, 4), False, 3, 2, 1, False),
    ("conv3d_s2_p011", (5, 5, 4), False, 3, 2, (0, 1, 1), False),
    ("conv_out_311_211", (5, 3, 3), False, (3, 1, 1), (2, 1, 1), 0, False),
    ("inverse3d_s2_p1", (4, 5, 4), False, 3, 2, 1, True),
    ("subm2d", (5, 6), True, 3, 1, 0, False),
    ("conv2d_s2_p1", (5, 6), False, 3, 2, 1, False),
    ("inverse2d_s2_p1", (5, 6), False, 3, 2, 1, True),
]


def _rulebook(kind, rng, n):
    name, shape, subm, k, s, p, inverse = kind
    idx = _sites(rng, shape, n)
    rb = build_rulebook(idx, shape, 2, k, subm=subm, stride=s, padding=p)
    return inverse_rulebook(rb) if inverse else rb


def _problem(kind, seed, n=12, ci=2, co=3, dtype=np.float64):
    rng = np.random.default_rng(seed)
    rb = _rulebook(kind, rng, n)
    x = rng.standard_normal((rb.in_indices.shape[0], ci)).astype(dtype)
    w = rng.standard_normal((co,) + rb.kernel_size + (ci,)).astype(dtype)
    b = rng.standard_normal(co).astype(dtype)
    return rb, x, w, b, rng


def test_worked_example():
    # 1 batch, grid 1 x 3 (y, x), sites x=0 and x=2 (not neighbours) and x=1 added: a 3-site line.
    idx = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2]], np.int32)
    rb = build_rulebook(idx, (1, 3), 1, 3, subm=True)
    x = np.array([[1.0], [2.0], [4.0]])
    w = np.zeros((1, 3, 3, 1))
    w[0, 1, :, 0] = [10.0, 100.0, 1000.0]  # middle row of the 3x3 kernel; t = (1, tx): i = o + tx - 1
    out, cache = sparse_conv(x, w, rb, bias=np.array([0.5]))
    # out[o] = 10 x[o - 1] + 100 x[o] + 1000 x[o + 1] + 0.5
    np.testing.assert_array_equal(out[:, 0], [100 + 2000 + 0.5, 10 + 200 + 4000 + 0.5, 20 + 400 + 0.5])
    dx, dw, db = sparse_conv_backward(np.ones_like(out), cache)
    np.testing.assert_array_equal(dx[:, 0], [100 + 10, 1000 + 100 + 10, 1000 + 100])
    np.testing.assert_array_equal(dw[0, 1, :, 0], [1 + 2, 1 + 2 + 4, 2 + 4])
    assert np.count_nonzero(dw) == 3 and db.tolist() == [3.0]


@pytest.mark.parametrize("kind", KINDS, ids=[k[0] for k in KINDS])
@pytest.mark.parametrize("ci,co", [(3, 4), (17, 16)], ids=["fused", "blas"])
def test_fast_equals_naive(kind, ci, co):
    # ci, co < 16 take the fused loop, >= 16 the BLAS path (forward and dx)
    for dtype, tol in ((np.float64, 1e-12), (np.float32, 2e-5)):
        rb, x, w, b, rng = _problem(kind, 3, n=30, ci=ci, co=co, dtype=dtype)
        out, cache = sparse_conv(x, w, rb, b)
        ref, ref_cache = sparse_conv(x, w, rb, b, naive=True)
        assert out.dtype == dtype and out.shape == (rb.out_indices.shape[0], co)
        np.testing.assert_allclose(out, ref, rtol=0, atol=tol)
        if ci < 16 and dtype == np.float64:
            # the fused loop sums each pair's dot product over ci, then adds it to the output row in
            # offset order, exactly as the twin does: bit-identical (pins the rounding structure)
            np.testing.assert_array_equal(out, ref)
        dout = rng.standard_normal(out.shape).astype(dtype)
        for g, r in zip(sparse_conv_backward(dout, cache), sparse_conv_backward(dout, ref_cache, naive=True)):
            assert g.dtype == dtype
            np.testing.assert_allclose(g, r, rtol=0, atol=tol * 8)


@pytest.mark.parametrize("kind", KINDS, ids=[k[0] for k in KINDS])
def test_gradcheck_full(kind):
    rb, x, w, b, _ = _problem(kind, 5, n=6)

    def fwd(inp):
        return {"out": sparse_conv(inp["x"], inp["w"], rb, inp["b"])[0]}

    def bwd(inp, d):
        dx, dw, db = sparse_conv_backward(d["out"], sparse_conv(inp["x"], inp["w"], rb, inp["b"])[1])
        return {"x": dx, "w": dw, "b": db}

    assert rb.n_pairs > 0
    gradcheck(fwd, bwd, {"x": x, "w": w, "b": b}, ["x", "w", "b"], mode="full", full_max_size=10 ** 6)


def test_gradcheck_projection_larger():
    rb, x, w, _, _ = _problem(KINDS[2], 6, n=60, ci=16, co=16)  # the BLAS path

    def fwd(inp):
        return {"out": sparse_conv(inp["x"], inp["w"], rb)[0]}

    def bwd(inp, d):
        dx, dw, db = sparse_conv_backward(d["out"], sparse_conv(inp["x"], inp["w"], rb)[1])
        assert db is None
        return {"x": dx, "w": dw}

    gradcheck(fwd, bwd, {"x": x, "w": w}, ["x", "w"], mode="projection")


def test_backward_linear_in_dout():
    rb, x, w, b, rng = _problem(KINDS[0], 7, n=20)
    out, cache = sparse_conv(x, w, rb, b)
    d1, d2 = rng.standard_normal(out.shape), rng.standard_normal(out.shape)
    for g1, g2, g12 in zip(sparse_conv_backward(d1, cache), sparse_conv_backward(d2, cache),
                           sparse_conv_backward(2 * d1 + d2, cache)):
        np.testing.assert_allclose(g12, 2 * g1 + g2, rtol=1e-12, atol=1e-12)


def test_bit_identical_for_1_and_2_numba_threads():
    rb, x, w, b, rng = _problem(KINDS[1], 8, n=80, ci=16, co=16, dtype=np.float32)
    dout = rng.standard_normal((rb.out_indices.shape[0], 16)).astype(np.float32)
    results = []
    old = numba.get_num_threads()
    try:
        for nt in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(nt)
            out, cache = sparse_conv(x, w, rb, b)
            results.append((out,) + sparse_conv_backward(dout, cache))
    finally:
        numba.set_num_threads(old)
    for a, c in zip(*results):
        np.testing.assert_array_equal(a, c)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_empty_and_dtype_stable(dtype):
    rb = build_rulebook(np.zeros((0, 4), np.int32), (3, 3, 3), 1, 3, subm=False, stride=2, padding=1)
    out, cache = sparse_conv(np.zeros((0, 2), dtype), np.ones((3, 3, 3, 3, 2), dtype), rb, np.ones(3, dtype))
    assert out.shape == (0, 3) and out.dtype == dtype
    dx, dw, db = sparse_conv_backward(np.zeros((0, 3), dtype), cache)
    assert dx.shape == (0, 2) and dw.shape == (3, 3, 3, 3, 2) and not dw.any() and db.tolist() == [0, 0, 0]
    # sites but no pairs reaching an output: a subm tensor of isolated sites gets only its centre
    idx = np.array([[0, 0, 0, 0], [0, 2, 2, 2]], np.int32)
    rb = build_rulebook(idx, (3, 3, 3), 1, 3, subm=True)
    out, _ = sparse_conv(np.ones((2, 1), dtype), np.ones((2, 3, 3, 3, 1), dtype), rb, np.full(2, 0.5, dtype))
    np.testing.assert_array_equal(out, np.full((2, 2), 1.5, dtype))
    # zero channels
    out, cache = sparse_conv(np.zeros((2, 0), dtype), np.zeros((4, 3, 3, 3, 0), dtype), rb)
    assert out.shape == (2, 4) and not out.any()


def test_batch_of_two_with_the_same_coordinates():
    # both batches hold the same 12 coordinates (different features): each batch's rows equal the
    # result of that batch alone (batch of one), for subm, strided conv and the inverse of that conv
    rng = np.random.default_rng(1)
    shape = (4, 5, 4)
    one = _sites(rng, shape, 12, batch_size=1)
    idx = np.concatenate([one, one + np.array([1, 0, 0, 0], np.int32)])
    x = rng.standard_normal((24, 2))
    w = rng.standard_normal((3, 3, 3, 3, 2))
    w_inv = rng.standard_normal((2, 3, 3, 3, 3))
    for subm in (True, False):
        rb = build_rulebook(idx, shape, 2, 3, subm=subm, stride=1 if subm else 2, padding=1)
        out, _ = sparse_conv(x, w, rb)
        irb = None if subm else inverse_rulebook(rb)
        back = None if subm else sparse_conv(out, w_inv, irb)[0]
        for b in (0, 1):
            rows = slice(12 * b, 12 * (b + 1))
            rb1 = build_rulebook(one, shape, 1, 3, subm=subm, stride=1 if subm else 2, padding=1)
            out1, _ = sparse_conv(x[rows], w, rb1)
            mine = rb.out_indices[:, 0] == b
            # same coarse sites in the same relative order, batch column aside
            np.testing.assert_array_equal(rb.out_indices[mine, 1:], rb1.out_indices[:, 1:])
            np.testing.assert_allclose(out[mine], out1, rtol=0, atol=1e-14)
            if not subm:
                np.testing.assert_array_equal(irb.out_indices, idx)
                back1, _ = sparse_conv(out1, w_inv, inverse_rulebook(rb1))
                np.testing.assert_allclose(back[rows], back1, rtol=0, atol=1e-14)


def test_bad_input():
    rb, x, w, b, _ = _problem(KINDS[0], 2, n=5)
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="features"):
        sparse_conv(bad, w, rb)
    with pytest.raises(ValueError, match="features"):
        sparse_conv(x[:-1], w, rb)
    with pytest.raises(ValueError, match="weight"):
        sparse_conv(x, w[..., :1], rb)
    with pytest.raises(ValueError, match="weight"):
        sparse_conv(x, w.reshape(w.shape[0], 27, w.shape[-1]), rb)
    with pytest.raises(ValueError, match="weight"):
        sparse_conv(x, w.astype(np.float32), rb)
    with pytest.raises(ValueError, match="weight"):
        sparse_conv(x, np.full_like(w, np.inf), rb)
    with pytest.raises(ValueError, match="bias"):
        sparse_conv(x, w, rb, b[:1])
    with pytest.raises(ValueError, match="rulebook"):
        sparse_conv(x, w, None)
    _, cache = sparse_conv(x, w, rb)
    with pytest.raises(ValueError, match="dout"):
        sparse_conv_backward(np.zeros((5, 3), np.float32), cache)
