"""`cmfiou-ref bench --ops iou,nms`: the 1000 × 1000 rotated BEV IoU matrix and rotated NMS of 4000
boxes, each with a shapely-based reference (vectorised shapely 2 polygon overlay) timed in the same run.

The reference IoU is shapely.intersection / area on polygons of the same corners; the reference NMS is
the same greedy walk with each kept box's IoUs to the remaining candidates computed by shapely.
`--quick` uses 200 × 200 and 500 boxes. Boxes: Car-sized (±20 %), random headings, centres uniform over
20 × 20 m for the IoU matrix and 40 × 40 m for NMS (thresh 0.1), so many pairs overlap. shapely is a validation extra: without it the
reference is omitted.
"""

from __future__ import annotations

import numpy as np

from ..ops.iou3d import boxes_iou_bev, boxes_to_corners_bev
from ..ops.nms import nms_bev
from .registry import bench, record, time_call


def _shapely():
    try:
        import shapely
    except ImportError:  # validation extra
        return None
    return shapely


def _boxes(rng, n, extent):
    b = np.zeros((n, 7))
    b[:, 0] = rng.uniform(0, extent[0], n)
    b[:, 1] = rng.uniform(-extent[1] / 2, extent[1] / 2, n)
    b[:, 3:6] = np.array([3.9, 1.6, 1.56]) * rng.uniform(0.8, 1.2, (n, 1))
    b[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return b


def _polys(shapely, boxes):
    return shapely.polygons(boxes_to_corners_bev(boxes)[:, ::-1])  # counter-clockwise rings


def _shapely_iou(shapely, pa, pb):
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    aa, ab = shapely.area(pa), shapely.area(pb)
    return inter / (aa[:, None] + ab[None, :] - inter)


def _shapely_nms(shapely, boxes, scores, thresh):
    polys = _polys(shapely, boxes)
    order = np.argsort(-scores, kind="stable")
    alive = np.ones(order.size, bool)
    keep = []
    for i in range(order.size):
        if not alive[i]:
            continue
        keep.append(order[i])
        rest = np.flatnonzero(alive[i + 1:]) + i + 1
        if rest.size:
            iou = _shapely_iou(shapely, polys[order[i]:order[i] + 1], polys[order[rest]])[0]
            alive[rest[iou > thresh]] = False
    return np.array(keep, np.int64)


@bench("iou")
def _iou(ctx):
    n = 200 if ctx.quick else 1000
    a, b = _boxes(ctx.rng, n, (20.0, 20.0)), _boxes(ctx.rng, n, (20.0, 20.0))
    t = time_call(lambda: boxes_iou_bev(a, b), ctx.repeat)
    ref = None
    shapely = _shapely()
    extra = {}
    if shapely is not None:
        pa, pb = _polys(shapely, a), _polys(shapely, b)
        tr = time_call(lambda: _shapely_iou(shapely, pa, pb), repeat=min(ctx.repeat, 3), warmup=0)
        ref = {"name": "shapely", "median_s": tr["median_s"]}
        extra["max_abs_diff_vs_shapely"] = float(np.abs(boxes_iou_bev(a, b) - _shapely_iou(shapely, pa, pb)).max())
    return [record("iou", "bev_iou_matrix", f"{n} x {n} boxes float64", t, ctx, reference=ref, extra=extra)]


@bench("nms")
def _nms(ctx):
    n = 500 if ctx.quick else 4000
    b = _boxes(ctx.rng, n, (40.0, 40.0))
    s = ctx.rng.uniform(0, 1, n)
    t = time_call(lambda: nms_bev(b, s, 0.1), ctx.repeat)
    keep = nms_bev(b, s, 0.1)
    ref = None
    extra = {"kept": int(keep.size)}
    shapely = _shapely()
    if shapely is not None:
        tr = time_call(lambda: _shapely_nms(shapely, b, s, 0.1), repeat=1, warmup=0)
        ref = {"name": "shapely greedy", "median_s": tr["median_s"]}
        extra["same_keep_as_shapely"] = bool(np.array_equal(keep, _shapely_nms(shapely, b, s, 0.1)))
    return [record("nms", "rotated_bev_nms", f"{n} boxes, thresh 0.1", t, ctx, reference=ref, extra=extra)]
