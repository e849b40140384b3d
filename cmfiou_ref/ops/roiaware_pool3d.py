"""RoI-aware point pooling (OpenPCDet `RoIAwarePool3d`) and the first-box point assignment it builds on.

Math, per RoI r = [cx, cy, cz, dx, dy, dz, h] (LiDAR frame, z at the box centre) and point p:
    inside(p, r):   |pz - cz| <= dz / 2  and  |lx| < dx / 2 + 1e-5  and  |ly| < dy / 2 + 1e-5,
                    lx = sx cos(-h) - sy sin(-h),  ly = sx sin(-h) + sy cos(-h),  (sx, sy) = p.xy - c.xy
    voxel(p, r):    ix = clamp(int((lx + dx / 2) / (dx / ox)), 0, ox - 1), the same for y with (ly, dy, oy)
                    and for z with (lz, dz, oz), lz = pz - cz (no rotation); int() truncates toward 0
    V(r, i, j, k):  the first P - 1 points in point order (rows of `pts`) with inside(p, r) and
                    voxel(p, r) = (i, j, k), P = max_pts_each_voxel (upstream keeps slot 0 of its
                    pts_idx_of_voxels for the counter, so at most max_pts_each_voxel - 1 points are kept)
    max:  pooled[r, i, j, k, c] = max over n in V of feature[n, c]; argmax = the first n in V (point
          order, so the lowest point index) reaching it; 0 and argmax -1 when V is empty
    avg:  pooled[r, i, j, k, c] = (sum over n in V of feature[n, c], in point order) / |V|; 0 when empty
Backward (the features only; rois and point coordinates are not differentiable):
    max:  dfeature[argmax[r, i, j, k, c], c] += dpooled[r, i, j, k, c]
    avg:  dfeature[n, c] += dpooled[r, i, j, k, c] * (1 / max(|V|, 1))  for n in V(r, i, j, k)
          (upstream multiplies by the rounded reciprocal; the forward divides)

Mirrors OpenPCDet `pcdet/ops/roiaware_pool3d` (roiaware_pool3d_kernel.cu: check_pt_in_box3d,
generate_pts_mask_for_box3d, collect_inside_pts_for_box3d, roiaware_maxpool3d / avgpool3d and their
backward; roiaware_pool3d_utils.RoIAwarePool3d), which CMF-IoU's pseudo point-aware pooling uses with
out 6, max_pts 64, 'max'. `points_in_boxes_first` mirrors `points_in_boxes_gpu` (the index of the
FIRST box containing each point, same inside rule), which CMF-IoU's `roicrop3d_gpu` uses.

Shapes: rois (R, 7), pts (N, 3), pts_feature (N, C), pooled (R, ox, oy, oz, C) (axis order x, y, z of
the RoI's own frame, channels last, as upstream); the cache holds voxel_count (R, ox, oy, oz) int64,
voxel_points (R, ox, oy, oz, P - 1) int64 (-1 padded; upstream's pts_idx_of_voxels is the count
followed by these), argmax (R, ox, oy, oz, C) int64 (-1 for empty voxels; max only).

Edge rules and numerics:
    - Membership and voxel indices are computed in float64 for either input dtype (as ops.iou3d);
      upstream computes them in float32 on the GPU, so a point within about 1e-7 (relative) of a face
      can land differently there. Pooling runs in the feature dtype (float32 sums stay float32).
    - The inside test is upstream's GPU rule: z inclusive (|dz| <= dz/2), x / y strict with a 1e-5 m
      margin. (ops.iou3d.points_in_boxes is the strict rule without margin; OpenPCDet's CPU variant
      uses 1e-2.) A point inside several RoIs is pooled by each of them.
    - A point on an interior voxel face goes to the upper voxel (floor of (l + d/2) / res), up to the
      rounding of that quotient; points on the upper faces (z) or within the margin (x, y) are clamped
      into the last voxel, points within the margin below the lower x / y face into voxel 0
      (upstream's unsigned clamp would send such a point to the LAST voxel when res < 1e-5 m; moot).
    - RoI sizes must be >= 0 (ValueError naming `rois`). A zero size (OpenPCDet's all-zero padding
      RoIs) keeps the inside rule (so only a point within the 1e-5 m margin of the centre line could
      enter) and puts every point at index 0 along that axis instead of dividing by 0. R = 0, N = 0
      and C = 0 give empty / zero outputs; NaN / inf inputs raise ValueError naming the argument.
    - max ties (equal values of two points): the lower point index wins, and takes the gradient.
    - Determinism: the forward runs RoIs in parallel (prange over r, each writing only its own rows);
      the backward is one serial loop in (r, i, j, k, c) order, so every dfeature entry accumulates
      its contributions in a fixed order: bit-identical for any NUMBA_NUM_THREADS. (Upstream's
      backward is an atomicAdd race.) points_in_boxes_first is serial.
    - `_roiaware_pool3d_forward_naive` is the voxel-major triple loop (every voxel scans every point);
      the tests compare it with the point-major `_roiaware_collect` + pooling kernels.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np

from .._jit import njit, pjit, prange
from ..checks import InputError, check_float, check_scalar, same_float_dtype

MARGIN = 1e-5  # upstream check_pt_in_box3d (GPU): x / y faces widened by 1e-5 m
POOL_METHODS = ("max", "avg")


# --------------------------------------------------------------------------- geometry

@njit
def _box_frame(box):
    # box: (7,) -> cx, cy, cz, dx, dy, dz, cos(-h), sin(-h), all float64
    rz = float(box[6])
    return (float(box[0]), float(box[1]), float(box[2]), float(box[3]), float(box[4]), float(box[5]),
            math.cos(-rz), math.sin(-rz))


@njit
def _local_in_box(px, py, pz, cx, cy, cz, dx, dy, dz, cosa, sina):
    # -> (inside, lx, ly, lz) in float64; upstream's operation order (z first, then the rotation)
    lz = pz - cz
    if abs(lz) > dz / 2.0:
        return False, 0.0, 0.0, lz
    sx = px - cx
    sy = py - cy
    lx = sx * cosa + sy * (-sina)
    ly = sx * sina + sy * cosa
    inside = abs(lx) < dx / 2.0 + MARGIN and abs(ly) < dy / 2.0 + MARGIN
    return inside, lx, ly, lz


@njit
def _axis_index(local, size, n_out):
    # int() truncates toward 0; then clamp into [0, n_out - 1]
    if size <= 0.0:
        return 0  # a zero-size axis (a zero padding RoI): no division by 0
    i = int((local + size / 2.0) / (size / n_out))
    if i < 0:
        return 0
    if i > n_out - 1:
        return n_out - 1
    return i


@njit
def _box_frames(frames, boxes):
    # frames: (M, 8) float64 [cx, cy, cz, dx, dy, dz, cos(-h), sin(-h)], boxes: (M, 7)
    for m in range(boxes.shape[0]):
        f = _box_frame(boxes[m])
        for k in range(8):
            frames[m, k] = f[k]


@njit
def _points_in_boxes_first(out, pts, frames):
    # out: (N,) int64, pts: (N, 3), frames: (M, 8) from _box_frames (cos / sin once per box)
    N = pts.shape[0]
    M = frames.shape[0]
    for n in range(N):  # serial: each point writes only its own entry
        out[n] = -1
        px = float(pts[n, 0])
        py = float(pts[n, 1])
        pz = float(pts[n, 2])
        for m in range(M):  # the first (lowest-index) box containing the point, as upstream's break
            inside, lx, ly, lz = _local_in_box(px, py, pz, frames[m, 0], frames[m, 1], frames[m, 2], frames[m, 3],
                                               frames[m, 4], frames[m, 5], frames[m, 6], frames[m, 7])
            if inside:
                out[n] = m
                break


# --------------------------------------------------------------------------- forward kernels

@pjit
def _roiaware_collect(voxel_count, voxel_points, rois, pts):
    # voxel_count: (R, ox, oy, oz) int64 zeroed, voxel_points: (R, ox, oy, oz, P - 1) int64 (-1 filled)
    # rois: (R, 7), pts: (N, 3)
    R, ox, oy, oz = voxel_count.shape
    cap = voxel_points.shape[4]
    N = pts.shape[0]
    for r in prange(R):  # each RoI writes only its own rows
        cx, cy, cz, dx, dy, dz, cosa, sina = _box_frame(rois[r])
        for n in range(N):  # point order: the first cap points of a voxel are kept
            inside, lx, ly, lz = _local_in_box(float(pts[n, 0]), float(pts[n, 1]), float(pts[n, 2]),
                                               cx, cy, cz, dx, dy, dz, cosa, sina)
            if not inside:
                continue
            i = _axis_index(lx, dx, ox)
            j = _axis_index(ly, dy, oy)
            k = _axis_index(lz, dz, oz)
            cnt = voxel_count[r, i, j, k]
            if cnt < cap:
                voxel_points[r, i, j, k, cnt] = n
                voxel_count[r, i, j, k] = cnt + 1


@pjit
def _roiaware_max(pooled, argmax, voxel_count, voxel_points, feats):
    # pooled: (R, ox, oy, oz, C) zeroed, argmax: (R, ox, oy, oz, C) int64, feats: (N, C)
    R, ox, oy, oz, C = pooled.shape
    for r in prange(R):
        for i in range(ox):
            for j in range(oy):
                for k in range(oz):
                    cnt = voxel_count[r, i, j, k]
                    for c in range(C):
                        arg = -1
                        best = -np.inf
                        for q in range(cnt):
                            n = voxel_points[r, i, j, k, q]
                            if feats[n, c] > best:  # strict: the first (lowest index) maximum wins
                                best = feats[n, c]
                                arg = n
                        if arg >= 0:
                            pooled[r, i, j, k, c] = feats[arg, c]
                        argmax[r, i, j, k, c] = arg


@pjit
def _roiaware_avg(pooled, voxel_count, voxel_points, count_f, feats):
    # pooled: (R, ox, oy, oz, C) zeroed, count_f: (R, ox, oy, oz) the counts in the feature dtype
    R, ox, oy, oz, C = pooled.shape
    for r in prange(R):
        for i in range(ox):
            for j in range(oy):
                for k in range(oz):
                    cnt = voxel_count[r, i, j, k]
                    if cnt == 0:
                        continue
                    for c in range(C):
                        acc = pooled[r, i, j, k, c]  # 0 in the feature dtype: the sum stays in it
                        for q in range(cnt):
                            acc += feats[voxel_points[r, i, j, k, q], c]
                        pooled[r, i, j, k, c] = acc / count_f[r, i, j, k]


@njit
def _roiaware_pool3d_forward_naive(pooled, argmax, voxel_count, voxel_points, count_f, rois, pts, feats,
                                   is_max):
    # the voxel-major twin: every voxel of every RoI rescans every point (O(R * V * N)), then pools
    R, ox, oy, oz, C = pooled.shape
    cap = voxel_points.shape[4]
    for r in range(R):
        cx, cy, cz, dx, dy, dz, cosa, sina = _box_frame(rois[r])
        for i in range(ox):
            for j in range(oy):
                for k in range(oz):
                    cnt = 0
                    for n in range(pts.shape[0]):
                        inside, lx, ly, lz = _local_in_box(float(pts[n, 0]), float(pts[n, 1]), float(pts[n, 2]),
                                                           cx, cy, cz, dx, dy, dz, cosa, sina)
                        if (inside and cnt < cap and _axis_index(lx, dx, ox) == i and _axis_index(ly, dy, oy) == j
                                and _axis_index(lz, dz, oz) == k):
                            voxel_points[r, i, j, k, cnt] = n
                            cnt += 1
                    voxel_count[r, i, j, k] = cnt
                    count_f[r, i, j, k] = cnt
                    for c in range(C):
                        if is_max:
                            arg = -1
                            for q in range(cnt):
                                n = voxel_points[r, i, j, k, q]
                                if arg < 0 or feats[n, c] > feats[arg, c]:
                                    arg = n
                            argmax[r, i, j, k, c] = arg
                            if arg >= 0:
                                pooled[r, i, j, k, c] = feats[arg, c]
                        elif cnt > 0:
                            acc = pooled[r, i, j, k, c]
                            for q in range(cnt):
                                acc += feats[voxel_points[r, i, j, k, q], c]
                            pooled[r, i, j, k, c] = acc / count_f[r, i, j, k]


# --------------------------------------------------------------------------- backward kernels

@njit
def _roiaware_max_backward(dfeats, dpooled, argmax):
    # dfeats: (N, C) zeroed by the caller, dpooled / argmax: (R, ox, oy, oz, C)
    R, ox, oy, oz, C = dpooled.shape
    for r in range(R):  # serial, fixed (r, i, j, k, c) order: deterministic accumulation per point
        for i in range(ox):
            for j in range(oy):
                for k in range(oz):
                    for c in range(C):
                        n = argmax[r, i, j, k, c]
                        if n >= 0:
                            # forward: pooled[r, i, j, k, c] = feats[argmax[r, i, j, k, c], c]
                            dfeats[n, c] += dpooled[r, i, j, k, c]


@njit
def _roiaware_avg_backward(dfeats, dpooled, voxel_count, voxel_points, inv_count):
    # dfeats: (N, C) zeroed, dpooled: (R, ox, oy, oz, C), inv_count: (R, ox, oy, oz) 1 / max(count, 1)
    R, ox, oy, oz, C = dpooled.shape
    for r in range(R):  # serial, fixed order
        for i in range(ox):
            for j in range(oy):
                for k in range(oz):
                    w = inv_count[r, i, j, k]
                    for q in range(voxel_count[r, i, j, k]):
                        n = voxel_points[r, i, j, k, q]
                        for c in range(C):
                            # forward: pooled[r, i, j, k, c] = sum_q feats[V[q], c] / count
                            dfeats[n, c] += dpooled[r, i, j, k, c] * w


# --------------------------------------------------------------------------- wrappers

class RoIAwarePool3dCache(NamedTuple):
    voxel_count: np.ndarray  # (R, ox, oy, oz) int64, points kept per voxel (<= P - 1)
    voxel_points: np.ndarray  # (R, ox, oy, oz, P - 1) int64 point rows, -1 padded
    argmax: Optional[np.ndarray]  # (R, ox, oy, oz, C) int64, -1 for empty voxels; None for avg
    pool_method: str
    n_points: int
    n_channels: int
    dtype: np.dtype


def _out_size(out_size):
    if isinstance(out_size, (tuple, list)):
        if len(out_size) != 3:
            raise InputError(f"out_size: expected an int or 3 ints (out_x, out_y, out_z), got {out_size!r}")
        return tuple(check_scalar(f"out_size[{k}]", v, low=1, integer=True) for k, v in enumerate(out_size))
    o = check_scalar("out_size", out_size, low=1, integer=True)
    return (o, o, o)


def _check_rois(rois, dtype=None, name="rois"):
    rois = check_float(name, rois, shape=(None, 7), dtype=dtype)
    if rois.size and (rois[:, 3:6] < 0).any():
        bad = np.argwhere(rois[:, 3:6] < 0)[0]
        raise InputError(f"{name}: expected non-negative sizes dx, dy, dz, got {rois[bad[0], 3 + bad[1]]} "
                         f"in row {bad[0]}")
    return np.ascontiguousarray(rois)


def points_in_boxes_first(pts: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) int64: the index of the first (lowest-index) box containing each point, or -1.

    OpenPCDet `points_in_boxes_gpu` (one batch): the inside rule of the module docstring (z inclusive,
    x / y strict with the 1e-5 m margin), computed in float64. Not differentiable.

    Args:
        pts: (N, 3) float32/float64 LiDAR points.
        boxes: (M, 7) [x, y, z, dx, dy, dz, heading] of pts' dtype, sizes >= 0.
    """
    pts = check_float("pts", pts, shape=(None, 3))
    boxes = _check_rois(boxes, dtype=pts.dtype, name="boxes")
    out = np.empty(pts.shape[0], dtype=np.int64)
    frames = np.empty((boxes.shape[0], 8), dtype=np.float64)
    _box_frames(frames, boxes)
    _points_in_boxes_first(out, np.ascontiguousarray(pts), frames)
    return out


def _prepare(rois, pts, pts_feature, out_size, max_pts_each_voxel, pool_method):
    pts = check_float("pts", pts, shape=(None, 3))
    pts_feature = check_float("pts_feature", pts_feature, shape=(pts.shape[0], None))
    rois = _check_rois(rois)
    same_float_dtype(pts_feature=pts_feature, pts=pts, rois=rois)
    ox, oy, oz = _out_size(out_size)
    p = check_scalar("max_pts_each_voxel", max_pts_each_voxel, low=1, integer=True)
    if pool_method not in POOL_METHODS:
        raise InputError(f"pool_method: expected one of {POOL_METHODS}, got {pool_method!r}")
    R, C = rois.shape[0], pts_feature.shape[1]
    dt = pts_feature.dtype
    bufs = dict(
        pooled=np.zeros((R, ox, oy, oz, C), dtype=dt),
        argmax=np.full((R, ox, oy, oz, C), -1, dtype=np.int64),
        voxel_count=np.zeros((R, ox, oy, oz), dtype=np.int64),
        voxel_points=np.full((R, ox, oy, oz, p - 1), -1, dtype=np.int64),
    )
    return rois, np.ascontiguousarray(pts), np.ascontiguousarray(pts_feature), bufs


def _cache(bufs, pool_method, n_points, n_channels, dtype):
    return RoIAwarePool3dCache(bufs["voxel_count"], bufs["voxel_points"],
                               bufs["argmax"] if pool_method == "max" else None,
                               pool_method, int(n_points), int(n_channels), np.dtype(dtype))


def roiaware_pool3d(rois: np.ndarray, pts: np.ndarray, pts_feature: np.ndarray, out_size=6,
                    max_pts_each_voxel: int = 64, pool_method: str = "max"):
    """Pool point features into an ox x oy x oz grid of voxels per rotated RoI (see the module docstring).

    Args:
        rois: (R, 7) [x, y, z, dx, dy, dz, heading], LiDAR frame, sizes >= 0.
        pts: (N, 3) point coordinates, rois' dtype.
        pts_feature: (N, C) float32/float64 point features (the differentiable input).
        out_size: int or (out_x, out_y, out_z).
        max_pts_each_voxel: upstream's slot count: at most max_pts_each_voxel - 1 points per voxel
            (the first in point order) are pooled.
        pool_method: "max" or "avg".

    Returns:
        pooled (R, out_x, out_y, out_z, C) in pts_feature's dtype (0 for empty voxels), and the cache
        for `roiaware_pool3d_backward` (voxel_count, voxel_points, argmax).
    """
    rois, pts, feats, b = _prepare(rois, pts, pts_feature, out_size, max_pts_each_voxel, pool_method)
    _roiaware_collect(b["voxel_count"], b["voxel_points"], rois, pts)
    if pool_method == "max":
        _roiaware_max(b["pooled"], b["argmax"], b["voxel_count"], b["voxel_points"], feats)
    else:
        _roiaware_avg(b["pooled"], b["voxel_count"], b["voxel_points"], b["voxel_count"].astype(feats.dtype), feats)
    return b["pooled"], _cache(b, pool_method, pts.shape[0], feats.shape[1], feats.dtype)


def _roiaware_pool3d_naive(rois, pts, pts_feature, out_size=6, max_pts_each_voxel=64, pool_method="max"):
    """roiaware_pool3d through the voxel-major naive kernel (for the tests' comparison)."""
    rois, pts, feats, b = _prepare(rois, pts, pts_feature, out_size, max_pts_each_voxel, pool_method)
    count_f = np.zeros(b["voxel_count"].shape, dtype=feats.dtype)
    _roiaware_pool3d_forward_naive(b["pooled"], b["argmax"], b["voxel_count"], b["voxel_points"], count_f, rois,
                                   pts, feats, pool_method == "max")
    return b["pooled"], _cache(b, pool_method, pts.shape[0], feats.shape[1], feats.dtype)


def roiaware_pool3d_backward(dout: np.ndarray, cache: RoIAwarePool3dCache) -> np.ndarray:
    """dpts_feature (N, C) for the upstream gradient dout (R, out_x, out_y, out_z, C)."""
    shape = cache.voxel_count.shape + (cache.n_channels,)
    dout = np.ascontiguousarray(check_float("dout", dout, shape=shape, dtype=cache.dtype))
    dfeats = np.zeros((cache.n_points, cache.n_channels), dtype=cache.dtype)
    if cache.pool_method == "max":
        _roiaware_max_backward(dfeats, dout, cache.argmax)
    else:
        dt = cache.dtype.type
        # upstream: cur_grad = 1 / fmaxf(float(total_pts), 1.0), rounded to the feature dtype
        inv = (dt(1) / np.maximum(cache.voxel_count, 1).astype(cache.dtype)).astype(cache.dtype)
        _roiaware_avg_backward(dfeats, dout, cache.voxel_count, cache.voxel_points, inv)
    return dfeats


__all__ = ["MARGIN", "POOL_METHODS", "RoIAwarePool3dCache", "points_in_boxes_first", "roiaware_pool3d",
           "roiaware_pool3d_backward"]
