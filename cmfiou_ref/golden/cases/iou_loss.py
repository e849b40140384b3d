"""Golden cases of ops.iou_loss: IoU / GIoU / DIoU / CIoU losses and bb_loss with their gradients."""

import numpy as np

from ...ops.iou_loss import bb_loss, bb_loss_backward, iou3d_loss, iou3d_loss_backward
from ..registry import register


@register("iou_loss", "rotated_f64", seed=50, params={"n": 8})
def _rotated(rng, n):
    g = np.column_stack([rng.uniform(-1, 1, (n, 3)), rng.uniform(1, 3, (n, 3)), rng.uniform(-3, 3, n)])
    p = g + rng.normal(0, 0.3, (n, 7))
    p[:, 3:6] = g[:, 3:6] * np.exp(rng.normal(0, 0.2, (n, 3)))
    dout = rng.normal(0, 1, n)
    out = {"in/pred_boxes": p, "in/gt_boxes": g, "in/dout": dout}
    for kind in ("iou", "giou", "diou", "ciou"):
        loss, c = iou3d_loss(p, g, kind)
        out[f"out/{kind}"] = loss
        out[f"grad/{kind}"] = iou3d_loss_backward(dout, c)
    loss, c = bb_loss(p, g)
    out["out/bb_loss"] = loss
    out["grad/bb_loss"] = bb_loss_backward(dout, c)
    return out
