"""ops.projection against cv2.projectPoints and a float64 numpy computation.

KITTI's P2 = K [I | K^-1 p4] has a translation column p4 (K = P2[:, :3], upper triangular with a
last row [0, 0, 1]), so P2 @ [q, 1] = K (q + K^-1 p4): cv2.projectPoints with camera matrix K,
no distortion, rotation R and translation t + K^-1 p4 gives the same homogeneous coordinates. cv2
then divides by their third entry, q_z + P2[2, 3], while OpenPCDet (and we) divide by the rect z
q_z; the equivalent check is therefore uv_cv2 * (q_z + P2[2, 3]) / q_z == uv.
"""

import numpy as np

from cmfiou_ref.ops.projection import lidar_to_img, lidar_to_rect, rect_to_img
from tests.test_projection import P2, R0, TR
from validation._refs import require


def _front(rng, n):
    return np.stack([rng.uniform(5, 70, n), rng.uniform(-30, 30, n), rng.uniform(-3, 1, n)], axis=1)


def _cv2_project(cv2, pts, R, t, P):
    K = P[:, :3]
    tvec = t + np.linalg.solve(K, P[:, 3])
    rvec, _ = cv2.Rodrigues(R)
    img, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, K, None)
    return img.reshape(-1, 2)


def _rel(a, b):
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def test_rect_to_img_matches_cv2_kitti_calib():
    cv2 = require("cv2", "pip install opencv-python-headless")
    rng = np.random.default_rng(0)
    rect, _ = lidar_to_rect(_front(rng, 500), R0, TR)
    uv, depth, _ = rect_to_img(rect, P2)
    ref = _cv2_project(cv2, rect, np.eye(3), np.zeros(3), P2)
    ref = ref * ((rect[:, 2] + P2[2, 3]) / rect[:, 2])[:, None]
    # pixels of ~1e3: the cv2 path goes through K^-1 and back, a few ulp of 1e3
    np.testing.assert_allclose(uv, ref, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(depth, rect[:, 2])


def test_lidar_to_img_matches_cv2_rigid_calib():
    """A random exactly-rigid R0 @ Tr, so cv2's rotation vector represents it without loss."""
    cv2 = require("cv2", "pip install opencv-python-headless")
    rng = np.random.default_rng(1)
    # a small perturbation of KITTI's axis swap, keeping points in front of the camera
    base = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    rvec_small = rng.normal(0, 0.05, 3)
    Rs, _ = cv2.Rodrigues(rvec_small)
    R = Rs @ base
    Tr = np.hstack([R, rng.normal(0, 0.3, (3, 1))])
    pts = _front(rng, 500)
    uv, depth, _ = lidar_to_img(pts, P2, np.eye(3), Tr)
    rect = pts @ R.T + Tr[:, 3]
    ref = _cv2_project(cv2, pts, R, Tr[:, 3], P2) * ((rect[:, 2] + P2[2, 3]) / rect[:, 2])[:, None]
    np.testing.assert_allclose(uv, ref, rtol=1e-11, atol=1e-8)


def test_lidar_to_img_matches_float64_numpy():
    rng = np.random.default_rng(2)
    pts = _front(rng, 1000)
    hom = np.hstack([pts, np.ones((1000, 1))])
    rect = hom @ TR.T @ R0.T                       # OpenPCDet lidar_to_rect (float64)
    h2 = np.hstack([rect, np.ones((1000, 1))]) @ P2.T
    ref_uv = h2[:, :2] / rect[:, 2:3]              # OpenPCDet rect_to_img
    ref_depth = h2[:, 2] - P2[2, 3]
    for dtype, rtol, atol in ((np.float64, 1e-13, 1e-10), (np.float32, 2e-6, 5e-3)):
        uv, depth, _ = lidar_to_img(pts.astype(dtype), P2, R0, TR)
        np.testing.assert_allclose(uv, ref_uv, rtol=rtol, atol=atol)
        np.testing.assert_allclose(depth, ref_depth, rtol=rtol, atol=atol * 1e-2)
