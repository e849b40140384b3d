"""ops.projection against cv2.projectPoints and a float64 numpy computation.

KITTI's P2 = K [I | K^-1 p4] has a translation column p4 (K = P2[:, :3], upper triangular with a
last row [0, 0, 1]), so P2 @ [q, 1] = K (q + K^-1 p4): cv2.projectPoints with camera matrix K,
no distortion, rotation R and translation t + K^-1 p4 gives the same homogeneous coordinates. cv2
then divides by their third entry, q_z + P2[2, 3], while OpenPCDet (and we) divide by the rect z
q_z; the equivalent check is therefore uv_cv2 * (q_z + P2[2, 3]) / q_z == uv.

Bound models:
    - ours vs the float64 numpy formula (chain envelope, `projection_bounds`): q = M p + m and
      h = P [q, 1] are sums of 4 terms (n counts them, plus the roundings of M = R0 Tr, of the cast to
      the points' dtype and of the input), uv = h / q_z adds the relative error of q_z and one division:
          |duv| <= gamma_nh |P| [env_q, 1] / |q_z| + |uv| gamma_nq env_q,z / |q_z| + u |uv|,
      env_q = |R0| (|Tr| [|p|, 1]) the same chain on absolute values; twice that for two implementations.
    - ours vs cv2.projectPoints (tolerance): cv2 goes through K^-1 p4, a rotation vector and the
      normalised coordinates X / Z, whose rounding this project does not model term by term; stated
      tolerance: rtol 1e-12 (~ 4500 u) + 1e-9 px (~ 1e3 px x 1e-12), as before.
"""

import numpy as np

from cmfiou_ref.ops.projection import lidar_to_img, lidar_to_rect, rect_to_img
from tests.test_projection import P2, R0, TR
from cmfiou_ref.testing.bounds import gamma, unit_roundoff
from validation._refs import require

REFERENCE = "cv2"
CHAIN = "chain envelope: 2 x (gamma_nh |P|[env_q,1]/|q_z| + |uv| gamma_nq env_qz/|q_z| + u|uv|)"


def projection_bounds(pts, P, R0, Tr, dtype):
    """Per-element pair bounds (uv (N, 2), depth (N,), env_q (N, 3), n_h) of lidar_to_img in `dtype`."""
    p = np.abs(np.asarray(pts, dtype=np.float64))
    Tr_ = np.vstack([np.asarray(Tr, dtype=np.float64), [0, 0, 0, 1]])
    env_q = (np.abs(np.asarray(R0, dtype=np.float64)) @ (np.abs(Tr_[:3]) @ np.hstack([p, np.ones((len(p), 1))]).T)).T
    # q: a 4-term sum (gamma_4), M = R0 Tr formed in float64 (3-term sums), M cast, the input cast
    n_q = 4 + 3 + 2
    n_h = n_q + 4 + 1  # h: a 4-term sum of q and P's cast
    Pa = np.abs(np.asarray(P, dtype=np.float64))
    env_h = np.hstack([env_q, np.ones((len(p), 1))]) @ Pa.T
    q = (np.asarray(R0, np.float64) @ (Tr_[:3] @ np.hstack([np.asarray(pts, np.float64), np.ones((len(p), 1))]).T)).T
    z = np.abs(q[:, 2])
    uv = (np.hstack([q, np.ones((len(p), 1))]) @ np.asarray(P, np.float64).T)[:, :2] / q[:, 2:3]
    g_h, g_q, u = gamma(n_h, dtype), gamma(n_q, dtype), unit_roundoff(dtype)
    b_uv = g_h * env_h[:, :2] / z[:, None] + np.abs(uv) * (g_q * env_q[:, 2:3] / z[:, None]) + u * np.abs(uv)
    b_depth = g_h * (env_q @ Pa[2, :3])
    return 2 * b_uv, 2 * b_depth, env_q, n_h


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


def test_rect_to_img_matches_cv2_kitti_calib(xcheck):
    cv2 = require("cv2", "pip install opencv-python-headless")
    rng = np.random.default_rng(0)
    rect, _ = lidar_to_rect(_front(rng, 500), R0, TR)
    uv, depth, _ = rect_to_img(rect, P2)
    ref = _cv2_project(cv2, rect, np.eye(3), np.zeros(3), P2)
    ref = ref * ((rect[:, 2] + P2[2, 3]) / rect[:, 2])[:, None]
    # pixels of ~1e3: the cv2 path goes through K^-1 and back, a few ulp of 1e3
    xcheck.tolerance("uv", uv, ref, 1e-12, 1e-9, "cv2's K^-1 / rotation-vector path is not modelled term by term")
    xcheck.exact("depth", depth, rect[:, 2], "exact: KITTI's P2 third row is [0, 0, 1, t] (depth = q_z)")


def test_lidar_to_img_matches_cv2_rigid_calib(xcheck):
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
    xcheck.tolerance("uv", uv, ref, 1e-11, 1e-8, "cv2's Rodrigues / K^-1 path is not modelled term by term")


def test_lidar_to_img_matches_float64_numpy(xcheck):
    rng = np.random.default_rng(2)
    pts = _front(rng, 1000)
    hom = np.hstack([pts, np.ones((1000, 1))])
    rect = hom @ TR.T @ R0.T                       # OpenPCDet lidar_to_rect (float64)
    h2 = np.hstack([rect, np.ones((1000, 1))]) @ P2.T
    ref_uv = h2[:, :2] / rect[:, 2:3]              # OpenPCDet rect_to_img
    ref_depth = h2[:, 2] - P2[2, 3]
    xcheck.reference, xcheck.version = "numpy", np.__version__
    for dtype in (np.float64, np.float32):
        uv, depth, _ = lidar_to_img(pts.astype(dtype), P2, R0, TR)
        b_uv, b_depth, _, _ = projection_bounds(pts, P2, R0, TR, dtype)
        name = np.dtype(dtype).name
        xcheck.within(f"uv {name}", uv, ref_uv, b_uv, CHAIN)
        xcheck.within(f"depth {name}", depth, ref_depth, b_depth, CHAIN)
