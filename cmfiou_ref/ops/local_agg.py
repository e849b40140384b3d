"""k x k local aggregation on a per-proposal 2-D raster (the paper's Eq. 5, SFD/CMF-IoU `CPConvs` input).

Math:
    Each point n sits in one integer raster cell cells[n] = (row, col); the rows are already offset
    by the proposal (RoI) index, row = r * h + local_row (Eq. 5), so the RoIs occupy disjoint
    horizontal blocks of one 2-D plane. A taps pattern is a list of T integer offsets (drow, dcol).

        owner(cell)  = the LOWEST point index among the points in that cell (none if empty)
        nbr[n, t]    = owner(cells[n] + taps[t])   or -1 when that cell is empty
        out[n, t * C + c] = features[nbr[n, t], c]  or 0 when nbr[n, t] == -1

    so out is (N, T * C), TAP-MAJOR: columns [t * C, (t + 1) * C) hold tap t's neighbour features.
    dfeatures[j, c] = sum over (n, t) with nbr[n, t] == j of dout[n, t * C + c].

Mirrors `roicrop3d_gpu` of CMF-IoU `cpv_iou_joint_head.py` (and SFD `sfd_head.py`): upstream builds a
dense long image of (num_rois * h) x w, writes `image[row, col] = point_index + 1` for every point and
reads `image[row + drow, col + dcol]` per tap (0 = empty), then `CPConvs` gathers the features.

Taps patterns (offsets as (drow, dcol)):
    - `taps_dense(k)`, k odd (3, 5, 7): the full k x k window in row-major order, drow then dcol
      from -(k // 2) to k // 2; the centre is tap k * k // 2. This is the paper's k x k.
    - `TAPS_5X5_DILATE`: upstream's `coords_5x5_dilate`, 9 taps in upstream's order
      (0, 0), (-2, 0), (-2, 2), (0, 2), (2, 2), (2, 0), (2, -2), (0, -2), (-2, -2)
      (centre, then the ring clockwise from "up"; the 3 x 3 window at dilation 2).
    - `TAPS_3X3_RING`: upstream's `coords_3x3` (the 3 x 3 window, centre first, same ring order).

Raster rules:
    - The raster is an unbounded integer plane, looked up through a sorted key table (no dense
      grid: upstream's is 400 rows x RoIs x 1400 columns). A neighbour outside the occupied range is
      simply empty; there is no wrap-around (torch would wrap a negative index) and no out-of-bounds
      read. Keeping RoIs apart is the row offset's job (see `bev_cells` / `image_cells`).
    - Two points in one cell: the lowest point index owns it, for every reader, the centre tap
      included (so a non-owner's centre tap returns the owner's features, as upstream's raster
      read does). Upstream's `image[...] = index` scatter with duplicates leaves the winner to the
      device (CUDA: any writer; CPU torch in practice the last); "lowest index" is our deterministic
      stand-in.
    - Missing neighbour -> 0 here (the paper's concatenation). Note: upstream `CPConvs` then
      replaces an empty neighbour by the centre point itself (and, because it tests `index == 0`,
      also treats a neighbour that is point 0 of the prepended zero row that way); that is the
      consumer's rule, not this op's. `raster_neighbors` gives the -1 table for such consumers.

Cell helpers (upstream's arithmetic, float in the input dtype, then clamp, then truncate):
    - `bev_cells` (raw points, canonical RoI frame, metres): col = x * size / span + size / 2,
      row = y * size / span + size / 2 + r * size; size 400 px over span 10 m (40 px/m, +-5 m).
    - `image_cells` (pseudo points, image pixels): col = u, row = v + r * height; width 1400,
      height 400.
    Both clamp col to [3, width - 4] and row to [3, n_rois * height - 4] (a GLOBAL row clamp, as
    upstream: a point within 2 rows of its block's edge can tap into the adjacent RoI's block, and
    upstream's `assert abs(xy).all() < 5` is vacuous). Paper vs code: Eq. 5 puts x (and u) on the
    row; the code puts y (and v) on the row. We follow the code.

Shapes: features (N, C) float32/float64, cells (N, 2) integer [row, col], taps (T, 2) integer,
out (N, T * C).

Edge rules: N = 0, C = 0 or T = 0 give empty outputs; NaN / inf features raise ValueError naming
`features`; |cells| must stay below 2**40 and |taps| below 2**16 (so no key overflow). The backward
scatter runs serially in (n, t) order: bit-identical for any NUMBA_NUM_THREADS. `raster_neighbors`
and the cell helpers are not differentiable (integer outputs).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._jit import njit
from ..checks import InputError, check_array, check_float, check_index, check_scalar

TAPS_5X5_DILATE = np.array([[0, 0], [-2, 0], [-2, 2], [0, 2], [2, 2], [2, 0], [2, -2], [0, -2], [-2, -2]],
                           dtype=np.int64)
TAPS_5X5_DILATE.setflags(write=False)
TAPS_3X3_RING = np.array([[0, 0], [-1, 0], [-1, 1], [0, 1], [1, 1], [1, 0], [1, -1], [0, -1], [-1, -1]],
                         dtype=np.int64)
TAPS_3X3_RING.setflags(write=False)

_CELL_LIMIT = 2 ** 40
_TAP_LIMIT = 2 ** 16

# Upstream raster sizes (roicrop3d_gpu): raw BEV 400 x 400 px over 10 m; pseudo image 1400 x 400.
BEV_SIZE = 400
BEV_SPAN_M = 10.0
IMAGE_WIDTH = 1400
IMAGE_HEIGHT = 400
CLAMP_MARGIN = 3


def taps_dense(k: int) -> np.ndarray:
    """The dense k x k taps (k * k, 2) int64 [drow, dcol], row-major, centre at index k * k // 2."""
    k = check_scalar("k", k, low=1, integer=True)
    if k % 2 == 0:
        raise InputError(f"k: expected an odd window size, got {k}")
    r = np.arange(-(k // 2), k // 2 + 1, dtype=np.int64)
    dr, dc = np.meshgrid(r, r, indexing="ij")
    return np.stack([dr.reshape(-1), dc.reshape(-1)], axis=1)


@njit
def _raster_neighbors(nbr, cells, taps, sorted_keys, owners, rmin, rmax, cmin, cmax):
    # nbr: (N, T) int64 output, cells: (N, 2) int64 [row, col], taps: (T, 2) int64 [drow, dcol]
    # sorted_keys: (U,) int64 ascending keys of the occupied cells, owners: (U,) int64 lowest point index
    # key(row, col) = (row - rmin) * width + (col - cmin), width = cmax - cmin + 1
    N = cells.shape[0]
    T = taps.shape[0]
    U = sorted_keys.shape[0]
    width = cmax - cmin + 1
    for n in range(N):
        for t in range(T):
            r = cells[n, 0] + taps[t, 0]
            c = cells[n, 1] + taps[t, 1]
            nbr[n, t] = -1
            if r < rmin or r > rmax or c < cmin or c > cmax:
                continue  # outside the occupied box: empty (no wrap into the next row)
            key = (r - rmin) * width + (c - cmin)
            lo = 0
            hi = U
            while lo < hi:  # first position with sorted_keys[pos] >= key
                mid = (lo + hi) // 2
                if sorted_keys[mid] < key:
                    lo = mid + 1
                else:
                    hi = mid
            if lo < U and sorted_keys[lo] == key:
                nbr[n, t] = owners[lo]


@njit
def _local_aggregate_forward(out, features, nbr):
    # out: (N, T * C), features: (N, C), nbr: (N, T) int64 (-1 = empty)
    N, C = features.shape
    T = nbr.shape[1]
    zero = out.dtype.type(0)
    for n in range(N):
        for t in range(T):
            j = nbr[n, t]
            for c in range(C):
                out[n, t * C + c] = features[j, c] if j >= 0 else zero


@njit
def _local_aggregate_backward(dfeatures, dout, nbr):
    # dfeatures: (N, C) zeroed by the caller, dout: (N, T * C), nbr: (N, T) int64
    N, C = dfeatures.shape
    T = nbr.shape[1]
    for n in range(N):  # serial (n, t) order: the scatter-add is deterministic
        for t in range(T):
            j = nbr[n, t]
            if j < 0:
                continue  # forward wrote a constant 0
            for c in range(C):
                # forward: out[n, t * C + c] = features[j, c]
                dfeatures[j, c] += dout[n, t * C + c]


def _check_cells(cells, n=None):
    cells = check_array("cells", cells, shape=(n, 2), kind="iu")
    _check_magnitude("cells", cells, _CELL_LIMIT, "2**40")
    return np.ascontiguousarray(cells, dtype=np.int64)


def _check_magnitude(name, a, limit, limit_text):
    # on the caller's integer dtype, before any cast: a uint64 >= 2**63 would wrap to a negative
    # int64, and np.abs(int64 min) is itself negative
    if a.size:
        hi, lo = int(a.max()), int(a.min())
        if hi >= limit or lo <= -limit:
            raise InputError(f"{name}: expected |values| < {limit_text}, got {hi if hi >= limit else lo}")


def _check_taps(taps):
    taps = check_array("taps", taps, shape=(None, 2), kind="iu")
    _check_magnitude("taps", taps, _TAP_LIMIT, "2**16")
    return np.ascontiguousarray(taps, dtype=np.int64)


def raster_neighbors(cells: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """The neighbour table of the raster: (N, T) int64, nbr[n, t] = owner of cells[n] + taps[t] or -1.

    Args:
        cells: (N, 2) integer [row, col] raster cells (rows already offset by the RoI index).
        taps: (T, 2) integer [drow, dcol] offsets, e.g. `taps_dense(3)` or `TAPS_5X5_DILATE`.

    Not differentiable (integer output). The owner of a shared cell is its lowest point index.
    """
    cells = _check_cells(cells)
    taps = _check_taps(taps)
    N, T = cells.shape[0], taps.shape[0]
    nbr = np.full((N, T), -1, dtype=np.int64)
    if N == 0 or T == 0:
        return nbr
    rmin, rmax = int(cells[:, 0].min()), int(cells[:, 0].max())
    cmin, cmax = int(cells[:, 1].min()), int(cells[:, 1].max())
    # the key (row - rmin) * width + (col - cmin) must fit in int64 (checked in Python integers)
    if (rmax - rmin + 1) * (cmax - cmin + 1) >= 2 ** 62:
        raise InputError(f"cells: the occupied box {rmax - rmin + 1} x {cmax - cmin + 1} overflows the int64 key")
    keys = (cells[:, 0] - rmin) * (cmax - cmin + 1) + (cells[:, 1] - cmin)
    sorted_keys, owners = np.unique(keys, return_index=True)  # return_index: first = lowest index
    _raster_neighbors(nbr, cells, taps, sorted_keys.astype(np.int64), owners.astype(np.int64),
                      rmin, rmax, cmin, cmax)
    return nbr


class LocalAggregateCache(NamedTuple):
    nbr: np.ndarray  # (N, T) int64, -1 = empty
    n_channels: int
    dtype: np.dtype


def local_aggregate(features: np.ndarray, cells: np.ndarray, taps: np.ndarray):
    """Concatenate, per point, the features of the points at its raster taps (0 for empty taps).

    Args:
        features: (N, C) float32 or float64 point features.
        cells: (N, 2) integer [row, col] raster cells, rows already offset by the RoI index (Eq. 5).
        taps: (T, 2) integer [drow, dcol] offsets.

    Returns:
        out (N, T * C), tap-major (columns t * C .. t * C + C - 1 are tap t), and the cache for
        `local_aggregate_backward` (its `nbr` field is the (N, T) neighbour table).
    """
    features = check_float("features", features, shape=(None, None))
    N, C = features.shape
    cells = _check_cells(cells, N)
    nbr = raster_neighbors(cells, taps)
    out = np.empty((N, nbr.shape[1] * C), dtype=features.dtype)
    _local_aggregate_forward(out, np.ascontiguousarray(features), nbr)
    return out, LocalAggregateCache(nbr, C, features.dtype)


def local_aggregate_backward(dout: np.ndarray, cache: LocalAggregateCache) -> np.ndarray:
    """dfeatures (N, C) for the upstream gradient dout (N, T * C)."""
    N, T = cache.nbr.shape
    C = cache.n_channels
    dout = check_float("dout", dout, shape=(N, T * C), dtype=cache.dtype)
    dfeatures = np.zeros((N, C), dtype=cache.dtype)
    _local_aggregate_backward(dfeatures, np.ascontiguousarray(dout), cache.nbr)
    return dfeatures


def _clamp_trunc(x: np.ndarray, low: float, high: float) -> np.ndarray:
    # torch.clamp then .long(): truncation toward zero (the clamp keeps values >= 3, so = floor)
    return np.trunc(np.clip(x, x.dtype.type(low), x.dtype.type(high))).astype(np.int64)


def _check_roi(roi_index, n, n_rois):
    n_rois = check_scalar("n_rois", n_rois, low=1, integer=True)
    roi_index = check_index("roi_index", roi_index, shape=(n,), low=0, high=n_rois)
    return roi_index, n_rois


def bev_cells(xy: np.ndarray, roi_index: np.ndarray, n_rois: int, size: int = BEV_SIZE,
              span_m: float = BEV_SPAN_M) -> np.ndarray:
    """Raster cells (N, 2) int64 [row, col] of raw points on upstream's per-RoI BEV raster.

    Args:
        xy: (N, 2) float32/float64 point x, y in the CANONICAL RoI frame (centre at 0, heading
            along +x), metres.
        roi_index: (N,) integer RoI (block) of each point, in [0, n_rois).
        n_rois: the number of RoI blocks (upstream: batch_size * num_rois), for the global clamp.
        size: raster side in pixels (400); span_m: metres covered by one side (10).

    col = clip(x * size / span + size / 2, 3, size - 4), row = clip(y * size / span + size / 2 +
    r * size, 3, n_rois * size - 4), both truncated, in upstream's operation order and the input
    dtype (float32 reproduces upstream's float32 arithmetic).
    """
    xy = check_float("xy", xy, shape=(None, 2))
    roi_index, n_rois = _check_roi(roi_index, xy.shape[0], n_rois)
    size = check_scalar("size", size, low=8, integer=True)
    span_m = check_scalar("span_m", span_m, low=0, low_inclusive=False)
    dt = xy.dtype.type
    col = xy[:, 0] * dt(size) / dt(span_m) + dt(size / 2)
    row = xy[:, 1] * dt(size) / dt(span_m) + dt(size / 2) + (roi_index * size).astype(xy.dtype)
    return np.stack([_clamp_trunc(row, CLAMP_MARGIN, n_rois * size - 1 - CLAMP_MARGIN),
                     _clamp_trunc(col, CLAMP_MARGIN, size - 1 - CLAMP_MARGIN)], axis=1)


def image_cells(uv: np.ndarray, roi_index: np.ndarray, n_rois: int, width: int = IMAGE_WIDTH,
                height: int = IMAGE_HEIGHT) -> np.ndarray:
    """Raster cells (N, 2) int64 [row, col] of pseudo points on upstream's per-RoI image raster.

    Args:
        uv: (N, 2) float32/float64 image pixel coordinates (u = column, v = row).
        roi_index: (N,) integer RoI (block) of each point, in [0, n_rois).
        n_rois: the number of RoI blocks, for the global row clamp.
        width, height: the per-RoI raster (1400 x 400).

    col = clip(u, 3, width - 4), row = clip(v + r * height, 3, n_rois * height - 4), truncated.
    """
    uv = check_float("uv", uv, shape=(None, 2))
    roi_index, n_rois = _check_roi(roi_index, uv.shape[0], n_rois)
    width = check_scalar("width", width, low=8, integer=True)
    height = check_scalar("height", height, low=8, integer=True)
    row = uv[:, 1] + (roi_index * height).astype(uv.dtype)
    return np.stack([_clamp_trunc(row, CLAMP_MARGIN, n_rois * height - 1 - CLAMP_MARGIN),
                     _clamp_trunc(uv[:, 0], CLAMP_MARGIN, width - 1 - CLAMP_MARGIN)], axis=1)
