"""Post-processing: the detector's final boxes per sample (OpenPCDet Detector3DTemplate.post_processing,
upstream_spec.md §8), from whatever stage wrote the batch predictions last.

Reads from the detector's output dict (OpenPCDet's keys):
    batch_size (and num_views: B * T entries of B samples with test-time views)
    batch_box_preds (B, R, 7) LiDAR boxes [x, y, z, dx, dy, dz, heading]
    batch_cls_preds (B, R, C) logits (C = 1 for the class-agnostic RoI head, num_class for the dense head)
    cls_preds_normalized (bool, default False: a sigmoid is applied here)
    roi_labels (B, R) int 1..num_class and has_class_labels (the RoI head's labels are the RPN's)
    batch_iou_preds (B, R, 1) (optional: the IoU branch; read when POST_PROCESSING.USE_IOU_TO_RECTIFY_SCORE)
With only the first stage (no roi_head: the predictions are the dense head's anchors, not rows paired with
roi_labels) they are post-processed as OpenPCDet does for one-stage detectors: labels = argmax + 1, the
anchors the anchor mask drops (`anchor_mask`) are not candidates, and no IoU factor (the IoU branch is the
RoI head's).

Per sample (MULTI_CLASSES_NMS False, the configs' setting):
    score, label = max over classes of sigmoid(cls) (label = roi_labels when has_class_labels, else the
                   argmax + 1)
    score        = sigmoid(cls)^(1 - beta_label) * clip(iou, 0, 1)^beta_label   when USE_IOU_TO_RECTIFY_SCORE
                   (the paper's balanced score §III-D; beta = IOU_RECTIFIER per class, ops.nms.balanced_score)
    keep         = score >= SCORE_THRESH, then class-agnostic rotated NMS (ops.nms.nms_bev: top NMS_PRE_MAXSIZE
                   by score, BEV IoU > NMS_THRESH suppresses, at most NMS_POST_MAXSIZE kept)
    adaptive NMS (`NMS_CONFIG.ADAPTIVE`, ours, the paper's ANT comparison): the threshold of each kept box
                   rises with its score density as Liu et al.'s adaptive NMS: thresh_i = max(NMS_THRESH,
                   density_i) with density_i = the box's max BEV IoU with any other candidate (documented
                   stand-in for a learned density; off by default).
Returns one dict per sample: pred_boxes (K, 7), pred_scores (K,), pred_labels (K,) int64 in 1..num_class,
in NMS keep order (descending score). Not differentiable.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from ..checks import InputError, check_scalar
from ..nn.dense_layers import sigmoid
from ..ops.iou3d import boxes_iou_bev
from ..ops.nms import balanced_score, nms_bev


def _adaptive_nms(boxes, scores, thresh, pre_max, post_max):
    """Greedy NMS whose per-box threshold is max(thresh, density) (see the module docstring)."""
    order = np.argsort(-scores, kind="stable")
    if pre_max and pre_max > 0:
        order = order[:pre_max]
    if order.size == 0:
        return np.zeros(0, np.int64)
    iou = boxes_iou_bev(boxes[order].astype(np.float64), boxes[order].astype(np.float64))
    np.fill_diagonal(iou, 0.0)
    density = iou.max(axis=1)
    keep: List[int] = []
    for i in range(order.size):
        if all(iou[k, i] <= max(thresh, density[k]) for k in keep):
            keep.append(i)
            if post_max and 0 < post_max <= len(keep):
                break
    return order[np.array(keep, np.int64)]


def post_processing(cfg: Mapping, out: Mapping[str, Any],
                    score_thresh: Optional[float] = None) -> List[Dict[str, np.ndarray]]:
    """The final boxes per sample (see the module docstring). `cfg` is the full validated config;
    `score_thresh` overrides POST_PROCESSING.SCORE_THRESH."""
    pp = cfg["MODEL"]["POST_PROCESSING"]
    thresh = float(pp["SCORE_THRESH"]) if score_thresh is None else check_scalar("score_thresh", score_thresh,
                                                                                  low=0.0, high=1.0)
    nms = pp["NMS_CONFIG"]
    if nms.get("MULTI_CLASSES_NMS", False):
        raise InputError("MODEL.POST_PROCESSING.NMS_CONFIG.MULTI_CLASSES_NMS: only False is supported "
                         "(the configs' setting; the RoI head is class-agnostic)")
    for k in ("batch_size", "batch_box_preds", "batch_cls_preds"):
        if k not in out:
            raise InputError(f"post_processing: the detector output has no {k!r} (run the forward to the end)")
    # test-time views (models.detector.make_view_batch): batch_size B * T entries, the predictions B samples
    B = int(out["batch_size"]) // int(out.get("num_views", 1) or 1)
    box_all = np.asarray(out["batch_box_preds"])
    cls_all = np.asarray(out["batch_cls_preds"])
    if box_all.ndim != 3 or box_all.shape[0] != B or box_all.shape[2] != 7:
        raise InputError(f"batch_box_preds: expected shape ({B}, R, 7), got {box_all.shape}")
    if cls_all.shape[:2] != box_all.shape[:2]:
        raise InputError(f"batch_cls_preds: expected shape {box_all.shape[:2]} + (C,), got {cls_all.shape}")
    n_cls = len(cfg["CLASS_NAMES"])
    labels_all = out.get("roi_labels")
    # the RoI head's rows pair with the rois (and their labels); the dense head's are its anchors
    rcnn = labels_all is not None and np.ndim(labels_all) == 2 and np.shape(labels_all)[1] == box_all.shape[1]
    use_iou = rcnn and bool(pp.get("USE_IOU_TO_RECTIFY_SCORE", False))
    iou_all = out.get("batch_iou_preds")
    mask_all = None if rcnn else out.get("anchor_mask")
    if use_iou and iou_all is None:
        raise InputError("MODEL.POST_PROCESSING.USE_IOU_TO_RECTIFY_SCORE is True but the detector wrote no "
                         "batch_iou_preds (switch ROI_HEAD.IOU_GENERATE on, or the balanced score off)")
    has_labels = rcnn and bool(out.get("has_class_labels", False))
    results = []
    for b in range(B):
        boxes = box_all[b]
        cls = cls_all[b]
        prob = cls if out.get("cls_preds_normalized", False) else sigmoid(np.asarray(cls, np.float64))[0]
        score = prob.max(axis=1)
        label = (np.asarray(labels_all[b], np.int64) if has_labels
                 else prob.argmax(axis=1).astype(np.int64) + 1)
        label = np.clip(label, 1, n_cls)
        if use_iou:
            # sigmoid is monotone: the max logit is the max probability's
            logit = (np.asarray(cls, np.float64).max(axis=1) if not out.get("cls_preds_normalized", False)
                     else np.log(np.clip(score, 1e-12, 1.0)) - np.log(np.clip(1.0 - score, 1e-12, 1.0)))
            score = balanced_score(logit, np.asarray(iou_all[b]).reshape(-1).astype(np.float64), label,
                                   beta=pp["IOU_RECTIFIER"]).astype(np.float64)
        cand = score >= thresh
        if mask_all is not None:
            cand &= np.asarray(mask_all[b], bool)
        sel = np.flatnonzero(cand)
        bx = np.ascontiguousarray(boxes[sel], np.float64)
        if nms.get("ADAPTIVE", False):
            k = _adaptive_nms(bx, score[sel], float(nms["NMS_THRESH"]), nms["NMS_PRE_MAXSIZE"],
                              nms["NMS_POST_MAXSIZE"])
        else:
            k = nms_bev(bx, score[sel].astype(np.float64), float(nms["NMS_THRESH"]),
                        nms["NMS_PRE_MAXSIZE"], nms["NMS_POST_MAXSIZE"])
        keep = sel[k]
        results.append({"pred_boxes": np.asarray(boxes[keep], np.float32),
                        "pred_scores": np.asarray(score[keep], np.float32),
                        "pred_labels": label[keep].astype(np.int64)})
    return results


__all__ = ["post_processing"]
