"""ops.interp against torch in float64: grid_sample (bilinear, zeros, align_corners=False) forward and
gradients w.r.t. input and grid; scatter-mean against scatter_reduce('mean'); the gather against
index_select; gradients by torch autograd.

Bound models:
    - bilinear forward (dot): 4 weighted taps, each weight from 3 roundings (the fraction, 1 - f, the
      product): n = 7, sum|terms| = the same sample of |fmap| (weights are >= 0); its map gradient, a
      scatter of dout x weight over at most M samples: n = M + 3, x the same scatter of |dout|.
    - the position gradient (dot): dL/dx = sum_c dout_c [(f01 - f00)(1 - fy) + (f11 - f10) fy], 4 C
      products of three factors (n = 4 C + 3); sum|terms| = sum_c |dout_c| x (the |fmap| column
      interpolations at floor(x) and floor(x) + 1), i.e. our own sampler of |fmap| at integer x (and the
      same along y); torch's dL/dg * 2 / W is exact (W, H powers of two).
    - scatter-mean (dot): a sum of at most n = largest cell count terms and a division (n + 1);
      its gradient dout / count: n = 2; gather: exact; gather gradient: a scatter-add (n = multiplicity).
"""

import numpy as np

from cmfiou_ref.ops.interp import (bilinear_sample, bilinear_sample_backward, gather_2d, gather_2d_backward,
                                   scatter_mean_2d, scatter_mean_2d_backward)
from cmfiou_ref.testing.bounds import dot_bound, pair_bound
from validation._refs import require

REFERENCE = "torch"
DOT = "dot: 2 gamma_n sum|terms|"

WHY = "pip install torch==2.13.0 (the CPU wheel)"


def _positions(rng, m, h, w):
    # spread over [-1.5, W + 0.5] x [-1.5, H + 0.5]: inside, on the border band and outside; plus
    # exact pixel centres and exact integers (kinks: both sides use the cell [floor(x), floor(x) + 1])
    xy = np.stack([rng.uniform(-1.5, w + 0.5, m), rng.uniform(-1.5, h + 0.5, m)], axis=1)
    exact = np.array([[0.0, 0.0], [w - 1.0, h - 1.0], [-0.5, 0.0], [w - 0.5, 1.0], [-1.0, -1.0], [w, h],
                      [2.0, 1.5], [1.25, h - 1.0]])
    return np.concatenate([xy, exact])


def test_bilinear_matches_grid_sample(xcheck):
    torch = require("torch", WHY)
    F = torch.nn.functional
    rng = np.random.default_rng(0)
    # powers of two: the normalisation g <-> x round-trips exactly, so even the exact-integer positions
    # (kinks) land in the same cell on both sides
    C, H, W = 5, 8, 16
    fmap = rng.standard_normal((C, H, W))
    xy = _positions(rng, 300, H, W)
    dout = rng.standard_normal((xy.shape[0], C))
    # the documented mapping: g = (2 x + 1) / W - 1; torch un-normalises x = ((g + 1) W - 1) / 2, which
    # is not an exact round trip for every x: both sides are given the positions torch sees (powers of
    # two keep the exact-integer kinks exact through the round trip)
    g = np.stack([(2 * xy[:, 0] + 1) / W - 1, (2 * xy[:, 1] + 1) / H - 1], axis=1)
    xy = np.stack([((g[:, 0] + 1) * W - 1) / 2, ((g[:, 1] + 1) * H - 1) / 2], axis=1)
    out, cache = bilinear_sample(fmap, xy)
    dmap, dxy = bilinear_sample_backward(dout, cache)

    ft = torch.tensor(fmap[None], requires_grad=True)  # (1, C, H, W)
    gt = torch.tensor(g[None, None], requires_grad=True)  # (1, 1, M, 2)
    ot = F.grid_sample(ft, gt, mode="bilinear", padding_mode="zeros", align_corners=False)  # (1, C, 1, M)
    ot = ot[0, :, 0, :].T
    (ot * torch.tensor(dout)).sum().backward()
    env_out, env_cache = bilinear_sample(np.abs(fmap), xy)
    env_dmap = bilinear_sample_backward(np.abs(dout), env_cache)[0]
    f64 = np.float64
    xcheck.within("out", out, ot.detach().numpy(), pair_bound(dot_bound(env_out, 7, f64)), DOT)
    xcheck.within("dmap", dmap, ft.grad.numpy()[0], pair_bound(dot_bound(env_dmap, xy.shape[0] + 3, f64)), DOT)
    # chain rule through x(g) = ((g + 1) W - 1) / 2: dL/dg = dL/dx * W / 2
    dxy_t = gt.grad.numpy()[0, 0] / np.array([W / 2.0, H / 2.0])
    x0, y0 = np.floor(xy[:, 0]), np.floor(xy[:, 1])
    absmap = np.abs(fmap)
    env_x = sum(np.abs(dout) * bilinear_sample(absmap, np.stack([x0 + k, xy[:, 1]], 1))[0] for k in (0, 1)).sum(1)
    env_y = sum(np.abs(dout) * bilinear_sample(absmap, np.stack([xy[:, 0], y0 + k], 1))[0] for k in (0, 1)).sum(1)
    b_dxy = pair_bound(dot_bound(np.stack([env_x, env_y], 1), 4 * C + 3, f64))
    xcheck.within("dxy", dxy, dxy_t, b_dxy, DOT + " (tap differences: n = 4 C + 3)")


def test_scatter_mean_and_gather_match_torch(xcheck):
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
    n = int(np.bincount(inverse).max())
    env_site = scatter_mean_2d(np.abs(feats), pix, (10, 8))[0]
    xcheck.within("scatter-mean", site, st.detach().numpy(), pair_bound(dot_bound(env_site, n + 1, np.float64)), DOT)
    xcheck.within("scatter-mean grad", dfeat, ft.grad.numpy(), pair_bound(dot_bound(np.abs(dfeat), 2, np.float64)), DOT)
    # the sites themselves: torch.unique of the same keys, reordered by first occurrence
    uniq = torch.unique(torch.tensor(pix), dim=0)
    xcheck.exact("sites", np.array(sorted(map(tuple, upix.tolist()))), np.array(sorted(map(tuple, uniq.tolist()))),
                 "exact: integer keys")

    dout = rng.standard_normal((V, C))
    back, gcache = gather_2d(site, inverse)
    sg = torch.tensor(site, requires_grad=True)
    bt = torch.index_select(sg, 0, torch.tensor(inverse))
    (bt * torch.tensor(dout)).sum().backward()
    xcheck.exact("gather", back, bt.detach().numpy(), "exact: a copy")
    env = gather_2d_backward(np.abs(dout), gcache)
    xcheck.within("gather grad", gather_2d_backward(dout, gcache), sg.grad.numpy(),
                  pair_bound(dot_bound(env, n, np.float64)), DOT + " (scatter-add, n = multiplicity)")
