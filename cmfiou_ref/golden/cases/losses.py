"""Golden cases of ops.losses: element-wise losses and their gradients (numba kernels: exact)."""

import numpy as np

from ...ops import losses as L
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    p, t, w, x, tg, lab = (ins[k] for k in ("in/pred", "in/target", "in/weights", "in/logits", "in/soft_targets",
                                            "in/labels"))
    pb, gb, d7, d3, d1 = (ins[k] for k in ("in/pred_boxes", "in/gt_boxes", "in/dout7", "in/dout3", "in/dout1"))
    sl, c1 = L.weighted_smooth_l1(p, t, w, 1 / 9, None, sin_difference=True)
    fo, c2 = L.sigmoid_focal_loss(x, tg, w)
    bc, c3 = L.bce_with_logits(x[:, 0], tg[:, 0], w)
    ce, c4 = L.softmax_cross_entropy(x, lab, w)
    co, c5 = L.corner_loss(pb, gb)
    return {"out/smooth_l1": sl, "grad/smooth_l1": L.weighted_smooth_l1_backward(d7, c1),
            "out/focal": fo, "grad/focal": L.sigmoid_focal_loss_backward(d3, c2),
            "out/bce": bc, "grad/bce": L.bce_with_logits_backward(d1, c3),
            "out/ce": ce, "grad/ce": L.softmax_cross_entropy_backward(d1, c4),
            "out/corner": co, "grad/corner": L.corner_loss_backward(d1, c5)}


@register("losses", "elementwise_f64", seed=40, params={"n": 8}, compute=_compute)
def _elementwise(rng, n):
    p = bell(rng, (n, 7))
    t = p + bell(rng, (n, 7), 0.5)
    gb = np.column_stack([rng.uniform(-3, 3, (n, 3)), rng.uniform(0.5, 3, (n, 3)), rng.uniform(-3, 3, n)])
    return {"in/pred": p, "in/target": t, "in/weights": rng.uniform(0, 1, n), "in/logits": bell(rng, (n, 3), 2.0),
            "in/soft_targets": rng.uniform(0, 1, (n, 3)), "in/labels": rng.integers(0, 3, n),
            "in/gt_boxes": gb, "in/pred_boxes": gb + bell(rng, (n, 7), 0.3) * np.array([1, 1, 1, 0.2, 0.2, 0.2, 1]),
            "in/dout7": bell(rng, (n, 7)), "in/dout3": bell(rng, (n, 3)), "in/dout1": bell(rng, n)}
