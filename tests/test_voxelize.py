import os

import numpy as np
import pytest

from cmfiou_ref.data.calib import read_calib

from cmfiou_ref.ops.projection import fov_mask, lidar_to_img
from cmfiou_ref.ops.voxelize import (_voxelize_naive, dynamic_voxelize, grid_size_xyz, mean_vfe,
                                     mean_vfe_backward, voxelize)
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import max_gaps
from tests._kitti_paths import kitti_samples_dir

KITTI_RANGE = [0, -40, -3, 70.4, 40, 1]
KITTI_VOXEL = [0.05, 0.05, 0.05]
UNIT = [0, 0, 0, 2, 2, 1]


def _vox(points, rng_=UNIT, vs=(1, 1, 1), P=2, V=10, batch_idx=None):
    return voxelize(points, rng_, vs, P, V, batch_idx=batch_idx, return_point_voxel_idx=True)


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------------------------
# hard voxelization


def test_worked_example():
    # grid 2 x 2 x 1 of unit voxels; P = 2 points per voxel, at most 2 voxels
    pts = np.array([[0.5, 0.5, 0.5, 10.0],   # voxel (x0, y0): new voxel 0, slot 0
                    [1.5, 0.5, 0.5, 11.0],   # voxel (x1, y0): new voxel 1
                    [0.2, 0.7, 0.1, 12.0],   # voxel 0, slot 1 (now full)
                    [3.0, 0.0, 0.0, 13.0],   # x out of range: dropped, -1
                    [1.2, 1.9, 0.9, 14.0],   # a third voxel past max_voxels = 2: dropped, -1
                    [0.9, 0.1, 0.3, 15.0],   # voxel 0 is full: dropped, but keeps voxel id 0
                    [1.0, 0.0, 0.0, 16.0]])  # voxel 1 keeps filling after the budget is spent
    voxels, coords, num, pvi = voxelize(pts, UNIT, [1, 1, 1], 2, 2, return_point_voxel_idx=True)
    np.testing.assert_array_equal(voxels, [[[0.5, 0.5, 0.5, 10], [0.2, 0.7, 0.1, 12]],
                                           [[1.5, 0.5, 0.5, 11], [1.0, 0.0, 0.0, 16]]])
    np.testing.assert_array_equal(coords, [[0, 0, 0, 0], [0, 0, 0, 1]])  # [batch, z, y, x]
    np.testing.assert_array_equal(num, [2, 2])
    np.testing.assert_array_equal(pvi, [0, 1, 0, -1, -1, 0, 1])
    assert coords.dtype == np.int32 and num.dtype == np.int32 and pvi.dtype == np.int64
    # the default return is the three OpenPCDet arrays
    assert len(voxelize(pts, UNIT, [1, 1, 1], 2, 2)) == 3


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_naive_twin(dtype):
    rng = np.random.default_rng(0)
    for trial in range(4):
        n = int(rng.integers(1, 400))
        pts = rng.uniform(-0.3, 2.3, size=(n, 4)).astype(dtype)
        pts[:, 2] *= 0.5
        batch = rng.integers(0, 3, size=n) if trial % 2 else None
        P, V = int(rng.integers(1, 4)), int(rng.integers(0, 12))
        ours = voxelize(pts, UNIT, [0.25, 0.3, 0.2], P, V, batch_idx=batch, return_point_voxel_idx=True)
        _assert_same(ours, _voxelize_naive(pts, UNIT, [0.25, 0.3, 0.2], P, V, batch_idx=batch))


def test_grid_size_like_spconv():
    np.testing.assert_array_equal(grid_size_xyz(KITTI_RANGE, KITTI_VOXEL), [1408, 1600, 80])
    np.testing.assert_array_equal(grid_size_xyz(KITTI_RANGE, [0.05, 0.05, 0.1]), [1408, 1600, 40])
    # float32 quotient 12.999999 rounds to 13
    np.testing.assert_array_equal(grid_size_xyz([0, 0, 0, 1.3, 1.3, 1.3], [0.1] * 3), [13, 13, 13])


def test_range_boundaries():
    # KITTI config: range_min is kept (index 0), range_max dropped on every axis
    lo = np.array([[0.0, -40.0, -3.0]])
    hi = np.array([[70.4, 40.0, 1.0]])
    _, coords, _, pvi = voxelize(lo, KITTI_RANGE, KITTI_VOXEL, 5, 10, return_point_voxel_idx=True)
    np.testing.assert_array_equal(coords, [[0, 0, 0, 0]])
    grid = grid_size_xyz(KITTI_RANGE, KITTI_VOXEL)
    lo32, vs32 = np.float32([0, -40, -3]), np.float32(0.05)
    for axis in range(3):
        p = lo.copy()
        p[0, axis] = hi[0, axis]
        assert voxelize(p, KITTI_RANGE, KITTI_VOXEL, 5, 10, return_point_voxel_idx=True)[3][0] == -1
        # a few float32 steps either side of both bounds follow the float32 formula exactly
        for bound in (lo[0, axis], hi[0, axis]):
            vals = [np.float32(bound)]
            for _ in range(4):
                vals = [np.nextafter(vals[0], np.float32(-1e9))] + vals + [np.nextafter(vals[-1], np.float32(1e9))]
            for val in vals:
                p[0, axis] = val
                q = (np.float32(val) - lo32[axis]) / vs32
                expect_kept = 0 <= q < grid[axis]
                _, c, _, pvi = voxelize(p, KITTI_RANGE, KITTI_VOXEL, 5, 10, return_point_voxel_idx=True)
                assert (pvi[0] >= 0) == expect_kept, (axis, val)
                if expect_kept:
                    assert c[0, 3 - axis] == np.floor(q)
        # just below max in float32 lands in the last cell on every axis
        p[0, axis] = hi[0, axis] - 1e-3
        assert voxelize(p, KITTI_RANGE, KITTI_VOXEL, 5, 10)[1][0, 3 - axis] == grid[axis] - 1
    # the rule is the float32 formula: at range_max = 1.3 with size 0.1 the quotient is 12.999999,
    # so the point is KEPT in the last cell (float64 maths, 13.000000000000002, would drop it)
    _, coords, _ = voxelize(np.array([[1.3, 1.3, 1.3]]), [0, 0, 0, 1.3, 1.3, 1.3], [0.1] * 3, 1, 1)
    np.testing.assert_array_equal(coords, [[0, 12, 12, 12]])
    assert np.floor(1.3 / 0.1) == 13


def test_float64_index_computed_in_float32():
    # voxel boundaries in float64 just below k * 0.05: the float32 cast decides the cell
    k = np.arange(1, 400, dtype=np.float64)
    x = k * 0.05 - 1e-9
    pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    v64, c64, n64, p64 = voxelize(pts, KITTI_RANGE, KITTI_VOXEL, 5, 1000, return_point_voxel_idx=True)
    v32, c32, n32, p32 = voxelize(pts.astype(np.float32), KITTI_RANGE, KITTI_VOXEL, 5, 1000,
                                  return_point_voxel_idx=True)
    np.testing.assert_array_equal(c64, c32)
    np.testing.assert_array_equal(n64, n32)
    np.testing.assert_array_equal(p64, p32)
    # the contents keep the float64 values
    assert v64.dtype == np.float64
    for i in range(len(pts)):
        assert (v64[p64[i]] == pts[i]).all(axis=1).any()
    # the test is meaningful: float64 maths would put some of these points in another cell
    float64_cells = np.floor(x / 0.05).astype(np.int64)
    assert (float64_cells != c64[p64, 3]).any()


def test_empty_and_one_point():
    for dtype in (np.float32, np.float64):
        voxels, coords, num, pvi = _vox(np.zeros((0, 5), dtype))
        assert voxels.shape == (0, 2, 5) and voxels.dtype == dtype
        assert coords.shape == (0, 4) and num.shape == (0,) and pvi.shape == (0,)
        voxels, coords, num, pvi = _vox(np.array([[0.5, 1.5, 0.5, 7.0]], dtype))
        np.testing.assert_array_equal(voxels, [[[0.5, 1.5, 0.5, 7.0], [0, 0, 0, 0]]])
        np.testing.assert_array_equal(coords, [[0, 0, 1, 0]])
        np.testing.assert_array_equal(num, [1])
    # max_voxels = 0 keeps nothing
    assert _vox(np.ones((3, 3)) * 0.5, V=0)[0].shape == (0, 2, 3)


def test_all_points_in_one_voxel():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0.01, 0.99, size=(9, 3))
    voxels, coords, num, pvi = _vox(pts, P=4)
    assert voxels.shape == (1, 4, 3)
    np.testing.assert_array_equal(voxels[0], pts[:4])  # the first four, in point order
    np.testing.assert_array_equal(num, [4])
    np.testing.assert_array_equal(pvi, np.zeros(9))


def test_max_voxels_overflow_per_batch():
    # each batch element has its own budget; points of voxels past it are dropped
    pts = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [0.5, 1.5, 0.5], [0.6, 0.5, 0.5]] * 2)
    batch = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    voxels, coords, num, pvi = _vox(pts, P=3, V=2, batch_idx=batch)
    np.testing.assert_array_equal(coords, [[0, 0, 0, 0], [0, 0, 0, 1], [1, 0, 0, 0], [1, 0, 0, 1]])
    np.testing.assert_array_equal(num, [2, 1, 2, 1])
    np.testing.assert_array_equal(pvi, [0, 1, -1, 0, 2, 3, -1, 2])


def test_batch_identical_points_and_unsorted_batch():
    pts = np.array([[0.5, 0.5, 0.5, 1.0], [0.5, 0.5, 0.5, 2.0]])
    _, coords, num, _ = _vox(pts, batch_idx=np.array([0, 1]))
    np.testing.assert_array_equal(coords, [[0, 0, 0, 0], [1, 0, 0, 0]])
    np.testing.assert_array_equal(num, [1, 1])
    # unsorted batch indices: voxels ordered by batch, then first-seen within the batch
    pts = np.array([[1.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.5, 1.5, 0.5]])
    voxels, coords, num, pvi = _vox(pts, batch_idx=np.array([1, 0, 1]))
    np.testing.assert_array_equal(coords, [[0, 0, 0, 0], [1, 0, 0, 1], [1, 0, 1, 0]])
    np.testing.assert_array_equal(pvi, [1, 0, 2])
    np.testing.assert_array_equal(voxels[:, 0], pts[[1, 0, 2]])


def test_thread_count_independent_and_deterministic():
    rng = np.random.default_rng(3)
    pts = rng.uniform([-1, -41, -4, 0], [72, 41, 2, 1], size=(3000, 4)).astype(np.float32)
    a = voxelize(pts, KITTI_RANGE, [0.4, 0.4, 0.2], 5, 500, return_point_voxel_idx=True)
    b = voxelize(pts.copy(), KITTI_RANGE, [0.4, 0.4, 0.2], 5, 500, return_point_voxel_idx=True)
    _assert_same(a, b)
    assert len(a[0]) == 500


def test_bad_input():
    good = np.zeros((2, 3))
    with pytest.raises(ValueError, match="points"):
        voxelize(np.array([[np.nan, 0, 0]]), UNIT, [1, 1, 1], 2, 2)
    with pytest.raises(ValueError, match="points"):
        voxelize(np.array([[np.inf, 0, 0]]), UNIT, [1, 1, 1], 2, 2)
    with pytest.raises(ValueError, match="points"):
        voxelize(np.zeros((2, 2)), UNIT, [1, 1, 1], 2, 2)
    with pytest.raises(ValueError, match="points"):
        voxelize(np.zeros((2, 3), np.int32), UNIT, [1, 1, 1], 2, 2)
    with pytest.raises(ValueError, match="point_cloud_range"):
        voxelize(good, [0, 0, 0, 1, -1, 1], [1, 1, 1], 2, 2)
    with pytest.raises(ValueError, match="point_cloud_range"):
        voxelize(good, [0, 0, 0, 1, 1], [1, 1, 1], 2, 2)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(good, UNIT, [1, 0, 1], 2, 2)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(good, UNIT, [5, 1, 1], 2, 2)  # grid axis of size 0
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        voxelize(good, UNIT, [1, 1, 1], 0, 2)
    with pytest.raises(ValueError, match="max_voxels"):
        voxelize(good, UNIT, [1, 1, 1], 2, -1)
    with pytest.raises(ValueError, match="batch_idx"):
        voxelize(good, UNIT, [1, 1, 1], 2, 2, batch_idx=np.array([0, -1]))
    with pytest.raises(ValueError, match="batch_idx"):
        voxelize(good, UNIT, [1, 1, 1], 2, 2, batch_idx=np.array([0]))


def test_key_overflow_is_rejected_not_merged():
    # a 999999936**3 grid: the int64 key wraps, and (x, y, z) cells (536074, 10, 82799) and
    # (10, 2000210, 10) would share one key (both points once landed in one voxel); now refused
    rng_, vs = [0, 0, 0, 1e6, 1e6, 1e6], [1e-3] * 3
    pts = np.array([[536.0745, 0.0105, 82.7995], [0.0105, 2000.2105, 0.0105]])
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(pts, rng_, vs, 4, 10)
    with pytest.raises(ValueError, match="voxel_size"):
        dynamic_voxelize(pts, rng_, vs)
    with pytest.raises(ValueError, match="voxel_size"):  # an axis >= 2**31, not an OverflowError
        voxelize(pts, [0, 0, 0, 1, 1, 1], [1e-30] * 3, 4, 10)
    # a big grid whose key still fits is accepted, and the two cells stay apart
    pts[1, 1] = 999.0
    _, coords, _ = voxelize(pts, [0, 0, 0, 1000, 1000, 1000], [1e-3] * 3, 4, 10)
    assert coords.shape == (2, 4) and (coords[0] != coords[1]).any()


# ---------------------------------------------------------------------------------------------
# dynamic voxelization


def test_dynamic_voxelize():
    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.2, 2.2, size=(200, 3))
    batch = rng.integers(0, 2, size=200)
    pvi, coords, num = dynamic_voxelize(pts, UNIT, [0.5, 0.5, 0.5], batch_idx=batch)
    _, c_hard, n_hard, p_hard = voxelize(pts, UNIT, [0.5, 0.5, 0.5], 200, 200, batch_idx=batch,
                                         return_point_voxel_idx=True)
    np.testing.assert_array_equal(pvi, p_hard)
    np.testing.assert_array_equal(coords, c_hard)
    np.testing.assert_array_equal(num, n_hard)
    inside = ((pts >= [0, 0, 0]) & (pts < [2, 2, 1])).all(axis=1)
    np.testing.assert_array_equal(pvi >= 0, inside)
    assert num.sum() == inside.sum()
    # each point lies in the voxel it is assigned to
    cell = np.floor(pts[inside] / 0.5).astype(np.int64)
    np.testing.assert_array_equal(coords[pvi[inside]][:, [3, 2, 1]], cell)
    np.testing.assert_array_equal(coords[pvi[inside], 0], batch[inside])
    assert dynamic_voxelize(np.zeros((0, 3)), UNIT, [1, 1, 1])[0].shape == (0,)
    with pytest.raises(ValueError, match="points"):
        dynamic_voxelize(np.array([[0.5, np.nan, 0.5]]), UNIT, [1, 1, 1])
    with pytest.raises(ValueError, match="points"):
        dynamic_voxelize(np.array([[0.5, 0.5, -np.inf]]), UNIT, [1, 1, 1])


# ---------------------------------------------------------------------------------------------
# MeanVFE


def test_mean_vfe_worked_example():
    voxels = np.array([[[1.0, 2.0, 2.0], [3.0, 4.0, 1.0], [0.0, 0.0, 0.0]],
                       [[5.0, -6.0, -1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                       [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    num = np.array([2, 1, 0])
    f, cache = mean_vfe(voxels, num)
    np.testing.assert_array_equal(f, [[2.0, 3.0, 1.5], [5.0, -6.0, -1.0], [0.0, 0.0, 0.0]])
    f, cache = mean_vfe(voxels, num, last_channel_max=True)
    # last channel: max over the valid points only (-1 for voxel 1, not the zero padding)
    np.testing.assert_array_equal(f, [[2.0, 3.0, 2.0], [5.0, -6.0, -1.0], [0.0, 0.0, 0.0]])
    d = mean_vfe_backward(np.ones((3, 3)), cache)
    np.testing.assert_array_equal(d[0], [[0.5, 0.5, 1.0], [0.5, 0.5, 0.0], [0, 0, 0]])
    np.testing.assert_array_equal(d[1], [[1, 1, 1], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(d[2], np.zeros((3, 3)))


def test_mean_vfe_max_tie_goes_to_first_slot():
    voxels = np.array([[[0.0, 2.0], [1.0, 2.0], [9.0, 2.0]]])
    f, cache = mean_vfe(voxels, np.array([3]), last_channel_max=True)
    assert f[0, 1] == 2.0
    np.testing.assert_array_equal(mean_vfe_backward(np.array([[0.0, 1.0]]), cache)[0, :, 1], [1, 0, 0])


def _vfe_case(rng, last_max):
    V, P, C = 5, 4, 3
    voxels = rng.standard_normal((V, P, C))
    num = np.array([4, 1, 3, 2, 0])
    for v in range(V):
        voxels[v, num[v]:] = 0
        voxels[v, :num[v], C - 1] += np.arange(num[v]) * 0.5  # separate candidates for the max (no ties)
    return voxels, num


@pytest.mark.parametrize("last_max", [False, True])
@pytest.mark.parametrize("mode", ["full", "projection"])
def test_mean_vfe_gradcheck(last_max, mode):
    rng = np.random.default_rng(5)
    voxels, num = _vfe_case(rng, last_max)

    def fwd(inp):
        return {"out": mean_vfe(inp["voxels"], num, last_channel_max=last_max)[0]}

    def bwd(inp, d):
        return {"voxels": mean_vfe_backward(d["out"], mean_vfe(inp["voxels"], num, last_channel_max=last_max)[1])}

    def kinks(inp):  # the last channel's max over each voxel's points (last_max): top-1 vs top-2 gaps
        if not last_max:
            return {}
        valid = np.arange(inp["voxels"].shape[1])[None, :] < num[:, None]
        return {"max": max_gaps(np.where(valid, inp["voxels"][:, :, -1], -np.inf), 1)}

    gradcheck(fwd, bwd, {"voxels": voxels}, ["voxels"], mode=mode, kinks=kinks)


def test_mean_vfe_backward_linear_fresh_dtype_and_empty():
    rng = np.random.default_rng(6)
    voxels, num = _vfe_case(rng, True)
    f, cache = mean_vfe(voxels, num, last_channel_max=True)
    d1, d2 = rng.standard_normal(f.shape), rng.standard_normal(f.shape)
    g1, g2 = mean_vfe_backward(d1, cache), mean_vfe_backward(d2, cache)
    np.testing.assert_allclose(mean_vfe_backward(2 * d1 + d2, cache), 2 * g1 + g2, rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(mean_vfe_backward(d1, cache), g1)  # fresh buffer every call
    for dtype in (np.float32, np.float64):
        f, cache = mean_vfe(voxels.astype(dtype), num)
        assert f.dtype == dtype and mean_vfe_backward(f, cache).dtype == dtype
        f, cache = mean_vfe(np.zeros((0, 5, 4), dtype), np.zeros(0, np.int32), last_channel_max=True)
        assert f.shape == (0, 4) and mean_vfe_backward(f, cache).shape == (0, 5, 4)


def test_mean_vfe_bad_input():
    with pytest.raises(ValueError, match="voxels"):
        mean_vfe(np.full((1, 2, 3), np.nan), np.array([1]))
    with pytest.raises(ValueError, match="voxel_num_points"):
        mean_vfe(np.zeros((1, 2, 3)), np.array([3]))
    with pytest.raises(ValueError, match="voxel_num_points"):
        mean_vfe(np.zeros((2, 2, 3)), np.array([1]))
    _, cache = mean_vfe(np.zeros((1, 2, 3)), np.array([1]))
    with pytest.raises(ValueError, match="dfeatures"):
        mean_vfe_backward(np.zeros((1, 3), np.float32), cache)


# ---------------------------------------------------------------------------------------------
# the real KITTI frame


def _read_calib(path):
    c = read_calib(path)
    return c.P2, c.R0, c.V2C


def load_fov_frame(root, frame="000000"):
    """(N, 4) float32 FOV-cropped points of a KITTI training frame, via ops.projection."""
    import cv2

    pts = np.fromfile(os.path.join(root, "training", "velodyne", frame + ".bin"), dtype=np.float32).reshape(-1, 4)
    P2, R0, Tr = _read_calib(os.path.join(root, "training", "calib", frame + ".txt"))
    h, w = cv2.imread(os.path.join(root, "training", "image_2", frame + ".png")).shape[:2]
    uv, depth, _ = lidar_to_img(np.ascontiguousarray(pts[:, :3]), P2, R0, Tr)
    return pts[fov_mask(uv, depth, (h, w))], (P2, R0, Tr, (h, w))


def test_real_frame_fov_and_voxelize():
    root = kitti_samples_dir()
    if root is None:
        pytest.skip("shared KITTI samples (../shared/data/kitti_samples) not present")
    pts, _ = load_fov_frame(root)
    assert 15000 < len(pts) < 25000  # a FOV crop keeps roughly a sixth of the 115384-point scan
    voxels, coords, num, pvi = voxelize(pts, KITTI_RANGE, KITTI_VOXEL, 5, 40000, return_point_voxel_idx=True)
    assert 0 < len(voxels) <= 40000 and num.min() >= 1 and num.max() <= 5
    assert (coords[:, 1:] >= 0).all() and (coords[:, 1:] < [80, 1600, 1408]).all()
    # every stored point lies in its voxel's cell and the voxel set equals the naive twin's
    cell = np.floor((pts[:, :3] - np.float32([0, -40, -3])) / np.float32(0.05)).astype(np.int64)
    kept = pvi >= 0
    np.testing.assert_array_equal(coords[pvi[kept]][:, [3, 2, 1]], cell[kept])
    _assert_same((voxels, coords, num, pvi), _voxelize_naive(pts, KITTI_RANGE, KITTI_VOXEL, 5, 40000))
