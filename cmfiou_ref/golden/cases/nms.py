"""Golden cases of ops.nms: rotated BEV NMS, class-aware NMS, the balanced score."""

import numpy as np

from ...ops.nms import balanced_score, class_aware_nms, nms_bev
from ..registry import register


@register("nms", "cluster_f64", seed=20, params={"n": 60})
def _cluster(rng, n):
    b = np.column_stack([rng.uniform(0, 8, (n, 2)), np.zeros(n), np.tile([3.9, 1.6, 1.5], (n, 1)),
                         rng.uniform(-3.2, 3.2, n)])
    s = np.round(rng.uniform(0, 1, n), 1)  # ties
    labels = rng.integers(1, 4, n)
    logits = rng.normal(0, 2, n)
    iou = rng.uniform(0, 1, n)
    return {"in/boxes": b, "in/scores": s, "in/labels": labels, "in/cls_logits": logits, "in/iou": iou,
            "out/keep": nms_bev(b, s, 0.3, pre_max=50, post_max=20),
            "out/keep_class": class_aware_nms(b, s, labels, 3, [0.5, 0.3, 0.3]),
            "out/score": balanced_score(logits, iou, labels)}
