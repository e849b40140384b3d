"""KITTI calibration files, the `Calibration` object, box conversions camera <-> LiDAR, FOV and range crops.

Calib file (one `KEY: v v v ...` per line, row-major):

    P0, P1, P2, P3     (3, 4) projection of camera i, from the rectified camera-0 frame to pixels
    R0_rect            (3, 3) rectifying rotation of camera 0
    Tr_velo_to_cam     (3, 4) LiDAR -> unrectified camera 0 (rigid)
    Tr_imu_to_velo     (3, 4) IMU -> LiDAR (rigid)

Frames: LiDAR (x forward, y left, z up); rect = rectified camera 0 (x right, y down, z forward);
image_2 pixels (u, v) = (column, row). The point transforms are those of cmfiou_ref.ops.projection
(this module only holds the matrices and forwards to it):

    pts_rect = R0 @ (Tr_velo_to_cam @ [x, y, z, 1])
    [u*d, v*d, d] = P2 @ [pts_rect, 1]

Boxes (OpenPCDet conventions, boxes3d_kitti_camera_to_lidar / boxes3d_lidar_to_kitti_camera):

    camera (N, 7) [x, y, z, l, h, w, ry]   (x, y, z) the BOTTOM centre in rect, ry about the camera y axis
    LiDAR  (N, 7) [x, y, z, dx, dy, dz, heading]   (x, y, z) the box CENTRE, dx = l, dy = w, dz = h,
                                                   heading = -ry - pi/2 (about +z from +x)

Angles are not wrapped by the conversions (as upstream); `limit_period` wraps when wanted.

Errors: `read_calib` raises data.kitti.KittiFormatError naming the file and line for a missing key
(line 0), a duplicate key, a wrong value count, a non-numeric or non-finite value, and a
non-invertible R0_rect, Tr_velo_to_cam rotation or P2 left 3x3 block (condition number > 1e12).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np

from ..checks import check_array, check_float
from ..npz import atomic_write_text
from ..ops import projection as _proj
from ..ops.iou3d import boxes_to_corners_3d
from .kitti import KittiFormatError, _read_lines, parse_number

CALIB_KEYS = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3),
              "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}
_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_MAX_COND = 1e12


@dataclass
class Calibration:
    """The matrices of one frame (float64) and the point transforms (forwarding to ops.projection)."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0: np.ndarray
    V2C: np.ndarray
    I2V: np.ndarray

    # ---- point transforms (N, 3) -> ...; the dtype of the points is kept
    def _m(self, m, like):
        return m.astype(like.dtype, copy=False)

    def lidar_to_rect(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) LiDAR -> (N, 3) rect."""
        return _proj.lidar_to_rect(points, self._m(self.R0, points), self._m(self.V2C, points))[0]

    def rect_to_lidar(self, pts_rect: np.ndarray) -> np.ndarray:
        """(N, 3) rect -> (N, 3) LiDAR."""
        return _proj.rect_to_lidar(pts_rect, self._m(self.R0, pts_rect), self._m(self.V2C, pts_rect))

    def rect_to_img(self, pts_rect: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) rect -> uv (N, 2), depth (N,) (depth = rect z after P2's offset row)."""
        uv, depth, _ = _proj.rect_to_img(pts_rect, self._m(self.P2, pts_rect))
        return uv, depth

    def lidar_to_img(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) LiDAR -> uv (N, 2), depth (N,)."""
        uv, depth, _ = _proj.lidar_to_img(points, self._m(self.P2, points), self._m(self.R0, points),
                                          self._m(self.V2C, points))
        return uv, depth

    def img_to_rect(self, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """pixels (N,), (N,) and depth (N,) -> (N, 3) rect."""
        return _proj.img_to_rect(u, v, depth, self._m(self.P2, depth))

    def img_to_lidar(self, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """pixels and depth (N,) -> (N, 3) LiDAR."""
        return _proj.img_to_lidar(u, v, depth, self._m(self.P2, depth), self._m(self.R0, depth),
                                  self._m(self.V2C, depth))

    def fov_mask(self, points: np.ndarray, image_shape: Tuple[int, int]) -> np.ndarray:
        """bool (N,): LiDAR points that project inside an image of (H, W) with depth >= 0."""
        uv, depth = self.lidar_to_img(points)
        return _proj.fov_mask(uv, depth, tuple(int(s) for s in image_shape))

    def as_dict(self) -> Dict[str, np.ndarray]:
        return {"P0": self.P0, "P1": self.P1, "P2": self.P2, "P3": self.P3, "R0_rect": self.R0,
                "Tr_velo_to_cam": self.V2C, "Tr_imu_to_velo": self.I2V}

    @classmethod
    def from_dict(cls, m: Dict[str, np.ndarray]) -> "Calibration":
        g = {k: np.asarray(m[k], dtype=np.float64).reshape(CALIB_KEYS[k]) for k in CALIB_KEYS}
        return cls(g["P0"], g["P1"], g["P2"], g["P3"], g["R0_rect"], g["Tr_velo_to_cam"], g["Tr_imu_to_velo"])


def _invertibility_problem(m: np.ndarray) -> Optional[str]:
    c = np.linalg.cond(m)
    if not np.isfinite(c) or c > _MAX_COND:
        return f"not invertible (condition number {c:.3g})"
    return None


def parse_calib(path, lines) -> Calibration:
    """Parse the lines of a calib file (see the module docstring for the errors)."""
    found: Dict[str, Tuple[int, np.ndarray]] = {}
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        if ":" not in line:
            raise KittiFormatError(path, i, f"expected 'KEY: values', got {line.strip()[:40]!r}")
        key, rest = line.split(":", 1)
        key = _ALIASES.get(key.strip(), key.strip())
        if key not in CALIB_KEYS:
            continue  # other keys (e.g. calib_cam_to_cam extras) are allowed and ignored by name
        if key in found:
            raise KittiFormatError(path, i, f"duplicate key {key}")
        tokens = rest.split()
        shape = CALIB_KEYS[key]
        need = shape[0] * shape[1]
        if len(tokens) != need:
            raise KittiFormatError(path, i, f"{key}: expected {need} values, got {len(tokens)}")
        vals = [parse_number(path, i, key, t) for t in tokens]
        found[key] = (i, np.array(vals, dtype=np.float64).reshape(shape))
    for key in CALIB_KEYS:
        if key not in found:
            raise KittiFormatError(path, 0, f"missing key {key}")
    for key, block in (("R0_rect", lambda m: m), ("Tr_velo_to_cam", lambda m: m[:, :3]),
                       ("P2", lambda m: m[:, :3])):
        line, m = found[key]
        problem = _invertibility_problem(block(m))
        if problem:
            raise KittiFormatError(path, line, f"{key}: {problem}")
    return Calibration.from_dict({k: v for k, (_, v) in found.items()})


def read_calib(path) -> Calibration:
    """Read a KITTI object calib .txt file."""
    return parse_calib(os.fspath(path), _read_lines(path))


def format_calib(calib: Calibration) -> str:
    """Calib text in KITTI's own style (12 significant digits, e-notation)."""
    out = []
    for key, m in calib.as_dict().items():
        out.append(key + ": " + " ".join(f"{float(v):.12e}" for v in np.asarray(m).ravel()) + "\n")
    return "".join(out)


def write_calib(path, calib: Calibration) -> None:
    """Write a calib file atomically (reads back to within 1 ulp of 12-digit rounding)."""
    atomic_write_text(os.fspath(path), format_calib(calib))


# ----------------------------------------------------------------------------------------------
# boxes


def limit_period(angle: np.ndarray, offset: float = 0.5, period: float = 2 * np.pi) -> np.ndarray:
    """Wrap angles into [-offset * period, (1 - offset) * period) (OpenPCDet limit_period)."""
    return angle - np.floor(angle / period + offset) * period


def boxes_camera_to_lidar(boxes_camera: np.ndarray, calib: Calibration) -> np.ndarray:
    """(N, 7) camera [x, y, z, l, h, w, ry] (bottom centre) -> (N, 7) LiDAR [x, y, z, dx, dy, dz, heading]."""
    b = check_float("boxes_camera", boxes_camera, shape=(None, 7))
    xyz = calib.rect_to_lidar(np.ascontiguousarray(b[:, 0:3]))
    l, h, w, ry = b[:, 3:4], b[:, 4:5], b[:, 5:6], b[:, 6:7]
    xyz = xyz.copy()
    xyz[:, 2:3] += h / 2
    return np.concatenate([xyz, l, w, h, -ry - np.pi / 2], axis=1).astype(b.dtype, copy=False)


def boxes_lidar_to_camera(boxes_lidar: np.ndarray, calib: Calibration) -> np.ndarray:
    """(N, 7) LiDAR [x, y, z, dx, dy, dz, heading] (centre) -> (N, 7) camera [x, y, z, l, h, w, ry]."""
    b = check_float("boxes_lidar", boxes_lidar, shape=(None, 7))
    xyz = b[:, 0:3].copy()
    l, w, h, heading = b[:, 3:4], b[:, 4:5], b[:, 5:6], b[:, 6:7]
    xyz[:, 2:3] -= h / 2
    xyz = calib.lidar_to_rect(np.ascontiguousarray(xyz))
    return np.concatenate([xyz, l, h, w, -heading - np.pi / 2], axis=1).astype(b.dtype, copy=False)


def boxes_camera_to_image(boxes_camera: np.ndarray, calib: Calibration,
                          image_shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """(N, 7) camera boxes -> (N, 4) [x1, y1, x2, y2]: the pixel bounds of the projected corners,
    clipped to the image when image_shape (H, W) is given (OpenPCDet boxes3d_kitti_camera_to_imageboxes).
    Meaningful for boxes in front of the camera."""
    b = check_float("boxes_camera", boxes_camera, shape=(None, 7))
    lidar = boxes_camera_to_lidar(b, calib)
    corners = boxes_to_corners_3d(lidar).reshape(-1, 3)
    uv, _ = calib.lidar_to_img(np.ascontiguousarray(corners))
    uv = uv.reshape(-1, 8, 2)
    out = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    if image_shape is not None:
        h, w = image_shape
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, w - 1)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, h - 1)
    return out


# ----------------------------------------------------------------------------------------------
# crops


def range_mask(points: np.ndarray, point_cloud_range) -> np.ndarray:
    """bool (N,): x and y inside the range, bounds inclusive; z is left to the voxelizer
    (upstream mask_points_by_range, used by mask_points_and_boxes_outside_range)."""
    p = check_array("points", points, shape=(None, None))
    r = np.asarray(point_cloud_range, dtype=np.float64).ravel()
    if r.shape != (6,):
        raise ValueError(f"point_cloud_range: expected 6 values, got {r.shape}")
    return (p[:, 0] >= r[0]) & (p[:, 0] <= r[3]) & (p[:, 1] >= r[1]) & (p[:, 1] <= r[4])


def boxes_range_mask(boxes: np.ndarray, point_cloud_range) -> np.ndarray:
    """bool (N,): box centres inside the range on all three axes, inclusive (upstream
    mask_boxes_outside_range_numpy with use_center_to_filter=True)."""
    b = check_array("boxes", boxes, shape=(None, None))
    r = np.asarray(point_cloud_range, dtype=np.float64).ravel()
    c = b[:, 0:3]
    return ((c >= r[0:3]) & (c <= r[3:6])).all(axis=1)


def fov_crop(points: np.ndarray, calib: Calibration, image_shape) -> np.ndarray:
    """The rows of (N, C) LiDAR points whose xyz project inside image_2 with depth >= 0 (FOV_POINTS_ONLY)."""
    p = check_array("points", points, shape=(None, None))
    if p.shape[0] == 0:
        return p
    return p[calib.fov_mask(np.ascontiguousarray(p[:, 0:3]), image_shape)]
