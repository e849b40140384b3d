"""ops.batchnorm against torch.nn.BatchNorm1d / BatchNorm2d in float64: train and eval, forward,
gradients (x, weight, bias) and the in-place running statistics, over several steps.

Bound model (chain, first order, `_BoundTracker`): per channel over M values, with g_n = gamma_n:
    mean:  e_mu  = g_(M+1) mean|x|
    var:   e_var = g_(M+4) (mean x^2 + mu^2) + 2 e_mu mean|x - mu|   (covers two-pass and one-pass forms)
    rstd = (var + eps)^-1/2: relative error e_var / (2 (var + eps)) + g_3
    xhat:  e_xc rstd + |xhat| (rel_rstd + u),  e_xc = e_mu + u |x - mu|
    out:   |w| e_xhat + g_2 (|w xhat| + |b|)
    running mean / var: (1 - m) e_prev + m e_stat + g_4 (|prev| + m |prev| + m |stat|), carried across steps
    (eval uses them, with their errors, as mean and var)
    dbias: g_M sum|dout|;  dweight: g_(M+1) sum|dout xhat| + sum|dout| e_xhat
    dx = w rstd (dout - dbias / M - xhat dweight / M): the errors of the three terms and of w rstd.
Twice each (two implementations), times 1.1 for the neglected second-order terms.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.batchnorm import batch_norm, batch_norm2d, batch_norm_backward
from validation._refs import require

from cmfiou_ref.testing.bounds import gamma, unit_roundoff

REFERENCE = "torch"
MODEL = "chain (first order): batch mean / variance sums, rsqrt, affine; running statistics carried"
U = unit_roundoff(np.float64)


def _rows(a, two_d):
    return np.moveaxis(a, 1, -1).reshape(-1, a.shape[1]) if two_d else a


def _unrows(r, like, two_d):
    if not two_d:
        return r
    B, C, H, W = like.shape
    return np.moveaxis(r.reshape(B, H, W, C), -1, 1)


class _BoundTracker:
    """Error bounds of one implementation (see the module docstring); `pair` doubles them (x 1.1)."""

    def __init__(self, rm, rv):
        self.rm, self.rv = rm.astype(np.float64).copy(), rv.astype(np.float64).copy()
        self.e_rm, self.e_rv = np.zeros_like(self.rm), np.zeros_like(self.rv)

    def step(self, x, w, b, dout, training, momentum, eps):
        g = lambda n: gamma(n, np.float64)
        M = x.shape[0]
        if training:
            mu, var = x.mean(0), x.var(0)
            e_mu = g(M + 1) * np.abs(x).mean(0)
            e_var = g(M + 4) * ((x ** 2).mean(0) + mu ** 2) + 2 * e_mu * np.abs(x - mu).mean(0)
            unb = var * M / (M - 1)
            m = momentum
            self.e_rm = (1 - m) * self.e_rm + m * e_mu + g(4) * (np.abs(self.rm) * (1 + m) + m * np.abs(mu))
            self.e_rv = (1 - m) * self.e_rv + m * e_var * M / (M - 1) + g(4) * (np.abs(self.rv) * (1 + m) + m * unb)
            self.rm = (1 - m) * self.rm + m * mu
            self.rv = (1 - m) * self.rv + m * unb
        else:
            mu, var, e_mu, e_var = self.rm, self.rv, self.e_rm, self.e_rv
        rstd = 1 / np.sqrt(var + eps)
        rel_r = 0.5 * e_var / (var + eps) + g(3)
        xc = x - mu
        xhat = xc * rstd
        e_xhat = (e_mu + U * np.abs(xc)) * rstd + np.abs(xhat) * (rel_r + U)
        e_out = np.abs(w) * e_xhat + g(2) * (np.abs(w * xhat) + np.abs(b))
        db, dw = dout.sum(0), (dout * xhat).sum(0)
        e_db = g(M) * np.abs(dout).sum(0)
        e_dw = g(M + 1) * np.abs(dout * xhat).sum(0) + (np.abs(dout) * e_xhat).sum(0)
        if training:
            inner = dout - db / M - xhat * dw / M
            e_inner = (g(4) * (np.abs(dout) + np.abs(db) / M + np.abs(xhat * dw) / M) + e_db / M
                       + (e_xhat * np.abs(dw) + np.abs(xhat) * e_dw) / M)
            e_dx = np.abs(w) * rstd * e_inner + np.abs(w * rstd * inner) * (rel_r + g(2))
        else:
            e_dx = np.abs(dout * w * rstd) * (rel_r + g(3))
        pair = lambda e: 2.2 * e
        return (pair(e_out), pair(self.e_rm), pair(self.e_rv), pair(e_dx), pair(e_dw), pair(e_db))


@pytest.mark.parametrize("two_d", [False, True])
@pytest.mark.parametrize("eps,momentum", [(1e-5, 0.1), (1e-3, 0.01)])
def test_batch_norm_matches_torch(two_d, eps, momentum, xcheck):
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
    track = _BoundTracker(rm, rv)
    for step, training in enumerate([True, True, False, True, False]):
        shape = (3, C, 5, 4) if two_d else (40, C)
        x = rng.standard_normal(shape) * (1 + step) + step
        bn.train(training)
        bn.zero_grad()
        xt = torch.tensor(x, requires_grad=True)
        ot = bn(xt)
        out, cache = ours(x, w, b, rm, rv, training=training, momentum=momentum, eps=eps)
        dout = rng.standard_normal(out.shape)
        b_out, b_rm, b_rv, b_dx, b_dw, b_db = track.step(_rows(x, two_d), w, b, _rows(dout, two_d), training,
                                                         momentum, eps)
        xcheck.within(f"out step {step}", out, ot.detach().numpy(), _unrows(b_out, x, two_d), MODEL)
        xcheck.within(f"running_mean step {step}", rm, bn.running_mean.numpy(), b_rm, MODEL)
        xcheck.within(f"running_var step {step}", rv, bn.running_var.numpy(), b_rv, MODEL)
        (ot * torch.tensor(dout)).sum().backward()
        dx, dw, db = batch_norm_backward(dout, cache)
        xcheck.within(f"dx step {step}", dx, xt.grad.numpy(), _unrows(b_dx, x, two_d), MODEL)
        xcheck.within(f"dweight step {step}", dw, bn.weight.grad.numpy(), b_dw, MODEL)
        xcheck.within(f"dbias step {step}", db, bn.bias.grad.numpy(), b_db, MODEL)
