"""Golden cases of ops.roiaware_pool3d: max and avg pooling of 3 RoIs (two of them overlapping, so
points are pooled twice and their gradients add up), with a small voxel cap (max_pts_each_voxel 4:
3 points per voxel) reached.

exact=True: numba kernels (scalar libm cos / sin once per RoI, IEEE basic operations in a fixed order).
Bounds for a port: the voxel tables and argmax are integers (compared exactly); the inputs keep every
(RoI, point) pair at least MARGIN from each box face and, inside, from each voxel face in the RoI's
frame (asserted by the bounds, in float64 on the stored inputs), far beyond the rounding of a float32
frame change, so a conforming port builds the same tables. Then max pooling copies a stored feature
('exact', 0); avg pooling is a sum and a division (the sum model); the gradients are scatter-adds of
dout (max) or of dout * fl(1 / count) (avg, upstream's rounded reciprocal) into the points' rows
(the sum model per row, any order)."""

import numpy as np

from ...ops.roiaware_pool3d import roiaware_pool3d, roiaware_pool3d_backward
from ..bound_models import envelope_bounds, exact_bound
from ..envelope import Env, scatter_add
from ..inputs import bell, sin_cos
from ..registry import register

MARGIN = 1e-4  # metres: the distance every point keeps from the faces that decide its table entries
_ROIS = [[2.0, 1.0, -0.5, 3.9, 1.6, 1.5, 0.4],
         [3.0, 1.5, -0.4, 4.2, 1.8, 1.6, 0.9],
         [12.0, -4.0, 0.2, 2.0, 2.0, 1.8, -2.1]]


def _compute(ins, out_size, max_pts_each_voxel, pool_method, **_):
    pooled, cache = roiaware_pool3d(ins["in/rois"], ins["in/pts"], ins["in/pts_feature"], tuple(out_size),
                                    max_pts_each_voxel, pool_method)
    res = {"out/pooled": pooled, "out/voxel_count": cache.voxel_count, "out/voxel_points": cache.voxel_points,
           "grad/pts_feature": roiaware_pool3d_backward(ins["in/dout"], cache)}
    if pool_method == "max":
        res["out/argmax"] = cache.argmax
    return res


def _local_bound_check(rois, pts, out_size):
    """Raise unless every (roi, point) decision (inside or not, voxel index) is MARGIN from its face."""
    r = rois.astype(np.float64)
    p = pts.astype(np.float64)
    s, c = sin_cos(r[:, 6])
    sx = p[None, :, 0] - r[:, None, 0]
    sy = p[None, :, 1] - r[:, None, 1]
    loc = np.stack([sx * c[:, None] + sy * s[:, None], -sx * s[:, None] + sy * c[:, None],
                    p[None, :, 2] - r[:, None, 2]], axis=-1)
    half = r[:, None, 3:6] / 2
    slack = half + np.array([1e-5, 1e-5, 0.0]) - np.abs(loc)  # > 0 inside, per axis
    inside = (slack > 0).all(-1)
    decision = np.where(inside, slack.min(-1), -slack.min(-1))  # outside: the largest violation
    if not (decision > MARGIN).all():
        raise ValueError(f"roiaware_pool3d golden input: a point is within {MARGIN} m of a box face")
    res = r[:, None, 3:6] / np.asarray(out_size, dtype=np.float64)
    t = (loc + half) / res
    face = np.abs(t - np.round(t)) * res
    if not (face[inside] > MARGIN).all():
        raise ValueError(f"roiaware_pool3d golden input: a point is within {MARGIN} m of a voxel face")


def _bounds(ins, outs, out_size, pool_method, **_):
    _local_bound_check(ins["in/rois"], ins["in/pts"], out_size)
    feats, dout = ins["in/pts_feature"], ins["in/dout"]
    dt = feats.dtype
    n, C = feats.shape
    idx, count = outs["out/voxel_points"], outs["out/voxel_count"]
    if pool_method == "max":
        arg = outs["out/argmax"]
        valid = arg >= 0
        cc = np.broadcast_to(np.arange(C), arg.shape)
        g = scatter_add(Env(dout[valid], dtype=dt), (arg * C + cc)[valid], n * C).reshape(n, C)
        res = envelope_bounds({"grad/pts_feature": g}, "scatter-add of dout into the arg-max points' rows "
                                                       "(sum model per row, any order)")
        res["out/pooled"] = exact_bound(outs["out/pooled"], "max pooling copies one stored feature (0 if empty)")
        return res
    slots = idx >= 0
    vals = Env(np.where(slots[..., None], feats[np.maximum(idx, 0)], 0.0), dtype=dt)  # (R, ox, oy, oz, P-1, C)
    cnt = np.maximum(count, 1)[..., None].astype(np.float64)
    pooled = vals.sum(axis=4) / cnt  # zero slots add nothing to the terms
    inv = Env.rounded(1.0 / cnt, dt)  # upstream's rounded reciprocal
    terms = Env(dout, dtype=dt) * inv  # (R, ox, oy, oz, C)
    per_slot = np.broadcast_to(terms.v[..., None, :], slots.shape + (C,))
    per_slot_e = np.broadcast_to(terms.e[..., None, :], slots.shape + (C,))
    rows = np.broadcast_to(idx[..., None], slots.shape + (C,))
    cols = np.broadcast_to(np.arange(C), slots.shape + (C,))
    m = np.broadcast_to(slots[..., None], slots.shape + (C,))
    src = Env(per_slot[m], per_slot_e[m], dtype=dt)
    g = scatter_add(src, (rows * C + cols)[m], n * C).reshape(n, C)
    return envelope_bounds({"out/pooled": pooled, "grad/pts_feature": g},
                           "avg: the sum of a voxel's features divided by its count; gradient: dout times the "
                           "rounded reciprocal, scatter-added into the points' rows (sum model, any order)")


def _inputs(rng, out_size, per_roi, n_outside, dtype):
    rois = np.array(_ROIS)
    pts = []
    for r in rois:  # points built in each RoI's own frame, a fraction 0.15..0.85 into a voxel
        res = r[3:6] / np.asarray(out_size, dtype=np.float64)
        cell = rng.integers(0, out_size, size=(per_roi, 3))
        loc = (cell + rng.uniform(0.15, 0.85, size=(per_roi, 3))) * res - r[3:6] / 2
        s, c = sin_cos(np.full(per_roi, r[6]))
        pts.append(np.stack([r[0] + c * loc[:, 0] - s * loc[:, 1], r[1] + s * loc[:, 0] + c * loc[:, 1],
                             r[2] + loc[:, 2]], axis=1))
    pts.append(np.stack([rng.uniform(6.0, 9.0, n_outside), rng.uniform(-6.0, 6.0, n_outside),
                         rng.uniform(-2.0, 2.0, n_outside)], axis=1))  # between the RoIs, in none of them
    pts = np.concatenate(pts)[rng.permutation(3 * per_roi + n_outside)]
    n = pts.shape[0]
    R = rois.shape[0]
    c = 3
    return {"in/rois": rois.astype(dtype), "in/pts": pts.astype(dtype),
            "in/pts_feature": bell(rng, (n, c)).astype(dtype),
            "in/dout": bell(rng, (R,) + tuple(out_size) + (c,)).astype(dtype)}


_PARAMS = {"out_size": [3, 2, 2], "max_pts_each_voxel": 4, "per_roi": 30, "n_outside": 8}


@register("roiaware_pool3d", "max_f64", seed=31, params=dict(_PARAMS, pool_method="max"), compute=_compute,
          bounds=_bounds)
def _max_f64(rng, out_size, per_roi, n_outside, **_):
    return _inputs(rng, out_size, per_roi, n_outside, np.float64)


@register("roiaware_pool3d", "avg_f64", seed=32, params=dict(_PARAMS, pool_method="avg"), compute=_compute,
          bounds=_bounds)
def _avg_f64(rng, out_size, per_roi, n_outside, **_):
    return _inputs(rng, out_size, per_roi, n_outside, np.float64)


@register("roiaware_pool3d", "max_f32", seed=33, dtype="float32", params=dict(_PARAMS, pool_method="max"),
          compute=_compute, bounds=_bounds)
def _max_f32(rng, out_size, per_roi, n_outside, **_):
    return _inputs(rng, out_size, per_roi, n_outside, np.float32)


@register("roiaware_pool3d", "avg_f32", seed=34, dtype="float32", params=dict(_PARAMS, pool_method="avg"),
          compute=_compute, bounds=_bounds)
def _avg_f32(rng, out_size, per_roi, n_outside, **_):
    return _inputs(rng, out_size, per_roi, n_outside, np.float32)
