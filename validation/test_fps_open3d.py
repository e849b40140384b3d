"""ops.fps against Open3D's farthest-point down-sampling (open3d 0.20, float64).

`PointCloud.farthest_point_down_sample(num_samples, start_index=0)` starts at index 0 like ours, picks
the strict arg-max of the running min squared distance in double precision, and returns the chosen
POINTS in ascending index order (not in pick order). So we compare the selected point sets; the pick
order is checked through start_index (open3d from start k == ours on the cloud rotated to start at k).
Model: exact (a selection of input points; the clouds are distinct points, so no distance ties).
"""

import os

import numpy as np
import pytest

from cmfiou_ref.ops.fps import furthest_point_sample
from validation._refs import require

REFERENCE = "open3d"


def _open3d_fps(o3d, xyz, npoint, start_index=0):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    return np.asarray(pc.farthest_point_down_sample(npoint, start_index).points)


def _rows(a):
    return a[np.lexsort(a.T[::-1])]


def _kitti_crop():
    from tests._kitti_paths import kitti_samples_dir

    root = kitti_samples_dir()
    if root is None:
        return None
    pts = np.fromfile(os.path.join(root, "training", "velodyne", "000000.bin"), dtype=np.float32).reshape(-1, 4)
    keep = (pts[:, 0] > 0) & (pts[:, 0] < 30) & (np.abs(pts[:, 1]) < 15)
    return np.unique(pts[keep, :3].astype(np.float64), axis=0)  # distinct points: no duplicate ties


@pytest.mark.parametrize("n,npoint", [(500, 64), (3000, 512)])
def test_same_point_set_as_open3d(n, npoint, xcheck):
    o3d = require("open3d", "pip install open3d-cpu==0.20.0 (needs libusb-1.0-0)")
    xyz = np.random.default_rng(n).uniform(-20, 20, size=(n, 3))
    ours = xyz[furthest_point_sample(xyz, npoint)]
    theirs = _open3d_fps(o3d, xyz, npoint)
    assert theirs.shape == (npoint, 3)
    xcheck.exact("point set", _rows(ours), _rows(theirs), "exact: a selection")  # same set, bit for bit
    # open3d keeps index order: its first row is our start point 0
    np.testing.assert_array_equal(theirs, xyz[np.sort(furthest_point_sample(xyz, npoint))])


def test_start_index_and_order_via_rotation():
    o3d = require("open3d", "pip install open3d-cpu==0.20.0 (needs libusb-1.0-0)")
    xyz = np.random.default_rng(7).uniform(-5, 5, size=(400, 3))
    k = 123
    rotated = np.roll(xyz, -k, axis=0)  # row 0 of `rotated` is row k of xyz
    ours = rotated[furthest_point_sample(rotated, 40)]
    np.testing.assert_array_equal(_rows(ours), _rows(_open3d_fps(o3d, xyz, 40, start_index=k)))
    # each prefix is a prefix of the pick order: compare sets for growing npoint
    for m in (1, 2, 5, 17):
        np.testing.assert_array_equal(_rows(ours[:m]), _rows(_open3d_fps(o3d, xyz, m, start_index=k)))


def test_kitti_cloud_same_set(xcheck):
    o3d = require("open3d", "pip install open3d-cpu==0.20.0 (needs libusb-1.0-0)")
    xyz = _kitti_crop()
    if xyz is None:
        pytest.skip("the shared KITTI sample (shared/data/kitti_samples) is not there")
    ours = xyz[furthest_point_sample(xyz, 256)]
    xcheck.exact("point set", _rows(ours), _rows(_open3d_fps(o3d, xyz, 256)), "exact: a selection")
