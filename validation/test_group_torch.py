"""ops.group against torch autograd (float64): gather by index and its scatter-add gradient."""

import numpy as np

from cmfiou_ref.ops.group import group_points, group_points_backward
from validation._refs import require


def test_group_matches_torch_gather():
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    rng = np.random.default_rng(3)
    f = rng.standard_normal((50, 6))
    idx = rng.integers(0, 50, size=(20, 16))
    dout = rng.standard_normal((20, 16, 6))
    out, cache = group_points(f, idx)
    ft = torch.tensor(f, requires_grad=True)
    ot = ft[torch.tensor(idx)]
    (ot * torch.tensor(dout)).sum().backward()
    np.testing.assert_array_equal(out, ot.detach().numpy())
    np.testing.assert_allclose(group_points_backward(dout, cache), ft.grad.numpy(), rtol=1e-12, atol=1e-12)
