import numpy as np
import pytest

from cmfiou_ref.ops.ball_query import ball_query, ball_query_stack


def _ball_query_reference(xyz, new_xyz, radius, nsample):
    """Plain numpy twin: strict d^2 < r^2 in the input dtype, first hits in index order, first-hit padding."""
    r = np.array(radius, dtype=xyz.dtype)
    idx = np.zeros((new_xyz.shape[0], nsample), np.int64)
    count = np.zeros(new_xyz.shape[0], np.int64)
    for m, c in enumerate(new_xyz):
        diff = c - xyz
        d2 = (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2]
        hits = np.flatnonzero(d2 < r * r)[:nsample]
        count[m] = hits.size
        if hits.size:
            idx[m] = hits[0]
            idx[m, :hits.size] = hits
    return idx, count


def test_worked_example():
    xyz = np.array([[0, 0, 0], [0.5, 0, 0], [2, 0, 0], [0, 0.9, 0], [0, 0, -0.2]], dtype=np.float64)
    centres = np.array([[0, 0, 0], [2, 0, 0], [10, 0, 0]], dtype=np.float64)
    idx, count = ball_query(xyz, centres, 1.0, 3)
    # centre 0: rows 0, 1, 3, 4 inside -> the first three; centre 1: only row 2 (row 1 is at 1.5)
    # -> padded with it; centre 2: empty -> count 0, row of zeros.
    np.testing.assert_array_equal(idx, [[0, 1, 3], [2, 2, 2], [0, 0, 0]])
    np.testing.assert_array_equal(count, [3, 1, 0])
    assert idx.dtype == np.int64 and count.dtype == np.int64


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_points_on_the_sphere_are_outside(dtype):
    # distances exactly 1 (representable in both dtypes): excluded; just inside: included
    xyz = np.array([[1, 0, 0], [0, -1, 0], [0, 0, 0.75], [0.6, 0.8, 0], [0, 0.5, 0]], dtype=dtype)
    idx, count = ball_query(xyz, np.zeros((1, 3), dtype), 1.0, 5)
    # (0.6, 0.8, 0): 0.36 + 0.64 rounds to exactly 1.0 in float64 and in float32 -> outside
    np.testing.assert_array_equal(count, [2])
    np.testing.assert_array_equal(idx, [[2, 4, 2, 2, 2]])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_numpy_reference(dtype):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-2, 2, size=(300, 3)).astype(dtype)
    centres = rng.uniform(-2.5, 2.5, size=(40, 3)).astype(dtype)
    idx, count = ball_query(xyz, centres, 0.7, 8)
    ridx, rcount = _ball_query_reference(xyz, centres, 0.7, 8)
    np.testing.assert_array_equal(idx, ridx)
    np.testing.assert_array_equal(count, rcount)
    assert count.min() == 0 and count.max() == 8  # both empty and full balls are exercised


def test_empty_and_degenerate():
    idx, count = ball_query(np.zeros((0, 3)), np.zeros((2, 3)), 1.0, 4)
    np.testing.assert_array_equal(count, [0, 0])
    np.testing.assert_array_equal(idx, np.zeros((2, 4)))
    idx, count = ball_query(np.zeros((3, 3), np.float32), np.zeros((0, 3), np.float32), 1.0, 4)
    assert idx.shape == (0, 4) and count.shape == (0,)
    idx, count = ball_query(np.zeros((3, 3)), np.zeros((2, 3)), 1.0, 0)
    assert idx.shape == (2, 0)
    np.testing.assert_array_equal(count, [0, 0])
    idx, count = ball_query(np.zeros((3, 3)), np.zeros((1, 3)), 0.0, 2)  # radius 0: nothing is < 0
    np.testing.assert_array_equal(count, [0])
    idx, count = ball_query(np.ones((1, 3)), np.ones((1, 3)), 0.1, 3)  # one point, duplicates padding
    np.testing.assert_array_equal(idx, [[0, 0, 0]])
    np.testing.assert_array_equal(count, [1])


def test_duplicate_points_are_separate_hits():
    xyz = np.array([[0.1, 0, 0], [0.1, 0, 0], [5, 5, 5]])
    idx, count = ball_query(xyz, np.zeros((1, 3)), 0.5, 3)
    np.testing.assert_array_equal(idx, [[0, 1, 0]])
    np.testing.assert_array_equal(count, [2])


def test_stack_matches_per_batch():
    rng = np.random.default_rng(1)
    pts_cnt = np.array([30, 0, 25])
    new_cnt = np.array([5, 3, 0])
    xyz = rng.uniform(-1, 1, size=(pts_cnt.sum(), 3))
    centres = rng.uniform(-1, 1, size=(new_cnt.sum(), 3))
    idx, count = ball_query_stack(xyz, pts_cnt, centres, new_cnt, 0.6, 6)
    i0, c0 = ball_query(xyz[:30], centres[:5], 0.6, 6)
    np.testing.assert_array_equal(idx[:5], i0)
    np.testing.assert_array_equal(count[:5], c0)
    np.testing.assert_array_equal(count[5:], 0)  # batch 1 has no points
    # batch 2's points are never seen by batch 0's centres
    idx, _ = ball_query_stack(xyz, np.array([30, 25]), centres[:5], np.array([0, 5]), 10.0, 4)
    assert idx.min() >= 30


def test_bad_input():
    z = np.zeros((2, 3))
    with pytest.raises(ValueError, match="xyz"):
        ball_query(np.array([[np.nan, 0, 0]]), z, 1.0, 2)
    with pytest.raises(ValueError, match="new_xyz"):
        ball_query(z, np.array([[np.inf, 0, 0]]), 1.0, 2)
    with pytest.raises(ValueError, match="new_xyz"):
        ball_query(z, z.astype(np.float32), 1.0, 2)
    with pytest.raises(ValueError, match="radius"):
        ball_query(z, z, float("nan"), 2)
    with pytest.raises(ValueError, match="radius"):
        ball_query(z, z, -1.0, 2)
    with pytest.raises(ValueError, match="nsample"):
        ball_query(z, z, 1.0, -1)
    with pytest.raises(ValueError, match="xyz_batch_cnt"):
        ball_query_stack(z, np.array([1]), z, np.array([2]), 1.0, 2)
    with pytest.raises(ValueError, match="new_xyz_batch_cnt"):
        ball_query_stack(z, np.array([2]), z, np.array([1, 1]), 1.0, 2)


def test_same_for_any_thread_count():
    # the kernel is a prange over centres: 1 and 2 numba threads give identical outputs
    import numba

    rng = np.random.default_rng(12)
    xyz = rng.uniform(0, 3, size=(500, 3))
    new_xyz = np.ascontiguousarray(xyz[::7])
    old = numba.get_num_threads()
    try:
        results = []
        for nt in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(nt)
            results.append(ball_query(xyz, new_xyz, 0.4, 6)
                           + ball_query_stack(xyz, np.array([200, 0, 300]), new_xyz, np.array([30, 10, 32]), 0.4, 6))
    finally:
        numba.set_num_threads(old)
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(results[0][3][30:40], 0)  # stack batch 1 has no points: empty balls
