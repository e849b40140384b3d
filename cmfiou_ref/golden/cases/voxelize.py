"""Golden cases of ops.voxelize: hard and dynamic voxelization (batched), MeanVFE with its gradient."""

import numpy as np

from ...ops.voxelize import dynamic_voxelize, mean_vfe, mean_vfe_backward, voxelize
from ..registry import register

_RANGE = [0.0, -2.0, -1.0, 3.2, 2.0, 1.0]


def _cloud(rng, n, c, n_batches, dtype):
    # a little outside the range on every side, so dropping is exercised
    lo, hi = np.array([-0.3, -2.3, -1.2]), np.array([3.5, 2.3, 1.2])
    pts = np.concatenate([rng.uniform(lo, hi, size=(n, 3)), rng.standard_normal((n, c - 3))], axis=1)
    return pts.astype(dtype), rng.integers(0, n_batches, size=n).astype(np.int64)


def _hard(rng, n, c, n_batches, point_cloud_range, voxel_size, max_points, max_voxels, dtype):
    pts, batch = _cloud(rng, n, c, n_batches, dtype)
    voxels, coords, num, pvi = voxelize(pts, point_cloud_range, voxel_size, max_points, max_voxels, batch_idx=batch,
                                        return_point_voxel_idx=True)
    return {"in/points": pts, "in/batch_idx": batch, "out/voxels": voxels, "out/voxel_coords": coords,
            "out/voxel_num_points": num, "out/point_voxel_idx": pvi}


_HARD = {"n": 300, "c": 4, "n_batches": 2, "voxel_size": [0.4, 0.5, 0.5], "max_points": 3, "max_voxels": 60}


@register("voxelize", "hard_f64", seed=11, params=dict(_HARD, point_cloud_range=_RANGE))
def _hard_f64(rng, **kw):
    return _hard(rng, dtype=np.float64, **kw)


@register("voxelize", "hard_f32", seed=12, dtype="float32", params=dict(_HARD, point_cloud_range=_RANGE))
def _hard_f32(rng, **kw):
    return _hard(rng, dtype=np.float32, **kw)


@register("voxelize", "dynamic_f64", seed=13, params={"n": 200, "c": 3, "n_batches": 2,
                                                     "voxel_size": [0.8, 1.0, 1.0], "point_cloud_range": _RANGE})
def _dynamic_f64(rng, n, c, n_batches, voxel_size, point_cloud_range):
    pts, batch = _cloud(rng, n, c, n_batches, np.float64)
    pvi, coords, num = dynamic_voxelize(pts, point_cloud_range, voxel_size, batch_idx=batch)
    return {"in/points": pts, "in/batch_idx": batch, "out/point_voxel_idx": pvi, "out/voxel_coords": coords,
            "out/voxel_num_points": num}


def _vfe(rng, v, p, c, last_channel_max, dtype):
    num = rng.integers(0, p + 1, size=v).astype(np.int32)
    voxels = rng.standard_normal((v, p, c))
    voxels[np.arange(p)[None, :] >= num[:, None]] = 0.0
    voxels = voxels.astype(dtype)
    feats, cache = mean_vfe(voxels, num, last_channel_max=last_channel_max)
    dout = rng.standard_normal(feats.shape).astype(dtype)
    return {"in/voxels": voxels, "in/voxel_num_points": num, "in/dout": dout, "out/features": feats,
            "grad/voxels": mean_vfe_backward(dout, cache)}


@register("voxelize", "mean_vfe_max_f64", op="mean_vfe", seed=14,
          params={"v": 16, "p": 5, "c": 4, "last_channel_max": True})
def _vfe_max_f64(rng, v, p, c, last_channel_max):
    return _vfe(rng, v, p, c, last_channel_max, np.float64)


@register("voxelize", "mean_vfe_f64", op="mean_vfe", seed=15,
          params={"v": 16, "p": 5, "c": 4, "last_channel_max": False})
def _vfe_f64(rng, v, p, c, last_channel_max):
    return _vfe(rng, v, p, c, last_channel_max, np.float64)


@register("voxelize", "mean_vfe_max_f32", op="mean_vfe", seed=16, dtype="float32",
          params={"v": 16, "p": 5, "c": 4, "last_channel_max": True})
def _vfe_max_f32(rng, v, p, c, last_channel_max):
    return _vfe(rng, v, p, c, last_channel_max, np.float32)
