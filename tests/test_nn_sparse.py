import numpy as np
import pytest

from cmfiou_ref.nn import sparse as sp
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import relu_margins


def _tensor(rng, shape=(5, 6, 5), n=20, c=3, batch_size=2):
    flat = rng.choice(batch_size * int(np.prod(shape)), size=n, replace=False)
    idx = np.stack(np.unravel_index(flat, (batch_size,) + shape), axis=1).astype(np.int32)
    return sp.SparseTensor(rng.standard_normal((n, c)), idx, shape, batch_size)


def test_sparse_tensor_validation():
    idx = np.array([[0, 1, 1, 1], [0, 1, 1, 1]], np.int32)
    with pytest.raises(ValueError, match="duplicate"):
        sp.SparseTensor(np.zeros((2, 1)), idx, (3, 3, 3), 1)
    with pytest.raises(ValueError, match="features"):
        sp.SparseTensor(np.zeros((3, 1)), idx[:1], (3, 3, 3), 1)
    x = sp.SparseTensor(np.zeros((1, 2)), idx[:1], (3, 3, 3), 1)
    assert x.indices.dtype == np.int32 and x.ndim == 3 and "V=1" in repr(x)
    y = x.replace_feature(np.ones((1, 5)))
    assert y.indice_dict is x.indice_dict and y.indices is x.indices


def test_keys_share_rulebooks_and_inverse_restores_sites():
    rng = np.random.default_rng(0)
    x = _tensor(rng)
    w = rng.standard_normal((4, 3, 3, 3, 3))
    y, _ = sp.subm_conv(x, w, indice_key="subm1")
    rb = x.indice_dict["subm1"]
    y2, _ = sp.subm_conv(y.replace_feature(y.features[:, :3]), w, indice_key="subm1")
    with pytest.raises(ValueError, match="dilation"):
        sp.subm_conv(y.replace_feature(y.features[:, :3]), w, dilation=2, indice_key="subm1")
    assert y2.indice_dict["subm1"] is rb and y2.indice_dict is x.indice_dict
    np.testing.assert_array_equal(y.indices, x.indices)
    down, _ = sp.sparse_conv(y, rng.standard_normal((4, 3, 3, 3, 4)), stride=2, padding=1, indice_key="sp2")
    assert down.spatial_shape == (3, 3, 3)
    up, _ = sp.inverse_conv(down, rng.standard_normal((3, 3, 3, 3, 4)), indice_key="sp2")
    np.testing.assert_array_equal(up.indices, x.indices)
    assert up.spatial_shape == x.spatial_shape and up.features.shape == (20, 3)
    with pytest.raises(ValueError, match="indice_key: 'sp2' already holds"):  # spconv: reuse is subm-only
        sp.sparse_conv(y, rng.standard_normal((4, 3, 3, 3, 4)), stride=2, padding=1, indice_key="sp2")
    with pytest.raises(ValueError, match="indice_key: 'subm1' already holds"):
        sp.sparse_conv(y, rng.standard_normal((4, 3, 3, 3, 4)), stride=2, padding=1, indice_key="subm1")
    assert x.indice_dict["subm1"] is rb and x.indice_dict["sp2"].kind == "conv"
    with pytest.raises(ValueError, match="spatial_shape"):  # same sites, another grid
        sp.subm_conv(sp.SparseTensor(x.features, x.indices, (6, 6, 6), 2, x.indice_dict), w, indice_key="subm1")
    with pytest.raises(ValueError, match="indice_key"):
        sp.inverse_conv(down, rng.standard_normal((3, 3, 3, 3, 4)), indice_key="nope")
    with pytest.raises(ValueError, match="indice_key"):
        sp.inverse_conv(down, rng.standard_normal((3, 3, 3, 3, 4)), indice_key="subm1")
    with pytest.raises(ValueError, match="spatial_shape"):
        # up sits on the fine grid, not on the coarse output grid of "sp2"
        sp.inverse_conv(up.replace_feature(np.zeros((20, 4))), rng.standard_normal((3, 3, 3, 3, 4)), indice_key="sp2")
    with pytest.raises(ValueError, match="sites differ"):
        # the coarse sites of "sp2" in another order
        shuffled = sp.SparseTensor(down.features[::-1], down.indices[::-1], down.spatial_shape, 2, down.indice_dict)
        sp.inverse_conv(shuffled, rng.standard_normal((3, 3, 3, 3, 4)), indice_key="sp2")
    with pytest.raises(ValueError, match="indice_key"):
        sp.subm_conv(down, rng.standard_normal((4, 3, 3, 3, 4)), indice_key="sp2")
    with pytest.raises(ValueError, match="spatial_shape"):  # the coarse grid, not subm1's
        sp.subm_conv(down, rng.standard_normal((4, 3, 3, 3, 4)), indice_key="subm1")
    with pytest.raises(ValueError, match="sites differ"):  # subm1's grid, its sites in another order
        sp.subm_conv(sp.SparseTensor(x.features[::-1], x.indices[::-1], x.spatial_shape, 2, x.indice_dict), w,
                     indice_key="subm1")
    with pytest.raises(ValueError, match="weight"):
        sp.subm_conv(x, rng.standard_normal((4, 3, 3, 3)))


def test_add_to_dense_height_compression_worked_example():
    idx = np.array([[0, 1, 0, 1], [1, 0, 1, 0]], np.int32)
    a = sp.SparseTensor(np.array([[1.0, 2.0], [3.0, 4.0]]), idx, (2, 2, 2), 2)
    b = a.replace_feature(np.array([[10.0, 20.0], [30.0, 40.0]]))
    s, cache = sp.add(a, b)
    np.testing.assert_array_equal(s.features, [[11, 22], [33, 44]])
    da, db = sp.add_backward(np.ones((2, 2)), cache)
    np.testing.assert_array_equal(da, np.ones((2, 2)))
    np.testing.assert_array_equal(db, np.ones((2, 2)))
    dense, dcache = sp.to_dense(s)
    assert dense.shape == (2, 2, 2, 2, 2)  # (B, C, z, y, x)
    assert dense[0, :, 1, 0, 1].tolist() == [11, 22] and dense[1, :, 0, 1, 0].tolist() == [33, 44]
    assert np.count_nonzero(dense) == 4
    bev, hcache = sp.height_compression(dense)
    assert bev.shape == (2, 4, 2, 2)
    # channel c * D + z: site 0 (z = 1) -> channels 1, 3; site 1 (z = 0) -> channels 0, 2
    assert bev[0, 3, 0, 1] == 22 and bev[0, 1, 0, 1] == 11 and bev[1, 0, 1, 0] == 33 and bev[1, 2, 1, 0] == 44
    g = np.arange(bev.size, dtype=float).reshape(bev.shape)
    gd = sp.height_compression_backward(g, hcache)
    np.testing.assert_array_equal(gd.reshape(bev.shape), g)
    np.testing.assert_array_equal(sp.to_dense_backward(gd, dcache), [[gd[0, 0, 1, 0, 1], gd[0, 1, 1, 0, 1]],
                                                                     [gd[1, 0, 0, 1, 0], gd[1, 1, 0, 1, 0]]])
    with pytest.raises(ValueError, match="dout"):
        sp.to_dense_backward(gd.astype(np.float32), dcache)
    other = sp.SparseTensor(np.zeros((2, 2)), idx[::-1].copy(), (2, 2, 2), 2)
    with pytest.raises(ValueError, match="b"):
        sp.add(a, other)
    with pytest.raises(ValueError, match="b"):
        sp.add(a, sp.SparseTensor(np.zeros((2, 2)), idx, (2, 2, 3), 2))


def test_height_compression_channel_is_c_times_D_plus_z():
    # C = 3 channels, D = 2 heights (C != D, so c * D + z differs from z * C + c and from c * C + z)
    B, C, D, H, W = 2, 3, 2, 4, 5
    dense = np.random.default_rng(4).standard_normal((B, C, D, H, W))
    bev, cache = sp.height_compression(dense)
    assert bev.shape == (B, C * D, H, W)
    for c in range(C):
        for z in range(D):
            np.testing.assert_array_equal(bev[:, c * D + z], dense[:, c, z])
    g = np.random.default_rng(5).standard_normal(bev.shape)
    gd = sp.height_compression_backward(g, cache)
    for c in range(C):
        for z in range(D):
            np.testing.assert_array_equal(gd[:, c, z], g[:, c * D + z])
    with pytest.raises(ValueError, match="dense"):
        sp.height_compression(dense[0])


def test_batch_norm_defaults_and_eval_use_running_statistics():
    import inspect

    params = inspect.signature(sp.batch_norm).parameters
    assert params["eps"].default == 1e-3 and params["momentum"].default == 0.01  # OpenPCDet's BatchNorm1d
    rng = np.random.default_rng(6)
    x = _tensor(rng, c=3)
    g, b = 1 + 0.1 * rng.standard_normal(3), 0.1 * rng.standard_normal(3)
    rm, rv = rng.standard_normal(3), 1 + rng.random(3)
    rm0, rv0 = rm.copy(), rv.copy()
    y, cache = sp.batch_norm(x, g, b, rm, rv, training=False)
    np.testing.assert_allclose(y.features, g * (x.features - rm0) / np.sqrt(rv0 + 1e-3) + b, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(rm, rm0)  # eval leaves the running statistics alone
    np.testing.assert_array_equal(rv, rv0)
    assert y.indices is x.indices
    dx, _, _ = sp.batch_norm_backward(np.ones((20, 3)), cache)
    np.testing.assert_allclose(dx, np.broadcast_to(g / np.sqrt(rv0 + 1e-3), (20, 3)), rtol=1e-13)
    one = sp.SparseTensor(np.ones((1, 3)), x.indices[:1], x.spatial_shape, 2)
    with pytest.raises(ValueError, match="x"):  # torch: "Expected more than 1 value per channel"
        sp.batch_norm(one, g, b, rm, rv, training=True)


def test_batch_norm_and_relu_follow_the_ops():
    rng = np.random.default_rng(2)
    x = _tensor(rng, c=4)
    rm, rv = np.zeros(4), np.ones(4)
    y, cache = sp.batch_norm(x, np.ones(4), np.zeros(4), rm, rv, training=True)
    np.testing.assert_allclose(y.features.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(y.features.var(0), x.features.var(0) / (x.features.var(0) + 1e-3), rtol=1e-12)
    # momentum 0.01, unbiased running variance
    np.testing.assert_allclose(rm, 0.01 * x.features.mean(0), rtol=1e-12)
    np.testing.assert_allclose(rv, 0.99 + 0.01 * x.features.var(0, ddof=1), rtol=1e-12)
    r, rc = sp.relu(y)
    assert (r.features >= 0).all() and r.indices is x.indices
    np.testing.assert_array_equal(sp.relu_backward(np.ones((20, 4)), rc), (y.features > 0).astype(float))
    assert len(sp.batch_norm_backward(np.ones((20, 4)), cache)) == 3


def test_gradcheck_of_a_backbone_block():
    """subm -> BN -> ReLU -> strided conv -> inverse conv -> add skip -> BN -> dense -> height compression."""
    rng = np.random.default_rng(3)
    x0 = _tensor(rng, shape=(4, 5, 4), n=14, c=2)
    inp = {"f": x0.features, "w1": rng.standard_normal((3, 3, 3, 3, 2)), "w2": rng.standard_normal((3, 3, 3, 3, 3)),
           "w3": rng.standard_normal((3, 3, 3, 3, 3)), "g": 1 + 0.1 * rng.standard_normal(3),
           "b": 0.1 * rng.standard_normal(3)}

    def run(p):
        x = sp.SparseTensor(p["f"], x0.indices, x0.spatial_shape, 2)
        a, c1 = sp.subm_conv(x, p["w1"], indice_key="s")
        n, c2 = sp.batch_norm(a, p["g"], p["b"], np.zeros(3), np.ones(3), training=True)
        r, c3 = sp.relu(n)
        d, c4 = sp.sparse_conv(r, p["w2"], stride=2, padding=1, indice_key="d")
        u, c5 = sp.inverse_conv(d, p["w3"], indice_key="d")
        s, c6 = sp.add(u, r)
        dense, c7 = sp.to_dense(s)
        bev, c8 = sp.height_compression(dense)
        return bev, (c1, c2, c3, c4, c5, c6, c7, c8)

    def fwd(p):
        return {"out": run(p)[0]}

    def bwd(p, dd):
        _, (c1, c2, c3, c4, c5, c6, c7, c8) = run(p)
        g = sp.to_dense_backward(sp.height_compression_backward(dd["out"], c8), c7)
        du, dr_skip = sp.add_backward(g, c6)
        dd_, dw3, _ = sp.conv_backward(du, c5)
        dr, dw2, _ = sp.conv_backward(dd_, c4)
        dn = sp.relu_backward(dr + dr_skip, c3)
        da, dg, db = sp.batch_norm_backward(dn, c2)
        df, dw1, _ = sp.conv_backward(da, c1)
        return {"f": df, "w1": dw1, "w2": dw2, "w3": dw3, "g": dg, "b": db}

    def kinks(p):  # the ReLU's input: the BN output's features
        x = sp.SparseTensor(p["f"], x0.indices, x0.spatial_shape, 2)
        a, _ = sp.subm_conv(x, p["w1"], indice_key="s")
        n, _ = sp.batch_norm(a, p["g"], p["b"], np.zeros(3), np.ones(3), training=True)
        return {"relu": relu_margins(n.features)}

    gradcheck(fwd, bwd, inp, list(inp), mode="projection", n_projections=3, kinks=kinks)
