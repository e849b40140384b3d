"""ops.batchnorm against torch.nn.BatchNorm1d / BatchNorm2d in float64: train and eval, forward,
gradients (x, weight, bias) and the in-place running statistics, over several steps."""

import numpy as np
import pytest

from cmfiou_ref.ops.batchnorm import batch_norm, batch_norm2d, batch_norm_backward
from validation._refs import require

RTOL, ATOL = 1e-10, 1e-12


@pytest.mark.parametrize("two_d", [False, True])
@pytest.mark.parametrize("eps,momentum", [(1e-5, 0.1), (1e-3, 0.01)])
def test_batch_norm_matches_torch(two_d, eps, momentum):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    rng = np.random.default_rng(0)
    C = 6
    bn = (torch.nn.BatchNorm2d if two_d else torch.nn.BatchNorm1d)(C, eps=eps, momentum=momentum).double()
    with torch.no_grad():
        bn.weight.copy_(torch.tensor(rng.standard_normal(C)))
        bn.bias.copy_(torch.tensor(rng.standard_normal(C)))
    w, b = bn.weight.detach().numpy().copy(), bn.bias.detach().numpy().copy()
    rm, rv = bn.running_mean.numpy().copy(), bn.running_var.numpy().copy()
    ours = batch_norm2d if two_d else batch_norm
    for step, training in enumerate([True, True, False, True, False]):
        shape = (3, C, 5, 4) if two_d else (40, C)
        x = rng.standard_normal(shape) * (1 + step) + step
        bn.train(training)
        bn.zero_grad()
        xt = torch.tensor(x, requires_grad=True)
        ot = bn(xt)
        out, cache = ours(x, w, b, rm, rv, training=training, momentum=momentum, eps=eps)
        np.testing.assert_allclose(out, ot.detach().numpy(), rtol=RTOL, atol=ATOL, err_msg=f"out step {step}")
        np.testing.assert_allclose(rm, bn.running_mean.numpy(), rtol=RTOL, atol=ATOL, err_msg="running_mean")
        np.testing.assert_allclose(rv, bn.running_var.numpy(), rtol=RTOL, atol=ATOL, err_msg="running_var")
        dout = rng.standard_normal(out.shape)
        (ot * torch.tensor(dout)).sum().backward()
        dx, dw, db = batch_norm_backward(dout, cache)
        np.testing.assert_allclose(dx, xt.grad.numpy(), rtol=RTOL, atol=ATOL, err_msg="dx")
        np.testing.assert_allclose(dw, bn.weight.grad.numpy(), rtol=RTOL, atol=ATOL, err_msg="dweight")
        np.testing.assert_allclose(db, bn.bias.grad.numpy(), rtol=RTOL, atol=ATOL, err_msg="dbias")
