"""roi_head = CPVIOUHead (paper §III-B..§III-E, upstream_spec.md §4, §5, §7): T iterations of voxel- and
point-aware pooling, cross-attention over the iterations, per-iteration cls / reg heads, the PART score,
the single-modality aux heads and the IoU joint branch, with its hand-written backward.

Per iteration i = 0..T-1 (T = ROT_NUM), rois (B, R, 7) LiDAR boxes:
    training:  rois, labels <- targets.sample_rois(rng, rois, ...) with TARGET_CONFIG.STAGE{i} (ROI_PER_IMAGE
               per image), regression targets in the canonical RoI frame (upstream assign_targets);
               IoU branch: sampling_rois <- targets.generate_proposals (SAMPLING_CONFIG.STAGE{i}, the paper's
               GT-based uniform proposals) followed by the first sampled rois (targets.iou_branch_rois);
    test:      sampling_rois = rois.
    part_i   = mean_n bilinear(conv_part(spatial_features_2d)[b, n], grid point n of the roi's 7x7 BEV grid)
    f_og     = shared_fc_layer_og(RoIGridPool raw (rois));  cur_og = [CA_og(f_og^0..f_og^i), f_og^i]   (2E)
    f_pg     = shared_fc_layer_pg(RoIGridPool pseudo);       cur_pg = [CA_pg(...), f_pg^i]            (2E)
    f_op     = PointPool raw (rois), f_pp = PointPool pseudo (rois)         (when ROI_POINT_POOL(_MM).ENABLE)
    final    = [cur_og, cur_pg, f_op, f_pp]
    rcnn_cls = cls_layers[i](final) + part_i,   rcnn_reg = reg_layers[i](final)
    aux      = cls_fc_og / reg_fc_og (cur_og), _pg (cur_pg), _op (f_op), _pp (f_pp)  (training losses only)
    IoU      = sampling_iou_layers.0 / sampling_reg_layers.0 ([shared_sampling_fc_layers_mm.0(pool_mm(s)),
               shared_sampling_fc_layers.0(pool(s))]) on the sampling rois s (pseudo first, as upstream)
    boxes_i  = decode(rcnn_reg, rois): ResidualCoder with the roi (centre zeroed, heading kept) as anchor,
               then rotated by the roi heading and shifted by its centre (upstream generate_predicted_boxes)
    rois     <- boxes_i (detached, as upstream: the next iteration's rois carry no gradient)
Raw-only head (ROI_GRID_POOL_MM.ENABLE false, which needs MODEL.BACKBONE_3D.MM false: the ablation of the
pseudo branch, cmfiou_ref/configs/ablations): no pseudo grid pool, no shared_fc_layer_pg / cross_attention_layer_pg
/ pg aux heads, no shared_sampling_fc_layers_mm; final = [cur_og, f_op, f_pp] and the IoU branch reads
shared_sampling_fc_layers.0 alone (E wide). The pseudo point pool (ROI_POINT_POOL_MM, on points_mm) may stay on.
Outputs (test): batch_box_preds = mean_i boxes_i (with the IoU branch: mean_i of mean(boxes_i, IoU-branch
boxes_i), upstream), batch_cls_preds = mean_i rcnn_cls_i (B, R, 1), batch_iou_preds = the last iteration's
IoU prediction (B, R, 1), cls_preds_normalized False. In training the rois are resampled every iteration,
so rows of different iterations are different boxes: the batch outputs are the LAST iteration's.

Test-time views (DATA_CONFIG.X_TRANS, ROT_NUM views, upstream_spec §1.5, §4.2): when the batch holds
`num_views` T > 1 (models.detector.make_view_batch), its batch_size B * T entries are view-major (entry
t * B + b is view t of sample b, `transform_param` (B * T, 3) [rotation, flip, scale] per entry): each view
is its own batch entry through the first stages, so nothing leaks across view seams (upstream concatenates
the views along x on one wide grid and leaks, §11 items 5, 12). The RoIs are view 0's proposals (upstream's
RPN boxes are in view-0 coordinates); iteration i pools view i's features with the rois re-expressed in view i
(undo view i-1, apply view i), the PART score reads view 0 (rois mapped to view 0) and every iteration's
boxes are mapped back to the original frame (undo view i) before the mean. Without transform_param every
iteration pools the one view (training, and single-view test).

Losses (get_loss, upstream RoIHeadTemplate.get_loss; summed over iterations): main BCE (soft labels) +
smooth-L1 on the canonical targets (fg mean) + corner loss + bb_loss; aux og/pg with
rcnn_voxel_aux_weight (0.5), op/pp with rcnn_point_aux_weight (0.5) (the paper's w1 = w2 = 0.5); IoU
branch: 2 x (reg + corner + bb_loss) on the sampling rois + 2 x smooth-L1 (beta 1) of the IoU prediction
against its target over the rois with target IoU >= IOU_VALID_THRESHOLD (the masked mean upstream intends;
as released, its reduction='mean' before the mask makes it the plain mean). The target is the 3D IoU with
the matched GT, or GIoU / DIoU / CIoU (LOSS_CONFIG.IOU_TARGET, the paper's table). The og/pg cls heads end
with a Sigmoid and the BCE applies sigmoid again, as upstream (upstream_spec §5 quirk).

Batch keys: reads batch_size, rois, roi_labels, multi_scale_3d_features, [multi_scale_3d_features_mm
unless raw-only], multi_scale_3d_strides, spatial_features_2d, [points, points_mm with the point pools], optional
num_views / transform_param; in training also gt_boxes. Writes batch_cls_preds, batch_box_preds, cls_preds_normalized,
[batch_iou_preds], rcnn_preds (the per-iteration predictions get_loss differentiates; a dict).
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping, NamedTuple, Optional

import numpy as np

from .._jit import njit
from ..checks import InputError, check_float, check_generator
from ..nn import init as _init
from ..nn.dense_layers import BatchNorm, fc_layers
from ..nn.params import Scope
from ..ops import dense as D
from ..ops import losses as L
from ..ops.attention import cross_attention, cross_attention_backward, default_inv_freq
from ..ops.batchnorm import batch_norm2d, batch_norm_backward
from ..ops.box_coder import (MAX_SIZE_CODE, clamp_size_codes, clamp_size_codes_backward, decode_boxes,  # noqa: F401
                             decode_boxes_backward, encode_boxes)
from ..ops.interp import bilinear_sample, bilinear_sample_backward
from ..ops.iou_loss import bb_loss_reduced, bb_loss_reduced_backward, iou3d_loss
from . import targets as T
from .stage import Stage

PART_BN_EPS = 1e-3
PART_BN_MOMENTUM = 0.01
IOU_BETA = 1.0  # F.smooth_l1_loss's default beta (the IoU loss)
PAD_ROI = (1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0)  # stands in for the proposal layer's zero rows
PAD_LOGIT = -30.0
TEST_SEED = 0  # the Generator seed of a test-time forward given no rng
MIN_ROI_SIZE = 1e-3  # metres: the smallest dx, dy, dz of a refined box used as the next iteration's roi  # their final logit: sigmoid ~ 1e-13, below any score threshold


# ------------------------------------------------------------------------------------------------
# box helpers


def _rotate_z(xyz: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate (N, 3) points about z by per-row angles (upstream rotate_points_along_z)."""
    c, s = np.cos(angle), np.sin(angle)
    out = xyz.copy()
    out[:, 0] = xyz[:, 0] * c - xyz[:, 1] * s
    out[:, 1] = xyz[:, 0] * s + xyz[:, 1] * c
    return out


class _BoxCache(NamedTuple):
    dec: Any
    ry: np.ndarray
    over: Optional[np.ndarray]  # (N, 3) bool: the size codes MAX_SIZE_CODE clamped, None when none was


def decode_roi_boxes(reg: np.ndarray, rois: np.ndarray):
    """Global boxes (N, 7) from rcnn_reg (N, 7) and rois (N, 7) (upstream generate_predicted_boxes; size
    codes clamped at MAX_SIZE_CODE)."""
    anchors = rois.copy()
    anchors[:, 0:3] = 0
    reg, over = clamp_size_codes(reg)
    local, dec = decode_boxes(reg, anchors)
    ry = rois[:, 6]
    out = local.copy()
    out[:, 0:3] = _rotate_z(local[:, 0:3], ry) + rois[:, 0:3]
    return out, _BoxCache(dec, ry, over)


def decode_roi_boxes_backward(dout: np.ndarray, cache: _BoxCache) -> np.ndarray:
    dlocal = dout.copy()
    # forward: centre = R(ry) local_centre + roi_xyz  ->  d local = R(ry)^T d centre = R(-ry) d centre
    dlocal[:, 0:3] = _rotate_z(dout[:, 0:3], -cache.ry)
    return clamp_size_codes_backward(decode_boxes_backward(dlocal, cache.dec), cache.over)


def canonical_targets(rois: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """GT boxes in the canonical RoI frame (upstream assign_targets): centre relative to the roi and rotated
    by -roi heading, heading relative and flipped by pi into [-pi/2, pi/2]."""
    out = gt.astype(np.float64).copy()
    ry = np.mod(rois[:, 6].astype(np.float64), 2 * np.pi)
    out[:, 0:3] = _rotate_z(out[:, 0:3] - rois[:, 0:3], -ry)
    h = np.mod(out[:, 6] - ry, 2 * np.pi)
    opp = (h > np.pi * 0.5) & (h < np.pi * 1.5)
    h[opp] = np.mod(h[opp] + np.pi, 2 * np.pi)
    h[h > np.pi] -= 2 * np.pi
    out[:, 6] = np.clip(h, -np.pi / 2, np.pi / 2)
    return out


# ------------------------------------------------------------------------------------------------
# view transforms (test-time multi-view)


def _view_params(tp: np.ndarray, b: int, t: int):
    from ..data.augment import WorldParams
    p = tp[b, min(t, tp.shape[1] - 1)]
    return WorldParams(float(p[0]), bool(p[1]), float(p[2]))


def _map_boxes(boxes: np.ndarray, tp: np.ndarray, undo_t: Optional[int], apply_t: Optional[int]) -> np.ndarray:
    """(B, R, 7) boxes: undo view undo_t then apply view apply_t, per sample (None skips a step)."""
    from ..data.augment import apply_world_boxes, undo_world_boxes
    out = np.empty_like(boxes)
    for b in range(boxes.shape[0]):
        x = boxes[b].astype(np.float64)
        if undo_t is not None:
            x = undo_world_boxes(x, _view_params(tp, b, undo_t))
        if apply_t is not None:
            x = apply_world_boxes(x, _view_params(tp, b, apply_t))
        out[b] = x
    return out


# ------------------------------------------------------------------------------------------------
# the cross-attention layer's parameters


class _CrossAttention:
    """Upstream CrossAttention(E) parameters under <scope> (pos_en.inv_freq buffer, Q/K/V_linear, att.*)."""

    def __init__(self, scope: Scope, E: int, rng, dtype):
        dp = 8
        self.params = scope.params
        self.scope = scope
        scope.add("pos_en.inv_freq", default_inv_freq(dp, dtype=dtype), trainable=False)
        for k in ("Q_linear", "K_linear", "V_linear"):
            scope.add(f"{k}.weight", _init.kaiming_uniform(rng, (E, E + dp), dtype=dtype))
        scope.add("att.in_proj_weight", _init.xavier_uniform(rng, (3 * E, E), dtype=dtype))
        scope.add("att.in_proj_bias", np.zeros(3 * E, np.dtype(dtype)))
        scope.add("att.out_proj.weight", _init.kaiming_uniform(rng, (E, E), dtype=dtype))
        scope.add("att.out_proj.bias", np.zeros(E, np.dtype(dtype)))
        self.E = E

    def forward(self, inputs: np.ndarray):
        s = self.scope
        return cross_attention(inputs, None, s["Q_linear.weight"], s["K_linear.weight"], s["V_linear.weight"],
                               s["att.in_proj_weight"], s["att.in_proj_bias"], s["att.out_proj.weight"],
                               s["att.out_proj.bias"], s["pos_en.inv_freq"], num_heads=4)

    def backward(self, dout: np.ndarray, cache) -> np.ndarray:
        g = cross_attention_backward(dout, cache)
        s = self.scope
        for leaf, v in (("Q_linear.weight", g.q_weight), ("K_linear.weight", g.k_weight),
                        ("V_linear.weight", g.v_weight), ("att.in_proj_weight", g.in_proj_weight),
                        ("att.in_proj_bias", g.in_proj_bias), ("att.out_proj.weight", g.out_proj_weight),
                        ("att.out_proj.bias", g.out_proj_bias)):
            self.params.accumulate_grad(s.name(leaf), v)
        return g.inputs  # (L, R, E): the query's gradient is folded into inputs[L-1]


# ------------------------------------------------------------------------------------------------
# the PART branch


def part_grid(rois: np.ndarray, size: int, offsets, stride: float) -> np.ndarray:
    """(R, size², 2) BEV pixel positions (x = column, y = row, pixel centres at integers, as
    ops.interp.bilinear_sample) of each roi's position-sensitive grid (upstream gen_sample_grid:
    corners included, idx / (size - 1) * dims - dims / 2, rotated, shifted, (p + offset) / stride, then
    grid_sample's align_corners=False half-pixel shift)."""
    R = rois.shape[0]
    ii, jj = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")  # torch nonzero order: first axis slowest
    idx = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.float64)  # (S², 2) [x_idx, y_idx]
    dims = rois[:, None, 3:5].astype(np.float64)
    local = idx[None] / (size - 1) * dims - dims / 2  # (R, S², 2)
    c, s = np.cos(rois[:, 6])[:, None], np.sin(rois[:, 6])[:, None]
    gx = local[..., 0] * c - local[..., 1] * s + rois[:, None, 0]
    gy = local[..., 0] * s + local[..., 1] * c + rois[:, None, 1]
    px = (gx + offsets[0]) / stride - 0.5
    py = (gy + offsets[1]) / stride - 0.5
    return np.stack([px, py], axis=-1).reshape(R, size * size, 2)


class _PartCache(NamedTuple):
    samp: List  # per sample: (bilinear cache, roi count)
    shape: tuple


def part_scores(parts: np.ndarray, rois: np.ndarray, size: int, offsets, stride: float):
    """(B*R,) the mean over the size² channels of channel n sampled at grid point n (position-sensitive)."""
    B, C, H, W = parts.shape
    R = rois.shape[1]
    S2 = size * size
    out = np.zeros(B * R, parts.dtype)
    caches = []
    n_idx = np.tile(np.arange(S2), R)
    for b in range(B):
        xy = part_grid(rois[b], size, offsets, stride).reshape(-1, 2).astype(parts.dtype)
        v, c = bilinear_sample(parts[b], xy)  # (R*S², C)
        picked = v[np.arange(R * S2), n_idx].reshape(R, S2)
        out[b * R:(b + 1) * R] = picked.mean(axis=1)
        caches.append(c)
    return out, _PartCache(caches, parts.shape)


def part_scores_backward(dout: np.ndarray, cache: _PartCache, R: int, size: int) -> np.ndarray:
    B, C, H, W = cache.shape
    S2 = size * size
    dparts = np.zeros(cache.shape, dout.dtype)
    n_idx = np.tile(np.arange(S2), R)
    for b in range(B):
        d = np.zeros((R * S2, C), dout.dtype)
        # forward: out[r] = (1 / S²) sum_n sample(parts[b, n], grid[r, n])
        d[np.arange(R * S2), n_idx] = np.repeat(dout[b * R:(b + 1) * R] / S2, S2)
        dparts[b] = bilinear_sample_backward(d, cache.samp[b])[0]
    return dparts


def part_pixels(rois: np.ndarray, size: int, offsets, stride: float, H: int, W: int, dtype) -> np.ndarray:
    """(P, 2) the distinct (row, column) pixels, row-major, inside an (H, W) map that `part_scores` reads for
    rois (R, 7): the four bilinear taps of every grid point (ops.interp.bilinear_sample's cells, in the
    samples' dtype), those outside the map dropped."""
    xy = part_grid(rois, size, offsets, stride).reshape(-1, 2).astype(dtype)
    x0 = np.floor(xy[:, 0]).astype(np.int64)
    y0 = np.floor(xy[:, 1]).astype(np.int64)
    ys = np.concatenate([y0, y0, y0 + 1, y0 + 1])
    xs = np.concatenate([x0, x0 + 1, x0, x0 + 1])
    keep = (ys >= 0) & (ys < H) & (xs >= 0) & (xs < W)
    lin = np.unique(ys[keep] * W + xs[keep])
    return np.stack([lin // W, lin % W], axis=1)


@njit
def _part_patches(rows_t, x, ys, xs):
    """The 3 x 3 (zero-padded) patches of x at pixels (ys, xs), channels-first and transposed for the GEMM."""
    # rows_t: (9 Ci, P) written, row (ky * 3 + kx) * Ci + ci (conv2d's im2row order); x: (Ci, H, W); ys, xs: (P,)
    Ci, H, W = x.shape
    P = ys.shape[0]
    zero = x.dtype.type(0)
    for ci in range(Ci):  # one channel plane at a time: its reads stay in cache, the writes run along p
        for ky in range(3):
            for kx in range(3):
                r = (ky * 3 + kx) * Ci + ci
                for p in range(P):
                    yy = ys[p] + ky - 1
                    xx = xs[p] + kx - 1
                    rows_t[r, p] = x[ci, yy, xx] if (yy >= 0 and yy < H and xx >= 0 and xx < W) else zero


class LazyParts(NamedTuple):
    """Test-time conv_part maps, filled only at the pixels the PART sampling reads (RoIHead._fill_parts)."""
    maps: np.ndarray  # (B, S², H, W): conv_part's output at the filled pixels, 0 elsewhere (never read)
    done: np.ndarray  # (B, H, W) bool: the filled pixels
    x: np.ndarray  # (B, C, H, W) conv_part's input (spatial_features_2d)


# ------------------------------------------------------------------------------------------------
# the head


class _IterCache(NamedTuple):
    rois: np.ndarray  # (B, R, 7) the rois this iteration pooled
    view: int
    grid: Any
    grid_mm: Any
    fc_og: Any
    fc_pg: Any
    point: Any
    point_mm: Any
    cls: Any
    reg: Any
    aux: Dict[str, Any]
    part: Any
    boxes: Any
    iou: Any  # None, or the IoU branch's caches
    targets: Any  # training: per-sample RoiTargets etc.


class HeadCache(NamedTuple):
    iters: List[_IterCache]
    att_og: List
    att_pg: List
    parts: Any  # conv_part caches (training), LazyParts (test)
    parts_shape: tuple
    roi_valid: np.ndarray  # (B, R) False for the proposal layer's padding rows (test)
    B: int
    training: bool
    views: bool


def _grid_width(pool_cfg) -> int:
    """The flattened width of a grid pool: GRID_SIZE^3 * the sum of every scale's last MLP width."""
    c = sum(int(m[-1]) for layer in pool_cfg["POOL_LAYERS"].values() for m in layer["MLPS"])
    return int(pool_cfg["GRID_SIZE"]) ** 3 * c


def _point_width(cfg, mm: bool) -> int:
    """The point-aware feature width: OUTPUT_DIM (raw PostPointNet), 2 * SHARED_FC[-1] (pseudo fc_pseudo_pp)."""
    return 2 * int(cfg["SHARED_FC"][-1]) if mm else int(cfg["ROI_POINT_POOL"]["OUTPUT_DIM"])


class CPVIOUHead(Stage):
    """The RoI head (see the module docstring)."""

    name = "roi_head"
    reads_training = ("gt_boxes",)

    def __init__(self, cfg: Mapping, scope: Scope, model_info: Mapping, *, rng: np.random.Generator,
                 dtype=np.float32):
        from .point_pool import PointPool
        from .roi_grid_pool import RoIGridPool

        check_generator("rng", rng)
        self.cfg = cfg
        self.params = scope.params
        self.scope = scope
        self.dtype = np.dtype(dtype)
        self.T = int(cfg["ROT_NUM"])
        if not cfg.get("CROSS_ATTN", True):
            raise InputError("MODEL.ROI_HEAD.CROSS_ATTN: only True is built (the released and paper head)")
        if not cfg["ROI_GRID_POOL"]["ENABLE"]:
            raise InputError("MODEL.ROI_HEAD.ROI_GRID_POOL.ENABLE: the raw grid pool is required")
        # the pseudo voxel branch (grid pool, shared fc, cross-attention, aux heads) reads the pseudo backbone's
        # features: on exactly when the 3D backbone takes the pseudo path (model_info["use_mm"], BACKBONE_3D.MM)
        self.mm = bool(cfg["ROI_GRID_POOL_MM"]["ENABLE"])
        use_mm = bool(model_info.get("use_mm", True))
        if self.mm != use_mm:
            raise InputError(
                f"MODEL.ROI_HEAD.ROI_GRID_POOL_MM.ENABLE is {self.mm} but MODEL.BACKBONE_3D.MM is {use_mm}: the pseudo "
                + ("grid pool needs the pseudo backbone's features" if self.mm else
                   "backbone's features would feed nothing") + " (set both true, or both false for a raw-only model)")
        self.iou_generate = bool(cfg["IOU_GENERATE"])
        self.point_aware = bool(cfg["ROI_POINT_POOL"]["ENABLE"])
        self.point_aware_mm = bool(cfg["ROI_POINT_POOL_MM"]["ENABLE"])
        self.num_class = 1  # CLASS_AGNOSTIC
        self.class_names = list(model_info["class_names"])
        pcr = list(model_info["point_cloud_range"])
        vs = list(model_info["voxel_size"])
        ch = model_info.get("backbone_channels") or {}
        E = int(cfg["SHARED_FC"][-1])
        self.E = E
        dp = float(cfg["DP_RATIO"])
        kw = dict(rng=rng, dtype=self.dtype)
        # module registration order = upstream's state_dict order
        self.grid_pool = RoIGridPool(cfg["ROI_GRID_POOL"], scope.scope("roi_grid_pool_layers"), dict(ch), pcr, vs, **kw)
        self.grid_pool_mm = self.shared_fc_pg = self.sampling_fc_mm = self.att_pg = None
        if self.mm:
            self.grid_pool_mm = RoIGridPool(cfg["ROI_GRID_POOL_MM"], scope.scope("roi_grid_pool_layers_mm"), dict(ch),
                                            pcr, vs, **kw)
        n_og = _grid_width(cfg["ROI_GRID_POOL"])
        n_pg = _grid_width(cfg["ROI_GRID_POOL_MM"])
        self.shared_fc_og = fc_layers(scope.scope("shared_fc_layer_og"), n_og, cfg["SHARED_FC"], dp, **kw)
        if self.mm:
            self.shared_fc_pg = fc_layers(scope.scope("shared_fc_layer_pg"), n_pg, cfg["SHARED_FC"], dp, **kw)
        n_vox = 2 if self.mm else 1  # voxel-aware modalities: raw (og), pseudo (pg)
        pre = n_vox * 2 * E
        self.w_op, self.w_pp = _point_width(cfg, False), _point_width(cfg, True)
        self.point_pool = self.point_pool_mm = None
        if self.point_aware:
            self.point_pool = PointPool.from_roi_head(cfg, scope, mm=False, **kw)
            pre += self.w_op
        if self.point_aware_mm:
            self.point_pool_mm = PointPool.from_roi_head(cfg, scope, mm=True, **kw)
            pre += self.w_pp
        if self.iou_generate:
            self.sampling_fc = fc_layers(scope.scope("shared_sampling_fc_layers.0"), n_og, cfg["SHARED_FC"], dp, **kw)
            if self.mm:
                self.sampling_fc_mm = fc_layers(scope.scope("shared_sampling_fc_layers_mm.0"), n_pg, cfg["SHARED_FC"],
                                                dp, **kw)
        self.cls_layers = [fc_layers(scope.scope(f"cls_layers.{i}"), pre, cfg["CLS_FC"], dp, out_dim=1, **kw)
                           for i in range(self.T)]
        self.reg_layers = [fc_layers(scope.scope(f"reg_layers.{i}"), pre, cfg["REG_FC"], dp, out_dim=7, **kw)
                           for i in range(self.T)]
        if self.iou_generate:
            n_s = n_vox * E
            self.sampling_iou = fc_layers(scope.scope("sampling_iou_layers.0"), n_s, cfg["IOU_FC"], dp, out_dim=1, **kw)
            self.sampling_reg = fc_layers(scope.scope("sampling_reg_layers.0"), n_s, cfg["IOU_FC"], dp, out_dim=7, **kw)
        self.aux = {}
        for tag, on, width in (("og", True, 2 * E), ("pg", self.mm, 2 * E),
                               ("op", self.point_aware, self.w_op if self.point_aware else 0),
                               ("pp", self.point_aware_mm,
                                self.w_pp if self.point_aware_mm else 0)):
            if on:
                # og / pg end with a Sigmoid (upstream); op / pp do not (its Sigmoid lands in another list)
                self.aux[tag] = (
                    fc_layers(scope.scope(f"cls_fc_{tag}"), width, cfg["CLS_FC"], dp, out_dim=1,
                              sigmoid_out=tag in ("og", "pg"), **kw),
                    fc_layers(scope.scope(f"reg_fc_{tag}"), width, cfg["REG_FC"], dp, out_dim=7, **kw))
        part = cfg["PART"]
        self.part_size = int(part["SIZE"])
        self.part_offsets = tuple(float(v) for v in part["GRID_OFFSETS"])
        self.part_stride = float(part["FEATMAP_STRIDE"])
        cp = scope.scope("conv_part")
        c_in = int(part["IN_CHANNEL"])
        self.w_part0 = cp.add("0.weight", _init.kaiming_uniform(rng, (c_in, c_in, 3, 3), dtype=self.dtype))
        self.bn_part = BatchNorm(cp, "1", c_in, eps=PART_BN_EPS, momentum=PART_BN_MOMENTUM, dtype=self.dtype)
        self.w_part3 = cp.add("3.weight", _init.kaiming_uniform(rng, (self.part_size ** 2, c_in, 1, 1), dtype=self.dtype))
        self.att_og = _CrossAttention(scope.scope("cross_attention_layer_og"), E, rng, self.dtype)
        if self.mm:
            self.att_pg = _CrossAttention(scope.scope("cross_attention_layer_pg"), E, rng, self.dtype)
        # the head's own Generator for training draws when forward gets none (seeded from the construction rng)
        self.own_rng = np.random.default_rng(int(rng.integers(0, 2 ** 63 - 1)))
        self._loss_cfg(cfg)
        self.reads = ("batch_size", "rois", "roi_labels", "multi_scale_3d_features") + \
            (("multi_scale_3d_features_mm",) if self.mm else ()) + ("multi_scale_3d_strides", "spatial_features_2d")
        if self.point_aware:
            self.reads += ("points",)
        if self.point_aware_mm:
            self.reads += ("points_mm",)
        self.writes = ("batch_cls_preds", "batch_box_preds", "cls_preds_normalized", "rcnn_preds")
        if self.iou_generate:
            self.writes += ("batch_iou_preds",)
        self.last_stage_outputs: List[Dict[str, np.ndarray]] = []
        # Gradient checks only: iteration i >= 1 pools frozen_rois[i] ((B, R, 7), or a (rois, roi_labels) pair;
        # the rois of the run being checked) instead of iteration i-1's decoded boxes. Upstream detaches those boxes, so the gradient is
        # that of a loss with them held fixed; a central difference must hold them fixed too.
        self.frozen_rois: Optional[List[np.ndarray]] = None

    def _loss_cfg(self, cfg):
        lc = cfg["LOSS_CONFIG"]
        w = lc["LOSS_WEIGHTS"]
        self.w_cls = float(w["rcnn_cls_weight"])
        self.w_reg = float(w["rcnn_reg_weight"])
        self.w_corner = float(w["rcnn_corner_weight"]) if lc["CORNER_LOSS_REGULARIZATION"] else 0.0
        self.w_iou = float(w["rcnn_iou_weight"])
        self.w_voxel_aux = float(w["rcnn_voxel_aux_weight"])
        self.w_point_aux = float(w["rcnn_point_aux_weight"])
        self.code_weights = np.asarray(w["code_weights"], np.float64)
        self.iou_valid = float(lc["IOU_VALID_THRESHOLD"])
        self.iou_target = lc.get("IOU_TARGET", "iou")
        tc = cfg["TARGET_CONFIG"]
        self.target_stages = [tc.get(f"STAGE{i}") for i in range(self.T)]
        sc = cfg["SAMPLING_CONFIG"]
        self.sampling_stages = [sc.get(f"STAGE{i}") for i in range(self.T)] if self.iou_generate else []

    def take_inputs(self, batch: Mapping[str, Any]) -> Dict[str, Any]:
        """The keys in `reads`, plus num_views / transform_param when the batch has them (test-time views)."""
        out = super().take_inputs(batch)
        for k in ("num_views", "transform_param"):
            if k in batch:
                out[k] = batch[k]
        return out

    # ---- pieces --------------------------------------------------------------------------------
    def _conv_part(self, x, training):
        a, c0 = D.conv2d(x, self.w_part0, None, padding=1)
        b, c1 = batch_norm2d(a, self.bn_part.weight, self.bn_part.bias, self.bn_part.running_mean,
                             self.bn_part.running_var, training=training, momentum=PART_BN_MOMENTUM, eps=PART_BN_EPS)
        if training:
            self.bn_part.num_batches_tracked[...] += 1
        r, c2 = D.relu(b)
        out, c3 = D.conv1x1(r, self.w_part3)
        return out, (c0, c1, c2, c3)

    def _fill_parts(self, lazy: LazyParts, rois: np.ndarray) -> None:
        """Compute conv_part (eval mode) at the pixels `part_scores` reads for rois (B, R, 7) and not yet
        filled: the same 3 x 3 conv (im2row order), BN with running statistics, ReLU and 1 x 1 conv as
        `_conv_part`, on those pixels only (KITTI 000000: the `paper` config's 50 rois over 3 iterations
        read 2.9 % of its 200 x 176 map, whose full 256 -> 256 conv is 41 GFLOP). Each value equals the
        full map's within the GEMMs' rounding (the same dot products; their blocking may differ)."""
        B, C, H, W = lazy.x.shape
        dt = lazy.maps.dtype
        w2 = np.ascontiguousarray(self.w_part0.transpose(2, 3, 1, 0)).reshape(9 * C, C)  # (9 Ci, Co), as conv2d
        for b in range(B):
            pix = part_pixels(rois[b], self.part_size, self.part_offsets, self.part_stride, H, W, dt)
            pix = pix[~lazy.done[b, pix[:, 0], pix[:, 1]]]
            if pix.shape[0] == 0:
                continue
            ys, xs = np.ascontiguousarray(pix[:, 0]), np.ascontiguousarray(pix[:, 1])
            rows_t = np.empty((9 * C, ys.shape[0]), dt)
            _part_patches(rows_t, np.ascontiguousarray(lazy.x[b]), ys, xs)
            a = np.empty((C, ys.shape[0]), dt)
            np.matmul(w2.T, rows_t, out=a)  # forward: a[co, p] = sum_k w2[k, co] * rows_t[k, p]
            bn = self.bn_part
            y, _ = batch_norm2d(a[None, :, :, None], bn.weight, bn.bias, bn.running_mean, bn.running_var,
                                training=False, momentum=PART_BN_MOMENTUM, eps=PART_BN_EPS)
            r, _ = D.relu(y)
            out, _ = D.conv1x1(r, self.w_part3)  # (1, S², P, 1)
            lazy.maps[b][:, ys, xs] = out[0, :, :, 0]
            lazy.done[b, ys, xs] = True

    def _conv_part_backward(self, dout, caches):
        if isinstance(caches, LazyParts):
            # a test-time forward computed only the sampled pixels: the full eval-mode map's caches now (its
            # values there equal the lazy ones within rounding; dout is zero everywhere else)
            caches = self._conv_part(caches.x, False)[1]
        c0, c1, c2, c3 = caches
        dr, dw3, _ = D.conv1x1_backward(dout, c3)
        self.params.accumulate_grad(self.scope.name("conv_part.3.weight"), dw3)
        db = D.relu_backward(dr, c2)
        da, dwb, dbb = batch_norm_backward(db, c1)
        self.params.accumulate_grad(self.bn_part.w_name, dwb)
        self.params.accumulate_grad(self.bn_part.b_name, dbb)
        dx, dw0, _ = D.conv2d_backward(da, c0)
        self.params.accumulate_grad(self.scope.name("conv_part.0.weight"), dw0)
        return dx

    @staticmethod
    def _view_points(points: np.ndarray, batch: int, view: int, n_views: int) -> np.ndarray:
        """Points (N, 1 + F) of view `view` with the batch column re-based to 0..B-1."""
        if n_views == 1:
            return points
        p = points[(points[:, 0] >= view * batch) & (points[:, 0] < (view + 1) * batch)].copy()
        p[:, 0] -= view * batch
        return p

    @staticmethod
    def _view_features(feats: Mapping, batch: int, view: int, n_views: int):
        """The sparse tensors of view `view` (entries view * B .. view * B + B - 1) re-batched to 0..B-1."""
        if n_views == 1:
            return feats, None
        from ..nn.sparse import SparseTensor
        out, rows = {}, {}
        for k, x in feats.items():
            m = (x.indices[:, 0] >= view * batch) & (x.indices[:, 0] < (view + 1) * batch)
            idx = x.indices[m].copy()
            idx[:, 0] -= view * batch
            out[k] = SparseTensor(x.features[m], idx, x.spatial_shape, batch, {}, check=False)
            rows[k] = np.flatnonzero(m)
        return out, rows

    # ---- forward -------------------------------------------------------------------------------
    def forward(self, inputs: Mapping[str, Any], training: bool, rng: Optional[np.random.Generator] = None):
        if rng is None:
            # training: the head's own stream; test: a fresh stream per call, so a frame's boxes do not depend on
            # what ran before (the point pool's small-set draws are random at test time too, as upstream)
            rng = self.own_rng if training else np.random.default_rng(TEST_SEED)
        rng = check_generator("rng", rng)
        dt = self.dtype
        n_views = int(inputs.get("num_views", 1) or 1) if not training else 1
        B_all = int(inputs["batch_size"])
        if n_views < 1 or B_all % n_views:
            raise InputError(f"num_views: {n_views} does not divide batch_size {B_all}")
        B = B_all // n_views
        views = n_views > 1
        tp = None
        if views:
            # view-major entries (entry t * B + b = view t of sample b): (B*T, 3) -> (B, T, 3)
            tp = np.asarray(inputs.get("transform_param"), np.float64)
            if tp.shape != (B_all, 3):
                raise InputError(f"transform_param: expected ({B_all}, 3) with num_views {n_views}, got {tp.shape}")
            tp = tp.reshape(n_views, B, 3).transpose(1, 0, 2)
        rois = check_float("rois", np.asarray(inputs["rois"]).astype(dt), shape=(B_all, None, 7))[:B]
        labels = np.asarray(inputs["roi_labels"]).astype(np.int64).reshape(B_all, -1)[:B]
        # the proposal layer pads with zero rows (label 0): computed on a dummy unit box, scored PAD_LOGIT
        roi_valid = (labels > 0) & (rois[..., 3:6].min(axis=-1) > 0)
        if not roi_valid.all():
            rois = rois.copy()
            rois[~roi_valid] = np.array(PAD_ROI, dt)
            labels = np.where(roi_valid, labels, 1)
        feats, feats_mm = inputs["multi_scale_3d_features"], inputs.get("multi_scale_3d_features_mm")
        strides = inputs["multi_scale_3d_strides"]
        sf2d = check_float("spatial_features_2d", inputs["spatial_features_2d"], dtype=dt)
        gt = None
        if training:
            if "gt_boxes" not in inputs:
                raise InputError("roi_head: training needs gt_boxes")
            gt = np.asarray(inputs["gt_boxes"], np.float64).reshape(B, -1, 8)
        x_part = sf2d[:B] if views else sf2d
        if training:  # batch statistics over the whole map: the full convolution
            parts, parts_cache = self._conv_part(x_part, training)
        else:  # running statistics: every pixel is independent, so only the sampled ones are computed
            parts = np.zeros((x_part.shape[0], self.part_size ** 2) + x_part.shape[2:], dt)
            parts_cache = LazyParts(parts, np.zeros((x_part.shape[0],) + x_part.shape[2:], bool), x_part)

        iters: List[_IterCache] = []
        shared_og, shared_pg = [], []
        att_og_c, att_pg_c = [], []
        all_boxes, all_cls = [], []
        iou_last = None
        self.last_stage_outputs = []
        rcnn_preds: Dict[str, Any] = {}
        cur_rois, cur_labels = rois, labels
        for i in range(self.T):
            view = min(i, n_views - 1)
            if views and i >= 1:
                cur_rois = _map_boxes(cur_rois, tp, i - 1, i).astype(dt)
            tgt = None
            if training:
                tgt = self._sample(rng, cur_rois, cur_labels, gt, i)
                cur_rois, cur_labels = tgt["rois"], tgt["roi_labels"]
            R = cur_rois.shape[1]
            flat = cur_rois.reshape(-1, 7)
            f3, f3_rows = self._view_features(feats, B, view, n_views)
            f3m, f3m_rows = self._view_features(feats_mm, B, view, n_views) if self.mm else (None, None)
            rois_score = _map_boxes(cur_rois, tp, i, 0).astype(dt) if (views and i >= 1) else cur_rois
            if not training:
                self._fill_parts(parts_cache, rois_score)
            part, pc = part_scores(parts, rois_score, self.part_size, self.part_offsets, self.part_stride)
            pooled, gc = self.grid_pool.forward(cur_rois, f3, strides, training)
            pooled_mm = gcm = fc_pg = cur_pg = None
            if self.mm:
                pooled_mm, gcm = self.grid_pool_mm.forward(cur_rois, f3m, strides, training)
            s_og, fc_og = self.shared_fc_og.forward(pooled, training, rng)
            if self.mm:
                s_pg, fc_pg = self.shared_fc_pg.forward(pooled_mm, training, rng)
            shared_og.append(s_og)
            cur_og, ca = self.att_og.forward(np.stack(shared_og))
            att_og_c.append(ca)
            final = [cur_og]
            if self.mm:
                shared_pg.append(s_pg)
                cur_pg, cam = self.att_pg.forward(np.stack(shared_pg))
                att_pg_c.append(cam)
                final.append(cur_pg)
            pcache = pcache_mm = None
            f_op = f_pp = None
            if self.point_aware:
                f_op, pcache = self.point_pool.forward(
                    cur_rois, self._view_points(inputs["points"], B, view, n_views), training, rng)
                final.append(f_op)
            if self.point_aware_mm:
                f_pp, pcache_mm = self.point_pool_mm.forward(
                    cur_rois, self._view_points(inputs["points_mm"], B, view, n_views), training, rng)
                final.append(f_pp)
            final = np.concatenate(final, axis=1)
            logit, cc = self.cls_layers[i].forward(final, training, rng)
            reg, rc = self.reg_layers[i].forward(final, training, rng)
            rcnn_cls = logit[:, 0] + part
            aux_out, aux_c = {}, {}
            if training:
                srcs = {"og": cur_og, "pg": cur_pg, "op": f_op, "pp": f_pp}
                for tag, (cls_l, reg_l) in self.aux.items():
                    a_cls, a_cc = cls_l.forward(srcs[tag], training, rng)
                    a_reg, a_rc = reg_l.forward(srcs[tag], training, rng)
                    aux_out[tag] = (a_cls[:, 0], a_reg)
                    aux_c[tag] = (a_cc, a_rc)
            boxes, bc = decode_roi_boxes(reg, flat)
            iou_c = None
            s_boxes = iou_pred = None
            if self.iou_generate:
                iou_pred, s_boxes, iou_c = self._iou_branch(training, rng, tgt, cur_rois, pooled, pooled_mm,
                                                            f3, f3m, strides, B)
            out_boxes = boxes.reshape(B, R, 7)
            out_s = s_boxes.reshape(B, R, 7) if (s_boxes is not None and not training) else None
            if views:
                out_boxes = _map_boxes(out_boxes, tp, i, None).astype(dt)
                if out_s is not None:
                    out_s = _map_boxes(out_s, tp, i, None).astype(dt)
            pred = out_boxes if out_s is None else 0.5 * (out_boxes + out_s)
            all_boxes.append(pred)
            all_cls.append(rcnn_cls.reshape(B, R, 1))
            if iou_pred is not None:
                iou_last = iou_pred
            stage_out = {"rois": flat.copy(), "roi_labels": cur_labels.reshape(-1).copy(), "rcnn_cls": rcnn_cls.reshape(-1, 1), "rcnn_reg": reg, "boxes": boxes}
            if iou_pred is not None:
                stage_out["iou"] = iou_pred.reshape(-1, 1)
            self.last_stage_outputs.append(stage_out)
            rcnn_preds[f"rcnn_cls{i}"] = rcnn_cls
            rcnn_preds[f"rcnn_reg{i}"] = reg
            for tag, (a_cls, a_reg) in aux_out.items():
                rcnn_preds[f"rcnn_cls_{tag}{i}"] = a_cls
                rcnn_preds[f"rcnn_reg_{tag}{i}"] = a_reg
            if iou_c is not None and training:
                rcnn_preds[f"rcnn_iou{i}"] = iou_c["iou_raw"]
                rcnn_preds[f"rcnn_reg_sampling{i}"] = iou_c["reg_raw"]
            iters.append(_IterCache(cur_rois, view, (gc, f3_rows), (gcm, f3m_rows), fc_og, fc_pg, pcache, pcache_mm,
                                    cc, rc, aux_c, pc, bc, iou_c, tgt))
            cur_rois = boxes.reshape(B, R, 7).copy()  # detached: the next iteration's rois (a copy: see below)
            # a size code far below zero decodes to exp(code) * size = 0 in float32 (underflow); as the next
            # iteration's anchor such a box would divide by zero, so its sizes are held at MIN_ROI_SIZE
            np.maximum(cur_rois[..., 3:6], MIN_ROI_SIZE, out=cur_rois[..., 3:6])
            if self.frozen_rois is not None and i + 1 < self.T:
                fr = self.frozen_rois[i + 1]
                if isinstance(fr, tuple):  # (rois, labels)
                    fr, cur_labels = fr[0], np.asarray(fr[1], np.int64).reshape(B, -1)
                cur_rois = np.asarray(fr, dt).reshape(B, -1, 7)
        if training:
            batch_box = all_boxes[-1]
            batch_cls = all_cls[-1]
        else:
            batch_box = np.mean(np.stack(all_boxes), axis=0).astype(dt)
            batch_cls = np.mean(np.stack(all_cls), axis=0).astype(dt)
            batch_cls[~roi_valid] = PAD_LOGIT
        outputs = {"batch_cls_preds": batch_cls, "batch_box_preds": batch_box, "cls_preds_normalized": False,
                   "rcnn_preds": rcnn_preds}
        if self.iou_generate:
            outputs["batch_iou_preds"] = iou_last.reshape(B, -1, 1)
        cache = HeadCache(iters, att_og_c, att_pg_c, parts_cache, parts.shape, roi_valid, B, bool(training),
                          views)
        return outputs, cache

    def _sample(self, rng, rois, labels, gt, i):
        """Per-image RoI sampling of iteration i (TARGET_CONFIG.STAGE{i}); canonical regression targets."""
        st = self.target_stages[i]
        B = rois.shape[0]
        out_rois, out_lab, per = [], [], []
        for b in range(B):
            g = gt[b]
            g = g[g[:, 3:6].sum(axis=1) > 0]  # the collate's zero padding
            r = rois[b].astype(np.float64)
            lab = labels[b]
            valid = r[:, 3:6].min(axis=1) > 0
            if not valid.any():  # no proposal at all: sample around the GT (or a dummy box) so shapes hold
                r = np.array([[1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]) if g.shape[0] == 0 else g[:1, :7].copy()
                lab = np.array([1 if g.shape[0] == 0 else int(g[0, 7])], np.int64)
            else:
                r, lab = r[valid], np.clip(lab[valid], 1, None)
            t = T.sample_rois(rng, r, lab, g[:, :7], g[:, 7].astype(np.int64), roi_per_image=st["ROI_PER_IMAGE"],
                              fg_ratio=st["FG_RATIO"], cls_fg=st["CLS_FG_THRESH"], cls_bg=st["CLS_BG_THRESH"],
                              cls_bg_lo=st["CLS_BG_THRESH_LO"], hard_bg_ratio=st["HARD_BG_RATIO"],
                              reg_fg=st["REG_FG_THRESH"])
            per.append(t)
            out_rois.append(t.rois)
            out_lab.append(t.roi_labels)
        dt = self.dtype
        return {"rois": np.stack(out_rois).astype(dt), "roi_labels": np.stack(out_lab), "per_image": per, "gt": gt}

    def _iou_branch(self, training, rng, tgt, rois, pooled, pooled_mm, f3, f3m, strides, B):
        """IoU joint branch: (iou_pred (B*K,), decoded boxes (B*K, 7), cache)."""
        c: Dict[str, Any] = {}
        if training:
            s_rois, s_info = self._sampling_rois(rng, tgt, len(self.last_stage_outputs))
            pooled, c["grid"] = self.grid_pool.forward(s_rois, f3, strides, training)
            if self.mm:
                pooled_mm, c["grid_mm"] = self.grid_pool_mm.forward(s_rois, f3m, strides, training)
            c["info"] = s_info
        else:
            s_rois = rois
        fs, c["fc"] = self.sampling_fc.forward(pooled, training, rng)
        if self.mm:
            fsm, c["fc_mm"] = self.sampling_fc_mm.forward(pooled_mm, training, rng)
            feat = np.concatenate([fsm, fs], axis=1)  # pseudo first (upstream)
        else:
            fsm, feat = fs[:, :0], fs
        iou, c["iou"] = self.sampling_iou.forward(feat, training, rng)
        reg, c["reg"] = self.sampling_reg.forward(feat, training, rng)
        flat = s_rois.reshape(-1, 7)
        boxes, c["boxes"] = decode_roi_boxes(reg, flat)
        c["iou_raw"], c["reg_raw"], c["rois"], c["E"] = iou[:, 0], reg, flat, fsm.shape[1]  # E: the pseudo width
        return iou[:, 0], boxes, c

    def _sampling_rois(self, rng, tgt, i):
        """The IoU branch's rois of iteration i: generated proposals + the first sampled rois, per image."""
        st = self.sampling_stages[i]
        stage = T.SamplingStage(st["SAM_PER_IMAGE"], st["RANDOM_NUM"], st["SAMPLING_EACH_BBOX"],
                                tuple(st["OFFSET_THRESHOLD"]), tuple(st["SCALE_THRESHOLD"]),
                                tuple(tuple(v) for v in st["IOU_THRESHOLD"]))
        n_total = tgt["rois"].shape[1]
        rois, info = [], []
        for b, sampled in enumerate(tgt["per_image"]):
            g = tgt["gt"][b]
            g = g[g[:, 3:6].sum(axis=1) > 0]
            if g.shape[0]:
                prop = T.generate_proposals(rng, g[:, :7], g[:, 7].astype(np.int64), stage,
                                            sam_per_image=min(st["SAM_PER_IMAGE"], n_total))
            else:
                prop = T.Proposals(np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0),
                                   np.zeros(0, np.int64))
            br = T.iou_branch_rois(sampled, prop, n_total)
            k = br.rois.shape[0]
            r, lab = br.rois, br.roi_labels
            if k < n_total:  # too few: repeat the sampled rois (shapes must hold across the batch)
                extra = np.arange(n_total - k) % sampled.rois.shape[0]
                r = np.concatenate([r, sampled.rois[extra]])
                lab = np.concatenate([lab, sampled.roi_labels[extra]])
            max_ov, assign = T.max_iou_same_class(r, lab, g[:, :7], g[:, 7].astype(np.int64))
            gt_of = g[assign, :7] if g.shape[0] else np.zeros((n_total, 7))
            if self.iou_target == "iou" or not g.shape[0]:
                iou_t = max_ov
            else:
                loss, _ = iou3d_loss(r.astype(np.float64), gt_of.astype(np.float64), kind=self.iou_target)
                iou_t = np.where(max_ov > 0, 1.0 - loss, max_ov)
            reg_fg = np.asarray(st["REG_FG_THRESH"], np.float64)
            thr = reg_fg[np.clip(lab - 1, 0, reg_fg.size - 1)] if reg_fg.size > 1 else np.full(lab.shape, reg_fg[0])
            info.append({"gt_of_rois": gt_of, "iou_target": iou_t, "max_ov": max_ov,
                         "reg_valid_mask": (max_ov > thr).astype(np.int64)})
            rois.append(r)
        return np.stack(rois).astype(self.dtype), info

    # ---- loss ----------------------------------------------------------------------------------
    def _reg_loss(self, reg, rois, gt_global, mask, weight):
        """smooth-L1 on the canonical targets + corner + bb_loss for one head: (loss, dreg)."""
        dt = reg.dtype
        gt_ct = canonical_targets(rois.astype(np.float64), gt_global)
        anchors = rois.astype(np.float64).copy()
        anchors[:, 0:3] = 0
        anchors[:, 6] = 0
        tg = encode_boxes(gt_ct, anchors).astype(dt)
        l_reg, c_reg = L.rcnn_reg_loss(reg, tg, mask, code_weights=self.code_weights, weight=self.w_reg * weight)
        dreg = L.rcnn_reg_loss_backward(1.0, c_reg)
        loss = l_reg
        terms = {"reg": l_reg}
        fg = mask > 0
        if self.w_corner > 0 and fg.any():
            boxes, bc = decode_roi_boxes(reg, rois.astype(dt))
            l_c, c_c = L.rcnn_corner_loss(boxes, gt_global.astype(dt), mask, weight=self.w_corner * weight)
            dreg = dreg + decode_roi_boxes_backward(L.rcnn_corner_loss_backward(1.0, c_c), bc)
            loss += l_c
            terms["corner"] = l_c
        # bb_loss: boxes decoded in the canonical frame (roi centre and heading zeroed) vs canonical GT
        local, dc = decode_boxes(reg, anchors.astype(dt))
        l_bb, c_bb = bb_loss_reduced(local, gt_ct.astype(dt), mask)
        l_bb *= weight
        dreg = dreg + decode_boxes_backward(bb_loss_reduced_backward(weight, c_bb), dc)
        loss += l_bb
        terms["bb"] = l_bb
        return loss, dreg, terms

    def get_loss(self, outputs: Mapping[str, Any], cache: HeadCache):
        """(rcnn_loss, terms, d_outputs): d_outputs = {"rcnn_preds": d loss / d every per-iteration prediction}."""
        if not cache.training:
            raise InputError("roi_head.get_loss: the forward did not run in training mode (no targets)")
        preds = outputs["rcnn_preds"]
        d: Dict[str, np.ndarray] = {}
        total = 0.0
        terms: Dict[str, float] = {}

        def add(name, v):
            terms[name] = terms.get(name, 0.0) + float(v)

        for i, it in enumerate(cache.iters):
            per = it.targets["per_image"]
            rois = it.rois.reshape(-1, 7).astype(np.float64)
            gt_of = np.concatenate([t.gt_of_rois for t in per])
            soft = np.concatenate([t.rcnn_cls_labels for t in per]).astype(self.dtype)
            mask = np.concatenate([t.reg_valid_mask for t in per])
            heads = [("", 1.0, 1.0)]
            for tag in self.aux:
                w = self.w_voxel_aux if tag in ("og", "pg") else self.w_point_aux
                heads.append((f"_{tag}", w, w))
            for suffix, wc, wr in heads:
                cls = preds[f"rcnn_cls{suffix}{i}"]
                reg = preds[f"rcnn_reg{suffix}{i}"]
                l_cls, c_cls = L.rcnn_cls_loss(cls, soft, weight=self.w_cls * wc)
                d[f"rcnn_cls{suffix}{i}"] = L.rcnn_cls_loss_backward(1.0, c_cls)
                l_reg, dreg, t_reg = self._reg_loss(reg, rois, gt_of, mask, wr)
                d[f"rcnn_reg{suffix}{i}"] = dreg
                total += l_cls + l_reg
                add(f"rcnn_loss_cls{suffix}", l_cls)
                for k, v in t_reg.items():
                    add(f"rcnn_loss_{k}{suffix}", v)
            if it.iou is not None:
                info = it.iou["info"]
                s_rois = it.iou["rois"].astype(np.float64)
                s_gt = np.concatenate([x["gt_of_rois"] for x in info])
                s_mask = np.concatenate([x["reg_valid_mask"] for x in info])
                l_reg, dreg, t_reg = self._reg_loss(preds[f"rcnn_reg_sampling{i}"], s_rois, s_gt, s_mask, 2.0)
                d[f"rcnn_reg_sampling{i}"] = dreg
                for k, v in t_reg.items():
                    add(f"rcnn_loss_{k}_iou_branch", v)
                pred = preds[f"rcnn_iou{i}"]
                tgt = np.concatenate([x["iou_target"] for x in info]).astype(pred.dtype)
                valid = np.concatenate([x["max_ov"] for x in info]) >= self.iou_valid
                el, c_el = L.weighted_smooth_l1(pred[:, None], tgt[:, None], valid.astype(pred.dtype), beta=IOU_BETA)
                s = 2.0 * self.w_iou / max(int(valid.sum()), 1)
                l_iou = float(el.sum() * s)
                d[f"rcnn_iou{i}"] = L.weighted_smooth_l1_backward(np.full(el.shape, s, pred.dtype), c_el)[:, 0]
                total += l_reg + l_iou
                add("rcnn_loss_iou", l_iou)
        terms["rcnn_loss"] = total
        return total, terms, {"rcnn_preds": d}

    # ---- backward ------------------------------------------------------------------------------
    def backward(self, d_outputs: Mapping[str, Any], cache: HeadCache):
        dt = self.dtype
        B = cache.B
        Tn = len(cache.iters)
        dp = dict(d_outputs.get("rcnn_preds") or {})
        d_cls_b = d_outputs.get("batch_cls_preds")
        d_box_b = d_outputs.get("batch_box_preds")
        d_iou_b = d_outputs.get("batch_iou_preds")
        if cache.views and (d_box_b is not None or d_iou_b is not None or d_cls_b is not None):
            raise InputError("roi_head.backward: the test-time multi-view outputs are not differentiated "
                             "(train with one view)")
        # which iterations the batch outputs read: all (mean) in test, the last in training
        readers = [Tn - 1] if cache.training else list(range(Tn))
        scale = 1.0 / len(readers)
        iou_on = self.iou_generate
        d_feats: Dict[str, Any] = {}
        d_feats_mm: Dict[str, Any] = {}
        d_parts = np.zeros(cache.parts_shape, dt)
        d_shared_og = [None] * Tn
        d_shared_pg = [None] * Tn

        for i in reversed(range(Tn)):
            it = cache.iters[i]
            R = it.rois.shape[1]
            flat = it.rois.reshape(-1, 7)
            d_cls = np.zeros(B * R, dt)
            d_reg = np.zeros((B * R, 7), dt)
            if f"rcnn_cls{i}" in dp:
                d_cls += dp[f"rcnn_cls{i}"]
            if f"rcnn_reg{i}" in dp:
                d_reg += dp[f"rcnn_reg{i}"]
            d_boxes = None
            d_sboxes = None
            if i in readers:
                if d_cls_b is not None:
                    g = np.asarray(d_cls_b, dt).reshape(B, R)
                    if not cache.training:
                        g = np.where(cache.roi_valid, g, 0)  # padding rows were overwritten by PAD_LOGIT
                    d_cls += (g.reshape(B * R) * scale).astype(dt)
                if d_box_b is not None:
                    g = (np.asarray(d_box_b, dt).reshape(B * R, 7) * scale).astype(dt)
                    if iou_on and not cache.training:
                        d_boxes, d_sboxes = 0.5 * g, 0.5 * g
                    else:
                        d_boxes = g
            if d_boxes is not None:
                d_reg += decode_roi_boxes_backward(d_boxes, it.boxes)
            # main heads
            d_final = self.cls_layers[i].backward(d_cls[:, None], it.cls)
            d_final = d_final + self.reg_layers[i].backward(d_reg, it.reg)
            # part score: rcnn_cls = logit + part
            d_parts += part_scores_backward(d_cls, it.part, R, self.part_size)
            E2 = 2 * self.E
            d_cur_og = d_final[:, :E2].copy()
            d_cur_pg = d_final[:, E2:2 * E2].copy() if self.mm else None
            off = (2 if self.mm else 1) * E2
            d_op = d_pp = None
            if self.point_aware:
                n = self.w_op
                d_op = d_final[:, off:off + n].copy()
                off += n
            if self.point_aware_mm:
                n = self.w_pp
                d_pp = d_final[:, off:off + n].copy()
            # aux heads (training)
            for tag, (cls_l, reg_l) in self.aux.items():
                if tag not in it.aux:
                    continue
                a_cc, a_rc = it.aux[tag]
                gc = dp.get(f"rcnn_cls_{tag}{i}")
                gr = dp.get(f"rcnn_reg_{tag}{i}")
                dsrc = 0
                if gc is not None:
                    dsrc = dsrc + cls_l.backward(np.asarray(gc, dt)[:, None], a_cc)
                if gr is not None:
                    dsrc = dsrc + reg_l.backward(np.asarray(gr, dt), a_rc)
                if isinstance(dsrc, int):
                    continue
                if tag == "og":
                    d_cur_og += dsrc
                elif tag == "pg":
                    d_cur_pg += dsrc
                elif tag == "op":
                    d_op += dsrc
                else:
                    d_pp += dsrc
            if self.point_aware:
                self.point_pool.backward(d_op, it.point)
            if self.point_aware_mm:
                self.point_pool_mm.backward(d_pp, it.point_mm)
            # cross-attention over iterations 0..i: gradients to every earlier shared feature
            g_og = self.att_og.backward(d_cur_og, cache.att_og[i])
            g_pg = self.att_pg.backward(d_cur_pg, cache.att_pg[i]) if self.mm else None
            for j in range(i + 1):
                d_shared_og[j] = g_og[j] if d_shared_og[j] is None else d_shared_og[j] + g_og[j]
                if self.mm:
                    d_shared_pg[j] = g_pg[j] if d_shared_pg[j] is None else d_shared_pg[j] + g_pg[j]
            # iteration i's shared features are final now (later iterations were processed first)
            d_pool = self.shared_fc_og.backward(d_shared_og[i], it.fc_og)
            self._add_sparse(d_feats, self.grid_pool.backward(d_pool, it.grid[0]), it.grid[1])
            if self.mm:
                d_pool_mm = self.shared_fc_pg.backward(d_shared_pg[i], it.fc_pg)
                self._add_sparse(d_feats_mm, self.grid_pool_mm.backward(d_pool_mm, it.grid_mm[0]), it.grid_mm[1])
            # IoU branch
            if it.iou is not None:
                c = it.iou
                g_iou = dp.get(f"rcnn_iou{i}")
                g_reg = dp.get(f"rcnn_reg_sampling{i}")
                if i == Tn - 1 and d_iou_b is not None:
                    gi = np.asarray(d_iou_b, dt).reshape(-1)
                    g_iou = gi if g_iou is None else g_iou + gi
                if d_sboxes is not None:
                    gs = decode_roi_boxes_backward(d_sboxes, c["boxes"])
                    g_reg = gs if g_reg is None else g_reg + gs
                if g_iou is not None or g_reg is not None:
                    K = c["rois"].shape[0]
                    g_iou = np.zeros(K, dt) if g_iou is None else np.asarray(g_iou, dt)
                    g_reg = np.zeros((K, 7), dt) if g_reg is None else np.asarray(g_reg, dt)
                    d_feat = self.sampling_iou.backward(g_iou[:, None], c["iou"])
                    d_feat = d_feat + self.sampling_reg.backward(g_reg, c["reg"])
                    E = c["E"]  # [pseudo (E wide, mm only), raw]
                    d_ps = self.sampling_fc.backward(np.ascontiguousarray(d_feat[:, E:]), c["fc"])
                    d_ps_mm = None
                    if self.mm:
                        d_ps_mm = self.sampling_fc_mm.backward(np.ascontiguousarray(d_feat[:, :E]), c["fc_mm"])
                    if "grid" in c:  # training: the branch pooled its own rois
                        self._add_sparse(d_feats, self.grid_pool.backward(d_ps, c["grid"]), it.grid[1])
                        if self.mm:
                            self._add_sparse(d_feats_mm, self.grid_pool_mm.backward(d_ps_mm, c["grid_mm"]),
                                             it.grid_mm[1])
                    else:  # test: the branch shares the main pooling (same rois)
                        self._add_sparse(d_feats, self.grid_pool.backward(d_ps, it.grid[0]), it.grid[1])
                        if self.mm:
                            self._add_sparse(d_feats_mm, self.grid_pool_mm.backward(d_ps_mm, it.grid_mm[0]),
                                             it.grid_mm[1])
        d_sf2d = self._conv_part_backward(d_parts, cache.parts)
        out = {"multi_scale_3d_features": d_feats, "spatial_features_2d": d_sf2d}
        if self.mm:
            out["multi_scale_3d_features_mm"] = d_feats_mm
        return out

    @staticmethod
    def _add_sparse(target: Dict[str, Any], d: Mapping[str, np.ndarray], rows):
        if rows is not None:
            raise InputError("roi_head.backward: gradients through test-time views are not computed")
        for k, g in d.items():
            if g is None:
                continue
            target[k] = g if k not in target else target[k] + g


__all__ = ["CPVIOUHead", "canonical_targets", "decode_roi_boxes", "decode_roi_boxes_backward", "part_grid",
           "part_scores", "part_scores_backward"]
