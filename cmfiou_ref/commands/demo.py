"""`cmfiou-ref demo [--data DIR --frame ID] [--out DIR] [--seed S]`: the data pipeline end to end.

Without --data: synthesize a scene (data.synthetic), complete the depth of its LiDAR scan
(data.depth_completion), make pseudo points (height cut, la_sampling2, test-time discard), voxelize
raw and pseudo points with the upstream grid, and write to --out (default ./demo_out):
    image_points.png   image_2 with the raw LiDAR points (top) and the pseudo points (bottom)
                       coloured by depth (near red, far blue)
    bev.png            bird's-eye view 0..70.4 m x -40..40 m (x forward = up, 0.1 m per pixel): pseudo
                       points magenta (PSEUDO_BEV_COLOUR, a 2 x 2 px dot, so they stay visible on the
                       black background), raw LiDAR points white (1 px, drawn over them), GT boxes green
                       (front edge yellow), drawn under the points
    depth.png          completed depth (top) and, for synthetic scenes, the true depth (bottom)
and print a summary (points, voxels, depth MAE / RMSE vs the truth and vs nearest-neighbour fill).
With --data DIR --frame ID: the same on a real KITTI frame (DIR holds training/); no depth truth.
"""

NAME = "demo"
HELP = "synthesize (or read) a frame, complete depth, make pseudo points, voxelize, write PNGs + summary"

RAW_BEV_COLOUR = (255, 255, 255)     # RGB of raw LiDAR points in bev.png
PSEUDO_BEV_COLOUR = (255, 0, 255)    # RGB of pseudo points in bev.png (magenta: distinct from boxes and raw)


def add_arguments(p):
    p.add_argument("--data", default=None, help="KITTI folder holding training/ (default: a synthetic scene)")
    p.add_argument("--frame", default=None, help="frame id with --data, e.g. 000000")
    p.add_argument("--out", default="demo_out", help="output folder (default ./demo_out)")
    p.add_argument("--seed", type=int, default=0, help="synthetic scene seed (default 0)")


def _depth_colors(depth, d_max=60.0):
    import cv2
    import numpy as np

    v = np.clip(255.0 * (1.0 - np.asarray(depth, np.float64) / d_max), 0, 255).astype(np.uint8)
    return cv2.applyColorMap(v.reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)[:, ::-1]  # RGB


def _overlay(image, uv, depth, size):
    import numpy as np

    img = image.copy()
    h, w = img.shape[:2]
    col = _depth_colors(depth)
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    order = np.argsort(-depth, kind="stable")  # near points drawn last
    for du in range(size):
        for dv in range(size):
            uu, vv = u[order] + du, v[order] + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            img[vv[ok], uu[ok]] = col[order][ok]
    return img


def _bev(raw, pseudo, boxes, pcr, res=0.1):
    import cv2
    import numpy as np

    from ..ops.iou3d import boxes_to_corners_bev

    x0, y0, _, x1, y1, _ = pcr
    hh, ww = int(round((x1 - x0) / res)), int(round((y1 - y0) / res))
    img = np.zeros((hh, ww, 3), np.uint8)

    def pix(x, y):
        return ((y1 - y) / res).astype(np.int64), ((x1 - x) / res).astype(np.int64)

    if boxes is not None and len(boxes):
        for corners in boxes_to_corners_bev(np.asarray(boxes[:, :7], np.float64)):
            cc, rr = pix(corners[:, 0], corners[:, 1])
            pts = np.stack([cc, rr], axis=1).astype(np.int32)
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], True, (0, 255, 0), 1)
            cv2.line(img, tuple(int(t) for t in pts[0]), tuple(int(t) for t in pts[1]), (255, 255, 0), 2)
    c, r = pix(pseudo[:, 0], pseudo[:, 1])
    for dr in (0, 1):
        for dc in (0, 1):
            ok = (r + dr >= 0) & (r + dr < hh) & (c + dc >= 0) & (c + dc < ww)
            img[r[ok] + dr, c[ok] + dc] = PSEUDO_BEV_COLOUR
    c, r = pix(raw[:, 0], raw[:, 1])
    ok = (r >= 0) & (r < hh) & (c >= 0) & (c < ww)
    img[r[ok], c[ok]] = RAW_BEV_COLOUR
    return img


def run(args) -> int:
    import os
    import time

    import numpy as np

    from ..conventions import POINT_CLOUD_RANGE, VOXEL_SIZE
    from ..data import kitti, pseudo_points
    from ..data.calib import fov_crop, range_mask, read_calib
    from ..data.dataset import label_boxes
    from ..data.depth_completion import complete_depth, depth_errors, nearest_fill, sparse_depth_map
    from ..ops.voxelize import voxelize

    t0 = time.perf_counter()
    truth = None
    if args.data is None:
        from ..data.synthetic import generate_frame

        frame = generate_frame(args.seed, 0)
        scan, image, calib, labels, truth = frame.points, frame.image, frame.calib, frame.labels, frame.depth
        source = f"synthetic scene (seed {args.seed})"
    else:
        if args.frame is None:
            raise ValueError("demo: --data needs --frame ID")
        fid = str(args.frame)
        calib = read_calib(kitti.frame_path(args.data, "calib", fid))
        image = kitti.read_image(kitti.frame_path(args.data, "image_2", fid))
        scan = kitti.read_velodyne(kitti.frame_path(args.data, "velodyne", fid))
        lp = kitti.frame_path(args.data, "label_2", fid)
        labels = kitti.read_label(lp) if os.path.exists(lp) else []
        source = f"KITTI frame {fid} of {args.data}"
    shape = image.shape[:2]
    fov = fov_crop(scan, calib, shape)
    sparse = sparse_depth_map(fov, calib, shape)
    dense = complete_depth(sparse)
    pseudo_all = pseudo_points.la_sampling2(pseudo_points.height_cut(
        pseudo_points.pseudo_points_from_depth(dense, image, calib)))
    pseudo = pseudo_points.bin_discard(pseudo_all, np.random.default_rng(args.seed), bin_num=10)
    raw = pseudo_points.raw_points_features(fov)
    raw_r = raw[range_mask(raw, POINT_CLOUD_RANGE)]
    pseudo_r = pseudo[range_mask(pseudo, POINT_CLOUD_RANGE)]
    vox = voxelize(raw_r, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
    vox_mm = voxelize(pseudo_r, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
    boxes, names = label_boxes(labels, calib, class_names=("Car", "Van", "Pedestrian", "Cyclist"), use_van=False)

    os.makedirs(args.out, exist_ok=True)
    uv_raw, d_raw = calib.lidar_to_img(np.ascontiguousarray(fov[:, :3], np.float64))
    top = _overlay(image, uv_raw, d_raw, 2)
    uv_ps = pseudo[:, 3:5]
    _, d_ps = calib.lidar_to_img(np.ascontiguousarray(pseudo[:, :3], np.float64))
    bottom = _overlay((image * 0.4).astype(np.uint8), uv_ps, d_ps, 1)
    paths = {"image_points": os.path.join(args.out, "image_points.png"),
             "bev": os.path.join(args.out, "bev.png"), "depth": os.path.join(args.out, "depth.png")}
    kitti.write_image(paths["image_points"], np.concatenate([top, bottom], axis=0))
    kitti.write_image(paths["bev"], _bev(raw_r, pseudo_r, boxes, POINT_CLOUD_RANGE))
    dimg = [_depth_colors(dense.ravel()).reshape(*shape, 3) * (dense > 0)[..., None]]
    if truth is not None:
        dimg.append(_depth_colors(truth.ravel()).reshape(*shape, 3) * (truth > 0)[..., None])
    kitti.write_image(paths["depth"], np.concatenate(dimg, axis=0).astype(np.uint8))

    print(f"cmfiou-ref demo: {source}")
    print(f"  LiDAR points: {len(scan)} in the scan, {len(fov)} in the camera FOV, {len(raw_r)} in range")
    print(f"  pseudo points: {int((dense > 0).sum())} depth pixels -> {len(pseudo_all)} after height cut + "
          f"la_sampling2 -> {len(pseudo)} after the test-time discard ({len(pseudo_r)} in range)")
    print(f"  voxels (0.05 m, 5 pts, max 40000): raw {len(vox[0])}, pseudo {len(vox_mm[0])}")
    print(f"  objects: {len(names)} ({', '.join(sorted(set(names.tolist()))) or 'none'})")
    if truth is not None:
        e = depth_errors(dense, truth)
        b = depth_errors(nearest_fill(sparse), truth)
        print(f"  depth completion vs truth ({e['pixels']} px): MAE {e['mae_mm']:.0f} mm, RMSE {e['rmse_mm']:.0f} mm "
              f"(nearest-neighbour fill: MAE {b['mae_mm']:.0f} mm, RMSE {b['rmse_mm']:.0f} mm)")
    else:
        print("  depth completion: no dense truth for a real frame")
    for k, p in paths.items():
        print(f"  wrote {p}")
    print(f"  took {time.perf_counter() - t0:.1f} s")
    return 0
