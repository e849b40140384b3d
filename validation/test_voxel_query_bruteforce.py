"""ops.voxel_query against a brute force over every voxel: scipy.spatial.cKDTree.query_ball_point per batch
plus numpy cube tests.

The voxel query accepts the voxels whose cell lies in the scanned cube (|dz| <= rz, |dy| <= ry, |dx| <= rx
around the query's cell, inside the grid) and whose centre is within the radius (d^2 <= r^2), in cell order
z, y, x, the first `nsample` kept and the rest padded with the first hit. cKDTree returns every point with
distance <= r (inclusive, like the voxel query) in no particular order. Away from the sphere (no candidate
centre within 1e-5 of r, asserted) the accepted set equals the brute-force radius set restricted to the
cube; the order and padding rules are checked on top. Model: exact (integer indices).
"""

import numpy as np
import pytest

from cmfiou_ref.ops.voxel_query import voxel_query
from validation._refs import require

REFERENCE = "scipy"

VOXEL = 0.25
SHAPE = (8, 16, 16)  # (Z, Y, X)


def _scene(rng, dtype, B=2, n_sites=700, n_queries=400):
    Z, Y, X = SHAPE
    flat = rng.choice(B * Z * Y * X, size=n_sites, replace=False)
    b, rest = np.divmod(flat, Z * Y * X)
    z, rest = np.divmod(rest, Y * X)
    y, x = np.divmod(rest, X)
    sites = np.stack([b, z, y, x], 1)[rng.permutation(n_sites)]
    centres = ((sites[:, [3, 2, 1]] + 0.5) * VOXEL).astype(dtype)  # get_voxel_centers with pc_min 0, stride 1
    q = rng.uniform(-0.5, np.array([X, Y, Z]) * VOXEL + 0.5, size=(n_queries, 3)).astype(dtype)
    cells = np.floor(q.astype(np.float64) / VOXEL).astype(np.int64)
    qc = np.concatenate([rng.integers(0, B, (n_queries, 1)), cells[:, ::-1]], 1)
    return sites, centres, qc, q


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("query_range,radius", [((2, 2, 2), 0.45), ((1, 2, 3), 0.6), ((2, 2, 2), 2.0)])
def test_accepted_sets_order_and_padding_match_brute_force(dtype, query_range, radius, xcheck):
    spatial = require("scipy.spatial", "pip install scipy")
    rng = np.random.default_rng(int(radius * 100) + sum(query_range))
    sites, centres, qc, q = _scene(rng, dtype)
    B = 2
    rz, ry, rx = query_range
    c64, q64 = centres.astype(np.float64), q.astype(np.float64)
    # brute force: the radius set of each query in its own batch (cKDTree, inclusive), restricted to the cube
    want = []
    for m in range(q.shape[0]):
        b = qc[m, 0]
        rows = np.flatnonzero(sites[:, 0] == b)
        hits = rows[spatial.cKDTree(c64[rows]).query_ball_point(q64[m], radius)] if rows.size else rows
        cube = ((np.abs(sites[:, 1] - qc[m, 1]) <= rz) & (np.abs(sites[:, 2] - qc[m, 2]) <= ry)
                & (np.abs(sites[:, 3] - qc[m, 3]) <= rx) & (sites[:, 0] == b))
        d = np.sqrt(((c64[cube] - q64[m]) ** 2).sum(1))
        assert d.size == 0 or np.abs(d - radius).min() > 1e-5  # away from the sphere (float32 rounding included)
        keep = np.asarray(sorted(set(hits.tolist()) & set(np.flatnonzero(cube).tolist())), np.int64)
        # the order rule: cells in (z, y, x) lexicographic order
        keep = keep[np.lexsort((sites[keep, 3], sites[keep, 2], sites[keep, 1]))] if keep.size else keep
        want.append(keep)
    nsample = max(len(w) for w in want) + 2  # room for every hit (and padding slots)
    idx, empty = voxel_query(sites, centres, SHAPE, B, qc, q, query_range, radius, nsample)
    count = np.array([len(w) for w in want])
    xcheck.exact("empty balls", empty, count == 0, "exact: boolean")
    got = np.concatenate([idx[m, :count[m]] for m in range(len(want))])
    xcheck.exact("accepted voxels in scan order", got, np.concatenate(want),
                 "exact: integer rows (away from the sphere)")
    pad = np.concatenate([idx[m, count[m]:] - idx[m, 0] for m in range(len(want)) if count[m]])
    xcheck.exact("padding repeats the first hit", pad, np.zeros_like(pad), "exact: integer rows")
    # a small nsample keeps the first hits of the ordered set
    idx4, empty4 = voxel_query(sites, centres, SHAPE, B, qc, q, query_range, radius, 4)
    for m, w in enumerate(want):
        if w.size:
            np.testing.assert_array_equal(idx4[m, :min(4, w.size)], w[:4])
            np.testing.assert_array_equal(idx4[m, min(4, w.size):], w[0])
        else:
            assert empty4[m] and not idx4[m].any()
    assert (count == 0).any() and (count > 4).any()  # empty, partly filled and overfull balls are exercised
