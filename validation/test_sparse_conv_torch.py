"""ops.sparse_conv against torch's dense conv2d / conv3d / conv_transpose2d / conv_transpose3d (float64).

The sparse features are scattered into a dense grid, the dense op runs with the weight permuted from
spconv's (Co, *k, Ci) to torch's (Co, Ci, *k) (transposed: (Ci, Co, *k)), and the sparse output must
equal the dense output at the active output sites. For "conv" the output site set must equal the
non-zero pattern of the dense convolution of the occupancy (all-ones kernel): exact.

Bound model (dot): every output, dx and dW entry is a float64 sum of at most n products (forward
n = K * Ci + 1 with the bias, dx n = K * Co, dW n = the pairs of an offset, db n = V_out; torch's dense
sum adds zeros, which are exact), so each side is within gamma_n * sum|terms| of the exact value and
the two within twice that; sum|terms| is our sparse conv (and its backward) run on absolute values.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.rulebook import build_rulebook, inverse_rulebook
from cmfiou_ref.ops.sparse_conv import sparse_conv, sparse_conv_backward
from cmfiou_ref.testing.bounds import dot_bound, pair_bound
from validation._refs import require

REFERENCE = "torch"
DOT = "dot: 2 gamma_n sum|terms| (float64 sums of n products, any order)"


def _bounds(x, w, rb, dout, bias=None):
    """Per-element pair bounds of out, dx, dW, db from our conv and backward on absolute values."""
    K, ci, co = rb.n_offsets, x.shape[1], w.shape[0]
    out, cache = sparse_conv(np.abs(x), np.abs(w), rb, None if bias is None else np.abs(bias))
    dx, dw, db = sparse_conv_backward(np.abs(dout), cache)
    f64, pairs = np.float64, int(np.diff(rb.offset_start).max())
    return (pair_bound(dot_bound(out, K * ci + 1, f64)), pair_bound(dot_bound(dx, K * co, f64)),
            pair_bound(dot_bound(dw, pairs, f64)), None if db is None else pair_bound(dot_bound(db, dout.shape[0], f64)))

CASES = [
    ("subm3d", (6, 7, 5), True, 3, 1, 1, 1),
    ("subm3d_dil2", (6, 7, 5), True, 3, 1, 2, 2),
    ("conv3d_s2_p1", (7, 8, 6), False, 3, 2, 1, 1),
    ("conv3d_s2_p011", (7, 8, 6), False, 3, 2, (0, 1, 1), 1),
    ("conv_out_311_211", (7, 5, 4), False, (3, 1, 1), (2, 1, 1), 0, 1),
    ("conv3d_k2_s1_d2", (6, 5, 5), False, 2, 1, 0, 2),
    ("subm2d", (9, 8), True, 3, 1, 1, 1),
    ("conv2d_s2_p1", (9, 8), False, 3, 2, 1, 1),
    ("conv2d_k_32_s_21", (9, 8), False, (3, 2), (2, 1), (1, 0), 1),
]


def _sites(rng, shape, n, batch_size=2):
    flat = rng.choice(batch_size * int(np.prod(shape)), size=n, replace=False)
    return np.stack(np.unravel_index(flat, (batch_size,) + tuple(shape)), axis=1).astype(np.int32)


def _dense(features, indices, shape, batch_size):
    grid = np.zeros((batch_size,) + tuple(shape) + (features.shape[1],))
    grid[tuple(indices.T.astype(np.int64))] = features
    return np.moveaxis(grid, -1, 1)


def _at_sites(dense, indices):
    return np.moveaxis(dense, 1, -1)[tuple(indices.T.astype(np.int64))]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_matches_dense_torch(case, xcheck):
    torch = require("torch", "pip install torch (the CPU wheel)")
    F = torch.nn.functional
    name, shape, subm, k, s, p, d = case
    D = len(shape)
    rng = np.random.default_rng(len(name) + 10 * D)
    idx = _sites(rng, shape, 30)
    rb = build_rulebook(idx, shape, 2, k, subm=subm, stride=s, padding=p if not subm else 0, dilation=d)
    ci, co = 3, 4
    x = rng.standard_normal((idx.shape[0], ci))
    w = rng.standard_normal((co,) + rb.kernel_size + (ci,))
    bias = rng.standard_normal(co)
    out, cache = sparse_conv(x, w, rb, bias)
    wt = torch.tensor(np.moveaxis(w, -1, 1))  # (Co, Ci, *k)
    conv = F.conv3d if D == 3 else F.conv2d
    xd = torch.tensor(_dense(x, idx, shape, 2), requires_grad=True)
    wtt = wt.clone().requires_grad_(True)
    ref = conv(xd, wtt, torch.tensor(bias), stride=rb.stride, padding=rb.padding, dilation=rb.dilation)
    assert tuple(ref.shape[2:]) == rb.out_shape
    ref_sites = _at_sites(ref.detach().numpy(), rb.out_indices)

    # gradients: dense backward of sum(ref[sites] * dout), read at the input sites
    dout = rng.standard_normal(out.shape)
    mask = torch.tensor(_dense(dout, rb.out_indices, rb.out_shape, 2))
    (ref * mask).sum().backward()
    dx, dw, db = sparse_conv_backward(dout, cache)
    b_out, b_dx, b_dw, b_db = _bounds(x, w, rb, dout, bias)
    xcheck.within("out", out, ref_sites, b_out, DOT)
    xcheck.within("dx", dx, _at_sites(xd.grad.numpy(), idx), b_dx, DOT)
    xcheck.within("dW", dw, np.moveaxis(wtt.grad.numpy(), 1, -1), b_dw, DOT)
    xcheck.within("db", db, dout.sum(0), b_db, DOT)
    print(f"{name}: " + ", ".join(f"{r['check']} {r['max_err']:.1e} ({r['ratio']:.1e} of bound)" for r in xcheck.rows))

    if not subm:
        occ = conv(torch.tensor(_dense(np.ones((idx.shape[0], 1)), idx, shape, 2)),
                   torch.ones((1, 1) + rb.kernel_size, dtype=torch.float64),
                   stride=rb.stride, padding=rb.padding, dilation=rb.dilation)
        nz = np.argwhere(occ.numpy()[:, 0] > 0)
        got = rb.out_indices.astype(np.int64)
        xcheck.exact("out sites", np.array(sorted(map(tuple, got.tolist()))), np.array(sorted(map(tuple, nz.tolist()))),
                     "exact: integer site set")


@pytest.mark.parametrize("case", [c for c in CASES if not c[2]], ids=[c[0] for c in CASES if not c[2]])
def test_inverse_matches_conv_transpose(case, xcheck):
    torch = require("torch", "pip install torch (the CPU wheel)")
    F = torch.nn.functional
    name, shape, _, k, s, p, d = case
    D = len(shape)
    rng = np.random.default_rng(len(name) + 100)
    idx = _sites(rng, shape, 30)
    irb = inverse_rulebook(build_rulebook(idx, shape, 2, k, subm=False, stride=s, padding=p, dilation=d))
    ci, co = 4, 3
    x = rng.standard_normal((irb.in_indices.shape[0], ci))
    w = rng.standard_normal((co,) + irb.kernel_size + (ci,))
    out, cache = sparse_conv(x, w, irb)
    np.testing.assert_array_equal(irb.out_indices, idx)
    convt = F.conv_transpose3d if D == 3 else F.conv_transpose2d
    # torch's transposed output size, topped up by output_padding to the original grid
    base = tuple((n - 1) * ss - 2 * pp + dd * (kk - 1) + 1 for n, ss, pp, dd, kk in
                 zip(irb.in_shape, irb.stride, irb.padding, irb.dilation, irb.kernel_size))
    extra = tuple(a - b for a, b in zip(irb.out_shape, base))
    wtt = torch.tensor(np.moveaxis(w, -1, 0), requires_grad=True)  # (Ci, Co, *k)
    xd = torch.tensor(_dense(x, irb.in_indices, irb.in_shape, 2), requires_grad=True)
    if all(0 <= e < max(ss, dd) for e, ss, dd in zip(extra, irb.stride, irb.dilation)):
        ref = convt(xd, wtt, stride=irb.stride, padding=irb.padding, output_padding=extra, dilation=irb.dilation)
    else:  # output_padding out of torch's range: crop a larger output instead
        ref = convt(xd, wtt, stride=irb.stride, padding=irb.padding, dilation=irb.dilation)
        pad = [0, 0] * D
        for a, e in enumerate(extra):
            pad[2 * (D - 1 - a) + 1] = max(e, 0)
        ref = F.pad(ref, pad)[(slice(None), slice(None)) + tuple(slice(0, n) for n in irb.out_shape)]
    dout = rng.standard_normal(out.shape)
    (ref * torch.tensor(_dense(dout, idx, irb.out_shape, 2))).sum().backward()
    dx, dw, _ = sparse_conv_backward(dout, cache)
    b_out, b_dx, b_dw, _ = _bounds(x, w, irb, dout)
    xcheck.within("out", out, _at_sites(ref.detach().numpy(), idx), b_out, DOT)
    xcheck.within("dx", dx, _at_sites(xd.grad.numpy(), irb.in_indices), b_dx, DOT)
    xcheck.within("dW", dw, np.moveaxis(wtt.grad.numpy(), 0, -1), b_dw, DOT)
    print(f"inverse {name}: " + ", ".join(f"{r['check']} {r['max_err']:.1e} ({r['ratio']:.1e} of bound)"
                                          for r in xcheck.rows))
