"""Benchmarks of ops.voxelize: hard voxelization with the upstream KITTI config (+ MeanVFE), and
spconv 2.x's CPU Point2VoxelCPU3d on the same input as the reference when spconv imports (not in
--quick runs: its dense hash alone is about 720 MB for this grid)."""

from __future__ import annotations


import numpy as np

from ..conventions import POINT_CLOUD_RANGE, VOXEL_SIZE
from ..ops.voxelize import mean_vfe, voxelize
from ._kitti import kitti_fov_points
from .registry import bench, record, time_call

_MAX_POINTS = 5
_MAX_VOXELS = 40000  # upstream test-time MAX_NUMBER_OF_VOXELS


def _spconv_reference(points, repeat):
    """Median time of spconv's CPU generator on the same points, or None when spconv does not import."""
    try:
        from cumm import tensorview as tv
        from spconv.utils import Point2VoxelCPU3d
    except Exception:  # ImportError, or a broken binary wheel
        return None
    # single-threaded C++ (like ours); its dense hash has one int32 per grid cell (~720 MB here)
    gen = Point2VoxelCPU3d(list(VOXEL_SIZE), list(POINT_CLOUD_RANGE), points.shape[1], _MAX_VOXELS, _MAX_POINTS)
    pc = tv.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
    t = time_call(lambda: gen.point_to_voxel(pc), repeat=repeat)
    return {"name": "spconv Point2VoxelCPU3d", "median_s": t["median_s"]}


def _records(ctx, case, points):
    args = (POINT_CLOUD_RANGE, VOXEL_SIZE, _MAX_POINTS, _MAX_VOXELS)
    t = time_call(lambda: voxelize(points, *args), repeat=ctx.repeat)
    voxels, coords, num = voxelize(points, *args)
    extra = {"n_points": int(points.shape[0]), "n_voxels": int(voxels.shape[0]),
             "mean_points_per_voxel": float(num.mean()) if len(num) else 0.0}
    out = [record("voxelize", case, f"N={points.shape[0]} C={points.shape[1]}", t, ctx,
                  reference=None if ctx.quick else _spconv_reference(points, ctx.repeat), extra=extra)]
    tv = time_call(lambda: mean_vfe(voxels, num, last_channel_max=True), repeat=ctx.repeat)
    out.append(record("voxelize", case + " mean_vfe(max)", f"V={voxels.shape[0]} P={_MAX_POINTS}", tv, ctx))
    return out


@bench("voxelize")
def bench_voxelize(ctx):
    n = 2000 if ctx.quick else 20000
    lo, hi = np.array(POINT_CLOUD_RANGE[:3]), np.array(POINT_CLOUD_RANGE[3:])
    pts = np.concatenate([ctx.rng.uniform(lo - 1, hi + 1, size=(n, 3)), ctx.rng.uniform(0, 1, size=(n, 1))],
                         axis=1).astype(np.float32)
    out = _records(ctx, "uniform float32", pts)
    if not ctx.quick:
        frame = kitti_fov_points()
        if frame is not None:
            out += _records(ctx, "KITTI 000000 FOV", np.ascontiguousarray(frame, dtype=np.float32))
    return out
