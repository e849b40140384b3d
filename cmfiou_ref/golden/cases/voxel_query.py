"""Golden cases of ops.voxel_query and of one models.roi_grid_pool.RoIGridPool forward.

    random_f64 / random_f32   voxel_query on a random sparse grid (2 batches): idx and empty, integer /
                              bool outputs compared exactly. The centres are multiples of 0.25 (exact in
                              binary) and one query sits exactly on the sphere of a voxel (d^2 == r^2 in
                              either dtype: the inclusive rule), one far outside the grid.   exact
    roi_grid_pool_f64         RoIGridPool (eval mode: BN with stored running statistics) on 2 x 2 rois,
                              grid 3, two source levels (strides 2 and 4) with two scales each: the pooled
                              (R, G^3 * C_total) features, grid-point-major as upstream flattens them.
                              Parameters are inputs (in/<upstream state_dict key>). 'envelope' bound: the
                              grid points (cos / sin with the stated ulp allowance), voxel centres, the
                              BLAS 1x1 convs, eval BN, the grouped add, ReLU and max, run in
                              golden.envelope arithmetic; the bound generation asserts that every discrete
                              choice keeps a margin larger than its bound: each grid point's cell (distance
                              of (p - pc_min) / voxel_size to an integer), each ball membership (|d^2 - r^2|
                              for every voxel of the scanned cube), the ReLU signs on the gradient paths
                              and the max gaps between distinct voxels.                       not exact
"""

import math

import numpy as np

from ...models.roi_grid_pool import RoIGridPool
from ...nn.dense_layers import BN_EPS
from ...nn.params import Params
from ...nn.sparse import SparseTensor
from ...ops.voxel_query import voxel_query
from ..bound_models import envelope_bounds
from ..envelope import LIBM_ULPS, Env, broadcast, concat, esum, linear, margin_ok, stack
from ..inputs import bell, sin_cos
from ..registry import register

# ---------------------------------------------------------------------------------------------------
# voxel_query (exact)

_CELL = 0.25


def _compute_query(ins, shape, batch_size, query_range, radius, nsample, **_):
    idx, empty = voxel_query(ins["in/voxel_indices"], ins["in/voxel_xyz"], tuple(shape), batch_size,
                             ins["in/query_coords"], ins["in/query_xyz"], tuple(query_range), radius, nsample)
    return {"out/idx": idx, "out/empty": empty}


def _query_inputs(rng, shape, batch_size, n_sites, n_queries, radius, dtype):
    Z, Y, X = shape
    flat = rng.choice(batch_size * Z * Y * X, size=n_sites, replace=False)
    b, rest = np.divmod(flat, Z * Y * X)
    z, rest = np.divmod(rest, Y * X)
    y, x = np.divmod(rest, X)
    sites = np.stack([b, z, y, x], axis=1).astype(np.int32)
    xyz = np.ascontiguousarray(((sites[:, [3, 2, 1]] + 0.5) * _CELL).astype(dtype))  # multiples of 1/8: exact
    q = rng.uniform(-0.3, np.array([X, Y, Z]) * _CELL + 0.3, size=(n_queries, 3)).astype(dtype)
    qb = rng.integers(0, batch_size, size=n_queries)
    q[0] = xyz[3] + np.array([radius, 0.0, 0.0], dtype)  # exactly on voxel 3's sphere (radius is a multiple of 1/8)
    qb[0] = sites[3, 0]
    q[1] = -5.0  # far outside the grid: an empty ball
    cells = np.floor(q.astype(np.float64) / _CELL).astype(np.int64)
    qc = np.concatenate([qb[:, None], cells[:, ::-1]], axis=1).astype(np.int32)
    return {"in/voxel_indices": sites, "in/voxel_xyz": xyz, "in/query_coords": qc, "in/query_xyz": q}


_QUERY_PARAMS = {"shape": [5, 6, 7], "batch_size": 2, "n_sites": 90, "n_queries": 40, "query_range": [1, 1, 2],
                 "radius": 0.5, "nsample": 5}


@register("voxel_query", "random_f64", seed=41, params=_QUERY_PARAMS, compute=_compute_query)
def _random_f64(rng, shape, batch_size, n_sites, n_queries, radius, **_):
    return _query_inputs(rng, shape, batch_size, n_sites, n_queries, radius, np.float64)


@register("voxel_query", "random_f32", seed=42, dtype="float32", params=_QUERY_PARAMS, compute=_compute_query)
def _random_f32(rng, shape, batch_size, n_sites, n_queries, radius, **_):
    return _query_inputs(rng, shape, batch_size, n_sites, n_queries, radius, np.float32)


# ---------------------------------------------------------------------------------------------------
# RoIGridPool forward (envelope bound)

_POOL_CFG = {"FEATURES_SOURCE": ["x_conv3", "x_conv4"], "GRID_SIZE": 3,
             "POOL_LAYERS": {"x_conv3": {"MLPS": [[4, 4], [4, 3]], "QUERY_RANGES": [[1, 1, 1], [2, 2, 2]],
                                         "POOL_RADIUS": [0.3, 0.5], "NSAMPLE": [4, 6], "POOL_METHOD": "max_pool"},
                             "x_conv4": {"MLPS": [[4, 4], [3, 3]], "QUERY_RANGES": [[1, 1, 1], [1, 2, 2]],
                                         "POOL_RADIUS": [0.6, 0.9], "NSAMPLE": [4, 5], "POOL_METHOD": "max_pool"}}}
_POOL_PARAMS = {"pool_cfg": _POOL_CFG, "input_channels": {"x_conv3": 4, "x_conv4": 4},
                "point_cloud_range": [0.0, -2.0, -1.0, 4.0, 2.0, 1.0], "voxel_size": [0.1, 0.1, 0.1],
                "strides": {"x_conv3": 2, "x_conv4": 4},
                "spatial_shapes": {"x_conv3": [10, 20, 20], "x_conv4": [5, 10, 10]},
                "batch_size": 2, "rois_per_batch": 2}
_SCOPE = "roi_head.roi_grid_pool_layers"


def _build_pool(pool_cfg, input_channels, point_cloud_range, voxel_size, dtype):
    params = Params()
    pool = RoIGridPool(pool_cfg, params.scope("roi_head").scope("roi_grid_pool_layers"), input_channels,
                       point_cloud_range, voxel_size, rng=np.random.default_rng(0), dtype=dtype)
    return params, pool


def _run_pool(ins, pool_cfg, input_channels, point_cloud_range, voxel_size, strides, spatial_shapes, batch_size):
    rois = ins["in/rois"]
    params, pool = _build_pool(pool_cfg, input_channels, point_cloud_range, voxel_size, rois.dtype)
    for n in params.names():
        if f"in/{n}" in ins:
            np.copyto(params[n], ins[f"in/{n}"])
    feats = {k: SparseTensor(ins[f"in/features_{k}"], ins[f"in/indices_{k}"], tuple(spatial_shapes[k]), batch_size)
             for k in pool_cfg["FEATURES_SOURCE"]}
    out, cache = pool.forward(rois, feats, strides, False)
    return pool, out, cache


def _compute_pool(ins, pool_cfg, input_channels, point_cloud_range, voxel_size, strides, spatial_shapes, batch_size,
                  **_):
    _, out, _ = _run_pool(ins, pool_cfg, input_channels, point_cloud_range, voxel_size, strides, spatial_shapes,
                          batch_size)
    return {"out/pooled": out}


def _grid_points_libm(rois, G):
    """(R * G^3, 3) grid points (models.roi_grid_pool.roi_grid_points) with sin / cos from numba's libm
    (golden inputs are CPU-independent), to place voxels near them."""
    r = rois.reshape(-1, 7)
    ii, jj, kk = np.meshgrid(np.arange(G), np.arange(G), np.arange(G), indexing="ij")
    dense = np.stack([ii.reshape(-1), jj.reshape(-1), kk.reshape(-1)], 1).astype(np.float64)
    local = (dense[None] + 0.5) / G * r[:, None, 3:6] - r[:, None, 3:6] / 2
    s, c = sin_cos(r[:, 6])
    gx = local[..., 0] * c[:, None] - local[..., 1] * s[:, None] + r[:, None, 0]
    gy = local[..., 0] * s[:, None] + local[..., 1] * c[:, None] + r[:, None, 1]
    return np.stack([gx, gy, local[..., 2] + r[:, None, 2]], -1).reshape(-1, 3)


def _roi_grid_pool_inputs(rng, pool_cfg, input_channels, point_cloud_range, voxel_size, strides, spatial_shapes,
                          batch_size, rois_per_batch):
    B, Rb, G = batch_size, rois_per_batch, pool_cfg["GRID_SIZE"]
    rois = np.zeros((B, Rb, 7))
    rois[..., 0] = rng.uniform(1.4, 2.6, (B, Rb))
    rois[..., 1] = rng.uniform(-0.5, 0.5, (B, Rb))
    rois[..., 2] = rng.uniform(-0.3, 0.3, (B, Rb))
    rois[..., 3:6] = rng.uniform(0.8, 1.6, (B, Rb, 3))
    rois[..., 6] = rng.uniform(-3.0, 3.0, (B, Rb))
    ins = {"in/rois": rois}
    pts = _grid_points_libm(rois, G)
    bidx = np.repeat(np.arange(B), Rb * G ** 3)
    lo, vs = np.array(point_cloud_range[:3]), np.array(voxel_size)
    for k in pool_cfg["FEATURES_SOURCE"]:
        st, shape = strides[k], np.array(spatial_shapes[k])
        pick = rng.choice(len(pts), size=len(pts) // 3, replace=False)
        cells = np.floor(np.floor((pts[pick] - lo) / vs) / st).astype(np.int64)[:, ::-1]  # z, y, x
        cells = np.clip(cells + rng.integers(-1, 2, cells.shape), 0, shape - 1)
        sites = np.unique(np.concatenate([bidx[pick, None], cells], 1), axis=0)
        ins[f"in/indices_{k}"] = sites[rng.permutation(len(sites))].astype(np.int32)
        ins[f"in/features_{k}"] = bell(rng, (len(sites), input_channels[k]))
    params, _ = _build_pool(pool_cfg, input_channels, point_cloud_range, voxel_size, np.float64)
    for n in params.names():
        a = params[n]
        if n.endswith(".0.weight"):  # a 1x1 conv: (Co, Ci, 1[, 1])
            ins[f"in/{n}"] = bell(rng, a.shape) / math.sqrt(a.shape[1])
        elif n.endswith(".1.weight"):
            ins[f"in/{n}"] = rng.uniform(0.5, 1.5, a.shape)
        elif n.endswith(".1.bias") or n.endswith("running_mean"):
            ins[f"in/{n}"] = rng.uniform(-0.3, 0.3, a.shape)
        elif n.endswith("running_var"):
            ins[f"in/{n}"] = rng.uniform(0.5, 1.5, a.shape)
    return ins


def _env_bn_eval(x: Env, ins, prefix):
    """BN with running statistics: (x - mean) * (1 / sqrt(var + eps)) * weight + bias (ops.batchnorm, eval)."""
    inv = 1.0 / (Env(ins[f"in/{prefix}.running_var"]) + BN_EPS).sqrt()
    return (x - ins[f"in/{prefix}.running_mean"]) * inv * ins[f"in/{prefix}.weight"] + ins[f"in/{prefix}.bias"]


def _grid_points_bound_env(rois, G):
    """Env (M, 3) of models.roi_grid_pool.roi_grid_points: the local offsets, cos / sin (LIBM_ULPS) and the
    rotation plus centre as three-term sums in any order."""
    r = rois.reshape(-1, 7)
    R, G3 = r.shape[0], G ** 3
    ii, jj, kk = np.meshgrid(np.arange(G), np.arange(G), np.arange(G), indexing="ij")
    dense = np.stack([ii.reshape(-1), jj.reshape(-1), kk.reshape(-1)], 1).astype(np.float64)
    size = Env(np.broadcast_to(r[:, None, 3:6], (R, G3, 3)))
    local = (Env(np.broadcast_to(dense[None], (R, G3, 3))) + 0.5) / float(G) * size - size / 2.0
    h = Env(r[:, 6])
    c, s = h.cos(LIBM_ULPS).reshape(R, 1), h.sin(LIBM_ULPS).reshape(R, 1)
    lx, ly, lz = local[..., 0], local[..., 1], local[..., 2]
    centre = [broadcast(Env(r[:, a:a + 1]), (R, G3)) for a in range(3)]
    gx = esum([lx * broadcast(c, (R, G3)), -(ly * broadcast(s, (R, G3))), centre[0]])
    gy = esum([lx * broadcast(s, (R, G3)), ly * broadcast(c, (R, G3)), centre[1]])
    gz = lz + centre[2]
    return stack([gx, gy, gz], axis=-1).reshape(R * G3, 3)


def _bounds_pool(ins, outs, pool_cfg, input_channels, point_cloud_range, voxel_size, strides, spatial_shapes,
                 batch_size, **_):
    pool, _, cache = _run_pool(ins, pool_cfg, input_channels, point_cloud_range, voxel_size, strides, spatial_shapes,
                               batch_size)
    G = pool_cfg["GRID_SIZE"]
    lo, vs = np.array(point_cloud_range[:3]), np.array(voxel_size)
    p = _grid_points_bound_env(ins["in/rois"], G)
    M = p.shape[0]
    t = (p - lo) / vs  # the cell quotient: its floor must not flip
    margin_ok(t.v - np.round(t.v), t.e, "grid point cell ((p - pc_min) / voxel_size near an integer)")
    bidx = np.repeat(np.arange(batch_size), M // batch_size)
    parts = []
    for k, (name, sc_cache) in enumerate(zip(pool_cfg["FEATURES_SOURCE"], cache.sources)):
        st = strides[name]
        sites = ins[f"in/indices_{name}"].astype(np.int64)
        qcell = np.floor(np.floor(t.v) / st).astype(np.int64)[:, ::-1]  # (M, 3) z, y, x
        cv = (Env(sites[:, [3, 2, 1]].astype(np.float64)) + 0.5) * (Env(vs) * float(st)) + lo  # (V, 3)
        lc = pool_cfg["POOL_LAYERS"][name]
        for j, (c, rng_, radius) in enumerate(zip(sc_cache.scales, lc["QUERY_RANGES"], lc["POOL_RADIUS"])):
            pre = f"{_SCOPE}.{k}"
            # ball membership of every voxel of the scanned cube
            r2 = Env(np.float64(radius)) * np.float64(radius)
            for m in range(M):
                cand = np.flatnonzero((sites[:, 0] == bidx[m]) & (np.abs(sites[:, 1:] - qcell[m]) <= rng_).all(1))
                if cand.size:
                    d = cv[cand] - broadcast(p[m:m + 1], (cand.size, 3))
                    d2 = esum([d[:, a] * d[:, a] for a in range(3)])
                    margin_ok(d2.v - r2.v, d2.e + r2.e, f"{name} scale {j} ball membership of grid point {m}")
            idx, empty = c.idx, c.empty
            S = idx.shape[1]
            w_in = ins[f"in/{pre}.mlps_in.{j}.0.weight"]
            f = _env_bn_eval(linear(Env(ins[f"in/features_{name}"]), w_in.reshape(w_in.shape[0], -1)), ins,
                             f"{pre}.mlps_in.{j}.1")
            live = ~empty[:, None, None]
            rel = (cv[idx] - broadcast(p.reshape(M, 1, 3), (M, S, 3))).where(live)
            w_pos = ins[f"in/{pre}.mlps_pos.{j}.0.weight"]
            pos = _env_bn_eval(linear(rel, w_pos.reshape(w_pos.shape[0], -1)), ins, f"{pre}.mlps_pos.{j}.1")
            z = f[idx].where(live) + pos  # (M, S, a)
            h = z.where(z.v > 0)
            arg = np.argmax(h.v, axis=1)  # ties to the lowest sample, as the kernel
            mm, cc = np.meshgrid(np.arange(M), np.arange(h.shape[2]), indexing="ij")
            for m in range(M):
                for ch in range(h.shape[2]):
                    a = arg[m, ch]
                    if h.v[m, a, ch] == 0:  # every sample off: each must stay off
                        margin_ok(z.v[m, :, ch], z.e[m, :, ch], f"{name} scale {j}: ReLU at ({m}, {ch}), all off")
                        continue
                    margin_ok(z.v[m, a, ch], z.e[m, a, ch], f"{name} scale {j}: ReLU of the max at ({m}, {ch})")
                    other = idx[m] != idx[m, a]
                    if not empty[m] and other.any():
                        s2 = np.flatnonzero(other)[np.argmax(h.v[m, other, ch])]
                        margin_ok(h.v[m, a, ch] - h.v[m, s2, ch], z.e[m, a, ch] + z.e[m, s2, ch],
                                  f"{name} scale {j}: max gap at ({m}, {ch})")
            hmax = h[mm, arg, cc]
            w_out = ins[f"in/{pre}.mlps_out.{j}.0.weight"]
            o = _env_bn_eval(linear(hmax, w_out.reshape(w_out.shape[0], -1)), ins, f"{pre}.mlps_out.{j}.1")
            margin_ok(o.v, o.e, f"{name} scale {j}: mlps_out ReLU")
            parts.append(o.where(o.v > 0))
    pooled = concat(parts, axis=1)
    R = ins["in/rois"].shape[0] * ins["in/rois"].shape[1]
    return envelope_bounds({"out/pooled": pooled.reshape(R, -1)},
                           "grid points (cos / sin LIBM_ULPS ulp), voxel centres, BLAS 1x1 convs, eval BN, grouped "
                           "add, ReLU and max over the samples with asserted margins (cells, ball membership, ReLU "
                           "signs, max gaps); first-order running error, any summation order")


register("voxel_query", "roi_grid_pool_f64", op="roi_grid_pool", seed=43, exact=False, params=_POOL_PARAMS,
         compute=_compute_pool, bounds=_bounds_pool)(_roi_grid_pool_inputs)
