"""Rotated boxes: corners, points in boxes, exact BEV and 3D IoU (pairwise and aligned).

Math:
    BEV intersection: the convex polygon A ∩ B of two rotated rectangles, found by Sutherland–Hodgman
    clipping of B against the four half-planes of A, in A's own frame (A axis-aligned and centred):
        B' = R(-h_A) (corners(B) - c_A),   clip B' by x <= dx_A/2, x >= -dx_A/2, y <= dy_A/2, y >= -dy_A/2
        area(A ∩ B) = |shoelace(clipped polygon)|
    3D intersection: area(A ∩ B) · max(0, min(top_A, top_B) - max(bottom_A, bottom_B)),
        top = z + dz/2, bottom = z - dz/2 (z at the box centre).
    IoU = inter / (vol_A + vol_B - inter), vol = dx · dy · (top - bottom); 0 when the union is 0.

Mirrors OpenPCDet `pcdet/ops/iou3d_nms` (`boxes_iou_bev`, `boxes_iou3d_gpu`, `points_in_boxes_cpu`) and
`pcdet/utils/box_utils.boxes_to_corners_3d`, but exact in float64: identical boxes give exactly 1.

Shapes and frames:
    boxes (N, 7) [x, y, z, dx, dy, dz, heading], LiDAR frame, heading about +z from +x (conventions.py).
    BEV boxes for the low-level kernel (N, 5) [cx, cy, dx, dy, angle]: a rectangle of side dx along the
    direction (cos angle, sin angle) and side dy along (-sin angle, cos angle), angle counter-clockwise
    from the +first axis towards the +second axis, radians. For the KITTI camera frame (x right, y down,
    z forward; rotation_y about +y) the BEV on (x, z) maps as [x, z, l, w, -rotation_y] (a rotation by
    ry about +y turns +x towards -z), with the height interval [y - h, y].

Numerics and edge rules:
    - Every kernel computes in float64 (float32 inputs are promoted); outputs take the input dtype.
    - Points on a clipping line count as inside, so coincident edges create no spurious vertices; a
      pair is always evaluated in the frame of the lexicographically smaller box (of the BEV 5-vector),
      so iou(a, b) and iou(b, a) are bit-identical, and identical boxes give exactly 1.0.
    - Touching boxes give 0 (up to rounding of the frame change for rotated ones, < 1e-15).
    - Zero-size (degenerate) boxes give an area 0 and IoU 0; a zero union gives IoU 0, never NaN.
    - Empty inputs give empty outputs. Not differentiable here (see ops.iou_loss for the gradients).
    - Pairs whose circumscribed circles are disjoint (centre distance > the sum of the half
      diagonals, with a 1e-12 relative margin) return 0 without clipping (exact: the rectangles are
      disjoint too).
    - points_in_boxes: a point is inside when |local x| < dx/2 and |local y| < dy/2 (strict, as
      OpenPCDet) and |z - z_c| <= dz/2; the index of the first (lowest-index) containing box, else -1.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import njit, pjit, prange
from ..checks import InputError, check_float

MAX_POLY = 16  # clipped polygon buffer: <= 8 vertices for two rectangles, room for duplicates


# --------------------------------------------------------------------------- corners

@njit
def _corners_3d_forward(out, boxes):
    # out: (N, 8, 3), boxes: (N, 7)
    # corner order (OpenPCDet): (+,+,-) (+,-,-) (-,-,-) (-,+,-) then the same with +dz/2 on top
    sx = (1.0, 1.0, -1.0, -1.0)
    sy = (1.0, -1.0, -1.0, 1.0)
    for i in range(boxes.shape[0]):
        c = math.cos(boxes[i, 6])
        s = math.sin(boxes[i, 6])
        for k in range(8):
            lx = sx[k % 4] * boxes[i, 3] * 0.5
            ly = sy[k % 4] * boxes[i, 4] * 0.5
            lz = (-0.5 if k < 4 else 0.5) * boxes[i, 5]
            out[i, k, 0] = boxes[i, 0] + c * lx - s * ly
            out[i, k, 1] = boxes[i, 1] + s * lx + c * ly
            out[i, k, 2] = boxes[i, 2] + lz


def _check_boxes(name, boxes, width=7):
    """A finite float (N, width) box array with non-negative sizes (dx, dy[, dz])."""
    boxes = check_float(name, boxes, shape=(None, width))
    sizes = boxes[:, 3:6] if width == 7 else boxes[:, 2:4]
    if sizes.size and (sizes < 0).any():
        bad = np.argwhere(sizes < 0)[0]
        raise InputError(f"{name}: expected non-negative sizes, got {sizes[tuple(bad)]} in row {bad[0]}")
    return boxes


def boxes_to_corners_3d(boxes: np.ndarray) -> np.ndarray:
    """Corners (N, 8, 3) of boxes (N, 7); bottom face first, order as OpenPCDet boxes_to_corners_3d.

    Corner k (k < 4) is centre + R(heading) (sx_k dx/2, sy_k dy/2) - dz/2 with (sx, sy) =
    (+,+), (+,-), (-,-), (-,+); corners 4..7 are the same on the top face.
    """
    boxes = _check_boxes("boxes", boxes)
    out = np.empty((boxes.shape[0], 8, 3), np.float64)
    _corners_3d_forward(out, np.ascontiguousarray(boxes, dtype=np.float64))
    return out.astype(boxes.dtype, copy=False)


def boxes_to_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """BEV corners (N, 4, 2) of boxes (N, 7): the x, y of the bottom four 3D corners (clockwise)."""
    return boxes_to_corners_3d(boxes)[:, :4, :2].copy()


# --------------------------------------------------------------------------- points in boxes

@pjit
def _points_in_boxes_mask_forward(out, points, boxes):
    # out: (M, N) bool, points: (N, 3), boxes: (M, 7)
    for m in prange(boxes.shape[0]):
        c = math.cos(boxes[m, 6])
        s = math.sin(boxes[m, 6])
        hx = boxes[m, 3] * 0.5
        hy = boxes[m, 4] * 0.5
        hz = boxes[m, 5] * 0.5
        for n in range(points.shape[0]):
            dz = points[n, 2] - boxes[m, 2]
            dx = points[n, 0] - boxes[m, 0]
            dy = points[n, 1] - boxes[m, 1]
            lx = c * dx + s * dy
            ly = -s * dx + c * dy
            out[m, n] = abs(dz) <= hz and abs(lx) < hx and abs(ly) < hy


def points_in_boxes_mask(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M, N) bool: point n lies in box m (rule in the module docstring)."""
    points = check_float("points", points, shape=(None, 3))
    boxes = _check_boxes("boxes", boxes)
    out = np.zeros((boxes.shape[0], points.shape[0]), np.bool_)
    _points_in_boxes_mask_forward(out, np.ascontiguousarray(points, dtype=np.float64),
                                  np.ascontiguousarray(boxes, dtype=np.float64))
    return out


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) int64: the lowest index of a box containing point n, or -1."""
    mask = points_in_boxes_mask(points, boxes)
    if mask.shape[0] == 0:
        return np.full(mask.shape[1], -1, np.int64)
    idx = np.argmax(mask, axis=0).astype(np.int64)
    idx[~mask.any(axis=0)] = -1
    return idx


# --------------------------------------------------------------------------- polygon clipping

@njit
def _scratch():
    # the clipping buffers: px, py, ids (polygon) and tx, ty, tids (the next clip stage)
    return (np.empty(MAX_POLY), np.empty(MAX_POLY), np.empty(MAX_POLY, np.int64),
            np.empty(MAX_POLY), np.empty(MAX_POLY), np.empty(MAX_POLY, np.int64))


@njit
def _box_less(a, b):
    # lexicographic a < b over the 5 BEV parameters (frame choice: the result is order-independent)
    for k in range(5):
        if a[k] < b[k]:
            return True
        if a[k] > b[k]:
            return False
    return False


@njit
def _clip_in_frame(fa, ob, px, py, ids, tx, ty, tids):
    """Clip box `ob` by box `fa` in fa's frame.

    fa, ob: (5,) [cx, cy, dx, dy, angle]. Writes the polygon into px, py (MAX_POLY,) and, per vertex,
    ids: the line id of the edge leaving that vertex (0..3: fa's +x, -x, +y, -y sides; 4..7: ob's).
    tx, ty, tids: scratch buffers of the same size. Returns the vertex count.
    """
    ca = math.cos(fa[4])
    sa = math.sin(fa[4])
    ddx = ob[0] - fa[0]
    ddy = ob[1] - fa[1]
    cx = ca * ddx + sa * ddy
    cy = -sa * ddx + ca * ddy
    dh = ob[4] - fa[4]
    c = math.cos(dh)
    s = math.sin(dh)
    hx = ob[2] * 0.5
    hy = ob[3] * 0.5
    # ob's corners in fa's frame, counter-clockwise: (+,+) (-,+) (-,-) (+,-); edge k leaves corner k
    lxs = (hx, -hx, -hx, hx)
    lys = (hy, hy, -hy, -hy)
    eds = (6, 5, 7, 4)  # ob's +y side, -x side, -y side, +x side
    for k in range(4):
        px[k] = cx + (c * lxs[k] - s * lys[k])
        py[k] = cy + (s * lxs[k] + c * lys[k])
        ids[k] = eds[k]
    n = 4
    ax = fa[2] * 0.5
    ay = fa[3] * 0.5
    for line in range(4):
        if n == 0:
            break
        m = 0
        for i in range(n):
            j = i + 1 if i + 1 < n else 0
            # signed distance outside the half-plane (<= 0 inside)
            if line == 0:
                dp = px[i] - ax
                dq = px[j] - ax
            elif line == 1:
                dp = -ax - px[i]
                dq = -ax - px[j]
            elif line == 2:
                dp = py[i] - ay
                dq = py[j] - ay
            else:
                dp = -ay - py[i]
                dq = -ay - py[j]
            pin = dp <= 0.0
            qin = dq <= 0.0
            if pin and qin:
                tx[m] = px[j]
                ty[m] = py[j]
                tids[m] = ids[j]
                m += 1
            elif pin != qin:
                t = dp / (dp - dq)
                if line == 0:
                    xi = ax
                    yi = py[i] + t * (py[j] - py[i])
                elif line == 1:
                    xi = -ax
                    yi = py[i] + t * (py[j] - py[i])
                elif line == 2:
                    xi = px[i] + t * (px[j] - px[i])
                    yi = ay
                else:
                    xi = px[i] + t * (px[j] - px[i])
                    yi = -ay
                tx[m] = xi
                ty[m] = yi
                if pin:  # leaving: the new edge runs along the clip line
                    tids[m] = line
                    m += 1
                else:  # entering: the new vertex continues along the clipped edge, then Q
                    tids[m] = ids[i]
                    m += 1
                    tx[m] = px[j]
                    ty[m] = py[j]
                    tids[m] = ids[j]
                    m += 1
        for i in range(m):
            px[i] = tx[i]
            py[i] = ty[i]
            ids[i] = tids[i]
        n = m
    return n


@njit
def _shoelace(px, py, n):
    acc = 0.0
    for i in range(n):
        j = i + 1 if i + 1 < n else 0
        acc += px[i] * py[j] - px[j] * py[i]
    return 0.5 * acc


@njit
def _overlap_bev_pair(a, b, px, py, ids, tx, ty, tids):
    # a, b: (5,) BEV boxes; returns the intersection area (>= 0)
    if a[2] <= 0.0 or a[3] <= 0.0 or b[2] <= 0.0 or b[3] <= 0.0:
        return 0.0
    # exact early-out: disjoint circumscribed circles mean disjoint rectangles
    ddx = a[0] - b[0]
    ddy = a[1] - b[1]
    rsum = 0.5 * (math.sqrt(a[2] * a[2] + a[3] * a[3]) + math.sqrt(b[2] * b[2] + b[3] * b[3]))
    if ddx * ddx + ddy * ddy > rsum * rsum * (1.0 + 1e-12):
        return 0.0
    if _box_less(b, a):
        n = _clip_in_frame(b, a, px, py, ids, tx, ty, tids)
    else:
        n = _clip_in_frame(a, b, px, py, ids, tx, ty, tids)
    if n < 3:
        return 0.0
    area = _shoelace(px, py, n)
    return area if area > 0.0 else 0.0


@pjit
def _overlap_bev_forward(out, a5, b5):
    # out: (N, M), a5: (N, 5), b5: (M, 5)
    for i in prange(a5.shape[0]):
        px, py, ids, tx, ty, tids = _scratch()
        for j in range(b5.shape[0]):
            out[i, j] = _overlap_bev_pair(a5[i], b5[j], px, py, ids, tx, ty, tids)


@njit
def _iou_pair(a, b, mode3d, ra, rb, px, py, ids, tx, ty, tids):
    # a, b: (7,) boxes; ra, rb: (5,) scratch for their BEV rows; returns the BEV or 3D IoU
    ra[0] = a[0]
    ra[1] = a[1]
    ra[2] = a[3]
    ra[3] = a[4]
    ra[4] = a[6]
    rb[0] = b[0]
    rb[1] = b[1]
    rb[2] = b[3]
    rb[3] = b[4]
    rb[4] = b[6]
    inter = _overlap_bev_pair(ra, rb, px, py, ids, tx, ty, tids)
    va = a[3] * a[4]
    vb = b[3] * b[4]
    if mode3d:
        a_top = a[2] + 0.5 * a[5]
        a_bot = a[2] - 0.5 * a[5]
        b_top = b[2] + 0.5 * b[5]
        b_bot = b[2] - 0.5 * b[5]
        h = min(a_top, b_top) - max(a_bot, b_bot)
        inter = inter * h if h > 0.0 else 0.0
        # volumes from the same top/bottom expressions, so identical boxes give exactly 1
        va = va * (a_top - a_bot)
        vb = vb * (b_top - b_bot)
    union = va + vb - inter
    v = inter / union if union > 0.0 else 0.0
    return min(max(v, 0.0), 1.0)


@pjit
def _iou_forward(out, a, b, mode3d):
    # out: (N, M), a: (N, 7), b: (M, 7)
    for i in prange(a.shape[0]):
        px, py, ids, tx, ty, tids = _scratch()
        ra = np.empty(5)
        rb = np.empty(5)
        for j in range(b.shape[0]):
            out[i, j] = _iou_pair(a[i], b[j], mode3d, ra, rb, px, py, ids, tx, ty, tids)


@pjit
def _iou_aligned_forward(out, a, b, mode3d):
    # out: (N,), a: (N, 7), b: (N, 7)
    for i in prange(a.shape[0]):
        px, py, ids, tx, ty, tids = _scratch()
        ra = np.empty(5)
        rb = np.empty(5)
        out[i] = _iou_pair(a[i], b[i], mode3d, ra, rb, px, py, ids, tx, ty, tids)


# --------------------------------------------------------------------------- public wrappers

def rotated_overlap_bev(a5: np.ndarray, b5: np.ndarray) -> np.ndarray:
    """Intersection areas (N, M) of rotated rectangles a5 (N, 5) and b5 (M, 5) [cx, cy, dx, dy, angle].

    The angle convention is in the module docstring (counter-clockwise from the first axis); the
    KITTI camera frame maps as [x, z, l, w, -rotation_y]. Output dtype: that of a5 (b5 must match).
    """
    a5 = _check_boxes("a5", a5, width=5)
    b5 = check_float("b5", b5, shape=(None, 5), dtype=a5.dtype)
    b5 = _check_boxes("b5", b5, width=5)
    out = np.zeros((a5.shape[0], b5.shape[0]), np.float64)
    if out.size:
        _overlap_bev_forward(out, np.ascontiguousarray(a5, np.float64), np.ascontiguousarray(b5, np.float64))
    return out.astype(a5.dtype, copy=False)


def _pair_iou(a, b, mode3d, aligned):
    a = _check_boxes("boxes_a", a)
    b = check_float("boxes_b", b, shape=(None, 7), dtype=a.dtype)
    b = _check_boxes("boxes_b", b)
    if aligned:
        if a.shape[0] != b.shape[0]:
            raise InputError(f"boxes_b: expected shape ({a.shape[0]}, 7) (aligned with boxes_a), got {b.shape}")
        out = np.zeros(a.shape[0], np.float64)
    else:
        out = np.zeros((a.shape[0], b.shape[0]), np.float64)
    if out.size:
        kernel = _iou_aligned_forward if aligned else _iou_forward
        kernel(out, np.ascontiguousarray(a, np.float64), np.ascontiguousarray(b, np.float64), mode3d)
    return out.astype(a.dtype, copy=False)


def boxes_iou_bev(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU matrix (N, M) of boxes_a (N, 7) and boxes_b (M, 7) (z and dz ignored)."""
    return _pair_iou(boxes_a, boxes_b, False, False)


def boxes_iou3d(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Rotated 3D IoU matrix (N, M): BEV intersection × height overlap over the volume union."""
    return _pair_iou(boxes_a, boxes_b, True, False)


def boxes_iou_bev_aligned(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """BEV IoU (N,) of the pairs (boxes_a[i], boxes_b[i])."""
    return _pair_iou(boxes_a, boxes_b, False, True)


def boxes_iou3d_aligned(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """3D IoU (N,) of the pairs (boxes_a[i], boxes_b[i])."""
    return _pair_iou(boxes_a, boxes_b, True, True)


def intersection_polygon_bev(box_a: np.ndarray, box_b: np.ndarray) -> np.ndarray:
    """The BEV intersection polygon (K, 2) of two boxes (7,), world x, y, counter-clockwise (K may be 0).

    For drawing and teaching; duplicate vertices (from coincident edges) are removed.
    """
    a = _check_boxes("box_a", np.asarray(box_a, dtype=np.float64).reshape(1, 7))[0]
    b = _check_boxes("box_b", np.asarray(box_b, dtype=np.float64).reshape(1, 7))[0]
    ra = np.array([a[0], a[1], a[3], a[4], a[6]])
    rb = np.array([b[0], b[1], b[3], b[4], b[6]])
    fa, ob = (rb, ra) if _box_less(rb, ra) else (ra, rb)
    px, py, ids, tx, ty, tids = _scratch()
    if min(ra[2], ra[3], rb[2], rb[3]) <= 0:
        return np.zeros((0, 2))
    n = _clip_in_frame(fa, ob, px, py, ids, tx, ty, tids)
    c, s = math.cos(fa[4]), math.sin(fa[4])
    pts = np.stack([fa[0] + c * px[:n] - s * py[:n], fa[1] + s * px[:n] + c * py[:n]], axis=1)
    keep = [i for i in range(n) if not np.allclose(pts[i], pts[i - 1], rtol=0, atol=1e-12)] if n else []
    return pts[keep] if len(keep) >= 3 else np.zeros((0, 2))
