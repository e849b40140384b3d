"""ops.roiaware_pool3d against a brute-force reference written here from OpenPCDet's kernel rules
(pcdet/ops/roiaware_pool3d/src/roiaware_pool3d_kernel.cu): plain Python loops over RoIs and points in
float64, lists per voxel, numpy max / sum per voxel, and the backward as loops over voxels.

Model: membership, voxel tables and argmax are integers (exact); max pooling copies a feature (exact);
avg pooling is a sum of n terms and a division (the sum model, 2 gamma_(n+1) sum|x| / n). Gradients:
max sums dout copies over the RoIs containing a point, in the same serial order here (float64: exact;
float32: the op accumulates in float32, the reference in float64: 2 gamma_R sum|dout|); avg adds
dout * (1/n) (the reference divides, the op multiplies by the rounded reciprocal, as upstream:
2 gamma_(R+2) sum|terms|). Points are drawn away from every box and voxel face (1e-6 m, asserted), so
the rounding of the frame change cannot move one across.
"""

import math

import numpy as np
import pytest

from cmfiou_ref.ops.roiaware_pool3d import points_in_boxes_first, roiaware_pool3d, roiaware_pool3d_backward
from cmfiou_ref.testing.bounds import dot_bound

REFERENCE = "numpy"
FACE_MARGIN = 1e-6


def _local(rois, pts):
    """Float64 local coordinates of every (roi, point): (R, N, 3), rotation by -heading, z unrotated."""
    out = np.zeros((len(rois), len(pts), 3))
    for r, (cx, cy, cz, dx, dy, dz, h) in enumerate(rois.astype(np.float64).tolist()):
        c, s = math.cos(h), math.sin(h)
        for n, (x, y, z) in enumerate(pts.astype(np.float64).tolist()):
            out[r, n] = ((x - cx) * c + (y - cy) * s, -(x - cx) * s + (y - cy) * c, z - cz)
    return out


def _brute(rois, pts, feats, out, max_pts, method, dout):
    ox, oy, oz = out
    R, (N, C) = len(rois), feats.shape
    loc = _local(rois, pts)
    members = {}
    for r in range(R):
        d = rois[r, 3:6].astype(np.float64)
        for n in range(N):
            lx, ly, lz = loc[r, n]
            if abs(lz) > d[2] / 2 or not (abs(lx) < d[0] / 2 + 1e-5 and abs(ly) < d[1] / 2 + 1e-5):
                continue
            key = (r,) + tuple(min(max(int(math.floor((v + s / 2) / (s / o))), 0), o - 1)
                               for v, s, o in zip((lx, ly, lz), d, (ox, oy, oz)))
            lst = members.setdefault(key, [])
            if len(lst) < max_pts - 1:  # slot 0 of upstream's table is the counter
                lst.append(n)
    pooled = np.zeros((R, ox, oy, oz, C), feats.dtype)
    argmax = np.full((R, ox, oy, oz, C), -1, np.int64)
    table = np.full((R, ox, oy, oz, max_pts - 1), -1, np.int64)
    grad = np.zeros((N, C))
    grad_abs = np.zeros((N, C))
    avg_abs = np.zeros((R, ox, oy, oz, C))
    for key in sorted(members):
        lst = members[key]
        table[key][: len(lst)] = lst
        x = feats[lst].astype(np.float64)
        if method == "max":
            a = np.argmax(x, axis=0)  # first maximum = lowest point index (lists are in point order)
            argmax[key] = np.asarray(lst)[a]
            pooled[key] = feats[argmax[key], np.arange(C)]
            for c in range(C):
                grad[argmax[key][c], c] += float(dout[key][c])
                grad_abs[argmax[key][c], c] += abs(float(dout[key][c]))
        else:
            pooled[key] = x.sum(axis=0) / len(lst)
            avg_abs[key] = np.abs(x).sum(axis=0) / len(lst)
            for n in lst:
                grad[n] += dout[key].astype(np.float64) / len(lst)
                grad_abs[n] += np.abs(dout[key]) / len(lst)
    return dict(pooled=pooled, argmax=argmax, table=table, count=(table >= 0).sum(-1), grad=grad,
                grad_abs=grad_abs, avg_abs=avg_abs, loc=loc)


def _case(rng, dtype, n_rois=5, n=500, c=6):
    rois = np.zeros((n_rois, 7))
    rois[:, 0:3] = rng.uniform(-2, 2, (n_rois, 3))
    rois[:, 3:6] = rng.uniform(1.5, 4.0, (n_rois, 3))
    rois[:, 6] = rng.uniform(-np.pi, np.pi, n_rois)
    pts = rng.uniform(-4, 4, (n, 3))
    return rois.astype(dtype), pts.astype(dtype), rng.standard_normal((n, c)).astype(dtype)


def _face_distance(loc, rois, out):
    """Distance of every (roi, point) to the nearest box face or voxel face along each local axis."""
    d = rois[:, None, 3:6].astype(np.float64)
    res = d / np.asarray(out, dtype=np.float64)
    t = (loc + d / 2) / res  # face positions at integers 0..out
    return (np.abs(t - np.round(t)) * res).min(axis=-1)


@pytest.mark.parametrize("method", ["max", "avg"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_matches_bruteforce(method, dtype, xcheck):
    rng = np.random.default_rng(17)
    out = (3, 4, 2)
    rois, pts, feats = _case(rng, dtype)
    dout = rng.standard_normal((len(rois),) + out + (feats.shape[1],)).astype(dtype)
    ref = _brute(rois, pts, feats, out, 6, method, dout)
    assert _face_distance(ref["loc"], rois, out).min() > FACE_MARGIN  # no point on a face
    assert ref["count"].max() == 5 and (ref["count"] == 0).any()  # the cap and empty voxels occur
    pooled, cache = roiaware_pool3d(rois, pts, feats, out, 6, method)
    grad = roiaware_pool3d_backward(dout, cache)
    xcheck.exact("voxel points", cache.voxel_points, ref["table"], "exact: integer point rows per voxel")
    xcheck.exact("voxel counts", cache.voxel_count, ref["count"], "exact: integer counts")
    if method == "max":
        xcheck.exact("argmax", cache.argmax, ref["argmax"], "exact: integer arg-max (first maximum)")
        xcheck.exact("pooled", pooled, ref["pooled"], "exact: max copies one input value")
        if dtype == np.float64:
            xcheck.exact("grad", grad, ref["grad"], "exact: the same dout copies summed in the same order")
        else:  # the op accumulates in float32, the reference in float64
            xcheck.within("grad", grad, ref["grad"], dot_bound(ref["grad_abs"], len(rois), dtype, c=2.0),
                          "sum model: dout copies summed over the RoIs, 2 gamma_R sum|dout|")
    else:
        n = int(ref["count"].max())
        xcheck.within("pooled", pooled, ref["pooled"], dot_bound(ref["avg_abs"], n + 1, dtype, c=2.0),
                      "sum model: a sum of n terms and a division, 2 gamma_(n+1) sum|x| / n")
        xcheck.within("grad", grad, ref["grad"], dot_bound(ref["grad_abs"], len(rois) + 2, dtype, c=2.0),
                      "sum model: dout (1/n) (rounded reciprocal vs division) summed over RoIs, "
                      "2 gamma_(R+2) sum|terms|")
    # the crop's first-box rule is the same inside test
    first = points_in_boxes_first(pts, rois)
    inside = np.zeros((len(rois), len(pts)), bool)
    loc, d = ref["loc"], rois[:, None, 3:6].astype(np.float64)
    inside = (np.abs(loc[..., 2]) <= d[..., 2] / 2) & (np.abs(loc[..., 0]) < d[..., 0] / 2 + 1e-5) & \
             (np.abs(loc[..., 1]) < d[..., 1] / 2 + 1e-5)
    xcheck.exact("points_in_boxes_first", first, np.where(inside.any(0), np.argmax(inside, 0), -1),
                 "exact: integer box index (first containing box)")
