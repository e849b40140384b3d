"""dense_head = AnchorHeadSingle (upstream_spec.md §3.2; OpenPCDet `dense_heads/anchor_head_single.py`,
`anchor_head_template.py`), with the VirConv anchor mask, the RPN losses and the proposal layer.

Maps (1x1 convolutions on spatial_features_2d (B, C, H, W), computed as one GEMM with the three weights
stacked, then split): conv_cls -> A * n_cls, conv_box -> A * 7, conv_dir_cls -> A * NUM_DIR_BINS, each
permuted to (B, H, W, ·) as upstream. Init as upstream: conv_cls bias -log((1 - 0.01) / 0.01),
conv_box weight N(0, 0.001); the rest torch's default Conv2d init.

Anchors (ANCHOR_GENERATOR_CONFIG, models.targets.generate_anchors): one size and one bottom height per
class, rotations per class, align_center False, feature map (nx, ny) = grid_size[:2] // feature_map_stride;
flattened (y, x, a) so anchor n = (y * nx + x) * A + a, A = sum over classes of len(anchor_rotations),
class-major within a location. batch_cls_preds (B, N, n_cls), N = H W A, in the same order.

Anchor mask (VirConv's trick, §3.2, applied in training and test). A BEV cell is a feature-map cell
(voxel_size · feature_map_stride, 0.4 m); a coarse cell is MASK_COARSE = 10 x 10 BEV cells (4 m). Every
raw point (batch "points", inside the point-cloud range) occupies the coarse cell c = floor((p - min) / 4 m)
(per axis). Marked BEV rows / columns per occupied coarse cell (cy, cx):
  - default (ANCHOR_MASK_UPSTREAM False): per sample, rows [10 cy - 10, 10 cy + 19] x columns
    [10 cx - 10, 10 cx + 19], clipped to the map: the occupied coarse cell and its 8 neighbours, a
    symmetric window (an object straddling the far edge of an occupied cell keeps its anchors, which
    upstream's window drops), no wrap-around, and samples do not unmask each other.
  - ANCHOR_MASK_UPSTREAM True (upstream as released, §3.2 and §11 item 11): rows [10 cy - 10, 10 cy + 9] x
    columns [10 cx - 10, 10 cx + 9] (asymmetric: the cell and the one below it), a negative index k
    wrapping around to n + k (Python indexing: points in the first coarse row also mark the last ten
    BEV rows), indices >= n dropped, and one mask for the whole batch from every sample's points.
  - ANCHOR_MASK False: every anchor is kept.
An anchor is kept when its BEV cell is marked. Masked anchors (anchor_mask False):
  - targets: assigned over the kept anchors only (each class's AxisAlignedTargetAssigner sees the kept
    anchors, so a GT's forced best match is its best kept anchor); masked anchors get label -1
    ("don't care"): no classification, box or direction loss, and not counted in the positives;
  - proposals: never proposed (the proposal layer ranks kept anchors only);
  - batch_cls_preds / batch_box_preds still hold every anchor (fixed shape (B, N, ·)); "anchor_mask"
    (B, N) bool is written beside them for any post-processing.

Targets (models.targets.assign_anchor_targets per class; MATCH_HEIGHT False, POS_FRACTION -1): gt_boxes
(B, M, 8) [box, class 1..n_cls], all-zero rows are padding. Direction targets: the bin of
limit_period(target heading - DIR_OFFSET, 0, 2π) (ops.box_coder.direction_targets), target heading =
anchor heading + heading residual.

Loss (`get_loss`, standard OpenPCDet, ops.losses.rpn_*): per sample, n_pos = max(#(label > 0), 1);
    cls = sum focal(alpha 0.25, gamma 2)(cls logits, one-hot(label)) over cared anchors (label >= 0) / n_pos
    loc = sum smooth-L1(beta 1/9, code weights, sin-difference on the heading) over positives / n_pos
    dir = sum softmax-CE over positives / n_pos
each summed over the samples, divided by B and multiplied by LOSS_WEIGHTS cls_weight 1.0, loc_weight
2.0, dir_weight 0.2; rpn_loss = cls + loc + dir. Terms: rpn_loss_cls, rpn_loss_loc, rpn_loss_dir, rpn_loss.

Decoding: ResidualCoder (ops.box_coder.decode_boxes) of box_preds on the anchors, then the heading
limit_period(r - DIR_OFFSET, DIR_LIMIT_OFFSET, π) + DIR_OFFSET + π · argmax(dir_cls_preds).
Proposals (models.proposal.proposal_layer) when an NMS config is given: model_info["nms_config"] (the
detector passes ROI_HEAD.NMS_CONFIG) or DENSE_HEAD.NMS_CONFIG.

Batch keys: reads "spatial_features_2d", "points", "batch_size" (and in training "gt_boxes":
`reads_training`); writes "cls_preds", "box_preds", "dir_cls_preds" (B, H, W, A·c), "batch_cls_preds"
(B, N, n_cls), "batch_box_preds" (B, N, 7), "cls_preds_normalized" (False), "anchor_mask" (B, N) and,
with an NMS config, "rois", "roi_scores", "roi_labels", "has_class_labels".

Backward: from d cls_preds / box_preds / dir_cls_preds (and d batch_cls_preds, d batch_box_preds through
the decoding: d heading passes unchanged through the direction shift) to d spatial_features_2d and the
three convolutions' weights and biases.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, NamedTuple, Optional

import numpy as np

from ..checks import InputError, check_float
from ..nn import init
from ..nn.params import Scope
from ..ops import dense as D
from ..ops import losses as L
from ..ops.box_coder import (clamp_size_codes, clamp_size_codes_backward, decode_boxes, decode_boxes_backward,
                             decode_direction, direction_targets)
from . import targets as T
from .proposal import nms_section, proposal_layer
from .stage import Stage

MASK_COARSE = 10
"""BEV cells per coarse anchor-mask cell along each axis (upstream: 0.05 m · 8 · 10 = 4 m)."""


# --------------------------------------------------------------------------- anchor mask

def anchor_mask_cells(points: np.ndarray, batch_size: int, feature_map_size, point_cloud_range, cell_size,
                      upstream: bool = False) -> np.ndarray:
    """Marked BEV cells (B, ny, nx) bool from the raw points (module docstring rule).

    Args:
        points: (P, 1 + C) [batch, x, y, z, ...].
        batch_size: B.
        feature_map_size: (nx, ny).
        point_cloud_range: (6,) [x_min, y_min, z_min, x_max, y_max, z_max].
        cell_size: (2,) BEV cell size in metres (x, y) = voxel_size[:2] · feature_map_stride.
        upstream: upstream's asymmetric, wrapping, batch-wide window instead of the default.
    """
    points = check_float("points", points, shape=(None, None))
    if points.shape[1] < 3:
        raise InputError(f"points: expected (P, 1 + C) [batch, x, y, ...], got {points.shape}")
    nx, ny = int(feature_map_size[0]), int(feature_map_size[1])
    r = np.asarray(point_cloud_range, np.float64)
    cs = np.asarray(cell_size, np.float64)
    coarse = cs * MASK_COARSE
    b = points[:, 0].astype(np.int64)
    if points.shape[0] and (np.any(b < 0) or np.any(b >= batch_size) or np.any(points[:, 0] != b)):
        raise InputError(f"points: the batch column must hold integers in [0, {batch_size})")
    x = points[:, 1].astype(np.float64)
    y = points[:, 2].astype(np.float64)
    inside = (x >= r[0]) & (x < r[3]) & (y >= r[1]) & (y < r[4])
    cx = np.floor((x[inside] - r[0]) / coarse[0]).astype(np.int64)
    cy = np.floor((y[inside] - r[1]) / coarse[1]).astype(np.int64)
    b = b[inside]
    # occupancy of the coarse cells at index + 1 (a margin row / column on each side); a coarse index past
    # ceil(n / 10) marks no BEV cell under either window, so it is clipped to ceil(n / 10) + 1, never read
    ncy, ncx = -(-ny // MASK_COARSE) + 3, -(-nx // MASK_COARSE) + 3
    occ = np.zeros((batch_size, ncy, ncx), bool)
    occ[b, np.minimum(cy, ncy - 2) + 1, np.minimum(cx, ncx - 2) + 1] = True
    # BEV row r = 10 k + m (0 <= m < 10) is marked by coarse row cy iff lo <= r - 10 cy <= hi:
    #   default [-10, 19]  <=>  cy in {k - 1, k, k + 1}   (the 3 x 3 coarse neighbourhood)
    #   upstream [-10, 9]  <=>  cy in {k, k + 1}          (plus the wrap of cy = 0's rows -10..-1)
    shifts = (-1, 0, 1) if not upstream else (0, 1)
    dil = np.zeros_like(occ)
    for dy in shifts:
        for dx in shifts:
            dil[:, 1:-1, 1:-1] |= occ[:, 1 + dy:ncy - 1 + dy, 1 + dx:ncx - 1 + dx]
    rows = np.arange(ny) // MASK_COARSE + 1
    cols = np.arange(nx) // MASK_COARSE + 1
    mask = dil[:, rows[:, None], cols[None, :]]
    if upstream:
        # cy = 0 also marks rows -10..-1, i.e. ny - 10 .. ny - 1, with its columns; cx = 0 likewise columns
        # nx - 10 .. nx - 1; and both at once the corner block
        wrap_r = max(ny - MASK_COARSE, 0)
        wrap_c = max(nx - MASK_COARSE, 0)
        c_of = np.zeros((batch_size, nx), bool)  # columns marked by the occupied cells of coarse row 0
        r_of = np.zeros((batch_size, ny), bool)  # rows marked by the occupied cells of coarse column 0
        for dx in shifts:
            c_of |= occ[:, 1, 1 + dx:ncx - 1 + dx][:, cols - 1]
        for dy in shifts:
            r_of |= occ[:, 1 + dy:ncy - 1 + dy, 1][:, rows - 1]
        mask[:, wrap_r:, :] |= c_of[:, None, :]
        mask[:, :, wrap_c:] |= r_of[:, :, None]
        mask[:, wrap_r:, wrap_c:] |= occ[:, 1, 1][:, None, None]
        mask = np.broadcast_to(mask.any(axis=0), mask.shape).copy()  # one mask for the batch
    return mask


# --------------------------------------------------------------------------- config

class AnchorConfig(NamedTuple):
    class_names: tuple
    sizes: np.ndarray  # (n_cls, 3)
    bottoms: np.ndarray  # (n_cls,)
    rotations: tuple  # per class, a tuple of angles
    matched: tuple
    unmatched: tuple
    stride: int


def _anchor_config(cfg, class_names) -> AnchorConfig:
    gen = cfg.get("ANCHOR_GENERATOR_CONFIG")
    if not isinstance(gen, (list, tuple)) or len(gen) == 0:
        raise InputError("DENSE_HEAD.ANCHOR_GENERATOR_CONFIG: expected a non-empty list, one entry per class")
    names = [g.get("class_name") for g in gen]
    if list(class_names) and names != list(class_names):
        raise InputError(f"DENSE_HEAD.ANCHOR_GENERATOR_CONFIG: class names {names} differ from the classes "
                         f"{list(class_names)}")
    sizes, bottoms, rots, m, u, strides = [], [], [], [], [], []
    for i, g in enumerate(gen):
        key = f"DENSE_HEAD.ANCHOR_GENERATOR_CONFIG[{i}]"
        s = np.asarray(g.get("anchor_sizes", []), np.float64)
        h = np.asarray(g.get("anchor_bottom_heights", []), np.float64)
        if s.shape != (1, 3) or (s <= 0).any():
            raise InputError(f"{key}.anchor_sizes: expected one positive [dx, dy, dz], got {g.get('anchor_sizes')!r}")
        if h.shape != (1,):
            raise InputError(f"{key}.anchor_bottom_heights: expected one height, got {g.get('anchor_bottom_heights')!r}")
        if g.get("align_center", False):
            raise InputError(f"{key}.align_center: only False (upstream's value) is implemented")
        r = g.get("anchor_rotations", [])
        if not isinstance(r, (list, tuple)) or len(r) == 0:
            raise InputError(f"{key}.anchor_rotations: expected a non-empty list")
        sizes.append(s[0])
        bottoms.append(float(h[0]))
        rots.append(tuple(float(v) for v in r))
        m.append(float(g.get("matched_threshold", 0.6)))
        u.append(float(g.get("unmatched_threshold", 0.45)))
        strides.append(int(g.get("feature_map_stride", 8)))
    if len(set(strides)) != 1 or strides[0] < 1:
        raise InputError(f"DENSE_HEAD.ANCHOR_GENERATOR_CONFIG: one positive feature_map_stride for all classes, got {strides}")
    return AnchorConfig(tuple(names), np.array(sizes), np.array(bottoms), tuple(rots), tuple(m), tuple(u), strides[0])


def build_anchors(acfg: AnchorConfig, feature_map_size, point_cloud_range):
    """(anchors (ny, nx, A, 7) float64, class id (A,) 1-based) in upstream's per-location order."""
    parts, ids = [], []
    for c in range(len(acfg.class_names)):
        a = T.generate_anchors(feature_map_size, point_cloud_range, acfg.sizes[c:c + 1], acfg.bottoms[c:c + 1],
                               acfg.rotations[c])
        parts.append(a)
        ids += [c + 1] * a.shape[2]
    return np.concatenate(parts, axis=2), np.array(ids, np.int64)


# --------------------------------------------------------------------------- the head

class HeadCache(NamedTuple):
    conv: Any  # conv1x1 cache of the stacked 1x1 convolutions
    decode: Any  # (DecodeCache of batch_box_preds, the clamped size codes' mask or None)
    shape: tuple  # (B, H, W)
    targets: Optional[Dict[str, np.ndarray]]  # training: box_cls_labels, box_reg_targets, dir_targets (B, N, ·)


class AnchorHeadSingle(Stage):
    """OpenPCDet's AnchorHeadSingle with the VirConv anchor mask (module docstring)."""

    name = "dense_head"
    reads = ("spatial_features_2d", "points", "batch_size")
    reads_training = ("gt_boxes",)

    def __init__(self, model_cfg: Mapping, scope: Scope, model_info: Mapping, *, rng: np.random.Generator,
                 dtype=np.float32):
        self.dtype = np.dtype(dtype)
        self.params = scope.params
        self.scope = scope
        class_names = tuple(model_info.get("class_names", ()))
        self.acfg = _anchor_config(model_cfg, class_names)
        self.num_class = len(self.acfg.class_names)
        grid = np.asarray(model_info["grid_size"], np.int64)
        self.point_cloud_range = np.asarray(model_info["point_cloud_range"], np.float64)
        voxel = np.asarray(model_info["voxel_size"], np.float64)
        st = self.acfg.stride
        self.feature_map_size = (int(grid[0]) // st, int(grid[1]) // st)  # (nx, ny)
        self.cell_size = voxel[:2] * st
        self.anchors, self.anchor_class = build_anchors(self.acfg, self.feature_map_size, self.point_cloud_range)
        self.num_anchors_per_location = int(self.anchors.shape[2])
        self.anchors_flat = self.anchors.reshape(-1, 7)
        if model_cfg.get("CLASS_AGNOSTIC", False):
            raise InputError("DENSE_HEAD.CLASS_AGNOSTIC: only False (upstream's value) is implemented")
        if not model_cfg.get("USE_DIRECTION_CLASSIFIER", True):
            raise InputError("DENSE_HEAD.USE_DIRECTION_CLASSIFIER: only True (upstream's value) is implemented")
        self.dir_offset = float(model_cfg.get("DIR_OFFSET", 0.78539))
        self.dir_limit_offset = float(model_cfg.get("DIR_LIMIT_OFFSET", 0.0))
        self.num_dir_bins = int(model_cfg.get("NUM_DIR_BINS", 2))
        lw = dict(model_cfg.get("LOSS_CONFIG", {}).get("LOSS_WEIGHTS", {}))
        self.cls_weight = float(lw.get("cls_weight", 1.0))
        self.loc_weight = float(lw.get("loc_weight", 2.0))
        self.dir_weight = float(lw.get("dir_weight", 0.2))
        self.code_weights = np.asarray(lw.get("code_weights", [1.0] * 7), np.float64)
        if self.code_weights.shape != (7,):
            raise InputError(f"DENSE_HEAD.LOSS_CONFIG.LOSS_WEIGHTS.code_weights: expected 7 values, got "
                             f"{self.code_weights.tolist()}")
        self.use_mask = bool(model_cfg.get("ANCHOR_MASK", True))
        self.mask_upstream = bool(model_cfg.get("ANCHOR_MASK_UPSTREAM", False))
        self.nms_config = model_info.get("nms_config", model_cfg.get("NMS_CONFIG"))
        if self.nms_config is not None:
            nms_section(self.nms_config, True), nms_section(self.nms_config, False)  # validated now
        c_in = model_info.get("num_bev_features")  # backbone_2d's, as OpenPCDet's model_info_dict carries it
        if not isinstance(c_in, (int, np.integer)) or c_in < 1:
            raise InputError(f"model_info['num_bev_features']: expected a positive int, got {c_in!r}")
        self.in_channels = int(c_in)
        A, C, nb = self.num_anchors_per_location, self.num_class, self.num_dir_bins
        dt = self.dtype
        self.splits = (A * C, A * 7, A * nb)
        scope.add("conv_cls.weight", init.kaiming_uniform(rng, (A * C, c_in, 1, 1), dtype=dt))
        init.default_bias_uniform(rng, A * C, c_in)  # torch draws it before init_weights overwrites it
        scope.add("conv_cls.bias", init.prior_bias(A * C, 0.01, dtype=dt))
        scope.add("conv_box.weight", init.normal(rng, (A * 7, c_in, 1, 1), 0.001, dtype=dt))
        scope.add("conv_box.bias", init.default_bias_uniform(rng, A * 7, c_in, dtype=dt))
        scope.add("conv_dir_cls.weight", init.kaiming_uniform(rng, (A * nb, c_in, 1, 1), dtype=dt))
        scope.add("conv_dir_cls.bias", init.default_bias_uniform(rng, A * nb, c_in, dtype=dt))
        self.writes = ("cls_preds", "box_preds", "dir_cls_preds", "batch_cls_preds", "batch_box_preds",
                       "cls_preds_normalized", "anchor_mask")
        if self.nms_config is not None:
            self.writes += ("rois", "roi_scores", "roi_labels", "has_class_labels")

    _CONVS = ("conv_cls", "conv_box", "conv_dir_cls")

    # ---- pieces ------------------------------------------------------------------------------------
    def anchor_mask(self, points: Optional[np.ndarray], batch_size: int) -> np.ndarray:
        """(B, N) bool: the kept anchors (module docstring)."""
        nx, ny = self.feature_map_size
        A = self.num_anchors_per_location
        if not self.use_mask:
            return np.ones((batch_size, ny * nx * A), bool)
        cells = anchor_mask_cells(points, batch_size, self.feature_map_size, self.point_cloud_range,
                                  self.cell_size, upstream=self.mask_upstream)
        return np.repeat(cells.reshape(batch_size, ny * nx), A, axis=1)

    def assign_targets(self, gt_boxes: np.ndarray, anchor_mask: np.ndarray) -> Dict[str, np.ndarray]:
        """box_cls_labels (B, N) int64, box_reg_targets (B, N, 7) float64, dir_targets (B, N) int64."""
        B, N = anchor_mask.shape
        gt_boxes = check_float("gt_boxes", gt_boxes, shape=(B, None, 8))
        anchors = self.anchors_flat
        slot_class = np.tile(self.anchor_class, N // self.num_anchors_per_location)  # (N,)
        labels = -np.ones((B, N), np.int64)
        reg = np.zeros((B, N, 7))
        for b in range(B):
            g = gt_boxes[b].astype(np.float64)
            g = g[np.any(g != 0, axis=1)]  # zero rows are padding
            gl = np.rint(g[:, 7]).astype(np.int64)
            if g.shape[0] and (np.any(gl < 1) or np.any(gl > self.num_class) or np.any(g[:, 7] != gl)):
                raise InputError(f"gt_boxes[{b}]: class ids must be integers in [1, {self.num_class}]")
            for c in range(self.num_class):
                idx = np.flatnonzero((slot_class == c + 1) & anchor_mask[b])
                if idx.size == 0:
                    continue
                gc = g[gl == c + 1, :7]
                t = T.assign_anchor_targets(anchors[idx], gc, np.ones(gc.shape[0], np.int64),
                                            matched=(self.acfg.matched[c],), unmatched=(self.acfg.unmatched[c],))
                labels[b, idx] = np.where(t.box_cls_labels > 0, c + 1, t.box_cls_labels)
                reg[b, idx] = t.box_reg_targets
        heading = (reg[..., 6] + anchors[None, :, 6]).reshape(-1)
        dir_t = direction_targets(heading, self.dir_offset, self.num_dir_bins).reshape(B, N)
        return {"box_cls_labels": labels, "box_reg_targets": reg, "dir_targets": dir_t}

    def generate_predicted_boxes(self, box_preds: np.ndarray, dir_cls_preds: np.ndarray):
        """(batch_box_preds (B, N, 7), decode cache) from the maps (B, H, W, A·7), (B, H, W, A·bins)."""
        B = box_preds.shape[0]
        N = self.anchors_flat.shape[0]
        enc = box_preds.reshape(B * N, 7)
        anchors = np.broadcast_to(self.anchors_flat.astype(self.dtype), (B, N, 7)).reshape(B * N, 7)
        enc, over = clamp_size_codes(enc)  # ours, as the RoI head's decode (ops.box_coder.MAX_SIZE_CODE)
        boxes, dc = decode_boxes(enc, anchors)
        dir_labels = np.argmax(dir_cls_preds.reshape(B * N, self.num_dir_bins), axis=1)  # ties: lowest bin
        boxes = boxes.copy()
        boxes[:, 6] = decode_direction(boxes[:, 6], dir_labels, self.dir_offset, self.dir_limit_offset,
                                       self.num_dir_bins)
        return boxes.reshape(B, N, 7), (dc, over)

    def _check_x(self, x):
        nx, ny = self.feature_map_size
        return check_float("spatial_features_2d", x, shape=(None, self.in_channels, ny, nx), dtype=self.dtype)

    def _stacked_weights(self):
        p = self.scope
        w = np.concatenate([p[f"{c}.weight"] for c in self._CONVS], axis=0)
        b = np.concatenate([p[f"{c}.bias"] for c in self._CONVS], axis=0)
        return w, b

    # ---- the stage protocol ------------------------------------------------------------------------
    def forward(self, inputs: Mapping[str, Any], training: bool):
        x = self._check_x(inputs["spatial_features_2d"])
        B, _, H, W = x.shape
        bs = inputs.get("batch_size", B)
        if int(bs) != B:
            raise InputError(f"batch_size: {bs} differs from spatial_features_2d's batch {B}")
        w, b = self._stacked_weights()
        maps, cc = D.conv1x1(x, w, b)  # (B, A (C + 7 + bins), H, W)
        maps = np.ascontiguousarray(maps.transpose(0, 2, 3, 1))
        s0, s1, _ = self.splits
        cls_preds = np.ascontiguousarray(maps[..., :s0])
        box_preds = np.ascontiguousarray(maps[..., s0:s0 + s1])
        dir_preds = np.ascontiguousarray(maps[..., s0 + s1:])
        N = H * W * self.num_anchors_per_location
        points = inputs.get("points") if self.use_mask else None
        if self.use_mask and points is None:
            raise InputError("dense_head: batch is missing 'points' (the anchor mask needs the raw points)")
        mask = self.anchor_mask(points, B)
        boxes, dc = self.generate_predicted_boxes(box_preds, dir_preds)
        out = {"cls_preds": cls_preds, "box_preds": box_preds, "dir_cls_preds": dir_preds,
               "batch_cls_preds": cls_preds.reshape(B, N, self.num_class), "batch_box_preds": boxes,
               "cls_preds_normalized": False, "anchor_mask": mask}
        targets = None
        if training:
            if "gt_boxes" not in inputs:
                raise InputError("dense_head: batch is missing 'gt_boxes' (needed in training)")
            targets = self.assign_targets(inputs["gt_boxes"], mask)
        if self.nms_config is not None:
            out.update(proposal_layer(boxes, out["batch_cls_preds"], self.nms_config, training, mask))
        return out, HeadCache(cc, dc, (B, H, W), targets)

    def get_loss(self, outputs: Mapping[str, Any], cache: HeadCache):
        """(rpn_loss, terms, d_outputs) with d_outputs = d rpn_loss / d {cls_preds, box_preds, dir_cls_preds}."""
        if cache.targets is None:
            raise InputError("dense_head.get_loss: the forward did not run in training mode (no targets)")
        B, H, W = cache.shape
        N = H * W * self.num_anchors_per_location
        t = cache.targets
        dt = self.dtype
        cls = outputs["cls_preds"].reshape(B, N, self.num_class)
        box = outputs["box_preds"].reshape(B, N, 7)
        dirp = outputs["dir_cls_preds"].reshape(B, N, self.num_dir_bins)
        labels = t["box_cls_labels"]
        l_cls, c_cls = L.rpn_cls_loss(cls, labels, cls_weight=self.cls_weight)
        l_loc, c_loc = L.rpn_box_loss(box, t["box_reg_targets"].astype(dt), labels, code_weights=self.code_weights,
                                      loc_weight=self.loc_weight)
        l_dir, c_dir = L.rpn_dir_loss(dirp, t["dir_targets"], labels, dir_weight=self.dir_weight)
        loss = l_cls + l_loc + l_dir
        terms = {"rpn_loss_cls": l_cls, "rpn_loss_loc": l_loc, "rpn_loss_dir": l_dir, "rpn_loss": loss}
        d = {"cls_preds": L.rpn_cls_loss_backward(1.0, c_cls).reshape(outputs["cls_preds"].shape),
             "box_preds": L.rpn_box_loss_backward(1.0, c_loc).reshape(outputs["box_preds"].shape),
             "dir_cls_preds": L.rpn_dir_loss_backward(1.0, c_dir).reshape(outputs["dir_cls_preds"].shape)}
        return loss, terms, d

    def backward(self, d_outputs: Mapping[str, Any], cache: HeadCache) -> Dict[str, np.ndarray]:
        B, H, W = cache.shape
        A = self.num_anchors_per_location
        dt = self.dtype
        s0, s1, s2 = self.splits
        parts = []
        for key, c in (("cls_preds", s0), ("box_preds", s1), ("dir_cls_preds", s2)):
            g = d_outputs.get(key)
            g = np.zeros((B, H, W, c), dt) if g is None else check_float(f"d {key}", g, shape=(B, H, W, c), dtype=dt)
            parts.append(g)
        g = d_outputs.get("batch_cls_preds")
        if g is not None:
            g = check_float("d batch_cls_preds", g, shape=(B, H * W * A, self.num_class), dtype=dt)
            parts[0] = parts[0] + g.reshape(B, H, W, s0)
        g = d_outputs.get("batch_box_preds")
        if g is not None:
            g = check_float("d batch_box_preds", g, shape=(B, H * W * A, 7), dtype=dt)
            # forward: boxes = decode(box_preds); heading += a piecewise-constant shift (derivative 1)
            dc, over = cache.decode
            denc = clamp_size_codes_backward(decode_boxes_backward(g.reshape(-1, 7), dc), over)
            parts[1] = parts[1] + denc.reshape(B, H, W, s1)
        dmaps = np.ascontiguousarray(np.concatenate(parts, axis=3).transpose(0, 3, 1, 2))
        dx, dw, db = D.conv1x1_backward(dmaps, cache.conv)
        o = 0
        for name, c in zip(self._CONVS, self.splits):
            self.params.accumulate_grad(self.scope.name(f"{name}.weight"), np.ascontiguousarray(dw[o:o + c]))
            self.params.accumulate_grad(self.scope.name(f"{name}.bias"), np.ascontiguousarray(db[o:o + c]))
            o += c
        return {"spatial_features_2d": dx}
