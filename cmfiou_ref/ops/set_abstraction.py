"""PointNet++ set abstraction: ball-query grouping, relative xyz, shared MLP, max over the neighbours.

Math, for centres c_m (M, 3), the ball query idx (M, S) / count (M,) of `ops.ball_query`:
    g[m, s]   = [xyz[idx[m, s]] - c_m,  features[idx[m, s]]]          (use_xyz: PointNet++ order,
                                                                        relative xyz first)
    g[m, s]   = 0                        if count[m] == 0             (empty ball, pointnet2_stack rule)
    h_0 = g;  h_l = relu(h_{l-1} @ W_l^T + b_l)                        (shared MLP over (m, s))
    out[m, :] = max over s of h_L[m, s, :]                             (max-pool over the S axis)

Mirrors OpenPCDet pointnet2_stack `StackSAModuleMSG` (one scale, `pool_method='max_pool'`) with
QueryAndGroup(use_xyz=True); the MLP is Linear + ReLU per layer (upstream uses Conv2d(1x1) + BN + ReLU;
BatchNorm is a separate layer in this project, fold or apply it outside). No `normalize_xyz`.

Shapes: xyz (N, 3), features (N, C) or None, new_xyz (M, 3), float32/float64 (one dtype);
mlp a list of (weight (Co_l, Ci_l), bias (Co_l,) or None) with Ci_1 = 3 * use_xyz + C and
Ci_l = Co_{l-1}; out (M, Co_L) (Co_L = Ci_1 with an empty mlp).

Edge rules:
    - Empty ball (count 0): PointNet++ (pointnet2_batch) groups row 0 for it, the stack version
      zeroes the grouped xyz and features; we take the stack rule: g = 0, so the output is
      MLP(0) (the biases through the ReLUs), not 0, and such a centre sends no gradient to xyz,
      new_xyz or features (its gradient reaches the weights and biases only).
    - Max-pool backward routes to the arg-max over s; ties (e.g. the first-hit padding slots,
      which repeat a point, or empty balls) go to the lowest s (ops.dense.max_pool).
    - ReLU derivative at exactly 0 is 0 (ops.dense.relu).
    - Gradient to xyz: through the relative xyz of the grouped points only; ball membership is
      piecewise constant in xyz (no gradient through `radius` or the choice of neighbours), so the
      gradient is exact away from points at distance exactly `radius`. dnew_xyz = -sum_s drel.
    - M = 0 gives (0, Co) outputs. nsample must be >= 1 (the max-pool needs a non-empty axis).
      N = 0 makes every ball empty.
    - use_xyz=False with features=None is rejected (no input channels).
    - NaN / inf in any input: ValueError naming it; mlp shapes that do not chain: ValueError
      naming `mlp[l]`.
    - Determinism: every reduction is serial or a BLAS GEMM over a fixed layout; the only parallel
      kernel is the ball query (disjoint rows).
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ..checks import InputError, check_float, check_scalar, same_float_dtype
from .ball_query import ball_query
from .dense import linear, linear_backward, max_pool, max_pool_backward, relu, relu_backward
from .fps import furthest_point_sample
from .group import GroupCache, group_points, group_points_backward


class SetAbstractionCache(NamedTuple):
    idx: np.ndarray  # (M, S) int64 ball-query rows
    count: np.ndarray  # (M,) int64 ball-query hits (0 = empty ball)
    empty: np.ndarray  # (M,) bool, count == 0
    xyz_group: Optional[GroupCache]  # None unless use_xyz (and None when N = 0)
    feature_group: Optional[GroupCache]  # None when features is None (or N = 0)
    layers: Tuple[tuple, ...]  # per layer (LinearCache, ReluCache)
    pool: tuple  # PoolCache of the max over S
    n_points: int
    n_channels: int  # C of features (0 when None)
    use_xyz: bool
    has_features: bool
    dtype: np.dtype


class SetAbstractionGrads(NamedTuple):
    dxyz: np.ndarray  # (N, 3) through the relative xyz (zeros when use_xyz is False)
    dfeatures: Optional[np.ndarray]  # (N, C), None when features was None
    dnew_xyz: np.ndarray  # (M, 3)
    dweights: List[np.ndarray]  # per layer (Co, Ci)
    dbiases: List[Optional[np.ndarray]]  # per layer (Co,) or None


def _check_mlp(mlp, ci, dtype):
    if not isinstance(mlp, (tuple, list)):
        raise InputError(f"mlp: expected a list of (weight, bias) pairs, got {type(mlp).__name__}")
    checked = []
    for layer, item in enumerate(mlp):
        if not isinstance(item, (tuple, list)) or len(item) != 2:
            raise InputError(f"mlp[{layer}]: expected a (weight, bias) pair, got {type(item).__name__}")
        w, b = item
        w = check_float(f"mlp[{layer}] weight", w, shape=(None, ci), dtype=dtype)
        if b is not None:
            b = check_float(f"mlp[{layer}] bias", b, shape=(w.shape[0],), dtype=dtype)
        checked.append((w, b))
        ci = w.shape[0]
    return checked


def set_abstraction(xyz: np.ndarray, features: Optional[np.ndarray], new_xyz: np.ndarray, radius: float,
                    nsample: int, mlp: Sequence[Tuple[np.ndarray, Optional[np.ndarray]]], use_xyz: bool = True):
    """One PointNet++ set-abstraction scale around given centres (see the module docstring).

    Args:
        xyz: (N, 3) points.
        features: (N, C) point features or None.
        new_xyz: (M, 3) centres (e.g. xyz[furthest_point_sample(xyz, M)]).
        radius: ball radius (strict: d^2 < r^2).
        nsample: neighbours per ball (>= 1).
        mlp: list of (weight (Co, Ci), bias (Co,) or None), torch Linear layout.
        use_xyz: concatenate the relative xyz before the features.

    Returns:
        out (M, Co_L) and the cache for `set_abstraction_backward` (cache.idx / cache.count hold
        the ball query).
    """
    xyz = check_float("xyz", xyz, shape=(None, 3))
    new_xyz = check_float("new_xyz", new_xyz, shape=(None, 3))
    dtype = same_float_dtype(xyz=xyz, new_xyz=new_xyz)
    if features is not None:
        features = check_float("features", features, shape=(xyz.shape[0], None), dtype=dtype)
    use_xyz = bool(use_xyz)
    if not use_xyz and features is None:
        raise InputError("features: expected an (N, C) array when use_xyz is False (no input channels), got None")
    nsample = int(check_scalar("nsample", nsample, low=1, integer=True))
    c = 0 if features is None else features.shape[1]
    layers_in = _check_mlp(mlp, 3 * use_xyz + c, dtype)

    idx, count = ball_query(xyz, new_xyz, radius, nsample)
    empty = count == 0
    parts = []
    xyz_group = feature_group = None
    M = new_xyz.shape[0]
    if use_xyz:
        if xyz.shape[0]:
            gxyz, xyz_group = group_points(xyz, idx)
            gxyz -= new_xyz[:, None, :]
            gxyz[empty] = 0
        else:  # N = 0: every ball is empty and idx holds no valid row
            gxyz = np.zeros((M, nsample, 3), dtype=dtype)
        parts.append(gxyz)
    if features is not None:
        if xyz.shape[0]:
            gfeat, feature_group = group_points(features, idx)
            gfeat[empty] = 0
        else:
            gfeat = np.zeros((M, nsample, c), dtype=dtype)
        parts.append(gfeat)
    h = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)  # (M, S, Ci)

    layers = []
    for w, b in layers_in:
        h, lin_cache = linear(h, w, b)
        h, relu_cache = relu(h)
        layers.append((lin_cache, relu_cache))
    out, pool = max_pool(h, axis=1)
    return out, SetAbstractionCache(idx, count, empty, xyz_group, feature_group, tuple(layers), pool,
                                    xyz.shape[0], c, use_xyz, features is not None, dtype)


def set_abstraction_backward(dout: np.ndarray, cache: SetAbstractionCache) -> SetAbstractionGrads:
    """Gradients of sum(out * dout) w.r.t. xyz, features, new_xyz and the MLP (SetAbstractionGrads)."""
    M = cache.idx.shape[0]
    dh = max_pool_backward(dout, cache.pool)  # validates dout: (M, Co_L), the cache dtype
    dweights, dbiases = [], []
    for lin_cache, relu_cache in reversed(cache.layers):
        dh = relu_backward(dh, relu_cache)
        dh, dw, db = linear_backward(dh, lin_cache)
        dweights.append(dw)
        dbiases.append(db)
    dweights.reverse()
    dbiases.reverse()
    # forward: g[m, s] = 0 for empty balls
    dh[cache.empty] = 0
    dxyz = np.zeros((cache.n_points, 3), dtype=cache.dtype)
    dnew_xyz = np.zeros((M, 3), dtype=cache.dtype)
    col = 0
    if cache.use_xyz:
        drel = np.ascontiguousarray(dh[..., :3])
        # forward: g[m, s, :3] = xyz[idx[m, s]] - new_xyz[m]
        if cache.xyz_group is not None:  # None when N = 0 (then drel is all zero: every ball empty)
            dxyz += group_points_backward(drel, cache.xyz_group)
        for s in range(drel.shape[1]):  # serial in s: a fixed summation order
            dnew_xyz -= drel[:, s, :]
        col = 3
    dfeatures = None
    if cache.feature_group is not None:
        # forward: g[m, s, 3:] = features[idx[m, s]]
        dfeatures = group_points_backward(np.ascontiguousarray(dh[..., col:]), cache.feature_group)
    elif cache.has_features:
        dfeatures = np.zeros((cache.n_points, cache.n_channels), dtype=cache.dtype)
    return SetAbstractionGrads(dxyz, dfeatures, dnew_xyz, dweights, dbiases)


class SampledSetAbstractionCache(NamedTuple):
    sample_idx: np.ndarray  # (M,) int64 FPS rows of xyz
    sa: SetAbstractionCache


def set_abstraction_sampled(xyz: np.ndarray, features: Optional[np.ndarray], npoint: int, radius: float,
                            nsample: int, mlp: Sequence[Tuple[np.ndarray, Optional[np.ndarray]]],
                            use_xyz: bool = True):
    """FPS to `npoint` centres (ops.fps, from row 0), then `set_abstraction` around them.

    Returns:
        new_xyz (M, 3) = xyz[sample_idx], out (M, Co_L), and the cache (cache.sample_idx).
    """
    sample_idx = furthest_point_sample(xyz, npoint)
    new_xyz = np.ascontiguousarray(xyz[sample_idx])
    out, sa = set_abstraction(xyz, features, new_xyz, radius, nsample, mlp, use_xyz)
    return new_xyz, out, SampledSetAbstractionCache(sample_idx, sa)


def set_abstraction_sampled_backward(dout: np.ndarray, cache: SampledSetAbstractionCache,
                                     dnew_xyz: Optional[np.ndarray] = None) -> SetAbstractionGrads:
    """As `set_abstraction_backward`, with the centres' gradient (and an optional upstream dnew_xyz
    (M, 3) for the returned new_xyz) routed back to their FPS rows of xyz; the FPS choice itself is
    not differentiable. The returned dnew_xyz is the total gradient that reached the centres."""
    grads = set_abstraction_backward(dout, cache.sa)
    dcentres = grads.dnew_xyz
    if dnew_xyz is not None:
        dnew_xyz = check_float("dnew_xyz", dnew_xyz, shape=dcentres.shape, dtype=dcentres.dtype)
        dcentres = dcentres + dnew_xyz
    # forward: new_xyz[m] = xyz[sample_idx[m]]
    dxyz = grads.dxyz + group_points_backward(dcentres[:, None, :],
                                              GroupCache(cache.sample_idx[:, None], cache.sa.n_points,
                                                         cache.sa.dtype))
    return SetAbstractionGrads(dxyz, grads.dfeatures, dcentres, grads.dweights, grads.dbiases)
