"""Training as a library: `train(TrainConfig(...))`, a resumable loop whose resumed run is bit-identical.

One step (OpenPCDet's train_one_epoch / model_fn, upstream_spec.md §9):

    samples   = [dataset frame i of epoch e for i in the epoch's order]   (data.dataset.KittiDataset,
                 training: GT sampling, local noise, world rotation / flip / scaling, random pseudo discard)
    batch     = models.detector.make_batch(samples)
    det.zero_grad(); out, runs = det.forward(batch, True, rng=model_rng)     (BN in training mode)
    loss, terms, d_out = det.get_training_loss(out, runs); det.backward(d_out, runs)
    opt.step()              (train.optim.AdamOneCycle: OneCycle lr / beta1 of the iteration, gradient
                             clipping at OPTIMIZATION.GRAD_NORM_CLIP, Adam with true weight decay)
    det.update_global_step()

The schedule's total is epochs x steps_per_epoch, steps_per_epoch = ceil(train frames / batch size)
(the last batch of an epoch is smaller, as a DataLoader without drop_last). `max_steps` stops a run
early (after that many iterations in all, counted over every resume) without changing the schedule,
so a run trained in pieces equals one trained at once.

Two-phase training: `stage="dense_head"` (`--stage dense_head`) builds and trains the first stage alone
(models.build_detector to_stage: backbones, BEV, RPN; the RPN loss only; its checkpoints hold exactly
those keys, its epoch evaluation scores the dense head's boxes). `pretrained=CKPT` (`--pretrained`,
OpenPCDet's --pretrained_model) then initialises a whole detector from the checkpoint's arrays that it
has (`load_pretrained`: same config, same shapes; the RoI head keeps its seeded values; the optimiser,
schedule and Generators start afresh; run.json records the file and its sha256, and a resume must
match them). Why: on `tiny` a first-stage step costs about a fifth of a whole-detector step, and with
the whole detector from the start the RoI head's losses (rcnn gradients 10^3 to 10^4 times the RPN's at
initialisation, clipped together at GRAD_NORM_CLIP) dominate the shared backbone's updates, so the RPN
learns slowly and the RoI head trains on poor proposals.

Frames: `data` = a KITTI tree (DIR/training/..., DIR/ImageSets/train.txt and, for the evaluation,
val.txt), or `synthetic` = N: the built-in generator (data.synthetic) writes a KITTI tree into
RUN_DIR/synthetic/: train ids 000000..N-1 are frames 0..N-1 of scene stream `seed`, val ids N..N+V-1
are frames 0..V-1 of stream seed + VAL_STREAM_OFFSET (disjoint streams; every frame deterministic from
its (stream, index)). The point pipeline's output of a frame (FOV crop, depth completion, pseudo
points: data.dataset.frame_points, 0.2-0.3 s a frame) is deterministic and is cached in memory within a
run (default for synthetic runs; `cache_points`). `max_points` / `max_points_mm` keep a fixed random
subset of each frame's raw / pseudo points (a CI knob: smaller steps), train and val alike.

Augmentations (DATA_CONFIG.DATA_AUGMENTOR, in upstream order) are those data.dataset.KittiDataset
applies with its fixed parameters: gt_sampling (the database is built from the train frames once and
kept in RUN_DIR/gt_database.npz; entries below PREPARE.filter_by_min_points dropped; boxes keep the
database z: no road plane), random_local_noise (the points inside each box move with it: no
EXTRA_WIDTH), random_world_rotation / _flip / _scaling. A config
whose values for these differ from the dataset's, or that disables one of the last four, is refused
(InputError naming the key) rather than trained differently; da_sampling, random_local_trans and
random_local_pyramid_aug are not implemented and are skipped (listed in run.json and printed).

Run directory (RUN_DIR):
    run.json                   what the run is (settings, config, frame ids); a resume must match it
    log.jsonl                  one JSON line per iteration: step (1-based), epoch (1-based), frames,
                               lr, beta1, grad_norm and every loss term (repr floats: exact); no times
    checkpoint_latest.npz      train.checkpoint format: params, optimiser, model Generator, and in
                               extra.train the loop state (epoch, step_in_epoch, log_bytes, log_lines);
                               header config = detect.config_dict(cfg), epoch = completed epochs
    checkpoint_epoch_<k>.npz   the same at the end of epoch k (1-based)
    model_epoch_<k>.npz        the weights evaluated at the end of epoch k (precise_bn > 0): epoch k's
                               parameters with BN statistics recomputed over precise_bn training batches
                               (train.precise_bn; dataset epochs 1_000_000 + k, never trained on); no
                               optimiser state; what `detect --ckpt` and the bundle should load: the
                               momentum-0.01 running statistics of a short CPU run lag far behind the
                               weights (tiny first stage after 600 iterations, val Car BEV AP R40 moderate
                               0.0 with the running statistics, 13.5 recalibrated)
    eval_epoch_<k>.json        KITTI AP at the end of epoch k on the val frames: eval.kitti_eval
                               result_dict, the JSON `cmfiou-ref eval --out` writes
    eval_epoch_<k>/<id>.txt    the val predictions (KITTI results files, what `cmfiou-ref eval
                               --pred-dir` reads) and eval_epoch_<k>/label_2/<id>.txt the GT they were
                               evaluated on (--gt-dir): the tree's labels with the objects outside the
                               config's range as DontCare (detect.labels_in_range)
    loss.png                   loss (per step and a running mean, log scale) and lr against the step
    gt_database.npz            the GT-sampling database (when gt_sampling is on)
    synthetic/                 the generated KITTI tree (synthetic runs)
A checkpoint is written every `steps_per_ckpt` iterations, at each epoch end (the epoch file, then
its copy as latest: two file writes) and when `max_steps` stops the run; every file is written
atomically (temporary file and rename), the PNG and the eval JSON too; the curve is redrawn at every
checkpoint. Temporary files a killed run left are removed on resume.

Exact resume (`resume=True`): restores parameters (BN statistics and global_step included), the
optimiser state and the model Generator from checkpoint_latest.npz, truncates log.jsonl to the
checkpoint's log_bytes (the lines a killed run wrote after its last checkpoint are rewritten
identically) and continues at (epoch, step_in_epoch); an epoch evaluation the killed run did not finish
is redone from checkpoint_epoch_<k>.npz. Without a checkpoint it starts over. The other randomness is a
function of the run seed and position, not state:

    stream (numpy SeedSequence entropy)     what
    [seed, e, 0, 1]                         the order of the train frames in epoch e (0-based)
    [seed, 0, 0, 2]                         the model Generator (layer discard, RoI sampling, dropout ...),
                                            its state saved in every checkpoint
    [seed, e, i] (KittiDataset)             the augmentation and discard of train frame i in epoch e
    [seed, e, i, a, 3]                      replacement a of train frame i when no GT box survives
                                            (upstream draws another frame at random)
    [seed, key, 0, 4]                       the max_points subset of frame id `key`
    [seed, key, 0, 5]                       the evaluation forward of val frame `key` (small-RoI draws)
    frames.frame_rng(seed, id)              the test-time pseudo discard of val frames (as detect --seed)
    build_detector(cfg, seed)               the initial weights

The lengths / markers keep these apart from each other and from data.synthetic ([s, i]) and
frames.frame_rng ([seed, key, 1]). Kernels are bit-identical across thread counts, so a resumed run
reproduces the uninterrupted run's parameters, optimiser state, log and checkpoints byte for byte.

Test-only hook: the environment variable CMFIOU_TRAIN_KILL = "<point>@<iteration>" makes the process
SIGKILL itself (tests/test_train.py): after_step (after the optimiser step of that iteration, before its
log line), after_log (after its log line), ckpt_rename (while writing a checkpoint at that iteration: the
temporary file is complete, the rename not done), between_ckpts (at an epoch end: after
checkpoint_epoch_<k>.npz, before checkpoint_latest.npz), before_eval (at an epoch end: after both
checkpoints, before the evaluation).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import time
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from ..checks import InputError
from ..data.dataset import KittiDataset, label_boxes
from ..npz import atomic_write_bytes, atomic_write_text, load_npz, save_npz, sha256_file

RUN_FORMAT = "cmfiou-ref-train-run"
RUN_FORMAT_VERSION = 1
RUN_FILE = "run.json"
LOG_FILE = "log.jsonl"
LATEST = "checkpoint_latest.npz"
CURVE_FILE = "loss.png"
DATABASE_FILE = "gt_database.npz"
SYNTHETIC_DIR = "synthetic"
GT_DIR = "label_2"  # in each eval_epoch_<k>/: the GT the epoch was evaluated on (detect.labels_in_range)
VAL_STREAM_OFFSET = 1_000_000
TEST_STREAM_OFFSET = 2_000_000  # held-out test scenes (bundled model card, ablations): never trained on
KILL_ENV = "CMFIOU_TRAIN_KILL"
KILL_POINTS = ("after_step", "after_log", "ckpt_rename", "between_ckpts", "before_eval")
MAX_REPLACEMENTS = 20

# KittiDataset's fixed augmentation parameters (data.dataset / data.augment defaults), which a config
# must agree with: upstream's released values.
_QUARTER_PI = math.pi / 4
_DATASET_AUG = {
    "random_world_rotation": {"WORLD_ROT_ANGLE": [-_QUARTER_PI, _QUARTER_PI]},
    "random_world_flip": {"ALONG_AXIS_LIST": ["x"]},
    "random_world_scaling": {"WORLD_SCALE_RANGE": [0.95, 1.05]},
    "random_local_noise": {"LOCAL_ROT_RANGE": [-_QUARTER_PI, _QUARTER_PI], "TRANSLATION_STD": [1.0, 1.0, 0.5],
                           "GLOBAL_ROT_RANGE": [0.0, 0.0]},
}
_GT_SAMPLING_GROUPS = {"Car": 10, "Pedestrian": 10, "Cyclist": 10}  # data.augment.gt_sampling's default
_NOT_IMPLEMENTED_AUG = ("da_sampling", "random_local_trans", "random_local_pyramid_aug")

# Settings a resume must share with the run it continues (max_steps, progress, cache_points and
# steps_per_ckpt change when and how it runs, not what it computes).
_RUN_FIELDS = ("data", "synthetic", "val", "epochs", "batch_size", "seed", "max_points", "max_points_mm",
               "val_views", "dtype", "stage", "pretrained", "precise_bn")
PRECISE_BN_BATCHES = 16  # TrainConfig.precise_bn's default: training batches per epoch-end recalibration
_PRECISE_BN_EPOCH = 1_000_000  # the dataset epochs of the recalibration batches: never a training epoch
STAGES = ("dense_head",)  # TrainConfig.stage: the stage a first-stage run ends at (models.build_detector to_stage)


@dataclasses.dataclass
class TrainConfig:
    """What to train and where (module docstring). None means: the config's value / the default."""

    out: str                              # RUN_DIR
    cfg: str = "tiny"                     # config name (tiny, paper, released) or YAML path
    data: Optional[str] = None            # KITTI tree (training/, ImageSets/train.txt [val.txt])
    synthetic: Optional[int] = None       # N synthetic train frames instead of data
    val: int = 2                          # synthetic val frames (0: no evaluation)
    epochs: Optional[int] = None          # default OPTIMIZATION.NUM_EPOCHS
    batch_size: Optional[int] = None      # default OPTIMIZATION.BATCH_SIZE_PER_GPU
    seed: int = 0                         # the run seed (weights, data order, augmentation, ...)
    steps_per_ckpt: int = 50              # K: a checkpoint every K iterations
    max_steps: Optional[int] = None       # stop once this many iterations are done (over all resumes)
    progress: bool = True                 # tqdm progress bar
    max_points: Optional[int] = None      # keep at most this many raw points per frame (CI knob)
    max_points_mm: Optional[int] = None   # ... and pseudo points
    cache_points: Optional[bool] = None   # cache each frame's points in memory (default: synthetic runs)
    val_views: bool = False               # evaluate with the ROT_NUM test-time views (detect --views)
    dtype: str = "float32"                # parameter dtype: float32 or float64
    stage: Optional[str] = None           # "dense_head": train the first stage alone (None: the whole detector)
    pretrained: Optional[str] = None      # a checkpoint whose parameters (those the detector has) initialise it
    precise_bn: int = PRECISE_BN_BATCHES  # batches of the epoch-end BN recalibration (0: running statistics)

    def checked(self) -> "TrainConfig":
        """A copy with paths made absolute; InputError naming the field for a bad value."""
        c = dataclasses.replace(self)
        if not isinstance(c.out, (str, os.PathLike)) or not os.fspath(c.out):
            raise InputError(f"out: expected a run directory path, got {c.out!r}")
        c.out = os.path.abspath(os.fspath(c.out))
        if (c.data is None) == (c.synthetic is None):
            raise InputError("data / synthetic: give exactly one of a KITTI tree (--data DIR) and a number of "
                             "synthetic frames (--synthetic N)")
        if c.data is not None:
            c.data = os.path.abspath(os.fspath(c.data))
            c.val = 0  # the val frames of a KITTI tree are its ImageSets/val.txt
        for name, low in (("synthetic", 1), ("val", 0), ("epochs", 1), ("batch_size", 1), ("steps_per_ckpt", 1),
                          ("max_steps", 1), ("max_points", 1), ("max_points_mm", 1), ("seed", 0),
                          ("precise_bn", 0)):
            v = getattr(c, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise InputError(f"{name}: expected an integer >= {low}, got {v!r}")
            setattr(c, name, int(v))
        if c.dtype not in ("float32", "float64"):
            raise InputError(f"dtype: expected 'float32' or 'float64', got {c.dtype!r}")
        if c.stage is not None and c.stage not in STAGES:
            raise InputError(f"stage: expected one of {', '.join(STAGES)} (or None: the whole detector), got {c.stage!r}")
        if c.pretrained is not None:
            c.pretrained = os.path.abspath(os.fspath(c.pretrained))
            if not os.path.isfile(c.pretrained):
                raise FileNotFoundError(f"pretrained: {c.pretrained}: no such checkpoint file")
        return c


class TrainResult(NamedTuple):
    """What `train` did."""

    run_dir: str
    iteration: int            # iterations done in all (over every resume)
    epochs_done: int          # completed epochs
    total_steps: int          # the schedule's length (epochs x steps_per_epoch)
    finished: bool            # every epoch done (False: stopped by max_steps)
    checkpoint: Optional[str]  # the newest checkpoint
    steps_run: int            # iterations run by this call
    seconds_per_step: float   # mean wall time of this call's iterations (nan if none)
    frames_per_second: float  # train frames / s over this call's iterations (nan if none)
    last_loss: Optional[float]


# ----------------------------------------------------------------------------------------------
# the test-only kill hook


def _kill_spec():
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return None
    point, sep, it = spec.partition("@")
    if not sep or point not in KILL_POINTS or not it.isdigit():
        raise InputError(f"{KILL_ENV}: expected '<point>@<iteration>' with point in {KILL_POINTS}, got {spec!r}")
    return point, int(it)


def _armed(spec, point: str, iteration: int) -> bool:
    return spec is not None and spec == (point, iteration)


def _sigkill() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


@contextlib.contextmanager
def _killed_before_rename(armed: bool):
    """While armed, the first os.replace (npz.atomic_write_bytes's rename of its complete temporary file)
    kills the process instead: a crash in the middle of a checkpoint write."""
    if not armed:
        yield
        return
    real = os.replace

    def replace(src, dst):  # noqa: ARG001 - the process dies here
        _sigkill()

    os.replace = replace
    try:
        yield
    finally:
        os.replace = real


# ----------------------------------------------------------------------------------------------
# randomness streams (module docstring)


def _frame_key(fid: str) -> int:
    fid = str(fid)
    return int(fid) if fid.isdigit() else int.from_bytes(hashlib.sha256(fid.encode("utf-8")).digest()[:8], "little")


def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    """The order of the n train frames in (0-based) epoch `epoch`."""
    return np.random.default_rng([int(seed), int(epoch), 0, 1]).permutation(int(n))


def model_rng(seed: int) -> np.random.Generator:
    """The training forward's Generator at iteration 0."""
    return np.random.default_rng([int(seed), 0, 0, 2])


def _subsample(raw: np.ndarray, pseudo: np.ndarray, seed: int, fid: str, max_points, max_points_mm):
    if max_points is None and max_points_mm is None:
        return raw, pseudo
    rng = np.random.default_rng([int(seed), _frame_key(fid), 0, 4])
    if max_points is not None and raw.shape[0] > max_points:
        raw = raw[np.sort(rng.choice(raw.shape[0], max_points, replace=False))]
    if max_points_mm is not None and pseudo.shape[0] > max_points_mm:
        pseudo = pseudo[np.sort(rng.choice(pseudo.shape[0], max_points_mm, replace=False))]
    return raw, pseudo


# ----------------------------------------------------------------------------------------------
# config checks


def _close(a, b) -> bool:
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    try:
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    except TypeError:
        return abs(float(a) - float(b)) <= 1e-6


def augmentation_plan(cfg) -> Dict[str, Any]:
    """What the training data pipeline applies for config `cfg` (module docstring).

    Returns {"applied": [names], "skipped": [names not implemented], "gt_sampling": bool,
    "sample_classes": [CLASS_NAMES in SAMPLE_GROUPS], "min_points": {class: n}}; InputError naming the
    key for a value the dataset cannot honour."""
    aug = cfg["DATA_CONFIG"]["DATA_AUGMENTOR"]
    disabled = set(aug.get("DISABLE_AUG_LIST", []))
    entries = {a["NAME"]: a for a in aug["AUG_CONFIG_LIST"] if a["NAME"] not in disabled}
    applied, skipped = [], []
    for name in (a["NAME"] for a in aug["AUG_CONFIG_LIST"]):
        if name in disabled:
            continue
        (skipped if name in _NOT_IMPLEMENTED_AUG else applied).append(name)
    for name, want in _DATASET_AUG.items():
        if name not in entries:
            raise InputError(f"DATA_CONFIG.DATA_AUGMENTOR: {name} is missing or disabled, but data.dataset."
                             "KittiDataset always applies it in training")
        for key, value in want.items():
            got = entries[name].get(key)
            if got is not None and not _close(got, value):
                raise InputError(f"DATA_CONFIG.DATA_AUGMENTOR.{name}.{key}: {got!r} differs from {value!r}, the "
                                 "value data.dataset.KittiDataset applies (other values are not implemented)")
    min_points: Dict[str, int] = {}
    sampled: List[str] = []
    gts = entries.get("gt_sampling")
    if gts is not None:
        classes = set(cfg["CLASS_NAMES"])
        key = "DATA_CONFIG.DATA_AUGMENTOR.gt_sampling"
        for item in gts.get("SAMPLE_GROUPS", []):
            name, count = _name_count(f"{key}.SAMPLE_GROUPS", item)
            if name not in classes:
                continue
            if _GT_SAMPLING_GROUPS.get(name) != count:
                raise InputError(f"{key}.SAMPLE_GROUPS: {item!r}; data.augment.gt_sampling fills each class to "
                                 f"{_GT_SAMPLING_GROUPS} (other counts are not implemented)")
            sampled.append(name)
        for item in gts.get("PREPARE", {}).get("filter_by_min_points", []):
            name, count = _name_count(f"{key}.PREPARE.filter_by_min_points", item)
            min_points[name] = count
    return {"applied": applied, "skipped": skipped, "gt_sampling": gts is not None and bool(sampled),
            "sample_classes": sampled, "min_points": min_points}


def _name_count(key: str, item) -> tuple:
    """('Car', 10) from 'Car:10'; InputError naming the key otherwise."""
    name, sep, count = str(item).partition(":")
    if not sep or not count.strip().lstrip("-").isdigit():
        raise InputError(f"{key}: expected 'Class:count' entries, got {item!r}")
    return name.strip(), int(count)


# ----------------------------------------------------------------------------------------------
# data


class TrainDataset(KittiDataset):
    """data.dataset.KittiDataset (training) whose point pipeline output is cached per frame and
    optionally subsampled (module docstring); `sample(epoch, index)` replaces a frame left without
    GT boxes, as upstream does."""

    def __init__(self, root: str, ids: Sequence[str], cfg, *, seed: int, max_points=None, max_points_mm=None,
                 cache: bool = True, database=None):
        from ..models.config import derived

        d = derived(cfg)
        super().__init__(root, ids=list(ids), training=True, class_names=cfg["CLASS_NAMES"],
                         point_cloud_range=d["point_cloud_range"], voxel_size=d["voxel_size"],
                         max_points_per_voxel=d["max_points_per_voxel"], max_voxels=d["max_number_of_voxels"]["train"],
                         discard_rate=float(cfg["DATA_CONFIG"]["INPUT_DISCARD_RATE"]), database=database,
                         use_van=bool(cfg["DATA_CONFIG"]["USE_VAN"]), seed=seed)
        self.max_points, self.max_points_mm = max_points, max_points_mm
        self.cache = bool(cache)
        self._cached: Dict[str, tuple] = {}

    def _points(self, frame):
        hit = self._cached.get(frame.frame_id)
        if hit is not None:
            return hit
        fov, raw, pseudo = super()._points(frame)
        raw, pseudo = _subsample(raw, pseudo, self.seed, frame.frame_id, self.max_points, self.max_points_mm)
        out = (fov, raw, pseudo)
        if self.cache:
            for a in out:
                a.setflags(write=False)  # shared by every epoch: nothing downstream may change it
            self._cached[frame.frame_id] = out
        return out

    def sample(self, epoch: int, index: int) -> Dict:
        """Train frame `index` of epoch `epoch` (0-based), or a replacement when no GT box survives."""
        i = int(index)
        for attempt in range(MAX_REPLACEMENTS):
            self.epoch = int(epoch)
            s = self[i]
            if len(s.get("gt_boxes", ())):
                return s
            i = int(np.random.default_rng([self.seed, int(epoch), int(index), attempt, 3]).integers(len(self)))
        raise InputError(f"train frame {self.ids[int(index)]}: no GT box in the point cloud range after "
                         f"{MAX_REPLACEMENTS} replacement draws; check the labels and DATA_CONFIG.POINT_CLOUD_RANGE")


def _database_arrays(db: List[Dict]) -> Dict[str, np.ndarray]:
    arrays = {"names": np.array([e["name"] for e in db], dtype="U32").reshape(-1)}
    for k, e in enumerate(db):
        arrays[f"{k:07d}/box"] = e["box"]
        arrays[f"{k:07d}/points"] = e["points"]
        arrays[f"{k:07d}/points_mm"] = e["points_mm"]
    return arrays


def _database_from_arrays(arrays: Mapping[str, np.ndarray]) -> List[Dict]:
    names = arrays["names"]
    db = []
    for k, name in enumerate(names):
        pts = arrays[f"{k:07d}/points"]
        db.append({"name": str(name), "box": arrays[f"{k:07d}/box"], "points": pts,
                   "points_mm": arrays[f"{k:07d}/points_mm"], "num_points": int(pts.shape[0])})
    return db


def gt_database(ds: TrainDataset, cfg, min_points: Dict[str, int], path: str,
                classes: Optional[Sequence[str]] = None) -> List[Dict]:
    """The GT-sampling database of the train frames (data.augment.build_gt_database): entries of
    `classes` (default CLASS_NAMES; the classes SAMPLE_GROUPS names) with at least
    PREPARE.filter_by_min_points raw points; read from `path` when there, else built and written there
    (atomically)."""
    from ..data.augment import build_gt_database
    from ..frames import read_kitti_frame

    if os.path.exists(path):
        return _database_from_arrays(load_npz(path))
    frames = []
    for fid in ds.ids:
        frame = read_kitti_frame(ds.root, fid, ds.split)
        if frame.labels is None:
            raise FileNotFoundError(f"{ds.path('label_2', fid)}: training needs labels (gt database)")
        _, raw, pseudo = ds._points(frame)
        boxes, names = label_boxes(frame.labels, frame.calib, tuple(cfg["CLASS_NAMES"]), ds.use_van)
        frames.append((raw, pseudo, boxes, names))
    keep = set(cfg["CLASS_NAMES"] if classes is None else classes)
    db = [e for e in build_gt_database(frames) if e["name"] in keep and e["num_points"] >= min_points.get(e["name"], 0)]
    save_npz(path, _database_arrays(db))
    return db


def _ensure_synthetic_tree(root: str, seed: int, n_train: int, n_val: int) -> None:
    """Write the synthetic KITTI tree (module docstring) unless its marker says it is complete."""
    from ..data import kitti
    from ..data.synthetic import generate_frame, write_frame

    marker = os.path.join(root, "synthetic.json")
    want = {"seed": int(seed), "train": int(n_train), "val": int(n_val), "val_stream": int(seed) + VAL_STREAM_OFFSET}
    if os.path.exists(marker):
        with open(marker, encoding="utf-8") as f:
            if json.load(f) == want:
                return
    print(f"cmfiou-ref train: writing {n_train} + {n_val} synthetic frames to {root}", flush=True)
    train_ids = [f"{i:06d}" for i in range(n_train)]
    val_ids = [f"{n_train + j:06d}" for j in range(n_val)]
    for i, fid in enumerate(train_ids):
        write_frame(root, fid, generate_frame(seed, i))
    for j, fid in enumerate(val_ids):
        write_frame(root, fid, generate_frame(seed + VAL_STREAM_OFFSET, j))
    kitti.write_split(os.path.join(root, "ImageSets", "train.txt"), train_ids)
    kitti.write_split(os.path.join(root, "ImageSets", "val.txt"), val_ids)
    atomic_write_text(marker, json.dumps(want, sort_keys=True) + "\n")  # last: the tree is complete


def _split_ids(root: str):
    from ..data import kitti

    if not os.path.isdir(os.path.join(root, "training")):
        raise FileNotFoundError(f"data: {os.path.join(root, 'training')}: no such folder (--data is the KITTI "
                                "folder holding training/ and ImageSets/)")
    train_file = os.path.join(root, "ImageSets", "train.txt")
    if not os.path.isfile(train_file):
        raise FileNotFoundError(f"data: {train_file}: no such file (the train split)")
    train = kitti.read_split(train_file)
    if not train:
        raise InputError(f"data: {train_file} lists no frames")
    val_file = os.path.join(root, "ImageSets", "val.txt")
    val = kitti.read_split(val_file) if os.path.isfile(val_file) else []
    return train, val


# ----------------------------------------------------------------------------------------------
# evaluation


class ValFrames:
    """The val frames of a KITTI tree and their points (frame_points, then the max_points subsets),
    cached when `cache` (the evaluation reruns them every epoch)."""

    def __init__(self, root: str, ids: Sequence[str], seed: int, max_points, max_points_mm, cache: bool):
        self.root, self.ids, self.seed = root, list(ids), int(seed)
        self.max_points, self.max_points_mm, self.cache = max_points, max_points_mm, cache
        self._cached: Dict[str, Any] = {}

    def get(self, fid: str):
        from ..data.dataset import frame_points
        from ..frames import read_kitti_frame

        frame = read_kitti_frame(self.root, fid)
        fp = self._cached.get(fid)
        if fp is None:
            fp = frame_points(frame)
            raw, pseudo = _subsample(fp.raw, fp.pseudo, self.seed, fid, self.max_points, self.max_points_mm)
            fp = fp._replace(raw=raw, pseudo=pseudo)
            if self.cache:
                self._cached[fid] = fp
        return frame, fp


def _eval_classes(cfg) -> List[str]:
    from ..eval.kitti_eval import CLASSES

    return [c for c in cfg["CLASS_NAMES"] if c in CLASSES]


def evaluate_val(det, val: ValFrames, pred_dir: str, out_json: str, *, views: bool = False) -> Dict[str, float]:
    """Detect every val frame (frames.frame_to_sample with frames.frame_rng(seed, id), eval-mode forward
    with the Generator [seed, key, 0, 5], detect.post_process), write the KITTI results files into
    pred_dir, evaluate them against the frames' labels as the detector sees them (detect.labels_in_range:
    objects outside the config's range are DontCare regions; written to pred_dir/label_2, eval's
    --gt-dir) with eval.files + eval.kitti_eval (the metrics of `cmfiou-ref eval`) and write
    result_dict as JSON to out_json (atomic). Returns result_dict."""
    from ..data import kitti
    from ..detect import post_process, write_gt_label, write_kitti_result
    from ..eval.files import load_frames
    from ..eval.kitti_eval import evaluate, result_dict
    from ..frames import frame_rng, frame_to_sample
    from ..models.detector import make_batch, make_view_batch

    names = list(det.cfg["CLASS_NAMES"])
    for fid in val.ids:
        frame, fp = val.get(fid)
        sample = frame_to_sample(det.cfg, frame, frame_rng(val.seed, fid), points=fp, views=views)
        batch = make_view_batch([sample]) if views else make_batch([sample])
        # detect.detect_frame, with an explicit Generator: the RoI head draws in eval too (small RoIs), and
        # its own Generator's state would depend on how many frames this process evaluated before
        rng = np.random.default_rng([val.seed, _frame_key(fid), 0, 5])
        out, _ = det.forward(batch, training=False, rng=rng)
        pred = post_process(det, out)[0]
        pred["pred_names"] = np.array([names[int(i) - 1] for i in pred["pred_labels"]], dtype=str).reshape(-1)
        write_kitti_result(os.path.join(pred_dir, f"{fid}.txt"), pred, frame.calib, frame.image.shape[:2])
        write_gt_label(os.path.join(pred_dir, GT_DIR, f"{fid}.txt"), frame.labels, frame.calib, det.cfg)
    gts, dts = load_frames(os.path.join(pred_dir, GT_DIR), pred_dir, val.ids)
    res = result_dict(evaluate(gts, dts, _eval_classes(det.cfg)))
    kitti.write_split(os.path.join(pred_dir, "frames.txt"), val.ids)  # eval's --split
    atomic_write_text(out_json, json.dumps(res, indent=1, sort_keys=True) + "\n")  # last: the epoch is evaluated
    return res


# ----------------------------------------------------------------------------------------------
# log and curve


def read_log(path: str) -> List[dict]:
    """The records of a log.jsonl (a torn last line, left by a killed run, is ignored)."""
    out = []
    with open(path, "rb") as f:
        for line in f.read().split(b"\n"):
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except ValueError:
                break
    return out


def curve_png(path: str, records: Sequence[dict], size=(760, 460)) -> None:
    """Loss (per step, grey; running mean over ~5 % of the steps, blue; log scale) and lr (red, linear)
    against the step, drawn with OpenCV and written atomically."""
    import cv2

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    steps = np.array([r["step"] for r in records], np.float64)
    loss = np.array([r["loss"] for r in records], np.float64)
    lr = np.array([r["lr"] for r in records], np.float64)
    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    x0, x1 = 70, w - 20
    panels = ((30, int(h * 0.62)), (int(h * 0.62) + 30, h - 35))
    cv2.putText(img, f"training loss (log) and lr, {len(records)} steps", (x0, 18), font, 0.45, black, 1)
    if len(records) == 0:
        ok, buf = cv2.imencode(".png", img)
        atomic_write_bytes(path, buf.tobytes())
        return
    smin, smax = float(steps.min()), float(max(steps.max(), steps.min() + 1))
    xs = lambda s: (x0 + (s - smin) / (smax - smin) * (x1 - x0)).astype(np.int32)  # noqa: E731

    def panel(ys_list, colours, top, bottom, label, log):
        cv2.rectangle(img, (x0, top), (x1, bottom), black, 1)
        vals = [np.log10(np.maximum(y, 1e-12)) if log else y for y in ys_list]
        lo = float(min(v.min() for v in vals))
        hi = float(max(v.max() for v in vals))
        if hi - lo < 1e-12:
            lo, hi = lo - 0.5, hi + 0.5
        for v, col in zip(vals, colours):
            py = (bottom - (v - lo) / (hi - lo) * (bottom - top)).astype(np.int32)
            pts = np.stack([xs(steps), py], axis=1).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, col, 1, cv2.LINE_AA)
        for t, val in ((top, hi), (bottom, lo)):
            txt = f"{10 ** val:.3g}" if log else f"{val:.3g}"
            cv2.putText(img, txt, (4, t + 4), font, 0.35, black, 1)
        cv2.putText(img, label, (x0 + 6, top + 14), font, 0.4, black, 1)

    k = max(1, len(loss) // 20)
    mean = np.convolve(loss, np.ones(k) / k, mode="full")[: len(loss)] / np.minimum(np.arange(1, len(loss) + 1) / k, 1)
    panel([loss, mean], [(170, 170, 170), (200, 90, 20)], panels[0][0], panels[0][1], "loss", True)
    panel([lr], [(40, 40, 220)], panels[1][0], panels[1][1], "lr", False)
    for s in (smin, smax):
        cv2.putText(img, f"{int(s)}", (int(xs(np.array([s]))[0]) - 8, h - 18), font, 0.35, black, 1)
    cv2.putText(img, "step", (w // 2 - 15, h - 5), font, 0.4, black, 1)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def _log_line(record: dict) -> bytes:
    return (json.dumps(record, sort_keys=True, allow_nan=False) + "\n").encode("utf-8")


# ----------------------------------------------------------------------------------------------
# the loop


def _run_record(tc: TrainConfig, cfg_json: dict, plan: dict, train_ids, val_ids, steps_per_epoch: int,
                total: int) -> dict:
    return {"format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION,
            "settings": {k: getattr(tc, k) for k in _RUN_FIELDS}, "config": cfg_json,
            "train_ids": list(train_ids), "val_ids": list(val_ids), "steps_per_epoch": steps_per_epoch,
            "total_steps": total, "augmentations": plan["applied"], "augmentations_skipped": plan["skipped"],
            "pretrained_sha256": sha256_file(tc.pretrained) if tc.pretrained else None}


def load_pretrained(det, path: str, cfg) -> int:
    """Initialise det from the parameters of checkpoint `path` that det has (OpenPCDet's --pretrained_model;
    e.g. a first-stage run's weights for the whole detector): every such key must have det's shape, the
    checkpoint's config must build the same detector, and at least one key must match. Keys det lacks are
    ignored; det's keys the checkpoint lacks keep their seeded values (detect.load_checkpoint_params).
    Returns the number of arrays loaded; CheckpointError naming the file and key otherwise."""
    from ..detect import load_checkpoint_params

    return load_checkpoint_params(det, path, cfg, extra_ok=True, missing_ok=True)[1]


def _check_resumable(run_dir: str, record: dict) -> None:
    path = os.path.join(run_dir, RUN_FILE)
    try:
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"resume: {path}: no such file (nothing to resume in {run_dir})") from None
    except ValueError as e:
        raise InputError(f"resume: {path}: unreadable ({e})") from None
    if not isinstance(old, dict) or old.get("format") != RUN_FORMAT:
        raise InputError(f"resume: {path} is not a cmfiou-ref training run")
    for key in ("settings", "config", "train_ids", "val_ids", "steps_per_epoch", "total_steps", "pretrained_sha256"):
        a, b = old.get(key), record[key]
        if a == b:
            continue
        if key == "settings" and isinstance(a, dict):
            diff = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
            raise InputError(f"resume: {diff[0]} = {b[diff[0]]!r} differs from the run's {a.get(diff[0])!r} "
                             f"({path}); resume with the run's settings")
        if key == "config":
            from ..detect import _first_difference

            d = _first_difference(a, b)
            where = f" at {d[0]}: run {d[1]!r}, now {d[2]!r}" if d else ""
            raise InputError(f"resume: the config differs from the run's ({path}){where}")
        raise InputError(f"resume: {key} differs from the run's ({path})")


def _total_steps_schedule(det, cfg, total: int, steps_per_epoch: int, epochs: int):
    from .optim import AdamOneCycle

    try:
        return AdamOneCycle.from_config(det.params, cfg["OPTIMIZATION"], total)
    except InputError as e:
        raise InputError(f"epochs x steps per epoch = {epochs} x {steps_per_epoch} = {total} iterations: too "
                         f"few for the OneCycle schedule ({e}); train more epochs or frames, or a smaller "
                         "batch size") from None


def _remove_stale_temporaries(run_dir: str) -> None:
    """Temporary files of atomic writes a killed run left behind (npz.atomic_write_bytes names them
    .<name>.<random>.tmp), in RUN_DIR and in its eval_epoch_<k>/ folders."""
    ours = (LATEST, LOG_FILE, CURVE_FILE, DATABASE_FILE, RUN_FILE, "checkpoint_epoch_", "eval_epoch_")
    for f in os.listdir(run_dir):
        path = os.path.join(run_dir, f)
        if f.startswith(".") and f.endswith(".tmp") and any(f[1:].startswith(p) for p in ours):
            os.unlink(path)
        elif f.startswith("eval_epoch_") and os.path.isdir(path):
            for d in (path, os.path.join(path, GT_DIR)):
                for g in os.listdir(d) if os.path.isdir(d) else ():
                    if g.startswith(".") and g.endswith(".tmp"):
                        os.unlink(os.path.join(d, g))


def train(tc: TrainConfig, resume: bool = False) -> TrainResult:
    """Train (or, with resume, continue) the run `tc` describes; see the module docstring.

    Raises InputError / ConfigError / CheckpointError (ValueErrors naming the field, key or file) and
    FileNotFoundError naming a missing input; nothing is written before the settings are checked.
    """
    from tqdm import tqdm

    from ..detect import config_dict, load_detector
    from ..models.config import load_config
    from ..models.detector import build_detector, make_batch
    from .checkpoint import CheckpointError, restore_checkpoint, save_checkpoint

    tc = tc.checked()
    kill = _kill_spec()
    cfg = load_config(tc.cfg)
    cfg_json = config_dict(cfg)
    plan = augmentation_plan(cfg)
    epochs = int(tc.epochs if tc.epochs is not None else cfg["OPTIMIZATION"]["NUM_EPOCHS"])
    B = int(tc.batch_size if tc.batch_size is not None else cfg["OPTIMIZATION"]["BATCH_SIZE_PER_GPU"])
    tc.epochs, tc.batch_size = epochs, B
    run_dir = tc.out
    if tc.synthetic is not None:
        root = os.path.join(run_dir, SYNTHETIC_DIR)
        train_ids = [f"{i:06d}" for i in range(tc.synthetic)]
        val_ids = [f"{tc.synthetic + j:06d}" for j in range(tc.val)]
    else:
        root = tc.data
        train_ids, val_ids = _split_ids(root)
    steps_per_epoch = -(-len(train_ids) // B)
    total = epochs * steps_per_epoch
    record = _run_record(tc, cfg_json, plan, train_ids, val_ids, steps_per_epoch, total)
    det = build_detector(cfg, seed=tc.seed, dtype=np.dtype(tc.dtype), to_stage=tc.stage)
    if tc.pretrained and not resume:  # a resume takes every parameter from its checkpoint
        n_loaded = load_pretrained(det, tc.pretrained, cfg)
        print(f"cmfiou-ref train: {n_loaded} of {len(det.params.names())} parameter arrays from {tc.pretrained}",
              flush=True)
    opt = _total_steps_schedule(det, cfg, total, steps_per_epoch, epochs)  # refuses too short a schedule early
    rng = model_rng(tc.seed)

    run_file = os.path.join(run_dir, RUN_FILE)
    latest = os.path.join(run_dir, LATEST)
    log_path = os.path.join(run_dir, LOG_FILE)
    if resume:
        _check_resumable(run_dir, record)
        _remove_stale_temporaries(run_dir)
    else:
        if os.path.exists(run_file) or os.path.exists(latest):
            raise InputError(f"out: {run_dir} already holds a training run; continue it with resume (--resume) "
                             "or choose another run directory")
        os.makedirs(run_dir, exist_ok=True)
        atomic_write_text(run_file, json.dumps(record, indent=1, sort_keys=True) + "\n")
    if plan["skipped"]:
        print(f"cmfiou-ref train: augmentations not implemented, skipped: {', '.join(plan['skipped'])}", flush=True)

    if tc.synthetic is not None:
        _ensure_synthetic_tree(root, tc.seed, tc.synthetic, tc.val)
    cache = (tc.synthetic is not None) if tc.cache_points is None else bool(tc.cache_points)
    ds = TrainDataset(root, train_ids, cfg, seed=tc.seed, max_points=tc.max_points, max_points_mm=tc.max_points_mm,
                      cache=cache)
    if plan["gt_sampling"]:
        ds.database = gt_database(ds, cfg, plan["min_points"], os.path.join(run_dir, DATABASE_FILE),
                                  plan["sample_classes"])
    val = ValFrames(root, val_ids, tc.seed, tc.max_points, tc.max_points_mm, cache)

    # ---- state: fresh, or the latest checkpoint
    epoch, pos, epochs_done = 0, 0, 0
    log_bytes = log_lines = 0
    last_ckpt_iter = -1
    if resume and os.path.exists(latest):
        ck = restore_checkpoint(latest, det.params, opt, rng)
        st = (ck.header.get("extra") or {}).get("train")
        try:
            epoch, pos = int(st["epoch"]), int(st["step_in_epoch"])
            log_bytes, log_lines = int(st["log_bytes"]), int(st["log_lines"])
        except (TypeError, KeyError, ValueError):
            raise CheckpointError(f"{latest}: no training loop state (extra.train) in the checkpoint") from None
        if not (0 <= epoch <= epochs and 0 <= pos < steps_per_epoch and opt.iteration == epoch * steps_per_epoch + pos):
            raise CheckpointError(f"{latest}: loop state epoch {epoch}, step {pos}, iteration {opt.iteration} does "
                                  f"not fit {epochs} epochs of {steps_per_epoch} steps")
        epochs_done = epoch
        last_ckpt_iter = opt.iteration
    if resume:
        size = os.path.getsize(log_path) if os.path.exists(log_path) else 0
        if size < log_bytes:
            raise CheckpointError(f"{log_path}: {size} bytes, shorter than the {log_bytes} its checkpoint {latest} "
                                  "records: the log was damaged")
        with open(log_path, "ab") as f:
            f.truncate(log_bytes)
        with open(log_path, "rb") as f:
            if f.read().count(b"\n") != log_lines:
                raise CheckpointError(f"{log_path}: its first {log_bytes} bytes do not hold the {log_lines} lines "
                                      f"{latest} records: the log was damaged")
    else:
        atomic_write_bytes(log_path, b"")

    def save(path, armed_rename=False):
        logf.flush()
        os.fsync(logf.fileno())
        extra = {"train": {"epoch": epoch, "step_in_epoch": pos, "log_bytes": log_bytes, "log_lines": log_lines,
                           "steps_per_epoch": steps_per_epoch, "total_steps": total}}
        with _killed_before_rename(armed_rename):
            save_checkpoint(path, det.params, opt, config=cfg_json, epoch=epochs_done, iteration=opt.iteration,
                            rng=rng, extra=extra)

    def eval_model(k):
        """The weights evaluated at epoch k: checkpoint_epoch_<k>.npz with its BN statistics recalibrated
        (train.precise_bn) over tc.precise_bn training batches of dataset epoch _PRECISE_BN_EPOCH + k (never
        a training epoch), written params-only as model_epoch_<k>.npz; the training state is untouched."""
        from .precise_bn import recalibrate

        model = load_detector(cfg, os.path.join(run_dir, f"checkpoint_epoch_{k}.npz"), dtype=np.dtype(tc.dtype),
                              to_stage=tc.stage)
        if not tc.precise_bn:
            return model
        e = _PRECISE_BN_EPOCH + k
        order = epoch_order(tc.seed, e, len(ds))
        picks = [order[j % len(ds)] for j in range(tc.precise_bn * B)]
        batches = (make_batch([ds.sample(e, int(i)) for i in picks[j * B:(j + 1) * B]]) for j in range(tc.precise_bn))
        recalibrate(model, batches, np.random.default_rng([tc.seed, k, 0, 6]))
        save_checkpoint(os.path.join(run_dir, f"model_epoch_{k}.npz"), model.params, config=cfg_json, epoch=k,
                        iteration=k * steps_per_epoch, extra={"precise_bn": {"batches": tc.precise_bn,
                                                                              "batch_size": B, "dataset_epoch": e}})
        return model

    def run_eval(k):
        if not val.ids and not tc.precise_bn:
            return None
        model = eval_model(k)  # model_epoch_<k>.npz also without val frames: the weights to detect with
        if not val.ids:
            return None
        res = evaluate_val(model, val, os.path.join(run_dir, f"eval_epoch_{k}"),
                           os.path.join(run_dir, f"eval_epoch_{k}.json"), views=tc.val_views)
        key = "Car_3d/moderate_R40"
        shown = f"{key} {res[key]:.2f}" if key in res else ", ".join(f"{k2} {v:.2f}" for k2, v in
                                                                     list(res.items())[:1])
        # tqdm.write keeps the progress bar below the line
        tqdm.write(f"cmfiou-ref train: epoch {k} evaluation on {len(val.ids)} val frames: {shown} "
                   f"(eval_epoch_{k}.json)", file=sys.stdout)
        return res

    # an epoch evaluation a killed run did not finish
    for k in range(1, epochs_done + 1):
        missing = (val.ids and not os.path.exists(os.path.join(run_dir, f"eval_epoch_{k}.json"))) or \
            (tc.precise_bn and not os.path.exists(os.path.join(run_dir, f"model_epoch_{k}.npz")))
        if missing and os.path.exists(os.path.join(run_dir, f"checkpoint_epoch_{k}.npz")):
            run_eval(k)

    steps_run, t_steps, frames_done, last_loss = 0, 0.0, 0, None
    logf = open(log_path, "ab")
    bar = tqdm(total=total, initial=opt.iteration, disable=not tc.progress, unit="step", desc="train",
               dynamic_ncols=True, file=sys.stderr)
    stopped = False
    try:
        while epoch < epochs and not stopped:
            order = epoch_order(tc.seed, epoch, len(ds))
            while pos < steps_per_epoch:
                if tc.max_steps is not None and opt.iteration >= tc.max_steps:
                    stopped = True
                    break
                t0 = time.perf_counter()
                idx = order[pos * B:(pos + 1) * B]
                samples = [ds.sample(epoch, int(i)) for i in idx]
                batch = make_batch(samples)
                det.zero_grad()
                out, runs = det.forward(batch, True, rng=rng)
                loss, terms, d_out = det.get_training_loss(out, runs)
                if not math.isfinite(loss):
                    raise InputError(f"iteration {opt.iteration + 1}: the loss is not finite ({terms})")
                det.backward(d_out, runs)
                info = opt.step()
                det.update_global_step()
                pos += 1
                dt = time.perf_counter() - t0
                steps_run, t_steps, frames_done, last_loss = steps_run + 1, t_steps + dt, frames_done + len(idx), loss
                if _armed(kill, "after_step", opt.iteration):
                    _sigkill()
                rec = {"step": opt.iteration, "epoch": epoch + 1, "frames": [s["frame_id"] for s in samples],
                       "lr": info["lr"], "beta1": info["beta1"],
                       "grad_norm": None if math.isnan(info["grad_norm"]) else info["grad_norm"], **terms}
                line = _log_line(rec)
                logf.write(line)
                logf.flush()
                log_bytes, log_lines = log_bytes + len(line), log_lines + 1
                if _armed(kill, "after_log", opt.iteration):
                    _sigkill()
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4g}", lr=f"{info['lr']:.3g}", fps=f"{len(idx) / dt:.2f}")
                if pos < steps_per_epoch and opt.iteration % tc.steps_per_ckpt == 0:
                    save(latest, _armed(kill, "ckpt_rename", opt.iteration))
                    last_ckpt_iter = opt.iteration
                    curve_png(os.path.join(run_dir, CURVE_FILE), read_log(log_path))
            if stopped:
                break
            # epoch end: the epoch's checkpoint, then latest, the curve, the evaluation
            epoch, pos = epoch + 1, 0
            epochs_done = epoch
            epoch_file = os.path.join(run_dir, f"checkpoint_epoch_{epoch}.npz")
            save(epoch_file, _armed(kill, "ckpt_rename", opt.iteration))
            if _armed(kill, "between_ckpts", opt.iteration):
                _sigkill()
            with open(epoch_file, "rb") as f:  # the same state: the same bytes, without serialising twice
                atomic_write_bytes(latest, f.read())
            last_ckpt_iter = opt.iteration
            curve_png(os.path.join(run_dir, CURVE_FILE), read_log(log_path))
            if _armed(kill, "before_eval", opt.iteration):
                _sigkill()
            run_eval(epoch)
        if stopped and last_ckpt_iter != opt.iteration:
            save(latest, _armed(kill, "ckpt_rename", opt.iteration))
            last_ckpt_iter = opt.iteration
        curve_png(os.path.join(run_dir, CURVE_FILE), read_log(log_path))
    finally:
        bar.close()
        logf.close()
    finished = epochs_done >= epochs
    return TrainResult(run_dir, opt.iteration, epochs_done, total, finished,
                       latest if os.path.exists(latest) else None, steps_run,
                       t_steps / steps_run if steps_run else math.nan,
                       frames_done / t_steps if t_steps > 0 else math.nan, last_loss)


__all__ = ["TrainConfig", "TrainResult", "TrainDataset", "ValFrames", "train", "augmentation_plan", "epoch_order",
           "load_pretrained", "STAGES",
           "model_rng", "evaluate_val", "gt_database", "read_log", "curve_png", "RUN_FILE", "LOG_FILE", "LATEST",
           "CURVE_FILE", "SYNTHETIC_DIR", "KILL_ENV", "KILL_POINTS", "VAL_STREAM_OFFSET",
           "TEST_STREAM_OFFSET"]
