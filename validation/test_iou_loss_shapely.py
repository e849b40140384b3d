"""ops.iou_loss values against shapely (float64): IoU, GIoU (shapely convex hull), DIoU, CIoU.

Tolerance model: as validation/test_iou3d_shapely.py (overlay and hull vertices are edge
intersections, unbounded condition near parallel edges; CIoU adds atan2): absolute 1e-9, as before.
"""

import math

import numpy as np

from cmfiou_ref.ops.iou3d import boxes_to_corners_3d
from cmfiou_ref.ops.iou_loss import iou3d_loss
from validation._box_pairs import random_box_pairs
from validation._refs import require

REFERENCE = "shapely"


def test_iou_losses_match_shapely(xcheck):
    shapely = require("shapely", "pip install shapely (the validation extra)")
    rng = np.random.default_rng(99)
    p, g = random_box_pairs(rng, 3000)
    losses = {k: iou3d_loss(p, g, k)[0] for k in ("iou", "giou", "diou", "ciou")}
    cp, cg = boxes_to_corners_3d(p), boxes_to_corners_3d(g)
    refs = {k: np.zeros(len(p)) for k in losses}
    for i in range(len(p)):
        pa = shapely.geometry.polygon.orient(shapely.Polygon(cp[i, :4, :2]), 1.0)
        pb = shapely.geometry.polygon.orient(shapely.Polygon(cg[i, :4, :2]), 1.0)
        tp, bp, tg, bg = p[i, 2] + p[i, 5] / 2, p[i, 2] - p[i, 5] / 2, g[i, 2] + g[i, 5] / 2, g[i, 2] - g[i, 5] / 2
        inter = pa.intersection(pb).area * max(0.0, min(tp, tg) - max(bp, bg))
        vp, vg = pa.area * p[i, 5], pb.area * g[i, 5]
        union = vp + vg - inter
        iou = inter / union if union > 0 else 0.0
        he = max(tp, tg) - min(bp, bg)
        C = shapely.MultiPoint(np.concatenate([cp[i, :4, :2], cg[i, :4, :2]])).convex_hull.area * he
        giou_l = 1 - iou + ((C - union) / C if C > 0 else 0.0)
        pts = np.concatenate([cp[i], cg[i]])
        c2 = float(((pts.max(0) - pts.min(0)) ** 2).sum())
        rho2 = float(((p[i, :3] - g[i, :3]) ** 2).sum())
        diou_l = 1 - iou + (rho2 / c2 if c2 > 0 else 0.0)
        v = 4 / math.pi ** 2 * (math.atan2(g[i, 3], g[i, 4]) - math.atan2(p[i, 3], p[i, 4])) ** 2
        S = 1 - iou + v
        ciou_l = diou_l + (v * v / S if S > 0 else 0.0)
        for k, ref in (("iou", 1 - iou), ("giou", giou_l), ("diou", diou_l), ("ciou", ciou_l)):
            refs[k][i] = ref
    for k in losses:
        xcheck.tolerance(f"{k} loss", losses[k], refs[k], 0.0, 1e-9,
                         "overlay / hull vertices from edge intersections (unbounded condition near parallel edges)")
