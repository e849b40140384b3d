"""The test harness itself must be able to fail."""

import numpy as np
import pytest

from cmfiou_ref.testing import GradcheckError, assert_bit_identical, assert_close_to_golden, gradcheck


def _square(inp):
    return {"y": inp["x"] ** 2}


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_gradcheck_accepts_correct_and_rejects_wrong(mode):
    inp = {"x": np.array([0.5, -1.5, 2.0])}
    gradcheck(_square, lambda i, d: {"x": 2 * i["x"] * d["y"]}, inp, ["x"], mode=mode)
    with pytest.raises(GradcheckError):
        gradcheck(_square, lambda i, d: {"x": 2.001 * i["x"] * d["y"]}, inp, ["x"], mode=mode)


def test_gradcheck_full_catches_cross_terms():
    # y = [x0 * x1, x1]: a backward that forgets the cross term must fail.
    fwd = lambda i: {"y": np.array([i["x"][0] * i["x"][1], i["x"][1]])}
    good = lambda i, d: {"x": np.array([d["y"][0] * i["x"][1], d["y"][0] * i["x"][0] + d["y"][1]])}
    bad = lambda i, d: {"x": np.array([d["y"][0] * i["x"][1], d["y"][1]])}
    inp = {"x": np.array([1.3, -0.7])}
    gradcheck(fwd, good, inp, ["x"], mode="full")
    with pytest.raises(GradcheckError):
        gradcheck(fwd, bad, inp, ["x"], mode="full")


def test_golden_assert():
    g = np.array([1.0, 0.0])
    assert_close_to_golden(np.array([1.0 + 1e-9, 1e-9]), g, rtol=1e-6, atol=1e-8)
    with pytest.raises(AssertionError):
        assert_close_to_golden(np.array([1.0, 1e-6]), g, rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="atol"):
        assert_close_to_golden(g, g, rtol=1e-6, atol=0.0)
    with pytest.raises(AssertionError):
        assert_close_to_golden(np.array([1, 2]), np.array([1, 3]), rtol=0, atol=1)
    with pytest.raises(AssertionError, match="dtype"):
        assert_close_to_golden(g.astype(np.float32), g, rtol=1e-6, atol=1e-8)
    assert_bit_identical(g, g.copy())
    with pytest.raises(AssertionError):
        assert_bit_identical(g, g + 1e-300)


# ---------------------------------------------------------------------------------------------------
# cmfiou_ref.testing.kinks: gradient checks must refuse inputs at a kink, and pass away from it

from cmfiou_ref.testing import kinks as K  # noqa: E402


def _relu(inp):
    return {"y": np.maximum(inp["x"], 0.0)}


def _relu_b(inp, d):
    return {"x": (inp["x"] > 0) * d["y"]}


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_gradcheck_with_kinks_refuses_an_input_at_the_relu_kink(mode):
    near = {"x": np.array([0.7, -1.2, 3e-7, 2.0])}  # 3e-7 is within the 1e-6 step of ReLU's kink
    with pytest.raises(K.KinkError, match="relu"):
        gradcheck(_relu, _relu_b, near, ["x"], mode=mode, kinks=lambda i: {"relu": K.relu_margins(i["x"])})
    far = {"x": np.array([0.7, -1.2, 0.3, 2.0])}
    gradcheck(_relu, _relu_b, far, ["x"], mode=mode, kinks=lambda i: {"relu": K.relu_margins(i["x"])})


def test_max_gaps_ignore_copies_of_the_same_source():
    x = np.array([[3.0, 1.0, 3.0, 2.0]])  # slots 0 and 2 are the same point (key 7): no tie
    np.testing.assert_array_equal(K.max_gaps(x, 1, keys=np.array([[7, 1, 7, 2]])), [1.0])
    np.testing.assert_array_equal(K.max_gaps(x, 1), [0.0])  # without keys: an exact tie
    assert K.max_gaps(np.array([[1.0, 1.0]]), 1, keys=np.array([[4, 4]]))[0] == np.inf


def test_max_pool_tie_is_caught_by_the_stencil():
    from cmfiou_ref.ops import dense as D

    x = np.array([[1.0, 2.0, 2.0 + 1e-7, 0.5]])  # top-2 gap 1e-7 < the step's reach
    fwd = lambda i: {"y": D.max_pool(i["x"], 1)[0]}
    bwd = lambda i, d: {"x": D.max_pool_backward(d["y"], D.max_pool(i["x"], 1)[1])}
    with pytest.raises(K.KinkError, match="max"):
        gradcheck(fwd, bwd, {"x": x}, ["x"], mode="full", kinks=lambda i: {"max": K.max_gaps(i["x"], 1)})
    x[0, 2] = 2.5
    gradcheck(fwd, bwd, {"x": x}, ["x"], mode="full", kinks=lambda i: {"max": K.max_gaps(i["x"], 1)})


def test_dedupe_and_jitter_duplicate_points():
    xyz = np.array([[0.0, 0, 0], [1, 2, 3], [0, 0, 0], [1, 2, 3], [5, 5, 5]])
    f = np.arange(5.0)[:, None]
    u, fu = K.dedupe_points(xyz, f)
    np.testing.assert_array_equal(u, xyz[[0, 1, 4]])
    np.testing.assert_array_equal(fu[:, 0], [0, 1, 4])
    j = K.jitter_duplicates(xyz, np.random.default_rng(0), 1e-3)
    np.testing.assert_array_equal(j[[0, 1, 4]], xyz[[0, 1, 4]])  # first occurrences untouched
    assert K.unique_rows_first(j).size == 5 and 0 < K.min_pairwise_distance(j) <= np.sqrt(3) * 1e-3


def test_voxel_ball_and_polygon_indicators_vanish_on_the_kink():
    off = K.voxel_boundary_offsets(np.array([[0.4, 0.15, -3.0]]), [0.2, 0.1, 0.5], [0, 0, -3, 1, 1, 1])
    np.testing.assert_allclose(off[0, :3], [0.0, -0.1 / np.pi, 0.0], atol=1e-15)  # faces at 0.4, z = lo; y mid-voxel
    np.testing.assert_allclose(K.voxel_boundary_offsets(np.array([[0.41, 0.5, 0.0]]), [0.2, 0.1, 0.5],
                                                        [0, 0, -3, 1, 1, 1])[0, 0], 0.01, rtol=1e-2)  # ~ the distance
    np.testing.assert_allclose(K.ball_margins(np.array([[1.0, 0, 0], [0, 2, 0]]), np.zeros((1, 3)), 1.0), [[0.0, 3.0]])
    # two unit squares, B shifted by 0.5 along x: their top and bottom edges coincide, so 4 vertices lie
    # on the other's boundary (a kink), the other 4 are 0.5 outside
    a = np.array([[0.0, 0, 0, 1, 1, 1, 0]])
    m = K.box_pair_kinks(a, a + [0.5, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(np.sort(m["polygon"][0]), [-0.5] * 4 + [0] * 4, atol=1e-15)
    m = K.box_pair_kinks(a, a + [0.5, 0.25, 0, 0, 0, 0, 0])
    assert np.abs(m["polygon"]).min() == pytest.approx(0.25)
    with pytest.raises(K.KinkError, match="polygon"):
        K.assert_margin("polygon", m["polygon"], 0.2)
    K.assert_margin("polygon", m["polygon"], 0.1)


def test_hull_margins_sign_vertices_and_interior_points():
    # a 2 x 2 square (4 hull vertices), its centre, a point on an edge and two points just inside
    pts = np.array([[[0.0, 0], [2, 0], [2, 2], [0, 2], [1, 1], [1, 0], [1.5, 0.1], [0.5, 1.9]]])
    m = K.hull_margins(pts)[0]
    np.testing.assert_allclose(m[:4], np.sqrt(2.0))  # each corner is sqrt(2) off its neighbours' diagonal
    np.testing.assert_allclose(m[4:], [-1.0, 0.0, -0.1, -0.1], atol=1e-15)  # (1, 0) is on the hull: a kink
