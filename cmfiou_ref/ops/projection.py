"""KITTI calibration transforms: LiDAR -> rectified camera -> image (u, v, depth), the inverses, the FOV mask.

Mirrors OpenPCDet `pcdet/utils/calibration_kitti.py` (Calibration.lidar_to_rect, rect_to_img,
lidar_to_img, img_to_rect, rect_to_lidar) and `KittiDataset.get_fov_flag`.

Math (p a point; R0 (3, 3) = R0_rect; Tr (3, 4) = Tr_velo_to_cam; P2 (3, 4)):
    lidar_to_rect:  M = R0 @ Tr  (3, 4)          pts_rect = M[:, :3] @ p + M[:, 3]
    rect_to_img:    h_k = P2[k, :3] @ q + P2[k, 3]   (q = pts_rect, k = 0, 1)
                    u = h_0 / q_z,  v = h_1 / q_z,  depth = P2[2, :3] @ q
        As upstream: u, v are divided by the rect z (pts_rect_hom[:, 2]), NOT by the third
        homogeneous coordinate h_2 = depth + P2[2, 3]; and depth is upstream's
        `pts_2d_hom[:, 2] - P2[2, 3]`, written without the add-then-subtract round trip. For
        KITTI's P2 (third row [0, 0, 1, t]) depth is the rect z, bit for bit.
    lidar_to_img:   rect_to_img(lidar_to_rect(p)).
    img_to_rect:    x = (u - cu) * d / fu + tx,  y = (v - cv) * d / fv + ty,  z = d
                    (cu, cv, fu, fv = P2[0, 2], P2[1, 2], P2[0, 0], P2[1, 1];
                     tx = P2[0, 3] / -fu, ty = P2[1, 3] / -fv; OpenPCDet img_to_rect). It inverts
                    rect_to_img exactly when P2 has no skew (P2[0, 1] = P2[1, 0] = 0) and its third
                    row is [0, 0, 1, *], as KITTI's is.
    rect_to_lidar:  the first three rows of inv([[M], [0, 0, 0, 1]]) applied to [q, 1] (OpenPCDet
                    inverts the padded 4x4 R0_ext @ V2C_ext the same way).
    img_to_lidar:   rect_to_lidar(img_to_rect(u, v, d)).
    fov_mask:       0 <= u < W and 0 <= v < H and depth >= 0  (get_fov_flag, margin 0).

Backward (w.r.t. the points only; the calibration is constant):
    lidar_to_rect: dp = M[:, :3]^T dpts_rect
    rect_to_img:   dq_j = sum_{k=0,1} duv_k (P2[k, j] - [j == 2] uv_k) / q_z + ddepth P2[2, j]
The inverses (img_to_rect, rect_to_lidar, img_to_lidar) and fov_mask are not differentiable here
(no backward; they serve pseudo-point generation and cropping, which no gradient passes through).

Frames: LiDAR (x forward, y left, z up), rect = rectified camera 0 (x right, y down, z forward),
pixels (u, v) = (column, row) of image_2, metres.

Shapes and dtypes: points / pts_rect (N, 3), uv (N, 2), depth (N,), u, v (N,), float32 or float64;
every output has the points' dtype. Matrices: float64 or the points' dtype; the products (M, the
4x4 inverse) are formed in float64, then cast to the points' dtype, and the per-point arithmetic runs
in that dtype in a fixed order. (Upstream multiplies float32 matrices in float32 through BLAS; the
two agree to float32 rounding.)

Edge rules:
    - N = 0 gives empty outputs.
    - A point with rect z = 0 gets non-finite u, v (x / 0, as upstream numpy) and its backward is
      non-finite; fov_mask treats non-finite u or v as outside (every comparison with NaN is false),
      so it accepts them (depth must be finite).
    - Points behind the camera (depth < 0) still project (mirrored); fov_mask drops them.
    - NaN / inf in points, matrices, u, v or depth: ValueError naming the argument. Wrong matrix
      shapes: ValueError naming the matrix. A singular R0 (condition number > 1e12), or for the
      inverses a singular padded 4x4 R0 @ Tr or fu = 0 / fv = 0: ValueError naming the matrix.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._jit import njit
from ..checks import InputError, check_array, check_float

_MAX_COND = 1e12


# ------------------------------------------------------------------------------------------------
# kernels


@njit
def _affine_forward(out, pts, M):
    # out: (N, 3), pts: (N, 3), M: (3, 4) in the points' dtype
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        for k in range(3):
            out[i, k] = M[k, 0] * x + M[k, 1] * y + M[k, 2] * z + M[k, 3]


@njit
def _affine_backward(dpts, dout, M):
    # dpts: (N, 3) zeroed by the caller, dout: (N, 3), M: (3, 4)
    for i in range(dout.shape[0]):
        for k in range(3):
            g = dout[i, k]
            # forward: out[i, k] = M[k, 0] * x + M[k, 1] * y + M[k, 2] * z + M[k, 3]
            dpts[i, 0] += M[k, 0] * g
            dpts[i, 1] += M[k, 1] * g
            dpts[i, 2] += M[k, 2] * g


@njit
def _rect_to_img_forward(uv, depth, pts, P2):
    # uv: (N, 2), depth: (N,), pts: (N, 3) rect, P2: (3, 4) in the points' dtype
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        for k in range(2):
            uv[i, k] = (P2[k, 0] * x + P2[k, 1] * y + P2[k, 2] * z + P2[k, 3]) / z
        depth[i] = P2[2, 0] * x + P2[2, 1] * y + P2[2, 2] * z


@njit
def _rect_to_img_backward(dpts, duv, ddepth, pts, uv, P2):
    # dpts: (N, 3) zeroed by the caller, duv: (N, 2), ddepth: (N,), pts: (N, 3), uv: (N, 2), P2: (3, 4)
    for i in range(pts.shape[0]):
        z = pts[i, 2]
        for k in range(2):
            g = duv[i, k] / z
            # forward: uv[i, k] = (P2[k, 0] * x + P2[k, 1] * y + P2[k, 2] * z + P2[k, 3]) / z
            dpts[i, 0] += P2[k, 0] * g
            dpts[i, 1] += P2[k, 1] * g
            dpts[i, 2] += (P2[k, 2] - uv[i, k]) * g
        # forward: depth[i] = P2[2, 0] * x + P2[2, 1] * y + P2[2, 2] * z
        dpts[i, 0] += P2[2, 0] * ddepth[i]
        dpts[i, 1] += P2[2, 1] * ddepth[i]
        dpts[i, 2] += P2[2, 2] * ddepth[i]


# ------------------------------------------------------------------------------------------------
# validation helpers


def _points(name, x):
    x = check_float(name, x, shape=(None, 3))
    return np.ascontiguousarray(x)


def _matrix(name, m, shape, dtype):
    m = check_array(name, m, shape=shape, kind="f")
    if m.dtype != np.float64 and m.dtype != dtype:
        raise InputError(f"{name}: expected dtype float64 or {dtype} (the points' dtype), got {m.dtype}")
    return m.astype(np.float64)


def _check_invertible(name, m):
    c = np.linalg.cond(m)
    if not np.isfinite(c) or c > _MAX_COND:
        raise InputError(f"{name}: expected an invertible matrix, got condition number {c:.3g}")


def _rect_matrix(R0, Tr, dtype):
    """M = R0 @ Tr (3, 4) in float64, after checking shapes, dtypes and R0's invertibility."""
    R0 = _matrix("R0", R0, (3, 3), dtype)
    Tr = _matrix("Tr_velo_to_cam", Tr, (3, 4), dtype)
    _check_invertible("R0", R0)
    return R0 @ Tr


# ------------------------------------------------------------------------------------------------
# forward transforms with backward


class LidarToRectCache(NamedTuple):
    M: np.ndarray  # (3, 4) R0 @ Tr in the points' dtype
    n_points: int
    dtype: np.dtype


def lidar_to_rect(points: np.ndarray, R0: np.ndarray, Tr_velo_to_cam: np.ndarray):
    """LiDAR points -> rectified camera frame.

    Args:
        points: (N, 3) float32/float64 LiDAR xyz.
        R0: (3, 3) R0_rect; Tr_velo_to_cam: (3, 4); float64 or the points' dtype.

    Returns:
        pts_rect (N, 3) of the points' dtype, and the cache for `lidar_to_rect_backward`.
    """
    points = _points("points", points)
    M = _rect_matrix(R0, Tr_velo_to_cam, points.dtype).astype(points.dtype)
    out = np.empty_like(points)
    _affine_forward(out, points, M)
    return out, LidarToRectCache(M, points.shape[0], points.dtype)


def lidar_to_rect_backward(dpts_rect: np.ndarray, cache: LidarToRectCache) -> np.ndarray:
    """dpoints (N, 3) for the upstream gradient dpts_rect (N, 3)."""
    d = check_float("dpts_rect", dpts_rect, shape=(cache.n_points, 3), dtype=cache.dtype)
    dpoints = np.zeros((cache.n_points, 3), dtype=cache.dtype)
    _affine_backward(dpoints, np.ascontiguousarray(d), cache.M)
    return dpoints


class RectToImgCache(NamedTuple):
    pts_rect: np.ndarray  # (N, 3)
    uv: np.ndarray  # (N, 2)
    P2: np.ndarray  # (3, 4) in the points' dtype


def rect_to_img(pts_rect: np.ndarray, P2: np.ndarray):
    """Rectified camera points -> image_2 pixels and depth (OpenPCDet rect_to_img, see module docstring).

    Args:
        pts_rect: (N, 3) float32/float64.
        P2: (3, 4), float64 or the points' dtype.

    Returns:
        uv (N, 2), depth (N,) of the points' dtype, and the cache for `rect_to_img_backward`.
    """
    pts_rect = _points("pts_rect", pts_rect)
    P = _matrix("P2", P2, (3, 4), pts_rect.dtype).astype(pts_rect.dtype)
    n = pts_rect.shape[0]
    uv = np.empty((n, 2), dtype=pts_rect.dtype)
    depth = np.empty(n, dtype=pts_rect.dtype)
    with np.errstate(divide="ignore", invalid="ignore"):
        _rect_to_img_forward(uv, depth, pts_rect, P)
    return uv, depth, RectToImgCache(pts_rect, uv, P)


def rect_to_img_backward(duv: np.ndarray, ddepth: np.ndarray, cache: RectToImgCache) -> np.ndarray:
    """dpts_rect (N, 3) for the upstream gradients duv (N, 2) and ddepth (N,)."""
    n = cache.pts_rect.shape[0]
    dt = cache.pts_rect.dtype
    duv = check_float("duv", duv, shape=(n, 2), dtype=dt)
    ddepth = check_float("ddepth", ddepth, shape=(n,), dtype=dt)
    dpts = np.zeros((n, 3), dtype=dt)
    _rect_to_img_backward(dpts, np.ascontiguousarray(duv), np.ascontiguousarray(ddepth), cache.pts_rect,
                          cache.uv, cache.P2)
    return dpts


class LidarToImgCache(NamedTuple):
    rect: LidarToRectCache
    img: RectToImgCache


def lidar_to_img(points: np.ndarray, P2: np.ndarray, R0: np.ndarray, Tr_velo_to_cam: np.ndarray):
    """LiDAR points -> image_2 pixels and depth: rect_to_img(lidar_to_rect(points)).

    Returns:
        uv (N, 2), depth (N,) of the points' dtype, and the cache for `lidar_to_img_backward`.
    """
    pts_rect, c1 = lidar_to_rect(points, R0, Tr_velo_to_cam)
    P2 = _matrix("P2", P2, (3, 4), pts_rect.dtype)  # checked against the points' dtype, not pts_rect's
    uv, depth, c2 = rect_to_img(pts_rect, P2)
    return uv, depth, LidarToImgCache(c1, c2)


def lidar_to_img_backward(duv: np.ndarray, ddepth: np.ndarray, cache: LidarToImgCache) -> np.ndarray:
    """dpoints (N, 3) for the upstream gradients duv (N, 2) and ddepth (N,)."""
    return lidar_to_rect_backward(rect_to_img_backward(duv, ddepth, cache.img), cache.rect)


# ------------------------------------------------------------------------------------------------
# inverses (not differentiable) and the FOV mask


def img_to_rect(u: np.ndarray, v: np.ndarray, depth: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """Pixels and rect depth -> rectified camera points (OpenPCDet img_to_rect). Not differentiable.

    Args:
        u, v, depth: (N,) float32/float64 (one dtype).
        P2: (3, 4), float64 or that dtype; fu = P2[0, 0] and fv = P2[1, 1] must be non-zero.

    Returns:
        pts_rect (N, 3) of the inputs' dtype.
    """
    depth = check_float("depth", depth, shape=(None,))
    n = depth.shape[0]
    u = check_float("u", u, shape=(n,), dtype=depth.dtype)
    v = check_float("v", v, shape=(n,), dtype=depth.dtype)
    P = _matrix("P2", P2, (3, 4), depth.dtype)
    if P[0, 0] == 0 or P[1, 1] == 0:
        raise InputError(f"P2: expected non-zero focal lengths P2[0, 0], P2[1, 1], got {P[0, 0]!r}, {P[1, 1]!r}")
    P = P.astype(depth.dtype)
    cu, cv, fu, fv = P[0, 2], P[1, 2], P[0, 0], P[1, 1]
    tx, ty = P[0, 3] / -fu, P[1, 3] / -fv
    out = np.empty((n, 3), dtype=depth.dtype)
    out[:, 0] = ((u - cu) * depth) / fu + tx
    out[:, 1] = ((v - cv) * depth) / fv + ty
    out[:, 2] = depth
    return out


def rect_to_lidar(pts_rect: np.ndarray, R0: np.ndarray, Tr_velo_to_cam: np.ndarray) -> np.ndarray:
    """Rectified camera points -> LiDAR, the inverse of lidar_to_rect via the padded 4x4 inverse.

    Not differentiable. Raises ValueError naming Tr_velo_to_cam when R0 @ Tr is singular.
    """
    pts_rect = _points("pts_rect", pts_rect)
    M = _rect_matrix(R0, Tr_velo_to_cam, pts_rect.dtype)
    M4 = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    c = np.linalg.cond(M4)
    if not np.isfinite(c) or c > _MAX_COND:
        raise InputError(f"Tr_velo_to_cam: R0 @ Tr_velo_to_cam is not invertible (condition number {c:.3g})")
    inv = np.linalg.inv(M4)[:3].astype(pts_rect.dtype)
    out = np.empty_like(pts_rect)
    _affine_forward(out, pts_rect, inv)
    return out


def img_to_lidar(u: np.ndarray, v: np.ndarray, depth: np.ndarray, P2: np.ndarray, R0: np.ndarray,
                 Tr_velo_to_cam: np.ndarray) -> np.ndarray:
    """Pixels and rect depth -> LiDAR points: rect_to_lidar(img_to_rect(u, v, depth)). Not differentiable."""
    pts_rect = img_to_rect(u, v, depth, P2)
    return rect_to_lidar(pts_rect, R0, Tr_velo_to_cam)


def _positive_int(s) -> bool:
    # a real number (not bool, str or None) that is a positive integer
    if isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, float, np.integer, np.floating)):
        return False
    return bool(np.isfinite(s)) and float(s).is_integer() and s > 0


def fov_mask(uv: np.ndarray, depth: np.ndarray, image_shape) -> np.ndarray:
    """bool (N,): 0 <= u < W, 0 <= v < H and depth >= 0 (OpenPCDet get_fov_flag).

    Args:
        uv: (N, 2) float (non-finite entries allowed: they are outside).
        depth: (N,) float, finite.
        image_shape: (H, W) positive integers.
    """
    uv = check_array("uv", uv, shape=(None, 2), kind="f", finite=False)
    depth = check_array("depth", depth, shape=(uv.shape[0],), kind="f")
    shape = tuple(image_shape) if isinstance(image_shape, (tuple, list, np.ndarray)) else None
    if shape is None or len(shape) != 2 or not all(_positive_int(s) for s in shape):
        raise InputError(f"image_shape: expected (H, W) positive integers, got {image_shape!r}")
    H, W = int(shape[0]), int(shape[1])
    u, v = uv[:, 0], uv[:, 1]
    return (u >= 0) & (u < W) & (v >= 0) & (v < H) & (depth >= 0)
