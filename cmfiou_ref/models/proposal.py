"""The proposal layer: RPN boxes -> RoIs (upstream_spec.md §4.1; OpenPCDet RoIHeadTemplate.proposal_layer).

Per sample b, over the candidate anchors (all of them, or those with anchor_mask[b] True):
    roi_score = max_c batch_cls_preds[b, n, c]     (the raw max logit: cls_preds_normalized is False)
    roi_label = argmax_c batch_cls_preds[b, n, c] + 1   (ties: the lowest class)
    keep = class-agnostic rotated BEV NMS (ops.nms.nms_bev): the NMS_PRE_MAXSIZE best scores
           (stable descending: equal scores keep the lower anchor index first), a box suppressed when
           its BEV IoU with a kept box is > NMS_THRESH, at most NMS_POST_MAXSIZE kept
    rois[b, :K] = batch_box_preds[b, keep], roi_scores[b, :K], roi_labels[b, :K]; rows K.. are zero
           (label 0), as upstream's zero-initialised (B, NMS_POST_MAXSIZE, ·) buffers.
No score threshold (upstream's proposal_layer passes none; TEST.SCORE_THRESH is read but unused).
`has_class_labels` is True: the RoI head keeps these labels as the final ones (CLASS_AGNOSTIC RCNN).

The config section is ROI_HEAD.NMS_CONFIG (TRAIN: 4000 -> 512 @ 0.8, TEST: 2000 -> 50 @ 0.75 in the
released config); `proposal_layer` picks TRAIN or TEST by `training`, as upstream.

Not differentiable: an index selection (upstream detaches the proposals too). Shapes: B batch, N anchors
per sample, C classes, K = NMS_POST_MAXSIZE. Output dtypes: rois / roi_scores the input's float dtype,
roi_labels int64.
"""

from __future__ import annotations

from typing import Dict, Mapping, Optional

import numpy as np

from ..checks import InputError, check_array, check_float, check_scalar
from ..ops.nms import nms_bev


def nms_section(nms_config: Mapping, training: bool) -> Dict:
    """The TRAIN or TEST part of ROI_HEAD.NMS_CONFIG as {pre_max, post_max, thresh} (keys checked)."""
    if not isinstance(nms_config, Mapping):
        raise InputError(f"NMS_CONFIG: expected a mapping with TRAIN and TEST, got {type(nms_config).__name__}")
    part = "TRAIN" if training else "TEST"
    sec = nms_config.get(part)
    if not isinstance(sec, Mapping):
        raise InputError(f"NMS_CONFIG.{part}: missing (expected NMS_PRE_MAXSIZE, NMS_POST_MAXSIZE, NMS_THRESH)")
    out = {}
    for key, name, integer in (("NMS_PRE_MAXSIZE", "pre_max", True), ("NMS_POST_MAXSIZE", "post_max", True),
                               ("NMS_THRESH", "thresh", False)):
        if key not in sec:
            raise InputError(f"NMS_CONFIG.{part}.{key}: missing")
        if integer:
            out[name] = check_scalar(f"NMS_CONFIG.{part}.{key}", sec[key], low=1, integer=True)
        else:
            out[name] = check_scalar(f"NMS_CONFIG.{part}.{key}", sec[key], low=0.0, high=1.0)
    multi = sec.get("MULTI_CLASSES_NMS", False)
    if multi:
        raise InputError(f"NMS_CONFIG.{part}.MULTI_CLASSES_NMS: only class-agnostic NMS is implemented (False)")
    return out


def proposal_layer(batch_box_preds: np.ndarray, batch_cls_preds: np.ndarray, nms_config: Mapping, training: bool,
                   anchor_mask: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
    """RoIs of every sample (module docstring).

    Args:
        batch_box_preds: (B, N, 7) decoded boxes, LiDAR frame.
        batch_cls_preds: (B, N, C) class logits, the same float dtype.
        nms_config: ROI_HEAD.NMS_CONFIG (TRAIN / TEST sections).
        training: picks the TRAIN or TEST section.
        anchor_mask: (B, N) bool or None; False anchors are never proposed.

    Returns:
        {"rois" (B, K, 7), "roi_scores" (B, K), "roi_labels" (B, K) int64, "has_class_labels" True}.
    """
    boxes = check_float("batch_box_preds", batch_box_preds, shape=(None, None, 7))
    B, N, _ = boxes.shape
    cls = check_float("batch_cls_preds", batch_cls_preds, shape=(B, N, None), dtype=boxes.dtype)
    if cls.shape[2] < 1:
        raise InputError("batch_cls_preds: expected at least one class column")
    if anchor_mask is not None:
        anchor_mask = check_array("anchor_mask", anchor_mask, shape=(B, N), kind="b")
    sec = nms_section(nms_config, training)
    K = sec["post_max"]
    rois = np.zeros((B, K, 7), boxes.dtype)
    roi_scores = np.zeros((B, K), boxes.dtype)
    roi_labels = np.zeros((B, K), np.int64)
    for b in range(B):
        idx = np.arange(N) if anchor_mask is None else np.flatnonzero(anchor_mask[b])
        if idx.size == 0:
            continue
        c = cls[b, idx]
        labels = np.argmax(c, axis=1)  # first maximum: the lowest class on ties
        scores = c[np.arange(idx.size), labels]
        pre = sec["pre_max"]
        if idx.size > pre:
            # only scores >= the pre-th largest can be among the NMS_PRE_MAXSIZE best; the subset keeps index
            # order, so nms_bev's stable sort of it ranks exactly as a sort of all candidates would
            kth = np.partition(scores, idx.size - pre)[idx.size - pre]
            sub = np.flatnonzero(scores >= kth)
            idx, labels, scores = idx[sub], labels[sub], scores[sub]
        keep = nms_bev(boxes[b, idx], scores, sec["thresh"], pre_max=pre, post_max=K)
        k = keep.size
        rois[b, :k] = boxes[b, idx[keep]]
        roi_scores[b, :k] = scores[keep]
        roi_labels[b, :k] = labels[keep] + 1
    return {"rois": rois, "roi_scores": roi_scores, "roi_labels": roi_labels, "has_class_labels": True}
