"""ops.nms against a greedy NMS written on shapely IoUs (float64). Model: exact (kept indices)."""

import math

import numpy as np

from cmfiou_ref.ops.iou3d import boxes_to_corners_bev
from cmfiou_ref.ops.nms import nms_bev
from validation._refs import require

REFERENCE = "shapely"


def _shapely_nms(shapely, boxes, scores, thresh):
    polys = [shapely.geometry.polygon.orient(shapely.Polygon(c), 1.0) for c in boxes_to_corners_bev(boxes)]
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        ok = True
        for j in keep:
            inter = polys[i].intersection(polys[j]).area
            union = polys[i].area + polys[j].area - inter
            if union > 0 and inter / union > thresh:
                ok = False
                break
        if ok:
            keep.append(i)
    return np.array(keep, np.int64)


def test_nms_matches_shapely_greedy(xcheck):
    shapely = require("shapely", "pip install shapely (the validation extra)")
    rng = np.random.default_rng(11)
    for trial in range(2):
        n = 200
        b = np.zeros((n, 7))
        b[:, :2] = rng.uniform(0, 10, (n, 2))
        b[:, 3:6] = rng.uniform(0.5, 4.0, (n, 3))
        b[:, 6] = rng.uniform(-math.pi, math.pi, n)
        s = np.round(rng.uniform(0, 1, n), 2)  # many ties
        for t in (0.1, 0.3, 0.7):
            xcheck.exact(f"kept trial {trial} thresh {t}", nms_bev(b, s, t), _shapely_nms(shapely, b, s, t),
                         "exact: integer indices")
