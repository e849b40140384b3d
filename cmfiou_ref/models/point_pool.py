"""Point-aware pooling of the RoI head (paper §III-B/§III-C, upstream_spec.md §5): crop, CPConvs, and the
raw (PostPointNet) and pseudo (RoIAwarePool3d + fc_pseudo_pp) paths, with their hand-written backward.

Upstream: pami-zwning/CMF-IOU `cpv_iou_joint_head.py` (roicrop3d_gpu, roiaware_pool, the point-aware
part of multi_grid_pool_aggregation), `refinement_head_utils.py` (PointNet, CPConvs) and
`ops/roiaware_pool3d/roiaware_pool3d_utils.py` (PointNetFeatureExtractor, PostPointNet, RoIAwarePool3d).

Data flow of one `PointPool.forward(rois (B, Rb, 7), points)`, R = B * Rb RoIs, global RoI index
g = b * Rb + k:
  1. crop (`crop_points`): per sample b, every point inside an ENLARGED RoI (dx, dy, dz += POOL_EXTRA_WIDTH
     (0.2, 0.2, 0.6), i.e. half of it on each side) is kept ONCE, for the FIRST (lowest index) RoI of
     its sample containing it (upstream points_in_boxes_gpu, ops.roiaware_pool3d.points_in_boxes_first;
     the paper's Eq. 5 gives each point one proposal index); later overlapping RoIs never see it in
     steps 2-3. Kept points are listed sample-major, then in input order (K points). Their features,
     upstream's 9 columns (CROP_FIELDS):
        [x', y', z', r, g, b, u, v, depth],  (x', y', z') = R(-h) (xyz - roi centre)  (canonical frame of
        the RoI, not enlarged), depth = |xyz| / DEPTH_NORMALIZER - 0.5 (LiDAR-frame norm),
     with r, g, b, u, v from our layout [x y z u v r g b tag] (raw points carry 0 there, as upstream's
     raw points; the tag is not used).
  2. raster and neighbours (ops.local_agg): raw points on the per-RoI BEV raster (`bev_cells`: 400 x 400
     px per RoI at 40 px/m of the canonical x, y, rows offset by g * 400), pseudo points on the per-RoI
     image raster (`image_cells`: col u, row v + g * 400, width 1400). For the pseudo path upstream also
     writes the clamped values back into the features: u <- clip(u, 3, 1396), v <- clip(v + g * 400, 3,
     R * 400 - 4) (floats, before the truncation to cells); the raw features keep u, v. The taps of
     KERNEL_TYPE (coords_5x5_dilate: 9 taps, the 3 x 3 window at dilation 2; coords_3x3; coords_5x5 /
     coords_7x7: the dense windows) give each point M neighbours: the owner (lowest point index) of
     the cell at each tap, and the point ITSELF where that cell is empty (upstream CPConvs replaces the
     empty index 0 by the point's own row).
  3. CPConvs (scope cpconvs_layer / cpconvs_layer_mm), upstream's rows: a zero row is prepended (row 0,
     upstream's "empty" index), so every array below has K + 1 rows; row 0 only gathers itself but
     takes part in every BatchNorm's batch statistics, exactly as upstream.
        d[n, t]   = F[nbr[n, t], c] - F[n, c] for c in (x', y', z', u, v, depth)   (6; raw differences)
        f0[n]     = [x'/|x'|, y'/|y'|, z'/|z'|, r/255, g/255, b/255]   (|.| the L2 norm of the column over
                    all K + 1 rows, floored at 1e-12, torch normalize(dim=0); upstream also normalises
                    u, v, depth but never reads them: skipped)
        stage s = 1, 2, 3 with widths w = 12, 24, 48, x_1 = f0:
            a = fea_s(x_s) (K+1, w);  q[n, t] = a[nbr[n, t]] * wgt_s(d[n, t]) (K+1, M, w)
            x_{s+1} = fus_s(q flattened tap-major, M * w)
        PointNet(ci, co) (fea, wgt, fus) = Conv1d_1x1(ci, co) (bias), BN, ReLU, Conv1d_1x1(co, co), BN
        out = [x_4 (48), x_3 (24), x_2 (12), f0 (6)] = 90 channels (NUM_FEATURES_RAW); row 0 dropped.
  4a. raw path (scope roiaware_pool3d_layer = upstream PostPointNet): per RoI g its own points (step 1,
     in crop order), NUM_POINTS (s) of them chosen by furthest point sampling on the LiDAR-frame xyz
     (ops.fps, start at the RoI's first point, ties to the lowest index); a RoI with 0 < n <= s points
     draws s of them uniformly WITH replacement from the forward's Generator (upstream's rule, also for
     n = s; small_rule="paper" uses FPS at n = s: the paper's "fewer than s"); a RoI with NO point gets
     an all-zero row, which still goes through the MLP (upstream). Flattened point-major (sample j,
     channel c at j * 90 + c, upstream's view(1, -1)), then
        feature_extractor: fc1 (s*90 -> CHANNEL_MID[1]) bn1 ReLU fc2 (-> CHANNEL_MID[1]) bn2 ReLU
                           fc3 (-> CHANNEL_MID[0]) bn3
        fc1 (CHANNEL_MID[0] -> CHANNEL_MID[1]) bn1 ReLU fc2 (-> OUTPUT_DIM) bn2 ReLU  -> (R, OUTPUT_DIM)
  4b. pseudo path: per sample, ops.roiaware_pool3d (the NOT enlarged RoIs, POOL_SIZE^3 voxels,
     MAX_POINTS_PER_VOXEL slots, POOL_METHOD) of the sample's cropped points (LiDAR xyz, 90-ch features):
     each RoI re-tests every cropped point of its sample, so here a point can be pooled by several
     RoIs, and points of the enlargement margin are not pooled. Flattened (x, y, z, channel) row-major
     (upstream view(B * N, -1)), then fc_pseudo_pp = Linear(P^3 * 90 -> 2 SHARED_FC[0], no bias) BN ReLU
     Dropout(DP_RATIO) Linear(-> 2 SHARED_FC[1], no bias) BN ReLU (keys 0, 1, 4, 5) -> (R, 2 SHARED_FC[-1]).
Backward: parameter gradients only (accumulated in Params.grads). The points are data and the RoIs are
detached (upstream computes the crop under no_grad), so no gradient leaves the module.

Initialisation and BatchNorm: upstream's init_weights does not touch these modules, so every Conv1d /
Linear has torch's default init (kaiming-uniform a = sqrt(5), bias U(+-1/sqrt(fan_in)); fc_pseudo_pp has no
bias); every BatchNorm has eps 1e-5, momentum 0.1 (upstream_state_dict/README.md).

Decisions where upstream is ambiguous or buggy (ours by default, documented):
  - raster cell shared by several points: the lowest point index owns it (ops.local_agg); upstream's
    `image[idx] = index` scatter leaves the winner to the device.
  - upstream picks the raw path's taps from ROI_POINT_POOL_MM.KERNEL_TYPE and the pseudo path's from
    ROI_POINT_POOL.KERNEL_TYPE (swapped); each path here reads its own section (the shipped configs
    give coords_5x5_dilate to both, so nothing changes).
  - batch > 1, raw path: upstream's PostPointNet compares the GLOBAL RoI index b * Rb + k with
    range(Rb), so every RoI of samples b >= 1 gets the all-zero row; here each RoI gets its own points.
  - a sample without points: upstream feeds one fake zero point; the result is the same as empty.
    No cropped point at all: CPConvs is skipped (its BatchNorms are not run; upstream fails in
    training there) and every RoI gets the empty-RoI features.
  - upstream writes `bev_view.png` on every raw-path call: not reproduced.
  - raw points with |x'| or |y'| > 5 m (RoIs longer than ~10 m) are clamped onto the raster's border
    and may share cells there (upstream's `assert abs(xy).all() < 5` is vacuous), as upstream.
  - the pseudo output width is 2 * SHARED_FC[-1] (upstream's fc_pseudo_pp), not OUTPUT_DIM; the two are
    equal in every shipped config, which is what `shared_fc=None` assumes (widths [OUTPUT_DIM] * 2).
  - CPConvs always outputs 90 channels (48 + 24 + 12 + 6); NUM_FEATURES_RAW must be 90. USE_ROI_AWARE_POOL
    and NUM_FEATURES are not read (upstream does not use them either); the raw path ignores POOL_SIZE /
    MAX_POINTS_PER_VOXEL / POOL_METHOD and the pseudo path NUM_POINTS / CHANNEL_MID, as upstream.

Determinism: the crop, rasters, FPS and pooling are deterministic numba / numpy code; randomness (the
small-RoI draws and Dropout) comes only from the Generator given to forward: bit-identical results for
any NUMBA_NUM_THREADS.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Optional, Sequence

import numpy as np

from ..checks import InputError, check_array, check_float, check_generator, check_scalar
from ..conventions import POINT_FEATURE_FIELDS
from ..nn.dense_layers import BN_EPS, BN_MOMENTUM, BatchNorm, Linear, ReLU, Sequential, fc_layers
from ..nn.params import Scope
from ..ops.fps import SMALL_RULES, furthest_point_sample_segmented
from ..ops.group import group_points, group_points_backward
from ..ops.local_agg import (IMAGE_HEIGHT, IMAGE_WIDTH, CLAMP_MARGIN, TAPS_3X3_RING, TAPS_5X5_DILATE, bev_cells,
                             image_cells, raster_neighbors, taps_dense)
from ..ops.roiaware_pool3d import points_in_boxes_first, roiaware_pool3d, roiaware_pool3d_backward

CROP_FIELDS = ("x_canonical", "y_canonical", "z_canonical", "r", "g", "b", "u", "v", "depth")
WEIGHT_COLUMNS = (0, 1, 2, 6, 7, 8)  # x', y', z', u, v, depth: the weight nets' neighbour differences
CPCONV_WIDTHS = (12, 24, 48)
CPCONV_OUT = sum(CPCONV_WIDTHS) + 6  # 90
_L2_EPS = 1e-12  # torch.nn.functional.normalize
# ROI_HEAD.DP_RATIO of upstream CMF-IOU.yaml (and of every shipped config), used for fc_pseudo_pp when the
# caller does not pass dp_ratio; it also fixes the Sequential indices 0, 1, 4, 5 of the state_dict
UPSTREAM_DP_RATIO = 0.01
_F = {name: i for i, name in enumerate(POINT_FEATURE_FIELDS)}


def kernel_taps(kernel_type: str) -> np.ndarray:
    """The (M, 2) [drow, dcol] taps of a KERNEL_TYPE (see the module docstring)."""
    if kernel_type == "coords_5x5_dilate":
        return np.array(TAPS_5X5_DILATE)
    if kernel_type == "coords_3x3":
        return np.array(TAPS_3X3_RING)
    if kernel_type == "coords_5x5":
        return taps_dense(5)
    if kernel_type == "coords_7x7":
        return taps_dense(7)
    raise InputError(f"KERNEL_TYPE: expected coords_3x3, coords_5x5_dilate, coords_5x5 or coords_7x7, "
                     f"got {kernel_type!r}")


# --------------------------------------------------------------------------- crop

class PointCrop(NamedTuple):
    point_index: np.ndarray  # (K,) int64 rows of the input points
    batch_index: np.ndarray  # (K,) int64 sample of each kept point
    roi_index: np.ndarray  # (K,) int64 global RoI b * Rb + k
    xyz: np.ndarray  # (K, 3) LiDAR-frame coordinates (upstream points_coords_src)
    features: np.ndarray  # (K, 9) CROP_FIELDS (pseudo path: u, v already clamped / offset)
    cells: np.ndarray  # (K, 2) int64 raster [row, col]
    n_rois: int  # R = B * Rb
    sample_slices: tuple  # per sample b, (start, stop) of its rows (the crop is sample-major)


def _split_points(points, points_batch, B, dtype):
    """(points (N, 9) in `dtype`, batch (N,) int64) from the three accepted forms (see PointPool.forward)."""
    nf = len(POINT_FEATURE_FIELDS)
    if isinstance(points, (list, tuple)):
        if points_batch is not None:
            raise InputError("points_batch: expected None when points is a list per sample")
        if len(points) != B:
            raise InputError(f"points: expected one array per sample ({B}), got {len(points)}")
        arrs = [check_float(f"points[{b}]", p, shape=(None, nf)) for b, p in enumerate(points)]
        batch = (np.concatenate([np.full(len(p), b, np.int64) for b, p in enumerate(arrs)]) if arrs
                 else np.zeros(0, np.int64))
        pts = np.concatenate([p.astype(dtype) for p in arrs], axis=0) if arrs else np.zeros((0, nf), dtype)
        return pts, batch
    points = check_float("points", points, shape=(None, None))
    if points.shape[1] == nf + 1:  # OpenPCDet batch layout [batch, x, y, z, ...]
        if points_batch is not None:
            raise InputError("points_batch: expected None when points carries the batch column (N, 10)")
        bcol = points[:, 0]
        if bcol.size and (np.any(bcol != np.round(bcol)) or bcol.min() < 0 or bcol.max() >= B):
            raise InputError(f"points[:, 0]: expected integer batch indices in [0, {B}), got "
                             f"{bcol.min()} .. {bcol.max()}")
        return points[:, 1:].astype(dtype), bcol.astype(np.int64)
    if points.shape[1] != nf:
        raise InputError(f"points: expected shape (N, {nf}) [x y z u v r g b tag] or (N, {nf + 1}) with a "
                         f"leading batch column, got {tuple(points.shape)}")
    if points_batch is None:
        if B != 1:
            raise InputError(f"points_batch: needed for a batch of {B} samples")
        return points.astype(dtype), np.zeros(points.shape[0], np.int64)
    batch = check_array("points_batch", points_batch, shape=(points.shape[0],), kind="iu")
    if batch.size and (batch.min() < 0 or batch.max() >= B):
        raise InputError(f"points_batch: expected values in [0, {B}), got {batch.min()} .. {batch.max()}")
    return points.astype(dtype), batch.astype(np.int64)


def crop_points(rois: np.ndarray, points: np.ndarray, points_batch: np.ndarray, extra_width: Sequence[float],
                depth_normalizer: float, *, image_raster: bool) -> PointCrop:
    """Steps 1-2 of the module docstring: the points of each RoI, their features and raster cells.

    Args:
        rois: (B, Rb, 7) float RoIs (LiDAR frame).
        points: (N, 9) points [x y z u v r g b tag] of rois' dtype.
        points_batch: (N,) int64 sample of each point, in [0, B).
        extra_width: POOL_EXTRA_WIDTH (3,), added to (dx, dy, dz) for the crop.
        depth_normalizer: DEPTH_NORMALIZER.
        image_raster: True for pseudo points (image raster; u, v clamped / offset in the features),
            False for raw points (BEV raster).
    Not differentiable (index selection and data features).
    """
    B, Rb = rois.shape[0], rois.shape[1]
    dt = rois.dtype.type
    R = B * Rb
    ew = np.asarray(extra_width, dtype=rois.dtype)
    keep_rows, keep_roi, slices = [], [], []
    start = 0
    for b in range(B):
        rows = np.flatnonzero(points_batch == b)
        if rows.size and Rb:
            big = rois[b].copy()
            big[:, 3:6] += ew
            box = points_in_boxes_first(np.ascontiguousarray(points[rows, 0:3]), big)
            inside = box >= 0
            rows, box = rows[inside], box[inside]
        else:
            rows, box = rows[:0], np.zeros(0, np.int64)
        keep_rows.append(rows)
        keep_roi.append(box + b * Rb)
        slices.append((start, start + rows.size))
        start += rows.size
    rows = np.concatenate(keep_rows) if keep_rows else np.zeros(0, np.int64)
    roi = np.concatenate(keep_roi).astype(np.int64) if keep_roi else np.zeros(0, np.int64)
    batch = np.repeat(np.arange(B, dtype=np.int64), [s1 - s0 for s0, s1 in slices]) if B else roi
    xyz = points[rows, 0:3]
    r = rois.reshape(R, 7)[roi]
    cosa, sina = np.cos(-r[:, 6]), np.sin(-r[:, 6])
    sx, sy = xyz[:, 0] - r[:, 0], xyz[:, 1] - r[:, 1]
    feats = np.empty((rows.size, len(CROP_FIELDS)), dtype=rois.dtype)
    # upstream rotate_points_along_z(p, -heading): x' = x cos a - y sin a, y' = x sin a + y cos a, a = -h
    feats[:, 0] = sx * cosa + sy * (-sina)
    feats[:, 1] = sx * sina + sy * cosa
    feats[:, 2] = xyz[:, 2] - r[:, 2]
    feats[:, 3] = points[rows, _F["r"]]
    feats[:, 4] = points[rows, _F["g"]]
    feats[:, 5] = points[rows, _F["b"]]
    feats[:, 6] = points[rows, _F["u"]]
    feats[:, 7] = points[rows, _F["v"]]
    norm = np.sqrt(xyz[:, 0] * xyz[:, 0] + xyz[:, 1] * xyz[:, 1] + xyz[:, 2] * xyz[:, 2])
    feats[:, 8] = norm / dt(depth_normalizer) - dt(0.5)
    n_rois = max(R, 1)
    if image_raster:
        cells = image_cells(feats[:, 6:8], roi, n_rois)
        # upstream writes the offset and clamped (not yet truncated) u, v back into the features
        feats[:, 7] = np.clip(feats[:, 7] + (roi * IMAGE_HEIGHT).astype(rois.dtype), dt(CLAMP_MARGIN),
                              dt(n_rois * IMAGE_HEIGHT - 1 - CLAMP_MARGIN))
        feats[:, 6] = np.clip(feats[:, 6], dt(CLAMP_MARGIN), dt(IMAGE_WIDTH - 1 - CLAMP_MARGIN))
    else:
        cells = bev_cells(feats[:, 0:2], roi, n_rois)
    return PointCrop(rows, batch, roi, np.ascontiguousarray(xyz), feats, cells, R, tuple(slices))


def neighbor_table(cells: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """Upstream CPConvs' (K + 1, M) neighbour rows: row 0 the zero row (gathers itself), row n + 1 for
    crop point n: 1 + the owner of each tap's cell, or n + 1 itself where that cell is empty."""
    nbr = raster_neighbors(cells, taps)
    K, M = nbr.shape
    own = np.arange(1, K + 1, dtype=np.int64)[:, None]
    full = np.zeros((K + 1, M), dtype=np.int64)
    full[1:] = np.where(nbr < 0, own, nbr + 1)
    return full


# --------------------------------------------------------------------------- CPConvs

class _PointNet:
    """CPConvs' PointNet(ci, co): conv1 (1x1, bias), bn1, ReLU, conv2, bn2 on rows (keys conv1, conv2, bn1, bn2)."""

    def __init__(self, scope: Scope, ci: int, co: int, rng, dtype):
        # registration order = upstream's module order: conv1, conv2, bn1, bn2
        kw = dict(bias=True, rng=rng, init="torch", dtype=dtype)
        conv1 = Linear(scope, "conv1", ci, co, weight_shape=(co, ci, 1), **kw)
        conv2 = Linear(scope, "conv2", co, co, weight_shape=(co, co, 1), **kw)
        bn1 = BatchNorm(scope, "bn1", co, eps=BN_EPS, momentum=BN_MOMENTUM, dtype=dtype)
        bn2 = BatchNorm(scope, "bn2", co, eps=BN_EPS, momentum=BN_MOMENTUM, dtype=dtype)
        self.seq = Sequential([conv1, bn1, ReLU(), conv2, bn2])

    def forward(self, x, training):
        return self.seq.forward(x, training)

    def backward(self, dy, cache):
        return self.seq.backward(dy, cache)


class _CPConvsCache(NamedTuple):
    nbr: np.ndarray  # (K + 1, M)
    stages: list  # per stage (fea cache, group cache, wgt cache, fus cache, gathered a, weights)


class CPConvs:
    """Upstream CPConvs on the (K + 1)-row layout (step 3 of the module docstring)."""

    def __init__(self, scope: Scope, n_taps: int, rng, dtype):
        self.n_taps = int(n_taps)
        self.stages = []
        ci = 6
        for s, w in enumerate(CPCONV_WIDTHS, start=1):
            fea = _PointNet(scope.scope(f"pointnet{s}_fea"), ci, w, rng, dtype)
            wgt = _PointNet(scope.scope(f"pointnet{s}_wgt"), len(WEIGHT_COLUMNS), w, rng, dtype)
            fus = _PointNet(scope.scope(f"pointnet{s}_fus"), self.n_taps * w, w, rng, dtype)
            self.stages.append((fea, wgt, fus, w))
            ci = w

    @staticmethod
    def inputs(features: np.ndarray, nbr: np.ndarray):
        """(f0 (K+1, 6), d ((K+1) * M, 6)) from the (K+1, 9) crop features (zero row first) and the table."""
        cols = list(WEIGHT_COLUMNS)
        sub = features[:, cols]
        d = (sub[nbr] - sub[:, None, :]).reshape(-1, len(cols))
        f0 = features[:, 0:6].copy()
        f0[:, 3:6] /= features.dtype.type(255)
        norm = np.sqrt(np.sum(f0[:, 0:3] * f0[:, 0:3], axis=0))
        f0[:, 0:3] /= np.maximum(norm, features.dtype.type(_L2_EPS))
        return f0, d

    def forward(self, features: np.ndarray, nbr: np.ndarray, training: bool):
        """features (K+1, 9), nbr (K+1, M) -> out (K+1, 90) and the cache."""
        n1, M = nbr.shape
        f0, d = self.inputs(features, nbr)
        x = f0
        outs, caches = [], []
        for fea, wgt, fus, w in self.stages:
            a, c_fea = fea.forward(x, training)
            g, c_grp = group_points(a, nbr)
            wv, c_wgt = wgt.forward(d, training)
            wv = wv.reshape(n1, M, w)
            q = (g * wv).reshape(n1, M * w)  # tap-major: column t * w + c
            x, c_fus = fus.forward(q, training)
            outs.append(x)
            caches.append((c_fea, c_grp, c_wgt, c_fus, g, wv))
        out = np.concatenate(outs[::-1] + [f0], axis=1)
        return out, _CPConvsCache(nbr, caches)

    def backward(self, dout: np.ndarray, cache: _CPConvsCache) -> None:
        n1, M = cache.nbr.shape
        widths = CPCONV_WIDTHS
        # forward: out = [x_3, x_2, x_1, f0]; f0 is data
        ends = np.cumsum((0,) + widths[::-1])
        d_out = {2 - i: dout[:, ends[i]:ends[i + 1]] for i in range(3)}  # stage s -> d (its output)
        dx = d_out[2].copy()
        for s in (2, 1, 0):
            fea, wgt, fus, w = self.stages[s]
            c_fea, c_grp, c_wgt, c_fus, g, wv = cache.stages[s]
            # forward: x = fus(q), q[n, t * w + c] = g[n, t, c] * wv[n, t, c]
            dq = fus.backward(np.ascontiguousarray(dx), c_fus).reshape(n1, M, w)
            wgt.backward((dq * g).reshape(n1 * M, w), c_wgt)  # d of the data differences: dropped
            da = group_points_backward(dq * wv, c_grp)
            dxin = fea.backward(da, c_fea)
            if s > 0:
                dx = d_out[s - 1] + dxin  # x_s feeds both the output and stage s + 1's fea net


# --------------------------------------------------------------------------- the paths

class PointPoolCache(NamedTuple):
    crop: PointCrop
    cpconvs: Optional[_CPConvsCache]  # None when no point was cropped
    n_points: int  # K
    path: tuple  # raw: (sel, group cache, mlp caches); pseudo: (pool caches, fc cache)


class PointPool:
    """One point-aware pooling path (raw: mm=False, pseudo: mm=True); see the module docstring.

    Args:
        section_cfg: ROI_POINT_POOL (raw) or ROI_POINT_POOL_MM (pseudo).
        crop_cfg: ROI_POINT_CROP (POOL_EXTRA_WIDTH, DEPTH_NORMALIZER).
        scope: the roi_head scope; entries go under cpconvs_layer + roiaware_pool3d_layer (raw) or
            cpconvs_layer_mm + fc_pseudo_pp (pseudo), upstream's names, shapes and order.
        mm: the pseudo path.
        rng: Generator for the initial weights.
        dtype: float32 or float64 (parameters and computation).
        shared_fc: ROI_HEAD.SHARED_FC (pseudo path: fc_pseudo_pp widths 2 * SHARED_FC[k]); None:
            [OUTPUT_DIM / 2] * 2, which is SHARED_FC in every shipped config.
        dp_ratio: ROI_HEAD.DP_RATIO (pseudo path Dropout); None: UPSTREAM_DP_RATIO (0.01), upstream's and
            every shipped config's value (it also decides upstream's Sequential indices 0, 1, 4, 5).
        small_rule: the raw path's small-RoI rule, "upstream" (random when n <= NUM_POINTS) or "paper"
            (random when n < NUM_POINTS), see ops.fps.
    """

    def __init__(self, section_cfg: Mapping, crop_cfg: Mapping, scope: Scope, *, mm: bool, rng: np.random.Generator,
                 dtype=np.float32, shared_fc: Optional[Sequence[int]] = None, dp_ratio: Optional[float] = None,
                 small_rule: str = "upstream"):
        check_generator("rng", rng)
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.float32, np.float64):
            raise InputError(f"dtype: expected float32 or float64, got {self.dtype}")
        self.mm = bool(mm)
        self.params = scope.params
        self.extra_width = [float(v) for v in crop_cfg["POOL_EXTRA_WIDTH"]]
        if len(self.extra_width) != 3:
            raise InputError(f"ROI_POINT_CROP.POOL_EXTRA_WIDTH: expected 3 values, got {self.extra_width}")
        self.depth_normalizer = check_scalar("ROI_POINT_CROP.DEPTH_NORMALIZER", crop_cfg["DEPTH_NORMALIZER"], low=0,
                                             low_inclusive=False)
        if int(section_cfg["NUM_FEATURES_RAW"]) != CPCONV_OUT:
            raise InputError(f"NUM_FEATURES_RAW: expected {CPCONV_OUT} (the CPConvs output width), got "
                             f"{section_cfg['NUM_FEATURES_RAW']}")
        self.taps = kernel_taps(section_cfg["KERNEL_TYPE"])
        self.cpconvs = CPConvs(scope.scope("cpconvs_layer_mm" if self.mm else "cpconvs_layer"), len(self.taps),
                               rng, self.dtype)
        if small_rule not in SMALL_RULES:
            raise InputError(f"small_rule: expected one of {SMALL_RULES}, got {small_rule!r}")
        self.small_rule = small_rule
        if self.mm:
            self.pool_size = int(section_cfg["POOL_SIZE"])
            self.max_pts = int(section_cfg["MAX_POINTS_PER_VOXEL"])
            self.pool_method = str(section_cfg["POOL_METHOD"])
            if shared_fc is None:
                half = int(section_cfg["OUTPUT_DIM"]) // 2
                if 2 * half != int(section_cfg["OUTPUT_DIM"]):
                    raise InputError(f"OUTPUT_DIM: expected an even width when shared_fc is not given, got "
                                     f"{section_cfg['OUTPUT_DIM']}")
                shared_fc = [half, half]
            dp = UPSTREAM_DP_RATIO if dp_ratio is None else check_scalar("dp_ratio", dp_ratio, low=0.0, high=1.0)
            widths = [2 * int(w) for w in shared_fc]
            self.fc = fc_layers(scope.scope("fc_pseudo_pp"), self.pool_size ** 3 * CPCONV_OUT, widths, dp, rng=rng,
                                init="torch", dtype=self.dtype)
            self.out_dim = widths[-1]
        else:
            self.num_points = int(section_cfg["NUM_POINTS"])
            mid = [int(v) for v in section_cfg["CHANNEL_MID"]]
            if len(mid) != 2:
                raise InputError(f"CHANNEL_MID: expected 2 widths [mid0, mid1], got {mid}")
            out = int(section_cfg["OUTPUT_DIM"])
            s = scope.scope("roiaware_pool3d_layer")
            e = s.scope("feature_extractor")
            kw = dict(bias=True, rng=rng, init="torch", dtype=self.dtype)
            bn = dict(eps=BN_EPS, momentum=BN_MOMENTUM, dtype=self.dtype)
            # upstream module order: feature_extractor.{fc1, fc2, fc3, bn1, bn2, bn3}, fc1, fc2, bn1, bn2
            fc1 = Linear(e, "fc1", self.num_points * CPCONV_OUT, mid[1], **kw)
            fc2 = Linear(e, "fc2", mid[1], mid[1], **kw)
            fc3 = Linear(e, "fc3", mid[1], mid[0], **kw)
            bn1, bn2 = BatchNorm(e, "bn1", mid[1], **bn), BatchNorm(e, "bn2", mid[1], **bn)
            bn3 = BatchNorm(e, "bn3", mid[0], **bn)
            self.extractor = Sequential([fc1, bn1, ReLU(), fc2, bn2, ReLU(), fc3, bn3])
            pfc1 = Linear(s, "fc1", mid[0], mid[1], **kw)
            pfc2 = Linear(s, "fc2", mid[1], out, **kw)
            pbn1, pbn2 = BatchNorm(s, "bn1", mid[1], **bn), BatchNorm(s, "bn2", out, **bn)
            self.head = Sequential([pfc1, pbn1, ReLU(), pfc2, pbn2, ReLU()])
            self.out_dim = out

    @classmethod
    def from_roi_head(cls, head_cfg: Mapping, scope: Scope, *, mm: bool, rng: np.random.Generator, dtype=np.float32,
                      small_rule: str = "upstream") -> "PointPool":
        """Build from the whole ROI_HEAD config (reads SHARED_FC and DP_RATIO too)."""
        section = head_cfg["ROI_POINT_POOL_MM" if mm else "ROI_POINT_POOL"]
        return cls(section, head_cfg["ROI_POINT_CROP"], scope, mm=mm, rng=rng, dtype=dtype,
                   shared_fc=head_cfg["SHARED_FC"], dp_ratio=head_cfg["DP_RATIO"], small_rule=small_rule)

    # ---- forward / backward -------------------------------------------------------------------
    def forward(self, rois: np.ndarray, points, training: bool, rng: np.random.Generator, *,
                points_batch: Optional[np.ndarray] = None):
        """Point-aware features of every RoI.

        Args:
            rois: (B, Rb, 7) RoIs (cast to the module dtype; detached: no gradient).
            points: the raw (mm=False) or pseudo (mm=True) points, one of
                (N, 10) [batch, x, y, z, u, v, r, g, b, tag] (OpenPCDet's batch layout),
                (N, 9) [x, y, z, u, v, r, g, b, tag] with `points_batch` (N,) (may be omitted when B = 1),
                a list of B arrays (N_b, 9).
            training: BatchNorm batch statistics (and running-statistic updates), Dropout.
            rng: Generator for the small-RoI draws (raw path, also in eval, as upstream) and Dropout.

        Returns:
            features (B * Rb, out_dim) in RoI order b * Rb + k, and the cache for `backward`.
        """
        rng = check_generator("rng", rng)
        rois = check_float("rois", rois, shape=(None, None, 7)).astype(self.dtype)
        B, Rb = rois.shape[:2]
        pts, batch = _split_points(points, points_batch, B, self.dtype)
        crop = crop_points(rois, pts, batch, self.extra_width, self.depth_normalizer, image_raster=self.mm)
        K = crop.point_index.size
        R = crop.n_rois
        if K:
            full = np.concatenate([np.zeros((1, crop.features.shape[1]), self.dtype), crop.features], axis=0)
            nbr = neighbor_table(crop.cells, self.taps)
            out, ccache = self.cpconvs.forward(full, nbr, training)
            feats = out[1:]
        else:
            feats, ccache = np.zeros((0, CPCONV_OUT), self.dtype), None
        if self.mm:
            y, path = self._pseudo_forward(rois, crop, feats, training, rng)
        else:
            y, path = self._raw_forward(crop, feats, training, rng)
        assert y.shape == (R, self.out_dim)
        return y, PointPoolCache(crop, ccache, K, path)

    def _raw_forward(self, crop: PointCrop, feats, training, rng):
        R, s = crop.n_rois, self.num_points
        order = np.argsort(crop.roi_index, kind="stable")  # each RoI's points in crop order
        offsets = np.concatenate([[0], np.cumsum(np.bincount(crop.roi_index, minlength=R))]).astype(np.int64)
        idx, count = furthest_point_sample_segmented(crop.xyz[order], offsets, s, rng, self.small_rule)
        sel = np.flatnonzero(count > 0)
        g, gcache = group_points(feats, order[idx[sel]])  # (S, s, 90): the sampled points' features
        x = np.zeros((R, s * CPCONV_OUT), self.dtype)
        x[sel] = g.reshape(sel.size, s * CPCONV_OUT)  # point-major, as upstream's view(1, -1)
        h, c_ext = self.extractor.forward(x, training)
        y, c_head = self.head.forward(h, training)
        return y, (sel, gcache, c_ext, c_head)

    def _pseudo_forward(self, rois, crop: PointCrop, feats, training, rng):
        pooled, caches = [], []
        for b, (s0, s1) in enumerate(crop.sample_slices):
            p, c = roiaware_pool3d(rois[b], crop.xyz[s0:s1], feats[s0:s1], self.pool_size, self.max_pts,
                                   self.pool_method)
            pooled.append(p)
            caches.append(c)
        R = crop.n_rois
        x = np.concatenate(pooled, axis=0).reshape(R, -1) if pooled else np.zeros((0, self.pool_size ** 3 * CPCONV_OUT),
                                                                                   self.dtype)
        y, c_fc = self.fc.forward(x, training, rng)
        return y, (caches, c_fc)

    def backward(self, dfeat: np.ndarray, cache: PointPoolCache) -> None:
        """Accumulate the parameter gradients for d features (B * Rb, out_dim); nothing is returned
        (the points are data and the RoIs are detached)."""
        crop = cache.crop
        dfeat = check_float("dfeat", dfeat, shape=(crop.n_rois, self.out_dim), dtype=self.dtype)
        K = cache.n_points
        dfeats = np.zeros((K, CPCONV_OUT), self.dtype)
        if self.mm:
            caches, c_fc = cache.path
            dx = self.fc.backward(np.ascontiguousarray(dfeat), c_fc)
            Rb = crop.n_rois // max(len(caches), 1)
            ps = self.pool_size
            dx = dx.reshape(len(caches), Rb, ps, ps, ps, CPCONV_OUT)
            for b, ((s0, s1), c) in enumerate(zip(crop.sample_slices, caches)):
                # forward: x[b * Rb + k] = roiaware_pool3d(rois[b], xyz[s0:s1], feats[s0:s1])[k].reshape(-1)
                dfeats[s0:s1] = roiaware_pool3d_backward(np.ascontiguousarray(dx[b]), c)
        else:
            sel, gcache, c_ext, c_head = cache.path
            dh = self.head.backward(np.ascontiguousarray(dfeat), c_head)
            dx = self.extractor.backward(dh, c_ext)
            # forward: x[sel] = feats[sampled rows].reshape(S, s * 90); empty RoIs' rows are constant 0
            dg = np.ascontiguousarray(dx[sel]).reshape(sel.size, self.num_points, CPCONV_OUT)
            dfeats = group_points_backward(dg, gcache)
        if cache.cpconvs is not None:
            # forward: feats = cpconvs(zero row + crop features)[1:]
            dfull = np.concatenate([np.zeros((1, CPCONV_OUT), self.dtype), dfeats], axis=0)
            self.cpconvs.backward(dfull, cache.cpconvs)


__all__ = ["CPCONV_OUT", "CROP_FIELDS", "CPConvs", "PointCrop", "PointPool", "PointPoolCache", "crop_points",
           "kernel_taps", "neighbor_table"]
