import numpy as np
import pytest

from cmfiou_ref.ops.group import group_points, group_points_backward
from cmfiou_ref.testing import gradcheck


def _fwd(inp):
    return {"out": group_points(inp["features"], inp["idx"])[0]}


def _bwd(inp, d):
    return {"features": group_points_backward(d["out"], group_points(inp["features"], inp["idx"])[1])}


def test_worked_example():
    # Three points with two channels; two groups of two neighbours; point 2 is picked twice.
    features = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    idx = np.array([[2, 0], [2, 1]])
    out, cache = group_points(features, idx)
    np.testing.assert_array_equal(out, [[[3, 30], [1, 10]], [[3, 30], [2, 20]]])
    dout = np.ones_like(out)
    # point 2 receives two gradients, points 0 and 1 one each
    np.testing.assert_array_equal(group_points_backward(dout, cache), [[1, 1], [1, 1], [2, 2]])


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_gradcheck(mode):
    rng = np.random.default_rng(0)
    inp = {"features": rng.standard_normal((7, 3)), "idx": rng.integers(0, 7, size=(4, 5))}
    gradcheck(_fwd, _bwd, inp, ["features"], mode=mode)


def test_backward_linear_and_fresh_buffers():
    rng = np.random.default_rng(1)
    f = rng.standard_normal((6, 2))
    idx = rng.integers(0, 6, size=(3, 4))
    out, cache = group_points(f, idx)
    d1, d2 = rng.standard_normal(out.shape), rng.standard_normal(out.shape)
    g1, g2 = group_points_backward(d1, cache), group_points_backward(d2, cache)
    np.testing.assert_allclose(group_points_backward(2 * d1 + d2, cache), 2 * g1 + g2, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dtype_stable_and_empty(dtype):
    f = np.zeros((4, 3), dtype)
    out, cache = group_points(f, np.zeros((0, 5), np.int64))
    assert out.shape == (0, 5, 3) and out.dtype == dtype
    assert group_points_backward(np.zeros((0, 5, 3), dtype), cache).shape == (4, 3)
    out, _ = group_points(np.zeros((0, 3), dtype), np.zeros((2, 0), np.int64))
    assert out.shape == (2, 0, 3)


def test_one_point():
    out, cache = group_points(np.array([[2.0, -3.0]]), np.zeros((2, 3), np.int64))
    np.testing.assert_array_equal(out, np.broadcast_to([2.0, -3.0], (2, 3, 2)))
    dout = np.arange(12.0).reshape(2, 3, 2)
    np.testing.assert_array_equal(group_points_backward(dout, cache), [[30.0, 36.0]])  # all six slots


def test_bad_input():
    with pytest.raises(ValueError, match="features"):
        group_points(np.array([[np.nan, 1.0]]), np.zeros((1, 1), np.int64))
    with pytest.raises(ValueError, match="features"):
        group_points(np.array([[1.0, -np.inf]]), np.zeros((1, 1), np.int64))
    with pytest.raises(ValueError, match="idx"):
        group_points(np.zeros((3, 2)), np.array([[1.0]]))
    _, cache = group_points(np.zeros((3, 2)), np.array([[0]]))
    with pytest.raises(ValueError, match="dout"):
        group_points_backward(np.array([[[np.nan, 0.0]]]), cache)
    with pytest.raises(ValueError, match="idx"):
        group_points(np.zeros((3, 2)), np.array([[3]]))
    with pytest.raises(ValueError, match="idx"):
        group_points(np.zeros((3, 2)), np.array([[-1]]))
    with pytest.raises(ValueError, match="features"):
        group_points(np.zeros((3, 2), np.int32), np.array([[0]]))
    _, cache = group_points(np.zeros((3, 2)), np.array([[0]]))
    with pytest.raises(ValueError, match="dout"):
        group_points_backward(np.zeros((1, 1, 2), np.float32), cache)
