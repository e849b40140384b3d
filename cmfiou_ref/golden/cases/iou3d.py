"""Golden cases of ops.iou3d: BEV / 3D IoU matrices, aligned IoU, corners, points in boxes.

Bounds for a port ('envelope'; the model of `env_overlap_bev`): the clipping's branches (which vertex
is inside a half-plane) may flip under rounding at coincident edges (the identical pair) without
changing the area to first order, because the area of the intersection of convex polygons is
continuous in their vertices: if every vertex moves by at most delta, the area changes by at most
delta * perimeter + pi delta^2 (Steiner's formula for the polygon grown by a disc). delta = the
envelope of the clipped box's corners in the frame of the other box (cos / sin LIBM_ULPS ulp) plus,
per clipping stage, the rounding of a new vertex along its clip line (<= 6 u L + u R: t = dp / (dp - dq)
to 4 u, L the longest side, R the largest coordinate; taken as 8 u L + 2 u R); the shoelace sum of
k <= 8 vertex products inside the clip box adds (k + 2) u * 2 k * ax * ay / 2. The IoU, heights and
volumes follow with the envelope rules (min / max / clamps are 1-Lipschitz); the height overlap's
sign and the bounding-circle early-out are asserted away from their switch points (margin_ok)."""

import math

import numpy as np

from ...ops.iou3d import (boxes_iou3d, boxes_iou3d_aligned, boxes_iou_bev, boxes_to_corners_3d, points_in_boxes,
                          rotated_overlap_bev)
from ..envelope import BOUND_C, LIBM_ULPS, Env, margin_ok, stack
from ..bound_models import envelope_bounds
from ..registry import register

_U = 2.0 ** -53  # every iou3d kernel computes in float64


def _less(a, b):
    for k in range(5):
        if a[k] != b[k]:
            return a[k] < b[k]
    return False


def _env5(x):
    return [v if isinstance(v, Env) else Env(float(v)) for v in x]


def env_overlap_bev(a5, b5, area: float, frame_b: bool = False) -> Env:
    """The envelope of one BEV intersection area (the golden value `area`) of two [cx, cy, dx, dy, angle]
    (floats, or Envs for inputs that carry an error of their own: a displacement of the clip box's sides
    by e adds e * perimeter to first order, like a displacement of the clipped box's corners).
    frame_b: clip a5 in b5's frame (ops.iou_loss) instead of the lexicographically smaller box's."""
    a5, b5 = _env5(a5), _env5(b5)
    av, bv = [float(v.v) for v in a5], [float(v.v) for v in b5]
    ddx, ddy = av[0] - bv[0], av[1] - bv[1]
    rsum = 0.5 * (math.sqrt(av[2] ** 2 + av[3] ** 2) + math.sqrt(bv[2] ** 2 + bv[3] ** 2))
    lhs, rhs = ddx * ddx + ddy * ddy, rsum * rsum * (1.0 + 1e-12)
    if lhs > rhs * (1.0 + 1e-6):  # disjoint circumscribed circles: 0 exactly in every implementation
        return Env(0.0)
    if lhs > rhs * (1.0 - 1e-6):
        raise ValueError("iou3d input: a pair is at its bounding-circle early-out threshold")
    fa, ob = (b5, a5) if frame_b or _less(bv, av) else (a5, b5)
    ca, sa = fa[4].cos(LIBM_ULPS), fa[4].sin(LIBM_ULPS)
    dx, dy = ob[0] - fa[0], ob[1] - fa[1]
    cx, cy = ca * dx + sa * dy, -sa * dx + ca * dy
    dh = ob[4] - fa[4]
    c, s = dh.cos(LIBM_ULPS), dh.sin(LIBM_ULPS)
    hx, hy = ob[2] * 0.5, ob[3] * 0.5
    px = [cx + (c * lx - s * ly) for lx, ly in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
    py = [cy + (s * lx + c * ly) for lx, ly in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
    ax, ay = float(fa[2].v) * 0.5, float(fa[3].v) * 0.5
    delta_b = max(float(x.e + y.e) for x, y in zip(px, py))
    delta_a = 0.5 * float(fa[2].e + fa[3].e)  # the clip lines x = +-ax, y = +-ay move by this much
    sides = [float(v.v) for v in (fa[2], fa[3], ob[2], ob[3])]
    big_r = max([ax, ay] + [abs(float(x.v)) for x in px] + [abs(float(y.v)) for y in py])
    delta = delta_a + delta_b + 4 * (8 * _U * max(sides) + 2 * _U * big_r)
    per = 2.0 * max(sides[0] + sides[1], sides[2] + sides[3])
    k = 8
    e = per * delta + math.pi * delta * delta + 0.5 * (k + 2) * _U * 2 * k * ax * ay
    return Env(area, e)


def env_iou(a, b, inter: Env, mode3d: bool) -> Env:
    """_iou_pair's arithmetic on the BEV area `inter` (a, b: 7 floats or Envs)."""
    A, B = _env5(a), _env5(b)
    va, vb = A[3] * A[4], B[3] * B[4]
    if mode3d:
        a_top, a_bot = A[2] + A[5] * 0.5, A[2] - A[5] * 0.5
        b_top, b_bot = B[2] + B[5] * 0.5, B[2] - B[5] * 0.5
        top = Env(min(a_top.v, b_top.v), max(a_top.e, b_top.e))  # min / max: 1-Lipschitz
        bot = Env(max(a_bot.v, b_bot.v), max(a_bot.e, b_bot.e))
        h = top - bot
        if h.v <= -BOUND_C * h.e:  # disjoint in height: 0 in every implementation
            return Env(0.0)
        margin_ok(h.v, h.e, "iou3d: the height overlap")
        inter = inter * h
        va, vb = va * (a_top - a_bot), vb * (b_top - b_bot)
    union = (va + vb) - inter
    if not union.v > BOUND_C * union.e:
        raise ValueError("iou3d: union within its bound of 0")
    iou = inter / union
    return iou


def env_iou_matrix(a: np.ndarray, b: np.ndarray, mode3d: bool, aligned: bool = False) -> Env:
    """The envelope of boxes_iou_bev / boxes_iou3d (aligned: row i with row i) in float64."""
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    pairs = [(i, i) for i in range(a.shape[0])] if aligned else [(i, j) for i in range(a.shape[0])
                                                                 for j in range(b.shape[0])]
    cols = [0, 1, 3, 4, 6]
    areas = rotated_overlap_bev(a64[:, cols], b64[:, cols])
    vals = [env_iou(a64[i], b64[j], env_overlap_bev(a64[i, cols], b64[j, cols], areas[i, j]), mode3d)
            for i, j in pairs]
    out = stack(vals, 0)
    shape = (a.shape[0],) if aligned else (a.shape[0], b.shape[0])
    return out.reshape(*shape)


def env_corners(boxes: np.ndarray) -> Env:
    """The envelope of boxes_to_corners_3d (N, 8, 3) in float64."""
    B = Env(boxes.astype(np.float64))
    c, s = B[:, 6].cos(LIBM_ULPS), B[:, 6].sin(LIBM_ULPS)
    sx, sy = (1.0, 1.0, -1.0, -1.0), (1.0, -1.0, -1.0, 1.0)
    out = []
    for k in range(8):
        lx, ly = B[:, 3] * sx[k % 4] * 0.5, B[:, 4] * sy[k % 4] * 0.5
        lz = B[:, 5] * (-0.5 if k < 4 else 0.5)
        out.append(stack([B[:, 0] + c * lx - s * ly, B[:, 1] + s * lx + c * ly, B[:, 2] + lz], 1))
    return stack(out, 1)


def _bounds_pairwise(ins, outs, m, **_):
    a, b = ins["in/boxes_a"], ins["in/boxes_b"]
    cols = [0, 1, 3, 4, 6]
    ov = outs["out/overlap_bev"]
    over = stack([stack([env_overlap_bev(a[i, cols], b[j, cols], ov[i, j]) for j in range(b.shape[0])], 0)
                  for i in range(a.shape[0])], 0)
    res = {"out/iou_bev": env_iou_matrix(a, b, False), "out/iou3d": env_iou_matrix(a, b, True),
           "out/iou3d_aligned": env_iou_matrix(a[:m], b, True, aligned=True), "out/overlap_bev": over,
           "out/corners": env_corners(a)}
    return envelope_bounds(res, "rotated-rectangle clipping: vertex envelope x perimeter (Steiner) + shoelace "
                                "rounding, then the IoU arithmetic; corners with cos / sin LIBM_ULPS ulp")


def _bounds_f32(ins, outs, **_):
    a, b = ins["in/boxes_a"], ins["in/boxes_b"]
    res = {"out/iou_bev": env_iou_matrix(a, b, False).cast(np.float32),
           "out/iou3d": env_iou_matrix(a, b, True).cast(np.float32)}
    return envelope_bounds(res, "as pairwise_f64 (the kernels compute in float64), plus the float32 store")


def _boxes(rng, n, dtype):
    b = np.column_stack([rng.uniform(-2, 2, (n, 3)), rng.uniform(0.5, 3, (n, 3)), rng.uniform(-3.2, 3.2, n)])
    return b.astype(dtype)


def _compute_pairwise(ins, m, **_):
    a, b, pts = ins["in/boxes_a"], ins["in/boxes_b"], ins["in/points"]
    return {"out/iou_bev": boxes_iou_bev(a, b), "out/iou3d": boxes_iou3d(a, b),
            "out/iou3d_aligned": boxes_iou3d_aligned(a[:m], b),
            "out/overlap_bev": rotated_overlap_bev(a[:, [0, 1, 3, 4, 6]], b[:, [0, 1, 3, 4, 6]]),
            "out/corners": boxes_to_corners_3d(a), "out/points_in_boxes": points_in_boxes(pts, a)}


@register("iou3d", "pairwise_f64", seed=10, params={"n": 8, "m": 6}, compute=_compute_pairwise,
          bounds=_bounds_pairwise)
def _pairwise(rng, n, m):
    a, b = _boxes(rng, n, np.float64), _boxes(rng, m, np.float64)
    b[0] = a[0]  # an identical pair
    return {"in/boxes_a": a, "in/boxes_b": b, "in/points": rng.uniform(-3, 3, (40, 3))}


def _compute_f32(ins, **_):
    a, b = ins["in/boxes_a"], ins["in/boxes_b"]
    return {"out/iou_bev": boxes_iou_bev(a, b), "out/iou3d": boxes_iou3d(a, b)}


@register("iou3d", "pairwise_f32", seed=11, dtype="float32", params={"n": 6, "m": 5}, compute=_compute_f32,
          bounds=_bounds_f32)
def _pairwise32(rng, n, m):
    return {"in/boxes_a": _boxes(rng, n, np.float32), "in/boxes_b": _boxes(rng, m, np.float32)}
