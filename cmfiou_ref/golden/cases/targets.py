"""Golden cases of models.targets: anchors, anchor assignment, RoI sampling, proposal generation.

The sampling ops draw from a Generator of their own (params op_seed), not from the input Generator."""

import numpy as np

from ...models.targets import SAMPLING_CONFIG, assign_anchor_targets, generate_anchors, generate_proposals, sample_rois
from ..inputs import bell
from ..registry import register

_GT = np.array([[10.0, 0, -0.8, 3.9, 1.6, 1.56, 0.3], [12.0, 3, -0.8, 0.8, 0.6, 1.73, 1.0],
                [8.0, -3, -0.8, 1.76, 0.6, 1.73, -2.0]])


def _compute_anchors(ins, nx, ny, **_):
    a = generate_anchors((nx, ny), (4.0, -6.0, -3.0, 16.0, 6.0, 1.0))
    t = assign_anchor_targets(a, ins["in/gt_boxes"], np.array([1, 2, 3]))
    return {"out/anchors": a, "out/box_cls_labels": t.box_cls_labels, "out/box_reg_targets": t.box_reg_targets,
            "out/gt_ids": t.gt_ids}


@register("targets", "anchors_assign", seed=60, params={"nx": 8, "ny": 6}, compute=_compute_anchors)
def _anchors(rng, nx, ny):
    return {"in/gt_boxes": _GT.copy()}


def _compute_sampling(ins, op_seed, **_):
    rng = np.random.default_rng(op_seed)
    gt, labels = ins["in/gt_boxes"], np.array([1, 2, 3])
    t = sample_rois(rng, ins["in/rois"], ins["in/roi_labels"], gt, labels, stage=0, roi_per_image=16)
    p = generate_proposals(rng, gt, labels, SAMPLING_CONFIG[1], sam_per_image=30)
    return {"out/roi_index": t.roi_index, "out/roi_ious": t.roi_ious, "out/rcnn_cls_labels": t.rcnn_cls_labels,
            "out/reg_valid_mask": t.reg_valid_mask, "out/proposals": p.rois, "out/proposal_ious": p.ious,
            "out/proposal_gt": p.gt_index, "out/proposal_interval": p.interval}


@register("targets", "sampling", seed=61, params={"r": 40, "op_seed": 62}, compute=_compute_sampling)
def _sampling(rng, r, op_seed):
    gi = rng.integers(0, 3, r)
    rois = _GT[gi] + bell(rng, (r, 7), 0.5) * np.array([1, 1, 0.3, 0.2, 0.2, 0.2, 0.5])
    return {"in/rois": rois, "in/roi_labels": gi + 1, "in/gt_boxes": _GT.copy()}
