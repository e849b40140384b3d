import numpy as np
import pytest

from cmfiou_ref.ops.ball_query import ball_query
from cmfiou_ref.ops.set_abstraction import (set_abstraction, set_abstraction_backward, set_abstraction_sampled,
                                            set_abstraction_sampled_backward)
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import fps_gaps, set_abstraction_kinks, smallest_margins

RADIUS = 0.8


def _mlp_from(inp, n_layers):
    return [(inp[f"w{l}"], inp.get(f"b{l}")) for l in range(n_layers)]


def _make(seed, n, c, m, s, widths, bias=(True, True), empty_centre=True):
    rng = np.random.default_rng(seed)
    inp = {"xyz": rng.uniform(-1, 1, size=(n, 3)), "features": rng.standard_normal((n, c))}
    centres = rng.uniform(-0.8, 0.8, size=(m, 3))
    if empty_centre:
        centres[-1] = [5.0, 5.0, 5.0]
    inp["new_xyz"] = centres
    ci = 3 + c
    for l, co in enumerate(widths):
        inp[f"w{l}"] = rng.standard_normal((co, ci)) / np.sqrt(ci)
        if bias[l]:
            inp[f"b{l}"] = 0.1 * rng.standard_normal(co)
        ci = co
    return inp


def _kinks(n_layers, nsample):
    """Indicators of every kink the check could cross: ball boundary, ReLU at 0, max ties over distinct
    neighbours (cmfiou_ref.testing.kinks; gradcheck(kinks=...) asserts the step never reaches one)."""
    def fn(inp):
        mlp = _mlp_from(inp, n_layers)
        _, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, nsample, mlp)
        return set_abstraction_kinks(cache, mlp, inp["xyz"], inp["new_xyz"], RADIUS)
    return fn


def _forward(n_layers, nsample):
    def fwd(inp):
        out, _ = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, nsample,
                                 _mlp_from(inp, n_layers))
        return {"out": out}
    return fwd


def _backward(n_layers, nsample):
    def bwd(inp, d):
        _, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, nsample,
                                   _mlp_from(inp, n_layers))
        g = set_abstraction_backward(d["out"], cache)
        grads = {"xyz": g.dxyz, "features": g.dfeatures, "new_xyz": g.dnew_xyz}
        for l in range(n_layers):
            grads[f"w{l}"] = g.dweights[l]
            if g.dbiases[l] is not None:
                grads[f"b{l}"] = g.dbiases[l]
        return grads
    return bwd


def test_worked_example():
    xyz = np.array([[0, 0, 0], [0.5, 0, 0], [3, 0, 0]], dtype=np.float64)
    features = np.array([[1.0], [2.0], [5.0]])
    w = np.array([[1.0, 0, 0, 1], [0, 0, 0, -1]])
    b = np.array([0.0, 0.5])
    out, cache = set_abstraction(xyz, features, np.zeros((1, 3)), 1.0, 2, [(w, b)])
    # grouped [rel_xyz, f]: s0 = [0, 0, 0, 1], s1 = [0.5, 0, 0, 2]
    # layer: s0 -> relu([1, -0.5]) = [1, 0]; s1 -> relu([2.5, -1.5]) = [2.5, 0]; max -> [2.5, 0]
    np.testing.assert_array_equal(out, [[2.5, 0.0]])
    g = set_abstraction_backward(np.ones((1, 2)), cache)
    # channel 0: arg-max s1 -> dg[s1] = w[0]; channel 1: ReLU off at both s -> nothing
    np.testing.assert_array_equal(g.dxyz, [[0, 0, 0], [1, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(g.dnew_xyz, [[-1, 0, 0]])
    np.testing.assert_array_equal(g.dfeatures, [[0], [1], [0]])
    np.testing.assert_array_equal(g.dweights[0], [[0.5, 0, 0, 2], [0, 0, 0, 0]])
    np.testing.assert_array_equal(g.dbiases[0], [1, 0])


def test_max_tie_goes_to_lowest_slot():
    # one hit padded to 3 slots: all slots are equal, the gradient goes to slot 0 only (once)
    xyz = np.array([[0.1, 0.0, 0.0]])
    w = np.eye(4)
    out, cache = set_abstraction(xyz, np.array([[2.0]]), np.zeros((1, 3)), 1.0, 3, [(w, None)])
    np.testing.assert_allclose(out, [[0.1, 0, 0, 2.0]])
    g = set_abstraction_backward(np.ones((1, 4)), cache)
    # channels 1, 2 are 0 after the ReLU (derivative 0); channels 0 and 3 route once to row 0
    np.testing.assert_array_equal(g.dxyz, [[1, 0, 0]])
    np.testing.assert_array_equal(g.dfeatures, [[1]])


@pytest.mark.parametrize("mode,seed,n,m,nsample", [("full", 0, 12, 4, 3), ("projection", 1, 60, 10, 6)])
def test_gradcheck(mode, seed, n, m, nsample):
    inp = _make(seed, n, 2, m, nsample, widths=(6, 4), bias=(True, False))
    margins = smallest_margins(_kinks(2, nsample)(inp))
    assert min(margins.values()) > 1e-4, margins  # margin >> eps = 1e-6
    _, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, nsample, _mlp_from(inp, 2))
    assert cache.empty[-1] and not cache.empty[:-1].all() and (cache.count == nsample).any()
    gradcheck(_forward(2, nsample), _backward(2, nsample), inp, ["xyz", "features", "new_xyz", "w0", "b0", "w1"],
              mode=mode, kinks=_kinks(2, nsample))


def test_empty_ball_gives_mlp_of_zero_and_no_point_gradient():
    inp = _make(3, 10, 2, 3, 4, widths=(5,))
    mlp = _mlp_from(inp, 1)
    out, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 4, mlp)
    assert cache.count[-1] == 0
    np.testing.assert_allclose(out[-1], np.maximum(inp["b0"], 0), rtol=0, atol=0)
    dout = np.zeros_like(out)
    dout[-1] = 1.0
    g = set_abstraction_backward(dout, cache)
    assert not g.dxyz.any() and not g.dfeatures.any() and not g.dnew_xyz.any() and not g.dweights[0].any()
    np.testing.assert_array_equal(g.dbiases[0], (inp["b0"] > 0).astype(float))  # 4 equal slots, one routed


def test_backward_linear_in_dout():
    inp = _make(4, 30, 3, 6, 5, widths=(7, 3))
    out, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 5, _mlp_from(inp, 2))
    rng = np.random.default_rng(0)
    d1, d2 = rng.standard_normal(out.shape), rng.standard_normal(out.shape)
    g1, g2, g3 = (set_abstraction_backward(d, cache) for d in (d1, d2, 2 * d1 - d2))
    for a, b, c in [(g1.dxyz, g2.dxyz, g3.dxyz), (g1.dfeatures, g2.dfeatures, g3.dfeatures),
                    (g1.dweights[1], g2.dweights[1], g3.dweights[1]), (g1.dbiases[0], g2.dbiases[0], g3.dbiases[0])]:
        np.testing.assert_allclose(c, 2 * a - b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dtype_stable_zero_size_and_options(dtype):
    inp = {k: v.astype(dtype) for k, v in _make(5, 20, 2, 4, 3, widths=(4,)).items()}
    mlp = _mlp_from(inp, 1)
    out, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 3, mlp)
    assert out.shape == (4, 4) and out.dtype == dtype
    g = set_abstraction_backward(np.ones_like(out), cache)
    assert g.dxyz.dtype == dtype and g.dfeatures.dtype == dtype and g.dweights[0].dtype == dtype
    # M = 0
    out, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"][:0], RADIUS, 3, mlp)
    assert out.shape == (0, 4)
    g = set_abstraction_backward(out, cache)
    assert not g.dxyz.any() and g.dweights[0].shape == (4, 5) and not g.dweights[0].any()
    # N = 0: every ball is empty
    out, _ = set_abstraction(inp["xyz"][:0], inp["features"][:0], inp["new_xyz"], RADIUS, 3, mlp)
    np.testing.assert_allclose(out, np.broadcast_to(np.maximum(inp["b0"], 0), (4, 4)))
    # features None (xyz only) and use_xyz False (features only); an empty MLP is a plain max
    w3 = np.eye(3, dtype=dtype)
    out, _ = set_abstraction(inp["xyz"], None, inp["new_xyz"], RADIUS, 3, [(w3, None)])
    assert out.shape == (4, 3)
    out, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 3, [], use_xyz=False)
    idx, count = ball_query(inp["xyz"], inp["new_xyz"], RADIUS, 3)
    expected = np.where((count > 0)[:, None], inp["features"][idx].max(axis=1), 0)
    np.testing.assert_array_equal(out, expected)
    assert not set_abstraction_backward(np.ones_like(out), cache).dxyz.any()


def test_sampled_wrapper_gradcheck():
    inp = _make(6, 16, 2, 2, 4, widths=(5,), empty_centre=False)
    del inp["new_xyz"]

    def fwd(i):
        new_xyz, out, _ = set_abstraction_sampled(i["xyz"], i["features"], 5, RADIUS, 4, _mlp_from(i, 1))
        return {"new_xyz": new_xyz, "out": out}

    def bwd(i, d):
        _, _, cache = set_abstraction_sampled(i["xyz"], i["features"], 5, RADIUS, 4, _mlp_from(i, 1))
        g = set_abstraction_sampled_backward(d["out"], cache, d["new_xyz"])
        return {"xyz": g.dxyz, "features": g.dfeatures, "w0": g.dweights[0], "b0": g.dbiases[0]}

    new_xyz, _, cache = set_abstraction_sampled(inp["xyz"], inp["features"], 5, RADIUS, 4, _mlp_from(inp, 1))
    np.testing.assert_array_equal(new_xyz, inp["xyz"][cache.sample_idx])

    def kinks(i):  # the centres are FPS picks of xyz: the same kinks around the picked centres
        mlp = _mlp_from(i, 1)
        new, _, c = set_abstraction_sampled(i["xyz"], i["features"], 5, RADIUS, 4, mlp)
        return dict(set_abstraction_kinks(c.sa, mlp, i["xyz"], new, RADIUS), fps=fps_gaps(i["xyz"], c.sample_idx))

    gradcheck(fwd, bwd, inp, ["xyz", "features", "w0", "b0"], mode="full", kinks=kinks)


def test_bad_input():
    inp = _make(7, 8, 2, 3, 3, widths=(4, 2))
    mlp = _mlp_from(inp, 2)
    bad = inp["features"].copy()
    bad[1, 1] = np.nan
    with pytest.raises(ValueError, match="features"):
        set_abstraction(inp["xyz"], bad, inp["new_xyz"], RADIUS, 3, mlp)
    with pytest.raises(ValueError, match="new_xyz"):
        set_abstraction(inp["xyz"], inp["features"], np.full((1, 3), np.inf), RADIUS, 3, mlp)
    bad_xyz = inp["xyz"].copy()
    bad_xyz[2, 0] = -np.inf
    with pytest.raises(ValueError, match="xyz"):
        set_abstraction(bad_xyz, inp["features"], inp["new_xyz"], RADIUS, 3, mlp)
    with pytest.raises(ValueError, match="radius"):
        set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], np.nan, 3, mlp)
    with pytest.raises(ValueError, match="mlp"):
        set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 3, None)
    with pytest.raises(ValueError, match=r"mlp\[0\]"):
        set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 3, [mlp[0][0]])
    with pytest.raises(ValueError, match=r"mlp\[1\]"):
        set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 3, [mlp[0], (np.zeros((2, 3)), None)])
    with pytest.raises(ValueError, match=r"mlp\[0\]"):
        set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 3, mlp, use_xyz=False)
    with pytest.raises(ValueError, match="features"):
        set_abstraction(inp["xyz"], None, inp["new_xyz"], RADIUS, 3, [], use_xyz=False)
    with pytest.raises(ValueError, match="nsample"):
        set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 0, mlp)
    with pytest.raises(ValueError, match="features"):
        set_abstraction(inp["xyz"], inp["features"][:5], inp["new_xyz"], RADIUS, 3, mlp)
    _, cache = set_abstraction(inp["xyz"], inp["features"], inp["new_xyz"], RADIUS, 3, mlp)
    with pytest.raises(ValueError, match="dout"):
        set_abstraction_backward(np.zeros((3, 2), np.float32), cache)
