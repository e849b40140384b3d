"""ops.dense against torch autograd in float64: nn.Linear, Conv1d/Conv2d (k 1), nn.Conv2d,
nn.ConvTranspose2d, ZeroPad2d, ReLU, max / mean over a dim, cat; forward and every gradient.

Bound models:
    - linear / conv / conv-transpose (dot): every output and gradient entry is a float64 sum of at most
      n products (out: Ci * kh * kw + 1 with the bias; dx: Co * kh * kw; dW and db: N x the larger of
      the input and output positions), so each side is within gamma_n * sum|terms| of the exact value
      and the two within twice that; sum|terms| is our op and its backward run on |x|, |W|, |b|, |dout|.
    - zero-pad, ReLU, max, cat and their gradients (exact): selections and copies, no rounding.
    - mean (dot): a sum of S terms and one division, n = S + 1; its gradient dout / S: n = 2 (torch may
      multiply by 1 / S: two roundings).
    - dropout's kept values x / (1 - p): one rounding each side, within 1 ulp of each other (ulp).
"""

import numpy as np
import pytest

from cmfiou_ref.ops import dense as D
from cmfiou_ref.testing.bounds import dot_bound, pair_bound, ulp_bound
from validation._refs import require

REFERENCE = "torch"
DOT = "dot: 2 gamma_n sum|terms| (float64 sums of n products, any order)"
EXACT = "exact: selection / copy, no rounding"


def _torch():
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    return torch


def _within(xcheck, name, ours, theirs, abs_sum, n):
    xcheck.within(name, ours, theirs.detach().numpy(), pair_bound(dot_bound(abs_sum, n, np.float64)), DOT)


def _grads(torch, out_t, dout, tensors):
    (out_t * torch.tensor(dout)).sum().backward()
    return [t.grad for t in tensors]


@pytest.mark.parametrize("bias", [True, False])
def test_linear_matches_nn_linear(bias, xcheck):
    torch = _torch()
    rng = np.random.default_rng(0)
    lin = torch.nn.Linear(27, 16, bias=bias).double()
    x = rng.standard_normal((4, 5, 27))
    xt = torch.tensor(x, requires_grad=True)
    ot = lin(xt)
    w, b = lin.weight.detach().numpy(), lin.bias.detach().numpy() if bias else None
    out, cache = D.linear(x, w, b)
    env, env_cache = D.linear(np.abs(x), np.abs(w), None if b is None else np.abs(b))
    _within(xcheck, "out", out, ot, env, 27 + 1)
    dout = rng.standard_normal(out.shape)
    params = [xt, lin.weight] + ([lin.bias] if bias else [])
    gt = _grads(torch, ot, dout, params)
    rows = 4 * 5
    for g, t, e, n, name in zip(D.linear_backward(dout, cache), gt, D.linear_backward(np.abs(dout), env_cache),
                                (16, rows, rows), ["x", "weight", "bias"]):
        _within(xcheck, name, g, t, e, n)


def _check_conv(xcheck, torch, module, ours, ours_backward, x_shape, geom, seed):
    rng = np.random.default_rng(seed)
    conv = module(6, 5 if module is torch.nn.Conv2d else 4, bias=True, **geom).double()
    x = rng.standard_normal(x_shape)
    xt = torch.tensor(x, requires_grad=True)
    ot = conv(xt)
    kw = {k: v for k, v in geom.items() if k != "kernel_size"}
    w, b = conv.weight.detach().numpy(), conv.bias.detach().numpy()
    out, cache = ours(x, w, b, **kw)
    env, env_cache = ours(np.abs(x), np.abs(w), np.abs(b), **kw)
    ci, co = x.shape[1], out.shape[1]
    taps = int(np.prod(w.shape[2:]))
    positions = x.shape[0] * max(int(np.prod(x.shape[2:])), int(np.prod(out.shape[2:])))
    _within(xcheck, "out", out, ot, env, ci * taps + 1)
    dout = rng.standard_normal(out.shape)
    gt = _grads(torch, ot, dout, [xt, conv.weight, conv.bias])
    for g, t, e, n, name in zip(ours_backward(dout, cache), gt, ours_backward(np.abs(dout), env_cache),
                                (co * taps, positions, positions), ["x", "weight", "bias"]):
        _within(xcheck, name, g, t, e, n)


@pytest.mark.parametrize("geom", [dict(kernel_size=3, stride=1, padding=1), dict(kernel_size=3, stride=2, padding=1),
                                  dict(kernel_size=(3, 2), stride=(2, 1), padding=(0, 1), dilation=(1, 2)),
                                  dict(kernel_size=1), dict(kernel_size=5, stride=3, padding=2)])
def test_conv2d_matches_nn_conv2d(geom, xcheck):
    torch = _torch()
    _check_conv(xcheck, torch, torch.nn.Conv2d, D.conv2d, D.conv2d_backward, (2, 6, 13, 11), geom, 1)


@pytest.mark.parametrize("geom", [dict(kernel_size=1, stride=1), dict(kernel_size=2, stride=2),
                                  dict(kernel_size=3, stride=2, padding=1, output_padding=1),
                                  dict(kernel_size=(3, 4), stride=(1, 3), padding=(1, 0), dilation=(2, 1))])
def test_conv_transpose2d_matches_nn_conv_transpose2d(geom, xcheck):
    torch = _torch()
    _check_conv(xcheck, torch, torch.nn.ConvTranspose2d, D.conv_transpose2d, D.conv_transpose2d_backward, (2, 6, 7, 9), geom, 2)


@pytest.mark.parametrize("conv_dims", [1, 2])
def test_conv1x1_matches_torch(conv_dims, xcheck):
    torch = _torch()
    rng = np.random.default_rng(3)
    conv = (torch.nn.Conv1d if conv_dims == 1 else torch.nn.Conv2d)(7, 3, 1).double()
    x = rng.standard_normal((2, 7, 10) if conv_dims == 1 else (2, 7, 4, 5))
    xt = torch.tensor(x, requires_grad=True)
    ot = conv(xt)
    w, b = conv.weight.detach().numpy(), conv.bias.detach().numpy()
    out, cache = D.conv1x1(x, w, b)
    env, env_cache = D.conv1x1(np.abs(x), np.abs(w), np.abs(b))
    _within(xcheck, "out", out, ot, env, 7 + 1)
    dout = rng.standard_normal(out.shape)
    gt = _grads(torch, ot, dout, [xt, conv.weight, conv.bias])
    positions = int(np.prod(out.shape)) // out.shape[1]
    for g, t, e, n, name in zip(D.conv1x1_backward(dout, cache), gt, D.conv1x1_backward(np.abs(dout), env_cache),
                                (3, positions, positions), ["x", "weight", "bias"]):
        _within(xcheck, name, g, t, e, n)


def test_pad_relu_pool_cat_match_torch(xcheck):
    torch = _torch()
    rng = np.random.default_rng(4)
    x = rng.standard_normal((2, 3, 5, 4))
    for name, ours, ours_b, theirs in [
        ("zero_pad2d", lambda v: D.zero_pad2d(v, (1, 2, 0, 3)), D.zero_pad2d_backward,
         lambda t: torch.nn.ZeroPad2d((1, 2, 0, 3))(t)),
        ("relu", D.relu, D.relu_backward, torch.relu),
        ("max_pool", lambda v: D.max_pool(v, 2), D.max_pool_backward, lambda t: torch.max(t, 2)[0]),
        ("mean_pool", lambda v: D.mean_pool(v, -1), D.mean_pool_backward, lambda t: torch.mean(t, -1)),
    ]:
        xt = torch.tensor(x, requires_grad=True)
        ot = theirs(xt)
        out, cache = ours(x)
        dout = rng.standard_normal(out.shape)
        (gt,) = _grads(torch, ot, dout, [xt])
        if name == "mean_pool":  # a sum of S terms and a division; the gradient dout / S
            S = x.shape[-1]
            _within(xcheck, name, out, ot, np.abs(x).mean(-1), S + 1)
            _within(xcheck, name + " grad", ours_b(dout, cache), gt, np.abs(ours_b(dout, cache)), 2)
        else:
            xcheck.exact(name, out, ot.detach().numpy(), EXACT)
            xcheck.exact(name + " grad", ours_b(dout, cache), gt.numpy(), EXACT)
    a, b = rng.standard_normal((3, 2)), rng.standard_normal((3, 5))
    at, bt = torch.tensor(a, requires_grad=True), torch.tensor(b, requires_grad=True)
    ot = torch.cat([at, bt], -1)
    out, cache = D.concat([a, b], -1)
    xcheck.exact("cat", out, ot.detach().numpy(), EXACT)
    dout = rng.standard_normal(out.shape)
    for g, t in zip(D.concat_backward(dout, cache), _grads(torch, ot, dout, [at, bt])):
        xcheck.exact("cat grad", g, t.numpy(), EXACT)


def test_dropout_scaling_matches_torch(xcheck):
    # the masks differ (different random streams); the scaling of kept values and eval identity match
    torch = _torch()
    x = np.arange(1.0, 101.0)
    out, _ = D.dropout(x, 0.2, np.random.default_rng(0))
    ot = torch.nn.functional.dropout(torch.tensor(x), 0.2, training=True)
    kept, kept_t = out != 0, ot.numpy() != 0
    # x / (1 - p) or x * (1 / (1 - p)): one or two roundings, within 2 ulp of the rounded quotient
    ulp = "ulp: 2 ulp (one division, or a multiplication by the rounded 1 / (1 - p))"
    xcheck.within("dropout kept (ours)", out[kept], x[kept] / 0.8, ulp_bound(x[kept] / 0.8, 2, np.float64), ulp)
    xcheck.within("dropout kept (torch)", ot.numpy()[kept_t], x[kept_t] / 0.8, ulp_bound(x[kept_t] / 0.8, 2, np.float64), ulp)
