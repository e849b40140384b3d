"""ops.iou3d against shapely polygon overlay (float64): 10 000 random pairs within 1e-9.

Tolerance model: IoU in [0, 1] from an overlay whose vertices are edge intersections; the condition of
an intersection grows without bound as two edges become parallel (the coincident-edge and touching
pairs here), so no term-by-term bound is stated; GEOS's own overlay tolerance applies on the other side.
A stated absolute 1e-9 (~ 4.5e6 u of a quantity <= 1), as before; symmetry and the diagonal are exact.
"""

import numpy as np

from cmfiou_ref.ops.iou3d import (boxes_iou3d, boxes_iou3d_aligned, boxes_iou_bev, boxes_iou_bev_aligned,
                                  boxes_to_corners_bev, rotated_overlap_bev)
from validation._box_pairs import random_box_pairs, shapely_iou
from validation._refs import require

REFERENCE = "shapely"
MODEL = "polygon overlay, edge-intersection condition unbounded near parallel edges"


def test_iou_matches_shapely_10000_pairs(xcheck):
    shapely = require("shapely", "pip install shapely (the validation extra)")
    rng = np.random.default_rng(2026)
    a, b = random_box_pairs(rng, 10000)
    ca, cb = boxes_to_corners_bev(a), boxes_to_corners_bev(b)
    for mode3d, fn, fn_pair in ((False, boxes_iou_bev_aligned, boxes_iou_bev), (True, boxes_iou3d_aligned, boxes_iou3d)):
        ref = shapely_iou(shapely, ca, cb, a, b, mode3d)
        ours = fn(a, b)
        xcheck.tolerance("iou3d" if mode3d else "iou_bev", ours, ref, 0.0, 1e-9, MODEL)
        assert ours.min() >= 0 and ours.max() <= 1
        np.testing.assert_array_equal(ours, fn(b, a))  # symmetric
        # the pairwise matrix's diagonal is the aligned result
        np.testing.assert_array_equal(np.diag(fn_pair(a[:50], b[:50])), ours[:50])
    assert np.all(boxes_iou3d_aligned(a, a) == 1.0)


def test_overlap_kernel_matches_shapely_camera_frame(xcheck):
    # the evaluator's use: KITTI camera boxes (x, z, l, w, ry) map to [x, z, l, w, -ry]
    shapely = require("shapely", "pip install shapely (the validation extra)")
    rng = np.random.default_rng(7)
    n = 300
    cam = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(5, 10, n), rng.uniform(1, 4, n),
                           rng.uniform(0.5, 2, n), rng.uniform(-np.pi, np.pi, n)])

    def corners(x, z, l, w, ry):  # KITTI devkit corners in (x, z): rotation about +y
        xs = np.array([l, l, -l, -l]) / 2
        zs = np.array([w, -w, -w, w]) / 2
        return np.stack([np.cos(ry) * xs + np.sin(ry) * zs + x, -np.sin(ry) * xs + np.cos(ry) * zs + z], 1)

    a5 = cam.copy()
    a5[:, 4] = -cam[:, 4]
    ours = rotated_overlap_bev(a5[:40], a5[40:80])
    ref = np.array([[shapely.Polygon(corners(*cam[i])).intersection(shapely.Polygon(corners(*cam[40 + j]))).area
                     for j in range(40)] for i in range(40)])
    xcheck.tolerance("overlap area (camera frame)", ours, ref, 0.0, 1e-9, MODEL)
