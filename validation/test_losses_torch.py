"""ops.losses against torch autograd (float64): values and gradients of every loss.

Tolerance model: element-wise losses of a few terms each, but through transcendentals (sin, cos, exp,
log1p, sigmoid, atan, norms) whose implementations differ between numpy's SIMD dispatch and torch
(a few ulp each) and amplified by the loss's condition (e.g. log near 0): a stated rtol 1e-12 / 1e-11
(~ 4500 / 45000 u) + atol 1e-13, as before, instead of a per-function ulp chain.
"""

import math

import numpy as np

from cmfiou_ref.ops import losses as L
from cmfiou_ref.testing.kinks import assert_margin, bb_loss_kinks, corner_loss_kinks
from validation._refs import require

REFERENCE = "torch"
MODEL = "element-wise transcendental chains (a few ulp each, times the loss's condition)"
# gradients of min / |.| / clamp pieces jump at a kink: both sides must take the same piece, so every
# kink is further than this from the inputs (>> the 1e-15 the two forwards can differ by)
KINK_MARGIN = 1e-9


def _t(torch, x):
    return torch.tensor(x, dtype=torch.float64, requires_grad=True)


def _cmp(xcheck, name, ours, dours, ref, grad):
    xcheck.tolerance(name, ours, ref.detach().numpy(), 1e-12, 1e-13, MODEL)
    xcheck.tolerance(f"d{name}", dours, grad.numpy(), 1e-11, 1e-13, MODEL)


def test_losses_match_torch(xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    rng = np.random.default_rng(0)
    n = 64
    p, t = rng.normal(0, 1, (n, 7)), rng.normal(0, 1, (n, 7))
    w, cw = rng.uniform(0, 1, n), rng.uniform(0.5, 2, 7)
    dout = rng.normal(0, 1, (n, 7))
    beta = 1 / 9
    out, c = L.weighted_smooth_l1(p, t, w, beta, cw, sin_difference=True)
    pt = _t(torch, p)
    tt = torch.tensor(t)
    p2 = torch.cat([pt[:, :6], torch.sin(pt[:, 6:]) * torch.cos(tt[:, 6:])], 1)
    t2 = torch.cat([tt[:, :6], torch.cos(pt[:, 6:]) * torch.sin(tt[:, 6:])], 1)
    d = (p2 - t2) * torch.tensor(cw)
    ref = torch.where(d.abs() < beta, 0.5 * d ** 2 / beta, d.abs() - 0.5 * beta) * torch.tensor(w)[:, None]
    (ref * torch.tensor(dout)).sum().backward()
    _cmp(xcheck, "weighted_smooth_l1", out, L.weighted_smooth_l1_backward(dout, c), ref, pt.grad)

    x = rng.normal(0, 3, (n, 3))
    tg = rng.uniform(0, 1, (n, 3))
    out, c = L.sigmoid_focal_loss(x, tg, w)
    xt = _t(torch, x)
    tgt = torch.tensor(tg)
    pr = torch.sigmoid(xt)
    aw = tgt * 0.25 + (1 - tgt) * 0.75
    ptt = tgt * (1 - pr) + (1 - tgt) * pr
    bce = torch.nn.functional.binary_cross_entropy_with_logits(xt, tgt, reduction="none")
    ref = aw * ptt ** 2 * bce * torch.tensor(w)[:, None]
    d3 = rng.normal(0, 1, (n, 3))
    (ref * torch.tensor(d3)).sum().backward()
    _cmp(xcheck, "sigmoid_focal_loss", out, L.sigmoid_focal_loss_backward(d3, c), ref, xt.grad)

    out, c = L.bce_with_logits(x[:, 0], tg[:, 0], w)
    xt = _t(torch, x[:, 0])
    ref = torch.nn.functional.binary_cross_entropy_with_logits(xt, torch.tensor(tg[:, 0]), weight=torch.tensor(w), reduction="none")
    ref.backward(torch.tensor(dout[:, 0]))
    _cmp(xcheck, "bce_with_logits", out, L.bce_with_logits_backward(dout[:, 0], c), ref, xt.grad)

    lab = rng.integers(0, 3, n)
    out, c = L.softmax_cross_entropy(x, lab, w)
    xt = _t(torch, x)
    ref = torch.nn.functional.cross_entropy(xt, torch.tensor(lab), reduction="none") * torch.tensor(w)
    ref.backward(torch.tensor(dout[:, 1]))
    _cmp(xcheck, "softmax_cross_entropy", out, L.softmax_cross_entropy_backward(dout[:, 1], c), ref, xt.grad)


def _torch_corners(torch, b):
    s = torch.tensor([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                      [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=torch.float64) * 0.5
    loc = b[:, None, 3:6] * s[None]
    c, sn = torch.cos(b[:, 6])[:, None], torch.sin(b[:, 6])[:, None]
    x = c * loc[..., 0] - sn * loc[..., 1] + b[:, None, 0]
    y = sn * loc[..., 0] + c * loc[..., 1] + b[:, None, 1]
    z = loc[..., 2] + b[:, None, 2]
    return torch.stack([x, y, z], -1)


def test_corner_loss_matches_torch(xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    rng = np.random.default_rng(1)
    n = 50
    g = np.column_stack([rng.uniform(-5, 5, (n, 3)), rng.uniform(0.5, 4, (n, 3)), rng.uniform(-3, 3, n)])
    p = g + rng.normal(0, 0.5, (n, 7)) * np.array([1, 1, 1, 0.3, 0.3, 0.3, 1])
    p[::3, 6] += math.pi  # some match the flipped gt
    dout = rng.normal(0, 1, n)
    assert_margin("corner flip", corner_loss_kinks(p, g)["flip"], KINK_MARGIN, safety=1.0)
    out, c = L.corner_loss(p, g)
    pt = _t(torch, p)
    gt = torch.tensor(g)
    gf = gt.clone()
    gf[:, 6] += math.pi
    pc = _torch_corners(torch, pt)
    dist = torch.minimum((pc - _torch_corners(torch, gt)).norm(dim=2), (pc - _torch_corners(torch, gf)).norm(dim=2))
    ref = torch.nn.functional.huber_loss(dist, torch.zeros_like(dist), delta=1.0, reduction="none").mean(1)
    ref.backward(torch.tensor(dout))
    _cmp(xcheck, "corner_loss", out, L.corner_loss_backward(dout, c), ref, pt.grad)



def test_bb_loss_matches_torch(xcheck):
    # upstream pcdet/utils/bbloss.py written in torch (1-D overlaps over the hull extent, |sin|, |cos|)
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    from cmfiou_ref.ops.iou_loss import bb_loss, bb_loss_backward, bb_loss_reduced, bb_loss_reduced_backward

    rng = np.random.default_rng(2)
    n = 80
    g = np.column_stack([rng.uniform(-1, 1, (n, 3)), rng.uniform(0.5, 3, (n, 3)), rng.uniform(-3, 3, n)])
    p = g + rng.normal(0, 0.4, (n, 7))
    p[:, 3:6] = g[:, 3:6] * np.exp(rng.normal(0, 0.3, (n, 3)))
    p[:5, 0] += 6.0  # disjoint along x: IoU_x = 0
    gt = torch.tensor(g)

    def iou1d(c1, s1, c2, s2):
        ov = (torch.minimum(c1 + s1 / 2, c2 + s2 / 2) - torch.maximum(c1 - s1 / 2, c2 - s2 / 2)).clamp_min(0.0)
        return ov / (torch.maximum(c1 + s1 / 2, c2 + s2 / 2) - torch.minimum(c1 - s1 / 2, c2 - s2 / 2)).clamp_min(0.0)

    def upstream(pt):
        iou = iou1d(pt[:, 0], pt[:, 3], gt[:, 0], gt[:, 3]) * iou1d(pt[:, 1], pt[:, 4], gt[:, 1], gt[:, 4]) \
            * iou1d(pt[:, 2], pt[:, 5], gt[:, 2], gt[:, 5]) * (1 - torch.abs(torch.sin(pt[:, 6] - gt[:, 6])))
        ang = 1.25 * (1 - torch.abs(torch.cos(pt[:, 6] - gt[:, 6])))
        return 1.5 * (1 - iou + ang + ((gt[:, :3] - pt[:, :3]) ** 2).sum(-1))

    for k, m in bb_loss_kinks(p, g).items():
        assert_margin(f"bb_loss {k}", m, KINK_MARGIN, safety=1.0)
    dout = rng.normal(0, 1, n)
    pt = _t(torch, p)
    ref = upstream(pt)
    ref.backward(torch.tensor(dout))
    out, c = bb_loss(p, g)
    _cmp(xcheck, "bb_loss", out, bb_loss_backward(dout, c), ref, pt.grad)
    # the reduction: sum over the fg pairs / (n_fg + 1)
    fg = rng.integers(0, 2, n)
    w = torch.tensor(fg / (fg.sum() + 1.0))
    pt = _t(torch, p)
    ref = (upstream(pt) * w).sum()
    ref.backward()
    tot, c = bb_loss_reduced(p, g, fg)
    _cmp(xcheck, "bb_loss_reduced", tot, bb_loss_reduced_backward(1.0, c), ref, pt.grad)
