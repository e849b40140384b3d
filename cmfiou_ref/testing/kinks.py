"""Keep gradient checks away from non-differentiable points (kinks), and prove it.

A central difference (f(x + eps u) - f(x - eps u)) / (2 eps) equals the derivative only when f is smooth
on the whole segment [x - eps u, x + eps u]. The ops of this project are piecewise smooth; their kinks:

    ReLU                 pre-activation == 0                        -> `relu_margins(pre)`
    max / arg-max        top-1 == top-2 of distinct sources         -> `max_gaps(x, axis, keys)`
    voxel / cell index   a coordinate on a voxel or pixel face      -> `voxel_boundary_offsets`, `grid_offsets`
    ball membership      a point at distance exactly r from a centre -> `ball_margins(xyz, centres, r)`
    FPS picks            two candidates equally far                 -> `fps_gaps(xyz, idx)`
    rotated IoU          a vertex of one box on the other's edge    -> `polygon_vertex_margins(ca, cb)`
                         (the intersection polygon changes topology)
    IoU losses           the above, height order and clamp, the     -> `box_pair_kinks(a, b)`
                         enclosing corners, GIoU's hull vertices     (`hull_margins`)
    Smooth-L1 / corner   |d| at 0 and beta; the flip min, Huber      -> `smooth_l1_kinks`, `corner_loss_kinks`
    bb_loss              1-D overlap ends and clamps, |sin|, |cos|   -> `bb_loss_kinks`
    set abstraction      ReLU, max over distinct neighbours, ball    -> `set_abstraction_kinks(cache, mlp, ...)`
    duplicate points     two inputs with the same coordinates are an exact max / nearest tie: remove
                         them first with `dedupe_points` or separate them with `jitter_duplicates`.

An *indicator* is a continuous function of the inputs that is zero exactly on a kink (its sign tells
the side). `gradcheck(..., kinks=fn)` takes `fn(inputs) -> {name: indicator array}` and, for every
perturbation it makes (each +-eps u of the projection mode, each +-eps e_i of the full mode), asserts
element-wise

    |m(x)| > SAFETY * max(|m(x + eps u) - m(x)|, |m(x - eps u) - m(x)|)    (or m does not move at all)

i.e. the distance to the kink is larger than the finite-difference step's reach measured in the
indicator's own units, so the segment cannot cross it (indicators are smooth at the scale of the step).
A violation raises `KinkError` naming the indicator, the element, its margin and the step's reach.
`assert_margin(name, margins, reach)` is the same assert for callers that bound the reach themselves.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import numpy as np

SAFETY = 2.0  # margin / reach; > 1 leaves room for the indicator's curvature within the step

Indicators = Dict[str, np.ndarray]


class KinkError(AssertionError):
    """A gradient check input lies within the finite-difference step of a non-differentiable point."""


# ---------------------------------------------------------------------------------------------------
# duplicate inputs


def unique_rows_first(xyz: np.ndarray) -> np.ndarray:
    """Sorted row indices of the first occurrence of every distinct row of `xyz` (N, D)."""
    xyz = np.asarray(xyz)
    if xyz.shape[0] == 0:
        return np.zeros(0, np.int64)
    _, first = np.unique(xyz, axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


def dedupe_points(xyz: np.ndarray, *arrays: np.ndarray):
    """Drop repeated rows of `xyz` (N, D) (first occurrence kept, order kept) and the same rows of every
    array in `arrays` (each (N, ...)). Returns (xyz, *arrays) when `arrays` is given, else xyz."""
    keep = unique_rows_first(xyz)
    out = (np.asarray(xyz)[keep],) + tuple(np.asarray(a)[keep] for a in arrays)
    return out if arrays else out[0]


def jitter_duplicates(xyz: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """A copy of `xyz` (N, D) in which every repeat of a row (not its first occurrence) is moved by
    uniform(-scale, scale) per coordinate, until all rows are distinct."""
    out = np.array(xyz, dtype=np.float64 if np.asarray(xyz).dtype.kind != "f" else np.asarray(xyz).dtype)
    for _ in range(16):
        keep = np.zeros(out.shape[0], bool)
        keep[unique_rows_first(out)] = True
        if keep.all():
            return out
        rep = np.flatnonzero(~keep)
        out[rep] += rng.uniform(-scale, scale, size=(rep.size,) + out.shape[1:]).astype(out.dtype)
    raise KinkError(f"jitter_duplicates: rows still repeat after 16 rounds (scale {scale:g} too small)")


def min_pairwise_distance(xyz: np.ndarray) -> float:
    """The smallest distance between two rows of `xyz` (N, D) (inf for N < 2); O(N^2 D) memory in blocks."""
    x = np.asarray(xyz, dtype=np.float64)
    best = np.inf
    for a in range(0, x.shape[0], 512):
        d = np.sqrt(((x[a:a + 512, None, :] - x[None, :, :]) ** 2).sum(-1))
        for i in range(d.shape[0]):
            d[i, a + i] = np.inf
        if d.size:
            best = min(best, float(d.min()))
    return best


# ---------------------------------------------------------------------------------------------------
# indicators (continuous, zero exactly on a kink)


def fps_gaps(xyz: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(npoint - 1,) top-1 minus top-2 of the running min squared distance at each pick of a furthest
    point sampling `idx` of `xyz` (ops.fps): the picks (a discrete choice) flip where a gap is 0."""
    x = np.asarray(xyz, dtype=np.float64)
    idx = np.asarray(idx)
    d = np.full(x.shape[0], np.inf)
    gaps = np.empty(max(idx.size - 1, 0))
    for j in range(1, idx.size):
        d = np.minimum(d, ((x - x[idx[j - 1]]) ** 2).sum(1))
        top = np.partition(d, -2)[-2:] if d.size > 1 else np.array([-np.inf, d[0]])
        gaps[j - 1] = top[1] - top[0]
    return gaps


def relu_margins(pre: np.ndarray) -> np.ndarray:
    """ReLU's kink is pre-activation 0: the pre-activation itself is the indicator."""
    return np.asarray(pre, dtype=np.float64)


def max_gaps(x: np.ndarray, axis: int, keys: Optional[np.ndarray] = None) -> np.ndarray:
    """top-1 minus top-2 of `x` along `axis` (x's shape without `axis`).

    `keys` (x's shape, or broadcastable to it, e.g. (M, S, 1) point indices of grouped rows): entries
    with the winner's key are the same function of the inputs (a ball's padding slots repeat its first
    hit), so they are not a tie and are left out of top-2. A line with a single key has gap +inf.
    """
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, -1)
    if keys is None:
        k = np.broadcast_to(np.arange(x.shape[-1]), x.shape)
    else:
        k = np.moveaxis(np.broadcast_to(np.asarray(keys), np.moveaxis(x, -1, axis).shape), axis, -1)
    arg = np.argmax(x, axis=-1)[..., None]
    top1 = np.take_along_axis(x, arg, -1)[..., 0]
    same = k == np.take_along_axis(k, arg, -1)
    rest = np.where(same, -np.inf, x)
    top2 = rest.max(axis=-1) if x.shape[-1] else np.full(top1.shape, -np.inf)
    with np.errstate(invalid="ignore"):
        gap = top1 - top2  # +inf where every entry shares the winner's key
    return np.where(np.isneginf(top1), np.inf, gap)  # a line of -inf (nothing valid to pool): no kink


def grid_offsets(coords, cell=1.0, origin=0.0) -> np.ndarray:
    """cell / pi * sin(pi (coords - origin) / cell), any shape: zero on every cell boundary (a floor()
    kink: bilinear sampling's cell choice, voxel and pixel indices), ~ the signed distance near one."""
    c = np.asarray(coords, dtype=np.float64)
    cell = np.asarray(cell, dtype=np.float64)
    return cell / np.pi * np.sin(np.pi * (c - origin) / cell)


def voxel_boundary_offsets(points: np.ndarray, voxel_size, pc_range) -> np.ndarray:
    """(N, 9) indicators of the voxel index: vs / pi * sin(pi (p - lo) / vs) per axis (zero on every voxel
    face), then p - lo and p - hi per axis (the range bounds, where a point drops out).

    Near a face the first is the signed distance to that face (sin t ~ t), and it is smooth everywhere
    (no jump halfway between two faces, which a signed distance to the *nearest* face would have)."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    vs = np.asarray(voxel_size, dtype=np.float64)
    lo = np.asarray(pc_range, dtype=np.float64)[:3]
    hi = np.asarray(pc_range, dtype=np.float64)[3:6]
    return np.concatenate([grid_offsets(p, vs, lo), p - lo, p - hi], axis=1)


def ball_margins(xyz: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """(M, N) d(centre, point)^2 - r^2: ball membership (d^2 < r^2) flips where it is zero."""
    x = np.asarray(xyz, dtype=np.float64)
    c = np.asarray(centres, dtype=np.float64)
    return ((c[:, None, :] - x[None, :, :]) ** 2).sum(-1) - float(radius) ** 2


def _signed_distance_to_convex(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """pts (..., P, 2), poly (..., 4, 2) convex (either orientation): + inside, - outside, 0 on the edge."""
    a = poly
    b = np.roll(poly, -1, axis=-2)
    e = b - a  # (..., 4, 2)
    area2 = np.sum(a[..., 0] * b[..., 1] - b[..., 0] * a[..., 1], axis=-1)  # twice the signed area
    orient = np.where(area2 >= 0, 1.0, -1.0)[..., None, None]
    rel = pts[..., :, None, :] - a[..., None, :, :]  # (..., P, 4, 2)
    length = np.sqrt((e ** 2).sum(-1))[..., None, :]  # (..., 1, 4)
    cross = (e[..., None, :, 0] * rel[..., 1] - e[..., None, :, 1] * rel[..., 0]) * orient
    line = cross / np.maximum(length, 1e-300)  # signed distance to each edge line, + on the inner side
    inside = line.min(-1)
    tt = np.clip((rel * e[..., None, :, :]).sum(-1) / np.maximum(length ** 2, 1e-300), 0.0, 1.0)
    seg = np.sqrt(((rel - tt[..., None] * e[..., None, :, :]) ** 2).sum(-1)).min(-1)
    return np.where(inside > 0, inside, -seg)


def polygon_vertex_margins(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """(..., 8): the signed distance of each vertex of A to B's boundary, then of B's to A's.

    The intersection of two convex quadrilaterals changes its combinatorial structure (which vertices
    and edge crossings make it up) exactly when a vertex of one lies on the boundary of the other."""
    ca = np.asarray(corners_a, dtype=np.float64)
    cb = np.asarray(corners_b, dtype=np.float64)
    return np.concatenate([_signed_distance_to_convex(ca, cb), _signed_distance_to_convex(cb, ca)], axis=-1)


def box_pair_kinks(a: np.ndarray, b: np.ndarray) -> Indicators:
    """Indicators of the IoU losses of boxes a, b (K, 7) [x, y, z, l, w, h, yaw] (z the centre).

    polygon: vertex-on-edge events of the BEV intersection; top / bottom: which box bounds the height
    overlap (min of tops, max of bottoms); overlap_h: the clamp max(0, overlap); enclose_max /
    enclose_min: which of the 16 corners spans the enclosing box per axis (DIoU's diagonal); hull: the
    vertex set of the convex hull of the 8 BEV corners (GIoU's enclosing area, `hull_margins`)."""
    from ..ops.iou3d import boxes_to_corners_3d, boxes_to_corners_bev

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ta, tb = a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2
    ba, bb = a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2
    corners = np.concatenate([boxes_to_corners_3d(a), boxes_to_corners_3d(b)], axis=1)  # (K, 16, 3)
    return {"polygon": polygon_vertex_margins(boxes_to_corners_bev(a), boxes_to_corners_bev(b)),
            "top": ta - tb, "bottom": ba - bb, "overlap_h": np.minimum(ta, tb) - np.maximum(ba, bb),
            "enclose_max": max_gaps(corners, 1), "enclose_min": max_gaps(-corners, 1),
            "hull": hull_margins(np.concatenate([boxes_to_corners_bev(a), boxes_to_corners_bev(b)], axis=1))}


def hull_margins(points: np.ndarray) -> np.ndarray:
    """(K, P) for K sets of P 2-D points (K, P, 2): a hull vertex's distance from the line through its two
    hull neighbours (+), a non-vertex's distance to the hull boundary (-). The hull's vertex set changes
    exactly where one of these is 0 (three points collinear on the hull). The hull is the one
    ops.iou_loss uses (Andrew's monotone chain, collinear points dropped; 8 points per set)."""
    from ..ops.iou_loss import _hull

    pts = np.asarray(points, dtype=np.float64)
    K, P = pts.shape[:2]
    if P != 8:
        raise ValueError(f"points: expected (K, 8, 2) BEV corner sets, got {pts.shape}")
    out = np.empty((K, P))
    idx = np.zeros(8, np.int64)
    hull = np.zeros(17, np.int64)
    for k in range(K):
        px, py = np.ascontiguousarray(pts[k, :, 0]), np.ascontiguousarray(pts[k, :, 1])
        h = hull[:_hull(px, py, idx, hull)].copy()
        poly = pts[k, h]
        e = np.roll(poly, -1, axis=0) - poly
        length = np.maximum(np.sqrt((e ** 2).sum(1)), 1e-300)
        for i in range(P):
            where = np.flatnonzero(h == i)
            if where.size:
                j = int(where[0])
                a, b = poly[j - 1], poly[(j + 1) % len(h)]
                ab = b - a
                out[k, i] = abs(ab[0] * (pts[k, i, 1] - a[1]) - ab[1] * (pts[k, i, 0] - a[0])) / max(np.hypot(*ab), 1e-300)
            else:
                rel = pts[k, i] - poly
                out[k, i] = -np.min(np.abs(e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0]) / length)
    return out


def smooth_l1_kinks(diff, beta: float) -> Indicators:
    """Smooth-L1 / Huber on a difference d: |d| has its kink at d = 0 (beta = 0), the quadratic-linear
    switch at |d| = beta."""
    d = np.asarray(diff, dtype=np.float64)
    return {"zero": d, "beta": np.abs(d) - float(beta)} if beta > 0 else {"zero": d}


def corner_loss_kinks(pred_boxes, gt_boxes, delta: float = 1.0) -> Indicators:
    """OpenPCDet's corner loss: per corner min(|pred - gt|, |pred - flipped gt|), then Huber(delta):
    kinks where the two distances are equal (flip) and where the min equals delta."""
    from ..ops.iou3d import boxes_to_corners_3d

    p = np.asarray(pred_boxes, dtype=np.float64)
    g = np.asarray(gt_boxes, dtype=np.float64)
    gf = g.copy()
    gf[:, 6] += np.pi
    cp = boxes_to_corners_3d(p)
    da = np.sqrt(((cp - boxes_to_corners_3d(g)) ** 2).sum(-1))
    db = np.sqrt(((cp - boxes_to_corners_3d(gf)) ** 2).sum(-1))
    return {"flip": da - db, "huber": np.minimum(da, db) - float(delta)}


def bb_loss_kinks(pred_boxes, gt_boxes) -> Indicators:
    """Upstream's bb_loss (per-axis 1-D IoU over the hull, |sin|, |cos| of the heading difference):
    kinks where the two upper or lower ends swap, where an overlap is clamped at 0, and at sin = 0 /
    cos = 0 of the heading difference."""
    p = np.asarray(pred_boxes, dtype=np.float64)
    g = np.asarray(gt_boxes, dtype=np.float64)
    hi_p, lo_p = p[:, :3] + p[:, 3:6] / 2, p[:, :3] - p[:, 3:6] / 2
    hi_g, lo_g = g[:, :3] + g[:, 3:6] / 2, g[:, :3] - g[:, 3:6] / 2
    dth = p[:, 6] - g[:, 6]
    return {"upper": hi_p - hi_g, "lower": lo_p - lo_g, "overlap": np.minimum(hi_p, hi_g) - np.maximum(lo_p, lo_g),
            "sin": np.sin(dth), "cos": np.cos(dth)}


# ---------------------------------------------------------------------------------------------------
# the asserts


def assert_margin(name: str, margins, reach, safety: float = SAFETY):
    """|margins| > safety * reach element-wise (elements whose reach is exactly 0 do not move and pass)."""
    m = np.abs(np.asarray(margins, dtype=np.float64))
    r = np.broadcast_to(np.asarray(reach, dtype=np.float64), m.shape)
    bad = (r > 0) & ~(m > safety * r)
    if bad.any():
        ratio = np.where(bad, m / np.where(r > 0, r, 1.0), np.inf)
        i = np.unravel_index(int(np.argmin(ratio)), m.shape)
        i = tuple(int(j) for j in i)
        raise KinkError(f"{name}: {int(bad.sum())} of {m.size} elements are within the finite-difference step of "
                        f"a kink; worst at {i}: margin {m[i]:.3e} <= {safety:g} x reach {r[i]:.3e}")


def smallest_margins(indicators: Indicators) -> Dict[str, float]:
    """{name: min |indicator|} (inf for an empty one): how far the input is from each kink family."""
    return {k: float(np.abs(np.asarray(v, dtype=np.float64)).min()) if np.size(v) else np.inf
            for k, v in indicators.items()}


def min_margin_ratio(margins, reach) -> float:
    """min over moving elements of |margin| / reach (inf if nothing moves): the headroom of a check."""
    m = np.abs(np.asarray(margins, dtype=np.float64))
    r = np.broadcast_to(np.asarray(reach, dtype=np.float64), m.shape)
    moving = r > 0
    return float((m[moving] / r[moving]).min()) if moving.any() else np.inf


class StencilKinks:
    """Used by gradcheck: indicators at x, then the reach of every +-eps perturbation checked against them."""

    def __init__(self, fn: Callable[[dict], Indicators], inputs: dict, safety: float = SAFETY):
        self.fn = fn
        self.safety = safety
        self.base = {k: np.array(v, dtype=np.float64) for k, v in fn(inputs).items()}
        self.worst = np.inf

    def check(self, inputs: dict, where: str):
        now = self.fn(inputs)
        for k, m0 in self.base.items():
            m1 = np.asarray(now[k], dtype=np.float64)
            if m1.shape != m0.shape:
                raise KinkError(f"{k} ({where}): the indicator changed shape {m0.shape} -> {m1.shape} under the "
                                f"finite-difference step (a discrete choice flipped)")
            finite = np.isfinite(m0) & np.isfinite(m1)
            if not np.array_equal(np.isfinite(m0), np.isfinite(m1)):
                raise KinkError(f"{k} ({where}): an infinite margin became finite under the step (a tie appeared)")
            reach = np.abs(np.subtract(m1, m0, out=np.zeros_like(m0), where=finite))
            assert_margin(f"{k} ({where})", np.where(finite, m0, np.inf), reach, self.safety)
            self.worst = min(self.worst, min_margin_ratio(np.where(finite, m0, np.inf), reach))


def set_abstraction_kinks(cache, mlp, xyz=None, new_xyz=None, radius=None) -> Indicators:
    """Indicators of `ops.set_abstraction` from its cache: each layer's ReLU pre-activations (recomputed
    in float64 from the cached layer inputs), the max-pool gaps over distinct neighbours (padding slots
    repeat a point: the same function, not a tie) and, given xyz / new_xyz / radius, the ball margins."""
    out: Indicators = {}
    for layer, ((lin, _relu), (w, b)) in enumerate(zip(cache.layers, mlp)):
        x = np.asarray(lin.x, dtype=np.float64)
        pre = x @ np.asarray(w, dtype=np.float64).T
        if b is not None:
            pre = pre + np.asarray(b, dtype=np.float64)
        else:
            # an all-zero input row without a bias is the constant 0 (an empty ball, or every ReLU of the
            # previous layer off, which that layer's indicator keeps so): no kink
            pre[~np.any(x != 0, axis=1)] = np.inf
        out[f"relu{layer}"] = relu_margins(pre)
    M, S = cache.idx.shape
    if cache.layers:
        h = np.asarray(cache.layers[-1][1].out, dtype=np.float64).reshape(M, S, -1)
        keys = np.where(cache.empty[:, None], 0, cache.idx)[..., None] + 1  # an empty ball: S copies of one row
        # an exact 0 after the last ReLU is the constant 0 while its pre-activation keeps its margin
        # (asserted above): all such entries are one function, so a tie among them is no kink
        keys = np.where(h == 0, 0, np.broadcast_to(keys, h.shape))
        out["max"] = max_gaps(h, 1, keys)
    if xyz is not None:
        out["ball"] = ball_margins(xyz, new_xyz, radius)
    return out
