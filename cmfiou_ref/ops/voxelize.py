"""Voxelization (hard and dynamic, batched) and the mean voxel feature encoder (MeanVFE).

Mirrors spconv 2.x's CPU point-to-voxel generator (`spconv.utils.Point2VoxelCPU3d`,
`spconv.pytorch.utils.PointToVoxel` on CPU), which OpenPCDet's data processor
(transform_points_to_voxels) uses, and OpenPCDet's `MeanVFE` (with CMF-IoU's `MODEL: 'max'`,
upstream_spec.md §1.1).

Math (per point i with coordinates p = (x, y, z), all in float32, as spconv computes it):
    idx_d = floor((p_d - range_min_d) / voxel_size_d)     d in (x, y, z), float32 subtract and divide
    kept  iff  0 <= idx_d < grid_size_xyz[d] for every d
    grid_size_xyz[d] = round((range_max_d - range_min_d) / voxel_size_d)   (float32, std::round:
                       halves away from zero; spconv calc_point2voxel_meta_data)
The index is computed from the float32 value of each coordinate and of the range / voxel size,
also when `points` is float64: upstream always feeds float32 points (the KITTI loaders cast), so a
float64 cloud voxelizes exactly as its float32 cast does upstream. (spconv itself, given a float64
tensor, would compute the quotient in double; we deliberately do not.) The voxel CONTENTS keep the
input dtype (float64 points give float64 voxels holding the original values).

Boundary rule (a consequence of the formula, tested): a point exactly at range_min is kept (index
0); a point exactly at range_max is dropped whenever the float32 quotient (max - min) / size rounds
to grid_size or above, which holds for the KITTI config [0, -40, -3, 70.4, 40, 1] / 0.05 on every
axis; when the quotient rounds below grid_size (possible for sizes that do not divide the range
exactly in float32), such a point lands in the last cell. Only the formula is the rule.
OpenPCDet computes its own grid_size as np.round((max - min) / voxel_size) with float32 range and
float64 voxel size (half to even); for every ordinary config this equals spconv's, and spconv's is
the one that drops points, so it is ours.

Shapes: points (N, C) float32/float64, C >= 3, columns (x, y, z, features...) in the LiDAR frame;
batch_idx (N,) optional non-negative integers (default: every point in batch 0; this is the
OpenPCDet `points[:, 0]` batch column passed separately, so `points` never carries it);
voxels (V, P, C) of the points' dtype, zero padded; voxel_coords (V, 4) int32 [batch, z, y, x];
voxel_num_points (V,) int32 in [1, P]; point_voxel_idx (N,) int64.

Order and overflow rule (hard voxelization):
    - Batches are voxelized one after the other in increasing batch index, each exactly as spconv
      voxelizes one frame: voxels in first-seen point order (point order = the input row order
      within the batch), so V is ordered by (batch, first point). Each batch has its own
      `max_voxels` budget (upstream voxelizes each frame separately, then collates).
    - A voxel holds its first `max_points_per_voxel` points in point order; later points of a full
      voxel are dropped.
    - Once a batch has `max_voxels` voxels, points of any NEW voxel are dropped, while points of the
      existing voxels keep filling them.
    - point_voxel_idx[i] is the voxel row of point i (spconv's pc_voxel_id), -1 when the point is
      out of range or its voxel came past max_voxels; a point dropped from a full voxel still
      carries that voxel's row.
Dynamic voxelization (`dynamic_voxelize`): the same rule with no limits: every in-range point
gets its voxel's row (first-seen order per batch), -1 only for out-of-range points.

MeanVFE: features[v, c] = sum_{p < n_v} voxels[v, p, c] / max(n_v, 1)  (n_v = voxel_num_points[v]);
with last_channel_max=True the last channel is instead max_{p < n_v} voxels[v, p, C-1] (0 when
n_v = 0). Upstream takes sum and max over all P slots; the zero padding makes the sums equal, and
the maxima equal whenever the last channel is >= 0 or the voxel is full (the raw-point tag is 2):
we read only the n_v valid slots. Backward: d voxels[v, p, c] = dfeatures[v, c] / max(n_v, 1) for
p < n_v (padding slots get 0); the max routes dfeatures[v, C-1] to the FIRST arg-max slot (the
lowest p among ties).

Edge rules:
    - Voxelization is not differentiable (an index assignment, piecewise constant in the points);
      only mean_vfe has a backward.
    - N = 0 gives V = 0 (voxels (0, P, C)). NaN / inf in points: ValueError naming `points`.
    - Bad range (max <= min), voxel size <= 0, a grid axis of size 0, max_points_per_voxel < 1,
      max_voxels < 0: ValueError naming the argument. A grid axis >= 2**31 (spconv's int32), or
      a grid (times the number of batches) of >= 2**62 voxels, which would overflow the int64
      voxel key: ValueError naming `voxel_size` (`batch_idx` when only the batches overflow it).
    - Determinism: the assignment is one serial pass in point order (an open-addressing hash of the
      linear voxel key, so memory is O(N), not O(grid)); results never depend on the thread count.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .._jit import njit
from ..checks import InputError, check_float, check_index, check_scalar
from ..conventions import COORD_DTYPE, INDEX_DTYPE

_HASH_MULT = 0x9E3779B1  # odd multiplier (Knuth); the table is a power of two, probed linearly


# ------------------------------------------------------------------------------------------------
# kernels


@njit
def _voxelize_forward(point_voxel, point_slot, voxel_coords, voxel_num_points, hash_keys, hash_vals,
                  xyz32, batch, order, range_min, voxel_size, grid, max_points, max_voxels):
    # point_voxel: (N,) int64 out, point_slot: (N,) int64 out, voxel_coords: (N, 4) int32 out (first V rows),
    # voxel_num_points: (N,) int32 zeroed, hash_keys: (H,) int64 filled with -1, hash_vals: (H,) int64,
    # xyz32: (N, 3) float32, batch: (N,) int64, order: (N,) int64 (batch-stable processing order),
    # range_min: (3,) float32, voxel_size: (3,) float32, grid: (3,) int64 [x, y, z]
    mask = hash_keys.shape[0] - 1
    gx, gy, gz = grid[0], grid[1], grid[2]
    n_vox = 0
    cur_batch = -1
    n_in_batch = 0
    for t in range(order.shape[0]):
        i = order[t]
        b = batch[i]
        if b != cur_batch:
            cur_batch = b
            n_in_batch = 0
        # float32 arithmetic throughout, as spconv: c = floor((p - range_min) / vsize)
        qx = (xyz32[i, 0] - range_min[0]) / voxel_size[0]
        qy = (xyz32[i, 1] - range_min[1]) / voxel_size[1]
        qz = (xyz32[i, 2] - range_min[2]) / voxel_size[2]
        # floor(q) < 0 <=> q < 0 and floor(q) >= g <=> q >= g (g an integer): compare before the
        # integer conversion, so huge coordinates never overflow it
        if qx < 0 or qx >= gx or qy < 0 or qy >= gy or qz < 0 or qz >= gz:
            point_voxel[i] = -1
            point_slot[i] = -1
            continue
        cx = np.int64(math.floor(qx))
        cy = np.int64(math.floor(qy))
        cz = np.int64(math.floor(qz))
        key = ((b * gz + cz) * gy + cy) * gx + cx
        # fold the key to 31 bits, so the product stays below 2**63 (no int64 overflow)
        h = (((key ^ (key >> 29)) & 0x7FFFFFFF) * _HASH_MULT) & mask
        vid = -1
        while hash_keys[h] != -1:
            if hash_keys[h] == key:
                vid = hash_vals[h]
                break
            h = (h + 1) & mask
        if vid == -1:
            if n_in_batch >= max_voxels:
                point_voxel[i] = -1
                point_slot[i] = -1
                continue
            vid = n_vox
            n_vox += 1
            n_in_batch += 1
            hash_keys[h] = key
            hash_vals[h] = vid
            voxel_coords[vid, 0] = b
            voxel_coords[vid, 1] = cz
            voxel_coords[vid, 2] = cy
            voxel_coords[vid, 3] = cx
        point_voxel[i] = vid
        n = voxel_num_points[vid]
        if n < max_points:
            point_slot[i] = n
            voxel_num_points[vid] = n + 1
        else:
            point_slot[i] = -1
    return n_vox


@njit
def _voxelize_fill(voxels, points, point_voxel, point_slot):
    # voxels: (V, P, C) zeroed by the caller, points: (N, C), point_voxel / point_slot: (N,) int64
    C = points.shape[1]
    for i in range(points.shape[0]):
        s = point_slot[i]
        if s >= 0:
            v = point_voxel[i]
            for c in range(C):
                voxels[v, s, c] = points[i, c]


@njit
def _mean_vfe_forward(features, argmax, voxels, voxel_num_points, last_channel_max):
    # features: (V, C) out, argmax: (V,) int64 out (-1 when unused), voxels: (V, P, C),
    # voxel_num_points: (V,) int64 in [0, P]
    V, P, C = voxels.shape
    zero = voxels.dtype.type(0)
    for v in range(V):
        n = voxel_num_points[v]
        denom = voxels.dtype.type(max(n, 1))
        for c in range(C):
            s = zero
            for p in range(n):
                s += voxels[v, p, c]
            features[v, c] = s / denom
        argmax[v] = -1
        if last_channel_max and C > 0:
            best = zero
            if n > 0:
                best = voxels[v, 0, C - 1]
                argmax[v] = 0
                for p in range(1, n):
                    if voxels[v, p, C - 1] > best:  # strict: ties keep the lowest slot
                        best = voxels[v, p, C - 1]
                        argmax[v] = p
            features[v, C - 1] = best


@njit
def _mean_vfe_backward(dvoxels, dfeatures, voxel_num_points, argmax, last_channel_max):
    # dvoxels: (V, P, C) zeroed by the caller, dfeatures: (V, C), voxel_num_points: (V,) int64,
    # argmax: (V,) int64
    V, P, C = dvoxels.shape
    n_mean = C - 1 if last_channel_max else C
    for v in range(V):
        n = voxel_num_points[v]
        denom = dvoxels.dtype.type(max(n, 1))
        for c in range(n_mean):
            for p in range(n):
                # forward: features[v, c] = (sum_p voxels[v, p, c]) / max(n, 1)
                dvoxels[v, p, c] += dfeatures[v, c] / denom
        if last_channel_max and C > 0 and argmax[v] >= 0:
            # forward: features[v, C - 1] = voxels[v, argmax[v], C - 1]
            dvoxels[v, argmax[v], C - 1] += dfeatures[v, C - 1]


# ------------------------------------------------------------------------------------------------
# parameters


def _std_round(x: float) -> int:
    """C++ std::round for x >= 0 (halves away from zero); exact for float32 values."""
    return int(math.floor(x + 0.5))


def voxel_params(point_cloud_range, voxel_size):
    """The float32 range minimum, voxel size and the int64 grid_size_xyz, as spconv computes them.

    Args:
        point_cloud_range: 6 numbers [x_min, y_min, z_min, x_max, y_max, z_max] (metres).
        voxel_size: 3 numbers [dx, dy, dz] (metres).

    Returns:
        (range_min (3,) float32, voxel_size (3,) float32, grid_size_xyz (3,) int64).
    """
    r = np.asarray(point_cloud_range, dtype=np.float64).reshape(-1)
    vs = np.asarray(voxel_size, dtype=np.float64).reshape(-1)
    if r.shape != (6,) or not np.isfinite(r).all():
        raise InputError(f"point_cloud_range: expected 6 finite numbers, got {point_cloud_range!r}")
    if vs.shape != (3,) or not np.isfinite(vs).all() or not (vs > 0).all():
        raise InputError(f"voxel_size: expected 3 finite positive numbers, got {voxel_size!r}")
    r32 = r.astype(np.float32)
    vs32 = vs.astype(np.float32)
    if not (r32[3:] > r32[:3]).all():
        raise InputError(f"point_cloud_range: expected max > min on every axis, got {point_cloud_range!r}")
    # float32 subtract and divide, then std::round (spconv Point2VoxelCommon::calc_meta_data)
    quot = (r32[3:] - r32[:3]) / vs32
    grid_int = [_std_round(float(q)) for q in quot]
    if max(grid_int) >= 2 ** 31:  # spconv keeps grid sizes in int32; also keeps np.int64 from overflowing
        raise InputError(f"voxel_size: gives a grid {tuple(grid_int)} with an axis >= 2**31 for range "
                         f"{point_cloud_range!r}")
    grid = np.array(grid_int, dtype=np.int64)
    if (grid < 1).any():
        raise InputError(f"voxel_size: gives an empty grid {tuple(int(g) for g in grid)} for range {point_cloud_range!r}")
    return r32[:3].copy(), vs32, grid


def grid_size_xyz(point_cloud_range, voxel_size) -> np.ndarray:
    """(3,) int64 grid size in x, y, z order: round((max - min) / size) in float32 (see voxel_params)."""
    return voxel_params(point_cloud_range, voxel_size)[2]


def _hash_size(n: int) -> int:
    h = 16
    while h < 2 * n:
        h *= 2
    return h


def _assign(points, point_cloud_range, voxel_size, batch_idx, max_points, max_voxels):
    points = check_float("points", points, shape=(None, None))
    if points.shape[1] < 3:
        raise InputError(f"points: expected shape (N, C) with C >= 3, got {tuple(points.shape)}")
    n = points.shape[0]
    range_min, vs, grid = voxel_params(point_cloud_range, voxel_size)
    if batch_idx is None:
        batch = np.zeros(n, dtype=np.int64)
        order = np.arange(n, dtype=np.int64)
    else:
        batch = check_index("batch_idx", batch_idx, shape=(n,), low=0)
        if n and np.any(np.diff(batch) < 0):
            order = np.argsort(batch, kind="stable").astype(np.int64)
        else:
            order = np.arange(n, dtype=np.int64)
    n_batches = int(batch.max()) + 1 if n else 1
    # Python integers: np.prod of three int64 axes can wrap silently and let colliding keys through
    n_cells = math.prod(int(g) for g in grid)
    if n_cells >= 2 ** 62:
        raise InputError(f"voxel_size: a grid {tuple(int(g) for g in grid)} of {n_cells} voxels overflows "
                         f"int64 voxel keys")
    if n_batches * n_cells >= 2 ** 62:
        raise InputError(f"batch_idx: {n_batches} batches of a grid {tuple(int(g) for g in grid)} overflow int64 voxel keys")
    points = np.ascontiguousarray(points)
    xyz32 = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    h = _hash_size(n)
    point_voxel = np.empty(n, dtype=INDEX_DTYPE)
    point_slot = np.empty(n, dtype=INDEX_DTYPE)
    coords = np.empty((n, 4), dtype=COORD_DTYPE)
    counts = np.zeros(n, dtype=np.int32)
    v = _voxelize_forward(point_voxel, point_slot, coords, counts, np.full(h, -1, dtype=np.int64),
                      np.empty(h, dtype=np.int64), xyz32, batch, order, range_min, vs, grid,
                      int(max_points), int(max_voxels))
    return points, point_voxel, point_slot, coords[:v].copy(), counts[:v].copy()


# ------------------------------------------------------------------------------------------------
# public API


def voxelize(points: np.ndarray, point_cloud_range, voxel_size, max_points_per_voxel: int,
             max_voxels: int, batch_idx=None, return_point_voxel_idx: bool = False):
    """Hard voxelization (spconv 2.x Point2VoxelCPU3d semantics; rules in the module docstring).

    Not differentiable.

    Args:
        points: (N, C) float32/float64, columns x, y, z, then features; LiDAR frame, metres.
        point_cloud_range: [x_min, y_min, z_min, x_max, y_max, z_max].
        voxel_size: [dx, dy, dz].
        max_points_per_voxel: P >= 1.
        max_voxels: voxel budget per batch element, >= 0.
        batch_idx: optional (N,) non-negative integer batch index per point (default all 0).
        return_point_voxel_idx: also return point_voxel_idx (N,) int64.

    Returns:
        voxels (V, P, C) points' dtype (zero padded), voxel_coords (V, 4) int32 [batch, z, y, x],
        voxel_num_points (V,) int32 [, point_voxel_idx (N,) int64].
    """
    P = check_scalar("max_points_per_voxel", max_points_per_voxel, low=1, integer=True)
    max_voxels = check_scalar("max_voxels", max_voxels, low=0, integer=True)
    points, point_voxel, point_slot, coords, counts = _assign(points, point_cloud_range, voxel_size,
                                                              batch_idx, P, max_voxels)
    voxels = np.zeros((coords.shape[0], P, points.shape[1]), dtype=points.dtype)
    _voxelize_fill(voxels, points, point_voxel, point_slot)
    if return_point_voxel_idx:
        return voxels, coords, counts, point_voxel
    return voxels, coords, counts


def dynamic_voxelize(points: np.ndarray, point_cloud_range, voxel_size, batch_idx=None):
    """Dynamic voxelization: every in-range point -> its voxel (no max_points / max_voxels).

    Not differentiable. Same index formula, boundary rule and first-seen order as `voxelize`.

    Returns:
        point_voxel_idx (N,) int64 (-1 for out-of-range points), voxel_coords (V, 4) int32
        [batch, z, y, x], voxel_num_points (V,) int32 (all points of each voxel).
    """
    n = points.shape[0] if isinstance(points, np.ndarray) and points.ndim >= 1 else 0
    _, point_voxel, _, coords, counts = _assign(points, point_cloud_range, voxel_size, batch_idx,
                                                n + 1, n + 1)
    return point_voxel, coords, counts


def _voxelize_naive(points, point_cloud_range, voxel_size, max_points_per_voxel, max_voxels, batch_idx=None):
    """Reference twin of `voxelize(..., return_point_voxel_idx=True)`: numpy index maths and a
    dict, one point at a time. For tests on small inputs."""
    points = np.asarray(points)
    n, C = points.shape
    range_min, vs, grid = voxel_params(point_cloud_range, voxel_size)
    q = (points[:, :3].astype(np.float32) - range_min) / vs  # float32 numpy arithmetic
    batch = np.zeros(n, np.int64) if batch_idx is None else np.asarray(batch_idx, np.int64)
    point_voxel = np.full(n, -1, np.int64)
    table, coords, members = {}, [], []
    for b in sorted(set(batch.tolist())):
        n_b = 0
        for i in np.flatnonzero(batch == b):
            if (q[i] < 0).any() or (q[i] >= grid).any():
                continue
            c = np.floor(q[i]).astype(np.int64)
            key = (int(b), int(c[2]), int(c[1]), int(c[0]))
            if key not in table:
                if n_b >= max_voxels:
                    continue
                table[key] = len(coords)
                coords.append(key)
                members.append([])
                n_b += 1
            v = table[key]
            point_voxel[i] = v
            if len(members[v]) < max_points_per_voxel:
                members[v].append(i)
    voxels = np.zeros((len(coords), max_points_per_voxel, C), points.dtype)
    for v, rows in enumerate(members):
        voxels[v, :len(rows)] = points[rows]
    return (voxels, np.array(coords, np.int32).reshape(-1, 4),
            np.array([len(m) for m in members], np.int32), point_voxel)


class MeanVFECache(NamedTuple):
    voxel_num_points: np.ndarray  # (V,) int64
    argmax: np.ndarray  # (V,) int64, the slot of the last-channel max (-1: none / not used)
    shape: tuple  # (V, P, C)
    dtype: np.dtype
    last_channel_max: bool


def mean_vfe(voxels: np.ndarray, voxel_num_points: np.ndarray, last_channel_max: bool = False):
    """Mean of the valid points of every voxel (OpenPCDet MeanVFE; MODEL 'max' = last_channel_max).

    Args:
        voxels: (V, P, C) float32/float64.
        voxel_num_points: (V,) integers in [0, P].
        last_channel_max: take the per-voxel max of the last channel instead of its mean.

    Returns:
        features (V, C) of the voxels' dtype, and the cache for `mean_vfe_backward`.
    """
    voxels = check_float("voxels", voxels, shape=(None, None, None))
    V, P, C = voxels.shape
    num = check_index("voxel_num_points", voxel_num_points, shape=(V,), low=0, high=P + 1)
    if not isinstance(last_channel_max, (bool, np.bool_)):
        raise InputError(f"last_channel_max: expected a bool, got {last_channel_max!r}")
    voxels = np.ascontiguousarray(voxels)
    features = np.empty((V, C), dtype=voxels.dtype)
    argmax = np.empty(V, dtype=INDEX_DTYPE)
    _mean_vfe_forward(features, argmax, voxels, num, bool(last_channel_max))
    return features, MeanVFECache(num, argmax, (V, P, C), voxels.dtype, bool(last_channel_max))


def mean_vfe_backward(dfeatures: np.ndarray, cache: MeanVFECache) -> np.ndarray:
    """dvoxels (V, P, C) for the upstream gradient dfeatures (V, C)."""
    V, P, C = cache.shape
    dfeatures = check_float("dfeatures", dfeatures, shape=(V, C), dtype=cache.dtype)
    dvoxels = np.zeros(cache.shape, dtype=cache.dtype)
    _mean_vfe_backward(dvoxels, np.ascontiguousarray(dfeatures), cache.voxel_num_points, cache.argmax,
                       cache.last_channel_max)
    return dvoxels
