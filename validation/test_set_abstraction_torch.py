"""ops.set_abstraction against torch autograd (float64): gather + relative xyz + Linear/ReLU + max.

The torch side re-does the pointnet2_stack QueryAndGroup rule (empty balls zeroed) on our ball-query
indices (ball membership itself is checked against scipy in test_ball_query_scipy.py), then the shared
MLP and torch.max over the neighbours; every gradient comes from autograd.

Bound model (chain envelope): the grouped input g = xyz[idx] - c (one rounding) feeds Linear layers
(sums of Ci + 1 terms), ReLU and the max (1-Lipschitz, no rounding): each output is within
gamma_(1 + sum (Ci + 1)) x env of the exact value, env = the chain run on |g|, |W|, |b| with every ReLU
open, and the max of env over the neighbours. The backward envelope routes |dout| to EVERY neighbour
slot (which dominates the arg-max routing) through every ReLU open and |W|: the gradient of layer l's
W is a sum over M x S rows of products whose factors carry the forward's and the backward's errors, so
its bound is gamma of the forward count + the backward count + M x S rows, x env_dh^T env_h; the
point gradients add a scatter over the ball rows (n + M x S). Twice each, for two implementations.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.set_abstraction import set_abstraction, set_abstraction_backward
from cmfiou_ref.testing.bounds import chain_bound, pair_bound
from cmfiou_ref.testing.kinks import assert_margin, set_abstraction_kinks
from validation._refs import require

REFERENCE = "torch"
CHAIN = "chain envelope: 2 gamma_(sum n) x the MLP on |g|, |W|, |b| (all ReLUs open, every slot routed)"


def _sa_bounds(cache, mlp, dout):
    """Pair bounds of out, dxyz, dfeatures, dnew_xyz, dweights, dbiases (see the module docstring)."""
    M, S = cache.idx.shape
    h = np.abs(np.asarray(cache.layers[0][0].x, dtype=np.float64))  # (M * S, Ci) the grouped input
    envs, n_fwd, pre_bounds = [h], 1, []
    for w, b in mlp:
        h = h @ np.abs(w).T + (0 if b is None else np.abs(b))
        envs.append(h)
        n_fwd += w.shape[1] + 1
        pre_bounds.append(pair_bound(chain_bound(h, [n_fwd], np.float64)))
    out = chain_bound(envs[-1].reshape(M, S, -1).max(1), [n_fwd], np.float64)
    dh = np.repeat(np.abs(dout)[:, None, :], S, axis=1).reshape(M * S, -1)
    n_bwd = 0
    dws, dbs = [None] * len(mlp), [None] * len(mlp)
    for layer in range(len(mlp) - 1, -1, -1):
        w, b = mlp[layer]
        ns = [n_fwd, n_bwd, M * S]
        dws[layer] = pair_bound(chain_bound(dh.T @ envs[layer], ns, np.float64))
        dbs[layer] = None if b is None else pair_bound(chain_bound(dh.sum(0), ns, np.float64))
        dh = dh @ np.abs(w)
        n_bwd += w.shape[0]
    ns = [n_fwd, n_bwd, M * S]
    dh = dh.reshape(M, S, -1)
    dpoint = np.zeros((cache.n_points, dh.shape[2]))
    np.add.at(dpoint, cache.idx.reshape(-1), dh.reshape(M * S, -1))
    col = 3 if cache.use_xyz else 0
    return (pre_bounds, pair_bound(out), pair_bound(chain_bound(dpoint[:, :col], ns, np.float64)),
            pair_bound(chain_bound(dpoint[:, col:], ns, np.float64)),
            pair_bound(chain_bound(dh[..., :col].sum(1), ns, np.float64)), dws, dbs)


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
def test_forward_and_all_gradients_match_torch(use_xyz, with_features, xcheck):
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

    b_pre, b_out, b_dxyz, b_df, b_dnew, b_dw, b_db = _sa_bounds(cache, mlp, dout)
    # gradients route through ReLU masks and arg-maxes: two implementations whose forwards differ by up
    # to the bound could route differently at a near-kink, so every kink must lie beyond that bound
    ind = set_abstraction_kinks(cache, mlp)
    for layer, bp in enumerate(b_pre):
        assert_margin(f"relu{layer} pre-activation", ind[f"relu{layer}"], bp, safety=1.0)
    assert_margin("max-pool gap", ind["max"], b_out, safety=1.0)
    xcheck.within("out", out, ot.detach().numpy(), b_out, CHAIN)
    zeros = lambda a: np.zeros(a.shape)
    if use_xyz:
        xcheck.within("dxyz", g.dxyz, xt.grad.numpy(), b_dxyz, CHAIN)
        xcheck.within("dnew_xyz", g.dnew_xyz, nt.grad.numpy(), b_dnew, CHAIN)
    else:  # no gradient path to the coordinates
        xcheck.exact("dxyz", g.dxyz, xt.grad.numpy() if xt.grad is not None else zeros(xyz), "exact: zero")
        xcheck.exact("dnew_xyz", g.dnew_xyz, nt.grad.numpy() if nt.grad is not None else zeros(new_xyz), "exact: zero")
    if with_features:
        xcheck.within("dfeatures", g.dfeatures, ft.grad.numpy(), b_df, CHAIN)
    else:
        assert g.dfeatures is None
    for layer, (w, b) in enumerate(mt):
        xcheck.within(f"dweights[{layer}]", g.dweights[layer], w.grad.numpy(), b_dw[layer], CHAIN)
        if b is None:
            assert g.dbiases[layer] is None
        else:
            xcheck.within(f"dbiases[{layer}]", g.dbiases[layer], b.grad.numpy(), b_db[layer], CHAIN)
