"""Golden cases of models.targets: anchors, anchor assignment, RoI sampling, proposal generation."""

import numpy as np

from ...models.targets import SAMPLING_CONFIG, assign_anchor_targets, generate_anchors, generate_proposals, sample_rois
from ..registry import register

_GT = np.array([[10.0, 0, -0.8, 3.9, 1.6, 1.56, 0.3], [12.0, 3, -0.8, 0.8, 0.6, 1.73, 1.0],
                [8.0, -3, -0.8, 1.76, 0.6, 1.73, -2.0]])


@register("targets", "anchors_assign", seed=60, params={"nx": 8, "ny": 6})
def _anchors(rng, nx, ny):
    a = generate_anchors((nx, ny), (4.0, -6.0, -3.0, 16.0, 6.0, 1.0))
    t = assign_anchor_targets(a, _GT, np.array([1, 2, 3]))
    return {"in/gt_boxes": _GT, "out/anchors": a, "out/box_cls_labels": t.box_cls_labels,
            "out/box_reg_targets": t.box_reg_targets, "out/gt_ids": t.gt_ids}


@register("targets", "sampling", seed=61, params={"r": 40})
def _sampling(rng, r):
    gi = rng.integers(0, 3, r)
    rois = _GT[gi] + rng.normal(0, 0.5, (r, 7)) * np.array([1, 1, 0.3, 0.2, 0.2, 0.2, 0.5])
    labels = gi + 1
    t = sample_rois(rng, rois, labels, _GT, np.array([1, 2, 3]), stage=0, roi_per_image=16)
    p = generate_proposals(rng, _GT, np.array([1, 2, 3]), SAMPLING_CONFIG[1], sam_per_image=30)
    return {"in/rois": rois, "in/roi_labels": labels, "in/gt_boxes": _GT, "out/roi_index": t.roi_index,
            "out/roi_ious": t.roi_ious, "out/rcnn_cls_labels": t.rcnn_cls_labels, "out/reg_valid_mask": t.reg_valid_mask,
            "out/proposals": p.rois, "out/proposal_ious": p.ious, "out/proposal_gt": p.gt_index,
            "out/proposal_interval": p.interval}
