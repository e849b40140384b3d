"""ops.ball_query against scipy.spatial.cKDTree.query_ball_point.

scipy returns every point with distance <= r (inclusive), in no guaranteed order; PointNet++ keeps
d^2 < r^2 (strict) and the first `nsample` in index order. Away from the sphere (no distance within
1e-9 of r) the two rules agree: the neighbour sets are equal; the boundary rule is tested apart.
Model: exact (integer neighbour indices and counts), which needs the margin from the sphere asserted.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.ball_query import ball_query
from validation._refs import require

REFERENCE = "scipy"


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_neighbour_sets_match_ckdtree(dtype, xcheck):
    spatial = require("scipy.spatial", "pip install scipy")
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-3, 3, size=(2000, 3)).astype(dtype)
    centres = rng.uniform(-3, 3, size=(300, 3)).astype(dtype)
    r = 0.6
    x64, c64 = xyz.astype(np.float64), centres.astype(np.float64)
    dist = np.sqrt(((c64[:, None, :] - x64[None]) ** 2).sum(-1))
    assert np.abs(dist - r).min() > 1e-5  # away from the boundary (float32 rounding included)
    tree = spatial.cKDTree(x64)
    lists = tree.query_ball_point(c64, r)
    nsample = max(len(h) for h in lists) + 1  # room for every hit: compare whole sets
    idx, count = ball_query(xyz, centres, r, nsample)
    xcheck.exact("counts", count, np.array([len(h) for h in lists]), "exact: integer counts")
    got = np.concatenate([idx[m, :count[m]] for m in range(len(lists))])
    xcheck.exact("neighbour sets", got, np.concatenate([np.sort(np.asarray(h, np.int64)) for h in lists]),
                 "exact: integer indices (away from the sphere)")
    # a small nsample keeps the lowest indices of scipy's set
    idx4, count4 = ball_query(xyz, centres, r, 4)
    for m, hits in enumerate(lists):
        np.testing.assert_array_equal(idx4[m, :count4[m]], np.sort(hits)[:4])
    assert (count == 0).any() and (count4 == 4).any()


def test_boundary_rule_differs_from_ckdtree():
    spatial = require("scipy.spatial", "pip install scipy")
    # points exactly at distance 1 from the origin (exact in binary): scipy keeps them, we do not
    xyz = np.array([[1.0, 0, 0], [0, 0, -1.0], [0.6, 0.8, 0], [0.5, 0, 0]])
    hits = sorted(spatial.cKDTree(xyz).query_ball_point([0.0, 0, 0], 1.0))
    assert hits == [0, 1, 2, 3]
    idx, count = ball_query(xyz, np.zeros((1, 3)), 1.0, 4)
    np.testing.assert_array_equal(count, [1])
    np.testing.assert_array_equal(idx, [[3, 3, 3, 3]])
