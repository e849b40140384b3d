"""Example 03: LiDAR -> image projection, bilinear sampling, ResVC's scatter-mean, k x k local aggregation.

What it shows (in a few seconds, on one KITTI frame or, when the shared sample is absent, on
synthetic data):

1. ops.projection: every LiDAR point of the frame projected into image_2 with the frame's
   calibration; the points inside the field of view are drawn on the image, coloured by depth
   (--out/03_projection.png).
2. ops.interp.bilinear_sample: the image's colour read at each projected point (how a LiDAR point
   gets its r, g, b), and ops.interp.scatter_mean_2d / gather_2d: the points moved onto an image-plane
   grid of stride 4, duplicates averaged (how ResVC moves 3-D features onto pixels).
3. ops.local_agg: a toy raster of two RoIs with printed neighbour tables (dense 3 x 3 and
   upstream's 5x5 dilated taps), then a 10 m x 10 m BEV RoI of the real frame on upstream's
   400 x 400 raster (--out/03_bev_raster.png).

Run: python examples/03_projection_and_local_aggregation.py [--out DIR] [--frame 000000]
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np

from cmfiou_ref.ops.interp import bilinear_sample, gather_2d, scatter_mean_2d
from cmfiou_ref.ops.local_agg import (TAPS_5X5_DILATE, bev_cells, local_aggregate, raster_neighbors,
                                      taps_dense)
from cmfiou_ref.data import calib as data_calib
from cmfiou_ref.ops.projection import fov_mask, lidar_to_img

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_DATA = os.path.join(REPO, os.pardir, "shared", "data", "kitti_samples", "training")


def read_calib(path):
    """P2 (3, 4), R0_rect (3, 3), Tr_velo_to_cam (3, 4) of a KITTI calib file (data.calib parses it)."""
    c = data_calib.read_calib(path)
    return c.P2, c.R0, c.V2C


def load_frame(data_dir, frame):
    """(points (N, 4) float32, image (H, W, 3) uint8 BGR, P2, R0, Tr, source description)."""
    paths = [os.path.join(data_dir, sub, frame + ext)
             for sub, ext in (("velodyne", ".bin"), ("image_2", ".png"), ("calib", ".txt"))]
    if all(os.path.exists(p) for p in paths):
        points = np.fromfile(paths[0], dtype=np.float32).reshape(-1, 4)
        image = cv2.imread(paths[1])
        P2, R0, Tr = read_calib(paths[2])
        return points, image, P2, R0, Tr, f"KITTI training frame {frame} ({os.path.normpath(data_dir)})"
    # synthetic fallback: a KITTI-like camera and a ground plane with two boxes in front of it
    rng = np.random.default_rng(0)
    P2 = np.array([[707.05, 0.0, 604.08, 45.76], [0.0, 707.05, 180.51, -0.34], [0.0, 0.0, 1.0, 0.0027]])
    R0 = np.eye(3)
    Tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
    ground = np.stack([rng.uniform(2, 60, 20000), rng.uniform(-20, 20, 20000), np.full(20000, -1.7)], axis=1)
    boxes = [np.stack([rng.uniform(c - 2, c + 2, 2000), rng.uniform(y - 0.9, y + 0.9, 2000),
                       rng.uniform(-1.7, -0.2, 2000)], axis=1) for c, y in ((12.0, 2.0), (25.0, -4.0))]
    xyz = np.concatenate([ground] + boxes)
    points = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], axis=1).astype(np.float32)
    image = np.full((375, 1242, 3), 90, np.uint8)
    image[:180] = (200, 160, 120)  # sky
    return points, image, P2, R0, Tr, "synthetic frame (the shared KITTI sample was not found)"


def depth_colours(depth):
    """BGR uint8 (N, 3): near = red, far (the 95th depth percentile and beyond) = blue (JET)."""
    d_max = max(float(np.percentile(depth, 95)), 1e-6) if len(depth) else 1.0
    level = np.clip(255 * (1 - depth / d_max), 0, 255).astype(np.uint8)
    return cv2.applyColorMap(level[:, None], cv2.COLORMAP_JET)[:, 0, :]


def print_table(title, nbr, taps):
    print(title)
    print("  point | " + " ".join(f"{'(%+d,%+d)' % tuple(t):>8}" for t in taps.tolist()))
    for n, row in enumerate(nbr.tolist()):
        print(f"  {n:5d} | " + " ".join(f"{('p%d' % j) if j >= 0 else '.':>8}" for j in row))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default ./out)")
    ap.add_argument("--data", default=DEFAULT_DATA, help="KITTI 'training' folder (velodyne, image_2, calib)")
    ap.add_argument("--frame", default="000000")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    # 1. projection --------------------------------------------------------------------------
    points, image, P2, R0, Tr, source = load_frame(args.data, args.frame)
    print(f"[1] {source}: {len(points)} points, image {image.shape[1]} x {image.shape[0]}")
    xyz = points[:, :3].astype(np.float64)
    uv, depth, _ = lidar_to_img(xyz, P2, R0, Tr)
    keep = fov_mask(uv, depth, image.shape[:2])
    uv_in, depth_in = uv[keep], depth[keep]
    print(f"    in the camera's field of view: {keep.sum()} points, depth {depth_in.min():.1f} .. {depth_in.max():.1f} m")
    canvas = (image * 0.6).astype(np.uint8)
    order = np.argsort(-depth_in)  # far first, so near points are drawn on top
    for (u, v), colour in zip(uv_in[order], depth_colours(depth_in[order])):
        cv2.circle(canvas, (int(round(u)), int(round(v))), 1, tuple(int(c) for c in colour), -1)
    path = os.path.join(args.out, "03_projection.png")
    cv2.imwrite(path, canvas)
    print(f"    wrote {path}")

    # 2. bilinear sampling and the scatter-mean --------------------------------------------------
    # uv puts pixel centres at integer coordinates, which is bilinear_sample's convention too
    chw = np.ascontiguousarray(image.transpose(2, 0, 1)[::-1], dtype=np.float64) / 255.0  # RGB, (3, H, W)
    rgb, _ = bilinear_sample(chw, uv_in)
    print(f"[2] bilinear_sample: mean r, g, b of the image at the points = {np.round(rgb.mean(axis=0), 3).tolist()}")
    S = 4  # ResVC's image-plane stride at vir_conv3
    u_i = np.clip(uv_in[:, 0].astype(np.int64), 0, 1400 - S) // S
    v_i = np.clip(uv_in[:, 1].astype(np.int64), 0, 400 - S) // S
    pix = np.stack([np.zeros_like(u_i), u_i, v_i], axis=1)
    site_depth, upix, inverse, _ = scatter_mean_2d(depth_in[:, None], pix, (1400 // S, 400 // S))
    back, _ = gather_2d(site_depth, inverse)
    print(f"    scatter_mean_2d (stride {S}): {len(pix)} points -> {len(upix)} image-plane sites "
          f"(first-seen order; {len(pix) - len(upix)} duplicates averaged); "
          f"max |depth - site mean depth| = {np.abs(back[:, 0] - depth_in).max():.2f} m")

    # 3. local aggregation -------------------------------------------------------------------------
    print("[3] local_aggregate on a toy raster: 2 RoIs of height h = 6, rows offset by r * h (Eq. 5)")
    h = 6
    local = np.array([[2, 2], [2, 3], [3, 3], [2, 2], [4, 4], [2, 2], [2, 4]])
    roi = np.array([0, 0, 0, 0, 0, 1, 1])
    cells = local + np.stack([roi * h, np.zeros_like(roi)], axis=1)
    print("    points (row, col): " + ", ".join(f"p{n}={tuple(c)}" for n, c in enumerate(cells.tolist())))
    print("    p3 shares p0's cell, so p0 (the lower index) owns it; p5 and p6 live in RoI 1 and never see RoI 0")
    print_table("    dense 3 x 3 taps (drow, dcol), '.' = empty:", raster_neighbors(cells, taps_dense(3)), taps_dense(3))
    print_table("    upstream's 5x5 dilated taps:", raster_neighbors(cells, TAPS_5X5_DILATE), TAPS_5X5_DILATE)
    feats = np.arange(len(cells), dtype=np.float64)[:, None] + 1.0  # feature of p_n = n + 1
    out, _ = local_aggregate(feats, cells, taps_dense(3))
    print(f"    features n + 1 -> out (N, 9 * 1), row p1 = {out[1].tolist()}")

    # a real 10 m x 10 m BEV RoI on upstream's 400 x 400 raster (canonical frame: centre (12, 0), heading 0)
    centre = np.array([12.0, 0.0])
    xy = xyz[:, :2] - centre
    inside = (np.abs(xy) < 4.5).all(axis=1)  # off the +-5 m edge, where upstream's clamp piles points up
    cells = bev_cells(xy[inside], np.zeros(inside.sum(), np.int64), n_rois=1)
    nbr = raster_neighbors(cells, TAPS_5X5_DILATE)
    occupied = len(np.unique(cells, axis=0))
    print(f"    BEV RoI around (12, 0) m: {inside.sum()} points in {occupied} of 400 x 400 cells; "
          f"mean non-empty 5x5-dilated taps per point = {(nbr >= 0).sum(axis=1).mean():.2f} of 9")
    raster = np.zeros((400, 400, 3), np.uint8)
    raster[cells[:, 0], cells[:, 1]] = 255
    if len(cells):
        n0 = int(np.argmax((nbr >= 0).sum(axis=1)))  # the best-connected point: draw its taps
        for (dr, dc), j in zip(TAPS_5X5_DILATE.tolist(), nbr[n0].tolist()):
            r, c = cells[n0, 0] + dr, cells[n0, 1] + dc
            cv2.circle(raster, (int(c), int(r)), 2, (0, 255, 0) if j >= 0 else (0, 0, 255), -1)
    path = os.path.join(args.out, "03_bev_raster.png")
    cv2.imwrite(path, raster)
    print(f"    wrote {path} (white: occupied cells; one point's taps: green = neighbour, red = empty)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
