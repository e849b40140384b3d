"""Voxelize a KITTI frame the way CMF-IoU's data pipeline does, and draw the occupied voxels from above.

What it shows:
  1. the FOV crop: LiDAR points projected to image_2 (ops.projection.lidar_to_img) and kept when
     0 <= u < W, 0 <= v < H and depth >= 0 (upstream FOV_POINTS_ONLY);
  2. hard voxelization with the upstream config: range [0, -40, -3, 70.4, 40, 1] m, voxel 0.05 m,
     at most 5 points per voxel and 40000 voxels (test-time budget), voxels in first-seen order;
  3. the MeanVFE features (mean of the points of each voxel; a tag column 2 is appended as the last
     channel and max-pooled with last_channel_max=True, as upstream does for raw points);
  4. a bird's-eye-view PNG: every (x, y) column coloured by how many of its z cells are occupied,
     forward (+x) up, left (+y) on the left.

Input: the shared KITTI frame 000000 (../shared/data/kitti_samples relative to the repository, or
--kitti DIR); without it, a synthetic scene (a ground plane and a few boxes) from a seeded Generator.

    python examples/01_voxelize.py [--out ./out] [--kitti DIR] [--frame 000000]
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from cmfiou_ref.conventions import POINT_CLOUD_RANGE, VOXEL_SIZE
from cmfiou_ref.ops.projection import fov_mask, lidar_to_img
from cmfiou_ref.ops.voxelize import grid_size_xyz, mean_vfe, voxelize

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def kitti_frame(root, frame):
    """(N, 4) float32 FOV-cropped points and a description, or None when the frame is not there."""
    t = os.path.join(root, "training")
    if not os.path.isfile(os.path.join(t, "velodyne", frame + ".bin")):
        return None
    from cmfiou_ref.data.calib import read_calib
    from cmfiou_ref.data.kitti import read_image_shape, read_velodyne

    pts = read_velodyne(os.path.join(t, "velodyne", frame + ".bin"))
    calib = read_calib(os.path.join(t, "calib", frame + ".txt"))
    h, w = read_image_shape(os.path.join(t, "image_2", frame + ".png"))
    # the projection itself, spelled out (data.calib.fov_crop does the same)
    uv, depth, _ = lidar_to_img(np.ascontiguousarray(pts[:, :3]), calib.P2, calib.R0, calib.V2C)
    keep = fov_mask(uv, depth, (h, w))
    return pts[keep], f"KITTI {frame}: {len(pts)} points, {int(keep.sum())} in the image_2 FOV ({w}x{h})"


def synthetic_scene(rng, n_ground=15000, n_box=1500):
    ground = np.stack([rng.uniform(2, 70, n_ground), rng.uniform(-35, 35, n_ground),
                       rng.normal(-1.7, 0.02, n_ground)], axis=1)
    boxes = []
    for cx, cy in ((12, 3), (25, -6), (40, 8), (55, -2)):
        boxes.append(np.stack([rng.uniform(cx - 2, cx + 2, n_box), rng.uniform(cy - 0.9, cy + 0.9, n_box),
                               rng.uniform(-1.7, -0.2, n_box)], axis=1))
    xyz = np.concatenate([ground] + boxes)
    pts = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], axis=1).astype(np.float32)
    return pts, f"synthetic scene: {len(pts)} points (ground plane and 4 boxes)"


def bev_image(coords, grid, cell=2):
    """uint8 BGR image: occupied voxels per (x, y) column summed over `cell` x `cell` columns
    (0.1 m pixels for cell=2), forward (+x) up, left (+y) on the left; grey lines every 10 m."""
    gx, gy, _ = (int(g) for g in grid)
    occ = np.zeros((gx // cell, gy // cell), np.int32)
    np.add.at(occ, ((gx - 1 - coords[:, 3]) // cell, (gy - 1 - coords[:, 2]) // cell), 1)
    scaled = (np.clip(occ, 0, 4) * (255 // 4)).astype(np.uint8)
    img = cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)
    img[occ == 0] = 0
    step = int(round(10 / (VOXEL_SIZE[0] * cell)))
    img[::step, :][occ[::step, :] == 0] = (60, 60, 60)
    img[:, ::step][occ[:, ::step] == 0] = (60, 60, 60)
    return img


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out", help="output folder for the PNG (default ./out)")
    ap.add_argument("--kitti", default=os.path.join(REPO, os.pardir, "shared", "data", "kitti_samples"),
                    help="the kitti_samples folder (holding training/)")
    ap.add_argument("--frame", default="000000")
    args = ap.parse_args(argv)

    got = kitti_frame(args.kitti, args.frame)
    pts, what = got if got is not None else synthetic_scene(np.random.default_rng(0))
    print(what)

    # the raw-point tag (2) as the last channel, as upstream's raw rows [x, y, z, i, ..., 2]
    pts = np.concatenate([pts, np.full((len(pts), 1), 2, np.float32)], axis=1)

    grid = grid_size_xyz(POINT_CLOUD_RANGE, VOXEL_SIZE)
    t0 = time.perf_counter()
    voxels, coords, num, pvi = voxelize(pts, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000, return_point_voxel_idx=True)
    t1 = time.perf_counter()
    voxelize(pts, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
    t2 = time.perf_counter()
    feats, _ = mean_vfe(voxels, num, last_channel_max=True)
    print(f"grid (x, y, z) = {tuple(int(g) for g in grid)}, voxel {VOXEL_SIZE} m, range {POINT_CLOUD_RANGE}")
    print(f"voxels: {len(voxels)} (budget 40000) in {1e3 * (t2 - t1):.1f} ms "
          f"(first call {1e3 * (t1 - t0):.0f} ms: JIT compile or cache load)")
    out_of_range = int((pvi < 0).sum())
    stored = int(num.sum())
    print(f"points: {len(pts)} in, {out_of_range} out of range, {len(pts) - out_of_range - stored} dropped "
          f"from full voxels, {stored} stored")
    hist = np.bincount(num, minlength=6)[1:]
    print("points per voxel: " + ", ".join(f"{k + 1}: {c}" for k, c in enumerate(hist)) + f" (mean {num.mean():.2f})")
    print(f"MeanVFE features {feats.shape}; first voxel [x, y, z, i, tag] {np.round(feats[0], 3).tolist()}")
    print(f"first voxel coords [batch, z, y, x] = {coords[0].tolist()}; z cells used {coords[:, 1].min()}..{coords[:, 1].max()}")

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "01_voxelize_bev.png")
    img = bev_image(coords, grid)
    if not cv2.imwrite(path, img):
        raise SystemExit(f"could not write {path}")
    print(f"wrote {path} ({img.shape[1]}x{img.shape[0]} px, 0.1 m pixels, grid lines every 10 m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
