"""The shared KITTI sample frames for benchmarks: located beside the repository
(../shared/data/kitti_samples, as laid out for development and CI) and read through cmfiou_ref.data."""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def kitti_training_dir() -> Optional[str]:
    """The `training/` folder of the shared KITTI samples, or None when absent."""
    path = os.path.join(_REPO, os.pardir, "shared", "data", "kitti_samples", "training")
    return os.path.normpath(path) if os.path.isdir(path) else None


def kitti_fov_points(frame: str = "000000") -> Optional[np.ndarray]:
    """(N, 4) float32 points of a shared KITTI frame cropped to the camera field of view, or None."""
    root = kitti_training_dir()
    if root is None:
        return None
    from ..data.calib import fov_crop, read_calib
    from ..data.kitti import frame_path, read_image_shape, read_velodyne

    base = os.path.dirname(root)
    pts = read_velodyne(frame_path(base, "velodyne", frame))
    calib = read_calib(frame_path(base, "calib", frame))
    return fov_crop(pts, calib, read_image_shape(frame_path(base, "image_2", frame)))
