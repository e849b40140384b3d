"""ops.interp against torch in float64: grid_sample (bilinear, zeros, align_corners=False) forward and
gradients w.r.t. input and grid; scatter-mean against scatter_reduce('mean'); the gather against
index_select; gradients by torch autograd."""

import numpy as np

from cmfiou_ref.ops.interp import (bilinear_sample, bilinear_sample_backward, gather_2d, gather_2d_backward,
                                   scatter_mean_2d, scatter_mean_2d_backward)
from validation._refs import require

WHY = "pip install torch==2.13.0 (the CPU wheel)"


def _positions(rng, m, h, w):
    # spread over [-1.5, W + 0.5] x [-1.5, H + 0.5]: inside, on the border band and outside; plus
    # exact pixel centres and exact integers (kinks: both sides use the cell [floor(x), floor(x) + 1])
    xy = np.stack([rng.uniform(-1.5, w + 0.5, m), rng.uniform(-1.5, h + 0.5, m)], axis=1)
    exact = np.array([[0.0, 0.0], [w - 1.0, h - 1.0], [-0.5, 0.0], [w - 0.5, 1.0], [-1.0, -1.0], [w, h],
                      [2.0, 1.5], [1.25, h - 1.0]])
    return np.concatenate([xy, exact])


def test_bilinear_matches_grid_sample():
    torch = require("torch", WHY)
    F = torch.nn.functional
    rng = np.random.default_rng(0)
    # powers of two: the normalisation g <-> x round-trips exactly, so even the exact-integer positions
    # (kinks) land in the same cell on both sides
    C, H, W = 5, 8, 16
    fmap = rng.standard_normal((C, H, W))
    xy = _positions(rng, 300, H, W)
    dout = rng.standard_normal((xy.shape[0], C))
    out, cache = bilinear_sample(fmap, xy)
    dmap, dxy = bilinear_sample_backward(dout, cache)

    ft = torch.tensor(fmap[None], requires_grad=True)  # (1, C, H, W)
    # the documented mapping: g = (2 x + 1) / W - 1
    g = np.stack([(2 * xy[:, 0] + 1) / W - 1, (2 * xy[:, 1] + 1) / H - 1], axis=1)
    gt = torch.tensor(g[None, None], requires_grad=True)  # (1, 1, M, 2)
    ot = F.grid_sample(ft, gt, mode="bilinear", padding_mode="zeros", align_corners=False)  # (1, C, 1, M)
    ot = ot[0, :, 0, :].T
    (ot * torch.tensor(dout)).sum().backward()
    np.testing.assert_allclose(out, ot.detach().numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dmap, ft.grad.numpy()[0], rtol=1e-12, atol=1e-12)
    # chain rule through x(g) = ((g + 1) W - 1) / 2: dL/dg = dL/dx * W / 2
    dxy_t = gt.grad.numpy()[0, 0] / np.array([W / 2.0, H / 2.0])
    np.testing.assert_allclose(dxy, dxy_t, rtol=1e-10, atol=1e-10)


def test_scatter_mean_and_gather_match_torch():
    torch = require("torch", WHY)
    rng = np.random.default_rng(1)
    V, C = 400, 6
    feats = rng.standard_normal((V, C))
    pix = np.stack([rng.integers(0, 2, V), rng.integers(0, 10, V), rng.integers(0, 8, V)], axis=1)
    site, upix, inverse, cache = scatter_mean_2d(feats, pix, (10, 8))
    dsite = rng.standard_normal(site.shape)
    dfeat = scatter_mean_2d_backward(dsite, cache)

    ft = torch.tensor(feats, requires_grad=True)
    idx = torch.tensor(inverse)[:, None].expand(V, C)
    st = torch.zeros(site.shape, dtype=torch.float64).scatter_reduce(0, idx, ft, reduce="mean", include_self=False)
    (st * torch.tensor(dsite)).sum().backward()
    np.testing.assert_allclose(site, st.detach().numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dfeat, ft.grad.numpy(), rtol=1e-12, atol=1e-12)
    # the sites themselves: torch.unique of the same keys, reordered by first occurrence
    uniq = torch.unique(torch.tensor(pix), dim=0)
    assert {tuple(r) for r in uniq.tolist()} == {tuple(r) for r in upix.tolist()}

    dout = rng.standard_normal((V, C))
    back, gcache = gather_2d(site, inverse)
    sg = torch.tensor(site, requires_grad=True)
    bt = torch.index_select(sg, 0, torch.tensor(inverse))
    (bt * torch.tensor(dout)).sum().backward()
    np.testing.assert_array_equal(back, bt.detach().numpy())
    np.testing.assert_allclose(gather_2d_backward(dout, gcache), sg.grad.numpy(), rtol=1e-12, atol=1e-12)
