"""`cmfiou-ref eval-robustness [--data DIR [--split NAME | --frames IDS]] [--synthetic N --seed S]
[--cfg CFG] [--ckpt FILE] [--out DIR] [--levels KIND=L1,L2 ...] [--point-sigma M] [--depth-sigma M]
[--executor serial|local|dask ...]`: the paper's robustness tables (sensor noise, calibration error,
depth noise; cmfiou_ref.robustness) on KITTI or synthetic frames.

Settings: `clean`, then every level of every perturbation (default the paper's: point_noise
alpha_s = 0.01, 0.05, 0.1; rotate_pseudo alpha_c = 0.5, 1, 2 degrees; depth_noise 0.3). `--levels`
names the perturbations to run and their levels, e.g. `--levels point_noise=0.05 rotate_pseudo=1,2`
(a perturbation not named is not run; the clean setting always is). Frames as `cmfiou-ref detect`.

One executor task per (setting, frame), id `<setting>/<frame id>` (serial by default; resumable
through the manifest OUT/.cmfiou_manifest/eval-robustness.jsonl). Each task: the frame (read or
synthesized) -> robustness.perturbed_points (the perturbation at its place in the pipeline, drawn from
robustness.perturbation_rng(--seed, frame, perturbation)) -> frames.frame_to_sample (test-time discard
from frames.frame_rng(--seed, frame), the same in every setting) -> detect_frame -> the KITTI results
file. Under --out (default ./robustness_out):
    <setting>/data/<id>.txt   KITTI results of the frame under the setting
    label_2/<id>.txt          synthetic frames only: their ground truth (written by the clean task; objects
                              outside the config's range as DontCare, as `detect` writes it)
    <setting>/eval.json       the setting's full KITTI evaluation (what `cmfiou-ref eval` writes)
    frames.txt                the frames evaluated: those that finished in every setting
    robustness.json           per setting: perturbation, level, sigma, 3D AP R40 moderate per class,
                              mAP, Dec. (clean mAP - mAP); the config, weights, frames, failures
    robustness.md             the table: one row per setting, a column per class, mAP, Dec.
    robustness.png            AP vs level, one panel per perturbation
Every file is written atomically. A task that fails is listed by its id (setting/frame) at the end and
the command exits 1; its frame is left out of every setting's AP (the settings are compared on the
same frames). Without --ckpt the weights are the config's seeded, UNTRAINED weights: the same warning
line as `detect` says so (their AP is about 0).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from ..robustness import DEPTH_SIGMA, POINT_SIGMA
from .detect import DetectJob

NAME = "eval-robustness"
HELP = ("the paper's robustness tables: KITTI 3D AP under point noise, pseudo-point rotation (calibration "
        "error) and depth noise, per level -> JSON, Markdown table, PNG")


@dataclass
class RobustnessJob(DetectJob):
    """One (setting, frame) task, id '<setting>/<frame id>' (module docstring). DetectJob's frame
    loading, detector and prediction, with the setting's perturbation in between."""

    point_sigma: float = POINT_SIGMA
    depth_sigma: float = DEPTH_SIGMA
    name: str = NAME

    def __post_init__(self):
        super().__post_init__()
        # the sigmas change the outputs of the noise settings (a setting's name holds only its level)
        self.params = {**self.params, "point_sigma": float(self.point_sigma), "depth_sigma": float(self.depth_sigma),
                       "perturbations": 1}
        self._cache = None

    def __getstate__(self):
        state = super().__getstate__()
        state["_cache"] = None
        return state

    @staticmethod
    def split_task(task: str):
        setting, sep, fid = str(task).partition("/")
        if not sep or not setting or not fid:
            raise ValueError(f"task id: expected '<setting>/<frame id>', got {task!r}")
        return setting, fid

    def inputs(self, task: str) -> list:
        return super().inputs(self.split_task(task)[1])

    def outputs(self, task: str) -> list:
        setting, fid = self.split_task(task)
        out = [os.path.join(setting, "data", f"{fid}.txt")]
        if self.data is None and setting == "clean":
            out.append(os.path.join("label_2", f"{fid}.txt"))
        return out

    def _frame(self, fid: str, need_points: bool):
        """(frame, clean FramePoints or None), kept for the next task: tasks run frame by frame, so a
        frame is read (or synthesized) and completed once for all its settings in one process."""
        from ..data.dataset import frame_points

        if self._cache is None or self._cache[0] != fid:
            self._cache = [fid, self.load_frame(fid), None]
        if need_points and self._cache[2] is None:
            self._cache[2] = frame_points(self._cache[1])
        return self._cache[1], self._cache[2]

    def __call__(self, task: str) -> dict:
        from .. import robustness
        from ..data import kitti
        from ..detect import write_kitti_result

        name, fid = self.split_task(task)
        setting = robustness.setting_from_name(name, self.point_sigma, self.depth_sigma)
        frame, clean = self._frame(fid, need_points=setting.kind != "point_noise")
        rng = None if setting.kind is None else robustness.perturbation_rng(self.seed, fid, setting.kind)
        seen, fp = robustness.perturbed_points(frame, setting, rng, points=clean)
        _, pred = self.predict(fid, seen, fp)
        if self.data is None and setting.kind is None:
            self.write_gt(fid, frame)
        write_kitti_result(os.path.join(self.root, name, "data", f"{fid}.txt"), pred, frame.calib,
                           frame.image.shape[:2])
        scores = [float(s) for s in pred["pred_scores"]]
        return {"boxes": len(scores), "max_score": max(scores) if scores else None}


def add_arguments(p):
    from .. import executor, robustness
    from . import detect

    detect.add_frame_arguments(p)
    detect.add_model_arguments(p)
    levels = " ".join(f"{k}={','.join(f'{v:g}' for v in vs)}" for k, vs in robustness.PAPER_LEVELS.items())
    p.add_argument("--levels", nargs="+", default=None, metavar="KIND=L1,L2",
                   help="the perturbations to run and their levels: ratios in (0, 1] for point_noise and "
                        f"depth_noise, degrees for rotate_pseudo (default the paper's: {levels})")
    p.add_argument("--point-sigma", type=float, default=robustness.POINT_SIGMA, metavar="M",
                   help=f"point_noise: std of the x, y, z offsets, metres (default {robustness.POINT_SIGMA:g}; "
                        "the paper gives none)")
    p.add_argument("--depth-sigma", type=float, default=robustness.DEPTH_SIGMA, metavar="M",
                   help=f"depth_noise: std of the depth offsets, metres (default {robustness.DEPTH_SIGMA:g}; "
                        "the paper gives none)")
    p.add_argument("--out", default="robustness_out", help="output folder (default ./robustness_out)")
    executor.add_arguments(p)


def _check_labels(gt_dir: str, ids) -> None:
    for fid in ids:
        path = os.path.join(gt_dir, f"{fid}.txt")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{NAME}: {path}: no label file for frame {fid} (the AP needs the ground truth)")


def run(args) -> int:
    import json

    from .. import executor, robustness
    from ..checks import check_scalar
    from ..data import kitti
    from ..detect import config_name, weights_info
    from ..eval.kitti_eval import CLASSES
    from ..npz import atomic_write_text
    from . import detect

    ids = detect.frame_ids(args, NAME)
    levels = robustness.parse_levels(args.levels) if args.levels else None
    for flag, v in (("--point-sigma", args.point_sigma), ("--depth-sigma", args.depth_sigma)):
        check_scalar(flag, v, low=0.0)
    settings = robustness.make_settings(levels, args.point_sigma, args.depth_sigma)
    out = os.path.abspath(args.out)
    data = os.path.abspath(args.data) if args.data else None
    gt_dir = os.path.join(data, "training", "label_2") if data else os.path.join(out, "label_2")
    if data:
        _check_labels(gt_dir, ids)
    det, cfg_arg, ckpt = detect.load_weights(args, NAME)  # before anything is written
    w = weights_info(det)
    classes = [c for c in det.cfg["CLASS_NAMES"] if c in CLASSES]
    if not classes:
        raise ValueError(f"{NAME}: the config's CLASS_NAMES {list(det.cfg['CLASS_NAMES'])} hold none of {CLASSES}")
    job = RobustnessJob(root=out, cfg=cfg_arg, ckpt=ckpt, data=data,
                        seed=args.seed, weights_seed=args.weights_seed, score_thresh=args.score_thresh,
                        views=args.views, point_sigma=args.point_sigma, depth_sigma=args.depth_sigma)
    job.use_detector(det)
    # frame-major: the serial executor (and each worker) then reads / completes a frame once (job cache)
    tasks = [f"{s.name}/{fid}" for fid in ids for s in settings]
    report = executor.run_frames(job, tasks, args)
    done = [fid for fid in ids if all(f"{s.name}/{fid}" in report.records for s in settings)]
    source = args.data if args.data else f"{len(ids)} synthetic frames (seed {args.seed})"
    weights = w.path if w.path else f"seeded (seed {args.weights_seed}, UNTRAINED)"
    print(f"cmfiou-ref {NAME}: {len(done)} of {len(ids)} frames of {source} finished in all {len(settings)} "
          f"settings, config {config_name(det.cfg)}, weights {weights} [{report.summary()}]")
    if not done:
        print(f"cmfiou-ref {NAME}: no frame finished in every setting: nothing to evaluate")
        return 1
    aps = []
    for s in settings:
        ap, full = robustness.setting_ap(gt_dir, os.path.join(out, s.name, "data"), done, classes)
        atomic_write_text(os.path.join(out, s.name, "eval.json"), json.dumps(full, indent=1, sort_keys=True) + "\n")
        aps.append(ap)
    rows = robustness.summarize(settings, aps)
    kitti.write_split(os.path.join(out, "frames.txt"), done)
    title = (f"3D AP R40, moderate ({len(done)} frames of {source}; config {config_name(det.cfg)}, "
             f"weights {weights})")
    table = robustness.table_markdown(rows, classes, title)
    summary = {"metric": "3D AP R40, moderate difficulty, standard overlaps (Car 0.7, Pedestrian 0.5, Cyclist 0.5)",
               "classes": classes, "config": config_name(det.cfg),
               "weights": {"source": w.source, "path": w.path, "sha256": w.sha256, "seed": w.seed,
                           "trained": w.trained},
               "data": data, "seed": args.seed,
               "point_sigma": args.point_sigma, "depth_sigma": args.depth_sigma,
               "frames": done, "failed": report.failed, "settings": rows}
    atomic_write_text(os.path.join(out, "robustness.json"), json.dumps(summary, indent=1, sort_keys=True) + "\n")
    atomic_write_text(os.path.join(out, "robustness.md"), table)
    robustness.plot_png(os.path.join(out, "robustness.png"), rows, classes)
    print(table, end="")
    print(f"  wrote {os.path.join(args.out, 'robustness.json')}, robustness.md, robustness.png and "
          f"<setting>/data/<id>.txt, <setting>/eval.json")
    return report.exit_status
