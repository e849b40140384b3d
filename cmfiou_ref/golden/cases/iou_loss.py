"""Golden cases of ops.iou_loss: IoU / GIoU / DIoU / CIoU losses and bb_loss with their gradients.

The losses run in numba (atan in CIoU is a scalar libm call), so the case is exact. The inputs used
numpy's exp of normal draws before (CPU-dependent by 1 ulp): the size factor is now a rational
function of a uniform draw and the noise a sum of uniforms."""

import numpy as np

from ...ops.iou_loss import bb_loss, bb_loss_backward, iou3d_loss, iou3d_loss_backward
from ..inputs import bell, log_uniform_factor
from ..registry import register


def _compute(ins, **_):
    p, g, dout = ins["in/pred_boxes"], ins["in/gt_boxes"], ins["in/dout"]
    out = {}
    for kind in ("iou", "giou", "diou", "ciou"):
        loss, c = iou3d_loss(p, g, kind)
        out[f"out/{kind}"] = loss
        out[f"grad/{kind}"] = iou3d_loss_backward(dout, c)
    loss, c = bb_loss(p, g)
    out["out/bb_loss"] = loss
    out["grad/bb_loss"] = bb_loss_backward(dout, c)
    return out


@register("iou_loss", "rotated_f64", seed=50, params={"n": 8}, compute=_compute)
def _rotated(rng, n):
    g = np.column_stack([rng.uniform(-1, 1, (n, 3)), rng.uniform(1, 3, (n, 3)), rng.uniform(-3, 3, n)])
    p = g + bell(rng, (n, 7), 0.3)
    p[:, 3:6] = g[:, 3:6] * log_uniform_factor(rng, (n, 3), 0.3)
    return {"in/pred_boxes": p, "in/gt_boxes": g, "in/dout": bell(rng, n)}
