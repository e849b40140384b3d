"""Detection as a library: load a detector (seeded or from a checkpoint), detect one frame, write KITTI results.

    det  = load_detector("tiny")            # bundled trained weights; or ckpt="model.npz" / "upstream.pth" / SEEDED
    pred = detect_frame(det, frames.frame_to_sample(det.cfg, frame))
    write_kitti_result("out/data/000000.txt", pred, frame.calib, frame.image.shape[:2])

Weights (`load_detector`):
  * ckpt None: the config's default weights: for `tiny` the trained weights bundled with the package
    (cmfiou_ref.weights: trained on synthetic scenes, model card beside them), for a config without
    bundled weights its seeded initial weights (below). A first-stage detector (to_stage) takes the
    bundled checkpoint's part for its stages.
  * ckpt SEEDED ("seeded"; `--ckpt seeded` in the commands): models.build_detector(cfg, seed): the
    config's seeded initial weights, UNTRAINED (a detector of random weights: its boxes mean nothing).
    `det.weights_info.trained` is False and the callers warn (UntrainedWeightsWarning in the API, a
    warning line in the commands).
  * ckpt "*.npz": a cmfiou-ref checkpoint (train.checkpoint.load_checkpoint: format, header and array
    sha256 verified, pickle-free). When its header stores a config (a config dict, as
    `config_dict(cfg)` gives, or a config name) it must be the detector's: CLASS_NAMES, DATA_CONFIG and
    MODEL are compared key by key (OPTIMIZATION is not: it does not change the detector), and the
    first differing key path is named. Parameters load with Params.load_state_dict(strict=True,
    cast=True): every missing / unexpected key and every wrong shape is named; a float64 checkpoint
    loads into a float32 detector (cast) and back.
  * ckpt "*.pth": an upstream OpenPCDet checkpoint, converted on the fly by the convert-checkpoint
    command (torch.load(weights_only=True), torch needed; sparse-conv layouts settled against this
    detector's own shapes as the --like template); it stores no config to compare.
  Every failure is a ValueError (CheckpointError / NpzFormatError / ConfigError) whose message starts
  with the file's path; nothing is returned half-loaded.

Detection (`detect_frame`): make_batch([sample]) -> Detector.forward(training=False) ->
models.post_processing.post_processing (score threshold, the balanced score, rotated NMS, labels); a
detector built to_stage="dense_head" is post-processed there as a one-stage detector (its docstring).
`score_thresh` overrides POST_PROCESSING.SCORE_THRESH for one call (0 keeps every box NMS keeps: a
way to look at an untrained detector's top boxes).

Results (`write_kitti_result`): one KITTI label_2 line per box, with the score (16 fields, what
eval.files.read_frame and `cmfiou-ref eval` read):
    type      CLASS_NAMES[label - 1]
    truncated 0, occluded 0 (not estimated)
    alpha     rotation_y - atan2(x, z), wrapped to [-pi, pi)
    bbox      the image bounds of the 8 projected corners, clipped to the image (data.calib
              boxes_camera_to_image; meaningful for boxes in front of the camera)
    h w l     box height, width, length (metres)
    x y z     bottom centre in the rectified camera frame (data.calib.boxes_lidar_to_camera)
    rotation_y  -heading - pi/2 wrapped to [-pi, pi)
    score
four decimals (OpenPCDet's results style), written atomically (temporary file + rename). A frame
without boxes gets an empty file (eval reads it as "no detections").
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
import warnings
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from .checks import InputError, check_generator, check_scalar

SEEDED = "seeded"  # load_detector's ckpt (and --ckpt) value for the config's seeded, untrained weights
UNTRAINED_WARNING = ("the detector runs with UNTRAINED weights (the config's seeded initial weights): its boxes "
                     "are not meaningful. Give trained weights with a checkpoint (--ckpt / ckpt=...)")


class UntrainedWeightsWarning(UserWarning):
    """Issued when a detector with untrained (seeded) weights is used through the Python API."""


class WeightsInfo(NamedTuple):
    """Where a detector's weights came from (load_detector sets it as `det.weights_info`)."""

    source: str                  # "seeded", "bundled" (cmfiou_ref.weights), "checkpoint" (.npz) or "upstream" (.pth)
    path: Optional[str]          # the checkpoint file, or None
    sha256: Optional[str]        # the checkpoint file's sha256, or None
    seed: Optional[int]          # the seed of seeded weights, or None
    trained: bool                # False for seeded weights and for a checkpoint that records no training


# ----------------------------------------------------------------------------------------------
# configs


def _as_config(cfg):
    from .models.config import ConfigDict, load_config, validate_config

    if isinstance(cfg, (str, bytes)) or hasattr(cfg, "__fspath__"):
        return load_config(cfg)
    if isinstance(cfg, ConfigDict):
        return cfg
    if isinstance(cfg, Mapping):
        return validate_config(cfg)
    raise InputError(f"cfg: expected a config name, a YAML path or a config dict, got {type(cfg).__name__}")


def config_dict(cfg) -> Dict[str, Any]:
    """The plain JSON-able dict of a config (what a checkpoint's header `config` should hold)."""
    return json.loads(json.dumps(_as_config(cfg)))


def config_name(cfg) -> str:
    """The config's file stem ('tiny' for tiny.yaml), or '<config>' for a config built from a dict."""
    src = getattr(cfg, "source", "<config>")
    return os.path.splitext(os.path.basename(src))[0] if src != "<config>" else src


_COMPARED = ("CLASS_NAMES", "DATA_CONFIG", "MODEL")


def _first_difference(a, b, path: str = ""):
    """The first key path where two plain JSON values differ, with both values; None when equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            p = f"{path}.{k}" if path else str(k)
            if k not in a:
                return p, "<absent>", b[k]
            if k not in b:
                return p, a[k], "<absent>"
            d = _first_difference(a[k], b[k], p)
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{path}[{i}]")
            if d:
                return d
        return None
    return None if a == b else (path, a, b)


def config_differences(a: Mapping, b: Mapping):
    """The first (key path, a's value, b's value) where two config dicts (`config_dict`) differ in what
    makes the detector (CLASS_NAMES, DATA_CONFIG, MODEL), or None when they build the same detector."""
    return _first_difference({k: a.get(k) for k in _COMPARED}, {k: b.get(k) for k in _COMPARED})


def check_checkpoint_config(path: str, stored, cfg) -> None:
    """CheckpointError naming the first differing key when the checkpoint's stored config is not `cfg`'s
    (stored: a config dict, a config name, or None = nothing to check)."""
    from .models.config import validate_config
    from .train.checkpoint import CheckpointError

    if stored is None:
        return
    if isinstance(stored, str):
        name = config_name(cfg)
        if os.path.splitext(os.path.basename(stored))[0] != name:
            raise CheckpointError(f"{path}: the checkpoint was made with config {stored!r}, the detector's "
                                  f"config is {name!r}")
        return
    if not isinstance(stored, Mapping):
        raise CheckpointError(f"{path}: header 'config' must be a config dict or name, got {type(stored).__name__}")
    try:
        theirs = json.loads(json.dumps(validate_config(stored, source=f"{path} (header config)")))
    except ValueError as e:
        raise CheckpointError(f"{path}: the checkpoint's config is not a valid config: {e}") from e
    d = config_differences(theirs, config_dict(cfg))
    if d:
        key, a, b = d
        raise CheckpointError(f"{path}: the checkpoint's config differs from the detector's ({config_name(cfg)}) "
                              f"at {key}: checkpoint {a!r}, detector {b!r}")


# ----------------------------------------------------------------------------------------------
# loading


def _convert_upstream(path: str, det) -> "Dict[str, np.ndarray]":
    """An upstream .pth converted by the convert-checkpoint command, with `det`'s shapes as template."""
    import argparse

    from .commands import convert_checkpoint
    from .train.checkpoint import load_checkpoint, save_checkpoint

    with tempfile.TemporaryDirectory(prefix="cmfiou-convert-") as tmp:
        like = os.path.join(tmp, "template.npz")
        out = os.path.join(tmp, "converted.npz")
        save_checkpoint(like, det.params)
        args = argparse.Namespace(input=path, output=out, like=like)
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # its "wrote ..." line is about the temporary file
                convert_checkpoint.run(args)
        except ValueError as e:
            msg = str(e)
            raise ValueError(msg if msg.startswith(path) else f"{path}: {msg}") from e
        return load_checkpoint(out).params


def resolve_checkpoint(cfg, ckpt=None) -> Optional[str]:
    """The checkpoint `load_detector(cfg, ckpt)` loads: ckpt None -> the bundled weights of the config
    (cmfiou_ref.weights.default_checkpoint) or None (seeded) when it has none; SEEDED -> None; a path
    -> that path."""
    if ckpt is None:
        from .weights import default_checkpoint

        return default_checkpoint(_as_config(cfg))
    if isinstance(ckpt, str) and ckpt == SEEDED:
        return None
    return os.fspath(ckpt)


def load_detector(cfg, ckpt=None, dtype=np.float32, *, seed: int = 0, to_stage: Optional[str] = None):
    """A models.detector.Detector of config `cfg` with its default, seeded or checkpoint weights.

    Args:
        cfg: a config name ('tiny', 'paper', 'released'), a YAML path, or a validated config.
        ckpt: None (the default weights: the trained weights bundled with the package for `tiny`,
            cmfiou_ref.weights; the config's seeded, UNTRAINED weights for a config without bundled
            weights), SEEDED ("seeded": the seeded initial weights, whatever the config), a cmfiou-ref
            .npz checkpoint, or an upstream OpenPCDet .pth (needs torch).
        dtype: float32 or float64 parameters.
        seed: the weights' seed for seeded weights.
        to_stage: build module_list only up to this stage (models.build_detector), e.g. "dense_head" for
            the first stage alone; a checkpoint must then hold exactly those stages' keys.
    Returns:
        the Detector, with `det.weights_info` (WeightsInfo) saying where its weights came from.
    Raises:
        FileNotFoundError naming a missing checkpoint; ValueError (CheckpointError, NpzFormatError,
        ConfigError) naming the file and the key for everything else (module docstring).
    """
    from .models.detector import build_detector
    from .npz import sha256_file

    cfg = _as_config(cfg)
    bundled = ckpt is None
    ckpt = resolve_checkpoint(cfg, ckpt)
    det = build_detector(cfg, seed=int(seed), dtype=dtype, to_stage=to_stage)
    if ckpt is None:
        det.weights_info = WeightsInfo("seeded", None, None, int(seed), False)
        return det
    path = os.fspath(ckpt)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    if path.endswith(".pth"):
        _fit_state(det, path, cfg, _convert_upstream(path, det), strict=True)
        source, trained = "upstream", True
    else:
        # the bundled whole detector into a first stage: the built stages' part of it
        ck, _ = load_checkpoint_params(det, path, cfg, extra_ok=bundled and to_stage is not None)
        source = "bundled" if bundled else "checkpoint"
        trained = bool(ck.header.get("epoch") or ck.header.get("iteration") or ck.header.get("source"))
    det.weights_info = WeightsInfo(source, path, sha256_file(path), None, trained)
    return det


def load_checkpoint_params(det, path: str, cfg, *, extra_ok: bool = False, missing_ok: bool = False):
    """Load the parameters of cmfiou-ref checkpoint `path` into det (in place); returns (the Checkpoint, the
    number of arrays loaded). The checkpoint's config must build cfg's detector (check_checkpoint_config).
    extra_ok: keys det lacks are ignored (a whole detector's checkpoint into its first stage); missing_ok:
    det's keys the checkpoint lacks keep their values (train.loop.load_pretrained). CheckpointError naming
    the file and the keys otherwise; det is unchanged when anything does not fit."""
    from .train.checkpoint import load_checkpoint

    ck = load_checkpoint(path)
    check_checkpoint_config(path, ck.header.get("config"), cfg)
    state = ck.params
    if extra_ok:
        names = set(det.params.names())
        state = {k: v for k, v in state.items() if k in names}
    _fit_state(det, path, cfg, state, strict=not missing_ok)
    return ck, len(state)


def _fit_state(det, path, cfg, state, strict: bool) -> None:
    from .train.checkpoint import CheckpointError

    if not state:
        raise CheckpointError(f"{path}: no parameter of the checkpoint is one of the {config_name(cfg)} detector's")
    problems = det.params.check_state_dict(state, strict=strict, cast=True)
    if problems:
        shown = problems[:20]
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        raise CheckpointError(f"{path}: checkpoint does not fit the {config_name(cfg)} detector:\n  "
                              + "\n  ".join(shown) + more)
    det.params.load_state_dict(state, strict=strict, cast=True)


def weights_info(det) -> WeightsInfo:
    """det.weights_info, or 'seeded / untrained' for a detector built directly by build_detector."""
    return getattr(det, "weights_info", None) or WeightsInfo("seeded", None, None, None, False)


def warn_if_untrained(det, stacklevel: int = 2) -> bool:
    """Issue UntrainedWeightsWarning when the detector's weights are untrained; returns whether it did."""
    if weights_info(det).trained:
        return False
    warnings.warn(UNTRAINED_WARNING, UntrainedWeightsWarning, stacklevel=stacklevel + 1)
    return True


# ----------------------------------------------------------------------------------------------
# detecting


def post_process(det, out: Mapping[str, Any], score_thresh: Optional[float] = None) -> List[Dict[str, np.ndarray]]:
    """models.post_processing.post_processing on a forward's output (the RoI head's, or the dense head's when
    the detector was built to_stage="dense_head"), score_thresh overriding SCORE_THRESH. One dict per sample."""
    from .models.post_processing import post_processing

    return post_processing(det.cfg, out, score_thresh=score_thresh)


def detect_frame(det, sample, *, score_thresh: Optional[float] = None,
                 rng: Optional[np.random.Generator] = None) -> Dict[str, np.ndarray]:
    """Final boxes of one frame sample (frames.frame_to_sample / models.frame_sample's dict), or of one
    frame's list of test-time views (frames.frame_to_sample(..., views=True), batched by
    models.detector.make_view_batch).

    `rng` goes to Detector.forward: the RoI head's point-aware pooling draws at test time too (its
    small-RoI sampling, as upstream), from its own persistent Generator when given none, so without
    `rng` a frame's boxes depend on the frames the detector ran before (last-bit differences); a
    per-frame Generator makes them a function of the frame alone.

    Returns {pred_boxes (K, 7) float32 LiDAR [x, y, z, dx, dy, dz, heading], pred_scores (K,) float32,
    pred_labels (K,) int64 in 1..num_class, pred_names (K,) str}, in descending score order.
    """
    from .models.detector import make_batch

    if isinstance(sample, Mapping):
        batch = [sample]
    elif isinstance(sample, (list, tuple)) and sample and all(isinstance(v, Mapping) for v in sample):
        batch = None  # one frame's views
    else:
        raise InputError(f"sample: expected a frame dict or a list of view dicts (frames.frame_to_sample), "
                         f"got {type(sample).__name__}")
    if score_thresh is not None:  # checked before the forward, not after it
        check_scalar("score_thresh", score_thresh, low=0.0, high=1.0)
    if rng is not None:
        check_generator("rng", rng)
    if batch is None:
        from .models.detector import make_view_batch

        if "roi_head" not in det.stage_names:  # the dense head alone would leave each view in its own frame
            raise InputError("sample: test-time views need the RoI head (it maps every view back to the frame); "
                             "this detector ends at the dense head")
        out, _ = det.forward(make_view_batch([list(sample)]), training=False, rng=rng)
    else:
        out, _ = det.forward(make_batch(batch), training=False, rng=rng)
    pred = post_process(det, out, score_thresh)[0]
    names = list(det.cfg["CLASS_NAMES"])
    pred["pred_names"] = np.array([names[int(i) - 1] for i in pred["pred_labels"]], dtype=str).reshape(-1)
    return pred


# ----------------------------------------------------------------------------------------------
# KITTI results


class KittiBoxes(NamedTuple):
    """Predicted boxes in KITTI's camera terms (float64), one row per box."""

    boxes_camera: np.ndarray  # (K, 7) [x, y, z, h, w, l, rotation_y]: bottom centre (rect), label-file order
    bbox: np.ndarray          # (K, 4) [x1, y1, x2, y2] image_2 pixels, clipped to the image
    alpha: np.ndarray         # (K,) observation angle in [-pi, pi)


def kitti_boxes(boxes_lidar: np.ndarray, calib, image_shape) -> KittiBoxes:
    """KITTI camera boxes, 2D boxes and alpha of LiDAR boxes (K, 7) (conversions of the module docstring)."""
    from .data.calib import boxes_camera_to_image, boxes_lidar_to_camera, limit_period

    b = np.asarray(boxes_lidar, np.float64).reshape(-1, 7)
    cam = boxes_lidar_to_camera(b, calib)  # [x, y, z, l, h, w, ry]
    cam[:, 6] = limit_period(cam[:, 6])
    bbox = boxes_camera_to_image(cam, calib, tuple(int(s) for s in image_shape))
    alpha = limit_period(cam[:, 6] - np.arctan2(cam[:, 0], cam[:, 2]))
    hwl = np.stack([cam[:, 0], cam[:, 1], cam[:, 2], cam[:, 4], cam[:, 5], cam[:, 3], cam[:, 6]], axis=1)
    return KittiBoxes(hwl, bbox, alpha)


def labels_in_range(labels, calib, cfg) -> list:
    """The GT objects a detector of config `cfg` is evaluated on: `labels` (data.kitti.KittiObject list)
    with every object whose LiDAR box centre lies outside the config's x / y POINT_CLOUD_RANGE turned into
    a DontCare region (same 2D box): the detector cannot see it, so it is neither a miss nor, when a
    detection overlaps it in the image, a false positive (KITTI's DontCare rule). Upstream's 70 m range
    covers nearly every labelled object, so this matters for small ranges (`tiny`: 25.6 m). Objects
    already DontCare stay so."""
    import dataclasses

    from .data.calib import boxes_camera_to_lidar, range_mask
    from .models.config import derived

    pcr = derived(_as_config(cfg))["point_cloud_range"]
    out = []
    for o in labels:
        if o.type != "DontCare":
            cam = np.array([[*o.location, o.l, o.h, o.w, o.rotation_y]], dtype=np.float64)
            centre = boxes_camera_to_lidar(cam, calib)[:, :3]
            if not bool(range_mask(centre, pcr)[0]):
                o = dataclasses.replace(o, type="DontCare")
        out.append(o)
    return out


def write_gt_label(path, labels, calib, cfg) -> None:
    """The GT label file a detector of config `cfg` is evaluated on (`labels_in_range`), atomically: the
    one writer of `detect` / `eval-robustness` synthetic label_2, the demo's and the training's val GT."""
    from .data.kitti import write_label

    write_label(os.fspath(path), labels_in_range(labels, calib, cfg), decimals=2)


def pred_objects(pred: Mapping[str, np.ndarray], calib, image_shape,
                 class_names: Optional[Sequence[str]] = None) -> list:
    """data.kitti.KittiObject per predicted box (with its score): the lines write_kitti_result writes.
    Names come from pred["pred_names"], or class_names[pred_labels - 1]."""
    from .data.kitti import KittiObject

    boxes = np.asarray(pred["pred_boxes"], np.float64).reshape(-1, 7)
    scores = np.asarray(pred["pred_scores"], np.float64).reshape(-1)
    if scores.shape[0] != boxes.shape[0]:
        raise InputError(f"pred_scores: expected {boxes.shape[0]} values (one per box), got {scores.shape[0]}")
    if "pred_names" in pred:
        names = [str(n) for n in np.asarray(pred["pred_names"]).reshape(-1)]
    elif class_names is not None:
        labels = np.asarray(pred["pred_labels"], np.int64).reshape(-1)
        if labels.size and (labels.min() < 1 or labels.max() > len(class_names)):
            raise InputError(f"pred_labels: expected values in 1..{len(class_names)}, "
                             f"got {labels.min()}..{labels.max()}")
        names = [str(class_names[i - 1]) for i in labels]
    else:
        raise InputError("pred: needs 'pred_names', or give class_names for its 'pred_labels'")
    if len(names) != boxes.shape[0]:
        raise InputError(f"pred_names: expected {boxes.shape[0]} names (one per box), got {len(names)}")
    kb = kitti_boxes(boxes, calib, image_shape)
    objs = []
    for k in range(boxes.shape[0]):
        x, y, z, h, w, l, ry = (float(v) for v in kb.boxes_camera[k])
        objs.append(KittiObject(names[k], 0.0, 0, float(kb.alpha[k]), tuple(float(v) for v in kb.bbox[k]),
                                h, w, l, (x, y, z), ry, float(scores[k])))
    return objs


def write_kitti_result(path, pred: Mapping[str, np.ndarray], calib, image_shape,
                       class_names: Optional[Sequence[str]] = None) -> List:
    """Write one frame's KITTI results file (module docstring) atomically; returns its KittiObjects."""
    from .data.kitti import write_label

    objs = pred_objects(pred, calib, image_shape, class_names)
    write_label(os.fspath(path), objs, decimals=4)
    return objs


__all__ = ["load_detector", "detect_frame", "post_process", "write_kitti_result", "pred_objects", "kitti_boxes",
           "KittiBoxes", "WeightsInfo", "UntrainedWeightsWarning", "UNTRAINED_WARNING", "weights_info",
           "warn_if_untrained", "config_dict", "config_name", "check_checkpoint_config", "config_differences",
           "resolve_checkpoint", "SEEDED", "labels_in_range", "write_gt_label"]
