"""Golden cases of ops.losses: element-wise losses and their gradients."""

import numpy as np

from ...ops import losses as L
from ..registry import register


@register("losses", "elementwise_f64", seed=40, params={"n": 8})
def _elementwise(rng, n):
    p = rng.normal(0, 1, (n, 7))
    t = p + rng.normal(0, 0.5, (n, 7))
    w = rng.uniform(0, 1, n)
    x = rng.normal(0, 2, (n, 3))
    tg = rng.uniform(0, 1, (n, 3))
    lab = rng.integers(0, 3, n)
    gb = np.column_stack([rng.uniform(-3, 3, (n, 3)), rng.uniform(0.5, 3, (n, 3)), rng.uniform(-3, 3, n)])
    pb = gb + rng.normal(0, 0.3, (n, 7)) * np.array([1, 1, 1, 0.2, 0.2, 0.2, 1])
    d7, d3, d1 = rng.normal(size=(n, 7)), rng.normal(size=(n, 3)), rng.normal(size=n)
    sl, c1 = L.weighted_smooth_l1(p, t, w, 1 / 9, None, sin_difference=True)
    fo, c2 = L.sigmoid_focal_loss(x, tg, w)
    bc, c3 = L.bce_with_logits(x[:, 0], tg[:, 0], w)
    ce, c4 = L.softmax_cross_entropy(x, lab, w)
    co, c5 = L.corner_loss(pb, gb)
    return {"in/pred": p, "in/target": t, "in/weights": w, "in/logits": x, "in/soft_targets": tg, "in/labels": lab,
            "in/pred_boxes": pb, "in/gt_boxes": gb, "in/dout7": d7, "in/dout3": d3, "in/dout1": d1,
            "out/smooth_l1": sl, "grad/smooth_l1": L.weighted_smooth_l1_backward(d7, c1),
            "out/focal": fo, "grad/focal": L.sigmoid_focal_loss_backward(d3, c2),
            "out/bce": bc, "grad/bce": L.bce_with_logits_backward(d1, c3),
            "out/ce": ce, "grad/ce": L.softmax_cross_entropy_backward(d1, c4),
            "out/corner": co, "grad/corner": L.corner_loss_backward(d1, c5)}
