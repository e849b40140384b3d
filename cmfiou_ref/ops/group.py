"""Grouping: gather point features by neighbour index (PointNet++ `grouping_operation`).

Math:   out[m, s, c] = features[idx[m, s], c]
        dfeatures[n, c] = sum over (m, s) with idx[m, s] == n of dout[m, s, c]

Mirrors pointnet2 `grouping_operation` (OpenPCDet pcdet/ops/pointnet2), but in the row layout of this
project: features (N, C) instead of (B, C, N); batches are concatenated and indices are global rows.

Shapes: features (N, C) float32/float64, idx (M, S) integer in [0, N), out (M, S, C).

Edge rules:
    - M = 0, S = 0 or C = 0 give empty outputs; N = 0 is allowed only when idx is empty.
    - An index outside [0, N) is rejected (ValueError naming `idx`), never read out of bounds.
    - Backward is a scatter-add done serially in (m, s) order, so it is deterministic for any thread
      count (no racing parallel adds); repeated indices accumulate.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._jit import njit
from ..checks import check_float, check_index


@njit
def _group_forward(out, features, idx):
    # out: (M, S, C), features: (N, C), idx: (M, S) int64
    M, S = idx.shape
    C = features.shape[1]
    for m in range(M):
        for s in range(S):
            j = idx[m, s]
            for c in range(C):
                out[m, s, c] = features[j, c]


@njit
def _group_backward(dfeatures, dout, idx):
    # dfeatures: (N, C) zeroed by the caller, dout: (M, S, C), idx: (M, S) int64
    M, S = idx.shape
    C = dfeatures.shape[1]
    for m in range(M):
        for s in range(S):
            j = idx[m, s]
            for c in range(C):
                # forward: out[m, s, c] = features[j, c]
                dfeatures[j, c] += dout[m, s, c]


class GroupCache(NamedTuple):
    idx: np.ndarray  # (M, S) int64
    n_points: int
    dtype: np.dtype


def group_points(features: np.ndarray, idx: np.ndarray):
    """Gather `features` rows by `idx`.

    Args:
        features: (N, C) float32 or float64 point features.
        idx: (M, S) integer indices into the N rows.

    Returns:
        out (M, S, C) of the features' dtype, and the cache for `group_points_backward`.
    """
    features = check_float("features", features, shape=(None, None))
    idx = check_index("idx", idx, shape=(None, None), low=0, high=features.shape[0])
    features = np.ascontiguousarray(features)
    out = np.empty((idx.shape[0], idx.shape[1], features.shape[1]), dtype=features.dtype)
    _group_forward(out, features, idx)
    return out, GroupCache(idx, features.shape[0], features.dtype)


def group_points_backward(dout: np.ndarray, cache: GroupCache) -> np.ndarray:
    """dfeatures (N, C) for the upstream gradient dout (M, S, C)."""
    M, S = cache.idx.shape
    dout = check_float("dout", dout, shape=(M, S, None), dtype=cache.dtype)
    dfeatures = np.zeros((cache.n_points, dout.shape[2]), dtype=cache.dtype)
    _group_backward(dfeatures, np.ascontiguousarray(dout), cache.idx)
    return dfeatures
