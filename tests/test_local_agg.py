import numpy as np
import pytest

from cmfiou_ref.ops.local_agg import (TAPS_3X3_RING, TAPS_5X5_DILATE, bev_cells, image_cells, local_aggregate,
                                      local_aggregate_backward, raster_neighbors, taps_dense)
from cmfiou_ref.testing import gradcheck


def _naive_neighbors(cells, taps):
    """A dict raster: the reference the sorted-key lookup is compared with."""
    owner = {}
    for n, (r, c) in enumerate(cells.tolist()):
        owner.setdefault((r, c), n)  # first (= lowest index) writer keeps the cell
    return np.array([[owner.get((r + dr, c + dc), -1) for dr, dc in taps.tolist()] for r, c in cells.tolist()],
                    dtype=np.int64).reshape(len(cells), len(taps))


def _fwd(inp):
    return {"out": local_aggregate(inp["features"], inp["cells"], inp["taps"])[0]}


def _bwd(inp, d):
    return {"features": local_aggregate_backward(d["out"], local_aggregate(inp["features"], inp["cells"], inp["taps"])[1])}


def _random_cells(rng, n, n_rois, h, w):
    roi = rng.integers(0, n_rois, n)
    return np.stack([roi * h + rng.integers(0, h, n), rng.integers(0, w, n)], axis=1)


def test_taps_patterns():
    t3 = taps_dense(3)
    np.testing.assert_array_equal(t3, [[-1, -1], [-1, 0], [-1, 1], [0, -1], [0, 0], [0, 1], [1, -1], [1, 0], [1, 1]])
    assert taps_dense(5).shape == (25, 2) and (taps_dense(5)[12] == 0).all()
    assert taps_dense(7).shape == (49, 2) and np.abs(taps_dense(7)).max() == 3
    # upstream coords_5x5_dilate: centre, then (+-2, 0), (0, +-2), (+-2, +-2) in upstream's order
    np.testing.assert_array_equal(TAPS_5X5_DILATE, [[0, 0], [-2, 0], [-2, 2], [0, 2], [2, 2], [2, 0], [2, -2],
                                                    [0, -2], [-2, -2]])
    assert {tuple(t) for t in TAPS_5X5_DILATE.tolist()} == {tuple(t) for t in (2 * taps_dense(3)).tolist()}
    assert {tuple(t) for t in TAPS_3X3_RING.tolist()} == {tuple(t) for t in t3.tolist()}
    with pytest.raises(ValueError, match="k"):
        taps_dense(4)
    with pytest.raises(ValueError):
        TAPS_5X5_DILATE[0, 0] = 1  # read-only constant


def test_worked_example_3x3():
    # 4 points on a tiny raster: p0 (0, 0), p1 (0, 1), p2 (1, 1) touch; p3 (5, 5) is alone.
    features = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]])
    cells = np.array([[0, 0], [0, 1], [1, 1], [5, 5]])
    out, cache = local_aggregate(features, cells, taps_dense(3))
    # tap t = (drow + 1) * 3 + (dcol + 1); the centre is t = 4
    expected_nbr = np.full((4, 9), -1)
    expected_nbr[0, [4, 5, 8]] = [0, 1, 2]  # p0: itself, right (0, +1) = p1, down-right (+1, +1) = p2
    expected_nbr[1, [3, 4, 7]] = [0, 1, 2]  # p1: left = p0, itself, down = p2
    expected_nbr[2, [0, 1, 4]] = [0, 1, 2]  # p2: up-left = p0, up = p1, itself
    expected_nbr[3, 4] = 3
    np.testing.assert_array_equal(cache.nbr, expected_nbr)
    assert out.shape == (4, 18)
    np.testing.assert_array_equal(out[0], [0, 0, 0, 0, 0, 0, 0, 0, 1, 10, 2, 20, 0, 0, 0, 0, 3, 30])
    np.testing.assert_array_equal(out[3], [0] * 8 + [4, 40] + [0] * 8)
    # every point is read 3 times except p3 (once): dfeatures = count per point for dout = 1
    np.testing.assert_array_equal(local_aggregate_backward(np.ones_like(out), cache),
                                  [[3, 3], [3, 3], [3, 3], [1, 1]])


def test_duplicate_cells_lowest_index_owns():
    features = np.array([[1.0], [2.0], [3.0]])
    cells = np.array([[7, 7], [7, 8], [7, 7]])  # p2 shares p0's cell: p0 (lower index) owns it
    out, cache = local_aggregate(features, cells, np.array([[0, 0], [0, 1], [0, -1]]))
    np.testing.assert_array_equal(cache.nbr, [[0, 1, -1], [1, -1, 0], [0, 1, -1]])
    # p2's centre tap reads the owner p0 (as upstream's raster read does)
    np.testing.assert_array_equal(out, [[1, 2, 0], [2, 0, 1], [1, 2, 0]])
    d = local_aggregate_backward(np.array([[1.0, 10, 100], [1000, 1e4, 1e5], [1e6, 1e7, 1e8]]), cache)
    np.testing.assert_array_equal(d, [[1 + 1e5 + 1e6], [10 + 1000 + 1e7], [0]])  # p2 is never read
    # the rule does not depend on the order the duplicate appears in
    nbr2 = raster_neighbors(cells[[2, 1, 0]], np.array([[0, 0]]))
    np.testing.assert_array_equal(nbr2[:, 0], [0, 1, 0])


def test_rois_do_not_mix_and_raster_is_unbounded():
    # same local cells in two RoI blocks of height 400: no cross-talk; negative / far cells work
    local = np.array([[10, 10], [10, 12], [12, 12]])
    cells = np.concatenate([local, local + [400, 0]])
    nbr = raster_neighbors(cells, TAPS_5X5_DILATE)
    np.testing.assert_array_equal(nbr[3:], np.where(nbr[:3] >= 0, nbr[:3] + 3, -1))
    assert set(nbr[:3].reshape(-1).tolist()) == {-1, 0, 1, 2}
    far = np.array([[-(2 ** 39), 5], [2 ** 39, -5], [-(2 ** 39), 6]])
    np.testing.assert_array_equal(raster_neighbors(far, np.array([[0, 1], [0, -1]])), [[2, -1], [-1, -1], [-1, 0]])
    # no wrap-around: the last column of one row is not a neighbour of the first column of the next
    np.testing.assert_array_equal(raster_neighbors(np.array([[0, 0], [0, 5], [1, 0]]), np.array([[0, 6], [-1, 5]])),
                                  [[-1, -1], [-1, -1], [-1, 1]])


@pytest.mark.parametrize("taps", [taps_dense(3), taps_dense(5), taps_dense(7), TAPS_5X5_DILATE])
def test_matches_naive_dict_raster(taps):
    rng = np.random.default_rng(0)
    cells = _random_cells(rng, 300, 3, 12, 9)  # dense enough for many duplicates and neighbours
    assert len(np.unique(cells, axis=0)) < 300
    np.testing.assert_array_equal(raster_neighbors(cells, taps), _naive_neighbors(cells, taps))


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_gradcheck(mode):
    rng = np.random.default_rng(1)
    cells = _random_cells(rng, 9, 2, 4, 4)
    inp = {"features": rng.standard_normal((9, 2)), "cells": cells, "taps": taps_dense(3)}
    gradcheck(_fwd, _bwd, inp, ["features"], mode=mode)
    inp["taps"] = TAPS_5X5_DILATE
    gradcheck(_fwd, _bwd, inp, ["features"], mode=mode)


def test_backward_linear():
    rng = np.random.default_rng(2)
    out, cache = local_aggregate(rng.standard_normal((20, 3)), _random_cells(rng, 20, 2, 5, 5), taps_dense(3))
    d1, d2 = rng.standard_normal(out.shape), rng.standard_normal(out.shape)
    np.testing.assert_allclose(local_aggregate_backward(2 * d1 + d2, cache),
                               2 * local_aggregate_backward(d1, cache) + local_aggregate_backward(d2, cache),
                               rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_empty_one_point_and_dtype(dtype):
    out, cache = local_aggregate(np.zeros((0, 3), dtype), np.zeros((0, 2), np.int64), taps_dense(3))
    assert out.shape == (0, 27) and out.dtype == dtype
    assert local_aggregate_backward(np.zeros((0, 27), dtype), cache).shape == (0, 3)
    out, cache = local_aggregate(np.ones((2, 3), dtype), np.zeros((2, 2), np.int32), np.zeros((0, 2), np.int64))
    assert out.shape == (2, 0)
    out, _ = local_aggregate(np.ones((2, 0), dtype), np.zeros((2, 2), np.int32), taps_dense(3))
    assert out.shape == (2, 0)
    out, cache = local_aggregate(np.array([[1.5, 2.5]], dtype), np.array([[3, 4]]), TAPS_5X5_DILATE)
    assert out.dtype == dtype
    np.testing.assert_array_equal(out, [[1.5, 2.5] + [0.0] * 16])
    d = local_aggregate_backward(np.arange(18, dtype=dtype)[None], cache)
    assert d.dtype == dtype
    np.testing.assert_array_equal(d, [[0, 1]])


def test_bad_input():
    f = np.zeros((2, 1))
    c = np.zeros((2, 2), np.int64)
    with pytest.raises(ValueError, match="features"):
        local_aggregate(np.array([[np.nan], [0.0]]), c, taps_dense(3))
    with pytest.raises(ValueError, match="features"):
        local_aggregate(np.array([[np.inf], [0.0]]), c, taps_dense(3))
    with pytest.raises(ValueError, match="cells"):
        local_aggregate(f, np.zeros((2, 2)), taps_dense(3))
    with pytest.raises(ValueError, match="cells"):
        local_aggregate(f, np.zeros((3, 2), np.int64), taps_dense(3))
    with pytest.raises(ValueError, match="cells"):
        local_aggregate(f, np.full((2, 2), 2 ** 41), taps_dense(3))
    # checked before the int64 cast: uint64 2**63 would wrap to -2**63, whose np.abs is negative
    with pytest.raises(ValueError, match="cells"):
        local_aggregate(f, np.full((2, 2), 2 ** 63, np.uint64), taps_dense(3))
    with pytest.raises(ValueError, match="cells"):
        local_aggregate(f, np.full((2, 2), np.iinfo(np.int64).min), taps_dense(3))
    with pytest.raises(ValueError, match="taps"):
        local_aggregate(f, c, np.full((1, 2), np.iinfo(np.int64).min))
    with pytest.raises(ValueError, match="taps"):
        local_aggregate(f, c, np.zeros((3, 3), np.int64))
    with pytest.raises(ValueError, match="taps"):
        local_aggregate(f, c, np.zeros((3, 2)))
    _, cache = local_aggregate(f, c, taps_dense(3))
    with pytest.raises(ValueError, match="dout"):
        local_aggregate_backward(np.zeros((2, 9), np.float32), cache)
    with pytest.raises(ValueError, match="dout"):
        local_aggregate_backward(np.zeros((2, 8)), cache)


def test_bev_cells_upstream_rule():
    xy = np.array([[0.0, 0.0], [0.0126, -0.0126], [4.99, -4.99], [-6.0, 6.0], [1.0, 4.99]])
    roi = np.array([0, 0, 1, 1, 2])
    cells = bev_cells(xy, roi, 3)
    # col = x * 40 + 200, row = y * 40 + 200 + 400 r, clamp col to [3, 396], row to [3, 3 * 400 - 4], truncate
    # (the row clamp is global: y = 6 m in RoI 1 lands in RoI 2's block, row 840, as upstream's does)
    np.testing.assert_array_equal(cells, [[200, 200], [199, 200], [400, 396], [840, 3], [1196, 240]])
    assert cells.dtype == np.int64
    # exactly on the +-5 m raster edges: x = -5 -> col 0 -> clamped to 3; x = +5 -> 400 -> 396;
    # y = +5 -> row 400, which is row 0 of the NEXT RoI's block (no per-block clamp upstream)
    np.testing.assert_array_equal(bev_cells(np.array([[-5.0, 5.0], [5.0, -5.0]]), np.array([0, 0]), 3),
                                  [[400, 3], [3, 396]])
    # float32 follows upstream's float32 order (x * 400) / 10 + 200
    x32 = np.array([[0.0125, 0.0]], np.float32)
    expect = np.trunc((x32[0, 0] * np.float32(400)) / np.float32(10) + np.float32(200))
    assert bev_cells(x32, np.array([0]), 1)[0, 1] == expect
    with pytest.raises(ValueError, match="roi_index"):
        bev_cells(xy, np.array([0, 0, 1, 1, 3]), 3)
    with pytest.raises(ValueError, match="xy"):
        bev_cells(np.array([[np.nan, 0.0]]), np.array([0]), 1)


def test_image_cells_upstream_rule():
    uv = np.array([[100.7, 10.2], [0.0, 0.0], [2000.0, 399.9], [50.0, 5.5]])
    cells = image_cells(uv, np.array([0, 0, 1, 1]), 2)
    # col = clip(u, 3, 1396), row = clip(v + 400 r, 3, 796)
    np.testing.assert_array_equal(cells, [[10, 100], [3, 3], [796, 1396], [405, 50]])
    with pytest.raises(ValueError, match="n_rois"):
        image_cells(uv, np.zeros(4, int), 0)
    with pytest.raises(ValueError, match="uv"):
        image_cells(np.zeros((4, 3)), np.zeros(4, int), 1)
