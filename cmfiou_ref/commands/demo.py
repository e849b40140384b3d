"""`cmfiou-ref demo [--data DIR --frame ID] [--out DIR] [--seed S] [--score-thresh T]`: the pipeline end to end.

Without --data: synthesize a scene (data.synthetic), run the frame pipeline of cmfiou_ref.frames on it
(FOV crop, depth completion of the LiDAR scan, pseudo points: height cut, la_sampling2, range crop,
test-time discard), voxelize raw and pseudo points with the upstream grid, run the `tiny` detector
(cmfiou_ref.detect; seeded weights for now, which are UNTRAINED: a warning line says so) and write to
--out (default ./demo_out), drawn by cmfiou_ref.viz:
    image_points.png   image_2 with the raw LiDAR points (top) and the pseudo points (bottom)
                       coloured by depth (near red, far blue)
    bev.png            bird's-eye view 0..70.4 m x -40..40 m (x forward = up, 0.1 m per pixel): pseudo
                       points magenta (PSEUDO_BEV_COLOUR, a 2 x 2 px dot, so they stay visible on the
                       black background), raw LiDAR points white (1 px, drawn over them), GT boxes green
                       (front edge yellow) and the detector's boxes red (front edge orange, with their
                       score), drawn under the points
    detections.png     image_2 with the detector's 3D boxes (red, front face orange, scores) beside the
                       GT boxes (green, front face yellow), projected through the calibration
    depth.png          completed depth (top) and, for synthetic scenes, the true depth (bottom)
and print a summary (points, voxels, depth MAE / RMSE vs the truth and vs nearest-neighbour fill,
the detector's boxes). With untrained weights few or no boxes pass the config's score threshold:
--score-thresh 0 shows the top boxes NMS keeps.
With --data DIR --frame ID: the same on a real KITTI frame (DIR holds training/); no depth truth.
"""

NAME = "demo"
HELP = "synthesize (or read) a frame, complete depth, make pseudo points, voxelize, detect, write PNGs + summary"

from ..viz import PSEUDO_BEV_COLOUR, RAW_BEV_COLOUR  # noqa: E402 (re-exported: the demo's colours)

DEMO_CONFIG = "tiny"  # the detector the demo runs (small, fast on a CPU)


def add_arguments(p):
    p.add_argument("--data", default=None, help="KITTI folder holding training/ (default: a synthetic scene)")
    p.add_argument("--frame", default=None, help="frame id with --data, e.g. 000000")
    p.add_argument("--out", default="demo_out", help="output folder (default ./demo_out)")
    p.add_argument("--seed", type=int, default=0, help="synthetic scene seed (default 0)")
    p.add_argument("--score-thresh", type=float, default=None, metavar="T",
                   help="detector score threshold (default: the config's; 0 shows the top boxes NMS keeps)")


def run(args) -> int:
    import os
    import sys
    import time

    import numpy as np

    from .. import frames, viz
    from ..conventions import POINT_CLOUD_RANGE, VOXEL_SIZE
    from ..data.calib import range_mask
    from ..data.dataset import frame_points, inference_points, label_boxes
    from ..data.depth_completion import depth_errors, nearest_fill
    from ..detect import UNTRAINED_WARNING, detect_frame, load_detector, weights_info
    from ..ops.voxelize import voxelize

    t0 = time.perf_counter()
    if args.score_thresh is not None and not 0.0 <= args.score_thresh <= 1.0:
        raise ValueError(f"demo: --score-thresh must be in [0, 1], got {args.score_thresh}")
    if args.data is None:
        frame = frames.synthetic_frame(args.seed, 0)
        source = f"synthetic scene (seed {args.seed})"
    else:
        if args.frame is None:
            raise ValueError("demo: --data needs --frame ID")
        frame = frames.read_kitti_frame(args.data, str(args.frame))
        source = f"KITTI frame {frame.frame_id} of {args.data}"
    truth = frame.depth_truth
    fp = frame_points(frame)
    rng = frames.frame_rng(args.seed, frame.frame_id)
    raw_r, pseudo_r = inference_points(fp.raw, fp.pseudo, POINT_CLOUD_RANGE, rng)
    vox = voxelize(raw_r, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
    vox_mm = voxelize(pseudo_r, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
    boxes, names = label_boxes(frame.labels or [], frame.calib, class_names=("Car", "Van", "Pedestrian", "Cyclist"),
                               use_van=False)

    # the detector, on the same frame through the same pipeline (its own, smaller range and grid)
    det = load_detector(DEMO_CONFIG)
    if not weights_info(det).trained:
        print(f"cmfiou-ref demo: WARNING: {UNTRAINED_WARNING}", file=sys.stderr, flush=True)
    sample = frames.frame_to_sample(det.cfg, frame, frames.frame_rng(args.seed, frame.frame_id), points=fp)
    pred = detect_frame(det, sample, score_thresh=args.score_thresh)
    thresh = det.cfg["MODEL"]["POST_PROCESSING"]["SCORE_THRESH"] if args.score_thresh is None else args.score_thresh

    os.makedirs(args.out, exist_ok=True)
    uv_raw, d_raw = frame.calib.lidar_to_img(np.ascontiguousarray(fp.fov[:, :3], np.float64))
    top = viz.overlay_points(frame.image, uv_raw, d_raw, 2)
    _, d_ps = frame.calib.lidar_to_img(np.ascontiguousarray(pseudo_r[:, :3], np.float64))
    bottom = viz.overlay_points((frame.image * 0.4).astype(np.uint8), pseudo_r[:, 3:5], d_ps, 1)
    paths = {"image_points": os.path.join(args.out, "image_points.png"),
             "bev": os.path.join(args.out, "bev.png"), "detections": os.path.join(args.out, "detections.png"),
             "depth": os.path.join(args.out, "depth.png")}
    viz.save_png(paths["image_points"], np.concatenate([top, bottom], axis=0))
    viz.save_png(paths["bev"], viz.draw_bev(raw_r, point_cloud_range=POINT_CLOUD_RANGE, pseudo_points=pseudo_r,
                                            point_colour=RAW_BEV_COLOUR, pseudo_colour=PSEUDO_BEV_COLOUR,
                                            gt_boxes=boxes, boxes=pred["pred_boxes"], scores=pred["pred_scores"],
                                            boxes_over_points=False))
    viz.save_png(paths["detections"], viz.draw_image(frame.image, frame.calib, boxes=pred["pred_boxes"],
                                                     scores=pred["pred_scores"], gt_boxes=boxes))
    dimg = [viz.depth_image(fp.depth)]
    if truth is not None:
        dimg.append(viz.depth_image(truth))
    viz.save_png(paths["depth"], np.concatenate(dimg, axis=0))

    print(f"cmfiou-ref demo: {source}")
    print(f"  LiDAR points: {len(frame.points)} in the scan, {len(fp.fov)} in the camera FOV, {len(raw_r)} in range")
    n_range = int(range_mask(fp.pseudo, POINT_CLOUD_RANGE).sum())
    print(f"  pseudo points: {int((fp.depth > 0).sum())} depth pixels -> {len(fp.pseudo)} after height cut + "
          f"la_sampling2 -> {n_range} in range -> {len(pseudo_r)} after the test-time discard")
    print(f"  voxels (0.05 m, 5 pts, max 40000): raw {len(vox[0])}, pseudo {len(vox_mm[0])}")
    print(f"  objects: {len(names)} ({', '.join(sorted(set(names.tolist()))) or 'none'})")
    if truth is not None:
        e = depth_errors(fp.depth, truth)
        b = depth_errors(nearest_fill(fp.sparse_depth), truth)
        print(f"  depth completion vs truth ({e['pixels']} px): MAE {e['mae_mm']:.0f} mm, RMSE {e['rmse_mm']:.0f} mm "
              f"(nearest-neighbour fill: MAE {b['mae_mm']:.0f} mm, RMSE {b['rmse_mm']:.0f} mm)")
    else:
        print("  depth completion: no dense truth for a real frame")
    n_gt = 0 if sample.get("gt_boxes") is None else len(sample["gt_boxes"])
    best = f", best score {float(pred['pred_scores'][0]):.3f}" if len(pred["pred_scores"]) else ""
    weights = "trained weights" if weights_info(det).trained else "seeded UNTRAINED weights"
    print(f"  detector ({DEMO_CONFIG}, {weights}): {len(pred['pred_boxes'])} boxes with score >= {thresh:g}{best} "
          f"({n_gt} GT boxes in its range)")
    for k, p in paths.items():
        print(f"  wrote {p}")
    print(f"  took {time.perf_counter() - t0:.1f} s")
    return 0
