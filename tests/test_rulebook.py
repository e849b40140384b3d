import numpy as np
import pytest

from cmfiou_ref.ops.rulebook import build_rulebook, check_sites, conv_output_shape, inverse_rulebook


def _sites(rng, shape, n, batch_size=2):
    flat = rng.choice(batch_size * int(np.prod(shape)), size=n, replace=False)
    return np.stack(np.unravel_index(flat, (batch_size,) + tuple(shape)), axis=1).astype(np.int32)


def _pairs(rb, t):
    a, b = rb.offset_start[t], rb.offset_start[t + 1]
    return list(zip(rb.pair_in[a:b].tolist(), rb.pair_out[a:b].tolist()))


# (spatial shape, subm, kernel, stride, padding, dilation): upstream's kinds and a few odd ones
GEOMETRIES = [
    ((5, 6, 7), True, 3, 1, 0, 1),
    ((5, 6, 7), True, (3, 1, 3), 1, 0, (2, 1, 1)),
    ((5, 6, 7), False, 3, 2, 1, 1),
    ((5, 6, 7), False, 3, 2, (0, 1, 1), 1),
    ((7, 4, 4), False, (3, 1, 1), (2, 1, 1), 0, 1),
    ((5, 6, 7), False, 2, 1, 0, 2),
    ((6, 7), True, 3, 1, 0, 1),
    ((6, 7), False, 3, 2, 1, 1),
    ((6, 7), False, (3, 2), (1, 3), (1, 0), (1, 2)),
]


def test_worked_example_2d():
    # Grid 3 x 4 (y, x), batch 1, sites A=(0,0), B=(0,1), C=(2,3).
    idx = np.array([[0, 0, 0], [0, 0, 1], [0, 2, 3]], np.int32)
    rb = build_rulebook(idx, (3, 4), 1, 3, subm=True)
    # subm: i = o - 1 + t. Offset t=(1,0) (index 3) has i = o + (0,-1): B -> A is pair (in 0, out 1)
    assert _pairs(rb, 3) == [(0, 1)]
    assert _pairs(rb, 5) == [(1, 0)]  # t=(1,2): i = o + (0, 1): pair (in B, out A)
    assert _pairs(rb, 4) == [(0, 0), (1, 1), (2, 2)]  # centre
    assert rb.n_pairs == 5 and np.array_equal(rb.out_indices, idx)
    # strided k3 s2 p1: output grid (2, 2); o * 2 = i + 1 - t
    rb = build_rulebook(idx, (3, 4), 1, 3, subm=False, stride=2, padding=1)
    assert rb.out_shape == (2, 2)
    # per axis o * 2 = i + 1 - t must be 0 or 2:
    #   A (0,0): t = (1,1) -> o (0,0).  B (0,1): t = (1,0) -> o (0,1) and t = (1,2) -> o (0,0).
    #   C (2,3): t = (1,2) -> o (1,1).
    # Numbered first-seen with the offset outer and the input row inner:
    #   t=3: B -> (0,1) [0];  t=4: A -> (0,0) [1];  t=5: B -> (0,0) [1], C -> (1,1) [2].
    np.testing.assert_array_equal(rb.out_indices, [[0, 0, 1], [0, 0, 0], [0, 1, 1]])
    assert _pairs(rb, 3) == [(1, 0)]
    assert _pairs(rb, 4) == [(0, 1)]
    assert _pairs(rb, 5) == [(1, 1), (2, 2)]
    assert rb.n_pairs == 4


@pytest.mark.parametrize("geom", GEOMETRIES)
def test_fast_equals_naive_exactly(geom):
    shape, subm, k, s, p, d = geom
    rng = np.random.default_rng(len(shape) * 10 + (3 if subm else 5))
    idx = _sites(rng, shape, 40)
    fast = build_rulebook(idx, shape, 2, k, subm=subm, stride=s, padding=p, dilation=d)
    naive = build_rulebook(idx, shape, 2, k, subm=subm, stride=s, padding=p, dilation=d, naive=True)
    for name, a, b in zip(fast._fields, fast, naive):
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            assert a == b, name
    # the disjoint-rows property the scatter kernels rely on, per offset
    for t in range(fast.n_offsets):
        pr = _pairs(fast, t)
        assert len({i for i, _ in pr}) == len(pr) and len({o for _, o in pr}) == len(pr)
        assert [i for i, _ in pr] == sorted(i for i, _ in pr)
    # every output site is reached, output sites unique, inside the output grid
    assert set(fast.pair_out.tolist()) == set(range(fast.out_indices.shape[0]))
    assert len({tuple(r) for r in fast.out_indices.tolist()}) == fast.out_indices.shape[0]
    assert (fast.out_indices[:, 1:] < np.array(fast.out_shape)).all() and (fast.out_indices >= 0).all()
    # the pair relation i = o * s - p + t * d holds
    ksz = np.array(fast.kernel_size)
    for t in range(fast.n_offsets):
        off = np.array(np.unravel_index(t, ksz))
        for i, o in _pairs(fast, t):
            oi, ii = fast.out_indices[o], idx[i]
            assert oi[0] == ii[0]
            np.testing.assert_array_equal(ii[1:], oi[1:] * np.array(fast.stride) - np.array(fast.padding)
                                          + off * np.array(fast.dilation))


def test_conv_sites_are_the_dense_nonzero_pattern():
    rng = np.random.default_rng(4)
    shape = (5, 6, 7)
    idx = _sites(rng, shape, 25)
    rb = build_rulebook(idx, shape, 2, 3, subm=False, stride=2, padding=1)
    expect = set()
    for b, z, y, x in idx.tolist():
        for t in np.ndindex(3, 3, 3):
            q = np.array([z, y, x]) + 1 - np.array(t)
            if (q % 2 == 0).all() and (q >= 0).all() and (q // 2 < np.array(rb.out_shape)).all():
                expect.add((b,) + tuple((q // 2).tolist()))
    assert {tuple(r) for r in rb.out_indices.tolist()} == expect


@pytest.mark.parametrize("geom", [g for g in GEOMETRIES if not g[1]])
def test_inverse_rulebook(geom):
    shape, _, k, s, p, d = geom
    rng = np.random.default_rng(9)
    idx = _sites(rng, shape, 30)
    rb = build_rulebook(idx, shape, 2, k, subm=False, stride=s, padding=p, dilation=d)
    inv = inverse_rulebook(rb)
    assert inv.kind == "inverse" and inv.out_shape == shape and inv.in_shape == rb.out_shape
    np.testing.assert_array_equal(inv.out_indices, idx)
    np.testing.assert_array_equal(inv.in_indices, rb.out_indices)
    for t in range(rb.n_offsets):
        fwd, bwd = _pairs(rb, t), _pairs(inv, t)
        assert sorted(bwd) == sorted((o, i) for i, o in fwd)
        assert [i for i, _ in bwd] == sorted(i for i, _ in bwd)
    with pytest.raises(ValueError, match="rulebook"):
        inverse_rulebook(inv)


def test_empty_one_site_and_border():
    empty = np.zeros((0, 4), np.int32)
    rb = build_rulebook(empty, (4, 4, 4), 1, 3, subm=False, stride=2, padding=1)
    assert rb.n_pairs == 0 and rb.out_indices.shape == (0, 4) and rb.out_shape == (2, 2, 2)
    assert build_rulebook(empty, (4, 4, 4), 1, 3, subm=True).n_pairs == 0
    assert inverse_rulebook(rb).out_indices.shape == (0, 4)
    one = np.array([[0, 1, 2, 3]], np.int32)
    rb = build_rulebook(one, (4, 4, 4), 1, 3, subm=True)
    assert rb.n_pairs == 1 and _pairs(rb, 13) == [(0, 0)]
    # corner sites with padding 0, k3 s1 (o = i - t in [0, 2)): (0,0,0) only through t = (0,0,0),
    # (3,3,3) only through t = (2,2,2) (index 26)
    corner = np.array([[0, 0, 0, 0], [0, 3, 3, 3]], np.int32)
    rb = build_rulebook(corner, (4, 4, 4), 1, 3, subm=False, stride=1, padding=0)
    assert rb.out_shape == (2, 2, 2)
    np.testing.assert_array_equal(rb.out_indices, [[0, 0, 0, 0], [0, 1, 1, 1]])
    assert _pairs(rb, 0) == [(0, 0)] and _pairs(rb, 26) == [(1, 1)] and rb.n_pairs == 2
    # subm on the border: neighbours outside the grid are just absent
    rb = build_rulebook(corner, (4, 4, 4), 1, 3, subm=True)
    assert rb.n_pairs == 2
    # consecutive linear keys across a row / plane / batch edge are not neighbours (no wrap-around)
    wrap = np.array([[0, 0, 0, 3], [0, 0, 1, 0], [0, 1, 3, 3], [0, 2, 0, 0], [0, 3, 3, 3], [1, 0, 0, 0]], np.int32)
    rb = build_rulebook(wrap, (4, 4, 4), 2, 3, subm=True)
    assert rb.n_pairs == 6  # the centres only
    np.testing.assert_array_equal(rb.pair_in, np.arange(6))


def test_batches_do_not_mix():
    idx = np.array([[0, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 2]], np.int32)
    rb = build_rulebook(idx, (3, 3, 3), 2, 3, subm=True)
    assert rb.n_pairs == 3 + 2  # centres, plus the x-neighbours in batch 1 only
    rb = build_rulebook(idx, (3, 3, 3), 2, 3, subm=False, stride=2, padding=1)
    for t in range(rb.n_offsets):
        for i, o in _pairs(rb, t):
            assert rb.out_indices[o, 0] == idx[i, 0]
    assert set(rb.out_indices[:, 0].tolist()) == {0, 1}


def test_huge_grid_uses_no_dense_volume():
    # KITTI's 81 x 1600 x 1408 grid (x4 views in x): the hash table is sized by V, not by the grid
    idx = np.array([[0, 0, 0, 0], [0, 80, 1599, 5631], [1, 80, 1599, 5631], [1, 80, 1599, 5630]], np.int32)
    rb = build_rulebook(idx, (81, 1600, 5632), 2, 3, subm=True)
    assert rb.n_pairs == 4 + 2
    rb = build_rulebook(idx, (81, 1600, 5632), 2, 3, subm=False, stride=2, padding=1)
    assert rb.out_shape == (41, 800, 2816)


def test_bad_input():
    idx = np.array([[0, 1, 1, 1], [0, 1, 1, 1]], np.int32)
    with pytest.raises(ValueError, match="indices: duplicate site"):
        build_rulebook(idx, (3, 3, 3), 1, 3, subm=True)
    with pytest.raises(ValueError, match="indices"):
        check_sites(np.array([[0, 3, 0, 0]]), (3, 3, 3), 1)
    with pytest.raises(ValueError, match="indices"):
        check_sites(np.array([[1, 0, 0, 0]]), (3, 3, 3), 1)
    with pytest.raises(ValueError, match="indices"):
        check_sites(np.array([[0, -1, 0, 0]]), (3, 3, 3), 1)
    with pytest.raises(ValueError, match="indices"):
        check_sites(np.array([[0, 0, 0]]), (3, 3, 3), 1)
    with pytest.raises(ValueError, match="indices"):
        check_sites(np.array([[0.0, 0, 0, 0]]), (3, 3, 3), 1)
    with pytest.raises(ValueError, match="spatial_shape"):
        check_sites(np.zeros((0, 2), np.int32), (3,), 1)
    for bad in (3, "abc", ((3, 3), (3, 3)), ("a", 3, 3)):
        with pytest.raises(ValueError, match="spatial_shape"):
            build_rulebook(np.zeros((1, 4), np.int32), bad, 1, 3, subm=True)
    # sites are stored as int32: a grid axis beyond int32 would wrap silently, so it is rejected
    with pytest.raises(ValueError, match="spatial_shape: expected sizes <= 2147483647"):
        check_sites(np.array([[0, 0, 0, 2 ** 32 + 1]], np.int64), (3, 3, 2 ** 33), 1)
    with pytest.raises(ValueError, match="batch_size"):
        check_sites(np.zeros((0, 4), np.int64), (3, 3, 3), 2 ** 31)
    # bounds are checked in the caller's dtype: a uint64 above 2**63 is reported, not wrapped negative
    with pytest.raises(ValueError, match=r"indices: column 1 .* got values in \[9223372036854775808"):
        check_sites(np.array([[0, 2 ** 63, 0, 0]], np.uint64), (3, 3, 3), 1)
    with pytest.raises(ValueError, match="kernel_size"):
        build_rulebook(np.zeros((1, 4), np.int32), (3, 3, 3), 1, 2, subm=True)
    with pytest.raises(ValueError, match="stride"):
        build_rulebook(np.zeros((1, 4), np.int32), (3, 3, 3), 1, 3, subm=True, stride=2)
    with pytest.raises(ValueError, match="kernel_size"):
        build_rulebook(np.zeros((1, 4), np.int32), (3, 3, 3), 1, 5, subm=False)
    with pytest.raises(ValueError, match="stride"):
        build_rulebook(np.zeros((1, 4), np.int32), (3, 3, 3), 1, 3, subm=False, stride=0)
    with pytest.raises(ValueError, match="padding"):
        build_rulebook(np.zeros((1, 4), np.int32), (3, 3, 3), 1, 3, subm=False, padding=(1, 1))
    assert conv_output_shape((41, 1600), (3, 3), (2, 2), (0, 1), (1, 1)) == (20, 800)


def test_identical_for_1_and_2_numba_threads():
    import numba

    rng = np.random.default_rng(12)
    idx = _sites(rng, (9, 10, 11), 300)
    got = []
    old = numba.get_num_threads()
    try:
        for nt in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(nt)
            got.append([build_rulebook(idx, (9, 10, 11), 2, 3, subm=subm, stride=s, padding=1)
                        for subm, s in ((True, 1), (False, 2))])
    finally:
        numba.set_num_threads(old)
    for a, b in zip(*got):
        for x, y in zip(a, b):
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
