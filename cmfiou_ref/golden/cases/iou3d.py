"""Golden cases of ops.iou3d: BEV / 3D IoU matrices, aligned IoU, corners, points in boxes."""

import numpy as np

from ...ops.iou3d import (boxes_iou3d, boxes_iou3d_aligned, boxes_iou_bev, boxes_to_corners_3d, points_in_boxes,
                          rotated_overlap_bev)
from ..registry import register


def _boxes(rng, n, dtype):
    b = np.column_stack([rng.uniform(-2, 2, (n, 3)), rng.uniform(0.5, 3, (n, 3)), rng.uniform(-3.2, 3.2, n)])
    return b.astype(dtype)


def _compute_pairwise(ins, m, **_):
    a, b, pts = ins["in/boxes_a"], ins["in/boxes_b"], ins["in/points"]
    return {"out/iou_bev": boxes_iou_bev(a, b), "out/iou3d": boxes_iou3d(a, b),
            "out/iou3d_aligned": boxes_iou3d_aligned(a[:m], b),
            "out/overlap_bev": rotated_overlap_bev(a[:, [0, 1, 3, 4, 6]], b[:, [0, 1, 3, 4, 6]]),
            "out/corners": boxes_to_corners_3d(a), "out/points_in_boxes": points_in_boxes(pts, a)}


@register("iou3d", "pairwise_f64", seed=10, params={"n": 8, "m": 6}, compute=_compute_pairwise)
def _pairwise(rng, n, m):
    a, b = _boxes(rng, n, np.float64), _boxes(rng, m, np.float64)
    b[0] = a[0]  # an identical pair
    return {"in/boxes_a": a, "in/boxes_b": b, "in/points": rng.uniform(-3, 3, (40, 3))}


def _compute_f32(ins, **_):
    a, b = ins["in/boxes_a"], ins["in/boxes_b"]
    return {"out/iou_bev": boxes_iou_bev(a, b), "out/iou3d": boxes_iou3d(a, b)}


@register("iou3d", "pairwise_f32", seed=11, dtype="float32", params={"n": 6, "m": 5}, compute=_compute_f32)
def _pairwise32(rng, n, m):
    return {"in/boxes_a": _boxes(rng, n, np.float32), "in/boxes_b": _boxes(rng, m, np.float32)}
