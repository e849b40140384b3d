"""Depth completion and pseudo points, step by step (paper §III-A/B; upstream_spec.md §1).

Run:  python examples/07_depth_completion_and_pseudo_points.py [--data KITTI_DIR --frame ID] [--out DIR]

Without --data a synthetic scene is made (the true depth is known, so the completion error is
measured); with a KITTI folder (holding training/) and a frame id, that frame is used. Writes
07_depth.png (sparse LiDAR depth, completed depth and, for synthetic scenes, the true depth).
"""

import argparse
import os

import cv2
import numpy as np

from cmfiou_ref.conventions import POINT_CLOUD_RANGE, VOXEL_SIZE
from cmfiou_ref.data import kitti, pseudo_points
from cmfiou_ref.data.calib import fov_crop, range_mask, read_calib
from cmfiou_ref.data.depth_completion import complete_depth, depth_errors, nearest_fill, sparse_depth_map
from cmfiou_ref.data.synthetic import generate_frame
from cmfiou_ref.ops.voxelize import voxelize


def _colour_depth(depth, d_max=60.0):
    """BGR picture of a depth map: near red, far blue, no depth black."""
    d = np.clip(depth / d_max * 255, 0, 255).astype(np.uint8)
    pic = cv2.applyColorMap(255 - d, cv2.COLORMAP_JET)
    pic[depth <= 0] = 0
    return pic


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="a KITTI folder holding training/ (default: a synthetic scene)")
    ap.add_argument("--frame", default="000000")
    ap.add_argument("--out", default="out", help="output folder for the PNG (default ./out)")
    args = ap.parse_args(argv)
    truth = None
    if args.data:
        root, fid = args.data, args.frame
        calib = read_calib(kitti.frame_path(root, "calib", fid))
        image = kitti.read_image(kitti.frame_path(root, "image_2", fid))
        scan = kitti.read_velodyne(kitti.frame_path(root, "velodyne", fid))
    else:
        frame = generate_frame(seed=0, index=0)
        calib, image, scan, truth = frame.calib, frame.image, frame.points, frame.depth
    shape = image.shape[:2]

    # 1. keep the LiDAR points the camera sees, and project them: a sparse depth map (~5 % of pixels)
    fov = fov_crop(scan, calib, shape)
    sparse = sparse_depth_map(fov, calib, shape)
    print(f"scan {len(scan)} points, {len(fov)} in the camera FOV, {int((sparse > 0).sum())} depth pixels "
          f"of {sparse.size}")

    # 2. complete it (IP-Basic style: invert, dilate, close, fill, median + bilateral, re-invert)
    dense = complete_depth(sparse)
    if truth is not None:
        ours, nn = depth_errors(dense, truth), depth_errors(nearest_fill(sparse), truth)
        print(f"completion error: MAE {ours['mae_mm']:.0f} mm, RMSE {ours['rmse_mm']:.0f} mm; "
              f"nearest-neighbour fill: MAE {nn['mae_mm']:.0f} mm, RMSE {nn['rmse_mm']:.0f} mm")

    # 3. every pixel with a depth becomes a pseudo point [x, y, z, u, v, r, g, b, tag=1]
    ps = pseudo_points.pseudo_points_from_depth(dense, image, calib)
    ps = pseudo_points.height_cut(ps)        # z < 1 m
    ps = pseudo_points.la_sampling2(ps)      # one lowest point per 0.002 x 0.002 rad bin
    print(f"pseudo points: {len(ps)} after the height cut and la_sampling2")

    # 4. raw LiDAR points in the same 9-column layout, tag 2
    raw = pseudo_points.raw_points_features(fov)

    # 5. test time: keep ~20 % of the pseudo points with the distance-binned discard
    ps = pseudo_points.bin_discard(ps, np.random.default_rng(0), bin_num=10)
    print(f"pseudo points after the test-time discard: {len(ps)}")

    # 6. voxelize both sets separately on the upstream grid (0.05 m, 5 points per voxel)
    for name, pts in (("raw", raw), ("pseudo", ps)):
        pts = pts[range_mask(pts, POINT_CLOUD_RANGE)]
        voxels, coords, num = voxelize(pts, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
        print(f"{name:6s}: {len(pts)} points in range -> {len(voxels)} voxels "
              f"(mean {num.mean():.2f} points per voxel)")

    # 7. a picture: sparse input, completed depth (and the truth for synthetic scenes), stacked
    rows = [_colour_depth(cv2.dilate(sparse, np.ones((3, 3), np.uint8))), _colour_depth(dense)]
    if truth is not None:
        rows.append(_colour_depth(truth))
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "07_depth.png")
    cv2.imwrite(path, np.concatenate(rows, axis=0))
    print(f"wrote {path} (top: sparse LiDAR depth, then completed{', then true' if truth is not None else ''} depth)")


if __name__ == "__main__":
    main()
