"""`cmfiou-ref detect [--data DIR [--split NAME | --frames IDS]] [--synthetic N --seed S] [--cfg CFG]
[--ckpt FILE] [--out DIR] [--score-thresh T] [--executor serial|local|dask ...]`: 3D detection, one frame
per task (cmfiou_ref.executor), resumable through its manifest.

Frames: with --data, the KITTI tree DIR/training/{velodyne,image_2,calib,[label_2]}: the ids of
--frames (comma-separated), or of DIR/ImageSets/<--split>.txt, or (neither given) of ImageSets/val.txt
when it exists, else every velodyne file. Without --data: --synthetic N frames (ids 000000..) of the
data.synthetic scene stream --seed.

Per frame (cmfiou_ref.frames -> cmfiou_ref.detect -> cmfiou_ref.viz), under --out (default ./detect_out):
    data/<id>.txt        KITTI results (label_2 format + score; what `cmfiou-ref eval --pred-dir OUT/data` reads)
    vis/<id>_bev.png     bird's-eye view of the config's range: raw points by distance, predicted boxes
                         red with their score (front edge orange), GT boxes green (front edge yellow)
    vis/<id>_image.png   the camera image with the FOV points by depth and the projected 3D boxes
    label_2/<id>.txt     synthetic frames only: their ground truth, so `cmfiou-ref eval --gt-dir OUT/label_2`
                         runs on the output as it does on a KITTI tree's training/label_2; objects whose
                         centre lies outside the config's x / y range are written as DontCare regions
                         (detect.labels_in_range: the detector cannot see them)
    frames.txt           at the end: the ids of the frames that finished, in order (eval's --split)
Every file is written atomically, after the whole frame has been computed: a frame that fails (a
truncated .bin, a bad calib: the error names the file) leaves none of its files, is listed by id at the
end, and the command exits 1; the other frames complete. A bad checkpoint (missing key, wrong shape,
other config, truncated file) stops the command before anything is written (exit 2, the error names
the file and the key).

Weights: --ckpt (a cmfiou-ref .npz, or an upstream .pth converted on the fly, torch needed); without
it the weights bundled for the config (tiny: trained on synthetic scenes, cmfiou_ref.weights), for a
config without bundled weights, and with `--ckpt seeded`, the config's seeded weights (--weights-seed),
which are UNTRAINED: a warning line says so. The test-time discard of the pseudo points draws from
frames.frame_rng(--seed, frame id).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from typing import Optional

NAME = "detect"
HELP = "3D detection on KITTI (or synthetic) frames: KITTI result files + BEV / image PNGs per frame"


@dataclass
class DetectJob:
    """One frame: read or synthesize, frame pipeline, detect, draw, write (module docstring)."""

    root: str                           # --out
    cfg: str                            # config name or absolute YAML path (reloaded in workers)
    ckpt: Optional[str] = None          # absolute checkpoint path (the bundled one by default) or None: seeded
    data: Optional[str] = None          # absolute KITTI folder, or None for synthetic frames
    seed: int = 0                       # synthetic scene stream and the test-time discard
    weights_seed: int = 0
    score_thresh: Optional[float] = None
    views: bool = False                 # the config's ROT_NUM test-time views
    split: str = "training"
    name: str = "detect"
    params: dict = field(default=None)

    def __post_init__(self):
        import json

        from ..detect import config_dict
        from ..npz import sha256_bytes, sha256_file

        # what the outputs depend on besides the frame id: a change reruns every frame (executor manifest)
        cfg_sha = sha256_bytes(json.dumps(config_dict(self.cfg), sort_keys=True).encode("utf-8"))
        self.params = {"config_sha256": cfg_sha,
                       "checkpoint_sha256": sha256_file(self.ckpt) if self.ckpt else None,
                       "weights_seed": None if self.ckpt else int(self.weights_seed),
                       "data": self.data, "split": self.split if self.data else None, "seed": int(self.seed),
                       "score_thresh": self.score_thresh, "views": bool(self.views)}
        self._det = None

    def __getstate__(self):
        # the detector is rebuilt in each worker process (cheap), never pickled with the job
        state = dict(self.__dict__)
        state["_det"] = None
        return state

    def detector(self):
        if self._det is None:
            from ..detect import SEEDED, load_detector

            self._det = load_detector(self.cfg, self.ckpt or SEEDED, seed=self.weights_seed)
        return self._det

    def use_detector(self, det) -> None:
        """Reuse a detector already loaded (by the driver, for the serial executor)."""
        self._det = det

    def load_frame(self, fid: str):
        """Frame `fid`: synthesized (no --data; digit ids) or read from the KITTI tree."""
        from .. import frames

        if self.data is None:
            if not fid.isdigit():
                raise ValueError(f"synthetic frame ids are digits, got {fid!r}")
            return frames.synthetic_frame(self.seed, int(fid))
        return frames.read_kitti_frame(self.data, fid, self.split)

    def predict(self, fid: str, frame, points):
        """(sample, pred) of a frame from its FramePoints `points`: frames.frame_to_sample (test-time
        discard from frames.frame_rng(seed, fid); the ROT_NUM views with --views) -> detect_frame,
        whose RoI-head draws continue on that Generator: a frame's boxes then depend on the frame
        alone, not on the frames its process ran before (the same files for every executor)."""
        from .. import frames
        from ..detect import detect_frame

        det = self.detector()
        rng = frames.frame_rng(self.seed, fid)
        sample = frames.frame_to_sample(det.cfg, frame, rng, points=points, views=self.views)
        return sample, detect_frame(det, sample, score_thresh=self.score_thresh, rng=rng)

    def write_gt(self, fid: str, frame) -> None:
        """label_2/<id>.txt of a synthetic frame: its ground truth as the detector is evaluated on it
        (detect.labels_in_range: objects outside the config's range are DontCare regions)."""
        from ..detect import write_gt_label

        write_gt_label(os.path.join(self.root, "label_2", f"{fid}.txt"), frame.labels, frame.calib, self.detector().cfg)

    def outputs(self, fid: str) -> list:
        out = [os.path.join("data", f"{fid}.txt"), os.path.join("vis", f"{fid}_bev.png"),
               os.path.join("vis", f"{fid}_image.png")]
        if self.data is None:
            out.append(os.path.join("label_2", f"{fid}.txt"))
        return out

    def inputs(self, fid: str) -> list:
        if self.data is None:
            return []
        from ..data import kitti

        paths = [kitti.frame_path(self.data, k, fid, self.split) for k in ("velodyne", "image_2", "calib")]
        label = kitti.frame_path(self.data, "label_2", fid, self.split)
        return paths + ([label] if os.path.exists(label) else [])  # absolute: they live outside --out

    def __call__(self, fid: str) -> dict:
        from .. import viz
        from ..data import kitti
        from ..data.calib import range_mask
        from ..data.dataset import frame_points
        from ..detect import write_kitti_result
        from ..models.config import derived

        cfg = self.detector().cfg
        frame = self.load_frame(fid)
        fp = frame_points(frame)
        sample, pred = self.predict(fid, frame, fp)
        gt = (sample[0] if self.views else sample).get("gt_boxes")  # the frame's boxes (untransformed in every view)
        pcr = derived(cfg)["point_cloud_range"]
        res = 0.1 if max(pcr[3] - pcr[0], pcr[4] - pcr[1]) > 40.0 else 0.05  # ~ 500 to 800 px a side
        bev = viz.draw_bev(fp.raw[range_mask(fp.raw, pcr)], point_cloud_range=pcr, res=res, boxes=pred["pred_boxes"],
                           scores=pred["pred_scores"], gt_boxes=gt)
        img = viz.draw_image(frame.image, frame.calib, points=fp.fov, boxes=pred["pred_boxes"],
                             scores=pred["pred_scores"], gt_boxes=gt)
        # everything computed: now the files, each atomic; the results file last (eval reads it)
        viz.save_png(os.path.join(self.root, "vis", f"{fid}_bev.png"), bev)
        viz.save_png(os.path.join(self.root, "vis", f"{fid}_image.png"), img)
        if self.data is None:
            self.write_gt(fid, frame)
        write_kitti_result(os.path.join(self.root, "data", f"{fid}.txt"), pred, frame.calib, frame.image.shape[:2])
        scores = [float(s) for s in pred["pred_scores"]]
        return {"boxes": len(scores), "gt": 0 if gt is None else int(len(gt)),
                "max_score": max(scores) if scores else None}


def add_frame_arguments(p):
    """--data, --split | --frames, --synthetic, --seed (the frames; `frame_ids` reads them)."""
    p.add_argument("--data", default=None, help="KITTI folder holding training/ (default: synthetic frames)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--split", default=None, metavar="NAME",
                   help="with --data: the frames of DIR/ImageSets/NAME.txt (default: val.txt when it exists, "
                        "else every velodyne file)")
    g.add_argument("--frames", default=None, metavar="IDS", help="with --data: comma-separated frame ids")
    p.add_argument("--synthetic", type=int, default=None, metavar="N",
                   help="without --data: N synthetic frames (default 2)")
    p.add_argument("--seed", type=int, default=0,
                   help="synthetic scene stream and test-time discard seed (default 0)")


def add_model_arguments(p):
    """--cfg, --ckpt, --weights-seed, --score-thresh, --views (the detector; `load_weights` reads them)."""
    p.add_argument("--cfg", default="tiny", help="config name (tiny, paper, released) or YAML path (default tiny)")
    p.add_argument("--ckpt", default=None,
                   help="weights: a cmfiou-ref .npz checkpoint, an upstream .pth, or 'seeded' (the config's "
                        "seeded, untrained weights); default: the weights bundled for the config (tiny: "
                        "trained on synthetic scenes, cmfiou_ref/weights), else seeded")
    p.add_argument("--weights-seed", type=int, default=0, help="seed of the seeded weights (default 0)")
    p.add_argument("--score-thresh", type=float, default=None, metavar="T",
                   help="score threshold (default: the config's POST_PROCESSING.SCORE_THRESH; 0 keeps every "
                        "box NMS keeps)")
    p.add_argument("--views", action="store_true",
                   help="run the config's ROT_NUM test-time views (DATA_CONFIG.X_TRANS, upstream's test-time "
                        "augmentation; about ROT_NUM times the work)")


def add_arguments(p):
    from .. import executor

    add_frame_arguments(p)
    add_model_arguments(p)
    p.add_argument("--out", default="detect_out", help="output folder (default ./detect_out)")
    executor.add_arguments(p)


def frame_ids(args, command: str = NAME) -> list:
    """The frame ids of the add_frame_arguments flags (module docstring); errors start with `command`."""
    from ..data import kitti

    if args.data is None:
        if args.split or args.frames:
            raise ValueError(f"{command}: --split / --frames need --data (synthetic frames: --synthetic N)")
        n = 2 if args.synthetic is None else args.synthetic
        if n < 1:
            raise ValueError(f"{command}: --synthetic must be >= 1, got {n}")
        return [f"{i:06d}" for i in range(n)]
    if args.synthetic is not None:
        raise ValueError(f"{command}: --synthetic is for runs without --data")
    if not os.path.isdir(os.path.join(args.data, "training")):
        raise FileNotFoundError(f"{command}: {os.path.join(args.data, 'training')}: no such folder "
                                "(--data is the folder holding training/)")
    if args.frames:
        ids = [s.strip() for s in args.frames.split(",") if s.strip()]
        if not ids:
            raise ValueError(f"{command}: --frames: no frame ids in {args.frames!r}")
        return ids
    split = os.path.join(args.data, "ImageSets", f"{args.split or 'val'}.txt")
    if args.split or os.path.exists(split):
        return kitti.read_split(split)  # FileNotFoundError names a missing --split file
    vdir = os.path.join(args.data, "training", "velodyne")
    if not os.path.isdir(vdir):
        raise FileNotFoundError(f"{command}: {vdir}: no such folder")
    return sorted(f[:-4] for f in os.listdir(vdir) if f.endswith(".bin"))


def load_weights(args, command: str = NAME):
    """(det, cfg_arg, ckpt) of the add_model_arguments flags: --score-thresh checked, the detector
    loaded and verified (before anything is written: a bad checkpoint leaves --out untouched), and
    the untrained-weights warning printed on stderr when its weights are untrained."""
    from ..detect import SEEDED, UNTRAINED_WARNING, load_detector, resolve_checkpoint, weights_info
    from ..models.config import CONFIG_NAMES

    if args.score_thresh is not None and not 0.0 <= args.score_thresh <= 1.0:
        raise ValueError(f"{command}: --score-thresh must be in [0, 1], got {args.score_thresh}")
    cfg_arg = args.cfg if args.cfg in CONFIG_NAMES else os.path.abspath(args.cfg)
    # None: the config's bundled weights when it has them; an absolute path either way, for the jobs
    ckpt = resolve_checkpoint(cfg_arg, args.ckpt if args.ckpt in (None, SEEDED) else os.path.abspath(args.ckpt))
    det = load_detector(cfg_arg, ckpt or SEEDED, seed=args.weights_seed)
    if not weights_info(det).trained:
        if ckpt is not None:
            what = f"{ckpt} records no training (epoch 0, iteration 0)"
        else:
            what = "--ckpt seeded" if args.ckpt == SEEDED else "no --ckpt given and no bundled weights for this config"
        print(f"cmfiou-ref {command}: WARNING: {what}: {UNTRAINED_WARNING}", file=sys.stderr, flush=True)
    return det, cfg_arg, ckpt


def run(args) -> int:
    from .. import executor
    from ..data import kitti
    from ..detect import config_name, weights_info

    ids = frame_ids(args)
    det, cfg_arg, ckpt = load_weights(args)
    w = weights_info(det)
    job = DetectJob(root=os.path.abspath(args.out), cfg=cfg_arg, ckpt=ckpt,
                    data=os.path.abspath(args.data) if args.data else None, seed=args.seed,
                    weights_seed=args.weights_seed, score_thresh=args.score_thresh, views=args.views)
    job.use_detector(det)
    report = executor.run_frames(job, ids, args)
    done = [f for f in ids if f in report.records]
    frames_file = os.path.join(args.out, "frames.txt")
    kitti.write_split(frames_file, done)  # the aggregate, in frame-id order: eval's --split
    boxes = sum(b for b in report.stats("boxes") if b is not None)
    source = f"{args.data}" if args.data else f"{len(ids)} synthetic frames (seed {args.seed})"
    weights = w.path if w.path else f"seeded (seed {args.weights_seed}, UNTRAINED)"
    print(f"cmfiou-ref detect: {len(report.records)} of {len(ids)} frames of {source}, config "
          f"{config_name(det.cfg)}, weights {weights}: {boxes} boxes [{report.summary()}]")
    print(f"  wrote {os.path.join(args.out, 'data')}/<id>.txt (KITTI results) and "
          f"{os.path.join(args.out, 'vis')}/<id>_bev.png, <id>_image.png")
    gt_dir = os.path.join(args.data, "training", "label_2") if args.data else os.path.join(args.out, "label_2")
    print(f"  evaluate: cmfiou-ref eval --gt-dir {gt_dir} --pred-dir {os.path.join(args.out, 'data')} "
          f"--split {frames_file} --out {os.path.join(args.out, 'eval.json')}")
    return report.exit_status
