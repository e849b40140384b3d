"""Example 08: a frame through the detector's first stage (paper §III-A; upstream_spec.md §1-§4.1).

What it shows (tiny config, seeded weights, so the proposals are those of an untrained network):
  1. the frame's raw LiDAR and pseudo points, voxelized separately (the batch the detector reads);
  2. every stage in module_list order (vfe, backbone_3d, map_to_bev_module, backbone_2d, dense_head):
     the keys it reads and writes, its time and its outputs' shapes;
  3. the dense head's anchor mask (VirConv's trick: only anchors near raw points are kept) and the
     proposal layer's rotated NMS;
  4. a PNG (--out/08_first_stage.png), bird's eye view, x forward (up), y left: left, the BEV feature
     magnitude |spatial_features_2d| (L2 norm over channels); right, the BEV points (raw dark grey,
     pseudo light blue), the masked-out cells grey (the tiny map is only 2 x 2 coarse mask cells, so
     every cell near a point is kept; try --data on a KITTI frame), the top proposals (red, the highest
     score thickest) and the ground-truth boxes (green).

Run: python examples/08_first_stage.py [--data KITTI_DIR --frame ID] [--out DIR] [--top K]
Without --data a synthetic scene is made (data.synthetic); with a KITTI folder holding training/, that
frame goes through data.dataset (FOV crop, built-in depth completion, test-time discard).
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from cmfiou_ref.models import build_detector, load_config, synthetic_batch
from cmfiou_ref.models.config import derived
from cmfiou_ref.ops.iou3d import boxes_to_corners_bev

CELL_PX = 24  # pixels per BEV cell in the picture


def kitti_batch(cfg, root, frame):
    from cmfiou_ref.data.dataset import KittiDataset, collate

    d = derived(cfg)
    ds = KittiDataset(root, ids=[frame], point_cloud_range=d["point_cloud_range"], voxel_size=d["voxel_size"],
                      max_points_per_voxel=d["max_points_per_voxel"], max_voxels=d["max_number_of_voxels"]["test"])
    return collate([ds[0]])


def to_px(xy, pcr, nx, ny):
    """LiDAR (x, y) -> picture (column, row): x grows upwards, y to the left."""
    sx = nx * CELL_PX / (pcr[3] - pcr[0])
    sy = ny * CELL_PX / (pcr[4] - pcr[1])
    col = (pcr[4] - xy[..., 1]) * sy
    row = (pcr[3] - xy[..., 0]) * sx
    return np.stack([col, row], -1)


def draw(path, out, batch, pcr, top):
    f = out["spatial_features_2d"][0]  # (C, ny, nx), row = y index, column = x index
    C, ny, nx = f.shape
    mag = np.sqrt((f.astype(np.float64) ** 2).sum(axis=0))
    mag = (255 * mag / max(mag.max(), 1e-12)).astype(np.uint8)
    # picture rows run along -x, columns along -y: transpose (y, x) -> (x, y) and flip both
    left = cv2.applyColorMap(mag.T[::-1, ::-1].copy(), cv2.COLORMAP_VIRIDIS)
    left = cv2.resize(left, (ny * CELL_PX, nx * CELL_PX), interpolation=cv2.INTER_NEAREST)

    right = np.full_like(left, 255)
    A = out["anchor_mask"].shape[1] // (ny * nx)
    kept = out["anchor_mask"][0].reshape(ny, nx, A).any(axis=2)
    shade = cv2.resize((~kept).T[::-1, ::-1].astype(np.uint8), (ny * CELL_PX, nx * CELL_PX),
                       interpolation=cv2.INTER_NEAREST).astype(bool)
    right[shade] = (200, 200, 200)
    for key, colour in (("points_mm", (230, 180, 120)), ("points", (60, 60, 60))):  # raw on top
        p = batch[key]
        p = p[p[:, 0] == 0]
        px = to_px(p[:, 1:3], pcr, nx, ny).astype(np.int32)
        ok = (px[:, 0] >= 0) & (px[:, 0] < right.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < right.shape[0])
        right[px[ok, 1], px[ok, 0]] = colour
    if "gt_boxes" in batch:
        g = batch["gt_boxes"][0]
        g = g[np.any(g != 0, axis=1)]
        for c in boxes_to_corners_bev(g[:, :7].astype(np.float64)):
            cv2.polylines(right, [to_px(c, pcr, nx, ny).round().astype(np.int32)], True, (40, 170, 40), 2)
    rois, scores = out["rois"][0], out["roi_scores"][0]
    order = np.argsort(-scores, kind="stable")[:top]
    for rank, i in enumerate(order[::-1]):
        c = boxes_to_corners_bev(rois[i:i + 1].astype(np.float64))[0]
        thick = 4 if rank == len(order) - 1 else 2
        cv2.polylines(right, [to_px(c, pcr, nx, ny).round().astype(np.int32)], True, (40, 40, 220), thick)
    pic = np.concatenate([left, np.full((left.shape[0], 8, 3), 255, np.uint8), right], axis=1)
    cv2.imwrite(path, pic)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="a KITTI folder holding training/ (default: a synthetic scene)")
    ap.add_argument("--frame", default="000000")
    ap.add_argument("--out", default="out", help="output folder for the PNG (default ./out)")
    ap.add_argument("--top", type=int, default=10, help="proposals to draw (highest scores)")
    args = ap.parse_args(argv)

    cfg = load_config("tiny")
    det = build_detector(cfg, seed=0, to_stage="dense_head")
    batch = kitti_batch(cfg, args.data, args.frame) if args.data else synthetic_batch(cfg, seed=0, indices=(0,))
    pcr = derived(cfg)["point_cloud_range"]
    print(f"config tiny: range {pcr}, voxel {derived(cfg)['voxel_size']}, grid {derived(cfg)['grid_size']}")
    print(f"frame: {len(batch['points'])} raw points -> {len(batch['voxel_coords'])} voxels, "
          f"{len(batch['points_mm'])} pseudo points -> {len(batch['voxel_coords_mm'])} voxels")

    # each stage on its own: exactly the keys it reads in, a new dict of the keys it writes out
    data = dict(batch)
    for stage in det.module_list:
        inputs = stage.take_inputs(data)
        t0 = time.perf_counter()
        outputs, _ = stage.forward(inputs, training=False)
        dt = time.perf_counter() - t0
        shapes = []
        for k, v in outputs.items():
            if hasattr(v, "features"):
                shapes.append(f"{k} {v.features.shape[0]} sites x {v.features.shape[1]} ch")
            elif isinstance(v, dict):
                shapes.append(f"{k} {{{', '.join(v)}}}")
            elif hasattr(v, "shape"):
                shapes.append(f"{k} {tuple(v.shape)}")
        print(f"{stage.name:18s} {dt * 1e3:8.1f} ms  reads {list(stage.reads)}")
        print(f"{'':18s} writes " + "; ".join(shapes))
        data.update(outputs)

    mask = data["anchor_mask"][0]
    print(f"anchor mask: {int(mask.sum())} of {mask.size} anchors kept (near raw points)")
    print(f"proposals: {data['rois'].shape[1]} after rotated NMS, top class logits "
          f"{np.round(np.sort(data['roi_scores'][0])[::-1][:5], 3).tolist()}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "08_first_stage.png")
    draw(path, data, batch, pcr, args.top)
    print(f"wrote {path} (left: |spatial_features_2d|; right: points, masked cells grey, "
          f"top {args.top} proposals red, ground truth green)")


if __name__ == "__main__":
    main()
