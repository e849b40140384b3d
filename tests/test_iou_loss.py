import math

import numpy as np
import pytest

from cmfiou_ref.ops.iou3d import boxes_iou3d_aligned
from cmfiou_ref.ops.iou_loss import (KINDS, bb_loss, bb_loss_backward, bb_loss_reduced, bb_loss_reduced_backward,
                                     iou3d_loss, iou3d_loss_backward)
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import bb_loss_kinks, box_pair_kinks


def _pairs(rng, n, noise=0.3):
    g = np.column_stack([rng.uniform(-1, 1, (n, 3)), rng.uniform(1, 3, (n, 3)), rng.uniform(-3, 3, n)])
    p = g + rng.normal(0, noise, (n, 7))
    p[:, 3:6] = g[:, 3:6] * np.exp(rng.normal(0, noise, (n, 3)))  # sizes stay positive
    return p, g


def _fwd_bwd(g, kind):
    fwd = lambda d: {"out": iou3d_loss(d["p"], g, kind)[0]}
    bwd = lambda d, gg: {"p": iou3d_loss_backward(gg["out"], iou3d_loss(d["p"], g, kind)[1])}
    return fwd, bwd


def test_worked_example():
    # unit cubes shifted by 0.5 in x: IoU 1/3; GIoU hull 1.5 x 1 x 1 = U, so GIoU = IoU
    g = np.array([[0.0, 0, 0, 1, 1, 1, 0]])
    p = np.array([[0.5, 0, 0, 1, 1, 1, 0]])
    np.testing.assert_allclose(iou3d_loss(p, g, "iou")[0], [2 / 3], atol=1e-15)
    np.testing.assert_allclose(iou3d_loss(p, g, "giou")[0], [2 / 3], atol=1e-15)
    # DIoU: rho^2 = 0.25, enclosing diagonal^2 = 1.5^2 + 1 + 1 = 4.25
    np.testing.assert_allclose(iou3d_loss(p, g, "diou")[0], [2 / 3 + 0.25 / 4.25], atol=1e-15)
    np.testing.assert_allclose(iou3d_loss(p, g, "ciou")[0], [2 / 3 + 0.25 / 4.25], atol=1e-15)  # same aspect: v = 0
    # disjoint boxes 1 apart: IoU 0, hull 3 x 1 x 1, U = 2 -> GIoU loss 1 + 1/3
    q = np.array([[2.0, 0, 0, 1, 1, 1, 0]])
    np.testing.assert_allclose(iou3d_loss(q, g, "giou")[0], [1 + 1 / 3], atol=1e-15)
    # d(1 - IoU)/dx at the worked example: I = 1 - s, U = 1 + s -> d IoU/ds = -2/(1+s)^2 = -8/9
    _, c = iou3d_loss(p, g, "iou")
    np.testing.assert_allclose(iou3d_loss_backward(np.ones(1), c)[0, 0], 8 / 9, atol=1e-14)
    # CIoU: aspect term with dx/dy 2 vs 1: v = 4/pi^2 (atan2(1,1) - atan2(2,1))^2
    r = np.array([[0.0, 0, 0, 2, 1, 1, 0]])
    v = 4 / math.pi ** 2 * (math.atan2(1, 1) - math.atan2(2, 1)) ** 2
    iou = 0.5
    diou = 1 - iou + 0 / (4 + 1 + 1)
    np.testing.assert_allclose(iou3d_loss(r, g, "ciou")[0], [diou + v * v / (1 - iou + v)], atol=1e-15)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_gradcheck(kind):
    # every perturbation keeps each pair's intersection topology, height order and enclosing corners
    # (kinks=: margins beyond the step's reach, else KinkError)
    rng = np.random.default_rng(1)
    p, g = _pairs(rng, 5)
    fwd, bwd = _fwd_bwd(g, kind)
    gradcheck(fwd, bwd, {"p": p}, ["p"], mode="full", kinks=lambda d: box_pair_kinks(d["p"], g))
    p, g = _pairs(rng, 60, noise=0.6)
    p[:10, 3:6] = g[:10, 3:6] * 0.3  # containment
    p[:10, :3] = g[:10, :3] + 0.05
    fwd, bwd = _fwd_bwd(g, kind)
    gradcheck(fwd, bwd, {"p": p}, ["p"], mode="projection", n_projections=6, kinks=lambda d: box_pair_kinks(d["p"], g))
    _, c = iou3d_loss(p, g, kind)
    d1, d2 = rng.normal(size=60), rng.normal(size=60)
    np.testing.assert_allclose(iou3d_loss_backward(d1 - 3 * d2, c),
                               iou3d_loss_backward(d1, c) - 3 * iou3d_loss_backward(d2, c), atol=1e-12)


def _one_sided(f, x, k, eps=1e-7):
    e = np.zeros_like(x)
    e.reshape(-1)[k] = eps
    f0 = f(x)
    return (f0 - f(x - e)) / eps, (f(x + e) - f0) / eps


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_subgradient_at_topology_changes(kind):
    g = np.array([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.3]])
    cases = [g.copy()]  # identical
    c = g.copy()
    c[0, 0] += 0.4
    c[0, 3] = 2.0  # same heading, shifted: coincident long edges
    cases.append(c)
    # a corner of the prediction exactly on the gt's +x edge (axis-aligned, vertex on an edge)
    g0 = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]])
    v = np.array([[1.0 - 0.5 * math.sqrt(2) * 0.5, 0.2, 0.0, 0.5, 0.5, 1.0, math.pi / 4]])
    cases.append(v)
    # touching (shared face): IoU 0
    t = g0.copy()
    t[0, 0] = 2.0
    cases.append(t)
    for ci, p in enumerate(cases):
        gt = g0 if p is v or p is t else g
        f = lambda x: float(iou3d_loss(x, gt, kind)[0][0])
        _, cache = iou3d_loss(p, gt, kind)
        grad = iou3d_loss_backward(np.ones(1), cache)[0]
        assert np.isfinite(grad).all()
        for k in range(7):
            lo, hi = _one_sided(f, p, k)
            assert min(lo, hi) - 1e-5 <= grad[k] <= max(lo, hi) + 1e-5, (kind, ci, k, lo, grad[k], hi)


def test_iou_matches_ops_iou3d_and_identity():
    rng = np.random.default_rng(3)
    p, g = _pairs(rng, 100, noise=0.5)
    for kind in KINDS:
        loss, c = iou3d_loss(p, g, kind)
        np.testing.assert_allclose(c.iou, boxes_iou3d_aligned(p, g), rtol=0, atol=1e-14)
        assert np.isfinite(loss).all()
        lz, _ = iou3d_loss(g, g, kind)
        np.testing.assert_allclose(lz, 0.0, atol=1e-15)  # identical -> exactly IoU 1, no penalty terms
    assert (iou3d_loss(p, g, "giou")[0] >= iou3d_loss(p, g, "iou")[0] - 1e-15).all()


def test_bb_loss():
    # canonical frame: pred shifted by 0.5 in x of a unit cube, heading difference 0.2
    g = np.array([[0.0, 0, 0, 1, 1, 1, 0]])
    p = np.array([[0.5, 0, 0, 1, 1, 1, 0.2]])
    iou_axis = (0.5 / 1.5) * (1 - math.sin(0.2))
    want = 1.5 * (1 - iou_axis + 1.25 * (1 - math.cos(0.2)) + 0.25)
    np.testing.assert_allclose(bb_loss(p, g)[0], [want], rtol=1e-14)
    rng = np.random.default_rng(4)
    pp, gg = _pairs(rng, 6, noise=0.3)
    fwd = lambda d: {"out": bb_loss(d["p"], gg)[0]}
    bwd = lambda d, o: {"p": bb_loss_backward(o["out"], bb_loss(d["p"], gg)[1])}
    gradcheck(fwd, bwd, {"p": pp}, ["p"], mode="full", kinks=lambda d: bb_loss_kinks(d["p"], gg))
    mask = np.array([1, 0, 1, 1, 0, 0])
    tot, c = bb_loss_reduced(pp, gg, mask)
    np.testing.assert_allclose(tot, bb_loss(pp, gg)[0][mask > 0].sum() / 4, rtol=1e-14)
    d = bb_loss_reduced_backward(1.0, c)
    assert np.all(d[mask == 0] == 0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_empty_dtype_bad(dtype):
    z = np.zeros((0, 7), dtype)
    l, c = iou3d_loss(z, z)
    assert l.shape == (0,) and iou3d_loss_backward(np.zeros(0, dtype), c).shape == (0, 7)
    p, g = _pairs(np.random.default_rng(0), 3)
    l, c = iou3d_loss(p.astype(dtype), g.astype(dtype), "ciou")
    assert l.dtype == dtype and iou3d_loss_backward(np.ones(3, dtype), c).dtype == dtype
    assert bb_loss(p.astype(dtype), g.astype(dtype))[0].dtype == dtype
    with pytest.raises(ValueError, match="kind"):
        iou3d_loss(p, g, "eiou")
    with pytest.raises(ValueError, match="gt_boxes"):
        iou3d_loss(p, g[:2])
    bad = p.copy()
    bad[0, 6] = np.nan
    with pytest.raises(ValueError, match="pred_boxes"):
        iou3d_loss(bad, g)
