"""Golden cases of ops.nms: rotated BEV NMS, class-aware NMS, the balanced score (numba: exact)."""

import numpy as np

from ...ops.nms import balanced_score, class_aware_nms, nms_bev
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    b, s, labels = ins["in/boxes"], ins["in/scores"], ins["in/labels"]
    return {"out/keep": nms_bev(b, s, 0.3, pre_max=50, post_max=20),
            "out/keep_class": class_aware_nms(b, s, labels, 3, [0.5, 0.3, 0.3]),
            "out/score": balanced_score(ins["in/cls_logits"], ins["in/iou"], labels)}


@register("nms", "cluster_f64", seed=20, params={"n": 60}, compute=_compute)
def _cluster(rng, n):
    b = np.column_stack([rng.uniform(0, 8, (n, 2)), np.zeros(n), np.tile([3.9, 1.6, 1.5], (n, 1)),
                         rng.uniform(-3.2, 3.2, n)])
    s = np.round(rng.uniform(0, 1, n), 1)  # ties
    return {"in/boxes": b, "in/scores": s, "in/labels": rng.integers(1, 4, n), "in/cls_logits": bell(rng, n, 2.0),
            "in/iou": rng.uniform(0, 1, n)}
