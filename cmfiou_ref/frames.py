"""One frame pipeline for detect, demo, the Python API and (later) training: a frame -> the detector's sample.

    frame source                      ->  Frame (data.dataset.Frame: scan, image, calib, labels, id)
      read_kitti_frame(root, id)          KITTI tree root/training/{velodyne,image_2,calib,[label_2]}
      synthetic_frame(seed, index)        data.synthetic scene (its true depth kept for reports only)
      array_frame(points, image, calib)   in-memory arrays (calib: a Calibration or the KITTI matrices)
    -> data.dataset.frame_points          FOV crop, sparse depth, depth completion (IP-Basic style, CPU),
                                          pseudo points (every pixel, height cut, la_sampling2)
    -> data.dataset.inference_points      x / y range crop of the config, 10-bin distance discard of
                                          the pseudo points (INPUT_DISCARD_RATE), from `rng`
    -> models.detector.frame_sample       voxels of both point sets with the config's grid and limits
    -> sample dict (+ frame_id, image_shape, gt_boxes / gt_names when the frame has labels)

The model-free steps live in data.dataset (KittiDataset runs the same functions), so every caller
gets the same points from the same frame. Synthetic frames go through the same depth completion as
real ones (their true depth is not used as the completed depth here: detect measures what a
deployment sees).

Randomness: the test-time discard is the only random step; `frame_rng(seed, frame_id)` gives
numpy.random.default_rng([seed, int(frame_id), 1]) (the executor's per-frame rule, on a stream of its
own), so a frame's sample does not depend on which frames ran before it or on the executor.
"""

from __future__ import annotations

import hashlib
from typing import Mapping, Optional, Sequence

import numpy as np

from .checks import InputError, check_array, check_generator
from .data.calib import CALIB_KEYS, Calibration
from .data.dataset import (Frame, FramePoints, frame_points, gt_boxes_from_labels, inference_points,
                           read_kitti_frame)

_TEST_TIME_STREAM = 1
_CALIB_ORDER = ("P2", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo")
_CALIB_ALIASES = {"R0": "R0_rect", "R_rect": "R0_rect", "V2C": "Tr_velo_to_cam", "Tr_velo_cam": "Tr_velo_to_cam",
                  "I2V": "Tr_imu_to_velo", "Tr_imu_velo": "Tr_imu_to_velo"}


def frame_rng(seed: int, frame_id) -> np.random.Generator:
    """default_rng([seed, key, 1]) with key = int(frame_id) for a digit id (other ids: the first 8 bytes
    of their sha256). The trailing 1 names the test-time stream: data.synthetic builds scene i of seed s
    from default_rng([s, i]), and the discard must not replay the scene's own draws."""
    fid = str(frame_id)
    key = int(fid) if fid.isdigit() else int.from_bytes(hashlib.sha256(fid.encode("utf-8")).digest()[:8], "little")
    return np.random.default_rng([int(seed), key, _TEST_TIME_STREAM])


def _matrix(name: str, m, shape) -> np.ndarray:
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"calib {name}: expected a numeric matrix of shape {shape}, got {type(m).__name__}") from e
    if a.shape == (4, 4):
        # homogeneous forms (mmdet3d's cam2img / lidar2cam): the top rows, after checking the padding
        if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0]):
            raise InputError(f"calib {name}: a (4, 4) matrix must end with the row [0, 0, 0, 1], got {a[3].tolist()}")
        a = a[: shape[0], : shape[1]]
    elif a.ndim == 1 and a.size == shape[0] * shape[1]:
        a = a.reshape(shape)  # one calib-file row, row-major
    if a.shape != shape:
        raise InputError(f"calib {name}: expected shape {shape} (or (4, 4) homogeneous, or "
                         f"{shape[0] * shape[1]} values row-major), got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"calib {name}: expected finite values")
    return a


def as_calibration(calib) -> Calibration:
    """A data.calib.Calibration from a Calibration, a mapping of KITTI matrices, or a sequence
    (P2, R0_rect, Tr_velo_to_cam[, Tr_imu_to_velo]).

    Mapping keys are the calib-file names (P2, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo, P0, P1, P3;
    R0 / V2C / I2V accepted). P2, R0_rect and Tr_velo_to_cam are required; the other cameras default
    to P2 and Tr_imu_to_velo to [I | 0] (neither is used by the pipeline). (4, 4) homogeneous matrices
    are accepted. R0_rect, the rotation of Tr_velo_to_cam and the left 3 x 3 of P2 must be invertible
    (condition number <= 1e12), as data.calib.read_calib demands of a file.
    """
    from .data.calib import _invertibility_problem  # the file reader's rule, shared

    if isinstance(calib, Calibration):
        return calib
    if isinstance(calib, Mapping):
        given = {_CALIB_ALIASES.get(str(k), str(k)): v for k, v in calib.items()}
        unknown = sorted(set(given) - set(CALIB_KEYS))
        if unknown:
            raise InputError(f"calib: unknown key(s) {unknown}; expected among {sorted(CALIB_KEYS)}")
    elif isinstance(calib, Sequence) and not isinstance(calib, (str, bytes)) and len(calib) in (3, 4):
        given = dict(zip(_CALIB_ORDER, calib))
    else:
        raise InputError("calib: expected a data.calib.Calibration, a dict of KITTI matrices or the sequence "
                         f"(P2, R0_rect, Tr_velo_to_cam[, Tr_imu_to_velo]), got {type(calib).__name__}")
    missing = [k for k in ("P2", "R0_rect", "Tr_velo_to_cam") if k not in given]
    if missing:
        raise InputError(f"calib: missing matrix {missing[0]} (P2, R0_rect and Tr_velo_to_cam are required)")
    m = {k: _matrix(k, v, CALIB_KEYS[k]) for k, v in given.items()}
    for k in ("P0", "P1", "P3"):
        m.setdefault(k, m["P2"].copy())
    m.setdefault("Tr_imu_to_velo", np.eye(3, 4))
    for key, block in (("R0_rect", m["R0_rect"]), ("Tr_velo_to_cam", m["Tr_velo_to_cam"][:, :3]),
                       ("P2", m["P2"][:, :3])):
        problem = _invertibility_problem(block)
        if problem:
            raise InputError(f"calib {key}: {problem}")
    return Calibration.from_dict(m)


def synthetic_frame(seed: int, index: int = 0) -> Frame:
    """Frame `index` of the data.synthetic scene stream `seed` (id = the six-digit index)."""
    from .data.synthetic import generate_frame

    f = generate_frame(int(seed), int(index))
    return Frame(f.points, f.image, f.calib, list(f.labels), f"{int(index):06d}", f.depth,
                 f"synthetic scene (seed {int(seed)}, frame {int(index)})")


def array_frame(points, image, calib, frame_id: str = "000000", labels=None) -> Frame:
    """A Frame from arrays: points (N, C >= 3) LiDAR [x, y, z, intensity, ...] (float, finite), image
    (H, W, 3) uint8 RGB, calib (see as_calibration), optional labels (data.kitti.KittiObject list)."""
    pts = check_array("points", np.asarray(points) if isinstance(points, (list, tuple)) else points,
                      shape=(None, None), kind="f")
    if pts.shape[1] < 3:
        raise InputError(f"points: expected shape (N, >= 3) [x, y, z, intensity], got {pts.shape}")
    img = check_array("image", image, shape=(None, None, 3), dtype=np.uint8)
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise InputError(f"image: expected a non-empty (H, W, 3) image, got {img.shape}")
    return Frame(np.ascontiguousarray(pts, dtype=np.float32), np.ascontiguousarray(img), as_calibration(calib),
                 None if labels is None else list(labels), str(frame_id), None, "arrays")


def frame_to_sample(cfg, frame: Frame, rng: Optional[np.random.Generator] = None, *,
                    points: Optional[FramePoints] = None, depth: Optional[np.ndarray] = None,
                    views: bool = False):
    """The detector's test-time sample of one frame for config `cfg` (see the module docstring).

    Args:
        cfg: a validated config (models.load_config).
        frame: a Frame (read_kitti_frame, synthetic_frame, array_frame).
        rng: the test-time discard's Generator (default frame_rng(0, frame.frame_id)).
        points: the frame's FramePoints when already computed (the demo reuses them), else computed here.
        depth: a dense depth map (H, W) metres to use instead of the depth completion.
        views: return the ROT_NUM test-time views instead (models.detector.frame_view_samples: the
            points rotated / flipped / scaled per DATA_CONFIG.X_TRANS, each view with its
            transform_param), a list that detect.detect_frame batches with make_view_batch.
    Returns:
        models.detector.frame_sample's dict plus frame_id, image_shape (2,) int64 and, when the frame
        has labels, gt_boxes (M, 8) [LiDAR box, class 1..n] and gt_names (M,) (classes outside
        CLASS_NAMES dropped; Van -> Car as DATA_CONFIG.USE_VAN; boxes cropped to the range by centre);
        with views, a list of such dicts, one per view (gt_boxes untransformed in each).
    """
    from .models.config import derived
    from .models.detector import frame_sample

    rng = frame_rng(0, frame.frame_id) if rng is None else check_generator("rng", rng)
    fp = frame_points(frame, depth) if points is None else points
    d = derived(cfg)
    raw, pseudo = inference_points(fp.raw, fp.pseudo, d["point_cloud_range"], rng,
                                   float(cfg["DATA_CONFIG"]["INPUT_DISCARD_RATE"]))
    gt = names = None
    if frame.labels is not None:
        gt, names = gt_boxes_from_labels(frame.labels, frame.calib, cfg["CLASS_NAMES"], cfg["DATA_CONFIG"]["USE_VAN"])
    if views:
        from .models.detector import frame_view_samples

        samples = frame_view_samples(cfg, raw, pseudo, frame.calib, gt)
    else:
        samples = [frame_sample(cfg, raw, pseudo, frame.calib, gt, training=False)]
    if gt is not None:
        # frame_sample crops gt_boxes by centre; keep the names in step with the boxes it kept
        from .data.calib import boxes_range_mask

        names = names[boxes_range_mask(gt[:, :7].astype(np.float64), d["point_cloud_range"])]
    for sample in samples:
        if gt is not None:
            sample["gt_names"] = names
        sample["frame_id"] = str(frame.frame_id)
        sample["image_shape"] = np.array(frame.image.shape[:2], dtype=np.int64)
    return samples if views else samples[0]


__all__ = ["Frame", "FramePoints", "read_kitti_frame", "synthetic_frame", "array_frame", "as_calibration",
           "frame_points", "frame_to_sample", "frame_rng"]
