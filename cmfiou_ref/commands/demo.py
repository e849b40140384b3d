"""`cmfiou-ref demo [--data DIR --frame ID] [--out DIR] [--seed S] [--ckpt FILE] [--score-thresh T]`: the
pipeline end to end.

Without --data: synthesize a scene (data.synthetic; scene stream seed S + train.loop.TEST_STREAM_OFFSET,
so the scene is never one the bundled model was trained on), run the frame pipeline of cmfiou_ref.frames
on it (FOV crop, depth completion of the LiDAR scan, pseudo points: height cut, la_sampling2, range
crop, test-time discard), voxelize raw and pseudo points with the upstream grid, run the `tiny` detector
(cmfiou_ref.detect) with the weights bundled with the package (cmfiou_ref.weights: trained on synthetic
scenes; --ckpt FILE for others, --ckpt seeded for the untrained initial weights, which warns) and write
to --out (default ./demo_out), drawn by cmfiou_ref.viz:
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
    data/<id>.txt      the detections as a KITTI results file (what `cmfiou-ref eval` reads)
    label_2/<id>.txt   the ground truth the AP is computed on (KITTI label_2; objects outside the
                       detector's range as DontCare regions, detect.labels_in_range)
and print a summary (points, voxels, depth MAE / RMSE vs the truth and vs nearest-neighbour fill, the
detector's boxes per class, the frame's KITTI 3D AP R40 (moderate; Car 0.7, Ped / Cyc 0.5) for the
classes it has moderate GT of, and the time of each step). With untrained weights few or no boxes pass
the config's score threshold: --score-thresh 0 shows the top boxes NMS keeps.
With --data DIR --frame ID: the same on a real KITTI frame (DIR holds training/; its label_2 for the
AP when present); no depth truth. The bundled weights never saw a real frame: expect little there.
"""

NAME = "demo"
HELP = "synthesize (or read) a frame, complete depth, make pseudo points, voxelize, detect, write PNGs + summary"

from ..viz import PSEUDO_BEV_COLOUR, RAW_BEV_COLOUR  # noqa: E402 (re-exported: the demo's colours)

DEMO_CONFIG = "tiny"  # the detector the demo runs (small, fast on a CPU)


def add_arguments(p):
    p.add_argument("--data", default=None, help="KITTI folder holding training/ (default: a synthetic scene)")
    p.add_argument("--frame", default=None, help="frame id with --data, e.g. 000000")
    p.add_argument("--out", default="demo_out", help="output folder (default ./demo_out)")
    p.add_argument("--seed", type=int, default=0, help="synthetic scene seed (default 0; a held-out scene)")
    p.add_argument("--ckpt", default=None,
                   help="weights: a .npz checkpoint, an upstream .pth, or 'seeded' (untrained); default: the "
                        "bundled trained weights")
    p.add_argument("--score-thresh", type=float, default=None, metavar="T",
                   help="detector score threshold (default: the config's; 0 shows the top boxes NMS keeps)")


def _frame_ap(out_dir, frame, det):
    """{class: (3D AP R40 moderate, number of moderate GT)} of one frame, through the KITTI files the
    demo wrote (data/<id>.txt and label_2/<id>.txt, the GT as the detector is evaluated on it:
    detect.labels_in_range) with eval.files + eval.kitti_eval, as `cmfiou-ref eval` reads them."""
    import os

    from ..detect import write_gt_label
    from ..eval.files import read_frame
    from ..eval.kitti_eval import clean_frame, evaluate

    gt_path = os.path.join(out_dir, "label_2", f"{frame.frame_id}.txt")
    write_gt_label(gt_path, frame.labels, frame.calib, det.cfg)
    gt = read_frame(gt_path, need_score=False)
    dt = read_frame(os.path.join(out_dir, "data", f"{frame.frame_id}.txt"), need_score=True)
    classes = [c for c in det.cfg["CLASS_NAMES"] if c in ("Car", "Pedestrian", "Cyclist")]
    res = evaluate([gt], [dt], classes)
    return {c: (res.ap[(c, "3d", "standard", "moderate", "R40")], clean_frame(gt, dt, c, 1)[3]) for c in classes}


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
    from ..detect import UNTRAINED_WARNING, detect_frame, load_detector, weights_info, write_kitti_result
    from ..ops.voxelize import voxelize
    from ..train.loop import TEST_STREAM_OFFSET

    t0 = time.perf_counter()
    times = {}
    if args.score_thresh is not None and not 0.0 <= args.score_thresh <= 1.0:
        raise ValueError(f"demo: --score-thresh must be in [0, 1], got {args.score_thresh}")
    # the detector first: a bad checkpoint fails before any work or file
    det = load_detector(DEMO_CONFIG, args.ckpt)  # None: the bundled weights; "seeded"; or a file
    info = weights_info(det)
    if not info.trained:
        print(f"cmfiou-ref demo: WARNING: {UNTRAINED_WARNING}", file=sys.stderr, flush=True)
    times["load detector"] = time.perf_counter() - t0
    t = time.perf_counter()
    if args.data is None:
        frame = frames.synthetic_frame(TEST_STREAM_OFFSET + args.seed, 0)
        source = f"synthetic scene (seed {args.seed}: stream {TEST_STREAM_OFFSET + args.seed}, held out from training)"
    else:
        if args.frame is None:
            raise ValueError("demo: --data needs --frame ID")
        frame = frames.read_kitti_frame(args.data, str(args.frame))
        source = f"KITTI frame {frame.frame_id} of {args.data}"
    times["read / synthesize frame"] = time.perf_counter() - t
    truth = frame.depth_truth
    t = time.perf_counter()
    fp = frame_points(frame)
    times["depth completion + pseudo points"] = time.perf_counter() - t
    rng = frames.frame_rng(args.seed, frame.frame_id)
    raw_r, pseudo_r = inference_points(fp.raw, fp.pseudo, POINT_CLOUD_RANGE, rng)
    vox = voxelize(raw_r, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
    vox_mm = voxelize(pseudo_r, POINT_CLOUD_RANGE, VOXEL_SIZE, 5, 40000)
    boxes, names = label_boxes(frame.labels or [], frame.calib, class_names=("Car", "Van", "Pedestrian", "Cyclist"),
                               use_van=False)

    # the detector, on the same frame through the same pipeline (its own, smaller range and grid)
    t = time.perf_counter()
    sample = frames.frame_to_sample(det.cfg, frame, frames.frame_rng(args.seed, frame.frame_id), points=fp)
    times["detector inputs (crop, discard, voxels)"] = time.perf_counter() - t
    t = time.perf_counter()
    pred = detect_frame(det, sample, score_thresh=args.score_thresh)
    times["detector (forward + post-processing)"] = time.perf_counter() - t
    thresh = det.cfg["MODEL"]["POST_PROCESSING"]["SCORE_THRESH"] if args.score_thresh is None else args.score_thresh

    t = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    uv_raw, d_raw = frame.calib.lidar_to_img(np.ascontiguousarray(fp.fov[:, :3], np.float64))
    top = viz.overlay_points(frame.image, uv_raw, d_raw, 2)
    _, d_ps = frame.calib.lidar_to_img(np.ascontiguousarray(pseudo_r[:, :3], np.float64))
    bottom = viz.overlay_points((frame.image * 0.4).astype(np.uint8), pseudo_r[:, 3:5], d_ps, 1)
    paths = {"image_points": os.path.join(args.out, "image_points.png"),
             "bev": os.path.join(args.out, "bev.png"), "detections": os.path.join(args.out, "detections.png"),
             "depth": os.path.join(args.out, "depth.png"),
             "results": os.path.join(args.out, "data", f"{frame.frame_id}.txt")}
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
    write_kitti_result(paths["results"], pred, frame.calib, frame.image.shape[:2])
    times["drawing + files"] = time.perf_counter() - t
    ap = None
    if frame.labels is not None:
        t = time.perf_counter()
        ap = _frame_ap(args.out, frame, det)
        paths["labels"] = os.path.join(args.out, "label_2", f"{frame.frame_id}.txt")
        times["evaluation"] = time.perf_counter() - t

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
    if info.source == "bundled":
        weights = "bundled trained weights (cmfiou_ref/weights, synthetic scenes)"
    elif info.trained:
        weights = f"trained weights {info.path}"
    else:
        weights = "seeded UNTRAINED weights"
    per_class = ", ".join(f"{int((pred['pred_names'] == c).sum())} {c}" for c in det.cfg["CLASS_NAMES"])
    print(f"  detector ({DEMO_CONFIG}, {weights}): {len(pred['pred_boxes'])} boxes with score >= {thresh:g}{best} "
          f"({per_class}; {n_gt} GT boxes in its range)")
    if ap is not None:
        shown = [f"{c} {v:.1f} ({n} GT)" for c, (v, n) in ap.items() if n > 0]
        print("  this frame's 3D AP R40 moderate (Car 0.7, Ped / Cyc 0.5): "
              + ("; ".join(shown) if shown else "no moderate GT in the frame"))
    print("  time: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()))
    for k, p in paths.items():
        print(f"  wrote {p}")
    print(f"  took {time.perf_counter() - t0:.1f} s")
    return 0
