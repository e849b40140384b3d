"""Example 09: the RoI head's T = 3 refinement iterations (paper §III-B..§III-D; upstream_spec.md §4, §5).

What it shows (tiny config; seeded weights unless --ckpt, so an untrained head moves its RoIs at random):
  1. the frame through the first stage; the RoIs the RoI head starts from are jittered copies of the
     ground-truth boxes (what a trained RPN proposes: pass --rpn to use the untrained RPN's proposals);
  2. each iteration i = 0, 1, 2: the RoIs it pooled and the boxes it decoded (they become iteration i+1's
     RoIs), with the mean true 3D IoU of the refined boxes against their best ground truth;
  3. the IoU joint branch: its prediction for every RoI against the RoI's true IoU (the balanced score
     sigma(cls)^(1 - beta) * IoU^beta ranks boxes by both);
  4. a PNG (--out/09_refinement.png): left, bird's eye view with the points, the ground truth (green) and
     the boxes of iteration 0 / 1 / 2 (blue / magenta / red); right, predicted vs true IoU per RoI.

Run: python examples/09_refinement.py [--out DIR] [--ckpt CKPT] [--rpn] [--seed S]
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

from cmfiou_ref import viz
from cmfiou_ref.models import build_detector, load_config, synthetic_batch
from cmfiou_ref.models.config import derived
from cmfiou_ref.ops.iou3d import boxes_iou3d, boxes_to_corners_bev

ITER_COLOURS = ((80, 160, 255), (255, 0, 255), (255, 60, 60))


def jittered_gt_rois(gt, rng, n_rois):
    """(1, n_rois, 7) rois and (1, n_rois) labels: each GT box jittered (0.3 m, 10 % size, 0.1 rad), cycling."""
    g = gt[gt[:, 3:6].sum(axis=1) > 0]
    rois = np.zeros((1, n_rois, 7), np.float32)
    labels = np.zeros((1, n_rois), np.int64)
    for k in range(min(n_rois, 3 * len(g))):
        row = g[k % len(g)]
        rois[0, k, :3] = row[:3] + rng.uniform(-0.3, 0.3, 3)
        rois[0, k, 3:6] = row[3:6] * rng.uniform(0.9, 1.1, 3)
        rois[0, k, 6] = row[6] + rng.uniform(-0.1, 0.1)
        labels[0, k] = int(row[7])
    return rois, labels


def best_iou(boxes, gt):
    g = gt[gt[:, 3:6].sum(axis=1) > 0][:, :7].astype(np.float64)
    if not len(g) or not len(boxes):
        return np.zeros(len(boxes))
    return boxes_iou3d(np.asarray(boxes, np.float64), g).max(axis=1)


def iou_plot(pred, true, size=360):
    img = np.full((size, size, 3), 255, np.uint8)
    m = 30
    cv2.rectangle(img, (m, m), (size - m, size - m), (0, 0, 0), 1)
    cv2.line(img, (m, size - m), (size - m, m), (180, 180, 180), 1)
    for p, t in zip(np.clip(pred, 0, 1), true):
        x = int(m + t * (size - 2 * m))
        y = int(size - m - p * (size - 2 * m))
        cv2.circle(img, (x, y), 3, (200, 30, 30), -1)
    cv2.putText(img, "true IoU ->", (size // 2 - 40, size - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "predicted", (4, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return img


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="examples_out")
    ap.add_argument("--ckpt", default=None, help="our .npz checkpoint for the tiny config (default: seeded weights)")
    ap.add_argument("--rpn", action="store_true", help="start from the RPN's proposals instead of jittered GT")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    cfg = load_config("tiny")
    if args.ckpt:
        from cmfiou_ref.detect import load_detector
        det = load_detector(cfg, args.ckpt)
    else:
        det = build_detector(cfg, seed=0)
    batch = synthetic_batch(cfg, seed=args.seed, indices=(0,), training=False)
    out, _ = det.forward(batch, training=False, to_stage="dense_head")
    if not args.rpn:
        n = out["rois"].shape[1]
        out["rois"], out["roi_labels"] = jittered_gt_rois(batch["gt_boxes"][0], np.random.default_rng(args.seed), n)
    out, _ = det.forward(out, training=False, from_stage="roi_head")
    gt = batch["gt_boxes"][0]
    valid = out["roi_labels"][0] > 0
    print(f"{int(valid.sum())} RoIs, {int((gt[:, 3:6].sum(axis=1) > 0).sum())} ground-truth boxes")
    stages = det.roi_head.last_stage_outputs
    print(f"iteration 0 input RoIs: mean best IoU {best_iou(stages[0]['rois'][valid], gt).mean():.3f}")
    for i, st in enumerate(stages):
        iou = best_iou(st["boxes"][valid], gt)
        print(f"iteration {i}: refined boxes mean best IoU {iou.mean():.3f}")
    iou_pred = out["batch_iou_preds"][0, valid, 0] if "batch_iou_preds" in out else np.zeros(int(valid.sum()))
    iou_true = best_iou(out["batch_box_preds"][0, valid], gt)
    if len(iou_true) > 1:
        print(f"IoU branch: prediction vs true IoU of the final boxes, Pearson r = "
              f"{np.corrcoef(iou_pred, iou_true)[0, 1]:.3f} (near 0 for untrained weights)")

    pcr = derived(cfg)["point_cloud_range"]
    bev = viz.draw_bev(batch["points"][:, 1:], point_cloud_range=pcr, res=0.05, gt_boxes=gt)
    for i, st in enumerate(stages):
        for corners in boxes_to_corners_bev(st["boxes"][valid].astype(np.float64)):
            px = viz.bev_pixels(corners, pcr, 0.05).round().astype(np.int32)
            cv2.polylines(bev, [px.reshape(-1, 1, 2)], True, ITER_COLOURS[i % 3], 1)
    os.makedirs(args.out, exist_ok=True)
    path = viz.save_png(os.path.join(args.out, "09_refinement.png"),
                        viz.side_by_side([bev, iou_plot(iou_pred, iou_true, size=bev.shape[0])]))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
