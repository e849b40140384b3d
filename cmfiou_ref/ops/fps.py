"""Furthest point sampling (PointNet++ `furthest_point_sample`), single set and segmented (one per RoI).

Math (one set of N points p_0..p_{N-1}):
    idx[0] = 0
    d_j[k] = min over i < j of |p_k - p_{idx[i]}|^2           (running min squared distance)
    idx[j] = argmax over k of d_j[k]                          (ties -> the lowest index k)
Squared distances are (x_k - x_s)^2 + (y_k - y_s)^2 + (z_k - z_s)^2 summed in that order, in the
dtype of `xyz` (float32 inputs are sampled in float32, as the CUDA kernel does; float64 in float64,
as Open3D does).

Mirrors pointnet2 `furthest_point_sample` (OpenPCDet pcdet/ops/pointnet2/pointnet2_batch,
sampling_gpu.cu) and Open3D's `PointCloud.farthest_point_down_sample(n, start_index=0)`.
Differences to upstream, written down:
    - upstream initialises the running distance to 1e10, we to +inf (identical unless squared
      distances exceed 1e10, i.e. coordinates of about 1e5 m);
    - the CUDA kernel breaks ties by its thread reduction (lowest thread id, which is the lowest
      index only when N <= the block size); we always take the lowest index.

Implementation: the naive loop (`_fps_forward_naive`, O(N * npoint)) rescans every point for every
new centre. `_fps_forward` gives the bit-identical result with far fewer distance evaluations: each
point sits in the cell of the centre that set its running minimum, each cell keeps its (max, lowest
arg-max), and a new centre s rescans only the cells c with |c - s|^2 <= 4.0004 * max_cell (beyond that,
by the triangle inequality and a margin for rounding, no point of c gets closer to s). The next centre
is the best cell maximum (ties: lowest index), so ties and duplicates resolve exactly as in the naive
loop (tests compare the two on random, tied and duplicated clouds).

Shapes: xyz (N, 3) float32/float64; idx (npoint,) int64 row indices into xyz.
Segmented form: xyz (N, 3) holding R sets back to back, offsets (R + 1,) int64 CSR starts
(offsets[0] = 0, non-decreasing, offsets[R] = N; set r is rows offsets[r]:offsets[r+1]);
idx (R, npoint) int64 GLOBAL row indices, count (R,) int64 the set sizes.

Edge rules:
    - Not differentiable: the output is an index set (piecewise constant in xyz); no backward.
    - npoint = 0 gives an empty idx. N = 0 is allowed only with npoint = 0.
    - npoint > N (single set): ValueError naming `npoint`. (Continuing the rule past N would
      repeat index 0 forever, since every running distance is then 0; the CUDA kernel does that.)
    - Duplicate points: a duplicate of a chosen point has distance 0; once the cloud has fewer
      distinct points than npoint, the remaining picks are all index 0 (the lowest index of the
      all-zero argmax). npoint <= N is still accepted in that case.
    - Segmented, a set with fewer than `npoint` points (paper §III-B: "If there are fewer than s
      points in the current proposal, we randomly select s points with putting back"): npoint
      indices drawn uniformly WITH replacement from the set, from the given numpy Generator
      (`rng.integers`, one call for all such sets in set order, drawn before the kernel runs, so the
      result does not depend on the thread count; the generator is not touched when no set needs it).
      small_rule="paper" (default) draws when size < npoint, so a set of exactly npoint points
      gets FPS (a permutation of all of its points when they are distinct). small_rule="upstream" draws when
      size <= npoint, as upstream PostPointNet does (`elif roi_coords.shape[0] <= self.num_points:
      torch.randint(...)`, upstream_spec.md §5).
    - Segmented, an EMPTY set: its idx row is all -1 and its count is 0; mask with count > 0
      (upstream PostPointNet gives such a RoI an all-zero feature row).
    - Upstream draws with torch.randint; our draws follow the same distribution, not torch's stream.
    - Segmented sets run in parallel (prange over sets); each writes only its own idx row and its own
      slice of the work buffers, so the result is the same for any thread count.
    - NaN / inf in xyz: ValueError naming `xyz`.
"""

from __future__ import annotations

import numpy as np

from .._jit import njit, pjit, prange
from ..checks import InputError, check_array, check_float, check_generator, check_scalar

SMALL_RULES = ("paper", "upstream")


@njit
def _fps_forward_naive(idx, mind, xyz, start, end):
    # idx: (npoint,) int64 output row, mind: (N,) work buffer (rows start:end used), xyz: (N, 3)
    npoint = idx.shape[0]
    if npoint == 0:
        return
    for k in range(start, end):
        mind[k] = np.inf
    old = start
    idx[0] = old
    for j in range(1, npoint):
        x1 = xyz[old, 0]
        y1 = xyz[old, 1]
        z1 = xyz[old, 2]
        best = -1.0
        besti = start
        for k in range(start, end):
            dx = xyz[k, 0] - x1
            dy = xyz[k, 1] - y1
            dz = xyz[k, 2] - z1
            d = dx * dx + dy * dy + dz * dz
            m = mind[k]
            m = d if d < m else m  # select + unconditional store: no hard-to-predict branch
            mind[k] = m
            if m > best:  # strict: ties keep the lowest index
                best = m
                besti = k
        old = besti
        idx[j] = old


# Skip a cell when |c - s|^2 > _SKIP * max_p |p - c|^2. Exactly 4 makes |p - s| >= |p - c| (triangle
# inequality); the 1e-4 relative margin covers the rounding of the stored (float32 or float64) squared
# distances (a few ulp), so a skipped point's computed d is strictly greater than its stored minimum and
# the naive loop would not have changed it either: the pruned kernel is bit-identical to the naive one.
_SKIP = 4.0004


@njit
def _fps_forward(idx, mind, nxt, head, cellmax, cellarg, centres, xyz, start, end):
    # idx: (npoint,) int64 output row, mind: (N,) work (rows start:end), nxt: (N,) int64 work,
    # head / cellarg: (npoint,) int64 work, cellmax: (npoint,) float64 work, centres: (npoint, 3) float64
    # work, xyz: (N, 3).
    # Same result as _fps_forward_naive, with the points kept in cells: cell t holds the points whose
    # running minimum was last set by centre t (a linked list head[t] -> nxt[...] -> -1), with its
    # (max, lowest arg-max). A new centre s only rescans the cells that it can affect.
    npoint = idx.shape[0]
    if npoint == 0:
        return
    idx[0] = start
    sx = xyz[start, 0]
    sy = xyz[start, 1]
    sz = xyz[start, 2]
    bm = -1.0
    ba = -1
    for k in range(start, end):  # centre 0: every point joins cell 0
        dx = xyz[k, 0] - sx
        dy = xyz[k, 1] - sy
        dz = xyz[k, 2] - sz
        d = dx * dx + dy * dy + dz * dz
        mind[k] = d
        nxt[k] = k + 1 if k + 1 < end else -1
        if d > bm:
            bm = d
            ba = k
    head[0] = start
    cellmax[0] = bm
    cellarg[0] = ba
    centres[0, 0] = sx
    centres[0, 1] = sy
    centres[0, 2] = sz
    for t in range(1, npoint):
        best = -1.0
        besti = -1
        for c in range(t):  # the next centre: the global max of the running minimum, lowest index
            a = cellarg[c]
            if a >= 0 and (cellmax[c] > best or (cellmax[c] == best and a < besti)):
                best = cellmax[c]
                besti = a
        s = besti
        idx[t] = s
        if t == npoint - 1:
            break
        sx = xyz[s, 0]
        sy = xyz[s, 1]
        sz = xyz[s, 2]
        centres[t, 0] = sx
        centres[t, 1] = sy
        centres[t, 2] = sz
        newhead = -1
        newmax = -1.0
        newarg = -1
        for c in range(t):
            if cellarg[c] < 0:
                continue  # an empty cell
            ex = centres[c, 0] - centres[t, 0]
            ey = centres[c, 1] - centres[t, 1]
            ez = centres[c, 2] - centres[t, 2]
            if ex * ex + ey * ey + ez * ez > _SKIP * cellmax[c]:
                continue  # no point of cell c is closer to s than to its centre
            prev = -1
            k = head[c]
            bm = -1.0
            ba = -1
            while k != -1:
                nk = nxt[k]
                dx = xyz[k, 0] - sx
                dy = xyz[k, 1] - sy
                dz = xyz[k, 2] - sz
                d = dx * dx + dy * dy + dz * dz
                m = mind[k]
                if d < m:  # the naive loop's update: k moves to cell t
                    mind[k] = d
                    if prev == -1:
                        head[c] = nk
                    else:
                        nxt[prev] = nk
                    nxt[k] = newhead
                    newhead = k
                    if d > newmax or (d == newmax and k < newarg):
                        newmax = d
                        newarg = k
                else:
                    if m > bm or (m == bm and k < ba):
                        bm = m
                        ba = k
                    prev = k
                k = nk
            cellmax[c] = bm
            cellarg[c] = ba
        head[t] = newhead
        cellmax[t] = newmax
        cellarg[t] = newarg


class _Work:
    """The work buffers of _fps_forward for R sets of npoint samples over N points."""

    def __init__(self, n, r, npoint, dtype):
        self.mind = np.empty(n, dtype=dtype)
        self.nxt = np.empty(n, dtype=np.int64)
        self.head = np.empty((r, npoint), dtype=np.int64)
        self.cellarg = np.empty((r, npoint), dtype=np.int64)
        self.cellmax = np.empty((r, npoint), dtype=np.float64)
        self.centres = np.empty((r, npoint, 3), dtype=np.float64)


@pjit
def _fps_segmented_forward(idx, mind, nxt, head, cellmax, cellarg, centres, xyz, offsets, use_fps):
    # idx: (R, npoint) int64, mind / nxt: (N,) work, head / cellarg: (R, npoint) int64 work,
    # cellmax: (R, npoint) work, centres: (R, npoint, 3) work, xyz: (N, 3), offsets: (R + 1,) int64,
    # use_fps: (R,) bool
    R = use_fps.shape[0]
    for r in prange(R):  # sets own disjoint rows of idx / the work arrays and disjoint slices of mind, nxt
        if use_fps[r]:
            _fps_forward(idx[r], mind, nxt, head[r], cellmax[r], cellarg[r], centres[r], xyz,
                         offsets[r], offsets[r + 1])


def _check_xyz(xyz):
    xyz = check_float("xyz", xyz, shape=(None, 3))
    return np.ascontiguousarray(xyz)


def furthest_point_sample(xyz: np.ndarray, npoint: int) -> np.ndarray:
    """Furthest point sampling of one point set, starting at row 0 (see the module docstring).

    Args:
        xyz: (N, 3) float32 or float64 points.
        npoint: number of samples, 0 <= npoint <= N.

    Returns:
        idx (npoint,) int64 row indices into xyz, in pick order. Not differentiable.
    """
    xyz = _check_xyz(xyz)
    n = xyz.shape[0]
    npoint = int(check_scalar("npoint", npoint, low=0, integer=True))
    if npoint > n:
        raise InputError(f"npoint: expected <= N = {n} (the number of points), got {npoint}")
    idx = np.empty(npoint, dtype=np.int64)
    w = _Work(n, 1, npoint, xyz.dtype)
    _fps_forward(idx, w.mind, w.nxt, w.head[0], w.cellmax[0], w.cellarg[0], w.centres[0], xyz, 0, n)
    return idx


def _check_offsets(offsets, n):
    offsets = check_array("offsets", offsets, shape=(None,), kind="iu", allow_empty=False)
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    if offsets[0] != 0 or offsets[-1] != n:
        raise InputError(f"offsets: expected CSR starts with offsets[0] = 0 and offsets[-1] = N = {n}, "
                         f"got {offsets[0]} and {offsets[-1]}")
    if offsets.shape[0] > 1 and np.any(np.diff(offsets) < 0):
        bad = int(np.flatnonzero(np.diff(offsets) < 0)[0])
        raise InputError(f"offsets: expected non-decreasing values, got {offsets[bad]} > {offsets[bad + 1]} "
                         f"at index {bad}")
    return offsets


def furthest_point_sample_segmented(xyz: np.ndarray, offsets: np.ndarray, npoint: int,
                                    rng: np.random.Generator, small_rule: str = "paper"):
    """Furthest point sampling of R point sets stored back to back (one per RoI).

    Args:
        xyz: (N, 3) float32 or float64 points of all sets.
        offsets: (R + 1,) integer CSR starts: set r is rows offsets[r]:offsets[r + 1].
        npoint: samples per set, >= 0.
        rng: the numpy Generator for the with-replacement draws of small sets.
        small_rule: "paper" (random when size < npoint) or "upstream" (random when size <= npoint).

    Returns:
        idx (R, npoint) int64 global row indices (-1 for an empty set), and count (R,) int64 the
        set sizes (0 flags an empty set). Not differentiable.
    """
    xyz = _check_xyz(xyz)
    n = xyz.shape[0]
    offsets = _check_offsets(offsets, n)
    npoint = int(check_scalar("npoint", npoint, low=0, integer=True))
    rng = check_generator("rng", rng)
    if small_rule not in SMALL_RULES:
        raise InputError(f"small_rule: expected one of {SMALL_RULES}, got {small_rule!r}")
    count = np.diff(offsets)
    R = count.shape[0]
    idx = np.full((R, npoint), -1, dtype=np.int64)
    small = count <= npoint if small_rule == "upstream" else count < npoint
    random_rows = np.flatnonzero(small & (count > 0))
    if random_rows.size and npoint:
        draws = rng.integers(0, count[random_rows][:, None], size=(random_rows.size, npoint), dtype=np.int64)
        idx[random_rows] = draws + offsets[random_rows][:, None]
    use_fps = ~small & (count > 0)
    w = _Work(n, R, npoint, xyz.dtype)
    _fps_segmented_forward(idx, w.mind, w.nxt, w.head, w.cellmax, w.cellarg, w.centres, xyz, offsets, use_fps)
    return idx, count
