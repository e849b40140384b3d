"""Random rotated box pairs for the shapely cross-checks (rotations, containment, touching, thin boxes)."""

import math

import numpy as np


def random_box_pairs(rng, n):
    """(a, b) each (n, 7): a mix of the hard cases, in equal shares."""
    a = np.empty((n, 7))
    a[:, :3] = rng.uniform(-3, 3, (n, 3))
    a[:, 3:6] = rng.uniform(0.2, 4.0, (n, 3))
    a[:, 6] = rng.uniform(-math.pi, math.pi, n)
    b = a.copy()
    kind = np.arange(n) % 7
    for i in range(n):
        k = kind[i]
        if k == 0:  # generic, overlapping often
            b[i, :3] = a[i, :3] + rng.uniform(-1.5, 1.5, 3)
            b[i, 3:6] = rng.uniform(0.2, 4.0, 3)
            b[i, 6] = rng.uniform(-math.pi, math.pi)
        elif k == 1:  # containment: a small box well inside a
            s = rng.uniform(0.05, 0.4)
            b[i, 3:6] = a[i, 3:6] * s
            b[i, 6] = rng.uniform(-math.pi, math.pi)
            off = rng.uniform(-0.2, 0.2, 2) * a[i, 3:5]
            c, sn = math.cos(a[i, 6]), math.sin(a[i, 6])
            b[i, 0] = a[i, 0] + c * off[0] - sn * off[1]
            b[i, 1] = a[i, 1] + sn * off[0] + c * off[1]
        elif k == 2:  # touching: same heading, shifted by exactly the sum of half sides along an axis
            b[i, 3:6] = rng.uniform(0.2, 4.0, 3)
            ax = rng.integers(0, 2)
            d = 0.5 * (a[i, 3 + ax] + b[i, 3 + ax])
            c, sn = math.cos(a[i, 6]), math.sin(a[i, 6])
            u = (c, sn) if ax == 0 else (-sn, c)
            b[i, 0] = a[i, 0] + d * u[0]
            b[i, 1] = a[i, 1] + d * u[1]
        elif k == 3:  # degenerate thin boxes (one side tiny or zero)
            b[i, :3] = a[i, :3] + rng.uniform(-1, 1, 3)
            b[i, 3:6] = rng.uniform(0.2, 4.0, 3)
            b[i, 3 + rng.integers(0, 2)] = rng.choice([0.0, 1e-9, 1e-6, 1e-3])
            b[i, 6] = rng.uniform(-math.pi, math.pi)
        elif k == 4:  # coincident edges: same heading, shifted along one axis only
            b[i, 3] = a[i, 3]
            b[i, 4] = rng.uniform(0.2, 4.0)
            c, sn = math.cos(a[i, 6]), math.sin(a[i, 6])
            t = rng.uniform(-1, 1)
            b[i, 0] = a[i, 0] - sn * t
            b[i, 1] = a[i, 1] + c * t
        elif k == 5:  # quarter turn with swapped sides and small offsets
            b[i, 3], b[i, 4] = a[i, 4], a[i, 3]
            b[i, 6] = a[i, 6] + math.pi / 2
            b[i, :2] += rng.uniform(-0.3, 0.3, 2)
        else:  # identical or nearly identical
            if rng.uniform() < 0.5:
                b[i] += rng.normal(0, 1e-3, 7) * np.array([1, 1, 1, 0, 0, 0, 1])
    return a, b


def shapely_iou(shapely, corners_a, corners_b, a, b, mode3d):
    """IoU from shapely polygons of the given BEV corners (k, 4, 2); 0 when the union is 0.

    The polygons are oriented counter-clockwise first: with clockwise input, GEOS 3.13 (shapely 2.2)
    returned the whole of A as A ∩ B for some exactly touching pairs (area 1.198 instead of ~1e-17).
    """
    out = np.zeros(len(a))
    for i in range(len(a)):
        pa = shapely.geometry.polygon.orient(shapely.Polygon(corners_a[i]), 1.0)
        pb = shapely.geometry.polygon.orient(shapely.Polygon(corners_b[i]), 1.0)
        inter = pa.intersection(pb).area
        ua, ub = pa.area, pb.area
        if mode3d:
            h = max(0.0, min(a[i, 2] + a[i, 5] / 2, b[i, 2] + b[i, 5] / 2) - max(a[i, 2] - a[i, 5] / 2, b[i, 2] - b[i, 5] / 2))
            inter, ua, ub = inter * h, ua * a[i, 5], ub * b[i, 5]
        union = ua + ub - inter
        out[i] = inter / union if union > 0 else 0.0
    return out
