"""Training targets: anchors, the RPN anchor assigner, the RoI sampler and GT-based proposal generation.

Mirrors OpenPCDet `dense_heads/target_assigner/{anchor_generator, axis_aligned_target_assigner}.py`,
`roi_heads/target_assigner/proposal_target_layer.py` (upstream_spec.md §3.2, §7) and CMF-IoU's
`roi_heads/sampling_assigner/sampling_target_layer.py` (`generate_sampling_roi`, §5; paper §III-C).
Not differentiable (targets). All randomness comes from an explicit numpy Generator.

Anchors (`generate_anchors`): per class, sizes [dx, dy, dz], rotations [0, 1.57], bottom height z_b;
align_center False: x_i = x_min + i (x_max - x_min)/(nx - 1), y_j = y_min + j (y_max - y_min)/(ny - 1)
(0 + i·70.4/175 and -40 + j·80/199 for the upstream 176 × 200 map, stride 8); z = z_b + dz/2.
Layout (ny, nx, n_classes · n_rotations, 7), flattened row-major: for each y, x: class 0 rotation 0,
class 0 rotation 1, class 1 rotation 0, ... (the order of the head's 6 anchors per location).

Anchor assigner (`assign_anchor_targets`, MATCH_HEIGHT False, POS_FRACTION -1, per class):
    overlap = nearest-BEV IoU (axis-aligned after snapping each heading to the nearest axis: dx, dy
    swap when |limit_period(r, 0.5, π)| >= π/4, as upstream; `boxes3d_nearest_bev_iou`) between that
    class's anchors and GT boxes;
    labels start at -1; an anchor with the best overlap for some GT (every anchor tying that GT's
    maximum, when the maximum > 0) is positive for its argmax GT (ties: lowest GT index); anchors with
    max overlap >= matched are positive; anchors with max overlap < unmatched become 0 (background),
    except the forced best-match anchors, which are set positive again (upstream order).
    box targets: ResidualCoder(gt[argmax], anchor) for positives; reg weights 1 for positives.
    No GT of the class: all of its anchors are background (0).

RoI sampler (`sample_rois`, ProposalTargetLayer with SAMPLE_ROI_BY_EACH_CLASS):
    IoU3D of each roi with the GTs of its own label (0 when none); thresholds indexed by the roi label:
    fg: IoU >= min(REG_FG, CLS_FG); hard bg: CLS_BG_LO <= IoU < REG_FG; easy bg: IoU < CLS_BG_LO.
    fg: a random permutation, the first min(round(FG_RATIO · R), n_fg); bg: the rest, HARD_BG_RATIO of
    it hard (int(n_bg · ratio), capped at the hard count) and the remainder easy, drawn with replacement;
    only fg: R drawn with replacement; only bg: all R from bg.
    Soft labels (CLS_SCORE_TYPE roi_iou_x): 1 if IoU > CLS_FG, 0 if IoU < CLS_BG, else
    (IoU - CLS_BG)/(CLS_FG - CLS_BG). Regression mask: IoU > REG_FG. For IoU > 0 the roi label is the
    matched GT's class, so indexing by the roi label equals upstream's per-GT-class rule.

Proposal generation (`generate_proposals`, paper §III-C, upstream SAMPLING_CONFIG):
    for each split j (offset o_j, scale s_j, IoU interval [lo_j, hi_j)) and each GT, draw
    `random_num` jitters: xyz += dims · U(-o_j, o_j), dims ·= U(s_j, 1/s_j) (per axis),
    heading += U(-o_j, o_j) · π/2; keep a jitter when its best 3D IoU over all GTs is with its own GT
    and lies in [lo_j, hi_j), the first `each_bbox` per (GT, split). Then `sam_per_image` of the kept
    ones are drawn without replacement (all of them when there are fewer: upstream asserts instead).
    Two options beyond upstream (defaults = upstream): `max_rounds` repeats the draws until every
    (GT, split) has its quota, as the paper's "N_g/4 per interval" asks, and `sub_bins` splits the
    quota over equal IoU sub-bins so the kept IoUs are near uniform inside each interval.
    The interval is half-open [lo, hi) as the paper writes it; upstream tests (lo, hi] — the two differ
    only on a set of measure zero. Random draws, in order: per round and split, uniforms of shape
    (G, random_num, 7) (3 offsets, 3 scales, 1 heading), then the final subset permutation.

Bad input raises ValueError naming the argument: NaN/inf or negative box sizes, IoU thresholds outside
[0, 1], cls_fg <= cls_bg, roi/gt labels beyond the per-class threshold lists, an unknown stage, a
SamplingStage with lo >= hi, scales outside (0, 1] or random_num < 1.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..checks import InputError, check_float, check_generator, check_index, check_scalar
from ..conventions import POINT_CLOUD_RANGE
from ..ops.box_coder import encode_boxes
from ..ops.iou3d import _check_boxes, boxes_iou3d

# Upstream DENSE_HEAD.ANCHOR_GENERATOR_CONFIG (Car, Pedestrian, Cyclist)
ANCHOR_SIZES = ((3.9, 1.6, 1.56), (0.8, 0.6, 1.73), (1.76, 0.6, 1.73))
ANCHOR_BOTTOMS = (-1.78, -0.6, -0.6)
ANCHOR_ROTATIONS = (0.0, 1.57)
MATCHED_THRESHOLDS = (0.6, 0.5, 0.5)
UNMATCHED_THRESHOLDS = (0.45, 0.35, 0.35)
FEATURE_MAP_SIZE = (176, 200)  # (nx, ny): 1408 × 1600 voxels / stride 8

# Upstream TARGET_CONFIG (per stage; per class Car, Ped, Cyc)
ROI_PER_IMAGE = 160
FG_RATIO = 0.5
CLS_FG_THRESH = (0.75, 0.65, 0.65)
CLS_BG_THRESH = (0.25, 0.15, 0.15)
CLS_BG_THRESH_LO = 0.1
HARD_BG_RATIO = 0.8
REG_FG_THRESH = ((0.5, 0.45, 0.45), (0.55, 0.5, 0.5), (0.6, 0.55, 0.55))  # STAGE0, 1, 2


class SamplingStage(NamedTuple):
    sam_per_image: int
    random_num: int
    each_bbox: int
    offsets: tuple
    scales: tuple
    intervals: tuple


# Upstream ROI_HEAD.SAMPLING_CONFIG (CPVIOUHead), stages 0, 1, 2
SAMPLING_CONFIG = (
    SamplingStage(100, 50, 15, (0.1, 0.05, 0.03, 0.02), (0.9, 0.95, 0.97, 0.98),
                  ((0.7, 0.8), (0.8, 0.9), (0.9, 0.95), (0.95, 1.0))),
    SamplingStage(100, 50, 15, (0.05, 0.03, 0.02), (0.95, 0.97, 0.98), ((0.8, 0.9), (0.9, 0.95), (0.95, 1.0))),
    SamplingStage(100, 60, 40, (0.03, 0.02), (0.97, 0.98), ((0.9, 0.95), (0.95, 1.0))),
)


# --------------------------------------------------------------------------- anchors

def generate_anchors(feature_map_size=FEATURE_MAP_SIZE, point_cloud_range=POINT_CLOUD_RANGE,
                     sizes=ANCHOR_SIZES, bottoms=ANCHOR_BOTTOMS, rotations=ANCHOR_ROTATIONS) -> np.ndarray:
    """Anchors (ny, nx, n_classes · n_rot, 7) float64 (layout in the module docstring)."""
    nx = check_scalar("feature_map_size[0]", feature_map_size[0], low=2, integer=True)
    ny = check_scalar("feature_map_size[1]", feature_map_size[1], low=2, integer=True)
    r = check_float("point_cloud_range", np.asarray(point_cloud_range, dtype=np.float64), shape=(6,))
    if not (r[3] > r[0] and r[4] > r[1]):
        raise InputError(f"point_cloud_range: expected x_max > x_min and y_max > y_min, got {r.tolist()}")
    sizes = check_float("sizes", np.asarray(sizes, dtype=np.float64), shape=(None, 3))
    if (sizes <= 0).any():
        raise InputError(f"sizes: expected positive [dx, dy, dz] per class, got {sizes.tolist()}")
    bottoms = check_float("bottoms", np.asarray(bottoms, dtype=np.float64), shape=(None,))
    rotations = check_float("rotations", np.asarray(rotations, dtype=np.float64), shape=(None,))
    if len(sizes) != len(bottoms):
        raise InputError(f"bottoms: expected {len(sizes)} values (one per class), got {len(bottoms)}")
    xs = r[0] + np.arange(nx) * ((r[3] - r[0]) / (nx - 1))
    ys = r[1] + np.arange(ny) * ((r[4] - r[1]) / (ny - 1))
    na = len(sizes) * len(rotations)
    out = np.zeros((ny, nx, na, 7))
    out[..., 0] = xs[None, :, None]
    out[..., 1] = ys[:, None, None]
    k = 0
    for c, (size, zb) in enumerate(zip(sizes, bottoms)):
        for rot in rotations:
            out[:, :, k, 3:6] = size
            out[:, :, k, 2] = zb + size[2] / 2.0
            out[:, :, k, 6] = rot
            k += 1
    return out


def anchor_class_ids(n_classes=3, n_rotations=2) -> np.ndarray:
    """Class label (1-based) of each of the n_classes · n_rotations anchors of a location."""
    return np.repeat(np.arange(1, n_classes + 1), n_rotations).astype(np.int64)


# --------------------------------------------------------------------------- anchor assignment

def _nearest_bev(boxes):
    # (N, 7) -> (N, 4) axis-aligned [x1, y1, x2, y2] after snapping the heading to the nearest axis
    rot = np.abs(boxes[:, 6] - np.floor(boxes[:, 6] / np.pi + 0.5) * np.pi)
    swap = rot >= np.pi / 4  # upstream keeps [dx, dy] only for |rot| < π/4
    dx = np.where(swap, boxes[:, 4], boxes[:, 3])
    dy = np.where(swap, boxes[:, 3], boxes[:, 4])
    return np.stack([boxes[:, 0] - dx / 2, boxes[:, 1] - dy / 2, boxes[:, 0] + dx / 2, boxes[:, 1] + dy / 2], 1)


def boxes3d_nearest_bev_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """(N, M) axis-aligned BEV IoU after snapping headings to the nearest axis (OpenPCDet)."""
    boxes_a = _check_boxes("boxes_a", boxes_a).astype(np.float64)
    boxes_b = _check_boxes("boxes_b", boxes_b).astype(np.float64)
    a, b = _nearest_bev(boxes_a), _nearest_bev(boxes_b)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def _thresholds(name, values, n=None):
    """Per-class IoU thresholds: finite values in [0, 1] (n of them when n is given)."""
    v = check_float(name, np.atleast_1d(np.asarray(values, dtype=np.float64)), shape=(None,) if n is None else (n,))
    if v.size == 0 or v.min() < 0 or v.max() > 1:
        raise InputError(f"{name}: expected IoU thresholds in [0, 1], got {v.tolist()}")
    return v


class AnchorTargets(NamedTuple):
    box_cls_labels: np.ndarray  # (A,) int64: -1 ignored, 0 background, c > 0 class
    box_reg_targets: np.ndarray  # (A, 7)
    reg_weights: np.ndarray  # (A,) 1 for positives
    gt_ids: np.ndarray  # (A,) int64 matched GT row or -1


def _assign_one_class(anchors, gt_boxes, gt_labels, matched, unmatched):
    A = anchors.shape[0]
    labels = -np.ones(A, np.int64)
    gt_ids = -np.ones(A, np.int64)
    targets = np.zeros((A, 7))
    if gt_boxes.shape[0] == 0 or A == 0:
        labels[:] = 0
        return labels, targets, gt_ids
    overlap = boxes3d_nearest_bev_iou(anchors, gt_boxes)  # (A, G)
    a2g_arg = overlap.argmax(axis=1)  # first maximum: lowest GT index on ties
    a2g_max = overlap[np.arange(A), a2g_arg]
    g2a_max = overlap.max(axis=0)
    g2a_max = np.where(g2a_max == 0, -1.0, g2a_max)  # a GT with no overlap forces nothing
    forced = np.flatnonzero((overlap == g2a_max[None, :]).any(axis=1))
    labels[forced] = gt_labels[a2g_arg[forced]]
    gt_ids[forced] = a2g_arg[forced]
    pos = a2g_max >= matched
    labels[pos] = gt_labels[a2g_arg[pos]]
    gt_ids[pos] = a2g_arg[pos]
    fg = np.flatnonzero(labels > 0)
    labels[a2g_max < unmatched] = 0
    labels[forced] = gt_labels[a2g_arg[forced]]
    targets[fg] = encode_boxes(gt_boxes[a2g_arg[fg]], anchors[fg])
    gt_ids[labels <= 0] = -1
    return labels, targets, gt_ids


def assign_anchor_targets(anchors: np.ndarray, gt_boxes: np.ndarray, gt_labels: np.ndarray,
                          matched=MATCHED_THRESHOLDS, unmatched=UNMATCHED_THRESHOLDS) -> AnchorTargets:
    """Targets of one sample's anchors (ny, nx, n_classes · n_rot, 7) (or flat (A, 7) with n_classes = 1).

    Args:
        anchors: from generate_anchors (class k owns anchor slots k·n_rot .. (k+1)·n_rot - 1).
        gt_boxes: (G, 7); gt_labels: (G,) int in [1, n_classes].
        matched, unmatched: IoU thresholds per class.
    Returns AnchorTargets with flat (A,) arrays in the row-major order of `anchors`.
    """
    anchors = check_float("anchors", anchors)
    if anchors.ndim == 2:
        anchors = anchors[None, :, None, :]
    if anchors.ndim != 4 or anchors.shape[-1] != 7:
        raise InputError(f"anchors: expected shape (ny, nx, K, 7) or (A, 7), got {anchors.shape}")
    _check_boxes("anchors", anchors.reshape(-1, 7))
    n_cls = len(matched)
    if len(unmatched) != n_cls or anchors.shape[2] % n_cls:
        raise InputError(f"matched/unmatched: expected one threshold per class dividing {anchors.shape[2]} slots")
    n_rot = anchors.shape[2] // n_cls
    matched = _thresholds("matched", matched, n_cls)
    unmatched = _thresholds("unmatched", unmatched, n_cls)
    gt_boxes = _check_boxes("gt_boxes", gt_boxes).astype(np.float64)
    gt_labels = check_index("gt_labels", gt_labels, shape=(gt_boxes.shape[0],), low=1, high=n_cls + 1)
    ny, nx, K, _ = anchors.shape
    labels = np.zeros((ny, nx, K), np.int64)
    targets = np.zeros((ny, nx, K, 7))
    gt_ids = -np.ones((ny, nx, K), np.int64)
    for c in range(n_cls):
        sl = slice(c * n_rot, (c + 1) * n_rot)
        a = anchors[:, :, sl].reshape(-1, 7).astype(np.float64)
        m = np.flatnonzero(gt_labels == c + 1)
        lab, tg, ids = _assign_one_class(a, gt_boxes[m], gt_labels[m], float(matched[c]), float(unmatched[c]))
        ids = np.where(ids >= 0, m[np.maximum(ids, 0)] if m.size else -1, -1)
        labels[:, :, sl] = lab.reshape(ny, nx, n_rot)
        targets[:, :, sl] = tg.reshape(ny, nx, n_rot, 7)
        gt_ids[:, :, sl] = ids.reshape(ny, nx, n_rot)
    labels = labels.reshape(-1)
    return AnchorTargets(labels, targets.reshape(-1, 7), (labels > 0).astype(np.float64), gt_ids.reshape(-1))


# --------------------------------------------------------------------------- RoI sampling

def max_iou_same_class(rois, roi_labels, gt_boxes, gt_labels):
    """(max_overlaps (R,), gt_assignment (R,) int64): best 3D IoU with a GT of the roi's label (0, 0 if none)."""
    R = rois.shape[0]
    max_ov = np.zeros(R)
    assign = np.zeros(R, np.int64)
    for k in np.unique(roi_labels):
        rm = np.flatnonzero(roi_labels == k)
        gm = np.flatnonzero(gt_labels == k)
        if rm.size and gm.size:
            iou = boxes_iou3d(rois[rm], gt_boxes[gm]).astype(np.float64)
            arg = iou.argmax(axis=1)
            max_ov[rm] = iou[np.arange(rm.size), arg]
            assign[rm] = gm[arg]
    return max_ov, assign


class RoiTargets(NamedTuple):
    roi_index: np.ndarray  # (S,) int64 row of the sampled roi in the input
    rois: np.ndarray  # (S, 7)
    roi_labels: np.ndarray  # (S,) int64
    gt_of_rois: np.ndarray  # (S, 7) matched GT boxes
    gt_index: np.ndarray  # (S,) int64
    roi_ious: np.ndarray  # (S,)
    rcnn_cls_labels: np.ndarray  # (S,) soft labels
    reg_valid_mask: np.ndarray  # (S,) int64
    n_fg: int


def _per_label(values, labels):
    v = np.asarray(values, np.float64).reshape(-1)
    return v[np.clip(labels - 1, 0, v.size - 1)] if v.size > 1 else np.full(labels.shape, v[0])


def _sample_bg(rng, hard, easy, n, hard_ratio):
    if hard.size and easy.size:
        n_hard = min(int(n * hard_ratio), hard.size)
        return np.concatenate([hard[rng.integers(0, hard.size, n_hard)], easy[rng.integers(0, easy.size, n - n_hard)]])
    if hard.size:
        return hard[rng.integers(0, hard.size, n)]
    return easy[rng.integers(0, easy.size, n)]


def sample_rois(rng: np.random.Generator, rois, roi_labels, gt_boxes, gt_labels, stage: int = 0,
                roi_per_image=ROI_PER_IMAGE, fg_ratio=FG_RATIO, cls_fg=CLS_FG_THRESH, cls_bg=CLS_BG_THRESH,
                cls_bg_lo=CLS_BG_THRESH_LO, hard_bg_ratio=HARD_BG_RATIO, reg_fg=None) -> RoiTargets:
    """Sample `roi_per_image` rois of one image and their targets (module docstring rules).

    Args:
        rng: the Generator (fg permutation, then the bg draws).
        rois (R, 7), roi_labels (R,) in [1, C], gt_boxes (G, 7), gt_labels (G,) in [1, C].
        stage: picks REG_FG_THRESH of that stage unless reg_fg is given.
        cls_fg, cls_bg, reg_fg: per-class sequences (or one value for all).
    """
    rng = check_generator("rng", rng)
    rois = _check_boxes("rois", rois).astype(np.float64)
    roi_labels = check_index("roi_labels", roi_labels, shape=(rois.shape[0],), low=1)
    gt_boxes = _check_boxes("gt_boxes", gt_boxes).astype(np.float64)
    gt_labels = check_index("gt_labels", gt_labels, shape=(gt_boxes.shape[0],), low=1)
    if rois.shape[0] == 0:
        raise InputError("rois: expected at least one roi to sample from")
    if reg_fg is None:
        stage = check_scalar("stage", stage, low=0, high=len(REG_FG_THRESH) - 1, integer=True)
        reg_fg = REG_FG_THRESH[stage]
    n = check_scalar("roi_per_image", roi_per_image, low=1, integer=True)
    fg_ratio = check_scalar("fg_ratio", fg_ratio, low=0, high=1)
    hard_bg_ratio = check_scalar("hard_bg_ratio", hard_bg_ratio, low=0, high=1)
    cls_bg_lo = check_scalar("cls_bg_lo", cls_bg_lo, low=0, high=1)
    reg_fg, cls_fg, cls_bg = (_thresholds(k, v) for k, v in (("reg_fg", reg_fg), ("cls_fg", cls_fg), ("cls_bg", cls_bg)))
    n_cls = max(reg_fg.size, cls_fg.size, cls_bg.size)
    if n_cls > 1:
        for k, v in (("reg_fg", reg_fg), ("cls_fg", cls_fg), ("cls_bg", cls_bg)):
            if v.size not in (1, n_cls):
                raise InputError(f"{k}: expected 1 or {n_cls} per-class values, got {v.size}")
        for k, lab in (("roi_labels", roi_labels), ("gt_labels", gt_labels)):
            check_index(k, lab, low=1, high=n_cls + 1)
    if (cls_fg <= cls_bg).any():
        raise InputError(f"cls_fg: expected above cls_bg for every class, got {cls_fg.tolist()} and {cls_bg.tolist()}")
    max_ov, assign = max_iou_same_class(rois, roi_labels, gt_boxes, gt_labels)
    reg_t = _per_label(reg_fg, roi_labels)
    fg_t = np.minimum(reg_t, _per_label(cls_fg, roi_labels))
    fg = np.flatnonzero(max_ov >= fg_t)
    easy = np.flatnonzero(max_ov < cls_bg_lo)
    hard = np.flatnonzero((max_ov < reg_t) & (max_ov >= cls_bg_lo))
    n_bg_all = easy.size + hard.size
    fg_per_image = int(round(fg_ratio * n))
    if fg.size and n_bg_all:
        k = min(fg_per_image, fg.size)
        fg_s = fg[rng.permutation(fg.size)[:k]]
        bg_s = _sample_bg(rng, hard, easy, n - k, hard_bg_ratio)
    elif fg.size:
        fg_s = fg[np.floor(rng.random(n) * fg.size).astype(np.int64)]
        bg_s = np.zeros(0, np.int64)
    else:
        fg_s = np.zeros(0, np.int64)
        bg_s = _sample_bg(rng, hard, easy, n, hard_bg_ratio)
    idx = np.concatenate([fg_s, bg_s]).astype(np.int64)
    ious = max_ov[idx]
    lab = roi_labels[idx]
    hi = _per_label(cls_fg, lab)
    lo = _per_label(cls_bg, lab)
    soft = np.where(ious > hi, 1.0, np.where(ious < lo, 0.0, (ious - lo) / (hi - lo)))
    reg_mask = (ious > _per_label(reg_fg, lab)).astype(np.int64)
    gt_idx = assign[idx]
    gt_of = gt_boxes[gt_idx] if gt_boxes.shape[0] else np.zeros((idx.size, 7))
    return RoiTargets(idx, rois[idx], lab, gt_of, gt_idx, ious, soft, reg_mask, int(fg_s.size))


# --------------------------------------------------------------------------- proposal generation

class Proposals(NamedTuple):
    rois: np.ndarray  # (K, 7)
    roi_labels: np.ndarray  # (K,) the class of the source GT
    gt_index: np.ndarray  # (K,) int64 source GT row
    ious: np.ndarray  # (K,) 3D IoU with the source GT
    interval: np.ndarray  # (K,) int64 split index j


def jitter_boxes(rng, gt_boxes, n, offset, scale):
    """(G, n, 7) jittered copies of gt_boxes (module docstring); uniforms drawn as (G, n, 7)."""
    u = rng.random((gt_boxes.shape[0], n, 7))
    dims = gt_boxes[:, None, 3:6]
    out = np.repeat(gt_boxes[:, None, :], n, axis=1).copy()
    out[..., 0:3] += dims * (-offset + 2 * offset * u[..., 0:3])
    out[..., 3:6] *= scale + (1.0 / scale - scale) * u[..., 3:6]
    out[..., 6] += (-offset + 2 * offset * u[..., 6]) * (math.pi / 2)
    return out


def _check_stage(stage):
    """A SamplingStage: counts >= 0 (random_num >= 1), offsets >= 0, scales in (0, 1], 0 <= lo < hi <= 1."""
    if not isinstance(stage, SamplingStage):
        raise InputError(f"stage: expected a SamplingStage, got {type(stage).__name__}")
    check_scalar("stage.sam_per_image", stage.sam_per_image, integer=True)
    check_scalar("stage.random_num", stage.random_num, low=1, integer=True)
    check_scalar("stage.each_bbox", stage.each_bbox, low=0, integer=True)
    if not (len(stage.offsets) == len(stage.scales) == len(stage.intervals)):
        raise InputError("stage: expected as many offsets, scales and intervals")
    for j, (o, sc, iv) in enumerate(zip(stage.offsets, stage.scales, stage.intervals)):
        check_scalar(f"stage.offsets[{j}]", o, low=0)
        check_scalar(f"stage.scales[{j}]", sc, low=0, high=1, low_inclusive=False)
        if len(iv) != 2:
            raise InputError(f"stage.intervals[{j}]: expected a pair (lo, hi), got {iv!r}")
        lo = check_scalar(f"stage.intervals[{j}][0]", iv[0], low=0, high=1)
        check_scalar(f"stage.intervals[{j}][1]", iv[1], low=lo, high=1, low_inclusive=False)


def generate_proposals(rng: np.random.Generator, gt_boxes, gt_labels, stage: SamplingStage = SAMPLING_CONFIG[0],
                       sam_per_image=None, max_rounds: int = 1, sub_bins: int = 1) -> Proposals:
    """GT-based uniform proposal generation for one image (module docstring).

    Args:
        rng: the Generator. gt_boxes (G, 7), gt_labels (G,) int.
        stage: a SamplingStage (default: upstream stage 0).
        sam_per_image: overrides stage.sam_per_image; <= 0 keeps every accepted jitter (in round,
            split, GT, draw order).
        max_rounds: draw up to this many rounds of `random_num` jitters per (GT, split) until its quota
            `each_bbox` is met (1 = upstream; the narrow top intervals often stay short with 1).
        sub_bins: split each interval into this many equal IoU sub-bins, each with its share of the
            quota (each_bbox // sub_bins, the first each_bbox % sub_bins get one more), so the kept IoUs
            are near uniform inside the interval too (1 = upstream: first come, first kept).
    Random draws, in order: for each round, for each split, uniforms (G, random_num, 7); then the
    final subset permutation.
    """
    rng = check_generator("rng", rng)
    gt_boxes = _check_boxes("gt_boxes", gt_boxes).astype(np.float64)
    gt_labels = check_index("gt_labels", gt_labels, shape=(gt_boxes.shape[0],), low=0)
    _check_stage(stage)
    max_rounds = check_scalar("max_rounds", max_rounds, low=1, integer=True)
    sub_bins = check_scalar("sub_bins", sub_bins, low=1, integer=True)
    G = gt_boxes.shape[0]
    nsplit = len(stage.intervals)
    if not (len(stage.offsets) == len(stage.scales) == nsplit):
        raise InputError("stage: expected as many offsets, scales and intervals")
    quota = np.array([stage.each_bbox // sub_bins + (b < stage.each_bbox % sub_bins) for b in range(sub_bins)])
    have = np.zeros((G, nsplit, sub_bins), np.int64)
    parts = []
    for _ in range(max_rounds if G else 0):
        if np.all(have >= quota[None, None, :]):
            break
        for j, (o, s, (lo, hi)) in enumerate(zip(stage.offsets, stage.scales, stage.intervals)):
            cand = jitter_boxes(rng, gt_boxes, stage.random_num, o, s).reshape(-1, 7)
            own = np.repeat(np.arange(G), stage.random_num)
            iou = boxes_iou3d(cand, gt_boxes)
            best = iou.argmax(axis=1)
            mine = iou[np.arange(cand.shape[0]), own]
            ok = (best == own) & (mine >= lo) & (mine < hi)
            b = np.clip(((mine - lo) / (hi - lo) * sub_bins).astype(np.int64), 0, sub_bins - 1)
            for r in np.flatnonzero(ok):
                g = own[r]
                if have[g, j, b[r]] < quota[b[r]]:
                    have[g, j, b[r]] += 1
                    parts.append((r, cand[r], g, mine[r], j))
    if not parts:
        return Proposals(np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64))
    rois = np.stack([p[1] for p in parts])
    gidx = np.array([p[2] for p in parts], np.int64)
    ious = np.array([p[3] for p in parts])
    inter = np.array([p[4] for p in parts], np.int64)
    k = stage.sam_per_image if sam_per_image is None else check_scalar("sam_per_image", sam_per_image, integer=True)
    if k > 0:
        sel = rng.permutation(rois.shape[0])[:k]
        rois, gidx, ious, inter = rois[sel], gidx[sel], ious[sel], inter[sel]
    return Proposals(rois, gt_labels[gidx], gidx, ious, inter)


class IoUBranchRois(NamedTuple):
    rois: np.ndarray  # (K, 7)
    roi_labels: np.ndarray  # (K,)
    iou_targets: np.ndarray  # (K,) 3D IoU with the matched same-class GT
    generated: np.ndarray  # (K,) bool: from generate_proposals


def iou_branch_rois(sampled: RoiTargets, proposals: Proposals, n_total: int = ROI_PER_IMAGE) -> IoUBranchRois:
    """RoIs and IoU targets of the IoU branch for one image (paper §IV "uniform RoIs generation").

    The N_sp generated proposals (all of `proposals`, already drawn to `sam_per_image`) followed by
    the first n_total - N_sp sampled RPN rois, so n_total rois in all (the paper: 100 + 60 = 160).
    Upstream instead appends the first SAM_PER_IMAGE sampled rois to the generated ones; pass
    n_total = 2 · SAM_PER_IMAGE for that. Fewer sampled rois than needed: all of them are used.
    """
    n_total = check_scalar("n_total", n_total, low=0, integer=True)
    k = max(0, n_total - proposals.rois.shape[0])
    k = min(k, sampled.rois.shape[0])
    return IoUBranchRois(np.concatenate([proposals.rois, sampled.rois[:k]]),
                         np.concatenate([proposals.roi_labels, sampled.roi_labels[:k]]).astype(np.int64),
                         np.concatenate([proposals.ious, sampled.roi_ious[:k]]),
                         np.concatenate([np.ones(proposals.rois.shape[0], bool), np.zeros(k, bool)]))
