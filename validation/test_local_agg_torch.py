"""ops.local_agg against a torch reference in float64: a DENSE padded raster of the owners' features,
unfolded with F.unfold (dense k x k, and the 5x5 dilated taps as a 3 x 3 window at dilation 2), read
at each point's cell; forward and the autograd backward.

Bound models: the forward is a gather of owners' features (exact); the backward a scatter-add of dout
to the owners, a sum of at most n = N x taps terms (dot: 2 gamma_n x the same scatter of |dout|).
"""

import numpy as np
import pytest

from cmfiou_ref.ops.local_agg import TAPS_5X5_DILATE, local_aggregate, local_aggregate_backward, taps_dense
from cmfiou_ref.testing.bounds import dot_bound, pair_bound
from validation._refs import require

REFERENCE = "torch"

WHY = "pip install torch==2.13.0 (the CPU wheel)"


def _torch_local_aggregate(torch, features, cells, k, dilation, taps):
    """out (N, T * C) through a dense raster + F.unfold; `taps` maps unfold's window order to ours."""
    F = torch.nn.functional
    N, C = features.shape
    rmin, cmin = cells.min(axis=0)
    rows, cols = cells[:, 0] - rmin, cells[:, 1] - cmin
    Hd, Wd = int(rows.max()) + 1, int(cols.max()) + 1
    # owner raster: the lowest point index per cell (write in reverse order so the lowest lands last)
    owner = np.full((Hd, Wd), -1, np.int64)
    for n in range(N - 1, -1, -1):
        owner[rows[n], cols[n]] = n
    ft = torch.tensor(features, requires_grad=True)
    padded = torch.cat([torch.zeros((1, C), dtype=torch.float64), ft])  # row 0 = empty cell
    img = padded[torch.tensor(owner + 1)].permute(2, 0, 1)[None]  # (1, C, Hd, Wd)
    r = dilation * (k // 2)
    cols_t = F.unfold(img, kernel_size=k, dilation=dilation, padding=r)  # (1, C * k * k, Hd * Wd)
    cols_t = cols_t[0].reshape(C, k * k, Hd * Wd)
    at = cols_t[:, :, torch.tensor(rows * Wd + cols)]  # (C, k * k, N)
    # unfold's window index of tap (dr, dc) is (dr / d + k // 2) * k + (dc / d + k // 2)
    win = [(dr // dilation + k // 2) * k + (dc // dilation + k // 2) for dr, dc in taps.tolist()]
    out = at[:, torch.tensor(win), :].permute(2, 1, 0).reshape(N, -1)  # (N, T, C) -> tap-major
    return ft, out


@pytest.mark.parametrize("name", ["dense3", "dense5", "dense7", "dilate5"])
def test_local_aggregate_matches_unfold(name, xcheck):
    torch = require("torch", WHY)
    k, d, taps = {"dense3": (3, 1, taps_dense(3)), "dense5": (5, 1, taps_dense(5)),
                  "dense7": (7, 1, taps_dense(7)), "dilate5": (3, 2, TAPS_5X5_DILATE)}[name]
    rng = np.random.default_rng(7)
    N, C, n_rois, h, w = 250, 4, 3, 16, 14
    roi = rng.integers(0, n_rois, N)
    cells = np.stack([roi * h + rng.integers(0, h, N), rng.integers(0, w, N) + 100], axis=1)
    features = rng.standard_normal((N, C))
    out, cache = local_aggregate(features, cells, taps)
    dout = rng.standard_normal(out.shape)
    ft, ot = _torch_local_aggregate(torch, features, cells, k, d, taps)
    (ot * torch.tensor(dout)).sum().backward()
    xcheck.exact("out", out, ot.detach().numpy(), "exact: a gather")
    env = local_aggregate_backward(np.abs(dout), cache)
    xcheck.within("dfeatures", local_aggregate_backward(dout, cache), ft.grad.numpy(),
                  pair_bound(dot_bound(env, N * len(taps), np.float64)), "dot: 2 gamma_n sum|terms| (scatter-add)")
