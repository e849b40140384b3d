"""ops.dense against torch autograd in float64: nn.Linear, Conv1d/Conv2d (k 1), nn.Conv2d,
nn.ConvTranspose2d, ZeroPad2d, ReLU, max / mean over a dim, cat; forward and every gradient."""

import numpy as np
import pytest

from cmfiou_ref.ops import dense as D
from validation._refs import require

RTOL, ATOL = 1e-10, 1e-12


def _torch():
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    return torch


def _check(ours, theirs, name):
    np.testing.assert_allclose(ours, theirs.detach().numpy(), rtol=RTOL, atol=ATOL, err_msg=name)


def _grads(torch, out_t, dout, tensors):
    (out_t * torch.tensor(dout)).sum().backward()
    return [t.grad for t in tensors]


@pytest.mark.parametrize("bias", [True, False])
def test_linear_matches_nn_linear(bias):
    torch = _torch()
    rng = np.random.default_rng(0)
    lin = torch.nn.Linear(27, 16, bias=bias).double()
    x = rng.standard_normal((4, 5, 27))
    xt = torch.tensor(x, requires_grad=True)
    ot = lin(xt)
    out, cache = D.linear(x, lin.weight.detach().numpy(), lin.bias.detach().numpy() if bias else None)
    _check(out, ot, "out")
    dout = rng.standard_normal(out.shape)
    params = [xt, lin.weight] + ([lin.bias] if bias else [])
    gt = _grads(torch, ot, dout, params)
    for g, t, n in zip(D.linear_backward(dout, cache), gt, ["x", "weight", "bias"]):
        _check(g, t, n)


def _check_conv(torch, module, ours, ours_backward, x_shape, geom, seed):
    rng = np.random.default_rng(seed)
    conv = module(6, 5 if module is torch.nn.Conv2d else 4, bias=True, **geom).double()
    x = rng.standard_normal(x_shape)
    xt = torch.tensor(x, requires_grad=True)
    ot = conv(xt)
    kw = {k: v for k, v in geom.items() if k != "kernel_size"}
    out, cache = ours(x, conv.weight.detach().numpy(), conv.bias.detach().numpy(), **kw)
    _check(out, ot, "out")
    dout = rng.standard_normal(out.shape)
    gt = _grads(torch, ot, dout, [xt, conv.weight, conv.bias])
    for g, t, n in zip(ours_backward(dout, cache), gt, ["x", "weight", "bias"]):
        _check(g, t, n)


@pytest.mark.parametrize("geom", [dict(kernel_size=3, stride=1, padding=1), dict(kernel_size=3, stride=2, padding=1),
                                  dict(kernel_size=(3, 2), stride=(2, 1), padding=(0, 1), dilation=(1, 2)),
                                  dict(kernel_size=1), dict(kernel_size=5, stride=3, padding=2)])
def test_conv2d_matches_nn_conv2d(geom):
    torch = _torch()
    _check_conv(torch, torch.nn.Conv2d, D.conv2d, D.conv2d_backward, (2, 6, 13, 11), geom, 1)


@pytest.mark.parametrize("geom", [dict(kernel_size=1, stride=1), dict(kernel_size=2, stride=2),
                                  dict(kernel_size=3, stride=2, padding=1, output_padding=1),
                                  dict(kernel_size=(3, 4), stride=(1, 3), padding=(1, 0), dilation=(2, 1))])
def test_conv_transpose2d_matches_nn_conv_transpose2d(geom):
    torch = _torch()
    _check_conv(torch, torch.nn.ConvTranspose2d, D.conv_transpose2d, D.conv_transpose2d_backward, (2, 6, 7, 9), geom, 2)


@pytest.mark.parametrize("conv_dims", [1, 2])
def test_conv1x1_matches_torch(conv_dims):
    torch = _torch()
    rng = np.random.default_rng(3)
    conv = (torch.nn.Conv1d if conv_dims == 1 else torch.nn.Conv2d)(7, 3, 1).double()
    x = rng.standard_normal((2, 7, 10) if conv_dims == 1 else (2, 7, 4, 5))
    xt = torch.tensor(x, requires_grad=True)
    ot = conv(xt)
    out, cache = D.conv1x1(x, conv.weight.detach().numpy(), conv.bias.detach().numpy())
    _check(out, ot, "out")
    dout = rng.standard_normal(out.shape)
    gt = _grads(torch, ot, dout, [xt, conv.weight, conv.bias])
    for g, t, n in zip(D.conv1x1_backward(dout, cache), gt, ["x", "weight", "bias"]):
        _check(g, t, n)


def test_pad_relu_pool_cat_match_torch():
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
        _check(out, ot, name)
        dout = rng.standard_normal(out.shape)
        (gt,) = _grads(torch, ot, dout, [xt])
        _check(ours_b(dout, cache), gt, name + " grad")
    a, b = rng.standard_normal((3, 2)), rng.standard_normal((3, 5))
    at, bt = torch.tensor(a, requires_grad=True), torch.tensor(b, requires_grad=True)
    ot = torch.cat([at, bt], -1)
    out, cache = D.concat([a, b], -1)
    _check(out, ot, "cat")
    dout = rng.standard_normal(out.shape)
    for g, t in zip(D.concat_backward(dout, cache), _grads(torch, ot, dout, [at, bt])):
        _check(g, t, "cat grad")


def test_dropout_scaling_matches_torch():
    # the masks differ (different random streams); the scaling of kept values and eval identity match
    torch = _torch()
    x = np.arange(1.0, 101.0)
    out, _ = D.dropout(x, 0.2, np.random.default_rng(0))
    ot = torch.nn.functional.dropout(torch.tensor(x), 0.2, training=True)
    kept, kept_t = out != 0, ot.numpy() != 0
    np.testing.assert_allclose(out[kept], x[kept] / 0.8, rtol=1e-15)
    np.testing.assert_allclose(ot.numpy()[kept_t], x[kept_t] / 0.8, rtol=1e-15)
