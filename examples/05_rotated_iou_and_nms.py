"""Rotated 3D IoU and NMS with the IoU-classification balanced score (paper §III-C).

What it shows:
  1. two rotated boxes (LiDAR frame [x, y, z, dx, dy, dz, heading]), their BEV intersection polygon
     found by Sutherland–Hodgman clipping (ops.iou3d.intersection_polygon_bev), BEV and 3D IoU printed,
     and a PNG of the two rectangles with the intersection filled;
  2. a cluster of noisy detections around three objects: greedy rotated BEV NMS ranked by the
     classification score alone, and ranked by the balanced score
     sigmoid(cls)^(1 - beta) · iou^beta (beta 0.68, the Car value of ops.nms.DEFAULT_BETA), where
     "iou" is the (here: true) IoU with the object, standing in for the IoU branch's prediction;
     a PNG of the boxes before NMS, after NMS by class score and after NMS by the balanced score,
     and, per object, the 3D IoU of its top-ranked kept box.

    python examples/05_rotated_iou_and_nms.py [--out ./out]
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

from cmfiou_ref.ops.iou3d import boxes_iou3d, boxes_iou_bev, boxes_to_corners_bev, intersection_polygon_bev
from cmfiou_ref.ops.nms import DEFAULT_BETA, balanced_score, nms_bev


def to_px(xy, origin, scale, size):
    """World (x forward, y left) -> image pixels: +x up, +y to the left."""
    u = size / 2 - (xy[..., 1] - origin[1]) * scale
    v = size / 2 - (xy[..., 0] - origin[0]) * scale
    return np.stack([u, v], -1).round().astype(np.int32)


def draw_two_boxes(path, a, b, poly):
    size, scale = 600, 80.0
    img = np.full((size, size, 3), 255, np.uint8)
    origin = (a[:2] + b[:2]) / 2
    if len(poly):
        cv2.fillPoly(img, [to_px(poly, origin, scale, size)], (120, 220, 120))
    for box, col in ((a, (200, 60, 30)), (b, (30, 60, 200))):
        cv2.polylines(img, [to_px(boxes_to_corners_bev(box[None])[0], origin, scale, size)], True, col, 2)
    for p in to_px(poly, origin, scale, size):
        cv2.circle(img, tuple(int(v) for v in p), 4, (0, 0, 0), -1)
    cv2.imwrite(path, img)


def draw_panels(path, panels, objects):
    size, scale = 400, 18.0
    origin = objects[:, :2].mean(0)
    imgs = []
    for title, boxes, scores in panels:
        img = np.full((size, size, 3), 255, np.uint8)
        for o in objects:
            cv2.polylines(img, [to_px(boxes_to_corners_bev(o[None])[0], origin, scale, size)], True, (0, 160, 0), 3)
        for bx, s in zip(boxes, scores):
            c = int(255 * (1 - s))
            cv2.polylines(img, [to_px(boxes_to_corners_bev(bx[None])[0], origin, scale, size)], True, (c, c, 255), 1)
        cv2.putText(img, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        imgs.append(img)
    cv2.imwrite(path, np.concatenate(imgs, axis=1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    # 1. two boxes
    a = np.array([0.0, 0.0, 0.0, 4.0, 1.8, 1.5, 0.3])
    b = np.array([1.0, 0.6, 0.3, 3.6, 1.6, 1.6, 1.1])
    poly = intersection_polygon_bev(a, b)
    nxt = np.roll(poly, -1, 0)
    area = abs((poly[:, 0] * nxt[:, 1] - nxt[:, 0] * poly[:, 1]).sum()) / 2
    print(f"intersection polygon: {len(poly)} vertices, area {area:.4f} m^2")
    print(f"BEV IoU {boxes_iou_bev(a[None], b[None])[0, 0]:.6f}   3D IoU {boxes_iou3d(a[None], b[None])[0, 0]:.6f}")
    print(f"identical boxes: IoU {boxes_iou3d(a[None], a[None])[0, 0]!r}")
    p1 = os.path.join(args.out, "05_two_boxes.png")
    draw_two_boxes(p1, a, b, poly)

    # 2. NMS on a cluster of detections of three cars
    rng = np.random.default_rng(0)
    objects = np.array([[10.0, 0.0, -0.8, 3.9, 1.6, 1.56, 0.2], [14.0, 3.0, -0.8, 3.9, 1.6, 1.56, 1.4],
                        [9.0, 5.0, -0.8, 3.9, 1.6, 1.56, -0.5]])
    det = np.repeat(objects, 40, 0)
    det[:, :2] += rng.normal(0, 0.6, (len(det), 2))
    det[:, 6] += rng.normal(0, 0.25, len(det))
    det[:, 3:5] *= rng.uniform(0.85, 1.15, (len(det), 2))
    true_iou = boxes_iou3d(det, objects).max(1)
    # a classification logit only loosely tied to localisation quality
    logits = 2.0 * true_iou + rng.normal(0, 1.0, len(det))
    cls = 1 / (1 + np.exp(-logits))
    labels = np.ones(len(det), np.int64)
    bal = balanced_score(logits, true_iou, labels)
    k_cls = nms_bev(det, cls, 0.1)
    k_bal = nms_bev(det, bal, 0.1)
    owner = boxes_iou3d(det, objects).argmax(1)
    for name, k in (("class score", k_cls), (f"balanced (beta {DEFAULT_BETA[0]})", k_bal)):
        top = [k[owner[k] == o][0] for o in range(len(objects)) if np.any(owner[k] == o)]
        print(f"NMS by {name:22s}: kept {len(k)}; the top kept box of each object has 3D IoU "
              + ", ".join(f"{true_iou[i]:.3f}" for i in top))
    p2 = os.path.join(args.out, "05_nms.png")
    draw_panels(p2, [("before NMS", det, cls), ("NMS by class score", det[k_cls], cls[k_cls]),
                     ("NMS by balanced score", det[k_bal], bal[k_bal])], objects)
    print(f"wrote {p1} and {p2}")


if __name__ == "__main__":
    main()
