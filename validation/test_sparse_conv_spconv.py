"""ops.rulebook / ops.sparse_conv against spconv 2.3.8 (CPU build).

spconv CPU is run with torch.set_num_threads(1): with 2 threads its CPU kernels give wrong,
run-dependent results on this machine. Its backward calls `torch.cuda.current_stream()` through
`spconv.pytorch.ops.get_current_stream`, which fails on CPU-only torch; the test patches it to return 0
(the null stream, unused by the CPU kernels).

Checked: output sites (set and order), the pairs of every kernel offset (order included; spconv keeps
only the first half of a subm rulebook, the rest is its mirror): exact (integer results). Features and
the gradients of features and weight, in float32, against error bounds from the size of the TERMS
(cmfiou_ref.testing.bounds), never from the size of the result: every output is a sum with cancellation
(the inverse3d-blas case has one value 1.56 made of float32 terms up to ~60, where ours and spconv's
summation orders differ by 1.5e-5, beyond any tolerance taken from |1.56|).
    - single op (dot model): each output is a sum of at most n = K * Ci products, so each
      implementation is within gamma_n * sum|terms| of the exact value of the float32 inputs, whatever
      its order (BLAS kernel, SIMD width, FMA), and the two within twice that; sum|terms| is our conv
      run in float64 on |features|, |weight|. dx: n = K * Co (the transposed conv of dout); dW: n = the
      largest pair count of an offset (a sum over pairs).
    - conv then inverse chained (each side feeding its own conv output into its inverse), and the
      gradients flowing back through both (chain envelope): gamma of the total term count along the
      chain times the same chain run on absolute values (bounds.chain_bound), twice.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.rulebook import build_rulebook, inverse_rulebook
from cmfiou_ref.ops.sparse_conv import sparse_conv, sparse_conv_backward
from cmfiou_ref.testing.bounds import chain_bound, dot_bound, pair_bound
from validation._refs import require

REFERENCE = "spconv"
DOT = "dot: 2 gamma_n sum|terms| (two float32 sums of n products, any order)"
CHAIN = "chain envelope: 2 gamma_(sum n) x the chain on |x|, |W|, |dout|"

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


def _max_pairs(rb):
    return int(np.diff(rb.offset_start).max()) if rb.n_offsets else 0


def _envelope(x, w, rb, dout):
    """|terms| sums in float64: forward on |x|, |W|, and its backward of |dout| (dx and dW envelopes)."""
    out, cache = sparse_conv(np.abs(x).astype(np.float64), np.abs(w).astype(np.float64), rb)
    dx, dw, _ = sparse_conv_backward(np.abs(dout).astype(np.float64), cache)
    return out, cache, dx, dw


def _check_against_spconv(xcheck, torch, spconv_pt, case, channels, idx, rng):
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

    # pairs and sites of the forward conv (order included): exact, integer results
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
    xcheck.exact("out_indices", rb.out_indices, y.indices.numpy(), "exact: integer sites and their order")
    assert tuple(y.spatial_shape) == rb.out_shape

    K = rb.n_offsets
    out, cache = sparse_conv(x, w, rb)
    ref_y = y.features.detach().numpy()
    f32 = np.float32
    if inverse:
        co2 = 4 if co < 16 else 16
        inv_layer = _layer(spconv_pt, D, False, True, co, co2, k, s, p, "k1")
        w2 = rng.standard_normal(tuple(inv_layer.weight.shape)).astype(np.float32)
        with torch.no_grad():
            inv_layer.weight.copy_(torch.tensor(w2))
        y.features.retain_grad()
        z = inv_layer(y)
        irb = inverse_rulebook(rb)
        xcheck.exact("inverse out_indices", irb.out_indices, z.indices.numpy(), "exact: integer sites")
        np.testing.assert_array_equal(irb.out_indices, idx)
        ref_z = z.features.detach().numpy()
        out2, cache2 = sparse_conv(out, w2, irb)
        dout = rng.standard_normal(out2.shape).astype(np.float32)
    else:
        dout = rng.standard_normal(out.shape).astype(np.float32)

    # the first conv alone: a single op on the same float32 inputs (dot model)
    env1, cache_abs1 = _envelope(x, w, rb, np.zeros(out.shape))[:2]
    xcheck.within("features", out, ref_y, pair_bound(dot_bound(env1, K * ci, f32)), DOT)
    if inverse:
        # the inverse alone, on spconv's own input: a single op (dot model, n = K * co)
        single, _ = sparse_conv(ref_y, w2, irb)
        env_single = _envelope(ref_y, w2, irb, np.zeros(single.shape))[0]
        xcheck.within("inverse alone", single, ref_z, pair_bound(dot_bound(env_single, K * co, f32)), DOT)
        # chained (our conv output into our inverse): the envelope of the chain on absolute values
        env2, _, env_dmid, env_dw2 = _envelope(env1, w2, irb, dout)
        n_chain = [K * ci, K * co]
        xcheck.within("conv+inverse chained", out2, ref_z, pair_bound(chain_bound(env2, n_chain, f32)), CHAIN)
        ref, mine = z.features, out2
    else:
        ref, mine = y.features, out
    (ref * torch.tensor(dout)).sum().backward()

    if inverse:
        dmid, dw2, _ = sparse_conv_backward(dout, cache2)
        # dW2 = sum over pairs of mid^T dout: mid carries the first conv's error (chain); dmid = the
        # transposed inverse of dout alone (dot, n = K * co2)
        xcheck.within("inverse dW", dw2, inv_layer.weight.grad.numpy(),
                      pair_bound(chain_bound(env_dw2, [K * ci, _max_pairs(irb)], f32)), CHAIN)
        xcheck.within("inverse dx", dmid, y.features.grad.numpy(),
                      pair_bound(dot_bound(env_dmid, K * co2, f32)), DOT)
        dx, dw, _ = sparse_conv_backward(dmid, cache)
        env_dx, env_dw, _ = sparse_conv_backward(env_dmid, cache_abs1)
        ns_dx, ns_dw = [K * co2, K * co], [K * co2, _max_pairs(rb)]
        model = CHAIN
        bound_dx, bound_dw = chain_bound(env_dx, ns_dx, f32), chain_bound(env_dw, ns_dw, f32)
    else:
        dx, dw, _ = sparse_conv_backward(dout, cache)
        _, _, env_dx, env_dw = _envelope(x, w, rb, dout)
        model = DOT
        bound_dx, bound_dw = dot_bound(env_dx, K * co, f32), dot_bound(env_dw, _max_pairs(rb), f32)
    xcheck.within("dx", dx, st.features.grad.numpy(), pair_bound(bound_dx), model)
    xcheck.within("dW", dw, layer.weight.grad.numpy(), pair_bound(bound_dw), model)
    print(f"{name} {ci}->{co}: " + ", ".join(f"{r['check']} {r['max_err']:.1e} ({r['ratio']:.1e} of bound)"
                                             for r in xcheck.rows if r["kind"] == "bound"))


@pytest.mark.parametrize("channels", [(5, 6), (16, 16)], ids=["fused", "blas"])
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_matches_spconv(spc, xcheck, case, channels):
    # (5, 6) channels take ops.sparse_conv's fused loop, (16, 16) its BLAS path
    torch, spconv_pt = spc
    name, D, shape = case[:3]
    rng = np.random.default_rng(len(name) * 7 + D)
    _check_against_spconv(xcheck, torch, spconv_pt, case, channels, _sites(rng, shape, 60), rng)


SAME_COORDS = ("subm3d", "conv3d_s2_p1", "inverse3d", "subm2d", "inverse2d")


@pytest.mark.parametrize("case", [c for c in CASES if c[0] in SAME_COORDS], ids=lambda c: c[0])
def test_batch_of_two_with_the_same_coordinates(spc, xcheck, case):
    """Both batches hold the same coordinates (different features): sites, order and values as spconv."""
    torch, spconv_pt = spc
    name, D, shape = case[:3]
    rng = np.random.default_rng(len(name) + 40)
    one = _sites(rng, shape, 30, batch_size=1)
    idx = np.concatenate([one, one + np.array([1] + [0] * D, np.int32)])
    _check_against_spconv(xcheck, torch, spconv_pt, case, (5, 6), idx, rng)


def test_inverse_restores_strided_input_sites(spc, xcheck):
    """A strided conv with a key, then an inverse with that key: spconv restores the input order."""
    torch, spconv_pt = spc
    rng = np.random.default_rng(5)
    shape = (7, 9, 8)
    idx = _sites(rng, shape, 40)
    rb = build_rulebook(idx, shape, 2, 3, subm=False, stride=2, padding=(0, 1, 1))
    st = spconv_pt.SparseConvTensor(torch.zeros((40, 1)), torch.tensor(idx), list(shape), 2)
    y = _layer(spconv_pt, 3, False, False, 1, 1, 3, 2, (0, 1, 1), "a")(st)
    z = _layer(spconv_pt, 3, False, True, 1, 1, 3, 2, (0, 1, 1), "a")(y)
    xcheck.exact("inverse out_indices", inverse_rulebook(rb).out_indices, z.indices.numpy(), "exact: integer sites")
    xcheck.exact("out_indices", rb.out_indices, y.indices.numpy(), "exact: integer sites")
