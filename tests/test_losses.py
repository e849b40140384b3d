import math

import numpy as np
import pytest

from cmfiou_ref.ops import losses as L
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import corner_loss_kinks, smooth_l1_kinks


def _boxes(rng, n):
    b = np.zeros((n, 7))
    b[:, :3] = rng.uniform(-3, 3, (n, 3))
    b[:, 3:6] = rng.uniform(0.5, 3, (n, 3))
    b[:, 6] = rng.uniform(-3, 3, n)
    return b


def test_worked_examples():
    # smooth-L1, beta 0.5, code weights (1, 2): d = (0.2, 2*0.2) -> 0.5*0.04/0.5 = 0.04, 0.4 < 0.5 -> 0.16
    out, _ = L.weighted_smooth_l1(np.array([[0.2, 0.2]]), np.zeros((1, 2)), np.array([2.0]), 0.5, [1.0, 2.0])
    np.testing.assert_allclose(out, [[0.08, 0.32]], rtol=1e-14)
    # sin difference: heading 0.3 vs 0.1 -> |sin 0.2| (beta 0: plain |d|)
    p = np.zeros((1, 7))
    p[0, 6] = 0.3
    t = np.zeros((1, 7))
    t[0, 6] = 0.1 + 2 * math.pi
    out, _ = L.weighted_smooth_l1(p, t, beta=0.0, sin_difference=True)
    np.testing.assert_allclose(out[0, 6], math.sin(0.2), rtol=1e-12)
    # focal: x = 0, t = 1: p = 0.5, pt = 0.5, 0.25 * 0.25 * log 2
    out, _ = L.sigmoid_focal_loss(np.zeros((1, 1)), np.ones((1, 1)))
    np.testing.assert_allclose(out, [[0.25 * 0.25 * math.log(2)]], rtol=1e-14)
    out, _ = L.bce_with_logits(np.array([0.0, 2.0]), np.array([0.3, 1.0]))
    np.testing.assert_allclose(out, [math.log(2), math.log1p(math.exp(-2))], rtol=1e-14)
    out, _ = L.softmax_cross_entropy(np.array([[0.0, math.log(3.0)]]), np.array([1]))
    np.testing.assert_allclose(out, [math.log(4 / 3)], rtol=1e-14)
    # corner loss: a box shifted by 0.5 in x: every corner 0.5 away -> 0.125; flipped gt -> 0
    g = np.array([[0.0, 0, 0, 4, 2, 1, 0.3]])
    q = g.copy()
    q[0, 0] += 0.5
    np.testing.assert_allclose(L.corner_loss(q, g)[0], [0.125], rtol=1e-14)
    f = g.copy()
    f[0, 6] += math.pi
    np.testing.assert_allclose(L.corner_loss(f, g)[0], [0.0], atol=1e-14)
    q[0, 0] = 0.0
    q[0, 2] = 2.5  # every corner 2.5 above its gt corner (the flipped ones are farther) -> 2.0 each
    np.testing.assert_allclose(L.corner_loss(q, g)[0], [2.0], rtol=1e-14)


def _check(fwd_fn, bwd_fn, inp, wrt, mode, kinks=None, **kw):
    fwd = lambda d: {"out": fwd_fn(**d, **kw)[0]}
    bwd = lambda d, g: {wrt: bwd_fn(g["out"], fwd_fn(**d, **kw)[1])}
    gradcheck(fwd, bwd, inp, [wrt], mode=mode, kinks=kinks)


def _smooth_l1_diff(d, code_weights, sin_difference):
    """The difference weighted_smooth_l1 applies Smooth-L1 to (its kinks: 0 and +-beta)."""
    p, t = d["pred"], d["target"]
    diff = p - t
    if sin_difference:
        diff = diff.copy()
        diff[:, 6] = np.sin(p[:, 6]) * np.cos(t[:, 6]) - np.cos(p[:, 6]) * np.sin(t[:, 6])
    return diff * code_weights


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_gradchecks_elementwise(mode):
    rng = np.random.default_rng(0)
    n = 4 if mode == "full" else 40
    pred = rng.normal(0, 1, (n, 7))
    tgt = pred + rng.choice([-1, 1], (n, 7)) * rng.uniform(0.2, 1.0, (n, 7))  # |d| away from beta
    for sd in (False, True):
        cw = rng.uniform(0.5, 2, 7)
        _check(L.weighted_smooth_l1, L.weighted_smooth_l1_backward,
               {"pred": pred, "target": tgt, "weights": rng.uniform(0.5, 1, n)}, "pred", mode,
               kinks=lambda d, cw=cw, sd=sd: smooth_l1_kinks(_smooth_l1_diff(d, cw, sd), 0.1),
               beta=0.1, code_weights=cw, sin_difference=sd)
    x = rng.normal(0, 2, (n, 3))
    _check(L.sigmoid_focal_loss, L.sigmoid_focal_loss_backward,
           {"logits": x, "targets": rng.uniform(0, 1, (n, 3)), "weights": rng.uniform(0, 1, n)}, "logits", mode)
    _check(L.bce_with_logits, L.bce_with_logits_backward,
           {"logits": x[:, 0], "targets": rng.uniform(0, 1, n), "weights": rng.uniform(0, 1, n)}, "logits", mode)
    _check(L.softmax_cross_entropy, L.softmax_cross_entropy_backward,
           {"logits": x, "labels": rng.integers(0, 3, n), "weights": rng.uniform(0, 1, n)}, "logits", mode)
    g = _boxes(rng, n)
    p = g + rng.normal(0, 0.4, (n, 7)) * np.array([1, 1, 1, 0.2, 0.2, 0.2, 1])
    _check(L.corner_loss, L.corner_loss_backward, {"pred_boxes": p, "gt_boxes": g}, "pred_boxes", mode,
           kinks=lambda d: corner_loss_kinks(d["pred_boxes"], d["gt_boxes"]))


def test_corner_loss_near_flip_and_ties():
    rng = np.random.default_rng(3)
    g = _boxes(rng, 3)
    p = g.copy()
    p[:, 6] += math.pi + rng.uniform(-0.3, 0.3, 3)  # matches the flipped gt
    _check(L.corner_loss, L.corner_loss_backward, {"pred_boxes": p, "gt_boxes": g}, "pred_boxes", "full")
    # exact tie d1 == d2 for every corner: a gt with zero footprint has identical flipped corners; the
    # rule (half of the gradient to each branch) then gives the full gradient of the common distance
    g0 = g[:2].copy()
    g0[:, 3:5] = 0.0
    q = g0 + rng.normal(0, 0.3, (2, 7)) + np.array([0, 0, 0, 1.0, 1.0, 0, 0])
    _, c = L.corner_loss(q, g0)
    _check(L.corner_loss, L.corner_loss_backward, {"pred_boxes": q, "gt_boxes": g0}, "pred_boxes", "full")
    # zero distance (pred == gt): smooth, gradient 0
    _, c = L.corner_loss(g.copy(), g)
    np.testing.assert_allclose(L.corner_loss_backward(np.ones(3), c), 0.0, atol=1e-15)


def test_upstream_normalisations():
    rng = np.random.default_rng(1)
    B, A, C = 2, 6, 3
    labels = np.array([[1, 0, -1, 2, 0, 0], [0, 0, 0, 0, -1, 0]])
    x = rng.normal(0, 1, (B, A, C))
    loss, cache = L.rpn_cls_loss(x, labels)
    ref = 0.0
    for b in range(B):
        npos = max((labels[b] > 0).sum(), 1)
        for a in range(A):
            if labels[b, a] < 0:
                continue
            t = np.zeros(C)
            if labels[b, a] > 0:
                t[labels[b, a] - 1] = 1
            ref += L.sigmoid_focal_loss(x[b, a][None], t[None])[0].sum() / npos
    np.testing.assert_allclose(loss, ref / B, rtol=1e-13)
    d = L.rpn_cls_loss_backward(1.0, cache)
    assert d.shape == x.shape and np.all(d[0, 2] == 0)
    fwd = lambda inp: {"out": np.array(L.rpn_cls_loss(inp["x"], labels)[0])}
    gradcheck(fwd, lambda inp, g: {"x": L.rpn_cls_loss_backward(float(g["out"]), L.rpn_cls_loss(inp["x"], labels)[1])},
              {"x": x}, ["x"], mode="full")
    bp = rng.normal(0, 1, (B, A, 7))
    bt = bp + rng.uniform(0.3, 1, (B, A, 7))
    loss, cache = L.rpn_box_loss(bp, bt, labels)
    el, _ = L.weighted_smooth_l1(bp.reshape(-1, 7), bt.reshape(-1, 7), beta=1 / 9, sin_difference=True)
    el = el.reshape(B, A, 7).sum(-1)
    np.testing.assert_allclose(loss, 2.0 * (el[0, [0, 3]].sum() / 2) / B, rtol=1e-13)  # sample 1 has no positives
    fwd = lambda inp: {"out": np.array(L.rpn_box_loss(inp["x"], bt, labels)[0])}
    gradcheck(fwd, lambda inp, g: {"x": L.rpn_box_loss_backward(float(g["out"]), L.rpn_box_loss(inp["x"], bt, labels)[1])},
              {"x": bp}, ["x"], mode="full",
              kinks=lambda inp: smooth_l1_kinks(_smooth_l1_diff({"pred": inp["x"].reshape(-1, 7),
                                                                 "target": bt.reshape(-1, 7)}, 1.0, True), 1 / 9))
    dl = rng.normal(0, 1, (B, A, 2))
    dt = rng.integers(0, 2, (B, A))
    loss, cache = L.rpn_dir_loss(dl, dt, labels)
    ce = L.softmax_cross_entropy(dl.reshape(-1, 2), dt.reshape(-1))[0].reshape(B, A)
    np.testing.assert_allclose(loss, 0.2 * (ce[0, 0] + ce[0, 3]) / 2 / B, rtol=1e-13)
    fwd = lambda inp: {"out": np.array(L.rpn_dir_loss(inp["x"], dt, labels)[0])}
    gradcheck(fwd, lambda inp, g: {"x": L.rpn_dir_loss_backward(float(g["out"]), L.rpn_dir_loss(inp["x"], dt, labels)[1])},
              {"x": dl}, ["x"], mode="full")
    # RCNN: BCE mean over labels >= 0; reg / max(n_fg, 1); corner mean over fg
    logit = rng.normal(0, 1, 5)
    soft = np.array([1.0, 0.0, 0.4, -1.0, 0.7])
    loss, _ = L.rcnn_cls_loss(logit, soft)
    np.testing.assert_allclose(loss, L.bce_with_logits(logit[[0, 1, 2, 4]], soft[[0, 1, 2, 4]])[0].mean(), rtol=1e-14)
    r = rng.normal(0, 1, (5, 7))
    rt = r + 0.5
    mask = np.array([1, 0, 1, 0, 0])
    loss, _ = L.rcnn_reg_loss(r, rt, mask)
    np.testing.assert_allclose(loss, 2 * 7 * (0.5 - 1 / 18) / 2, rtol=1e-14)
    gb = _boxes(rng, 5)
    pb = gb + 0.1
    loss, c = L.rcnn_corner_loss(pb, gb, mask)
    np.testing.assert_allclose(loss, L.corner_loss(pb, gb)[0][[0, 2]].mean(), rtol=1e-14)
    assert L.rcnn_corner_loss(pb, gb, np.zeros(5))[0] == 0.0
    assert np.all(L.rcnn_corner_loss_backward(1.0, c)[[1, 3, 4]] == 0)


def test_backward_linear():
    rng = np.random.default_rng(5)
    x = rng.normal(0, 1, (6, 3))
    _, c = L.sigmoid_focal_loss(x, rng.uniform(0, 1, (6, 3)))
    d1, d2 = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    np.testing.assert_allclose(L.sigmoid_focal_loss_backward(d1 + 2 * d2, c),
                               L.sigmoid_focal_loss_backward(d1, c) + 2 * L.sigmoid_focal_loss_backward(d2, c), atol=1e-13)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_empty_dtype_bad(dtype):
    z = np.zeros((0, 7), dtype)
    assert L.weighted_smooth_l1(z, z)[0].shape == (0, 7)
    assert L.corner_loss(z, z)[0].dtype == dtype
    assert L.sigmoid_focal_loss(np.zeros((0, 3), dtype), np.zeros((0, 3), dtype))[0].shape == (0, 3)
    assert L.rcnn_cls_loss(np.zeros(0, dtype), np.zeros(0, dtype))[0] == 0.0
    x = np.ones((2, 7), dtype)
    assert L.weighted_smooth_l1(x, x, sin_difference=True)[0].dtype == dtype
    bad = x.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="target"):
        L.weighted_smooth_l1(x, bad)
    with pytest.raises(ValueError, match="targets"):
        L.sigmoid_focal_loss(x, 2 * x)
    with pytest.raises(ValueError, match="labels"):
        L.softmax_cross_entropy(x, np.array([0, 7]))
    with pytest.raises(ValueError, match="box_cls_labels"):
        L.rpn_cls_loss(np.zeros((1, 2, 3), dtype), np.array([[0, 4]]))


def test_rcnn_reductions_gradcheck():
    # the RCNN reductions (mean over valid labels, / max(n_fg, 1), mean over fg) with their backward
    rng = np.random.default_rng(7)
    soft = np.array([1.0, 0.0, 0.4, -1.0, 0.7])
    mask = np.array([1, 0, 1, 0, 1])
    logit = rng.normal(0, 1, 5)
    r = rng.normal(0, 1, (5, 7))
    rt = r + rng.choice([-1, 1], (5, 7)) * rng.uniform(0.3, 1.0, (5, 7))  # away from the beta kink
    gb = _boxes(rng, 5)
    pb = gb + rng.normal(0, 0.3, (5, 7)) * np.array([1, 1, 1, 0.2, 0.2, 0.2, 1])
    cases = (
        (lambda x: L.rcnn_cls_loss(x, soft, weight=1.5), L.rcnn_cls_loss_backward, logit),
        (lambda x: L.rcnn_reg_loss(x, rt, mask, weight=0.7), L.rcnn_reg_loss_backward, r),
        (lambda x: L.rcnn_corner_loss(x, gb, mask, weight=1.3), L.rcnn_corner_loss_backward, pb),
    )
    # the reg loss is Smooth-L1 (beta 1/9) of x - rt; the corner loss has flip / Huber kinks
    kinks = {id(logit): None,
             id(r): lambda d: smooth_l1_kinks(_smooth_l1_diff({"pred": d["x"], "target": rt}, 1.0, False), 1 / 9),
             id(pb): lambda d: corner_loss_kinks(d["x"], gb)}
    for f, b, x0 in cases:
        fwd = lambda inp, f=f: {"out": np.array(f(inp["x"])[0])}
        bwd = lambda inp, g, f=f, b=b: {"x": b(float(g["out"]), f(inp["x"])[1])}
        gradcheck(fwd, bwd, {"x": x0}, ["x"], mode="full", kinks=kinks[id(x0)])
        # backward linear in the scalar upstream gradient
        _, c = f(x0)
        np.testing.assert_allclose(b(-2.5, c), -2.5 * b(1.0, c), rtol=1e-14, atol=1e-15)
