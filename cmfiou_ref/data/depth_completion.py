"""Depth maps for the pseudo points: sparse LiDAR depth, classical CPU completion, KITTI depth PNGs.

- `sparse_depth_map(points, calib, image_shape)`: project LiDAR points into image_2 and keep, per pixel
  (the pixel whose centre is nearest: round(u), round(v)), the smallest depth. 0 = no point.
- `complete_depth(sparse)`: IP-Basic-style completion (Ku, Harakeh, Waslander, CRV 2018, "In Defense
  of Classical Image Processing"), all with OpenCV on float32:
    1. invert valid depths, d' = max_depth - d (so that dilation, a max filter, prefers NEAR
       surfaces, which occlude far ones), 0 stays "empty";
    2. dilate with a small diamond kernel (default 3x3, `dilation_kernel`);
    3. morphological closing with a full square kernel (default 3x3, `close_size`: fills the small
       holes between scan lines);
    4. fill the remaining small holes with a 7x7 full-kernel dilation (empty pixels only);
    5. extend the top-most valid value of each column up to the image top (the LiDAR sees less
       high than the camera), when `extrapolate`;
    6. fill the large holes with a 31x31 full-kernel dilation (empty pixels only);
    7. 5x5 median blur, then (`blur`) a 5x5 Gaussian applied to the valid pixels only
       ("gaussian", the default), or a 5x5 bilateral filter (sigma colour 1.5 m, sigma space 2 px;
       "bilateral"), or nothing ("none");
    8. re-invert: d = max_depth - d' on valid pixels.
  Pixels still empty after that stay 0. Depths above max_depth are clipped to it on input.
  IP-Basic's own KITTI setting is a 5x5 diamond, a 5x5 closing and the bilateral blur
  (DIAMOND_KERNEL_5, close_size=5, blur="bilateral"). On the synthetic scenes (sharp box edges,
  exact depth known; 22 frames, seeds 1 and 21) the defaults here measured best, as mean ratios to
  nearest-neighbour fill: 3x3 + gaussian MAE 0.83x / RMSE 0.85x, better on both in 22 of 22
  frames; 3x3 + bilateral 0.90x / 0.94x (16 of 22); 5x5 pair + gaussian 0.78x / 0.94x (16 of 22).
  The larger kernels bleed foreground depth over object edges, which RMSE punishes.
- `nearest_fill(sparse)`: the baseline: every pixel takes the depth of the nearest valid pixel
  (Euclidean, scipy.ndimage.distance_transform_edt; ties as scipy breaks them).
- `read_depth_png` / `write_depth_png`: KITTI depth maps, uint16 PNG, depth = value / 256, 0 = none
  (the alternative to completion: a dense depth map made by any network, e.g. PENet / TWISE).
- `depth_errors(pred, gt)`: MAE and RMSE in millimetres over the pixels where gt > 0.

Deterministic (no randomness; OpenCV filters are deterministic on one machine).
"""

from __future__ import annotations

import os
from typing import Dict, Tuple

import numpy as np

from ..checks import check_array
from ..npz import atomic_write_bytes
from .kitti import KittiFormatError, decode_image

DIAMOND_KERNEL_3 = np.array([[0, 1, 0],
                             [1, 1, 1],
                             [0, 1, 0]], dtype=np.uint8)
DIAMOND_KERNEL_5 = np.array([[0, 0, 1, 0, 0],
                             [0, 1, 1, 1, 0],
                             [1, 1, 1, 1, 1],
                             [0, 1, 1, 1, 0],
                             [0, 0, 1, 0, 0]], dtype=np.uint8)


def sparse_depth_map(points: np.ndarray, calib, image_shape: Tuple[int, int]) -> np.ndarray:
    """(H, W) float32 depth of the nearest LiDAR return in each pixel (0 = none).

    Args:
        points: (N, C >= 3) LiDAR points (x, y, z first).
        calib: data.calib.Calibration.
        image_shape: (H, W).
    """
    p = check_array("points", points, shape=(None, None))
    h, w = (int(s) for s in image_shape)
    out = np.zeros((h, w), np.float32)
    if p.shape[0] == 0:
        return out
    uv, depth = calib.lidar_to_img(np.ascontiguousarray(p[:, :3], dtype=np.float64))
    u = np.round(uv[:, 0])
    v = np.round(uv[:, 1])
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (depth > 0.1) & np.isfinite(uv).all(axis=1)
    u, v, depth = u[ok].astype(np.int64), v[ok].astype(np.int64), depth[ok]
    order = np.argsort(-depth, kind="stable")  # far first, so the nearest write wins
    out[v[order], u[order]] = depth[order]
    return out


def complete_depth(sparse: np.ndarray, max_depth: float = 100.0, extrapolate: bool = True,
                   blur: str = "gaussian", dilation_kernel: np.ndarray = DIAMOND_KERNEL_3,
                   close_size: int = 3) -> np.ndarray:
    """IP-Basic-style dense depth (H, W) float32 from a sparse map (0 = empty); see the module docstring."""
    import cv2

    d = check_array("sparse", sparse, shape=(None, None), kind="f").astype(np.float32, copy=True)
    if blur not in ("bilateral", "gaussian", "none"):
        raise ValueError(f"blur: expected 'bilateral', 'gaussian' or 'none', got {blur!r}")
    if d.size == 0:
        return d
    valid = d > 0.1
    d[~valid] = 0.0
    d[valid] = max_depth - np.minimum(d[valid], max_depth)
    d[valid] = np.maximum(d[valid], 0.1 + 1e-3)  # keep max-depth returns distinguishable from empty
    d = cv2.dilate(d, np.asarray(dilation_kernel, np.uint8))
    d = cv2.morphologyEx(d, cv2.MORPH_CLOSE, np.ones((int(close_size), int(close_size)), np.uint8))
    empty = d < 0.1
    d[empty] = cv2.dilate(d, np.ones((7, 7), np.uint8))[empty]
    if extrapolate:
        has = d > 0.1
        top = np.argmax(has, axis=0)
        rows = np.arange(d.shape[0])[:, None]
        fill = (rows < top[None, :]) & has.any(axis=0)[None, :]
        d[fill] = np.broadcast_to(d[top, np.arange(d.shape[1])][None, :], d.shape)[fill]
    empty = d < 0.1
    d[empty] = cv2.dilate(d, np.ones((31, 31), np.uint8))[empty]
    d = cv2.medianBlur(d, 5)
    if blur == "bilateral":
        d = cv2.bilateralFilter(d, 5, 1.5, 2.0)
    elif blur == "gaussian":
        valid = d > 0.1
        g = cv2.GaussianBlur(d, (5, 5), 0)
        d[valid] = g[valid]
    valid = d > 0.1
    d[valid] = max_depth - d[valid]
    d[~valid] = 0.0
    return d


def nearest_fill(sparse: np.ndarray) -> np.ndarray:
    """The nearest-neighbour baseline: each pixel gets the depth of the nearest non-zero pixel."""
    from scipy.ndimage import distance_transform_edt

    s = check_array("sparse", sparse, shape=(None, None), kind="f")
    if not (s > 0).any():
        return np.zeros_like(s, dtype=np.float32)
    _, (ii, jj) = distance_transform_edt(s <= 0, return_indices=True)
    return s[ii, jj].astype(np.float32)


def depth_errors(pred: np.ndarray, gt: np.ndarray, max_depth: float = np.inf) -> Dict[str, float]:
    """MAE and RMSE in millimetres over the pixels with 0 < gt <= max_depth; also the pixel count."""
    pred = check_array("pred", pred, shape=(None, None), kind="f")
    gt = check_array("gt", gt, shape=pred.shape, kind="f")
    m = (gt > 0) & (gt <= max_depth)
    err = (pred[m].astype(np.float64) - gt[m].astype(np.float64)) * 1000.0
    n = int(m.sum())
    if n == 0:
        return {"mae_mm": float("nan"), "rmse_mm": float("nan"), "pixels": 0}
    return {"mae_mm": float(np.abs(err).mean()), "rmse_mm": float(np.sqrt((err ** 2).mean())), "pixels": n}


def read_depth_png(path, expected_shape=None) -> np.ndarray:
    """A KITTI depth PNG (uint16, value / 256 m, 0 = none) as (H, W) float32 metres.

    Raises:
        KittiFormatError: undecodable, not a single-channel 16-bit image, or size != expected_shape.
    """
    with open(path, "rb") as f:
        img = decode_image(path, f.read())
    if img.dtype != np.uint16 or img.ndim != 2:
        raise KittiFormatError(path, 0, f"expected a single-channel uint16 depth PNG, got {img.dtype} {img.shape}")
    if expected_shape is not None and tuple(img.shape) != tuple(expected_shape):
        raise KittiFormatError(path, 0, f"depth map size (H, W) = {img.shape}, expected {tuple(expected_shape)}")
    return img.astype(np.float32) / 256.0


def write_depth_png(path, depth: np.ndarray) -> None:
    """Write (H, W) metres as a KITTI depth PNG: uint16 round(depth * 256); 0 or >= 256 m -> 0 (atomic)."""
    import cv2

    d = check_array("depth", np.asarray(depth), shape=(None, None), kind="f")
    v = np.round(d.astype(np.float64) * 256.0)
    v[(v < 0) | (v > 65535)] = 0
    ok, buf = cv2.imencode(".png", v.astype(np.uint16))
    if not ok:
        raise ValueError(f"write_depth_png: could not encode {path}")
    atomic_write_bytes(os.fspath(path), buf.tobytes())
