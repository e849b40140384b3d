import math

import numpy as np
import pytest

from cmfiou_ref.ops.iou3d import points_in_boxes
from cmfiou_ref.ops.roiaware_pool3d import (_roiaware_pool3d_naive, points_in_boxes_first, roiaware_pool3d,
                                            roiaware_pool3d_backward)
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import max_gaps
from cmfiou_ref.testing.threads import assert_bit_identical_across_threads


def _scene(rng, n_rois=3, n=200, c=4, dtype=np.float64):
    rois = np.zeros((n_rois, 7))
    rois[:, 0:3] = rng.uniform(-1.5, 1.5, (n_rois, 3))
    rois[:, 3:6] = rng.uniform(1.0, 3.5, (n_rois, 3))
    rois[:, 6] = rng.uniform(-np.pi, np.pi, n_rois)
    pts = rng.uniform(-3, 3, (n, 3))
    feats = rng.standard_normal((n, c))
    return rois.astype(dtype), pts.astype(dtype), feats.astype(dtype)


def _assert_same(a, b):
    (pa, ca), (pb, cb) = a, b
    np.testing.assert_array_equal(pa, pb)
    np.testing.assert_array_equal(ca.voxel_count, cb.voxel_count)
    np.testing.assert_array_equal(ca.voxel_points, cb.voxel_points)
    if ca.argmax is not None:
        np.testing.assert_array_equal(ca.argmax, cb.argmax)


@pytest.mark.parametrize("method", ["max", "avg"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_fast_matches_naive(method, dtype):
    rng = np.random.default_rng(3)
    for out_size, max_pts in [(3, 64), ((2, 3, 4), 4), (1, 2)]:
        rois, pts, feats = _scene(rng, dtype=dtype)
        fast = roiaware_pool3d(rois, pts, feats, out_size, max_pts, method)
        _assert_same(fast, _roiaware_pool3d_naive(rois, pts, feats, out_size, max_pts, method))
        assert fast[0].dtype == dtype and fast[1].voxel_count.sum() > 0
    # the cap is reached somewhere in the small-cap configurations
    rois, pts, feats = _scene(rng, n=400, dtype=dtype)
    _, cache = roiaware_pool3d(rois, pts, feats, 1, 5, method)
    assert cache.voxel_count.max() == 4  # max_pts_each_voxel - 1: upstream's counter slot


def test_worked_example():
    rois = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],
                     [10.0, 0.0, 0.0, 4.0, 2.0, 2.0, np.pi / 2]])
    pts = np.array([[-0.5, -0.5, -0.5],   # roi 0 voxel (0, 0, 0)
                    [0.5, -0.5, -0.5],    # roi 0 voxel (1, 0, 0)
                    [0.7, -0.3, -0.2],    # roi 0 voxel (1, 0, 0)
                    [0.5, 0.5, 0.5],      # roi 0 voxel (1, 1, 1)
                    [1.5, 0.0, 0.0],      # outside both
                    [10.3, 1.5, 0.5]])    # roi 1: shift (0.3, 1.5) -> local (1.5, -0.3, 0.5): voxel (1, 0, 1)
    feats = np.array([[1.0, 5.0], [2.0, 1.0], [4.0, 0.0], [3.0, 3.0], [9.0, 9.0], [7.0, -2.0]])
    pooled, cache = roiaware_pool3d(rois, pts, feats, 2, 64, "max")
    expect = np.zeros((2, 2, 2, 2, 2))
    expect[0, 0, 0, 0] = [1, 5]
    expect[0, 1, 0, 0] = [4, 1]
    expect[0, 1, 1, 1] = [3, 3]
    expect[1, 1, 0, 1] = [7, -2]
    np.testing.assert_array_equal(pooled, expect)
    np.testing.assert_array_equal(cache.argmax[0, 1, 0, 0], [2, 1])  # per channel: p2 (4 > 2), p1 (1 > 0)
    assert (cache.argmax[0, 0, 1] == -1).all()  # empty voxels: argmax -1, pooled 0
    np.testing.assert_array_equal(cache.voxel_count[0], [[[1, 0], [0, 0]], [[2, 0], [0, 1]]])
    np.testing.assert_array_equal(cache.voxel_points[0, 1, 0, 0, :3], [1, 2, -1])
    dout = np.arange(32, dtype=np.float64).reshape(pooled.shape) + 1
    d = roiaware_pool3d_backward(dout, cache)
    np.testing.assert_array_equal(d[0], dout[0, 0, 0, 0])
    np.testing.assert_array_equal(d[1], [0, dout[0, 1, 0, 0, 1]])
    np.testing.assert_array_equal(d[2], [dout[0, 1, 0, 0, 0], 0])
    np.testing.assert_array_equal(d[4], [0, 0])
    np.testing.assert_array_equal(d[5], dout[1, 1, 0, 1])
    avg, acache = roiaware_pool3d(rois, pts, feats, 2, 64, "avg")
    np.testing.assert_array_equal(avg[0, 1, 0, 0], [3.0, 0.5])
    np.testing.assert_array_equal(avg[0, 0, 0, 0], [1, 5])
    da = roiaware_pool3d_backward(dout, acache)
    np.testing.assert_array_equal(da[1], dout[0, 1, 0, 0] * 0.5)
    np.testing.assert_array_equal(da[2], dout[0, 1, 0, 0] * 0.5)


def test_boundary_rules():
    roi = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    pts = np.array([[0.0, -0.5, -0.5],        # on the interior x face: the upper voxel (floor)
                    [-0.5, -0.5, 1.0],        # on the top z face: inside (inclusive), clamped into iz = 1
                    [-0.5, -0.5, 1.0 + 1e-9],  # just above: outside (no z margin)
                    [1.0, -0.5, -0.5],        # on the +x face: inside (1e-5 margin), clamped into ix = 1
                    [1.0 + 2e-5, -0.5, -0.5],  # beyond the margin: outside
                    [-1.0 - 5e-6, 0.5, -0.5],  # within the margin below -x: voxel 0
                    [0.5, 1.0 - 1e-12, -0.5]])  # inside, top y voxel
    feats = np.arange(7, dtype=np.float64)[:, None] + 1
    _, cache = roiaware_pool3d(roi, pts, feats, 2, 64, "max")
    where = {int(n): tuple(int(v) for v in np.argwhere(cache.voxel_points[0] == n)[0][:3])
             for n in np.unique(cache.voxel_points[0]) if n >= 0}
    assert where == {0: (1, 0, 0), 1: (0, 0, 1), 3: (1, 0, 0), 5: (0, 1, 0), 6: (1, 1, 0)}
    # the same inside rule in points_in_boxes_first; ops.iou3d.points_in_boxes has no margin
    np.testing.assert_array_equal(points_in_boxes_first(pts, roi), [0, 0, -1, 0, -1, 0, 0])
    np.testing.assert_array_equal(points_in_boxes(pts, roi), [0, 0, -1, -1, -1, -1, 0])


def test_cap_keeps_the_first_points_in_point_order_and_ties_go_low():
    roi = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.3]])
    pts = np.array([[0.1, 0.1, 0.1]] * 4) + np.array([[0.0], [0.01], [0.02], [0.03]])
    feats = np.array([[1.0], [5.0], [5.0], [9.0]])
    pooled, cache = roiaware_pool3d(roi, pts, feats, 1, 3, "max")  # 2 slots: points 0 and 1
    np.testing.assert_array_equal(cache.voxel_points.reshape(-1), [0, 1])
    assert pooled.reshape(-1)[0] == 5.0
    pooled, cache = roiaware_pool3d(roi, pts[1:3], feats[1:3], 1, 64, "max")  # a tie: the lower index
    assert cache.argmax.reshape(-1)[0] == 0
    np.testing.assert_array_equal(roiaware_pool3d_backward(np.ones_like(pooled), cache), [[1.0], [0.0]])


def test_empty_and_zero_size():
    rng = np.random.default_rng(0)
    rois, pts, feats = _scene(rng, n=50)
    far = rois.copy()
    far[:, 0] += 100.0  # no point inside
    for method in ("max", "avg"):
        pooled, cache = roiaware_pool3d(far, pts, feats, 3, 8, method)
        assert not pooled.any() and not cache.voxel_count.any()
        assert not roiaware_pool3d_backward(np.ones_like(pooled), cache).any()
        p0, c0 = roiaware_pool3d(rois[:0], pts, feats, (2, 3, 1), 8, method)
        assert p0.shape == (0, 2, 3, 1, 4)
        assert roiaware_pool3d_backward(p0, c0).shape == (50, 4)
        p1, c1 = roiaware_pool3d(rois, pts[:0], feats[:0], 2, 8, method)
        assert p1.shape == (3, 2, 2, 2, 4) and not p1.any()
        p2, c2 = roiaware_pool3d(rois, pts, feats[:, :0], 2, 8, method)
        assert p2.shape == (3, 2, 2, 2, 0) and roiaware_pool3d_backward(p2, c2).shape == (50, 0)
    assert points_in_boxes_first(pts, rois[:0]).tolist() == [-1] * 50
    # a zero padding RoI (the proposal layer's fill): only a point on its centre (within 1e-5 m) enters,
    # at index 0 along the zero-size axes
    zero = np.zeros((1, 7))
    near = np.array([[0.0, 0.0, 0.0], [2e-6, -3e-6, 0.0], [0.0, 0.0, 1e-9], [1e-4, 0.0, 0.0]])
    pooled, cache = roiaware_pool3d(zero, near, np.ones((4, 2)), 3, 8, "avg")
    np.testing.assert_array_equal(cache.voxel_points[0, 0, 0, 0, :3], [0, 1, -1])
    assert cache.voxel_count.sum() == 2 and pooled[0, 0, 0, 0, 0] == 1.0
    assert points_in_boxes_first(pts[:0], rois).shape == (0,)


def test_points_in_boxes_first_is_the_lowest_containing_box():
    rng = np.random.default_rng(5)
    rois, pts, _ = _scene(rng, n_rois=6, n=300)
    first = points_in_boxes_first(pts, rois)
    _, cache = roiaware_pool3d(rois, pts, np.zeros((300, 1)), 1, 1000, "max")
    member = np.zeros((6, 300), bool)
    for r in range(6):
        member[r, cache.voxel_points[r].reshape(-1)[cache.voxel_points[r].reshape(-1) >= 0]] = True
    expect = np.where(member.any(0), np.argmax(member, 0), -1)
    np.testing.assert_array_equal(first, expect)
    assert (member.sum(0) > 1).any()  # overlapping boxes are exercised


def _fwd(method, out_size):
    def f(inp):
        return {"out": roiaware_pool3d(inp["rois"], inp["pts"], inp["feats"], out_size, 64, method)[0]}
    return f


def _bwd(method, out_size):
    def b(inp, d):
        _, cache = roiaware_pool3d(inp["rois"], inp["pts"], inp["feats"], out_size, 64, method)
        return {"feats": roiaware_pool3d_backward(d["out"], cache)}
    return b


def _max_kinks(out_size):
    def k(inp):
        _, cache = roiaware_pool3d(inp["rois"], inp["pts"], inp["feats"], out_size, 64, "max")
        idx = cache.voxel_points
        vals = np.where((idx >= 0)[..., None], inp["feats"][np.maximum(idx, 0)], -np.inf)
        return {"max": max_gaps(vals, axis=4, keys=idx[..., None])}
    return k


@pytest.mark.parametrize("method", ["max", "avg"])
def test_gradcheck_full(method):
    rng = np.random.default_rng(11)
    rois, pts, feats = _scene(rng, n_rois=2, n=40, c=3)
    rois[:, 0:3] *= 0.3
    pts *= 0.5  # most points inside both RoIs
    out_size = (2, 2, 1)
    inp = {"rois": rois, "pts": pts, "feats": feats}
    assert roiaware_pool3d(rois, pts, feats, out_size, 64, method)[1].voxel_count.max() >= 2
    worst = gradcheck(_fwd(method, out_size), _bwd(method, out_size), inp, ["feats"], mode="full",
                      kinks=_max_kinks(out_size) if method == "max" else None)
    assert worst < 1e-8


def test_backward_is_linear_in_dout_and_accumulates_over_rois():
    rng = np.random.default_rng(2)
    rois, pts, feats = _scene(rng)
    for method in ("max", "avg"):
        pooled, cache = roiaware_pool3d(rois, pts, feats, 3, 64, method)
        d1, d2 = rng.standard_normal(pooled.shape), rng.standard_normal(pooled.shape)
        g = roiaware_pool3d_backward(2 * d1 + d2, cache)
        np.testing.assert_allclose(g, 2 * roiaware_pool3d_backward(d1, cache) + roiaware_pool3d_backward(d2, cache),
                                   rtol=1e-12, atol=1e-12)
        # the same RoI twice: every point it pools receives twice the gradient
        p2, c2 = roiaware_pool3d(np.concatenate([rois[:1], rois[:1]]), pts, feats, 3, 64, method)
        ones = np.ones_like(p2)
        np.testing.assert_array_equal(roiaware_pool3d_backward(ones, c2),
                                      2 * roiaware_pool3d_backward(ones[:1], roiaware_pool3d(rois[:1], pts, feats, 3,
                                                                                             64, method)[1]))


def test_float32_matches_float64_away_from_faces():
    rng = np.random.default_rng(4)
    rois, pts, feats = _scene(rng, n=300)
    p64, c64 = roiaware_pool3d(rois, pts, feats, 3, 64, "avg")
    r32, q32, f32 = rois.astype(np.float32), pts.astype(np.float32), feats.astype(np.float32)
    p32, c32 = roiaware_pool3d(r32, q32, f32, 3, 64, "avg")
    _, c64b = roiaware_pool3d(r32.astype(np.float64), q32.astype(np.float64), f32.astype(np.float64), 3, 64, "avg")
    # the geometry runs in float64 either way: the float32 inputs give the same voxel tables
    np.testing.assert_array_equal(c32.voxel_points, c64b.voxel_points)
    assert p32.dtype == np.float32
    np.testing.assert_allclose(p32, p64, rtol=1e-5, atol=1e-5)


def test_bit_identical_across_threads():
    rng = np.random.default_rng(9)
    rois, pts, feats = _scene(rng, n_rois=16, n=3000, c=8)
    dout = rng.standard_normal((16, 4, 4, 4, 8))

    def run():
        res = []
        for method in ("max", "avg"):
            pooled, cache = roiaware_pool3d(rois, pts, feats, 4, 16, method)
            res += [pooled, cache.voxel_points, roiaware_pool3d_backward(dout, cache)]
        return res + [points_in_boxes_first(pts, rois)]

    assert_bit_identical_across_threads(run)


def test_input_errors_name_the_argument():
    rng = np.random.default_rng(0)
    rois, pts, feats = _scene(rng, n=10)
    bad = rois.copy()
    bad[1, 4] = -1.0
    with pytest.raises(ValueError, match="rois"):
        roiaware_pool3d(bad, pts, feats)
    with pytest.raises(ValueError, match="rois"):
        roiaware_pool3d(rois[:, :6], pts, feats)
    with pytest.raises(ValueError, match="pts_feature"):
        roiaware_pool3d(rois, pts, feats[:5])
    with pytest.raises(ValueError, match="pts"):
        roiaware_pool3d(rois, pts.astype(np.float32), feats)
    with pytest.raises(ValueError, match="pool_method"):
        roiaware_pool3d(rois, pts, feats, pool_method="sum")
    with pytest.raises(ValueError, match="out_size"):
        roiaware_pool3d(rois, pts, feats, out_size=(2, 2))
    with pytest.raises(ValueError, match="max_pts_each_voxel"):
        roiaware_pool3d(rois, pts, feats, max_pts_each_voxel=0)
    nan = feats.copy()
    nan[0, 0] = math.nan
    with pytest.raises(ValueError, match="pts_feature"):
        roiaware_pool3d(rois, pts, nan)
    pooled, cache = roiaware_pool3d(rois, pts, feats)
    with pytest.raises(ValueError, match="dout"):
        roiaware_pool3d_backward(pooled[:1], cache)
    with pytest.raises(ValueError, match="dout"):
        roiaware_pool3d_backward(pooled.astype(np.float32), cache)
    with pytest.raises(ValueError, match="boxes"):
        points_in_boxes_first(pts, bad)
