"""Voxel RoI grid pooling (Voxel R-CNN's NeighborVoxelSAModuleMSG per source level), as CMF-IoU's RoI head
uses it: `roi_grid_pool_layers` on the raw features and `roi_grid_pool_layers_mm` on the pseudo features
(upstream_spec.md §4.3; pami-zwning/CMF-IOU pcdet/models/roi_heads/cpv_iou_joint_head.py roi_grid_pool /
roi_grid_pool_mm / get_global_grid_points_of_roi / get_dense_grid_points, and pcdet/ops/pointnet2/
pointnet2_stack/voxel_pool_modules.py).

Grid points (`roi_grid_points`): for a RoI (x, y, z, dx, dy, dz, heading) and grid size G, the G^3 cell
centres, grid point g = (i G + j) G + k (torch `nonzero` over a (G, G, G) grid: i slowest; i, j, k index
x, y, z):
    local = ((i, j, k) + 0.5) / G * (dx, dy, dz) - (dx, dy, dz) / 2
    global = (lx cos h - ly sin h + x,  lx sin h + ly cos h + y,  lz + z)       (rotate_points_along_z)

Per source level (FEATURES_SOURCE, stride s from multi_scale_3d_strides, sparse tensor with sites
[b, z, y, x] and features (V, Ci)):
    voxel centres      c_v = (site + 0.5) * voxel_size * s + pc_min      per axis x, y, z (get_voxel_centers)
    query cells        q_m = floor(floor((p_m - pc_min) / voxel_size) / s) per axis (two floor divisions)
    per scale j (MLPS[j] = [a, b], QUERY_RANGES[j], POOL_RADIUS[j], NSAMPLE[j]):
        f    = BN(Conv1d_{Ci->a}(features))                               mlps_in.j (no ReLU), every voxel
        idx  = voxel_query(q_m, p_m; range, radius, nsample)              ops.voxel_query
        rel  = c_{idx[m, s]} - p_m  (0 for an empty ball)                 no gradient (upstream detaches xyz)
        pos  = BN2d(Conv2d_{3->a}(rel))                                   mlps_pos.j over the M x S rows
        h    = max_s relu(f[idx[m, s]] (0 for an empty ball) + pos[m, s])  ops.voxel_query.grouped_relu_max_pool
        out  = ReLU(BN(Conv1d_{a->b}(h)))                                 mlps_out.j
    the level's output: the scales concatenated (sum of b channels)
The sources are concatenated on the channel axis: per grid point (R, G^3, C_total), C_total = sum of b
over sources and scales, in FEATURES_SOURCE order, scales in order.

Flattening (what the shared FC sees): `pooled.view(R, -1)` of the (R, G^3, C_total) tensor, exactly as
upstream's CPVIOUHead and TEDMHead do it before shared_fc_layer_og / _pg (multi_grid_pool_aggregation):
GRID-POINT-MAJOR, column g * C_total + c. (Voxel R-CNN's own VoxelRCNNHead permutes to (R, C, G^3) first,
channel-major; CMF-IoU's heads do not.) Raw 6^3 * 128 = 27648, pseudo 4^3 * 128 = 8192 columns.

Parameters (state_dict keys under the given scope, e.g. `roi_head.roi_grid_pool_layers`), per source k
(FEATURES_SOURCE index) and scale j, registered in upstream's order (all mlps_in, then mlps_pos, then
mlps_out): `k.mlps_in.j.0.weight` (a, Ci, 1), `k.mlps_in.j.1.*` BN1d; `k.mlps_pos.j.0.weight` (a, 3, 1, 1),
`k.mlps_pos.j.1.*` BN2d; `k.mlps_out.j.0.weight` (b, a, 1), `k.mlps_out.j.1.*` BN1d. No conv biases. Init
as upstream's init_weights: kaiming-normal weights, BN weight 1 / bias 0; BN eps 1e-5, momentum 0.1.
Ci = input_channels[source] * FEAT_NUM (FEAT_NUM: upstream's optional key of the _MM section, default 1).

Batches: rois (B, Rb, 7) (batch_dict['rois']); the grid points of rois[b] query only batch b's voxels.
Row order of the output: roi r = b * Rb + i.

Edge rules and decisions:
    - Query cells use floor division, as the spec and torch >= 1.13 do. Upstream's code writes `//` on
      float tensors, which under its pinned torch 1.9.1 rounded toward zero (torch.floor_divide was
      trunc before 1.13): the two differ only for grid points below the range minimum (x < x_min, ...),
      whose cell moves by one; not reproduced.
    - Empty balls: grouped features and relative xyz 0, so h = relu(BN(Conv2d(0))): the mlps_pos BN bias
      (and, in training, its batch statistics) still reach them (upstream_spec §11 item 6).
    - Max-pool ties go to the lowest sample index (ops.voxel_query.grouped_relu_max_pool); the ReLU
      derivative at 0 is 0.
    - Gradients: to each source's features (rows in the tensor's order) and to every parameter; none to
      the rois or the voxel centres (upstream passes them detached / as integer sites).
    - Training mode needs >= 2 voxels per source and >= 2 grid points (BatchNorm batch statistics, as
      torch); eval accepts V = 0 (every ball empty) and R = 0 (a (0, G^3 C_total) output).
    - Only POOL_METHOD max_pool (the configs' only value); MLPS entries must have two widths [a, b].
    - Determinism: voxel_query's parallel loop writes disjoint rows; the pooling scatter and the BN
      reductions are serial; the GEMMs split their outputs only: bit-identical for any thread count.
"""

from __future__ import annotations

from typing import Dict, List, Mapping, NamedTuple

import numpy as np

from ..checks import InputError, check_float, check_generator, check_scalar
from ..nn.dense_layers import BN_EPS, BN_MOMENTUM, BatchNorm, Linear, ReLU, Sequential
from ..nn.params import Scope
from ..nn.sparse import SparseTensor
from ..ops.voxel_query import grouped_relu_max_pool, grouped_relu_max_pool_backward, voxel_query


# ---------------------------------------------------------------------------------------------------
# geometry


def roi_grid_points(rois: np.ndarray, grid_size: int) -> np.ndarray:
    """(R, G^3, 3) global grid points of rois (R, 7) [x, y, z, dx, dy, dz, heading] (module docstring)."""
    rois = check_float("rois", rois, shape=(None, 7))
    G = int(check_scalar("grid_size", grid_size, low=1, integer=True))
    dt = rois.dtype
    ii, jj, kk = np.meshgrid(np.arange(G), np.arange(G), np.arange(G), indexing="ij")
    dense_idx = np.stack([ii.reshape(-1), jj.reshape(-1), kk.reshape(-1)], axis=1).astype(dt)  # (G^3, 3) x, y, z
    size = rois[:, None, 3:6]
    local = (dense_idx[None] + dt.type(0.5)) / dt.type(G) * size - size / dt.type(2)  # (R, G^3, 3)
    c = np.cos(rois[:, 6])[:, None]
    s = np.sin(rois[:, 6])[:, None]
    out = np.empty_like(local)
    out[..., 0] = local[..., 0] * c - local[..., 1] * s + rois[:, None, 0]
    out[..., 1] = local[..., 0] * s + local[..., 1] * c + rois[:, None, 1]
    out[..., 2] = local[..., 2] + rois[:, None, 2]
    return out


def voxel_centers(indices: np.ndarray, stride: int, voxel_size, point_cloud_range, dtype) -> np.ndarray:
    """(V, 3) centres (x, y, z) of sites (V, 4) [b, z, y, x] at `stride`: (site + 0.5) * voxel_size * stride
    + pc_min per axis, in `dtype` (OpenPCDet common_utils.get_voxel_centers)."""
    dt = np.dtype(dtype)
    vs = np.asarray(voxel_size, dt)[:3] * dt.type(stride)
    lo = np.asarray(point_cloud_range, dt)[:3]
    zyx = np.asarray(indices)[:, 1:4]
    return (zyx[:, ::-1].astype(dt) + dt.type(0.5)) * vs + lo


CELL_CLAMP = 2 ** 30


def grid_point_coords(points: np.ndarray, batch_idx: np.ndarray, stride: int, voxel_size,
                      point_cloud_range) -> np.ndarray:
    """(M, 4) int64 [b, z, y, x] cells of points (M, 3) at `stride`: floor(floor((p - pc_min) / voxel_size)
    / stride) per axis, in the points' dtype (two floor divisions, as upstream's two `//`).

    Cells beyond +-CELL_CLAMP (grid points of a box regressed kilometres away, as an early checkpoint's
    refinement can give) are clamped there: ops.voxel_query scans at most 2**20 cells either side, so
    from beyond 2**30 it finds no voxel of any grid either way, and the int64 cast stays defined."""
    dt = points.dtype
    vs = np.asarray(voxel_size, dt)[:3]
    lo = np.asarray(point_cloud_range, dt)[:3]
    cells = np.floor_divide(np.floor_divide(points - lo, vs), dt.type(stride))
    cells = np.clip(cells, -CELL_CLAMP, CELL_CLAMP).astype(np.int64)  # x, y, z
    return np.concatenate([np.asarray(batch_idx, np.int64)[:, None], cells[:, ::-1]], axis=1)


# ---------------------------------------------------------------------------------------------------
# the module


class _Scale(NamedTuple):
    mlps_in: Sequential  # Linear(Ci -> a), BN
    mlps_pos: Sequential  # Linear(3 -> a), BN
    mlps_out: Sequential  # Linear(a -> b), BN, ReLU
    query_range: tuple  # (rz, ry, rx)
    radius: float
    nsample: int
    width: int  # b, the output channels


class _Source(NamedTuple):
    name: str
    in_channels: int
    scales: List[_Scale]


class _ScaleCache(NamedTuple):
    inp: list
    pos: list
    pool: object
    out: list
    idx: np.ndarray  # (M, S) voxel_query rows (for tests and inspection)
    empty: np.ndarray  # (M,)


class _SourceCache(NamedTuple):
    n_voxels: int
    scales: List[_ScaleCache]


class RoIGridPoolCache(NamedTuple):
    n_rois: int
    n_points: int  # M = R * G^3
    sources: List[_SourceCache]


def _cfg_list(cfg, key, where):
    if key not in cfg:
        raise InputError(f"{where}.{key}: missing")
    v = cfg[key]
    if not isinstance(v, (list, tuple)):
        raise InputError(f"{where}.{key}: expected a list, got {v!r}")
    return list(v)


class RoIGridPool:
    """One of upstream's `roi_grid_pool_layers` / `roi_grid_pool_layers_mm` (module docstring).

    Args:
        pool_cfg: the ROI_GRID_POOL (or ROI_GRID_POOL_MM) section: FEATURES_SOURCE, GRID_SIZE,
            POOL_LAYERS.<source>.{MLPS, QUERY_RANGES, POOL_RADIUS, NSAMPLE, POOL_METHOD}[, FEAT_NUM].
        scope: the parameters' scope, e.g. params.scope("roi_head").scope("roi_grid_pool_layers").
        input_channels: source name -> Ci (the backbone's channels of that level).
        point_cloud_range: [x_min, y_min, z_min, x_max, y_max, z_max].
        voxel_size: (vx, vy, vz) of the stride-1 grid.
        rng: Generator for the kaiming-normal weights.
        dtype: float32 or float64 (the features and rois must match it).
    """

    def __init__(self, pool_cfg: Mapping, scope: Scope, input_channels: Mapping[str, int], point_cloud_range,
                 voxel_size, *, rng: np.random.Generator, dtype=np.float32):
        check_generator("rng", rng)
        self.dtype = np.dtype(dtype)
        where = "pool_cfg"
        sources = _cfg_list(pool_cfg, "FEATURES_SOURCE", where)
        if not sources:
            raise InputError(f"{where}.FEATURES_SOURCE: expected at least one source level, got []")
        self.grid_size = int(check_scalar(f"{where}.GRID_SIZE", pool_cfg.get("GRID_SIZE"), low=1, integer=True))
        feat_num = int(check_scalar(f"{where}.FEAT_NUM", pool_cfg.get("FEAT_NUM", 1), low=1, integer=True))
        pcr = np.asarray(point_cloud_range, np.float64)
        vs = np.asarray(voxel_size, np.float64)
        if pcr.shape != (6,) or vs.shape != (3,) or not (vs > 0).all():
            raise InputError(f"point_cloud_range / voxel_size: expected 6 numbers and 3 positive sizes, got "
                             f"{list(point_cloud_range)} and {list(voxel_size)}")
        self.point_cloud_range = [float(v) for v in pcr]
        self.voxel_size = [float(v) for v in vs]
        layers = pool_cfg.get("POOL_LAYERS") or {}
        self.sources: List[_Source] = []
        for k, name in enumerate(sources):
            w = f"{where}.POOL_LAYERS.{name}"
            if name not in layers:
                raise InputError(f"{w}: missing (one entry per FEATURES_SOURCE)")
            if name not in input_channels:
                raise InputError(f"input_channels: expected a width for {name!r}, got keys {sorted(input_channels)}")
            ci = int(check_scalar(f"input_channels[{name!r}]", input_channels[name], low=1, integer=True)) * feat_num
            lc = layers[name]
            mlps = _cfg_list(lc, "MLPS", w)
            ranges = _cfg_list(lc, "QUERY_RANGES", w)
            radii = _cfg_list(lc, "POOL_RADIUS", w)
            nsamples = _cfg_list(lc, "NSAMPLE", w)
            if not (len(mlps) == len(ranges) == len(radii) == len(nsamples)) or not mlps:
                raise InputError(f"{w}: expected MLPS, QUERY_RANGES, POOL_RADIUS, NSAMPLE of one equal, non-zero "
                                 f"length, got {len(mlps)}, {len(ranges)}, {len(radii)}, {len(nsamples)}")
            method = lc.get("POOL_METHOD", "max_pool")
            if method != "max_pool":
                raise InputError(f"{w}.POOL_METHOD: only 'max_pool' is implemented, got {method!r}")
            for j, spec in enumerate(mlps):
                if not isinstance(spec, (list, tuple)) or len(spec) != 2:
                    raise InputError(f"{w}.MLPS[{j}]: expected two widths [a, b] (mlps_in/pos -> a, "
                                     f"mlps_out -> b), got {spec!r}")
                if len(ranges[j]) != 3:
                    raise InputError(f"{w}.QUERY_RANGES[{j}]: expected [z_range, y_range, x_range], got {ranges[j]!r}")
            s = scope.scope(str(k))
            kw = dict(rng=rng, init="kaiming_normal", dtype=self.dtype)
            bn = dict(eps=BN_EPS, momentum=BN_MOMENTUM, dtype=self.dtype)
            # registration order = upstream's state_dict order: every mlps_in, then mlps_pos, then mlps_out
            ins, poss, outs = [], [], []
            for j, (a, _b) in enumerate(mlps):
                sc = s.scope(f"mlps_in.{j}")
                ins.append(Sequential([Linear(sc, "0", ci, int(a), bias=False, weight_shape=(int(a), ci, 1), **kw),
                                       BatchNorm(sc, "1", int(a), **bn)]))
            for j, (a, _b) in enumerate(mlps):
                sc = s.scope(f"mlps_pos.{j}")
                poss.append(Sequential([Linear(sc, "0", 3, int(a), bias=False, weight_shape=(int(a), 3, 1, 1), **kw),
                                        BatchNorm(sc, "1", int(a), **bn)]))
            for j, (a, b) in enumerate(mlps):
                sc = s.scope(f"mlps_out.{j}")
                outs.append(Sequential([Linear(sc, "0", int(a), int(b), bias=False, weight_shape=(int(b), int(a), 1),
                                               **kw),
                                        BatchNorm(sc, "1", int(b), **bn), ReLU()]))
            scales = [_Scale(ins[j], poss[j], outs[j], tuple(int(r) for r in ranges[j]),
                             float(check_scalar(f"{w}.POOL_RADIUS[{j}]", radii[j], low=0.0)),
                             int(check_scalar(f"{w}.NSAMPLE[{j}]", nsamples[j], low=1, integer=True)), int(mlps[j][1]))
                      for j in range(len(mlps))]
            self.sources.append(_Source(name, ci, scales))
        self.out_channels = sum(sc.width for src in self.sources for sc in src.scales)
        self.num_features = self.grid_size ** 3 * self.out_channels  # the shared FC's input width

    # ---- forward -------------------------------------------------------------------------
    def _check_source(self, src: _Source, features, strides, batch_size):
        if src.name not in features:
            raise InputError(f"features: expected a SparseTensor for {src.name!r}, got keys {sorted(features)}")
        sp = features[src.name]
        if not isinstance(sp, SparseTensor) or sp.ndim != 3:
            raise InputError(f"features[{src.name!r}]: expected a 3-D SparseTensor, got {sp!r}")
        check_float(f"features[{src.name!r}].features", sp.features, shape=(None, src.in_channels), dtype=self.dtype)
        if sp.batch_size != batch_size:
            raise InputError(f"features[{src.name!r}]: expected batch_size {batch_size} (rois.shape[0]), "
                             f"got {sp.batch_size}")
        if src.name not in strides:
            raise InputError(f"strides: expected the stride of {src.name!r}, got keys {sorted(strides)}")
        stride = int(check_scalar(f"strides[{src.name!r}]", strides[src.name], low=1, integer=True))
        return sp, stride

    def forward(self, rois: np.ndarray, features: Mapping[str, SparseTensor], strides: Mapping[str, int],
                training: bool = False):
        """Pool every RoI's grid.

        Args:
            rois: (B, Rb, 7) float, the module's dtype.
            features: source name -> SparseTensor (V, Ci) (extra levels are ignored).
            strides: source name -> stride of that level (multi_scale_3d_strides).
            training: BN batch statistics (and running-statistics updates) when True.

        Returns:
            pooled (B * Rb, G^3 * C_total), grid-point-major (module docstring), and the cache for backward.
        """
        rois = check_float("rois", rois, shape=(None, None, 7), dtype=self.dtype)
        B, Rb = rois.shape[:2]
        R = B * Rb
        G3 = self.grid_size ** 3
        M = R * G3
        training = bool(training)
        if training and M < 2:
            raise InputError(f"rois: training needs >= 2 grid points (BatchNorm batch statistics), got {R} rois "
                             f"x {G3} points")
        grid = roi_grid_points(rois.reshape(R, 7), self.grid_size).reshape(M, 3)
        batch_idx = np.repeat(np.arange(B, dtype=np.int64), Rb * G3)
        outs, caches = [], []
        for src in self.sources:
            sp, stride = self._check_source(src, features, strides, B)
            V = sp.indices.shape[0]
            if training and V < 2:
                raise InputError(f"features[{src.name!r}]: training needs >= 2 voxels (BatchNorm batch statistics), "
                                 f"got {V}")
            vxyz = voxel_centers(sp.indices, stride, self.voxel_size, self.point_cloud_range, self.dtype)
            qc = grid_point_coords(grid, batch_idx, stride, self.voxel_size, self.point_cloud_range)
            scale_caches = []
            for sc in src.scales:
                f, c_in = sc.mlps_in.forward(sp.features, training)
                idx, empty = voxel_query(sp.indices, vxyz, sp.spatial_shape, B, qc, grid, sc.query_range, sc.radius,
                                         sc.nsample)
                S = sc.nsample
                live = ~empty
                rel = np.zeros((M, S, 3), self.dtype)
                rel[live] = vxyz[idx[live]] - grid[live, None, :]
                pos, c_pos = sc.mlps_pos.forward(rel.reshape(M * S, 3), training)
                h, c_pool = grouped_relu_max_pool(f, idx, empty, pos.reshape(M, S, pos.shape[1]))
                out, c_out = sc.mlps_out.forward(h, training)
                outs.append(out)
                scale_caches.append(_ScaleCache(c_in, c_pos, c_pool, c_out, idx, empty))
            caches.append(_SourceCache(V, scale_caches))
        pooled = np.concatenate(outs, axis=1)
        # (M, C_total) = (R, G^3, C_total) row-major, viewed (R, G^3 * C_total): upstream's pooled.view(R, -1)
        return pooled.reshape(R, G3 * self.out_channels), RoIGridPoolCache(R, M, caches)

    # ---- backward ------------------------------------------------------------------------
    def backward(self, d_pooled: np.ndarray, cache: RoIGridPoolCache) -> Dict[str, np.ndarray]:
        """Gradients of the sources' features: name -> (V, Ci) (rows in the tensor's order); parameter
        gradients accumulate in Params.grads. No gradient to the rois or the voxel centres."""
        G3 = self.grid_size ** 3
        d = check_float("d_pooled", d_pooled, shape=(cache.n_rois, G3 * self.out_channels), dtype=self.dtype)
        d = d.reshape(cache.n_points, self.out_channels)
        col = 0
        grads = {}
        for src, scache in zip(self.sources, cache.sources):
            dfeat = np.zeros((scache.n_voxels, src.in_channels), self.dtype)
            for sc, c in zip(src.scales, scache.scales):
                d_out = np.ascontiguousarray(d[:, col:col + sc.width])
                col += sc.width
                # forward: out = ReLU(BN(Conv1d(h)))
                dh = sc.mlps_out.backward(d_out, c.out)
                # forward: h = max_s relu(f[idx] + pos)
                df, dpos = grouped_relu_max_pool_backward(dh, c.pool)
                # forward: pos = BN2d(Conv2d(rel)); rel carries no gradient (upstream detaches xyz)
                sc.mlps_pos.backward(dpos.reshape(-1, dpos.shape[2]), c.pos)
                # forward: f = BN(Conv1d(features)); the scales' contributions add in scale order
                dfeat += sc.mlps_in.backward(df, c.inp)
            grads[src.name] = dfeat
        return grads


__all__ = ["RoIGridPool", "RoIGridPoolCache", "grid_point_coords", "roi_grid_points", "voxel_centers"]
