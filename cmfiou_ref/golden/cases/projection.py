"""Golden cases of ops.projection: LiDAR -> rect -> image with the gradient w.r.t. the points, and back."""

import numpy as np

from ...ops.projection import fov_mask, img_to_lidar, lidar_to_img, lidar_to_img_backward, lidar_to_rect
from ..registry import register

# KITTI training/calib/000000.txt
_P2 = [[7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01],
       [0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01],
       [0.0, 0.0, 1.0, 4.981016e-03]]
_R0 = [[9.999128e-01, 1.009263e-02, -8.511932e-03],
       [-1.012729e-02, 9.999406e-01, -4.037671e-03],
       [8.470675e-03, 4.123522e-03, 9.999556e-01]]
_TR = [[6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02],
       [-1.162982e-03, 2.749836e-03, -9.999955e-01, -6.127237e-02],
       [9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01]]
_IMAGE_SHAPE = [375, 1242]


def _case(rng, n, dtype):
    P2, R0, Tr = (np.array(m, dtype=np.float64) for m in (_P2, _R0, _TR))
    # mostly in front of the camera, some behind it (they project, mirrored, and fail the FOV mask)
    pts = np.stack([rng.uniform(-10, 70, n), rng.uniform(-40, 40, n), rng.uniform(-3, 1, n)], axis=1).astype(dtype)
    pts[np.abs(pts[:, 0]) < 1.0, 0] += 2.0  # keep rect z away from 0
    pts_rect, _ = lidar_to_rect(pts, R0, Tr)
    uv, depth, cache = lidar_to_img(pts, P2, R0, Tr)
    duv = rng.standard_normal(uv.shape).astype(dtype)
    ddepth = rng.standard_normal(depth.shape).astype(dtype)
    return {"in/points": pts, "in/P2": P2, "in/R0": R0, "in/Tr_velo_to_cam": Tr,
            "in/image_shape": np.array(_IMAGE_SHAPE, np.int64), "in/duv": duv, "in/ddepth": ddepth,
            "out/pts_rect": pts_rect, "out/uv": uv, "out/depth": depth,
            "out/fov_mask": fov_mask(uv, depth, tuple(_IMAGE_SHAPE)),
            "out/img_to_lidar": img_to_lidar(uv[:, 0].copy(), uv[:, 1].copy(), depth, P2, R0, Tr),
            "grad/points": lidar_to_img_backward(duv, ddepth, cache)}


@register("projection", "kitti_f64", seed=21, params={"n": 64})
def _kitti_f64(rng, n):
    return _case(rng, n, np.float64)


@register("projection", "kitti_f32", seed=22, dtype="float32", params={"n": 64},
          tol={"out/uv": (1e-5, 1e-3, "pixels of ~1e3: float32 ulp ~6e-5, rounding in M = R0 @ Tr and P2"),
               "out/img_to_lidar": (1e-5, 1e-4, "metres of ~70 after two float32 transforms")})
def _kitti_f32(rng, n):
    return _case(rng, n, np.float32)
