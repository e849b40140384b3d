"""The deployment API: arrays in, 3D boxes out, no files and no global state.

    from cmfiou_ref.api import Detector3D
    model = Detector3D.from_config("tiny")        # bundled trained weights; or .from_checkpoint("model.npz")
    res = model(points=scan, image=rgb, calib=calib)             # scan (N, 4), rgb (H, W, 3) uint8
    res.boxes_lidar, res.boxes_camera, res.scores, res.labels

A call runs the frame pipeline of cmfiou_ref.frames (FOV crop, CPU depth completion, pseudo points,
range crop and test-time discard, voxels) and cmfiou_ref.detect (forward, post-processing) on one
frame. Inputs:
    points  (N, C >= 3) float LiDAR points [x, y, z, intensity, ...] (LiDAR frame: x forward, y left,
            z up, metres); only x, y, z are used by the model
    image   (H, W, 3) uint8 RGB camera image (image_2)
    calib   a data.calib.Calibration, or the KITTI matrices: a dict {P2, R0_rect, Tr_velo_to_cam
            [, Tr_imu_to_velo]} or the sequence (P2, R0_rect, Tr_velo_to_cam[, Tr_imu_to_velo]);
            (4, 4) homogeneous forms are accepted (frames.as_calibration)

Outputs (`Detections`, K boxes in descending score order):
    boxes_lidar   (K, 7) float32 LiDAR [x, y, z, dx, dy, dz, heading], z at the box centre (OpenPCDet)
    boxes_camera  (K, 7) float64 KITTI camera [x, y, z, h, w, l, rotation_y]: (x, y, z) the BOTTOM
                  centre in the rectified camera frame, h w l in the order of a label_2 line (data.kitti),
                  rotation_y = -heading - pi/2 wrapped to [-pi, pi)  (data.calib.boxes_lidar_to_camera
                  gives the same box as [x, y, z, l, h, w, ry])
    scores        (K,) float32
    labels        (K,) str class names (the config's CLASS_NAMES); label_ids (K,) int64 1..num_class
    bbox          (K, 4) float64 image boxes [x1, y1, x2, y2] (projected corners, clipped to the image)
    alpha         (K,) float64 KITTI observation angle
`res.to_kitti()` gives the KITTI results text (what `cmfiou-ref detect` writes per frame).

Determinism: the test-time discard of the pseudo points draws from frames.frame_rng(seed, frame_id)
(the model's `seed`, default 0; frame_id default "000000"), so the same call gives the same boxes.
Without a checkpoint the weights are the config's default: for `tiny` the trained weights bundled with
the package (cmfiou_ref.weights; trained on synthetic scenes only), for a config without bundled weights
(and with ckpt="seeded") the config's seeded, UNTRAINED weights: the constructor then issues an
UntrainedWeightsWarning (warnings.simplefilter("ignore", UntrainedWeightsWarning) silences it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .detect import UntrainedWeightsWarning  # noqa: F401 (part of this API: the warning's category)


@dataclass(frozen=True)
class Detections:
    """The boxes of one frame (module docstring)."""

    boxes_lidar: np.ndarray
    boxes_camera: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    label_ids: np.ndarray
    bbox: np.ndarray
    alpha: np.ndarray
    frame_id: str = "000000"

    def __len__(self) -> int:
        return int(self.boxes_lidar.shape[0])

    def kitti_objects(self) -> list:
        """data.kitti.KittiObject per box (truncated 0, occluded 0, with the score)."""
        from .data.kitti import KittiObject

        out = []
        for k in range(len(self)):
            x, y, z, h, w, l, ry = (float(v) for v in self.boxes_camera[k])
            out.append(KittiObject(str(self.labels[k]), 0.0, 0, float(self.alpha[k]),
                                   tuple(float(v) for v in self.bbox[k]), h, w, l, (x, y, z), ry,
                                   float(self.scores[k])))
        return out

    def to_kitti(self, decimals: int = 4) -> str:
        """KITTI results text (label_2 lines with the score)."""
        from .data.kitti import format_label

        return format_label(self.kitti_objects(), decimals)


class Detector3D:
    """A CMF-IoU detector for single frames (module docstring). Build with from_config / from_checkpoint."""

    def __init__(self, detector, *, seed: int = 0, score_thresh: Optional[float] = None):
        """Wrap a models.detector.Detector (from cmfiou_ref.detect.load_detector, or build_detector)."""
        from .checks import check_scalar
        from .detect import warn_if_untrained

        self.detector = detector
        self.seed = int(seed)
        self.score_thresh = None if score_thresh is None else float(
            check_scalar("score_thresh", score_thresh, low=0.0, high=1.0))
        warn_if_untrained(detector, stacklevel=3)

    # ---- construction
    @classmethod
    def from_config(cls, cfg="tiny", ckpt=None, seed: int = 0, *, dtype=np.float32,
                    score_thresh: Optional[float] = None) -> "Detector3D":
        """The detector of config `cfg` ('tiny', 'paper', 'released', a YAML path or a config), with
        the weights of `ckpt` (a .npz checkpoint, or an upstream .pth), or, when None, the config's
        bundled trained weights (tiny) or, without them and for ckpt="seeded", its weights seeded by
        `seed` (untrained)."""
        from .detect import load_detector

        return cls(load_detector(cfg, ckpt, dtype, seed=seed), seed=seed, score_thresh=score_thresh)

    @classmethod
    def from_checkpoint(cls, ckpt, cfg=None, *, dtype=np.float32, seed: int = 0,
                        score_thresh: Optional[float] = None) -> "Detector3D":
        """The detector of a .npz checkpoint; its config is the one the checkpoint stores unless `cfg`
        is given (then they must agree). A .pth (upstream) stores none: give `cfg`."""
        import os

        from .checks import InputError
        from .detect import load_detector

        if cfg is None:
            path = os.fspath(ckpt)
            if path.endswith(".pth"):
                raise InputError(f"{path}: an upstream checkpoint stores no config; give cfg "
                                 "(e.g. 'released')")
            from .train.checkpoint import load_checkpoint

            stored = load_checkpoint(path).header.get("config")
            if stored is None:
                raise InputError(f"{path}: the checkpoint stores no config; give cfg")
            cfg = stored
        return cls(load_detector(cfg, ckpt, dtype), seed=seed, score_thresh=score_thresh)

    # ---- properties
    @property
    def config(self):
        return self.detector.cfg

    @property
    def class_names(self) -> tuple:
        return tuple(self.detector.cfg["CLASS_NAMES"])

    @property
    def trained(self) -> bool:
        from .detect import weights_info

        return weights_info(self.detector).trained

    def __repr__(self) -> str:
        from .detect import config_name, weights_info

        w = weights_info(self.detector)
        where = w.path if w.path else f"seed {w.seed} (untrained)"
        return f"Detector3D(config={config_name(self.config)!r}, weights={w.source}: {where})"

    # ---- detection
    def detect(self, frame, *, score_thresh: Optional[float] = None, depth: Optional[np.ndarray] = None,
               rng: Optional[np.random.Generator] = None, views: bool = False) -> Detections:
        """Detections of a frames.Frame (read_kitti_frame, synthetic_frame, array_frame)."""
        from . import frames
        from .detect import detect_frame, kitti_boxes

        from .checks import check_scalar

        thresh = self.score_thresh if score_thresh is None else float(
            check_scalar("score_thresh", score_thresh, low=0.0, high=1.0))  # before the pipeline runs
        rng = frames.frame_rng(self.seed, frame.frame_id) if rng is None else rng
        sample = frames.frame_to_sample(self.config, frame, rng, depth=depth, views=views)
        pred = detect_frame(self.detector, sample, score_thresh=thresh)
        kb = kitti_boxes(pred["pred_boxes"], frame.calib, frame.image.shape[:2])
        return Detections(np.asarray(pred["pred_boxes"], np.float32).reshape(-1, 7), kb.boxes_camera,
                          np.asarray(pred["pred_scores"], np.float32).reshape(-1), pred["pred_names"],
                          np.asarray(pred["pred_labels"], np.int64).reshape(-1), kb.bbox, kb.alpha,
                          str(frame.frame_id))

    def __call__(self, points, image, calib, *, score_thresh: Optional[float] = None,
                 depth: Optional[np.ndarray] = None, frame_id: str = "000000",
                 rng: Optional[np.random.Generator] = None, views: bool = False) -> Detections:
        """Detect in one frame given as arrays (module docstring).

        Args:
            points: (N, C >= 3) LiDAR points [x, y, z, intensity, ...].
            image: (H, W, 3) uint8 RGB.
            calib: a Calibration or the KITTI matrices (frames.as_calibration).
            score_thresh: overrides POST_PROCESSING.SCORE_THRESH for this call (0: every box NMS keeps).
            depth: a dense depth map (H, W) in metres to use instead of the built-in depth completion.
            frame_id: names the frame (and seeds its test-time discard).
            rng: the test-time discard's Generator (default frames.frame_rng(seed, frame_id)).
            views: run the config's ROT_NUM test-time views (DATA_CONFIG.X_TRANS, upstream's test-time
                augmentation; the RoI head pools view i at iteration i), about ROT_NUM times the work.
        """
        from . import frames

        return self.detect(frames.array_frame(points, image, calib, frame_id), score_thresh=score_thresh,
                           depth=depth, rng=rng, views=views)


__all__ = ["Detector3D", "Detections", "UntrainedWeightsWarning"]
