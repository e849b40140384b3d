"""Voxel query (Voxel R-CNN) and the grouped ReLU max-pool of its neighbour voxels.

Two ops, the two halves of upstream's `NeighborVoxelSAModuleMSG` scale (models.roi_grid_pool composes
them with its MLPs):

1. `voxel_query` (not differentiable): for each query point q_m (a RoI grid point) with its voxel cell
   (b, qz, qy, qx) at the source level, scan the neighbour cells

        for dz in -rz..rz:  for dy in -ry..ry:  for dx in -rx..rx:      (this order: z slowest, x fastest)
            cell = (b, qz + dz, qy + dy, qx + dx)
            skip it if it lies outside the grid [0, Z) x [0, Y) x [0, X) or holds no active voxel v
            accept v if d2 <= r^2,  d2 = (x_v - x_q)^2 + (y_v - y_q)^2 + (z_v - z_q)^2
                                    (summed in that order in the dtype of the xyz; r^2 = radius * radius
                                     in that dtype, as the CUDA kernel's `float radius2 = radius * radius`)

   keep the first `nsample` accepted voxels in scan order; the remaining slots repeat the FIRST hit; a
   query without hits is an empty ball. Note the inclusive test (d2 <= r^2, a voxel ON the sphere is in),
   unlike `ops.ball_query` (strict).
   Mirrors pcdet/ops/pointnet2/pointnet2_stack voxel_query_utils.VoxelQuery + src/voxel_query_gpu.cu.
   `query_range` is one QUERY_RANGES entry in upstream's order: `z_range, y_range, x_range = max_range`
   (released configs use cubes, [2, 2, 2] / [4, 4, 4], so the order only matters for other configs).

2. `grouped_relu_max_pool` (differentiable in `features` and `pos`):

        g[m, s, c]  = features[idx[m, s], c]        (0 for an empty ball: grouped_features[empty] = 0)
        h[m, s, c]  = relu(g[m, s, c] + pos[m, s, c])
        out[m, c]   = max over s of h[m, s, c]
        dfeatures[idx[m, s*], c] += dout[m, c],  dpos[m, s*, c] += dout[m, c]   where out[m, c] > 0,
        s* = arg-max (the LOWEST s among equal maxima)

   i.e. upstream's `grouped_features + position_features`, ReLU, `F.max_pool2d` over nsample, fused in
   one numba pass (no (M, S, C) temporary for the grouped features).

Shape letters: V active voxels (sites), M queries, S = nsample, C channels; Z, Y, X the source level's
spatial shape (the sparse tensor's, in the indices' order z, y, x).

Inputs of `voxel_query`: voxel_indices (V, 4) integer [b, z, y, x] (a sparse tensor's indices: unique, in
the grid); voxel_xyz (V, 3) float32/float64 the voxel centres (x, y, z) used for the distance test;
query_coords (M, 4) integer [b, z, y, x] (upstream's head builds [b, x, y, z] and the pool module swaps
to [b, z, y, x] before the kernel; we take the kernel's order, the order of voxel_indices); query_xyz
(M, 3) the query points, same dtype as voxel_xyz.
Outputs: idx (M, nsample) int64 GLOBAL rows of voxel_indices (upstream returns batch-local rows and adds
the batch offset back when grouping: the same voxels), empty (M,) bool (upstream's empty_ball_mask).

Lookup: the active sites are sorted by the linear key ((b Z + z) Y + y) X + x. For one (dz, dy) the
cells dx = -rx..rx are one contiguous key range, so each query does (2 rz + 1)(2 ry + 1) binary searches
and walks only the active voxels of each row, in increasing x: exactly the scan order above, without a
dense (B, Z, Y, X) grid (upstream's voxel2point_indices tensor). `_voxel_query_naive` is the plain
dense-neighbourhood loop over a dict of sites; the tests compare the two.

Worked example (batch 0, spatial shape (Z, Y, X) = (1, 1, 4), voxel size 1: sites x = 0, 1, 3 with centres
(0.5, 0.5, 0.5), (1.5, 0.5, 0.5), (3.5, 0.5, 0.5); query (1.2, 0.5, 0.5) in cell [0, 0, 0, 1]):
    query_range (0, 0, 1), radius 1.0, nsample 3: cells x = 0 (d2 0.49, hit), 1 (d2 0.09, hit), 2 (no
        voxel) -> idx [0, 1, 0] (third slot: the first hit), empty False.
    query_range (0, 0, 2), radius 2.5: x = -1 (outside), 0, 1, 2 (no voxel), 3 (d2 5.29 <= 6.25) -> [0, 1, 2].
    query_range (0, 0, 1), radius 0.2: no hit -> idx [0, 0, 0], empty True.

Edge rules:
    - voxel_query: not differentiable (indices are piecewise constant in the coordinates).
    - Empty ball: the idx row is all 0 (row 0 of the tensor, or nothing at all when V = 0) and empty is
      True; consumers must mask it (grouped_relu_max_pool never reads features for it).
    - A query cell outside the grid is allowed (its in-grid neighbours are still scanned); a query batch
      index must lie in [0, batch_size) (upstream would read out of bounds); batches never mix (the key
      contains b).
    - V = 0: every ball is empty. M = 0: empty outputs. nsample must be >= 1, radius >= 0, ranges >= 0.
    - Duplicate or out-of-grid voxel sites, non-finite coordinates: ValueError naming the argument.
    - nsample larger than the hits: the slots after the hits repeat the first hit.
    - grouped_relu_max_pool: ties of the max go to the lowest s (the padding slots repeat their ball's
      first hit, so they tie with it and never win; torch's max_pool2d also keeps the first maximum);
      the ReLU derivative at exactly 0 is 0, so a channel whose max is 0 sends no gradient. An empty
      ball's h is relu(pos): its gradient reaches pos only.
    - Determinism: the query's parallel loop (from 2048 queries on; serial below, where waking the
      thread pool costs more than the work) writes disjoint rows; the pooling kernels are serial (the
      backward scatter-add runs in (m, c) order), so results are the same for any NUMBA_NUM_THREADS.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._jit import njit, pjit, prange
from ..checks import InputError, check_array, check_float, check_index, check_scalar, same_float_dtype
from .dense import max_pool, max_pool_backward, relu, relu_backward
from .group import group_points, group_points_backward
from .rulebook import check_sites


# ---------------------------------------------------------------------------------------------------
# voxel query


@njit
def _lower_bound(keys, value):
    # keys: (V,) int64 sorted ascending; the first position p with keys[p] >= value (V if none)
    lo = 0
    hi = keys.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if keys[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit
def _voxel_query_one(idx, empty, m, keys, order, voxel_xyz, query_coords, query_xyz, shape, ranges, r2):
    # fills idx[m] (nsample,) and empty[m] for query m; arrays as in _voxel_query_forward
    S = idx.shape[1]
    V = keys.shape[0]
    Z, Y, X = shape[0], shape[1], shape[2]
    rz, ry, rx = ranges[0], ranges[1], ranges[2]
    b = query_coords[m, 0]
    qz, qy, qx = query_coords[m, 1], query_coords[m, 2], query_coords[m, 3]
    cx, cy, cz = query_xyz[m, 0], query_xyz[m, 1], query_xyz[m, 2]
    x_lo = max(qx - rx, 0)
    x_hi = min(qx + rx, X - 1)
    cnt = 0
    if x_lo <= x_hi:
        for z in range(qz - rz, qz + rz + 1):
            if z < 0 or z >= Z or cnt >= S:
                continue
            for y in range(qy - ry, qy + ry + 1):
                if y < 0 or y >= Y or cnt >= S:
                    continue
                row = ((b * Z + z) * Y + y) * X  # key of cell (b, z, y, 0)
                last = row + x_hi
                p = _lower_bound(keys, row + x_lo)
                while p < V and keys[p] <= last and cnt < S:  # the row's active voxels, x ascending
                    v = order[p]
                    dx = voxel_xyz[v, 0] - cx
                    dy = voxel_xyz[v, 1] - cy
                    dz = voxel_xyz[v, 2] - cz
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 <= r2[0]:
                        if cnt == 0:  # pad every slot with the first hit
                            for s in range(S):
                                idx[m, s] = v
                        idx[m, cnt] = v
                        cnt += 1
                    p += 1
    empty[m] = cnt == 0


@pjit
def _voxel_query_forward(idx, empty, keys, order, voxel_xyz, query_coords, query_xyz, shape, ranges, r2):
    # idx: (M, S) int64 zeroed, empty: (M,) bool, keys: (V,) int64 sorted site keys, order: (V,) int64
    # rows of voxel_xyz in key order, voxel_xyz: (V, 3), query_coords: (M, 4) int64 [b, z, y, x],
    # query_xyz: (M, 3), shape: (3,) int64 (Z, Y, X), ranges: (3,) int64 (rz, ry, rx), r2: (1,) radius^2
    for m in prange(idx.shape[0]):  # each query writes only its own row of idx and empty
        _voxel_query_one(idx, empty, m, keys, order, voxel_xyz, query_coords, query_xyz, shape, ranges, r2)


@njit
def _voxel_query_forward_serial(idx, empty, keys, order, voxel_xyz, query_coords, query_xyz, shape, ranges, r2):
    # as _voxel_query_forward, one thread: for small M, where waking the thread pool costs more than the work
    for m in range(idx.shape[0]):
        _voxel_query_one(idx, empty, m, keys, order, voxel_xyz, query_coords, query_xyz, shape, ranges, r2)


_PARALLEL_MIN_QUERIES = 2048


def _site_keys(voxel_indices, shape):
    Z, Y, X = shape
    b, z, y, x = (voxel_indices[:, a] for a in range(4))
    return ((b * Z + z) * Y + y) * X + x


def _check_query_inputs(voxel_indices, voxel_xyz, spatial_shape, batch_size, query_coords, query_xyz,
                        query_range, radius, nsample):
    if np.ndim(spatial_shape) != 1 or len(spatial_shape) != 3:
        raise InputError(f"spatial_shape: expected 3 ints (Z, Y, X), got {spatial_shape!r}")
    sites, shape, batch_size, _ = check_sites(voxel_indices, spatial_shape, batch_size, name="voxel_indices")
    voxel_xyz = check_float("voxel_xyz", voxel_xyz, shape=(sites.shape[0], 3))
    query_xyz = check_float("query_xyz", query_xyz, shape=(None, 3))
    dtype = same_float_dtype(voxel_xyz=voxel_xyz, query_xyz=query_xyz)
    qc = check_array("query_coords", query_coords, shape=(query_xyz.shape[0], 4), kind="iu")
    qc = np.ascontiguousarray(qc, dtype=np.int64)
    check_index("query_coords[:, 0] (batch)", qc[:, 0], low=0, high=batch_size)
    if qc.size and np.abs(qc[:, 1:]).max() > 2 ** 31 - 1:
        raise InputError(f"query_coords: expected |cell coordinates| < 2**31, got {np.abs(qc[:, 1:]).max()}")
    if isinstance(query_range, (str, bytes)) or np.ndim(query_range) != 1 or len(query_range) != 3:
        raise InputError(f"query_range: expected 3 ints (z_range, y_range, x_range), got {query_range!r}")
    ranges = np.array([check_scalar("query_range", r, low=0, high=2 ** 20, integer=True) for r in query_range],
                      np.int64)
    radius = check_scalar("radius", radius, low=0.0)
    nsample = int(check_scalar("nsample", nsample, low=1, integer=True))
    r = np.array([radius], dtype=dtype)
    return (sites, np.ascontiguousarray(voxel_xyz), shape, batch_size, qc, np.ascontiguousarray(query_xyz),
            ranges, r * r, nsample)


def voxel_query(voxel_indices: np.ndarray, voxel_xyz: np.ndarray, spatial_shape, batch_size: int,
                query_coords: np.ndarray, query_xyz: np.ndarray, query_range, radius: float, nsample: int):
    """The first `nsample` active voxels around each query, scanned dz, dy, dx (module docstring).

    Args:
        voxel_indices: (V, 4) integer [b, z, y, x] active sites (unique, inside the grid).
        voxel_xyz: (V, 3) float32/float64 voxel centres (x, y, z), e.g. `voxel_centers` of roi_grid_pool.
        spatial_shape: (Z, Y, X) of the sites' grid.
        batch_size: B; sites and queries have batch index in [0, B).
        query_coords: (M, 4) integer [b, z, y, x] cell of each query at this level (may be outside the grid).
        query_xyz: (M, 3) query points (x, y, z), voxel_xyz's dtype.
        query_range: (rz, ry, rx) cells scanned either side, upstream's QUERY_RANGES order (z, y, x).
        radius: accept d^2 <= radius^2 (inclusive).
        nsample: slots per query (>= 1).

    Returns:
        idx (M, nsample) int64 global rows of voxel_indices (first-hit padded, all 0 for an empty ball)
        and empty (M,) bool. Not differentiable.
    """
    sites, vxyz, shape, _, qc, qxyz, ranges, r2, nsample = _check_query_inputs(
        voxel_indices, voxel_xyz, spatial_shape, batch_size, query_coords, query_xyz, query_range, radius, nsample)
    M = qxyz.shape[0]
    idx = np.zeros((M, nsample), dtype=np.int64)
    empty = np.ones(M, dtype=bool)
    if M == 0 or sites.shape[0] == 0:
        return idx, empty
    keys = _site_keys(sites, shape)
    order = np.argsort(keys, kind="stable").astype(np.int64)
    kernel = _voxel_query_forward if M >= _PARALLEL_MIN_QUERIES else _voxel_query_forward_serial
    kernel(idx, empty, np.ascontiguousarray(keys[order]), order, vxyz, qc, qxyz, np.asarray(shape, np.int64), ranges,
           r2)
    return idx, empty


def _voxel_query_naive(voxel_indices, voxel_xyz, spatial_shape, batch_size, query_coords, query_xyz,
                       query_range, radius, nsample):
    """The test twin of `voxel_query`: plain Python loops over the dense neighbourhood of each query and
    a dict of the active sites (slow; same inputs, same outputs)."""
    sites, vxyz, (Z, Y, X), _, qc, qxyz, (rz, ry, rx), r2, nsample = _check_query_inputs(
        voxel_indices, voxel_xyz, spatial_shape, batch_size, query_coords, query_xyz, query_range, radius, nsample)
    table = {tuple(s): v for v, s in enumerate(sites.tolist())}
    r2 = r2[0]
    M = qxyz.shape[0]
    idx = np.zeros((M, nsample), dtype=np.int64)
    empty = np.ones(M, dtype=bool)
    for m in range(M):
        b, qz, qy, qx = (int(t) for t in qc[m])
        hits = []
        for dz in range(-rz, rz + 1):
            for dy in range(-ry, ry + 1):
                for dx in range(-rx, rx + 1):
                    z, y, x = qz + dz, qy + dy, qx + dx
                    if not (0 <= z < Z and 0 <= y < Y and 0 <= x < X):
                        continue
                    v = table.get((b, z, y, x))
                    if v is None:
                        continue
                    d = vxyz[v] - qxyz[m]  # numpy scalars of the dtype: the same rounding as the kernel
                    if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= r2:
                        hits.append(v)
        if hits:
            kept = hits[:nsample]
            idx[m, :] = kept[0]
            idx[m, :len(kept)] = kept
            empty[m] = False
    return idx, empty


# ---------------------------------------------------------------------------------------------------
# grouped ReLU max-pool


@njit
def _grouped_relu_max_forward(out, arg, features, idx, empty, pos):
    # out: (M, C), arg: (M, C) int64, features: (V, C), idx: (M, S) int64, empty: (M,) bool, pos: (M, S, C)
    M, S = idx.shape
    C = pos.shape[2]
    for m in range(M):
        for s in range(S):
            v = idx[m, s]
            for c in range(C):
                pre = pos[m, s, c] if empty[m] else features[v, c] + pos[m, s, c]
                h = pre if pre > 0 else 0.0
                if s == 0 or h > out[m, c]:  # strict: ties keep the lowest s
                    out[m, c] = h
                    arg[m, c] = s


@njit
def _grouped_relu_max_backward(dfeatures, dpos, dout, out, arg, idx, empty):
    # dfeatures: (V, C) zeroed, dpos: (M, S, C) zeroed, dout: (M, C), out: (M, C), arg: (M, C), idx: (M, S),
    # empty: (M,)
    M, C = dout.shape
    for m in range(M):  # serial (m, c) order: the scatter into dfeatures is deterministic
        for c in range(C):
            # forward: out[m, c] = relu(features[idx[m, s*], c] + pos[m, s*, c]), s* = arg[m, c];
            # the ReLU passes the gradient where its output is > 0
            if out[m, c] > 0:
                s = arg[m, c]
                dpos[m, s, c] += dout[m, c]
                if not empty[m]:
                    dfeatures[idx[m, s], c] += dout[m, c]


class GroupedPoolCache(NamedTuple):
    out: np.ndarray  # (M, C) the pooled output
    arg: np.ndarray  # (M, C) int64 arg-max over s
    idx: np.ndarray  # (M, S) int64
    empty: np.ndarray  # (M,) bool
    n_rows: int  # V
    dtype: np.dtype


def _check_pool_inputs(features, idx, empty, pos):
    features = check_float("features", features, shape=(None, None))
    pos = check_float("pos", pos, shape=(None, None, features.shape[1]), dtype=features.dtype)
    M, S = pos.shape[:2]
    if S == 0:
        raise InputError(f"pos: expected nsample >= 1 (the max needs a non-empty axis), got shape {pos.shape}")
    empty = check_array("empty", empty, shape=(M,), dtype=np.bool_)
    idx = check_array("idx", idx, shape=(M, S), kind="iu")
    live = ~empty
    if live.any():  # rows of empty balls are never read (they may hold anything, e.g. 0 with V = 0)
        check_index("idx (rows of non-empty balls)", idx[live], low=0, high=features.shape[0])
    return (np.ascontiguousarray(features), np.ascontiguousarray(idx, dtype=np.int64),
            np.ascontiguousarray(empty), np.ascontiguousarray(pos))


def grouped_relu_max_pool(features: np.ndarray, idx: np.ndarray, empty: np.ndarray, pos: np.ndarray):
    """max over s of relu(features[idx[m, s]] (0 for an empty ball) + pos[m, s]) (module docstring).

    Args:
        features: (V, C) float32/float64 per-voxel features (already through the scale's mlps_in).
        idx: (M, S) integer rows of features (voxel_query's idx).
        empty: (M,) bool empty balls (their grouped features are 0).
        pos: (M, S, C) position features (mlps_pos of the relative xyz), features' dtype.

    Returns:
        out (M, C) and the cache for `grouped_relu_max_pool_backward`.
    """
    features, idx, empty, pos = _check_pool_inputs(features, idx, empty, pos)
    M, S, C = pos.shape
    out = np.zeros((M, C), dtype=features.dtype)
    arg = np.zeros((M, C), dtype=np.int64)
    _grouped_relu_max_forward(out, arg, features, idx, empty, pos)
    return out, GroupedPoolCache(out, arg, idx, empty, features.shape[0], features.dtype)


def grouped_relu_max_pool_backward(dout: np.ndarray, cache: GroupedPoolCache):
    """(dfeatures (V, C), dpos (M, S, C)) for the upstream gradient dout (M, C)."""
    M, C = cache.out.shape
    S = cache.idx.shape[1]
    dout = check_float("dout", dout, shape=(M, C), dtype=cache.dtype)
    dfeatures = np.zeros((cache.n_rows, C), dtype=cache.dtype)
    dpos = np.zeros((M, S, C), dtype=cache.dtype)
    _grouped_relu_max_backward(dfeatures, dpos, np.ascontiguousarray(dout), cache.out, cache.arg, cache.idx,
                               cache.empty)
    return dfeatures, dpos


def _grouped_relu_max_pool_naive(features, idx, empty, pos):
    """The test twin of `grouped_relu_max_pool` from the generic ops: group_points, add, relu, max_pool.
    Returns (out, backward) where backward(dout) -> (dfeatures, dpos)."""
    features, idx, empty, pos = _check_pool_inputs(features, idx, empty, pos)
    live = ~empty
    g, gcache = group_points(features, idx[live])  # empty balls are not gathered (their rows may be 0 with V = 0)
    grouped = np.zeros(pos.shape, features.dtype)
    grouped[live] = g
    h, rcache = relu(grouped + pos)
    out, pcache = max_pool(h, axis=1)

    def backward(dout):
        dh = relu_backward(max_pool_backward(dout, pcache), rcache)
        return group_points_backward(dh[live], gcache), dh

    return out, backward


__all__ = ["GroupedPoolCache", "grouped_relu_max_pool", "grouped_relu_max_pool_backward", "voxel_query"]
