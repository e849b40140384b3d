"""Benchmarks of ops.fps and ops.ball_query on a KITTI-sized cloud (about 20 000 points).

References, timed in the same run on the same cloud: Open3D's `farthest_point_down_sample` (double
precision, so ours is timed in float64 for the ratio; float32 and the naive O(N * npoint) twin kernel go
in `extra`) and scipy's
cKDTree (tree build + query_ball_point; it returns every neighbour within r, ours the first 16).
"""

from __future__ import annotations


import numpy as np

from ..ops.ball_query import ball_query
from ..ops.fps import _fps_forward_naive, furthest_point_sample
from ._kitti import kitti_fov_points
from .registry import bench, record, time_call

_N, _NPOINT = 20000, 4096
_RADIUS, _NSAMPLE = 0.8, 16


def _cloud(ctx):
    """(n, 3) float64: shared KITTI frame 000000 cropped to the camera FOV, subsampled; else synthetic."""
    n = 2000 if ctx.quick else _N
    pts = kitti_fov_points()
    if pts is not None:
        pts = pts[:, :3]
        if pts.shape[0] >= n:
            keep = np.sort(np.random.default_rng(0).choice(pts.shape[0], n, replace=False))
            return pts[keep].astype(np.float64), "kitti 000000 camera FOV"
    xyz = np.random.default_rng(0).uniform([0, -40, -3], [70.4, 40, 1], size=(n, 3))
    return xyz, "synthetic uniform"


def _open3d_reference(xyz, npoint, repeat):
    try:
        import open3d as o3d
    except Exception:  # ImportError, or a wheel that does not load (missing libusb)
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    t = time_call(lambda: pc.farthest_point_down_sample(npoint), repeat=repeat)
    return {"name": "open3d farthest_point_down_sample", "median_s": t["median_s"]}


@bench("fps")
def _fps(ctx):
    xyz, source = _cloud(ctx)
    npoint = 256 if ctx.quick else _NPOINT
    t64 = time_call(lambda: furthest_point_sample(xyz, npoint), ctx.repeat)
    x32 = xyz.astype(np.float32)
    t32 = time_call(lambda: furthest_point_sample(x32, npoint), ctx.repeat)
    idx, mind = np.empty(npoint, np.int64), np.empty(xyz.shape[0])
    tnaive = time_call(lambda: _fps_forward_naive(idx, mind, xyz, 0, xyz.shape[0]), min(ctx.repeat, 3))
    ref = _open3d_reference(xyz, npoint, ctx.repeat)
    size = f"{xyz.shape[0]} pts -> {npoint}"
    return [record("fps", f"{source} float64", size, t64, ctx, reference=ref,
                   extra={"float32_median_s": t32["median_s"], "naive_twin_median_s": tnaive["median_s"],
                          "naive_distance_evals": xyz.shape[0] * (npoint - 1)})]


@bench("ball_query")
def _ball_query(ctx):
    xyz, source = _cloud(ctx)
    m = 256 if ctx.quick else _NPOINT
    centres = np.ascontiguousarray(xyz[furthest_point_sample(xyz, m)])
    t64 = time_call(lambda: ball_query(xyz, centres, _RADIUS, _NSAMPLE), ctx.repeat)
    x32, c32 = xyz.astype(np.float32), centres.astype(np.float32)
    t32 = time_call(lambda: ball_query(x32, c32, _RADIUS, _NSAMPLE), ctx.repeat)
    _, count = ball_query(xyz, centres, _RADIUS, _NSAMPLE)
    ref = None
    extra = {"float32_median_s": t32["median_s"], "mean_count": float(count.mean()),
             "empty_balls": int((count == 0).sum())}
    try:
        from scipy.spatial import cKDTree
    except Exception:
        cKDTree = None
    if cKDTree is not None:
        tr = time_call(lambda: cKDTree(xyz).query_ball_point(centres, _RADIUS), ctx.repeat)
        tree = cKDTree(xyz)
        tq = time_call(lambda: tree.query_ball_point(centres, _RADIUS), ctx.repeat)
        ref = {"name": "scipy cKDTree build+query", "median_s": tr["median_s"]}
        extra["ckdtree_query_only_median_s"] = tq["median_s"]
    size = f"{xyz.shape[0]} pts, {m} ctr, r {_RADIUS}, k {_NSAMPLE}"
    return [record("ball_query", f"{source} float64", size, t64, ctx, reference=ref, extra=extra)]
