"""ops.voxel_query: the voxel query (fast sorted-row kernel vs its dense-loop naive twin, worked examples,
the scan order and padding rules, edge cases) and the grouped ReLU max-pool (fused kernel vs the generic
ops, the tie rule, float64 gradient check)."""

import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.ops.voxel_query import (_grouped_relu_max_pool_naive, _voxel_query_naive, grouped_relu_max_pool,
                                        grouped_relu_max_pool_backward, voxel_query)
from cmfiou_ref.testing.gradcheck import gradcheck
from cmfiou_ref.testing.kinks import max_gaps, relu_margins
from cmfiou_ref.testing.threads import assert_bit_identical_across_threads

# ---------------------------------------------------------------------------------------------------
# voxel query

LINE_SITES = np.array([[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 3]])
LINE_XYZ = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [3.5, 0.5, 0.5]])


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_worked_example(dtype):
    # the module docstring's example: sites x = 0, 1, 3 on a (1, 1, 4) grid, query (1.2, .5, .5) in cell x = 1
    q, qx = np.array([[0, 0, 0, 1]]), np.array([[1.2, 0.5, 0.5]], dtype)
    xyz = LINE_XYZ.astype(dtype)
    idx, empty = voxel_query(LINE_SITES, xyz, (1, 1, 4), 1, q, qx, (0, 0, 1), 1.0, 3)
    np.testing.assert_array_equal(idx, [[0, 1, 0]])  # x = 0 (d2 .49), x = 1 (d2 .09), padded with the first
    np.testing.assert_array_equal(empty, [False])
    idx, empty = voxel_query(LINE_SITES, xyz, (1, 1, 4), 1, q, qx, (0, 0, 2), 2.5, 3)
    np.testing.assert_array_equal(idx, [[0, 1, 2]])  # x = -1 outside, x = 2 no voxel, x = 3 d2 5.29 <= 6.25
    idx, empty = voxel_query(LINE_SITES, xyz, (1, 1, 4), 1, q, qx, (0, 0, 1), 0.2, 3)
    np.testing.assert_array_equal(idx, [[0, 0, 0]])
    np.testing.assert_array_equal(empty, [True])
    assert idx.dtype == np.int64 and empty.dtype == np.bool_


def test_query_range_is_z_y_x_and_scan_order_is_dz_dy_dx():
    # a 3 x 3 x 3 block of sites (rows in a scrambled order), the query at its centre cell (1, 1, 1):
    # the hits come in cell order z slowest, then y, then x, whatever the row order of the tensor
    rng = np.random.default_rng(3)
    cells = np.array([(z, y, x) for z in range(3) for y in range(3) for x in range(3)])
    perm = rng.permutation(27)
    sites = np.concatenate([np.zeros((27, 1), int), cells[perm]], axis=1)
    xyz = (cells[perm][:, ::-1] + 0.5).astype(np.float64)  # centres x, y, z
    q, qx = np.array([[0, 1, 1, 1]]), np.array([[1.5, 1.5, 1.5]])
    idx, _ = voxel_query(sites, xyz, (3, 3, 3), 1, q, qx, (1, 1, 1), 10.0, 27)
    got_cells = sites[idx[0], 1:]
    np.testing.assert_array_equal(got_cells, cells)  # exactly the (z, y, x) lexicographic order
    # query_range (rz, ry, rx) = (1, 0, 0): only the z-neighbours (z = 0, 1, 2 at y = x = 1)
    idx, _ = voxel_query(sites, xyz, (3, 3, 3), 1, q, qx, (1, 0, 0), 10.0, 3)
    np.testing.assert_array_equal(sites[idx[0], 1:], [[0, 1, 1], [1, 1, 1], [2, 1, 1]])
    # (0, 0, 1): only the x-neighbours
    idx, _ = voxel_query(sites, xyz, (3, 3, 3), 1, q, qx, (0, 0, 1), 10.0, 3)
    np.testing.assert_array_equal(sites[idx[0], 1:], [[1, 1, 0], [1, 1, 1], [1, 1, 2]])
    # (0, 1, 0): only the y-neighbours
    idx, _ = voxel_query(sites, xyz, (3, 3, 3), 1, q, qx, (0, 1, 0), 10.0, 3)
    np.testing.assert_array_equal(sites[idx[0], 1:], [[1, 0, 1], [1, 1, 1], [1, 2, 1]])
    # nsample 4 of the 27: the first four in scan order
    idx, _ = voxel_query(sites, xyz, (3, 3, 3), 1, q, qx, (1, 1, 1), 10.0, 4)
    np.testing.assert_array_equal(sites[idx[0], 1:], cells[:4])


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_radius_is_inclusive(dtype):
    # a centre at distance exactly 1 (exact in binary) is accepted at radius 1, not below
    sites = np.array([[0, 0, 0, 0], [0, 0, 0, 1]])
    xyz = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]], dtype)
    q, qx = np.array([[0, 0, 0, 1]]), np.array([[2.5, 0.5, 0.5]], dtype)
    idx, empty = voxel_query(sites, xyz, (1, 1, 2), 1, q, qx, (0, 0, 1), 1.0, 2)
    np.testing.assert_array_equal(idx, [[1, 1]])
    idx, empty = voxel_query(sites, xyz, (1, 1, 2), 1, q, qx, (0, 0, 1), 0.999, 2)
    np.testing.assert_array_equal(empty, [True])


def _random_scene(rng, B, shape, n_sites, n_queries, dtype, jitter=0.3):
    Z, Y, X = shape
    flat = rng.choice(B * Z * Y * X, size=n_sites, replace=False)
    b, rest = np.divmod(flat, Z * Y * X)
    z, rest = np.divmod(rest, Y * X)
    y, x = np.divmod(rest, X)
    sites = np.stack([b, z, y, x], axis=1)[rng.permutation(n_sites)]
    # centres of a 0.2 m grid, moved a little (voxel_xyz is an input: any coordinates work)
    xyz = ((sites[:, [3, 2, 1]] + 0.5) * 0.2 + rng.uniform(-jitter, jitter, (n_sites, 3)) * 0.2).astype(dtype)
    qxyz = rng.uniform(-0.3, np.array([X, Y, Z]) * 0.2 + 0.3, size=(n_queries, 3)).astype(dtype)
    qxyz[-1] = -10.0  # far outside the grid: always an empty ball
    qcells = np.floor(qxyz / dtype(0.2)).astype(np.int64)
    qc = np.concatenate([rng.integers(0, B, (n_queries, 1)), qcells[:, ::-1]], axis=1)
    return sites, xyz, qc, qxyz


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("query_range,radius,nsample", [((1, 1, 1), 0.3, 4), ((2, 1, 3), 0.5, 16),
                                                        ((0, 2, 1), 0.45, 1), ((3, 3, 3), 10.0, 40)])
def test_matches_naive_twin(dtype, query_range, radius, nsample):
    rng = np.random.default_rng(sum(query_range) + nsample)
    shape = (5, 7, 9)
    sites, xyz, qc, qxyz = _random_scene(rng, 3, shape, 250, 120, dtype)
    args = (sites, xyz, shape, 3, qc, qxyz, query_range, radius, nsample)
    idx, empty = voxel_query(*args)
    nidx, nempty = _voxel_query_naive(*args)
    np.testing.assert_array_equal(idx, nidx)
    np.testing.assert_array_equal(empty, nempty)
    assert empty.any() and not empty.all()  # both kinds of balls are exercised
    # every kept voxel lies in the query's batch
    live = ~empty
    assert (sites[idx[live], 0] == qc[live, :1]).all()


def test_padding_with_the_first_hit_and_empty_rows():
    rng = np.random.default_rng(7)
    shape = (4, 6, 6)
    sites, xyz, qc, qxyz = _random_scene(rng, 2, shape, 60, 80, np.float64)
    idx, empty = voxel_query(sites, xyz, shape, 2, qc, qxyz, (1, 1, 1), 0.35, 12)
    for m in range(idx.shape[0]):
        row = idx[m]
        if empty[m]:
            np.testing.assert_array_equal(row, 0)
            continue
        n_hits = len(set(row.tolist()))
        # the first n_hits slots are distinct voxels; the rest repeat the first hit
        assert len(set(row[:n_hits].tolist())) == n_hits
        np.testing.assert_array_equal(row[n_hits:], row[0])
    assert any(len(set(r.tolist())) < 12 for r, e in zip(idx, empty) if not e)  # padding happens


def test_batches_never_mix():
    # the same cells in batch 0 and batch 1 (rows 0-2 and 3-4): each query sees its own batch's rows only
    cells = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0]])
    sites = np.concatenate([np.concatenate([np.zeros((3, 1), int), cells], 1),
                            np.concatenate([np.ones((2, 1), int), cells[:2]], 1)])
    xyz = (sites[:, [3, 2, 1]] + 0.5).astype(np.float64)
    q = np.array([[0, 0, 0, 0], [1, 0, 0, 0]])
    qx = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    idx, empty = voxel_query(sites, xyz, (1, 2, 2), 2, q, qx, (1, 1, 1), 2.0, 3)
    # scan order y then x: (y, x) = (0, 0), (0, 1), (1, 0)
    np.testing.assert_array_equal(idx, [[0, 1, 2], [3, 4, 3]])
    np.testing.assert_array_equal(empty, [False, False])


def test_query_cells_outside_the_grid():
    # a query one cell left of the grid still sees x = 0; a query far outside sees nothing
    q = np.array([[0, 0, 0, -1], [0, 0, 0, -100], [0, 5, 0, 1]])
    qx = np.array([[-0.5, 0.5, 0.5], [-99.5, 0.5, 0.5], [1.5, 0.5, 5.5]])
    idx, empty = voxel_query(LINE_SITES, LINE_XYZ, (1, 1, 4), 1, q, qx, (0, 0, 1), 1.5, 2)
    np.testing.assert_array_equal(idx[0], [0, 0])
    np.testing.assert_array_equal(empty, [False, True, True])


def test_zero_sizes():
    idx, empty = voxel_query(np.zeros((0, 4), int), np.zeros((0, 3)), (2, 2, 2), 1, np.zeros((3, 4), int),
                             np.zeros((3, 3)), (1, 1, 1), 1.0, 5)
    assert idx.shape == (3, 5) and empty.all() and not idx.any()
    idx, empty = voxel_query(LINE_SITES, LINE_XYZ, (1, 1, 4), 1, np.zeros((0, 4), int), np.zeros((0, 3)),
                             (1, 1, 1), 1.0, 5)
    assert idx.shape == (0, 5) and empty.shape == (0,)


def test_bad_inputs_are_named():
    q, qx = np.array([[0, 0, 0, 1]]), np.array([[1.2, 0.5, 0.5]])
    good = dict(voxel_indices=LINE_SITES, voxel_xyz=LINE_XYZ, spatial_shape=(1, 1, 4), batch_size=1,
                query_coords=q, query_xyz=qx, query_range=(0, 0, 1), radius=1.0, nsample=3)
    cases = {"voxel_indices": dict(voxel_indices=np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 3]])),
             "voxel_indices ": dict(voxel_indices=np.array([[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 4]])),
             "voxel_xyz": dict(voxel_xyz=LINE_XYZ.astype(np.float32)),
             "query_coords": dict(query_coords=np.array([[1, 0, 0, 1]])),
             "query_range": dict(query_range=(1, 1)),
             "radius": dict(radius=-1.0),
             "nsample": dict(nsample=0),
             "spatial_shape": dict(spatial_shape=(1, 4))}
    for name, change in cases.items():
        with pytest.raises(InputError, match=name.strip().split(" ")[0]):
            voxel_query(**{**good, **change})


def test_same_result_at_one_and_two_threads():
    rng = np.random.default_rng(11)
    shape = (6, 12, 12)
    sites, xyz, qc, qxyz = _random_scene(rng, 2, shape, 400, 3000, np.float32)
    assert_bit_identical_across_threads(lambda: voxel_query(sites, xyz, shape, 2, qc, qxyz, (2, 2, 2), 0.45, 8))


# ---------------------------------------------------------------------------------------------------
# grouped ReLU max-pool


def _pool_inputs(rng, V=7, M=5, S=4, C=3, dtype=np.float64, pad_pos=True):
    features = rng.uniform(-1, 1, (V, C)).astype(dtype)
    idx = rng.integers(0, V, (M, S))
    idx[:, -1] = idx[:, 0]  # a padding slot (repeats the first hit)
    empty = np.zeros(M, bool)
    empty[1] = True
    idx[1] = 0
    pos = rng.uniform(-1, 1, (M, S, C)).astype(dtype)
    if pad_pos:
        pos[:, -1] = pos[:, 0]  # upstream's padding slot has the same relative xyz, hence the same pos
    return features, idx, empty, pos


def test_pool_worked_example():
    features = np.array([[1.0, -2.0], [0.5, 3.0]])
    idx = np.array([[0, 1, 0], [0, 0, 0]])
    empty = np.array([False, True])
    pos = np.array([[[0.0, 1.0], [1.0, -4.0], [0.0, 1.0]],
                    [[-1.0, 0.25], [-2.0, 0.5], [-1.0, 0.25]]])
    out, cache = grouped_relu_max_pool(features, idx, empty, pos)
    # row 0: s0 relu(1 + 0, -2 + 1) = (1, 0); s1 relu(1.5, -1) = (1.5, 0); s2 = s0 -> max (1.5, 0)
    # row 1 (empty): relu(pos) -> max (0, 0.5)
    np.testing.assert_array_equal(out, [[1.5, 0.0], [0.0, 0.5]])
    df, dpos = grouped_relu_max_pool_backward(np.array([[1.0, 10.0], [100.0, 1000.0]]), cache)
    np.testing.assert_array_equal(df, [[0, 0], [1.0, 0]])  # only voxel 1 channel 0 (channel 1's max is 0)
    want = np.zeros((2, 3, 2))
    want[0, 1, 0] = 1.0
    want[1, 1, 1] = 1000.0  # the empty ball's gradient reaches pos only
    np.testing.assert_array_equal(dpos, want)


def test_pool_ties_go_to_the_lowest_sample():
    # two different voxels with equal features and equal pos: the max ties, s = 0 takes the gradient
    features = np.array([[0.5], [0.5], [0.1]])
    idx = np.array([[1, 0, 2]])
    pos = np.array([[[0.25], [0.25], [0.0]]])
    out, cache = grouped_relu_max_pool(features, idx, np.array([False]), pos)
    assert cache.arg[0, 0] == 0 and out[0, 0] == 0.75
    df, dpos = grouped_relu_max_pool_backward(np.array([[2.0]]), cache)
    np.testing.assert_array_equal(df, [[0.0], [2.0], [0.0]])  # voxel 1, the sample s = 0
    np.testing.assert_array_equal(dpos[0, :, 0], [2.0, 0.0, 0.0])


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_pool_matches_generic_ops(dtype):
    rng = np.random.default_rng(5)
    features, idx, empty, pos = _pool_inputs(rng, V=40, M=30, S=6, C=5, dtype=dtype)
    out, cache = grouped_relu_max_pool(features, idx, empty, pos)
    nout, nback = _grouped_relu_max_pool_naive(features, idx, empty, pos)
    np.testing.assert_array_equal(out, nout)
    dout = rng.uniform(-1, 1, out.shape).astype(dtype)
    df, dpos = grouped_relu_max_pool_backward(dout, cache)
    ndf, ndpos = nback(dout)
    np.testing.assert_array_equal(df, ndf)  # same adds in the same (m, c) order
    np.testing.assert_array_equal(dpos, ndpos)
    assert out.dtype == dtype and df.dtype == dtype and dpos.dtype == dtype


def _pool_kinks(inputs):
    f, pos, idx, empty = inputs["features"], inputs["pos"], inputs["idx"], inputs["empty"]
    pre = np.where(empty[:, None, None], 0.0, f[idx]) + pos
    h = np.maximum(pre, 0.0)
    # every slot is its own function of the inputs here (pos is an input per slot, even for a padding
    # slot), except the entries switched off, which are all the constant 0: no tie among those
    keys = np.broadcast_to(np.arange(h.shape[1])[None, :, None], h.shape)
    keys = np.where(h == 0, -1, keys)
    return {"relu": relu_margins(pre), "max": max_gaps(h, 1, keys)}


def test_pool_gradcheck_float64():
    rng = np.random.default_rng(2)
    features, idx, empty, pos = _pool_inputs(rng, V=6, M=5, S=4, C=3, pad_pos=False)
    inputs = {"features": features, "pos": pos, "idx": idx, "empty": empty}

    def forward(inp):
        return {"out": grouped_relu_max_pool(inp["features"], inp["idx"], inp["empty"], inp["pos"])[0]}

    def backward(inp, d):
        _, cache = grouped_relu_max_pool(inp["features"], inp["idx"], inp["empty"], inp["pos"])
        df, dpos = grouped_relu_max_pool_backward(d["out"], cache)
        return {"features": df, "pos": dpos}

    err = gradcheck(forward, backward, inputs, ["features", "pos"], mode="full", kinks=_pool_kinks)
    assert err < 1e-8


def test_pool_backward_is_linear_and_zero_size_works():
    rng = np.random.default_rng(8)
    features, idx, empty, pos = _pool_inputs(rng)
    out, cache = grouped_relu_max_pool(features, idx, empty, pos)
    d1, d2 = rng.uniform(-1, 1, out.shape), rng.uniform(-1, 1, out.shape)
    a = grouped_relu_max_pool_backward(d1, cache)
    b = grouped_relu_max_pool_backward(d2, cache)
    c = grouped_relu_max_pool_backward(2 * d1 + d2, cache)
    for x, y, z in zip(a, b, c):
        np.testing.assert_allclose(z, 2 * x + y, atol=1e-15)
    out, cache = grouped_relu_max_pool(np.zeros((0, 3)), np.zeros((2, 4), int), np.ones(2, bool), pos[:2, :, :])
    np.testing.assert_array_equal(out, np.maximum(pos[:2], 0).max(1))
    df, dpos = grouped_relu_max_pool_backward(np.ones((2, 3)), cache)
    assert df.shape == (0, 3) and dpos.shape == (2, 4, 3)
    out, cache = grouped_relu_max_pool(features, np.zeros((0, 4), int), np.zeros(0, bool), np.zeros((0, 4, 3)))
    assert out.shape == (0, 3)
    with pytest.raises(InputError, match="idx"):
        grouped_relu_max_pool(features, np.full((5, 4), 7), np.zeros(5, bool), pos)
    with pytest.raises(InputError, match="pos"):
        grouped_relu_max_pool(features, idx, empty, pos.astype(np.float32))
