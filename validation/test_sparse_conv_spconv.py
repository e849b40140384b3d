"""ops.rulebook / ops.sparse_conv against spconv 2.3.8 (CPU build).

spconv CPU is run with torch.set_num_threads(1): with 2 threads its CPU kernels give wrong,
run-dependent results on this machine. Its backward calls `torch.cuda.current_stream()` through
`spconv.pytorch.ops.get_current_stream`, which fails on CPU-only torch; the test patches it to return 0
(the null stream, unused by the CPU kernels).

Checked: output sites (set and order), the pairs of every kernel offset (order included; spconv keeps
only the first half of a subm rulebook, the rest is its mirror), features and the gradients of features
and weight, in float32:
    - every single op (ours and spconv's on the same input): elementwise
      |ours - spconv| <= 1e-5 + 1e-6 |spconv| (measured: max absolute 7.7e-6 at these sizes, on outputs
      up to ~170; the relative term only matters above |out| ~ 10, where float32's spacing approaches
      1e-5 (1.5e-5 at 128), so a purely absolute 1e-5 is not a float32 bound there);
    - conv then inverse chained (each side feeding its own conv output into its inverse), as upstream
      runs them: elementwise |ours - spconv| <= 1e-5 + 1e-5 |spconv| (the conv's own float32 rounding,
      ~1e-6, is amplified by the inverse's weights; measured 1.1e-5 absolute on outputs up to ~170);
    - gradients (sums of up to K * V_out float32 products): max error <= 1e-5 x max(1, largest entry).
At 64 -> 64 channels both implementations are ~1e-5..1e-4 (absolute) from the float64 result, ~1e-7
relative, and differ from each other by as much.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.rulebook import build_rulebook, inverse_rulebook
from cmfiou_ref.ops.sparse_conv import sparse_conv, sparse_conv_backward
from validation._refs import require

# (name, D, shape, subm, kernel, stride, padding, then inverse?) ; upstream's conv kinds
CASES = [
    ("subm3d", 3, (9, 12, 10), True, 3, 1, 1, False),
    ("conv3d_s2_p1", 3, (9, 12, 10), False, 3, 2, 1, False),
    ("conv3d_s2_p011", 3, (9, 12, 10), False, 3, 2, (0, 1, 1), False),
    ("conv_out_311_211", 3, (9, 12, 10), False, (3, 1, 1), (2, 1, 1), 0, False),
    ("inverse3d", 3, (9, 12, 10), False, 3, 2, 1, True),
    ("subm2d", 2, (14, 11), True, 3, 1, 1, False),
    ("conv2d_s2_p1", 2, (14, 11), False, 3, 2, 1, False),
    ("inverse2d", 2, (14, 11), False, 3, 2, 1, True),
]


def _sites(rng, shape, n, batch_size=2):
    flat = rng.choice(batch_size * int(np.prod(shape)), size=n, replace=False)
    return np.stack(np.unravel_index(flat, (batch_size,) + tuple(shape)), axis=1).astype(np.int32)


@pytest.fixture
def spc(monkeypatch):
    torch = require("torch", "pip install torch (the CPU wheel)")
    spconv_pt = require("spconv.pytorch", "pip install spconv==2.3.8 (CPU build)")
    import spconv.pytorch.ops as spops

    monkeypatch.setattr(spops, "get_current_stream", lambda: 0)
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield torch, spconv_pt
    torch.set_num_threads(old)


def _layer(spconv_pt, D, subm, transposed, ci, co, k, s, p, key):
    if transposed:
        cls = spconv_pt.SparseInverseConv3d if D == 3 else spconv_pt.SparseInverseConv2d
        return cls(ci, co, k, indice_key=key, bias=False)
    if subm:
        cls = spconv_pt.SubMConv3d if D == 3 else spconv_pt.SubMConv2d
        return cls(ci, co, k, padding=p, indice_key=key, bias=False)
    cls = spconv_pt.SparseConv3d if D == 3 else spconv_pt.SparseConv2d
    return cls(ci, co, k, stride=s, padding=p, indice_key=key, bias=False)


def _spconv_pairs(indice_data, K):
    """spconv's (2, K, max) indice_pairs and per-offset counts -> list of (in, out) arrays per offset."""
    pairs = indice_data.indice_pairs.numpy()
    nums = indice_data.indice_pair_num.numpy()
    return [(pairs[0, t, :nums[t]].astype(np.int64), pairs[1, t, :nums[t]].astype(np.int64)) for t in range(K)]


def _grad_ok(mine, ref, what):
    scale = max(1.0, float(np.abs(ref).max()))
    err = float(np.abs(mine - ref).max()) if ref.size else 0.0
    # gradients sum up to K * V_out float32 products: 1e-5 relative to their largest entry
    assert err <= 1e-5 * scale, (what, err, scale)
    return err, scale


def _check_against_spconv(torch, spconv_pt, case, channels, idx, rng):
    """Sites, pairs, features and gradients of ours vs spconv on the sites `idx` (batch of 2)."""
    name, D, shape, subm, k, s, p, inverse = case
    ci, co = channels
    x = rng.standard_normal((idx.shape[0], ci)).astype(np.float32)

    rb = build_rulebook(idx, shape, 2, k, subm=subm, stride=s, padding=p)
    st = spconv_pt.SparseConvTensor(torch.tensor(x, requires_grad=True), torch.tensor(idx), list(shape), 2)
    layer = _layer(spconv_pt, D, subm, False, ci, co, k, s, p, "k1")
    w = rng.standard_normal(tuple(layer.weight.shape)).astype(np.float32)
    assert w.shape == (co,) + rb.kernel_size + (ci,)  # spconv 2.x layout (Co, *k, Ci)
    with torch.no_grad():
        layer.weight.copy_(torch.tensor(w))
    y = layer(st)

    # pairs and sites of the forward conv (order included)
    ref_pairs = _spconv_pairs(y.indice_dict["k1"], rb.n_offsets)
    for t in range(rb.n_offsets):
        a, b = rb.offset_start[t], rb.offset_start[t + 1]
        mine = (rb.pair_in[a:b], rb.pair_out[a:b])
        if subm and t == rb.n_offsets // 2:
            # spconv keeps no pairs for the subm centre offset (it is the identity, applied directly)
            np.testing.assert_array_equal(mine[0], np.arange(idx.shape[0]))
            np.testing.assert_array_equal(mine[1], np.arange(idx.shape[0]))
            assert ref_pairs[t][0].size == 0 or np.array_equal(ref_pairs[t][0], ref_pairs[t][1])
        elif subm and t > rb.n_offsets // 2:
            # spconv stores only the first half of a subm rulebook: offset K-1-t is offset t swapped
            m = rb.n_offsets - 1 - t
            assert ref_pairs[t][0].size == 0
            assert set(zip(*map(list, mine))) == set(zip(ref_pairs[m][1].tolist(), ref_pairs[m][0].tolist()))
        else:
            np.testing.assert_array_equal(mine[0], ref_pairs[t][0], err_msg=f"offset {t} in")
            np.testing.assert_array_equal(mine[1], ref_pairs[t][1], err_msg=f"offset {t} out")
    np.testing.assert_array_equal(rb.out_indices, y.indices.numpy())
    assert tuple(y.spatial_shape) == rb.out_shape

    out, cache = sparse_conv(x, w, rb)
    ref_y = y.features.detach().numpy()
    err_f = np.abs(out - ref_y).max()
    np.testing.assert_allclose(out, ref_y, rtol=1e-6, atol=1e-5)  # single op (see the module docstring)
    msg = f"{name} {ci}->{co}: max |out - spconv| {err_f:.2e}"
    if inverse:
        co2 = 4 if co < 16 else 16
        inv_layer = _layer(spconv_pt, D, False, True, co, co2, k, s, p, "k1")
        w2 = rng.standard_normal(tuple(inv_layer.weight.shape)).astype(np.float32)
        with torch.no_grad():
            inv_layer.weight.copy_(torch.tensor(w2))
        y.features.retain_grad()
        z = inv_layer(y)
        irb = inverse_rulebook(rb)
        np.testing.assert_array_equal(irb.out_indices, z.indices.numpy())
        np.testing.assert_array_equal(irb.out_indices, idx)
        ref_z = z.features.detach().numpy()
        # the inverse alone, on spconv's own input: a single op
        single, _ = sparse_conv(ref_y, w2, irb)
        err_inv = np.abs(single - ref_z).max()
        np.testing.assert_allclose(single, ref_z, rtol=1e-6, atol=1e-5)
        # chained (our conv output into our inverse): see the module docstring for the bound
        out2, cache2 = sparse_conv(out, w2, irb)
        err_chain = np.abs(out2 - ref_z).max()
        np.testing.assert_allclose(out2, ref_z, rtol=1e-5, atol=1e-5)
        msg += f", inverse alone {err_inv:.2e}, conv+inverse chained {err_chain:.2e} (|z| <= {np.abs(ref_z).max():.0f})"
        ref, mine = z.features, out2
    else:
        ref, mine = y.features, out
    dout = rng.standard_normal(mine.shape).astype(np.float32)
    (ref * torch.tensor(dout)).sum().backward()

    if inverse:
        dmid, dw2, _ = sparse_conv_backward(dout, cache2)
        _grad_ok(dw2, inv_layer.weight.grad.numpy(), "inverse dW")
        _grad_ok(dmid, y.features.grad.numpy(), "inverse dx")
        dx, dw, _ = sparse_conv_backward(dmid, cache)
    else:
        dx, dw, _ = sparse_conv_backward(dout, cache)
    err_dx, scale_x = _grad_ok(dx, st.features.grad.numpy(), "dx")
    err_dw, scale_w = _grad_ok(dw, layer.weight.grad.numpy(), "dW")
    print(msg + f", |dx| {err_dx:.2e} (scale {scale_x:.1f}), |dW| {err_dw:.2e} (scale {scale_w:.1f})")


@pytest.mark.parametrize("channels", [(5, 6), (16, 16)], ids=["fused", "blas"])
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_matches_spconv(spc, case, channels):
    # (5, 6) channels take ops.sparse_conv's fused loop, (16, 16) its BLAS path
    torch, spconv_pt = spc
    name, D, shape = case[:3]
    rng = np.random.default_rng(len(name) * 7 + D)
    _check_against_spconv(torch, spconv_pt, case, channels, _sites(rng, shape, 60), rng)


SAME_COORDS = ("subm3d", "conv3d_s2_p1", "inverse3d", "subm2d", "inverse2d")


@pytest.mark.parametrize("case", [c for c in CASES if c[0] in SAME_COORDS], ids=lambda c: c[0])
def test_batch_of_two_with_the_same_coordinates(spc, case):
    """Both batches hold the same coordinates (different features): sites, order and values as spconv."""
    torch, spconv_pt = spc
    name, D, shape = case[:3]
    rng = np.random.default_rng(len(name) + 40)
    one = _sites(rng, shape, 30, batch_size=1)
    idx = np.concatenate([one, one + np.array([1] + [0] * D, np.int32)])
    _check_against_spconv(torch, spconv_pt, case, (5, 6), idx, rng)


def test_inverse_restores_strided_input_sites(spc):
    """A strided conv with a key, then an inverse with that key: spconv restores the input order."""
    torch, spconv_pt = spc
    rng = np.random.default_rng(5)
    shape = (7, 9, 8)
    idx = _sites(rng, shape, 40)
    rb = build_rulebook(idx, shape, 2, 3, subm=False, stride=2, padding=(0, 1, 1))
    st = spconv_pt.SparseConvTensor(torch.zeros((40, 1)), torch.tensor(idx), list(shape), 2)
    y = _layer(spconv_pt, 3, False, False, 1, 1, 3, 2, (0, 1, 1), "a")(st)
    z = _layer(spconv_pt, 3, False, True, 1, 1, 3, 2, (0, 1, 1), "a")(y)
    np.testing.assert_array_equal(inverse_rulebook(rb).out_indices, z.indices.numpy())
    np.testing.assert_array_equal(rb.out_indices, y.indices.numpy())
