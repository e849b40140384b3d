"""ops.group against torch autograd (float64): gather by index and its scatter-add gradient.

Bound models: the gather is a copy (exact); its gradient is a scatter-add, a sum of at most n = the
largest multiplicity of an index terms (dot: 2 gamma_n x the same scatter of |dout|).
"""

import numpy as np

from cmfiou_ref.ops.group import group_points, group_points_backward
from cmfiou_ref.testing.bounds import dot_bound, pair_bound
from validation._refs import require

REFERENCE = "torch"


def test_group_matches_torch_gather(xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    rng = np.random.default_rng(3)
    f = rng.standard_normal((50, 6))
    idx = rng.integers(0, 50, size=(20, 16))
    dout = rng.standard_normal((20, 16, 6))
    out, cache = group_points(f, idx)
    ft = torch.tensor(f, requires_grad=True)
    ot = ft[torch.tensor(idx)]
    (ot * torch.tensor(dout)).sum().backward()
    xcheck.exact("gather", out, ot.detach().numpy(), "exact: a copy")
    n = int(np.bincount(idx.ravel()).max())
    env = group_points_backward(np.abs(dout), cache)
    xcheck.within("scatter-add gradient", group_points_backward(dout, cache), ft.grad.numpy(),
                  pair_bound(dot_bound(env, n, np.float64)), "dot: 2 gamma_n sum|terms| (n = largest multiplicity)")
