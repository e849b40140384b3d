"""ops.projection gradients w.r.t. the points against torch autograd in float64.

Bound models (chain envelope, see validation/test_projection_cv2.py `projection_bounds` for the forward):
the gradient dq_j = sum_k duv_k (P[k, j] - [j == 2] uv_k) / q_z + ddepth P[2, j] adds a few roundings to
the forward's (n_h + 6) and dp = M^T dq a 3-term sum: |error| <= 2 gamma_(n_h + 10) |M|^T env_dq with
env_dq the same expression on absolute values; lidar_to_rect_backward (dp = M^T drect): dot, n = 3 + 2.
"""

import numpy as np

from cmfiou_ref.ops.projection import lidar_to_img, lidar_to_img_backward, lidar_to_rect, lidar_to_rect_backward
from tests.test_projection import P2, R0, TR
from cmfiou_ref.testing.bounds import dot_bound, gamma, pair_bound
from validation._refs import require
from validation.test_projection_cv2 import CHAIN, projection_bounds

REFERENCE = "torch"


def test_lidar_to_img_grad_matches_torch(xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    rng = np.random.default_rng(3)
    n = 400
    pts = np.stack([rng.uniform(5, 70, n), rng.uniform(-30, 30, n), rng.uniform(-3, 1, n)], axis=1)
    duv, ddepth, drect = rng.standard_normal((n, 2)), rng.standard_normal(n), rng.standard_normal((n, 3))
    uv, depth, cache = lidar_to_img(pts, P2, R0, TR)
    rect, rcache = lidar_to_rect(pts, R0, TR)

    p = torch.tensor(pts, requires_grad=True)
    M = torch.tensor(R0 @ TR)
    P = torch.tensor(P2)
    q = p @ M[:, :3].T + M[:, 3]
    h = q @ P[:, :3].T + P[:, 3]
    uv_t = h[:, :2] / q[:, 2:3]
    depth_t = h[:, 2] - P[2, 3]
    ((uv_t * torch.tensor(duv)).sum() + (depth_t * torch.tensor(ddepth)).sum()).backward()
    b_uv, b_depth, env_q, n_h = projection_bounds(pts, P2, R0, TR, np.float64)
    xcheck.within("uv", uv, uv_t.detach().numpy(), b_uv, CHAIN)
    xcheck.within("depth", depth, depth_t.detach().numpy(), b_depth, CHAIN)
    Pa, Ma = np.abs(P2), np.abs(R0 @ TR)[:, :3]
    z = np.abs(q.detach().numpy()[:, 2:3])
    env_dq = (np.abs(duv) / z) @ Pa[:2, :3] + np.abs(ddepth)[:, None] * Pa[2, :3]
    env_dq[:, 2] += (np.abs(duv) * np.abs(uv)).sum(1) / z[:, 0]
    b_dp = 2 * gamma(n_h + 10, np.float64) * (env_dq @ Ma)
    xcheck.within("dpoints (lidar_to_img)", lidar_to_img_backward(duv, ddepth, cache), p.grad.numpy(), b_dp, CHAIN)

    p2 = torch.tensor(pts, requires_grad=True)
    (((p2 @ M[:, :3].T + M[:, 3]) * torch.tensor(drect)).sum()).backward()
    xcheck.within("dpoints (lidar_to_rect)", lidar_to_rect_backward(drect, rcache), p2.grad.numpy(),
                  pair_bound(dot_bound(np.abs(drect) @ Ma, 3 + 2, np.float64)), "dot: 2 gamma_n sum|terms|")
