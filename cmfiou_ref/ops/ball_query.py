"""Ball query: the first `nsample` points strictly inside a ball around each centre (PointNet++).

Math, for each centre c_m and the points p_0..p_{N-1} in index order:
    hits_m = [k : |p_k - c_m|^2 < r^2]                         (strict: a point ON the sphere is out)
    count[m] = min(len(hits_m), nsample)
    idx[m, s] = hits_m[s] for s < count[m], then hits_m[0] for the remaining slots (first-hit padding)
Squared distances are (x_c - x_k)^2 + (y_c - y_k)^2 + (z_c - z_k)^2 summed in that order in the dtype
of `xyz`; r^2 is radius * radius computed in that dtype too (float32 inputs: float32(radius)^2, as the
CUDA kernel's `float radius2 = radius * radius`).

Mirrors pointnet2 `ball_query` (OpenPCDet pcdet/ops/pointnet2/pointnet2_batch ball_query_gpu.cu and
pointnet2_stack for the batched form `ball_query_stack`), in this project's row layout.

Shapes: xyz (N, 3), new_xyz (M, 3) float32/float64 (same dtype); idx (M, nsample) int64 row indices
into xyz; count (M,) int64 (the number of distinct hits kept, 0..nsample).
Stacked form: xyz_batch_cnt (B,), new_xyz_batch_cnt (B,) integer counts; the centres of batch b
search only the points of batch b; idx are GLOBAL rows of xyz.

Edge rules:
    - Not differentiable: idx/count are piecewise constant in the coordinates; no backward.
    - Empty ball (count 0): the idx row is all 0, as the pointnet2_batch kernel leaves it (its idx
      buffer is zero-initialised); the stack kernel marks it -1 and its Python wrapper resets it
      to 0 behind an `empty_ball_mask`. Row 0 is then a real point that is NOT in the ball (or,
      with N = 0, no point at all): mask empty balls with count == 0 (set_abstraction zeroes them).
    - N = 0: every ball is empty. M = 0 or nsample = 0: empty outputs (nsample = 0 gives count 0).
    - radius <= 0: every ball is empty (no d^2 < r^2 with d^2 >= 0); negative radius is rejected.
    - NaN / inf in xyz or new_xyz, or a non-finite radius: ValueError naming the argument.
    - Each centre is independent; the parallel loop over centres writes disjoint rows, so the result
      is the same for any thread count.
"""

from __future__ import annotations

import numpy as np

from .._jit import njit, pjit, prange
from ..checks import InputError, check_array, check_float, check_scalar, same_float_dtype


@njit
def _ball_query_one(idx_row, xyz, cx, cy, cz, r2, start, end):
    # idx_row: (nsample,) int64, xyz: (N, 3); scans rows start:end; returns the hit count
    nsample = idx_row.shape[0]
    cnt = 0
    if nsample == 0:
        return 0
    for k in range(start, end):
        dx = cx - xyz[k, 0]
        dy = cy - xyz[k, 1]
        dz = cz - xyz[k, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < r2:
            if cnt == 0:
                for s in range(nsample):
                    idx_row[s] = k
            idx_row[cnt] = k
            cnt += 1
            if cnt >= nsample:
                break
    return cnt


@pjit
def _ball_query_forward(idx, count, xyz, new_xyz, r2, new_start, new_end, pts_start, pts_end):
    # idx: (M, nsample) int64 zeroed, count: (M,) int64, xyz: (N, 3), new_xyz: (M, 3),
    # r2: (1,) array of the dtype of xyz (r^2), new_start/new_end/pts_start/pts_end: (B,) int64 batch ranges
    B = new_start.shape[0]
    M = new_xyz.shape[0]
    for m in prange(M):  # each centre writes only its own row of idx and count
        b = 0
        while b < B - 1 and m >= new_end[b]:
            b += 1
        count[m] = _ball_query_one(idx[m], xyz, new_xyz[m, 0], new_xyz[m, 1], new_xyz[m, 2], r2[0],
                                   pts_start[b], pts_end[b])


def _check_points(xyz, new_xyz):
    xyz = check_float("xyz", xyz, shape=(None, 3))
    new_xyz = check_float("new_xyz", new_xyz, shape=(None, 3))
    same_float_dtype(xyz=xyz, new_xyz=new_xyz)
    return np.ascontiguousarray(xyz), np.ascontiguousarray(new_xyz)


def _r2(radius, dtype):
    radius = check_scalar("radius", radius, low=0.0)
    r = np.array([radius], dtype=dtype)
    return r * r


def _run(xyz, new_xyz, radius, nsample, pts_cnt, new_cnt):
    nsample = int(check_scalar("nsample", nsample, low=0, integer=True))
    r2 = _r2(radius, xyz.dtype)
    M = new_xyz.shape[0]
    idx = np.zeros((M, nsample), dtype=np.int64)
    count = np.zeros(M, dtype=np.int64)
    if M == 0:
        return idx, count
    pts_end = np.cumsum(pts_cnt)
    new_end = np.cumsum(new_cnt)
    _ball_query_forward(idx, count, xyz, new_xyz, r2, new_end - new_cnt, new_end, pts_end - pts_cnt, pts_end)
    return idx, count


def ball_query(xyz: np.ndarray, new_xyz: np.ndarray, radius: float, nsample: int):
    """The first `nsample` points of xyz strictly within `radius` of each centre, in index order.

    Args:
        xyz: (N, 3) float32 or float64 points.
        new_xyz: (M, 3) centres, same dtype.
        radius: ball radius (>= 0); a point at exactly `radius` is outside.
        nsample: slots per centre (>= 0).

    Returns:
        idx (M, nsample) int64 (first-hit padded; all 0 for an empty ball) and count (M,) int64
        (0 flags an empty ball: mask it). Not differentiable.
    """
    xyz, new_xyz = _check_points(xyz, new_xyz)
    one = np.array([xyz.shape[0]], dtype=np.int64)
    return _run(xyz, new_xyz, radius, nsample, one, np.array([new_xyz.shape[0]], dtype=np.int64))


def _check_counts(name, cnt, total, total_name):
    cnt = check_array(name, cnt, shape=(None,), kind="iu", allow_empty=False)
    cnt = np.ascontiguousarray(cnt, dtype=np.int64)
    if cnt.min() < 0:
        raise InputError(f"{name}: expected counts >= 0, got {cnt.min()}")
    if cnt.sum() != total:
        raise InputError(f"{name}: expected counts summing to {total_name} = {total}, got {cnt.sum()}")
    return cnt


def ball_query_stack(xyz: np.ndarray, xyz_batch_cnt: np.ndarray, new_xyz: np.ndarray,
                     new_xyz_batch_cnt: np.ndarray, radius: float, nsample: int):
    """Ball query of a stacked batch (pointnet2_stack layout): batch b's centres see batch b's points.

    Args:
        xyz: (N, 3) points of all batches, batch by batch.
        xyz_batch_cnt: (B,) integer point counts per batch, summing to N.
        new_xyz: (M, 3) centres of all batches, batch by batch, same dtype as xyz.
        new_xyz_batch_cnt: (B,) integer centre counts per batch, summing to M.
        radius, nsample: as `ball_query`.

    Returns:
        idx (M, nsample) int64 GLOBAL rows of xyz (all 0 for an empty ball) and count (M,) int64.
    """
    xyz, new_xyz = _check_points(xyz, new_xyz)
    pts_cnt = _check_counts("xyz_batch_cnt", xyz_batch_cnt, xyz.shape[0], "N")
    new_cnt = _check_counts("new_xyz_batch_cnt", new_xyz_batch_cnt, new_xyz.shape[0], "M")
    if pts_cnt.shape[0] != new_cnt.shape[0]:
        raise InputError(f"new_xyz_batch_cnt: expected shape ({pts_cnt.shape[0]},) like xyz_batch_cnt, "
                         f"got {new_cnt.shape}")
    return _run(xyz, new_xyz, radius, nsample, pts_cnt, new_cnt)
