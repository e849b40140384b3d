"""Golden cases of ops.projection: LiDAR -> rect -> image with the gradient w.r.t. the points, and back.

M = R0 @ Tr is a numpy matmul (BLAS) and the way back inverts the padded 4 x 4 matrix with LAPACK, so
both cases are exact=False with the 'envelope' bound (golden.envelope): the affine maps and the
perspective division modelled operation by operation, the inverse with the first-order perturbation
term |X| e_M |X| plus the LU rounding term c_n u |X| |L| |U| |X| (Higham §14.3, c_n = 3n, n = 4).
The FOV mask (bool) compares exactly: the bound generation asserts every comparison's margin."""

import numpy as np

from ...ops.projection import fov_mask, img_to_lidar, lidar_to_img, lidar_to_img_backward, lidar_to_rect
from ..envelope import Env, concat, esum, linear, margin_ok
from ..inputs import bell
from ..bound_models import envelope_bounds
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


# ---- envelopes of the projection chain (shared with the data cases) --------------------------------
def env_rect_matrix(R0, Tr, dt):
    """M = R0 @ Tr in float64 (BLAS, 3 products per element), then stored in the points' dtype."""
    R = Env(np.asarray(R0, np.float64))
    T = Env(np.asarray(Tr, np.float64))
    return linear(R, T.transpose(1, 0)).cast(dt)


def env_affine(pts: Env, M: Env) -> Env:
    """out = M[:, :3] p + M[:, 3] per point (the numba _affine_forward; any order)."""
    return linear(pts, M[:, :3], M[:, 3])


def env_rect_to_img(q: Env, P: Env):
    """uv = (P[k, :3] q + P[k, 3]) / q_z (k = 0, 1), depth = P[2, :3] q."""
    h = linear(q, P[:2, :3], P[:2, 3])
    uv = h / q[:, 2:3]
    depth = linear(q, P[2:3, :3])[:, 0]
    return uv, depth


def env_img_to_rect(u: Env, v: Env, d: Env, P: Env) -> Env:
    cu, cv, fu, fv = P[0, 2], P[1, 2], P[0, 0], P[1, 1]
    tx, ty = P[0, 3] / -fu, P[1, 3] / -fv
    x = ((u - cu) * d) / fu + tx
    y = ((v - cv) * d) / fv + ty
    return concat([x[:, None], y[:, None], d[:, None]], axis=1)


def _lu_abs(m):
    """|L| |U| of LU with partial pivoting (rows permuted as LAPACK getrf does)."""
    a = np.array(m, np.float64)
    n = a.shape[0]
    perm = np.arange(n)
    lower = np.eye(n)
    for k in range(n):
        p = k + int(np.argmax(np.abs(a[k:, k])))
        a[[k, p]], perm[[k, p]] = a[[p, k]], perm[[p, k]]
        lower[[k, p], :k] = lower[[p, k], :k]
        for i in range(k + 1, n):
            lower[i, k] = a[i, k] / a[k, k]
            a[i, k:] -= lower[i, k] * a[k, k:]
    return np.abs(lower) @ np.abs(np.triu(a))


def env_inverse_rows(R0, Tr, dt) -> Env:
    """The first 3 rows of inv([[R0 @ Tr], [0, 0, 0, 1]]) (LAPACK, float64), stored in dt."""
    M = env_rect_matrix(R0, Tr, np.float64)
    M4v = np.vstack([M.v, [0.0, 0.0, 0.0, 1.0]])
    M4e = np.vstack([M.e, np.zeros(4)])
    X = np.linalg.inv(M4v)
    aX = np.abs(X)
    e = aX @ M4e @ aX + 3 * 4 * M.u * (aX @ _lu_abs(M4v) @ aX)
    return Env(X[:3], e[:3]).cast(dt)


def env_rect_to_lidar(q: Env, R0, Tr) -> Env:
    return env_affine(q, env_inverse_rows(R0, Tr, q_dtype(q)))


def q_dtype(x: Env):
    return np.float32 if x.u > 2.0 ** -40 else np.float64


# ---- the cases -----------------------------------------------------------------------------------
def _compute(ins, **_):
    pts, P2, R0, Tr = ins["in/points"], ins["in/P2"], ins["in/R0"], ins["in/Tr_velo_to_cam"]
    shape = tuple(int(s) for s in ins["in/image_shape"])
    pts_rect, _ = lidar_to_rect(pts, R0, Tr)
    uv, depth, cache = lidar_to_img(pts, P2, R0, Tr)
    return {"out/pts_rect": pts_rect, "out/uv": uv, "out/depth": depth, "out/fov_mask": fov_mask(uv, depth, shape),
            "out/img_to_lidar": img_to_lidar(uv[:, 0].copy(), uv[:, 1].copy(), depth, P2, R0, Tr),
            "grad/points": lidar_to_img_backward(ins["in/duv"], ins["in/ddepth"], cache)}


def _bounds(ins, outs, **_):
    dt = ins["in/points"].dtype
    p = Env(ins["in/points"], dtype=dt)
    P = Env(ins["in/P2"]).cast(dt)
    M = env_rect_matrix(ins["in/R0"], ins["in/Tr_velo_to_cam"], dt)
    q = env_affine(p, M)
    uv, depth = env_rect_to_img(q, P)
    H, W = (int(s) for s in ins["in/image_shape"])
    for name, val, err in (("u", uv.v[:, 0], uv.e[:, 0]), ("u - W", uv.v[:, 0] - W, uv.e[:, 0]),
                           ("v", uv.v[:, 1], uv.e[:, 1]), ("v - H", uv.v[:, 1] - H, uv.e[:, 1]),
                           ("depth", depth.v, depth.e)):
        margin_ok(val, err, f"fov_mask comparison {name}")
    back = env_rect_to_lidar(env_img_to_rect(uv[:, 0], uv[:, 1], depth, P), ins["in/R0"], ins["in/Tr_velo_to_cam"])
    # backward: g_k = duv_k / z; dq = sum_k P[k, :3] g_k (+ (P[k, 2] - uv_k) g_k for z) + P[2, :3] ddepth;
    # dpts_j = sum_k M[k, j] dq_k
    duv, dd = Env(ins["in/duv"], dtype=dt), Env(ins["in/ddepth"], dtype=dt)
    g = [duv[:, k] / q[:, 2] for k in range(2)]
    dq = [esum([P[0, j] * g[0], P[1, j] * g[1], P[2, j] * dd]) for j in range(2)]
    dq.append(esum([(P[0, 2] - uv[:, 0]) * g[0], (P[1, 2] - uv[:, 1]) * g[1], P[2, 2] * dd]))
    dpts = concat([esum([M[k, j] * dq[k] for k in range(3)])[:, None] for j in range(3)], axis=1)
    return envelope_bounds({"out/pts_rect": q, "out/uv": uv, "out/depth": depth, "out/img_to_lidar": back,
                            "grad/points": dpts},
                           "affine maps with the BLAS R0 @ Tr, perspective division, LAPACK inverse (first order)")


def _inputs(rng, n, dtype):
    P2, R0, Tr = (np.array(m, dtype=np.float64) for m in (_P2, _R0, _TR))
    # mostly in front of the camera, some behind it (they project, mirrored, and fail the FOV mask)
    pts = np.stack([rng.uniform(-10, 70, n), rng.uniform(-40, 40, n), rng.uniform(-3, 1, n)], axis=1).astype(dtype)
    pts[np.abs(pts[:, 0]) < 1.0, 0] += 2.0  # keep rect z away from 0
    return {"in/points": pts, "in/P2": P2, "in/R0": R0, "in/Tr_velo_to_cam": Tr,
            "in/image_shape": np.array(_IMAGE_SHAPE, np.int64), "in/duv": bell(rng, (n, 2)).astype(dtype),
            "in/ddepth": bell(rng, n).astype(dtype)}


@register("projection", "kitti_f64", seed=21, params={"n": 64}, exact=False, compute=_compute, bounds=_bounds)
def _kitti_f64(rng, n):
    return _inputs(rng, n, np.float64)


@register("projection", "kitti_f32", seed=22, dtype="float32", params={"n": 64}, exact=False, compute=_compute,
          bounds=_bounds)
def _kitti_f32(rng, n):
    return _inputs(rng, n, np.float32)
