"""Rotated BEV non-maximum suppression, class-aware NMS and the IoU-classification balanced score.

Math:
    Greedy NMS: order the boxes by score, descending, stable (equal scores keep the lower index first);
    keep the first `pre_max`; walk the order, keep a box unless a kept box has BEV IoU > thresh with
    it (strictly greater suppresses, as OpenPCDet `nms_gpu`); stop after `post_max` keeps.
    Balanced score (paper §III-C, upstream Waymo `rotate_class_specific_nms_iou`):
        score = sigmoid(cls_logit)^(1 - beta_c) · iou^beta_c,  iou clipped to [0, 1],
    where iou is the IoU-branch prediction; upstream's Waymo head feeds iou = (raw + 1) · 0.5
    (`iou_from_raw=True` here).

Mirrors OpenPCDet `pcdet/ops/iou3d_nms/iou3d_nms_utils.nms_gpu` and
`pcdet/models/model_utils/model_nms_utils.{class_agnostic_nms, multi_classes_nms}`.

Shapes: boxes (N, 7) LiDAR frame (ops.iou3d), scores (N,), labels (N,) int in [1, num_classes],
keep (K,) int64 indices into the N boxes, in keep order (descending score).

Default beta: upstream publishes beta only for Waymo, RECTIFIER [0.68, 0.71, 0.65] (Vehicle,
Pedestrian, Cyclist); for KITTI the released code has no IoU factor, so beta is unknown upstream.
Our choice for KITTI is the same per-class values mapped to (Car, Pedestrian, Cyclist):
DEFAULT_BETA = (0.68, 0.71, 0.65) — the only released values, with the same class order.

Edge rules: N = 0 gives an empty keep; pre_max / post_max <= 0 mean "no limit" (upstream passes
None); NaN/inf scores are rejected. Not differentiable (an index selection). The IoU is computed
lazily, only for pairs the greedy walk needs.
"""

from __future__ import annotations

import math
from typing import Sequence, Union

import numpy as np

from .._jit import njit
from ..checks import InputError, check_array, check_float, check_index, check_scalar
from .iou3d import _check_boxes, _iou_pair, _scratch

DEFAULT_BETA = (0.68, 0.71, 0.65)
"""IoU weight beta per class (Car, Pedestrian, Cyclist), from upstream's Waymo RECTIFIER."""


@njit
def _nms_forward(keep, boxes, order, thresh, post_max):
    # keep: (P,) int64 output, boxes: (N, 7) float64, order: (P,) int64 candidate rows by score
    P = order.shape[0]
    suppressed = np.zeros(P, np.bool_)
    px, py, ids, tx, ty, tids = _scratch()
    ra = np.empty(5)
    rb = np.empty(5)
    # half diagonals for the exact circumscribed-circle early-out (as ops.iou3d), in candidate order
    rad = np.empty(P)
    cx = np.empty(P)
    cy = np.empty(P)
    for i in range(P):
        b = boxes[order[i]]
        rad[i] = 0.5 * np.sqrt(b[3] * b[3] + b[4] * b[4])
        cx[i] = b[0]
        cy[i] = b[1]
    k = 0
    for i in range(P):
        if suppressed[i]:
            continue
        keep[k] = order[i]
        k += 1
        if k >= post_max:
            break
        bi = boxes[order[i]]
        for j in range(i + 1, P):
            if not suppressed[j]:
                dx = cx[i] - cx[j]
                dy = cy[i] - cy[j]
                r = rad[i] + rad[j]
                if dx * dx + dy * dy > r * r * (1.0 + 1e-12):
                    continue
                if _iou_pair(bi, boxes[order[j]], False, ra, rb, px, py, ids, tx, ty, tids) > thresh:
                    suppressed[j] = True
    return k


def _limit(name, v):
    if v is None:
        return 0
    return check_scalar(name, v, integer=True)


def nms_bev(boxes: np.ndarray, scores: np.ndarray, thresh: float, pre_max=None, post_max=None) -> np.ndarray:
    """Greedy rotated BEV NMS; returns keep (K,) int64 (see the module docstring).

    Args:
        boxes: (N, 7) float boxes. scores: (N,) float of the same dtype.
        thresh: BEV IoU above which a lower-scored box is suppressed.
        pre_max: keep only the top `pre_max` scores before NMS (None or <= 0: all).
        post_max: at most `post_max` boxes kept (None or <= 0: all).
    """
    boxes = _check_boxes("boxes", boxes)
    scores = check_float("scores", scores, shape=(boxes.shape[0],), dtype=boxes.dtype)
    thresh = check_scalar("thresh", thresh)
    pre_max = _limit("pre_max", pre_max)
    post_max = _limit("post_max", post_max)
    order = np.argsort(-scores.astype(np.float64), kind="stable").astype(np.int64)
    if pre_max > 0:
        order = order[:pre_max]
    if order.size == 0:
        return np.zeros(0, np.int64)
    keep = np.empty(order.size, np.int64)
    k = _nms_forward(keep, np.ascontiguousarray(boxes, np.float64), order, thresh,
                     post_max if post_max > 0 else order.size)
    return keep[:k].copy()


def _nms_naive(boxes, scores, thresh):
    """The twin of nms_bev: full IoU matrix, then the greedy walk in Python (for tests)."""
    from .iou3d import boxes_iou_bev

    order = np.argsort(-scores, kind="stable")
    iou = boxes_iou_bev(boxes, boxes)
    keep = []
    for i in order:
        if all(iou[i, j] <= thresh for j in keep):
            keep.append(int(i))
    return np.array(keep, np.int64)


def _per_class(name, value, num_classes):
    if np.isscalar(value) or value is None:
        return [value] * num_classes
    value = list(value)
    if len(value) != num_classes:
        raise InputError(f"{name}: expected a scalar or {num_classes} values (one per class), got {len(value)}")
    return value


def class_aware_nms(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, num_classes: int,
                    thresh: Union[float, Sequence[float]], pre_max=None, post_max=None,
                    score_thresh: float = None) -> np.ndarray:
    """NMS run separately per class; keep (K,) int64, class 1's keeps first, then class 2's, ...

    thresh, pre_max, post_max: a scalar or one value per class (upstream Waymo lists, e.g.
    NMS_THRESH [0.8, 0.55, 0.55]). score_thresh: keep only scores >= score_thresh before NMS
    (OpenPCDet's rule); None keeps all.
    """
    boxes = _check_boxes("boxes", boxes)
    scores = check_float("scores", scores, shape=(boxes.shape[0],), dtype=boxes.dtype)
    num_classes = check_scalar("num_classes", num_classes, low=1, integer=True)
    labels = check_index("labels", labels, shape=(boxes.shape[0],), low=1, high=num_classes + 1)
    th = _per_class("thresh", thresh, num_classes)
    pre = _per_class("pre_max", pre_max, num_classes)
    post = _per_class("post_max", post_max, num_classes)
    out = []
    for c in range(1, num_classes + 1):
        mask = labels == c
        if score_thresh is not None:
            mask &= scores >= check_scalar("score_thresh", score_thresh)
        idx = np.flatnonzero(mask).astype(np.int64)
        if idx.size:
            out.append(idx[nms_bev(boxes[idx], scores[idx], th[c - 1], pre[c - 1], post[c - 1])])
    return np.concatenate(out) if out else np.zeros(0, np.int64)


@njit
def _balanced_score_forward(out, cls_logits, iou, labels, beta):
    # out: (N,), cls_logits: (N,), iou: (N,), labels: (N,) int64 in [1, C], beta: (C,)
    for n in range(cls_logits.shape[0]):
        x = cls_logits[n]
        p = 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))
        q = min(max(iou[n], 0.0), 1.0)
        b = beta[labels[n] - 1]
        out[n] = p ** (1.0 - b) * q ** b


def balanced_score(cls_logits: np.ndarray, iou: np.ndarray, labels: np.ndarray, beta=DEFAULT_BETA,
                   iou_from_raw: bool = False) -> np.ndarray:
    """score (N,) = sigmoid(cls_logits)^(1 - beta[label-1]) · clip(iou, 0, 1)^beta[label-1].

    Args:
        cls_logits: (N,) float class logits. iou: (N,) IoU predictions, same dtype.
        labels: (N,) int class labels in [1, len(beta)].
        beta: per-class IoU weights in [0, 1] (default DEFAULT_BETA, see the module docstring).
        iou_from_raw: map iou = (iou + 1) · 0.5 first (upstream's Waymo head, raw output in [-1, 1]).
    Not differentiable here (post-processing only).
    """
    cls_logits = check_float("cls_logits", cls_logits, shape=(None,))
    iou = check_float("iou", iou, shape=(cls_logits.shape[0],), dtype=cls_logits.dtype)
    beta = check_array("beta", np.asarray(beta, dtype=np.float64), shape=(None,))
    if beta.size == 0 or beta.min() < 0 or beta.max() > 1:
        raise InputError(f"beta: expected values in [0, 1], got {beta.tolist()}")
    labels = check_index("labels", labels, shape=(cls_logits.shape[0],), low=1, high=beta.size + 1)
    q = iou.astype(np.float64)
    if iou_from_raw:
        q = (q + 1.0) * 0.5
    out = np.empty(cls_logits.shape[0], np.float64)
    _balanced_score_forward(out, cls_logits.astype(np.float64), q, labels, beta)
    return out.astype(cls_logits.dtype, copy=False)
