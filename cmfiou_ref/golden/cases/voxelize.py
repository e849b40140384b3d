"""Golden cases of ops.voxelize: hard and dynamic voxelization (batched), MeanVFE with its gradient.

Bounds for a port: hard voxelization copies point rows into voxel slots ('exact', 0; the voxel of a
point is an integer output, compared exactly); MeanVFE is a sum over the valid slots divided by the
count (the 'max' channel a selection, exact) and its gradient dfeatures / count routed to the slots."""

import numpy as np

from ...ops.voxelize import dynamic_voxelize, mean_vfe, mean_vfe_backward, voxelize
from ..bound_models import envelope_bounds, exact_bound
from ..envelope import Env, scatter_add
from ..inputs import bell
from ..registry import register

_RANGE = [0.0, -2.0, -1.0, 3.2, 2.0, 1.0]


def _cloud(rng, n, c, n_batches, dtype):
    # a little outside the range on every side, so dropping is exercised
    lo, hi = np.array([-0.3, -2.3, -1.2]), np.array([3.5, 2.3, 1.2])
    pts = np.concatenate([rng.uniform(lo, hi, size=(n, 3)), bell(rng, (n, c - 3))], axis=1)
    return {"in/points": pts.astype(dtype), "in/batch_idx": rng.integers(0, n_batches, size=n).astype(np.int64)}


def _compute_hard(ins, point_cloud_range, voxel_size, max_points, max_voxels, **_):
    voxels, coords, num, pvi = voxelize(ins["in/points"], point_cloud_range, voxel_size, max_points, max_voxels,
                                        batch_idx=ins["in/batch_idx"], return_point_voxel_idx=True)
    return {"out/voxels": voxels, "out/voxel_coords": coords, "out/voxel_num_points": num, "out/point_voxel_idx": pvi}


def _bounds_hard(ins, outs, **_):
    return {"out/voxels": exact_bound(outs["out/voxels"], "a copy of point rows into voxel slots (0 elsewhere)")}


_HARD = {"n": 300, "c": 4, "n_batches": 2, "voxel_size": [0.4, 0.5, 0.5], "max_points": 3, "max_voxels": 60}


@register("voxelize", "hard_f64", seed=11, params=dict(_HARD, point_cloud_range=_RANGE), compute=_compute_hard,
          bounds=_bounds_hard)
def _hard_f64(rng, n, c, n_batches, **_):
    return _cloud(rng, n, c, n_batches, np.float64)


@register("voxelize", "hard_f32", seed=12, dtype="float32", params=dict(_HARD, point_cloud_range=_RANGE),
          compute=_compute_hard, bounds=_bounds_hard)
def _hard_f32(rng, n, c, n_batches, **_):
    return _cloud(rng, n, c, n_batches, np.float32)


def _compute_dynamic(ins, voxel_size, point_cloud_range, **_):
    pvi, coords, num = dynamic_voxelize(ins["in/points"], point_cloud_range, voxel_size, batch_idx=ins["in/batch_idx"])
    return {"out/point_voxel_idx": pvi, "out/voxel_coords": coords, "out/voxel_num_points": num}


@register("voxelize", "dynamic_f64", seed=13, compute=_compute_dynamic,
          params={"n": 200, "c": 3, "n_batches": 2, "voxel_size": [0.8, 1.0, 1.0], "point_cloud_range": _RANGE})
def _dynamic_f64(rng, n, c, n_batches, voxel_size, point_cloud_range):
    return _cloud(rng, n, c, n_batches, np.float64)


def _compute_vfe(ins, last_channel_max, **_):
    feats, cache = mean_vfe(ins["in/voxels"], ins["in/voxel_num_points"], last_channel_max=last_channel_max)
    return {"out/features": feats, "grad/voxels": mean_vfe_backward(ins["in/dout"], cache)}


def _bounds_vfe(ins, outs, last_channel_max, **_):
    vox, num, dout = ins["in/voxels"], ins["in/voxel_num_points"], ins["in/dout"]
    v, p, c = vox.shape
    valid = np.arange(p)[None, :] < num[:, None]  # (V, P)
    rows = np.nonzero(valid)[0]
    denom = np.maximum(num, 1).astype(np.float64)[:, None]
    feats = scatter_add(Env(vox[valid], dtype=vox.dtype), rows, v) / denom  # (V, C)
    dv = Env((dout / np.maximum(num, 1)[:, None].astype(dout.dtype))[:, None, :] * valid[:, :, None],
             dtype=dout.dtype)
    dv.e = dv.u * np.abs(dv.v)  # one division per element
    if last_channel_max:  # the max channel: a selection of a stored value, its gradient a routed copy
        feats.v[:, c - 1], feats.e[:, c - 1] = outs["out/features"][:, c - 1], 0.0
        dv.v[:, :, c - 1], dv.e[:, :, c - 1] = outs["grad/voxels"][:, :, c - 1], 0.0
    res = envelope_bounds({"out/features": feats}, "sum over the valid slots (sum model) / count"
                          + ("; the last channel a max (exact)" if last_channel_max else ""))
    res.update(envelope_bounds({"grad/voxels": dv}, "dfeatures / count (one rounding) routed to the valid slots"
                               + ("; the max channel a routed copy" if last_channel_max else "")))
    return res


def _vfe(rng, v, p, c, dtype):
    num = rng.integers(0, p + 1, size=v).astype(np.int32)
    voxels = bell(rng, (v, p, c))
    voxels[np.arange(p)[None, :] >= num[:, None]] = 0.0
    return {"in/voxels": voxels.astype(dtype), "in/voxel_num_points": num, "in/dout": bell(rng, (v, c)).astype(dtype)}


@register("voxelize", "mean_vfe_max_f64", op="mean_vfe", seed=14, compute=_compute_vfe, bounds=_bounds_vfe,
          params={"v": 16, "p": 5, "c": 4, "last_channel_max": True})
def _vfe_max_f64(rng, v, p, c, last_channel_max):
    return _vfe(rng, v, p, c, np.float64)


@register("voxelize", "mean_vfe_f64", op="mean_vfe", seed=15, compute=_compute_vfe, bounds=_bounds_vfe,
          params={"v": 16, "p": 5, "c": 4, "last_channel_max": False})
def _vfe_f64(rng, v, p, c, last_channel_max):
    return _vfe(rng, v, p, c, np.float64)


@register("voxelize", "mean_vfe_max_f32", op="mean_vfe", seed=16, dtype="float32", compute=_compute_vfe,
          bounds=_bounds_vfe,
          params={"v": 16, "p": 5, "c": 4, "last_channel_max": True})
def _vfe_max_f32(rng, v, p, c, last_channel_max):
    return _vfe(rng, v, p, c, np.float32)
