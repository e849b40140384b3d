"""ops.set_abstraction against torch autograd (float64): gather + relative xyz + Linear/ReLU + max.

The torch side re-does the pointnet2_stack QueryAndGroup rule (empty balls zeroed) on our ball-query
indices (ball membership itself is checked against scipy in test_ball_query_scipy.py), then the shared
MLP and torch.max over the neighbours; every gradient comes from autograd.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.set_abstraction import set_abstraction, set_abstraction_backward
from validation._refs import require


def _torch_sa(torch, xyz, features, new_xyz, idx, count, mlp, use_xyz):
    idx_t = torch.tensor(idx)
    empty = torch.tensor(count == 0)[:, None, None]
    parts = []
    if use_xyz:
        parts.append(xyz[idx_t] - new_xyz[:, None, :])
    if features is not None:
        parts.append(features[idx_t])
    h = torch.cat(parts, dim=-1)
    h = torch.where(empty, torch.zeros_like(h), h)
    for w, b in mlp:
        h = torch.relu(torch.nn.functional.linear(h, w, b))
    return h.max(dim=1)[0]


@pytest.mark.parametrize("use_xyz,with_features", [(True, True), (True, False), (False, True)])
def test_forward_and_all_gradients_match_torch(use_xyz, with_features):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    rng = np.random.default_rng(11)
    n, c, m, nsample, radius = 400, 5, 64, 16, 0.5
    xyz = rng.uniform(-1.5, 1.5, size=(n, 3))
    features = rng.standard_normal((n, c)) if with_features else None
    new_xyz = xyz[rng.choice(n, m, replace=False)] + 0.01
    new_xyz[0] = [9.0, 9.0, 9.0]  # an empty ball
    ci = 3 * use_xyz + (c if with_features else 0)
    mlp = []
    for co, bias in ((32, True), (16, False), (24, True)):
        mlp.append((rng.standard_normal((co, ci)) / np.sqrt(ci), 0.1 * rng.standard_normal(co) if bias else None))
        ci = co
    out, cache = set_abstraction(xyz, features, new_xyz, radius, nsample, mlp, use_xyz=use_xyz)
    assert (cache.count == 0).any() and (cache.count == nsample).any()
    dout = rng.standard_normal(out.shape)
    g = set_abstraction_backward(dout, cache)

    leaf = lambda a: None if a is None else torch.tensor(a, requires_grad=True)
    xt, ft, nt = leaf(xyz), leaf(features), leaf(new_xyz)
    mt = [(leaf(w), leaf(b)) for w, b in mlp]
    ot = _torch_sa(torch, xt, ft, nt, cache.idx, cache.count, mt, use_xyz)
    (ot * torch.tensor(dout)).sum().backward()

    np.testing.assert_allclose(out, ot.detach().numpy(), rtol=1e-12, atol=1e-12)
    zeros = lambda a: np.zeros(a.shape)
    np.testing.assert_allclose(g.dxyz, xt.grad.numpy() if xt.grad is not None else zeros(xyz), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(g.dnew_xyz, nt.grad.numpy() if nt.grad is not None else zeros(new_xyz),
                               rtol=1e-11, atol=1e-12)
    if with_features:
        np.testing.assert_allclose(g.dfeatures, ft.grad.numpy(), rtol=1e-11, atol=1e-12)
    else:
        assert g.dfeatures is None
    for layer, (w, b) in enumerate(mt):
        np.testing.assert_allclose(g.dweights[layer], w.grad.numpy(), rtol=1e-11, atol=1e-12)
        if b is None:
            assert g.dbiases[layer] is None
        else:
            np.testing.assert_allclose(g.dbiases[layer], b.grad.numpy(), rtol=1e-11, atol=1e-12)
