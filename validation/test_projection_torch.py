"""ops.projection gradients w.r.t. the points against torch autograd in float64."""

import numpy as np

from cmfiou_ref.ops.projection import lidar_to_img, lidar_to_img_backward, lidar_to_rect, lidar_to_rect_backward
from tests.test_projection import P2, R0, TR
from validation._refs import require


def test_lidar_to_img_grad_matches_torch():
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
    np.testing.assert_allclose(uv, uv_t.detach().numpy(), rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(depth, depth_t.detach().numpy(), rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(lidar_to_img_backward(duv, ddepth, cache), p.grad.numpy(), rtol=1e-11, atol=1e-12)

    p2 = torch.tensor(pts, requires_grad=True)
    (((p2 @ M[:, :3].T + M[:, 3]) * torch.tensor(drect)).sum()).backward()
    np.testing.assert_allclose(lidar_to_rect_backward(drect, rcache), p2.grad.numpy(), rtol=1e-13, atol=1e-13)
