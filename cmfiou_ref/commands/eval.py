"""`cmfiou-ref eval --gt-dir GT --pred-dir PRED --out result.json [--split FILE] [--classes ...]`."""

NAME = "eval"
HELP = "KITTI 3D detection evaluation (AP R11/R40 for bbox, BEV, 3D, AOS), OpenPCDet-style summary + JSON"


def add_arguments(p):
    p.add_argument("--gt-dir", required=True, help="folder of GT label_2 files NNNNNN.txt")
    p.add_argument("--pred-dir", required=True, help="folder of result files (label format + score); missing file = no detections")
    p.add_argument("--out", required=True, help="JSON file to write (flat {Class}_{metric}[_loose]/{level}_{R11|R40})")
    p.add_argument("--split", default=None, help="ImageSets file listing the frame ids (default: every GT file)")
    p.add_argument("--classes", default="Car,Pedestrian,Cyclist", help="comma-separated, among Car, Pedestrian, Cyclist")
    p.add_argument("--pr-dir", default=None, help="folder for the precision-recall PNGs (default: beside --out)")
    p.add_argument("--distance-out", default=None, metavar="FILE",
                   help="also write distance-binned AP R40 (0-10 m, 10-40 m, > 40 m) to this JSON file")


def run(args) -> int:
    import json
    import os
    import time

    from ..eval.files import frame_ids, load_frames
    from ..eval.kitti_eval import DISTANCE_BINS, evaluate, format_summary, result_dict
    from ..eval.plots import pr_curve_png
    from ..npz import atomic_write_text

    classes = [c.strip() for c in args.classes.split(",") if c.strip()]
    if not classes:
        raise ValueError(f"--classes: expected some of Car, Pedestrian, Cyclist, got {args.classes!r}")
    t0 = time.perf_counter()
    ids = frame_ids(args.gt_dir, args.split)
    if not ids:
        raise ValueError(f"no frames to evaluate: {args.split or args.gt_dir} lists no frame ids / label files")
    gts, dts = load_frames(args.gt_dir, args.pred_dir, ids)
    t1 = time.perf_counter()
    res = evaluate(gts, dts, classes)
    t2 = time.perf_counter()
    print(format_summary(res), end="")
    atomic_write_text(args.out, json.dumps(result_dict(res), indent=1, sort_keys=True) + "\n")
    pr_dir = args.pr_dir or (os.path.dirname(os.path.abspath(args.out)))
    for c in classes:
        pr_curve_png(os.path.join(pr_dir, f"pr_{c}.png"), c, res.curves)
    if args.distance_out:
        dist = {}
        for lo, hi in DISTANCE_BINS:
            r = evaluate(gts, dts, classes, distance_bin=(lo, hi))
            tag = f"{lo:g}-{hi:g}m" if hi != float("inf") else f"{lo:g}m+"
            for k, v in result_dict(r).items():
                if "_loose" not in k and k.endswith("_R40"):
                    cls_metric, level = k.split("/")
                    dist[f"{cls_metric}_{tag}/{level}"] = v
        atomic_write_text(args.distance_out, json.dumps(dist, indent=1, sort_keys=True) + "\n")
    print(f"{len(ids)} frames: read in {t1 - t0:.2f} s, evaluated in {t2 - t1:.2f} s; wrote {args.out}")
    return 0
