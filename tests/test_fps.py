import numpy as np
import pytest

from cmfiou_ref.ops.fps import _fps_forward_naive, furthest_point_sample, furthest_point_sample_segmented


def _fps_reference(xyz, npoint):
    """Plain numpy FPS, written independently of the kernel (float64 distances of the input values)."""
    d = np.full(xyz.shape[0], np.inf, dtype=xyz.dtype)
    out = [0]
    for _ in range(1, npoint):
        diff = xyz - xyz[out[-1]]
        d = np.minimum(d, (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2])
        out.append(int(np.argmax(d)))  # numpy argmax: first (lowest) index of the maximum
    return np.array(out[:npoint], dtype=np.int64)


def test_worked_example_with_tie():
    # p0 origin; p1 and p2 both at squared distance 4 from p0 (tie -> lowest index 1);
    # then p2 (d 4 vs p3: 1, p4: 2); then p4 (d 2 > p3's 1); then p3.
    xyz = np.array([[0, 0, 0], [2, 0, 0], [-2, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=np.float64)
    np.testing.assert_array_equal(furthest_point_sample(xyz, 5), [0, 1, 2, 4, 3])
    np.testing.assert_array_equal(furthest_point_sample(xyz, 3), [0, 1, 2])


def test_duplicates_exhaust_to_index_zero():
    # rows 2 and 4 coincide: after p0, p2 (tie with p4 at d 9 -> lowest), p3, p1 every running distance
    # is 0 and the all-zero argmax picks index 0 again.
    xyz = np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0], [0, 2, 0], [3, 0, 0]], dtype=np.float64)
    np.testing.assert_array_equal(furthest_point_sample(xyz, 5), [0, 2, 3, 1, 0])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_numpy_reference_and_prefix(dtype):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-5, 5, size=(200, 3)).astype(dtype)
    idx = furthest_point_sample(xyz, 50)
    assert idx.dtype == np.int64 and idx.shape == (50,)
    np.testing.assert_array_equal(idx, _fps_reference(xyz, 50))
    np.testing.assert_array_equal(furthest_point_sample(xyz, 20), idx[:20])
    assert len(set(idx.tolist())) == 50  # distinct points: no repeats before N


def _naive(xyz, npoint):
    idx = np.empty(npoint, np.int64)
    _fps_forward_naive(idx, np.empty(xyz.shape[0], xyz.dtype), xyz, 0, xyz.shape[0])
    return idx


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_pruned_kernel_equals_naive_twin(dtype):
    # random, integer grids (many exact ties and duplicates), clustered duplicates, wide dynamic range
    rng = np.random.default_rng(4)
    for trial in range(40):
        n = int(rng.integers(1, 120))
        kind = trial % 4
        if kind == 0:
            xyz = rng.standard_normal((n, 3))
        elif kind == 1:
            xyz = rng.integers(0, 3, size=(n, 3)).astype(np.float64)
        elif kind == 2:
            xyz = np.repeat(rng.standard_normal((n // 4 + 1, 3)), 4, axis=0)[:n]
        else:
            xyz = rng.uniform(-1e3, 1e3, size=(n, 3)) * rng.uniform(0, 1, size=(n, 1)) ** 4
        xyz = np.ascontiguousarray(xyz, dtype=dtype)
        for npoint in (1, max(1, n // 3), n):
            np.testing.assert_array_equal(furthest_point_sample(xyz, npoint), _naive(xyz, npoint),
                                          err_msg=f"trial {trial} kind {kind} n {n} npoint {npoint}")
    big = np.ascontiguousarray(rng.uniform(-30, 30, size=(4000, 3)) * [1, 1, 0.05], dtype=dtype)
    np.testing.assert_array_equal(furthest_point_sample(big, 700), _naive(big, 700))


def test_npoint_equals_n_is_a_permutation():
    xyz = np.random.default_rng(1).standard_normal((17, 3))
    idx = furthest_point_sample(xyz, 17)
    np.testing.assert_array_equal(np.sort(idx), np.arange(17))


def test_small_and_empty():
    assert furthest_point_sample(np.zeros((0, 3)), 0).shape == (0,)
    assert furthest_point_sample(np.ones((4, 3), np.float32), 0).shape == (0,)
    np.testing.assert_array_equal(furthest_point_sample(np.array([[1.0, 2.0, 3.0]]), 1), [0])
    np.testing.assert_array_equal(furthest_point_sample(np.ones((3, 3)), 3), [0, 0, 0])  # all duplicates


def test_bad_input():
    with pytest.raises(ValueError, match="npoint"):
        furthest_point_sample(np.zeros((3, 3)), 4)
    with pytest.raises(ValueError, match="npoint"):
        furthest_point_sample(np.zeros((0, 3)), 1)
    with pytest.raises(ValueError, match="npoint"):
        furthest_point_sample(np.zeros((3, 3)), -1)
    with pytest.raises(ValueError, match="xyz"):
        furthest_point_sample(np.array([[0.0, np.nan, 0.0]]), 1)
    with pytest.raises(ValueError, match="xyz"):
        furthest_point_sample(np.array([[0.0, np.inf, 0.0]]), 1)
    with pytest.raises(ValueError, match="xyz"):
        furthest_point_sample(np.zeros((3, 2)), 1)
    with pytest.raises(ValueError, match="xyz"):
        furthest_point_sample(np.zeros((3, 3), np.int64), 1)


def _sets():
    rng = np.random.default_rng(2)
    sizes = [0, 2, 3, 7, 0, 5]
    xyz = rng.standard_normal((sum(sizes), 3))
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return xyz, offsets


def test_segmented_rules():
    xyz, offsets = _sets()
    idx, count = furthest_point_sample_segmented(xyz, offsets, 3, np.random.default_rng(5))
    assert idx.shape == (6, 3) and idx.dtype == np.int64 and count.dtype == np.int64
    np.testing.assert_array_equal(count, [0, 2, 3, 7, 0, 5])
    np.testing.assert_array_equal(idx[0], [-1, -1, -1])  # empty sets
    np.testing.assert_array_equal(idx[4], [-1, -1, -1])
    # the 2-point set (rows 0, 1): with replacement, exactly the draws of the same generator
    expected = np.random.default_rng(5).integers(0, np.array([[2]]), size=(1, 3), dtype=np.int64)[0]
    np.testing.assert_array_equal(idx[1], expected + offsets[1])
    # sets with >= npoint points: FPS of the set, in global rows (size == npoint: a permutation, paper rule)
    for r in (2, 3, 5):
        s, e = offsets[r], offsets[r + 1]
        np.testing.assert_array_equal(idx[r], furthest_point_sample(xyz[s:e], 3) + s)
    np.testing.assert_array_equal(np.sort(idx[2]), np.arange(offsets[2], offsets[3]))


def test_segmented_upstream_rule_and_determinism():
    xyz, offsets = _sets()
    a, _ = furthest_point_sample_segmented(xyz, offsets, 3, np.random.default_rng(9), small_rule="upstream")
    b, _ = furthest_point_sample_segmented(xyz, offsets, 3, np.random.default_rng(9), small_rule="upstream")
    np.testing.assert_array_equal(a, b)  # same generator state -> same result
    draws = np.random.default_rng(9).integers(0, np.array([[2], [3]]), size=(2, 3), dtype=np.int64)
    np.testing.assert_array_equal(a[[1, 2]], draws + offsets[[1, 2]][:, None])  # size <= npoint: random
    for r in (3, 5):
        assert np.all((a[r] >= offsets[r]) & (a[r] < offsets[r + 1]))
    # the generator is not consumed when no set needs random draws
    g = np.random.default_rng(3)
    furthest_point_sample_segmented(xyz, offsets, 2, g)  # sizes 0, 2, 3, 7, 0, 5: none is in 1..1
    assert g.integers(1 << 30) == np.random.default_rng(3).integers(1 << 30)


def test_segmented_empty_and_bad_input():
    idx, count = furthest_point_sample_segmented(np.zeros((0, 3)), np.array([0]), 4, np.random.default_rng(0))
    assert idx.shape == (0, 4) and count.shape == (0,)
    idx, count = furthest_point_sample_segmented(np.zeros((0, 3), np.float32), np.array([0, 0]), 2,
                                                 np.random.default_rng(0))
    np.testing.assert_array_equal(idx, [[-1, -1]])
    xyz = np.zeros((4, 3))
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="offsets"):
        furthest_point_sample_segmented(xyz, np.array([0, 3, 2, 4]), 2, rng)
    with pytest.raises(ValueError, match="offsets"):
        furthest_point_sample_segmented(xyz, np.array([0, 3]), 2, rng)
    with pytest.raises(ValueError, match="offsets"):
        furthest_point_sample_segmented(xyz, np.array([1, 4]), 2, rng)
    with pytest.raises(ValueError, match="rng"):
        furthest_point_sample_segmented(xyz, np.array([0, 4]), 2, 0)
    with pytest.raises(ValueError, match="small_rule"):
        furthest_point_sample_segmented(xyz, np.array([0, 4]), 2, rng, small_rule="x")
    with pytest.raises(ValueError, match="xyz"):
        furthest_point_sample_segmented(np.full((4, 3), np.nan), np.array([0, 4]), 2, rng)


def test_segmented_same_for_any_thread_count():
    # the segmented kernel is a prange over sets: 1 and 2 numba threads give identical indices
    import numba

    rng = np.random.default_rng(11)
    xyz = rng.uniform(0, 5, size=(600, 3))
    offsets = np.concatenate([[0], np.sort(rng.integers(0, 600, size=23)), [600]])
    old = numba.get_num_threads()
    try:
        results = []
        for nt in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(nt)
            results.append(furthest_point_sample_segmented(xyz, offsets, 8, np.random.default_rng(4)))
    finally:
        numba.set_num_threads(old)
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)
    idx, count = results[0]
    for r in np.flatnonzero(count >= 8):  # the FPS rows equal the single-set op on each set
        s = slice(offsets[r], offsets[r + 1])
        np.testing.assert_array_equal(idx[r], furthest_point_sample(xyz[s], 8) + offsets[r])
