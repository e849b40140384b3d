import numpy as np
import pytest

from cmfiou_ref.ops.interp import (bilinear_sample, bilinear_sample_backward, gather_2d, gather_2d_backward,
                                   scatter_mean_2d, scatter_mean_2d_backward)
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import grid_offsets


def _bil_fwd(inp):
    return {"out": bilinear_sample(inp["feature_map"], inp["xy"])[0]}


def _bil_bwd(inp, d):
    dmap, dxy = bilinear_sample_backward(d["out"], bilinear_sample(inp["feature_map"], inp["xy"])[1])
    return {"feature_map": dmap, "xy": dxy}


def _off_kink_xy(rng, m, h, w):
    # integer part in [-1, W] x [-1, H] (so some taps fall outside), fraction in [0.15, 0.85]
    ix = rng.integers(-1, w + 1, size=m)
    iy = rng.integers(-1, h + 1, size=m)
    return np.stack([ix + rng.uniform(0.15, 0.85, m), iy + rng.uniform(0.15, 0.85, m)], axis=1)


# --------------------------------------------------------------------------- bilinear_sample


def test_bilinear_worked_example():
    # 2 x 3 map, two channels (the second is 10 x the first); sample at x = 0.25 (column), y = 0.5 (row)
    f = np.array([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]])
    f = np.concatenate([f, 10 * f])
    out, cache = bilinear_sample(f, np.array([[0.25, 0.5]]))
    # (1 - 0.5) * (0.75 * 1 + 0.25 * 2) + 0.5 * (0.75 * 4 + 0.25 * 5) = 0.625 + 2.125
    np.testing.assert_allclose(out, [[2.75, 27.5]], rtol=0, atol=1e-15)
    dmap, dxy = bilinear_sample_backward(np.array([[1.0, 1.0]]), cache)
    w = np.array([[0.375, 0.125, 0.0], [0.375, 0.125, 0.0]])
    np.testing.assert_allclose(dmap, [w, w], rtol=0, atol=1e-15)
    # d/dx = 0.5 (2 - 1) + 0.5 (5 - 4) = 1 per unit channel; d/dy = 0.75 (4 - 1) + 0.25 (5 - 2) = 3
    np.testing.assert_allclose(dxy, [[11.0, 33.0]], rtol=0, atol=1e-14)


def test_bilinear_pixel_centres_and_border_rule():
    f = np.arange(6.0).reshape(1, 2, 3) + 1.0  # [[1, 2, 3], [4, 5, 6]]
    xy = np.array([[0.0, 0.0], [2.0, 1.0], [1.0, 0.0],  # pixel centres: exact values
                   [-0.5, 0.0], [2.5, 1.0], [0.0, -0.5],  # on the map's outer edge: half
                   [-1.0, 0.0], [3.0, 0.0], [0.0, 2.0], [0.0, -1.0],  # one pixel out: 0
                   [1e30, 0.0], [0.0, -1e30]])  # far outside: 0, no overflow
    out, cache = bilinear_sample(f, xy)
    np.testing.assert_array_equal(out[:, 0], [1, 6, 2, 0.5, 3, 0.5, 0, 0, 0, 0, 0, 0])
    dmap, dxy = bilinear_sample_backward(np.ones_like(out), cache)
    np.testing.assert_array_equal(dxy[[7, 8, 10, 11]], 0)  # x = W, y = H and beyond: no gradient
    # at x = -1 (y = -1) exactly the cell is [-1, 0]: the one-sided slope towards the map, f(0, 0) = 1
    assert dxy[6, 0] == 1.0 and dxy[9, 1] == 1.0
    # at x = W - 1 exactly the cell is [W - 1, W]: d/dx = 0 - f = -6 (torch's one-sided rule)
    assert dxy[1, 0] == -6.0


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_bilinear_gradcheck(mode):
    rng = np.random.default_rng(0)
    inp = {"feature_map": rng.standard_normal((2, 3, 4)), "xy": _off_kink_xy(rng, 9, 3, 4)}
    # cell boundaries (integer x or y, the map's borders included) are kinks of the cell choice
    gradcheck(_bil_fwd, _bil_bwd, inp, ["feature_map", "xy"], mode=mode, kinks=lambda d: {"cell": grid_offsets(d["xy"])})


def test_bilinear_backward_linear_and_fresh_buffers():
    rng = np.random.default_rng(1)
    f = rng.standard_normal((3, 5, 4))
    out, cache = bilinear_sample(f, _off_kink_xy(rng, 7, 5, 4))
    d1, d2 = rng.standard_normal(out.shape), rng.standard_normal(out.shape)
    (m1, x1), (m2, x2) = bilinear_sample_backward(d1, cache), bilinear_sample_backward(d2, cache)
    m3, x3 = bilinear_sample_backward(2 * d1 + d2, cache)
    np.testing.assert_allclose(m3, 2 * m1 + m2, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(x3, 2 * x1 + x2, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_bilinear_dtype_stable_and_empty(dtype):
    f = np.ones((2, 3, 4), dtype)
    out, cache = bilinear_sample(f, np.zeros((0, 2), dtype))
    assert out.shape == (0, 2) and out.dtype == dtype
    dmap, dxy = bilinear_sample_backward(np.zeros((0, 2), dtype), cache)
    assert dmap.shape == (2, 3, 4) and dmap.dtype == dtype and dxy.shape == (0, 2) and not dmap.any()
    out, _ = bilinear_sample(np.zeros((0, 3, 4), dtype), np.full((2, 2), 0.5, dtype))
    assert out.shape == (2, 0)
    out, _ = bilinear_sample(np.zeros((1, 0, 0), dtype), np.full((2, 2), 0.5, dtype))
    np.testing.assert_array_equal(out, np.zeros((2, 1)))
    out, cache = bilinear_sample(f, np.array([[1.5, 0.5]], dtype))  # one point
    assert out.dtype == dtype and out.shape == (1, 2)
    np.testing.assert_array_equal(out, np.ones((1, 2)))


def test_bilinear_float32_matches_float64():
    rng = np.random.default_rng(2)
    f = rng.standard_normal((3, 6, 5))
    xy = _off_kink_xy(rng, 20, 6, 5)
    o64, _ = bilinear_sample(f, xy)
    o32, _ = bilinear_sample(f.astype(np.float32), xy.astype(np.float32))
    np.testing.assert_allclose(o32, o64, rtol=1e-5, atol=1e-5)


def test_bilinear_bad_input():
    f = np.zeros((1, 2, 2))
    with pytest.raises(ValueError, match="feature_map"):
        bilinear_sample(np.full((1, 2, 2), np.nan), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="xy"):
        bilinear_sample(f, np.array([[np.inf, 0.0]]))
    with pytest.raises(ValueError, match="xy"):
        bilinear_sample(f, np.zeros((1, 2), np.float32))
    with pytest.raises(ValueError, match="xy"):
        bilinear_sample(f, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="feature_map"):
        bilinear_sample(np.zeros((2, 2)), np.zeros((1, 2)))
    _, cache = bilinear_sample(f, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="dout"):
        bilinear_sample_backward(np.zeros((1, 2)), cache)
    with pytest.raises(ValueError, match="dout"):
        bilinear_sample_backward(np.array([[np.nan]]), cache)


# --------------------------------------------------------------------------- scatter_mean_2d / gather_2d


def test_scatter_mean_worked_example():
    features = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [6.0, 60.0], [5.0, 50.0]])
    pix = np.array([[0, 1, 2], [0, 0, 0], [0, 1, 2], [1, 1, 2], [0, 1, 2]])  # rows 0, 2, 4 share a site
    site, upix, inverse, cache = scatter_mean_2d(features, pix, (2, 3))
    # first-seen order: (0,1,2) then (0,0,0) then (1,1,2) (batch 1 is its own site)
    np.testing.assert_array_equal(upix, [[0, 1, 2], [0, 0, 0], [1, 1, 2]])
    assert upix.dtype == np.int32 and inverse.dtype == np.int64
    np.testing.assert_array_equal(inverse, [0, 1, 0, 2, 0])
    np.testing.assert_allclose(site, [[3.0, 30.0], [2.0, 20.0], [6.0, 60.0]], rtol=0, atol=1e-15)
    dfeat = scatter_mean_2d_backward(np.array([[3.0, 3.0], [1.0, 2.0], [4.0, 4.0]]), cache)
    np.testing.assert_allclose(dfeat, [[1, 1], [1, 2], [1, 1], [4, 4], [1, 1]], rtol=0, atol=1e-15)
    back, gcache = gather_2d(site, inverse)
    np.testing.assert_array_equal(back, site[inverse])
    dsite = gather_2d_backward(np.ones((5, 2)), gcache)
    np.testing.assert_array_equal(dsite, [[3, 3], [1, 1], [1, 1]])


def _sm_fwd(inp):
    return {"out": scatter_mean_2d(inp["features"], inp["pix"], (3, 2))[0]}


def _sm_bwd(inp, d):
    return {"features": scatter_mean_2d_backward(d["out"], scatter_mean_2d(inp["features"], inp["pix"], (3, 2))[3])}


def _ga_fwd(inp):
    return {"out": gather_2d(inp["site"], inp["inverse"])[0]}


def _ga_bwd(inp, d):
    return {"site": gather_2d_backward(d["out"], gather_2d(inp["site"], inp["inverse"])[1])}


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_scatter_mean_and_gather_gradcheck(mode):
    rng = np.random.default_rng(3)
    pix = np.stack([rng.integers(0, 2, 11), rng.integers(0, 3, 11), rng.integers(0, 2, 11)], axis=1)
    gradcheck(_sm_fwd, _sm_bwd, {"features": rng.standard_normal((11, 3)), "pix": pix}, ["features"], mode=mode)
    inverse = rng.integers(0, 4, size=9)
    gradcheck(_ga_fwd, _ga_bwd, {"site": rng.standard_normal((4, 3)), "inverse": inverse}, ["site"], mode=mode)


def test_scatter_mean_backward_linear():
    rng = np.random.default_rng(4)
    pix = np.stack([np.zeros(8, int), rng.integers(0, 2, 8), rng.integers(0, 2, 8)], axis=1)
    site, _, inverse, cache = scatter_mean_2d(rng.standard_normal((8, 2)), pix, (2, 2))
    d1, d2 = rng.standard_normal(site.shape), rng.standard_normal(site.shape)
    np.testing.assert_allclose(scatter_mean_2d_backward(2 * d1 + d2, cache),
                               2 * scatter_mean_2d_backward(d1, cache) + scatter_mean_2d_backward(d2, cache),
                               rtol=1e-13, atol=1e-13)
    _, gcache = gather_2d(site, inverse)
    e1, e2 = rng.standard_normal((8, 2)), rng.standard_normal((8, 2))
    np.testing.assert_allclose(gather_2d_backward(2 * e1 + e2, gcache),
                               2 * gather_2d_backward(e1, gcache) + gather_2d_backward(e2, gcache),
                               rtol=1e-13, atol=1e-13)


def test_scatter_mean_permutation_invariant_values():
    rng = np.random.default_rng(5)
    f = rng.standard_normal((30, 2))
    pix = np.stack([rng.integers(0, 2, 30), rng.integers(0, 4, 30), rng.integers(0, 4, 30)], axis=1)
    site, upix, inv, _ = scatter_mean_2d(f, pix, (4, 4))
    perm = rng.permutation(30)
    site2, upix2, _, _ = scatter_mean_2d(f[perm], pix[perm], (4, 4))
    a = {tuple(p): s for p, s in zip(upix.tolist(), site)}
    b = {tuple(p): s for p, s in zip(upix2.tolist(), site2)}
    assert a.keys() == b.keys() and len(a) == len(np.unique(pix, axis=0))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-13, atol=1e-14)
    # first-seen order: the first row of each site appears in increasing order
    first = [int(np.flatnonzero(inv == u)[0]) for u in range(len(upix))]
    assert first == sorted(first)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_scatter_mean_empty_one_and_dtype(dtype):
    site, upix, inv, cache = scatter_mean_2d(np.zeros((0, 4), dtype), np.zeros((0, 3), np.int64), (5, 5))
    assert site.shape == (0, 4) and site.dtype == dtype and upix.shape == (0, 3) and inv.shape == (0,)
    assert scatter_mean_2d_backward(np.zeros((0, 4), dtype), cache).shape == (0, 4)
    out, gcache = gather_2d(site, inv)
    assert out.shape == (0, 4) and gather_2d_backward(np.zeros((0, 4), dtype), gcache).shape == (0, 4)
    site, upix, inv, _ = scatter_mean_2d(np.full((1, 2), 3, dtype), np.array([[0, 4, 4]]), (5, 5))
    assert site.dtype == dtype
    np.testing.assert_array_equal(site, [[3, 3]])
    np.testing.assert_array_equal(upix, [[0, 4, 4]])


def test_scatter_mean_bad_input():
    f = np.zeros((2, 1))
    with pytest.raises(ValueError, match="pix"):
        scatter_mean_2d(f, np.array([[0, 2, 0], [0, 0, 0]]), (2, 2))
    with pytest.raises(ValueError, match="pix"):
        scatter_mean_2d(f, np.array([[0, 0, -1], [0, 0, 0]]), (2, 2))
    with pytest.raises(ValueError, match="batch"):
        scatter_mean_2d(f, np.array([[-1, 0, 0], [0, 0, 0]]), (2, 2))
    with pytest.raises(ValueError, match="pix"):
        scatter_mean_2d(f, np.zeros((2, 3)), (2, 2))
    with pytest.raises(ValueError, match="pix"):
        scatter_mean_2d(f, np.zeros((3, 3), int), (2, 2))
    with pytest.raises(ValueError, match="features"):
        scatter_mean_2d(np.array([[np.nan], [0.0]]), np.zeros((2, 3), int), (2, 2))
    with pytest.raises(ValueError, match="grid_shape"):
        scatter_mean_2d(f, np.zeros((2, 3), int), (2,))
    with pytest.raises(ValueError, match="inverse"):
        gather_2d(np.zeros((2, 1)), np.array([2]))
    with pytest.raises(ValueError, match="site_features"):
        gather_2d(np.array([[np.inf]]), np.array([0]))
    _, _, _, cache = scatter_mean_2d(f, np.zeros((2, 3), int), (2, 2))
    with pytest.raises(ValueError, match="dsite"):
        scatter_mean_2d_backward(np.zeros((2, 1)), cache)
