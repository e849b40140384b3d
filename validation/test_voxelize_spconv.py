"""ops.voxelize against spconv 2.x's CPU point-to-voxel generator (PointToVoxel on CPU = Point2VoxelCPU3d).

Compared: the voxel set and order, the points of every voxel (slot by slot), the coordinates, the
point counts and spconv's per-point voxel id (generate_voxel_with_id), on random clouds (with
boundary points and both overflow rules exercised) and on the FOV-cropped KITTI frame 000000.

float64: upstream feeds spconv float32 points (the KITTI loaders cast), and our index is computed
in float32 for float64 inputs too, so a float64 cloud is compared with spconv run on its float32
cast: identical voxels, coordinates, counts and ids, while our voxel contents keep the float64
values. (spconv given a float64 tensor computes the quotient in double and stores float32 voxels;
test_spconv_float64_tensor_differs shows that this is a different rule, which we do not follow.)
Model: exact (integer voxel coordinates, counts, ids; voxel contents are copies of the input points).
"""


import numpy as np
import pytest

from cmfiou_ref.ops.voxelize import voxelize
from cmfiou_ref.testing.bounds import ulp_bound
from validation._refs import require

REFERENCE = "spconv"

SMALL_RANGE = [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
SMALL_VOXEL = [0.4, 0.5, 0.25]  # a coarse grid (176 x 160 x 16): spconv's dense hash stays small


def _spconv(points32, voxel_size, pc_range, max_points, max_voxels):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    require("spconv", "pip install spconv==2.3.8 (CPU build)")
    from spconv.pytorch.utils import PointToVoxel

    torch.set_num_threads(1)
    gen = PointToVoxel(vsize_xyz=list(voxel_size), coors_range_xyz=list(pc_range),
                       num_point_features=points32.shape[1], max_num_voxels=max_voxels,
                       max_num_points_per_voxel=max_points)
    v, c, n, pid = gen.generate_voxel_with_id(torch.from_numpy(np.ascontiguousarray(points32)))
    return v.numpy(), c.numpy(), n.numpy(), pid.numpy()


def _compare(points, voxel_size, pc_range, max_points, max_voxels, xcheck=None):
    """Our result vs spconv's on the float32 cast; returns the max |difference| of the voxel contents."""
    ours = voxelize(points, pc_range, voxel_size, max_points, max_voxels, return_point_voxel_idx=True)
    ref = _spconv(points.astype(np.float32), voxel_size, pc_range, max_points, max_voxels)
    voxels, coords, num, pvi = ours
    rv, rc, rn, rpid = ref
    assert voxels.shape == rv.shape
    np.testing.assert_array_equal(coords[:, 0], 0)
    tag = f"{np.dtype(points.dtype).name} max_points {max_points} max_voxels {max_voxels}"
    if xcheck is not None:
        xcheck.exact(f"coords {tag}", coords[:, 1:], rc, "exact: integer coordinates")  # spconv: (z, y, x)
        xcheck.exact(f"num_points {tag}", num, rn, "exact: integer counts")
        xcheck.exact(f"point voxel id {tag}", pvi, rpid, "exact: integer ids")
        # the same points in the same slots (float32 inputs: bit for bit)
        xcheck.exact(f"voxels {tag}", voxels.astype(np.float32), rv, "exact: copies of the points (float32 cast)")
        if voxels.dtype == np.float64:  # ours hold the float64 values, spconv's their float32 rounding
            xcheck.within(f"voxel values {tag}", voxels, rv.astype(np.float64), ulp_bound(voxels, 0.5, np.float32),
                          "ulp: half a float32 ulp (round to nearest of the same value)")
    else:
        np.testing.assert_array_equal(coords[:, 1:], rc)
        np.testing.assert_array_equal(num, rn)
        np.testing.assert_array_equal(pvi, rpid)
        np.testing.assert_array_equal(voxels.astype(np.float32), rv)
    assert voxels.dtype == points.dtype
    return float(np.abs(voxels - rv.astype(voxels.dtype)).max()) if voxels.size else 0.0


def _cloud(rng, n, dtype):
    lo, hi = np.array(SMALL_RANGE[:3]), np.array(SMALL_RANGE[3:])
    pts = rng.uniform(lo - 2, hi + 2, size=(n, 3))
    # points exactly on voxel boundaries and on the range bounds
    k = rng.integers(0, 6, size=(n // 4, 3))
    pts[: n // 4] = lo + k * np.array(SMALL_VOXEL)
    pts[n // 4: n // 4 + 8] = np.array([lo, hi, [lo[0], hi[1], lo[2]], [hi[0], lo[1], hi[2]],
                                        np.nextafter(hi, -np.inf), np.nextafter(lo, -np.inf),
                                        np.nextafter(hi.astype(np.float32), np.float32(-1e9)),
                                        np.nextafter(lo.astype(np.float32), np.float32(-1e9))])
    feats = rng.standard_normal((n, 2))
    return np.concatenate([pts, feats], axis=1).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("limits", [(5, 40000), (2, 300), (1, 50)])
def test_random_clouds_match_spconv(dtype, limits, xcheck):
    rng = np.random.default_rng(7)
    for trial in range(3):
        pts = _cloud(rng, 3000, dtype)
        # dense clusters so that max_points overflows
        pts[-500:, :3] = pts[-500, :3] + rng.uniform(0, 0.3, size=(500, 3))
        err = _compare(pts, SMALL_VOXEL, SMALL_RANGE, *limits, xcheck=xcheck)
        # float64 inputs: our voxels hold the float64 values, spconv's their float32 rounding
        assert err <= (0 if dtype == np.float32 else 4e-6 * 72)


def test_real_frame_matches_spconv(xcheck):
    from tests._kitti_paths import kitti_samples_dir
    from tests.test_voxelize import load_fov_frame

    root = kitti_samples_dir()
    if root is None:
        pytest.skip("shared KITTI samples (../shared/data/kitti_samples) not present")
    pts, _ = load_fov_frame(root)
    # the upstream config: dense hash of 1408 x 1600 x 80 int32 (about 720 MB) inside spconv
    assert _compare(pts, [0.05, 0.05, 0.05], SMALL_RANGE, 5, 40000, xcheck) == 0.0
    assert _compare(pts, [0.05, 0.05, 0.05], SMALL_RANGE, 5, 16000, xcheck) == 0.0  # the training budget
    err = _compare(pts.astype(np.float64) + 1e-9, [0.05, 0.05, 0.05], SMALL_RANGE, 5, 40000, xcheck)
    assert err < 1e-5


def test_spconv_float64_tensor_differs():
    """spconv on a float64 tensor uses double maths; we (and the upstream pipeline) use float32."""
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    require("spconv", "pip install spconv==2.3.8 (CPU build)")
    from spconv.pytorch.utils import PointToVoxel

    pts = np.array([[0.3, 0.1, 0.1]])  # 0.1 (double) / 0.1f < 1, but 0.1f / 0.1f == 1
    gen = PointToVoxel([0.1] * 3, [0, 0, 0, 1.3, 1.3, 1.3], 3, 10, 5)
    _, c_double, _, _ = gen.generate_voxel_with_id(torch.from_numpy(pts))
    _, c_float, _, _ = gen.generate_voxel_with_id(torch.from_numpy(pts.astype(np.float32)))
    _, ours, _ = voxelize(pts, [0, 0, 0, 1.3, 1.3, 1.3], [0.1] * 3, 5, 10)
    np.testing.assert_array_equal(ours[:, 1:], c_float.numpy())
    assert not np.array_equal(c_double.numpy(), c_float.numpy())


def test_batched_equals_per_frame_spconv():
    """A batch of frames = spconv run frame by frame (each with its own max_voxels), concatenated."""
    rng = np.random.default_rng(8)
    frames = [_cloud(rng, 1500, np.float32) for _ in range(3)]
    frames[1] = frames[0].copy()  # identical points in two batch elements: separate voxels
    pts = np.concatenate(frames)
    batch = np.repeat(np.arange(3), 1500)
    voxels, coords, num, pvi = voxelize(pts, SMALL_RANGE, SMALL_VOXEL, 3, 400, batch_idx=batch,
                                        return_point_voxel_idx=True)
    offset = 0
    for b, f in enumerate(frames):
        rv, rc, rn, rpid = _spconv(f, SMALL_VOXEL, SMALL_RANGE, 3, 400)
        sl = slice(offset, offset + len(rv))
        np.testing.assert_array_equal(coords[sl, 0], b)
        np.testing.assert_array_equal(coords[sl, 1:], rc)
        np.testing.assert_array_equal(num[sl], rn)
        np.testing.assert_array_equal(voxels[sl], rv)
        np.testing.assert_array_equal(pvi[batch == b], np.where(rpid >= 0, rpid + offset, -1))
        offset += len(rv)
    assert offset == len(voxels)
